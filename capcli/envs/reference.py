"""The env API's reference, generated from ``capcli/envs/base.py``'s docstrings: docs/extending.md holds it
between ``<!-- env-api:begin -->`` and ``<!-- env-api:end -->``, and a test keeps the two equal.

``python -m capcli.envs.reference`` prints it. Attribute docstrings (a string after an assignment) exist only in
the source, so it is read with ``ast``; a public member without a docstring is an error, not a gap.
"""

from __future__ import annotations

import ast
from pathlib import Path

BEGIN, END = "<!-- env-api:begin -->", "<!-- env-api:end -->"
CLASSES = ("BaseEnv", "State", "RobotState", "EnvState")
HOOKS = ("make_world", "reset_state", "refresh", "dynamics", "reward", "terminated", "metrics", "observation_parts")
"""What a subclass overrides; the rest of ``BaseEnv``'s members it calls or reads."""
_SOURCE = Path(__file__).with_name("base.py")


def _doc(node: ast.AST | None) -> str:
    if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant) and isinstance(node.value.value, str):
        return " ".join(node.value.value.split())
    return ""


def _signature(fn: ast.FunctionDef) -> str:
    args = [a for a in fn.args.args if a.arg not in ("self", "cls")]
    shown = [a.arg + (f": {ast.unparse(a.annotation)}" if a.annotation else "") for a in args]
    if fn.args.vararg:
        vararg = fn.args.vararg
        shown.append("*" + vararg.arg + (f": {ast.unparse(vararg.annotation)}" if vararg.annotation else ""))
    returns = f" -> {ast.unparse(fn.returns)}" if fn.returns else ""
    return f"{fn.name}({', '.join(shown)}){returns}"


def members(cls: ast.ClassDef) -> list[tuple[str, str, str]]:
    """(kind, signature, doc) of each public member of a class, in source order; ValueError for an undocumented one."""
    out, body = [], cls.body
    for i, node in enumerate(body):
        following = body[i + 1] if i + 1 < len(body) else None
        if isinstance(node, ast.FunctionDef) and not node.name.startswith("_"):
            if any(isinstance(d, ast.Name) and d.id == "overload" for d in node.decorator_list):
                continue
            prop = any(isinstance(d, ast.Name) and d.id == "property" for d in node.decorator_list)
            kind = "property" if prop else "hook" if node.name in HOOKS else "method"
            sig = node.name if prop else _signature(node)
            out.append((kind, sig, _doc(node.body[0]) if node.body else ""))
        elif isinstance(node, (ast.AnnAssign, ast.Assign)):
            target = node.target if isinstance(node, ast.AnnAssign) else node.targets[0]
            if not isinstance(target, ast.Name) or target.id.startswith("_"):
                continue
            if isinstance(node, ast.AnnAssign):
                sig = f"{target.id}: {ast.unparse(node.annotation)}"
            else:
                sig = f"{target.id} = {ast.unparse(node.value)}"
            out.append(("attribute", sig, _doc(following)))
    missing = [sig for _, sig, doc in out if not doc]
    if missing:
        raise ValueError(f"capcli/envs/base.py: {cls.name} has public members without a docstring: {missing}")
    return out


def reference() -> str:
    """The markdown of the env API: each class's docstring, then its members with their types and shapes."""
    tree = ast.parse(_SOURCE.read_text())
    classes = {n.name: n for n in tree.body if isinstance(n, ast.ClassDef)}
    lines = [BEGIN, ""]
    for name in CLASSES:
        cls = classes[name]
        lines += [f"#### `{name}`", "", _doc(cls.body[0]), ""]
        for kind, sig, doc in members(cls):
            lines.append(f"- {kind} `{sig}`: {doc}")
        lines.append("")
    return "\n".join([*lines, END])


def documented(markdown: str) -> str:
    """The reference block of ``markdown`` ('' when it has none)."""
    start, end = markdown.find(BEGIN), markdown.find(END)
    return markdown[start:end + len(END)] if 0 <= start < end else ""


if __name__ == "__main__":
    print(reference())
