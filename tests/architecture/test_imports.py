"""The house rules, read from the imports (with ast, function-level ones included, so a lazy import
cannot hide a dependency):
- layers: models (what a server loads) <- training <- sim, and models <- service; cli, the command
  line, sits above them all and nothing imports it; no import circle among modules or packages;
- one wire codec (forewarn_wire) that the server and the client both import; the service uses the
  client package only where it is itself a client of a FOREWARN server (the openpi proxy);
- the engine only queues and batches; HTTP (app) and zenoh (zenoh_bridge) are transports side by
  side, neither importing the other;
- the request contract (service.contract) is where both the runtime checks and the OpenAPI schema come
  from."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
CLIENTS = REPO / "clients" / "python"
PACKAGES = {"models": REPO, "training": REPO, "service": REPO, "sim": REPO, "cli": REPO,
            "forewarn_wire": CLIENTS, "forewarn_client": CLIENTS}
# package -> the project packages it may import
ALLOWED = {
    "forewarn_wire": set(),
    "forewarn_client": {"forewarn_wire"},
    "models": set(),
    "training": {"models", "forewarn_client"},
    "sim": {"models", "training", "forewarn_client"},
    "service": {"models", "forewarn_wire", "forewarn_client"},
    "cli": {"models", "training", "sim", "service"},
}


def modules() -> dict[str, Path]:
    out = {}
    for pkg, root in PACKAGES.items():
        for path in (root / pkg).rglob("*.py"):
            parts = path.relative_to(root).with_suffix("").parts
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
    found = cycles(graph())
    assert found == [], "import circles: " + "; ".join(" -> ".join(c) for c in found)


def package_graph() -> dict[str, set[str]]:
    out: dict[str, set[str]] = {pkg: set() for pkg in PACKAGES}
    for name, deps in graph().items():
        out[name.split(".")[0]] |= {d.split(".")[0] for d in deps} - {name.split(".")[0]}
    return out


def cycles(g: dict[str, set[str]]) -> list[list[str]]:
    state: dict[str, str] = {}
    stack: list[str] = []
    found = []

    def visit(node: str) -> None:
        state[node] = "open"
        stack.append(node)
        for nxt in sorted(g[node]):
            if state.get(nxt) == "open":
                found.append(stack[stack.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = "done"

    for node in sorted(g):
        if node not in state:
            visit(node)
    return found


def test_the_cycle_finder_finds_a_package_cycle():
    assert cycles({"sim": {"training"}, "training": {"sim"}, "models": set()}) == [["sim", "training", "sim"]]


def test_no_package_cycle():
    found = cycles(package_graph())
    assert found == [], "package cycles: " + "; ".join(" -> ".join(c) for c in found)


def test_each_package_imports_only_the_layers_below_it():
    bad = [f"{name} -> {dep}" for name, deps in graph().items() for dep in deps
           if dep.split(".")[0] != name.split(".")[0] and dep.split(".")[0] not in ALLOWED[name.split(".")[0]]]
    assert bad == []


def test_the_service_is_a_client_only_in_the_openpi_proxy():
    bad = [f"{name} -> {dep}" for name, deps in graph().items() for dep in deps
           if name.startswith("service.") and not name.startswith("service.openpi")
           and dep.startswith("forewarn_client")]
    assert bad == []


def test_the_engine_only_queues_and_batches():
    """It hands a batch to the pipeline and the answers back: no answer documents, no transports."""
    assert graph()["service.engine"] <= {"service.errors", "service.metrics", "service.pipeline", "service.settings"}


def test_http_and_zenoh_are_transports_side_by_side():
    g = graph()
    assert "service.zenoh_bridge" not in g["service.app"] and "service.app" not in g["service.zenoh_bridge"]
    assert {"service.app", "service.zenoh_bridge"} <= g["service.server"]  # composed there
    assert "service.gates" in g["service.app"] & g["service.zenoh_bridge"]  # through the same gates


def test_the_request_contract_feeds_both_the_checks_and_the_schema():
    g = graph()
    assert "service.contract" in g["service.app"]  # the OpenAPI schema is narrowed by contract.narrow
    assert "service.contract" in g["service.gates"]  # every transport's requests are checked by it
    assert not (REPO / "service" / "spec.py").exists() and not (REPO / "service" / "request_schema.py").exists()


def test_registered_verifier_kinds_live_in_models():
    from models.verifiers import KINDS

    assert all(target.split(".")[0] == "models" for target in KINDS.values()), KINDS
