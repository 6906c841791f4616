"""The house rules of docs/architecture.md: no prefixed modules, the walls between rooms, no import circles,
and one home for the study's vocabulary."""

from __future__ import annotations

import ast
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
        if name.startswith("capcli.envs"):
            assert all(m.startswith(("capcli.envs", "capcli.study")) for m in deps), (name, deps)
        if name.startswith("capcli.policies"):
            assert all(m.startswith(("capcli.envs", "capcli.policies", "capcli.study")) for m in deps), (name, deps)
        if name in ("capcli.study", "capcli.console", "capcli.errors"):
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
    tree = ast.parse((PACKAGE / "study.py").read_text())
    assert not [n for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom)) and n.module != "__future__"]
