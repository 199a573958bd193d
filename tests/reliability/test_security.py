"""Security: the API key is required when set (HTTP and zenoh) and compared in constant time; a
tampered bundle is refused at load; nothing in the tree unpickles; zenoh runs over (mutual) TLS and
refuses peers that do not present the right certificates."""

from __future__ import annotations

import ast
import json
import shutil
import time
from pathlib import Path

import httpx
import pytest
import zenoh
from forewarn_client import Client
from forewarn_wire import codec

from bench.harness import ServerProcess, free_port
from tests.reliability.conftest import API_KEY, AUTH, REPO

pytestmark = pytest.mark.timeout(120)

# ---------------------------------------------------------------- API key

WRONG_KEYS = {
    "no header": {},
    "same length, wrong": {"Authorization": "Bearer " + "x" * len(API_KEY)},
    "a prefix of the key": {"Authorization": "Bearer " + API_KEY[:-1]},
    "the key and more": {"Authorization": "Bearer " + API_KEY + "0"},
    "another scheme": {"Authorization": "Basic " + API_KEY},
    "the key without a scheme": {"Authorization": API_KEY},
    "non-ASCII bytes": {"Authorization": "Bearer \u00e9\u00e9".encode("latin-1")},
}


@pytest.mark.parametrize("headers", WRONG_KEYS.values(), ids=WRONG_KEYS.keys())
@pytest.mark.parametrize("method, path", [("POST", "/steer"), ("POST", "/verify"), ("GET", "/info"),
                                          ("GET", "/stats")])
def test_without_the_right_key_every_protected_endpoint_answers_401(server, bodies, headers, method, path):
    body = codec.encode_msgpack(bodies["verify_text"]) if method == "POST" else None
    r = httpx.request(method, f"{server.url}{path}", content=body, timeout=10,
                      headers={"Content-Type": codec.MSGPACK, **headers})
    assert r.status_code == 401 and r.headers["www-authenticate"].startswith("Bearer")
    assert r.json()["type"].endswith("unauthorized") and API_KEY not in r.text


def test_with_the_key_the_same_requests_pass_and_health_stays_open(server, bodies):
    r = httpx.post(f"{server.url}/verify", content=codec.encode_msgpack(bodies["verify_text"]), timeout=30,
                   headers={"Content-Type": codec.MSGPACK, **AUTH})
    assert r.status_code == 200 and len(codec.decode_msgpack(r.content)["results"]) == 2
    assert httpx.get(f"{server.url}/info", headers=AUTH, timeout=10).json()["auth"] == "bearer"
    for path in ("/healthz", "/readyz", "/metrics"):  # for orchestrators and Prometheus; they carry no data
        assert httpx.get(f"{server.url}{path}", timeout=10).status_code == 200


@pytest.mark.parametrize("attachment", [None, b"Bearer wrong", ("Bearer " + API_KEY[:-1]).encode()])
def test_zenoh_queries_without_the_right_key_get_401(zsession, bodies, attachment):
    replies = list(zsession.get("forewarn/rel-main/verify", payload=codec.encode_msgpack(bodies["verify_text"]),
                                timeout=10, attachment=attachment))
    assert len(replies) == 1 and replies[0].ok is None
    assert json.loads(replies[0].err.payload.to_bytes())["status"] == 401


def _key_comparisons(path: Path) -> tuple[list[str], int]:
    """In a module: the ==/!= comparisons that touch the API key, and the hmac.compare_digest calls."""
    tree = ast.parse(path.read_text())
    naive, digests = [], 0
    for node in ast.walk(tree):
        if isinstance(node, ast.Compare) and any(isinstance(op, ast.Eq | ast.NotEq) for op in node.ops):
            text = ast.unparse(node)
            if "api_key" in text or "get_secret_value" in text:
                naive.append(f"{path.name}:{node.lineno}: {text}")
        if isinstance(node, ast.Call) and ast.unparse(node.func).endswith("compare_digest"):
            digests += "get_secret_value" in ast.unparse(node)
    return naive, digests


