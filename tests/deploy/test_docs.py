"""docs/deployment.md stays true to the code: its YAML and Python parse, every FOREWARN_* variable it
names is a real setting, the Kubernetes probes call real routes, and the TLS compose override matches the
ports of docker/zenoh/router-tls.json5."""

from __future__ import annotations

import json
import re
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[2]
DOC = (REPO / "docs" / "deployment.md").read_text()
DOCKER = REPO / "docker"


def blocks(lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", DOC, flags=re.S)


def manifests() -> dict[str, dict]:
    docs = [d for block in blocks("yaml") for d in yaml.safe_load_all(block) if d and "kind" in d]
    return {d["kind"]: d for d in docs}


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
    for env in manifests()["Deployment"]["spec"]["template"]["spec"]["containers"][0]["env"]:
        assert env["name"] in settings, env["name"]


def test_kubernetes_manifest_probes_ports_and_user_match_the_service_and_image():
    from service.app import create_app
    from service.settings import Settings

    routes = {r.path for r in create_app(Settings(zenoh=False)).routes}
    pod = manifests()["Deployment"]["spec"]["template"]["spec"]
    (container,) = pod["containers"]
    ports = {p["name"]: p["containerPort"] for p in container["ports"]}
    assert ports["http"] == Settings.model_fields["port"].default
    for probe, path in (("startupProbe", "/readyz"), ("readinessProbe", "/readyz"), ("livenessProbe", "/healthz")):
        assert container[probe]["httpGet"] == {"path": path, "port": "http"} and path in routes
    annotations = manifests()["Deployment"]["spec"]["template"]["metadata"]["annotations"]
    assert annotations["prometheus.io/path"] in routes and int(annotations["prometheus.io/port"]) == ports["http"]
    assert pod["terminationGracePeriodSeconds"] > Settings.model_fields["drain_timeout_s"].default
    uid = re.search(r"useradd --uid (\d+)", (DOCKER / "Dockerfile").read_text()).group(1)
    assert pod["securityContext"]["runAsUser"] == int(uid)
    (mount,) = container["volumeMounts"]
    assert mount["mountPath"] == "/bundles"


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
