"""docs/deployment.md stays true to the code: its YAML and Python parse, every FOREWARN_* variable it
names is a real setting, the Kubernetes section names files and overlays that exist, its bundle volume
patch renders into a valid Deployment, its capacity table is `bench/load.py --capacity`'s numbers, and the TLS compose
override matches the ports of docker/zenoh/router-tls.json5."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import yaml

from tests.deploy.test_k8s import K8S, find, kustomize, merge, replica, replica_environment, validate

REPO = Path(__file__).resolve().parents[2]
DOC = (REPO / "docs" / "deployment.md").read_text()
DOCKER = REPO / "docker"


def blocks(lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", DOC, flags=re.S)


def test_code_blocks_parse():
    assert len(blocks("yaml")) >= 2 and len(blocks("python")) >= 2
    for block in blocks("yaml"):
        list(yaml.safe_load_all(block))
    for i, block in enumerate(blocks("python")):
        compile(block, f"docs/deployment.md python block {i}", "exec")


def test_every_forewarn_variable_named_is_a_setting_or_a_deployment_variable():
    from service.settings import Settings

    settings = {f"FOREWARN_{name.upper()}" for name in Settings.model_fields}
    compose_vars = set(re.findall(r"\$\{(\w+)", (DOCKER / "compose.yaml").read_text()))
    script_vars = set(re.findall(r'environ\.get\("(\w+)"', (DOCKER / "healthcheck.py").read_text()))
    named = set(re.findall(r"\bFOREWARN_[A-Z0-9_]+", DOC))
    assert named - settings - compose_vars - script_vars == set()


def kubernetes_section() -> str:
    return DOC.split("## 4. Kubernetes", 1)[1].split("\n## ", 1)[0]


def test_kubernetes_section_names_files_and_overlays_that_exist():
    section = kubernetes_section()
    files = set(re.findall(r"`((?:base|overlays|prometheus-adapter)/[\w./-]+)`", section))
    assert len(files) >= 10
    for name in files:
        assert (K8S / name).exists(), f"docs/deployment.md names deploy/k8s/{name}, which is missing"
    assert re.search(r"kubectl -n \w+ apply -k deploy/k8s/overlays/", section)
    overlays = set(re.findall(r"deploy/k8s/overlays/\w+", section))
    assert overlays == {"deploy/k8s/overlays/cpu", "deploy/k8s/overlays/gpu"}
    assert all((REPO / o / "kustomization.yaml").is_file() for o in overlays)


def test_kubernetes_bundle_volume_patch_serves_the_bundle_from_the_volume():
    (patch,) = [yaml.safe_load(b) for b in blocks("yaml") if "persistentVolumeClaim" in b]
    docs = kustomize(K8S / "overlays/cpu")
    deployment = merge(find(docs, "Deployment", "forewarn"), patch)
    validate(deployment)
    docs = [deployment if d["kind"] == "Deployment" and d["metadata"]["name"] == "forewarn" else d for d in docs]
    env, _ = replica_environment(docs)
    _, container = replica(docs)
    (mount,) = container["volumeMounts"]
    assert Path(env["FOREWARN_BUNDLE"]).is_relative_to(mount["mountPath"]) and mount["readOnly"]


def test_kubernetes_capacity_table_is_bench_load_capacity_run():
    """Each row: a level of `bench/load.py --capacity`, and robots = decisions/s x T where p95 <= T."""
    measured = json.loads((REPO / "bench/results/capacity_cup.json").read_text())
    section = kubernetes_section()
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
            for line in section.splitlines() if re.match(r"\| \d+ \|", line)}
    assert set(rows) == {str(level["clients"]) for level in measured["levels"]}
    for level in measured["levels"]:
        assert level["problems"] == [] and set(level["statuses"]) == {"200"}
        rate, lat = level["decisions_per_s"], level["latency_ms"]
        p50, p95 = lat["p50"] / 1000, lat["p95"] / 1000
        robots = " / ".join(str(math.floor(rate * period)) if p95 <= period else "-" for period in (1, 2, 5))
        assert rows[str(level["clients"])] == [f"{rate:.2f}", f"{p50:.2f} / {p95:.2f}", f"{level['mean_batch']:.1f}",
                                               robots]
    levels = ",".join(str(level["clients"]) for level in measured["levels"])
    assert f"python -m bench.load --bundle {measured['bundle']} --capacity {levels} --duration " \
           f"{measured['duration_s']:g}" in section
    assert f"in {measured['cold_start_s']:.1f} s" in section


def test_tls_compose_override_matches_the_secure_router_config():
    import zenoh

    override = next(yaml.safe_load(b) for b in blocks("yaml") if "router-tls.json5" in b)
    base = yaml.safe_load((DOCKER / "compose.yaml").read_text())["services"]
    cfg_path = override["services"]["zenoh"]["command"][-1]
    (local,) = [v.split(":")[0] for v in override["services"]["zenoh"]["volumes"] if v.split(":")[1] == cfg_path]
    cfg = zenoh.Config.from_file(str(DOCKER / local))
    endpoints = {e.split("/")[0]: int(e.rsplit(":", 1)[1]) for e in json.loads(cfg.get_json("listen/endpoints"))}
    # the host publishes only the TLS port; replicas use the internal TCP one
    assert base["zenoh"]["ports"] == [f"{endpoints['tls']}:{endpoints['tls']}"]
    assert json.loads(override["services"]["forewarn"]["environment"]["FOREWARN_ZENOH_CONNECT"]) == [
        f"tcp/zenoh:{endpoints['tcp']}"]
    tls_dir = json.loads(cfg.get_json("transport/link/tls/root_ca_certificate")).rsplit("/", 1)[0]
    assert any(v.split(":")[1] == tls_dir for v in override["services"]["zenoh"]["volumes"])