@pytest.mark.parametrize("module", ["service/app.py", "service/zenoh_bridge.py", "service/gates.py"])
def test_the_key_is_compared_in_constant_time(module):
    naive, digests = _key_comparisons(REPO / module)
    assert not naive, naive
    if module == "service/gates.py":  # the one check both transports call
        assert digests >= 1, f"{module}: no hmac.compare_digest against the configured key"
    else:
        assert "gates.check_api_key(" in (REPO / module).read_text(), f"{module} does not check the key via gates"


# ---------------------------------------------------------------- bundle integrity


def test_a_tampered_bundle_is_refused_and_never_served(bundle_dir, tmp_path, logs):
    tampered = shutil.copytree(bundle_dir, tmp_path / "tampered")
    weights = tampered / "world_model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0x01  # one bit in the last weight
    weights.write_bytes(bytes(data))
    srv = ServerProcess(tampered, server_id="rel-tampered", log_dir=logs).start()
    try:
        end, ready = time.monotonic() + 90, False
        while srv.proc.poll() is None and time.monotonic() < end:
            try:
                ready |= httpx.get(f"{srv.url}/readyz", timeout=2).status_code == 200
            except httpx.TransportError:
                pass
            time.sleep(0.2)
        assert srv.proc.poll() == 1, "forewarn serve kept running on a tampered bundle"
        assert not ready
        assert "world_model.safetensors was changed (sha256 differs" in srv.log()
    finally:
        srv.stop()


# ---------------------------------------------------------------- nothing unpickles

SCANNED = ("models", "service", "sim", "clients", "bench", "tests", "docker")
UNSAFE_MODULES = {"pickle", "cPickle", "_pickle", "dill", "cloudpickle", "joblib", "shelve", "marshal"}


def _keyword(call: ast.Call, name: str):
    return next((k.value for k in call.keywords if k.arg == name), None)


def _is_true(node) -> bool:
    return isinstance(node, ast.Constant) and node.value is True


def _aliases(tree: ast.AST, module: str) -> tuple[set[str], set[str]]:
    """Names a module is bound to (import torch as t -> t) and names bound to its `load`."""
    modules, loads = {module}, set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            modules |= {a.asname for a in node.names if a.name == module and a.asname}
        elif isinstance(node, ast.ImportFrom) and node.module == module:
            loads |= {a.asname or a.name for a in node.names if a.name == "load"}
    return modules, loads


def unsafe_loads(source: str, name: str = "<snippet>") -> list[str]:
    """Imports of pickle-like modules and calls that unpickle: torch.load without weights_only=True,
    numpy.load with allow_pickle=True, pandas.read_pickle, yaml.load without a safe loader."""
    tree, found = ast.parse(source), []
    torch_mods, torch_loads = _aliases(tree, "torch")
    numpy_mods, _ = _aliases(tree, "numpy")
    yaml_mods, _ = _aliases(tree, "yaml")
    for node in ast.walk(tree):
        where = f"{name}:{getattr(node, 'lineno', 0)}"
        if isinstance(node, ast.Import | ast.ImportFrom):
            modules = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
            found += [f"{where}: imports {m}" for m in modules if m.split(".")[0] in UNSAFE_MODULES]
        if not isinstance(node, ast.Call):
            continue
        func = ast.unparse(node.func)
        owner, _, attr = func.rpartition(".")
        if (attr == "load" and owner in torch_mods) or (not owner and func in torch_loads):
            if not _is_true(_keyword(node, "weights_only")):
                found.append(f"{where}: {func} without weights_only=True")
        elif attr == "load" and owner in numpy_mods | {"np"} and _is_true(_keyword(node, "allow_pickle")):
            found.append(f"{where}: {func}(allow_pickle=True)")
        elif attr in ("read_pickle", "unsafe_load", "full_load"):
            found.append(f"{where}: {func}")
        elif attr == "load" and owner in yaml_mods:
            loader = _keyword(node, "Loader") or (node.args[1] if len(node.args) > 1 else None)
            if loader is None or "Safe" not in ast.unparse(loader):
                found.append(f"{where}: {func} without a safe loader")
    return found


