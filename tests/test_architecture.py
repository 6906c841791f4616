"""The house rules of docs/architecture.md: no prefixed modules, every wall between rooms that it draws, no
import circles, a torch-free first layer, and one home for the study's vocabulary."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import capcli
from capcli import study

PACKAGE = Path(capcli.__file__).parent


def _module(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports() -> dict[str, set[str]]:
    """Module -> the capcli modules it imports (at module level or inside functions)."""
    graph: dict[str, set[str]] = {}
    for path in PACKAGE.rglob("*.py"):
        name = _module(path)
        found: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("capcli"):
                if node.module != "capcli":  # ``from capcli import study`` imports capcli.study, not the package
                    found.add(node.module)
                found.update(f"{node.module}.{a.name}" for a in node.names)
            elif isinstance(node, ast.Import):
                found.update(a.name for a in node.names if a.name.startswith("capcli"))
        graph[name] = found
    return {name: {m for m in deps if m in graph and m != name} for name, deps in graph.items()}


DOC = PACKAGE.parent / "docs" / "architecture.md"

LAYERS: dict[str, int] = {
    "capcli": 1, "names": 1, "study": 1, "specs": 1, "registry": 1, "plugins": 1, "schema": 1, "errors": 1,
    "console": 1, "provenance": 1, "stopping": 1, "_build": 1,
    "envs": 2, "policies": 3, "store": 4, "ppo": 5, "evaluation": 6, "replay": 6, "report": 6, "launchers": 7,
    "orchestration": 8, "interop": 9, "cli": 10, "cli_bench": 10, "cli_parts": 10, "cli_report": 10, "bench": 10,
    "__main__": 10,
}
"""Each room's layer in docs/architecture.md's "The walls": a module imports only rooms of its layer or below."""
EXCEPTIONS = {("capcli.store.episodes.scene", "capcli.envs.world")}
"""The walls' one documented exception: the geometry of a file written without one (a lazy import)."""


def _room(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "capcli"


def test_every_room_has_a_layer_and_the_doc_draws_them():
    rooms = {_room(m) for m in _imports()}
    assert rooms <= set(LAYERS), rooms - set(LAYERS)
    walls = DOC.read_text().split("## The walls", 1)[1].split("\n## ", 1)[0]
    for room, layer in LAYERS.items():
        if room in ("capcli", "_build", "__main__"):
            continue
        line = next((ln for ln in walls.splitlines() if re.search(rf"`{room}`", ln)), "")
        assert line.startswith(f"{layer}. "), (room, layer, line)


def test_no_import_runs_up_the_walls():
    offenders = sorted(
        (name, dep) for name, deps in _imports().items() for dep in deps
        if LAYERS[_room(dep)] > LAYERS[_room(name)] and (name, dep) not in EXCEPTIONS
    )
    assert not offenders, offenders


def test_the_first_layer_never_loads_torch():
    """The light commands (report, runs) read the registry, the schema and the study: none may load torch."""
    code = ("import sys, capcli.study, capcli.registry, capcli.schema, capcli.plugins, capcli.specs, "
            "capcli.store.identity, capcli.report.spec; print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def test_no_subsystem_prefix_at_the_top():
    top = sorted(p.stem for p in PACKAGE.glob("*.py"))
    packages = {p.name for p in PACKAGE.iterdir() if (p / "__init__.py").exists()}
    prefixed = [m for m in top for pkg in packages | {"ppo", "evaluate", "episodes"} if m.startswith(f"{pkg}_")]
    assert not prefixed, prefixed
    assert not list((PACKAGE / "store").glob("episodes_*.py"))


def test_evaluation_replay_and_report_never_import_the_trainer():
    graph = _imports()
    offenders = {name: sorted(m for m in deps if m == "capcli.ppo" or m.startswith("capcli.ppo."))
                 for name, deps in graph.items()
                 if name.startswith(("capcli.evaluation", "capcli.report", "capcli.replay"))}
    assert not any(offenders.values()), offenders


def test_envs_and_policies_stay_below():
    graph = _imports()
    for name, deps in graph.items():
        first = ("capcli.study", "capcli.specs", "capcli.registry", "capcli.schema", "capcli.errors", "capcli.names")
        if name.startswith("capcli.envs"):
            assert all(m.startswith(("capcli.envs", *first)) for m in deps), (name, deps)
        if name.startswith("capcli.policies"):
            assert all(m.startswith(("capcli.envs", "capcli.policies", *first)) for m in deps), (name, deps)
        if name in ("capcli.console", "capcli.errors", "capcli.specs", "capcli.names"):
            assert not deps, (name, deps)


def test_no_import_circles():
    graph = _imports()
    # a package's __init__ re-exporting its own modules is not a circle between rooms
    edges = {n: {m for m in deps if not (n != m and m.startswith(n + "."))} for n, deps in graph.items()}
    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def visit(node: str, stack: list[str]) -> None:
        state[node] = 1
        for dep in sorted(edges[node]):
            if state.get(dep) == 1:
                cycles.append(stack[stack.index(dep):] + [dep] if dep in stack else [node, dep])
            elif dep not in state:
                visit(dep, stack + [dep])
        state[node] = 2

    for node in sorted(edges):
        if node not in state:
            visit(node, [node])
    assert not cycles, cycles


def test_the_study_vocabulary_is_what_the_code_uses():
    from capcli.envs import make_env
    from capcli.envs.teams import DEFAULT_SIZES, SPLITS
    from capcli.policies import ARCHS
    from capcli.report import spec

    assert tuple(ARCHS) == study.ARCHS == spec.ARCH_ORDER
    assert tuple(a for a, s in ARCHS.items() if s.uses_ids) == study.ID_ARCHS == spec.ID_ARCHS
    assert SPLITS == study.SPLITS == spec.SPLITS and DEFAULT_SIZES == study.TEAM_SIZES
    for env in study.ENVS:
        e = make_env(env, 1, 4)
        assert (e.max_steps, e.cap_dim) == (study.EPISODE_STEPS[env], study.CAP_DIMS[env])
    assert study.EPISODE_STEPS == {"hsn": 81, "hmt": 100} and study.CAP_DIMS == {"hsn": 1, "hmt": 2}


def test_the_study_module_is_torch_free():
    """study derives its tuples from the registry; it imports nothing but the first layer's specs."""
    tree = ast.parse((PACKAGE / "study.py").read_text())
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)} | {
        a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert imported <= {"__future__", "capcli", "capcli.specs"}, imported
