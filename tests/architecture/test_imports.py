"""The layers stay apart: no import circle among the project's modules, and models/ (what a server
loads) imports nothing of sim/, training/ or service/. Imports are read with ast, function-level ones
included, so a lazy import cannot hide a dependency."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
PACKAGES = ("models", "training", "service", "sim")
FORBIDDEN = {"models": {"sim", "training", "service"}}


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in (REPO / pkg).rglob("*.py"):
            parts = path.relative_to(REPO).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def imports(name: str, path: Path, known: dict[str, Path]) -> set[str]:
    """The project modules `name` imports, resolved to module names."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: `from .x import y` inside package p is p.x
                parts = package.split(".")[:len(package.split(".")) - node.level + 1]
                base = ".".join(parts + ([base] if base else []))
            # `from pkg import mod` imports the module pkg.mod; `from mod import name` the module mod
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names]
        else:
            continue
        for target in targets:
            while target and target not in known:  # `import a.b.c` of a name inside a module
                target = target.rpartition(".")[0]
            if target and target != name:
                found.add(target)
    return found


def graph() -> dict[str, set[str]]:
    known = modules()
    return {name: imports(name, path, known) for name, path in known.items()}


def test_the_walk_sees_the_project_imports():
    g = graph()
    assert "models.world_model" in g["models.bundle"]
    assert "models.normalize" in g["models.world_model"]  # relative import
    assert "models.bundle" in g["training.train_narrator"]


def test_no_import_circle():
    g = graph()
    state: dict[str, str] = {}
    stack: list[str] = []
    circles = []

    def visit(node: str) -> None:
        state[node] = "open"
        stack.append(node)
        for nxt in sorted(g[node]):
            if state.get(nxt) == "open":
                circles.append(stack[stack.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = "done"

    for node in sorted(g):
        if node not in state:
            visit(node)
    assert circles == [], "import circles: " + "; ".join(" -> ".join(c) for c in circles)


def test_models_import_no_upper_layer():
    bad = [f"{name} -> {dep}" for name, deps in graph().items() for dep in deps
           if dep.split(".")[0] in FORBIDDEN.get(name.split(".")[0], set())]
    assert bad == []


def test_registered_verifier_kinds_live_in_models():
    from models.verifiers import KINDS

    assert all(target.split(".")[0] == "models" for target in KINDS.values()), KINDS