@pytest.mark.parametrize("snippet", [
    "import " + "pickle", "from " + "pickle import loads", "import joblib.numpy_pickle", "import torch\ntorch.load(f)",
    "import torch\ntorch.load(f, weights_only=False)", "from torch import load\nload(f)",
    "import numpy as np\nnp.load(f, allow_pickle=True)", "import pandas as pd\npd.read_pickle(f)",
    "import yaml\nyaml.load(f)", "import yaml\nyaml.unsafe_load(f)",
])
def test_the_scanner_finds_each_kind_of_unpickling(snippet):
    assert unsafe_loads(snippet), snippet


def test_the_scanner_accepts_safe_loading():
    assert unsafe_loads("import torch\ntorch.load(f, weights_only=True)\nimport yaml\nyaml.safe_load(f)\n"
                        "yaml.load(f, Loader=yaml.SafeLoader)\nimport numpy as np\nnp.load(f)\njson.load(f)") == []


def test_nothing_in_the_tree_unpickles():
    files = [f for top in SCANNED for f in (REPO / top).rglob("*.py") if ".venv" not in f.parts]
    assert len(files) > 50
    found = [hit for f in files for hit in unsafe_loads(f.read_text(), str(f.relative_to(REPO)))]
    assert not found, found


# ---------------------------------------------------------------- zenoh over TLS


def _tls_config(certs: Path, *, mode: str, ca: str = "ca", cert: str | None = None, listen=(), connect=(),
                mtls: bool = False) -> zenoh.Config:
    tls = {"root_ca_certificate": str(certs / f"{ca}.pem"), "enable_mtls": mtls}
    if cert is not None:
        side = "listen" if listen else "connect"
        tls |= {f"{side}_certificate": str(certs / f"{cert}.pem"), f"{side}_private_key": str(certs / f"{cert}.key")}
    cfg = zenoh.Config()
    for key, value in {"mode": mode, "scouting/multicast/enabled": False, "listen/endpoints": list(listen),
                       "connect/endpoints": list(connect), "transport/link/tls": tls}.items():
        cfg.insert_json5(key, json.dumps(value))
    return cfg


def test_robots_steer_over_mutual_tls_and_wrong_certificates_are_refused(server, bodies, tls_certs):
    """A zenoh router terminates mutual TLS in front of the (plain-TCP) service: a robot whose
    certificate the CA signed steers through it; one with another CA's certificate, one without a
    certificate, one that does not trust the router's CA, and one speaking plain TCP all fail."""
    port = free_port()
    router = zenoh.open(_tls_config(tls_certs, mode="router", cert="router", listen=[f"tls/127.0.0.1:{port}"],
                                    connect=[server.zenoh_endpoint], mtls=True))
    try:
        endpoint = [f"tls/localhost:{port}"]
        robot = zenoh.open(_tls_config(tls_certs, mode="client", cert="robot", connect=endpoint, mtls=True))
        with Client.zenoh(session=robot, server_id="rel-main", api_key=API_KEY, timeout_s=30) as client:
            body = bodies["steer"]
            assert len(client.steer(body["task"], body["observation"], body["plans"], k=2)["candidates"]) == 2
        robot.close()
        refused = {"a certificate from another CA": dict(cert="rogue", mtls=True),
                   "no client certificate": dict(mtls=False),
                   "a robot that does not trust the router's CA": dict(cert="robot", ca="rogue-ca", mtls=True)}
        for why, kwargs in refused.items():
            with pytest.raises(zenoh.ZError):
                zenoh.open(_tls_config(tls_certs, mode="client", connect=endpoint, **kwargs)).close()
                pytest.fail(f"connected with {why}")
        plain = zenoh.Config()
        plain.insert_json5("mode", '"client"')
        plain.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        with pytest.raises(zenoh.ZError):
            zenoh.open(plain).close()
    finally:
        router.close()
