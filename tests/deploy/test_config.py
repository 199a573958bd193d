"""The deployment files in docker/ (no Docker engine runs here, so they are checked as data): the images
run the Makefile's install commands, compose wires replicas, router, Prometheus and Grafana together
through paths and ports that exist, and every PromQL expression (Grafana panels, alert rules) names
metrics and labels that the running service really exports on /metrics."""

from __future__ import annotations

import json
import re
import shlex
import subprocess
import sys
import time
from importlib.metadata import version
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
DOCKER = REPO / "docker"
DOCKERFILES = (DOCKER / "Dockerfile", DOCKER / "Dockerfile.cuda")
COMPOSE = yaml.safe_load((DOCKER / "compose.yaml").read_text())
SERVICES = COMPOSE["services"]
DASHBOARD = json.loads((DOCKER / "grafana" / "dashboards" / "forewarn.json").read_text())


def interpolate(value: str) -> str:
    """Compose's ${VAR:-default} / ${VAR} with nothing set: what a plain `docker compose up` uses."""
    return re.sub(r"\$\{(\w+)(?::?-([^}]*))?\}", lambda m: m.group(2) or "", value)


def bind_mounts(service: str) -> list[tuple[Path, str]]:
    """(host path, container path) of a compose service's bind mounts (named volumes left out)."""
    out = []
    for spec in SERVICES[service].get("volumes", []):
        src, dst = interpolate(spec).split(":")[:2]
        if src.startswith((".", "/")):
            out.append(((DOCKER / src).resolve(), dst))
    return out


def host_path(service: str, container_path: str) -> Path:
    """The file on this machine that a container path of `service` shows, through its bind mounts."""
    for src, dst in bind_mounts(service):
        if container_path == dst or container_path.startswith(dst.rstrip("/") + "/"):
            return src / Path(container_path).relative_to(dst)
    raise AssertionError(f"{container_path} is not inside any bind mount of compose service {service!r}")


# ------------------------------------------------------------------ images


def dockerfile_instructions(path: Path) -> list[tuple[str, str]]:
    text = re.sub(r"\\\n", " ", path.read_text())
    return [(line.split(None, 1)[0].upper(), line.split(None, 1)[1].strip()) for line in text.splitlines()
            if line.strip() and not line.lstrip().startswith("#")]


def pip_commands(lines: list[str]) -> list[list[str]]:
    """`pip install` commands with the interpreter and leading VAR=value assignments taken off."""
    out = []
    for line in lines:
        if "pip install" in line and not line.startswith("#"):
            words = shlex.split(line)
            out.append(words[words.index("pip"):])
    return out


def makefile_install_commands() -> list[list[str]]:
    recipe, inside = [], False
    for line in (REPO / "Makefile").read_text().splitlines():
        if line.startswith("$(STAMP):"):
            inside = True
        elif inside and not line.startswith("\t"):
            break
        elif inside:
            recipe.append(line.strip())
    # the image leaves out the dev extras (test tools)
    return [[w.removesuffix("[dev]") for w in cmd] for cmd in pip_commands(recipe)]


@pytest.mark.parametrize("dockerfile", DOCKERFILES, ids=lambda p: p.name)
def test_dockerfile_runs_the_makefile_install_commands(dockerfile):
    steps = dockerfile_instructions(dockerfile)
    runs = [arg for op, arg in steps if op == "RUN"]
    assert pip_commands(runs) == makefile_install_commands()


@pytest.mark.parametrize("dockerfile", DOCKERFILES, ids=lambda p: p.name)
def test_dockerfile_runs_as_non_root_with_a_readiness_healthcheck_and_the_default_bundle(dockerfile):
    from service.settings import REPO_ROOT, Settings

    steps = dockerfile_instructions(dockerfile)
    ops = [op for op, _ in steps]
    users = [arg for op, arg in steps if op == "USER"]
    assert users and users[-1] not in ("root", "0"), "the server must not run as root"
    assert ops.index("USER") < ops.index("CMD")
    health = next(arg for op, arg in steps if op == "HEALTHCHECK")
    script = json.loads(health.split("CMD", 1)[1])
    copied = {dst: src for op, arg in steps if op == "COPY" for src, dst in [arg.split()[-2:]]}
    assert (REPO / copied[script[-1]]).name == "healthcheck.py"
    assert json.loads(next(arg for op, arg in steps if op == "CMD")) == ["forewarn", "serve"]
    assert "/bundles" in json.loads(next(arg for op, arg in steps if op == "VOLUME"))
    env = dict(shlex.split(w)[0].split("=", 1) for op, arg in steps if op == "ENV" for w in shlex.split(arg))
    # the baked-in default bundle is where Settings looks for it, relative to the source tree in /app
    default = Settings.model_fields["bundle"].default.relative_to(REPO_ROOT)
    assert env["FOREWARN_BUNDLE"] == f"/app/{default.as_posix()}"
    assert copied.get("bundles") == default.parts[0]
    assert next(arg for op, arg in steps if op == "WORKDIR") == "/app"
    assert env["FOREWARN_PORT"] in next(arg for op, arg in steps if op == "EXPOSE").split()


@pytest.mark.parametrize("dockerfile", DOCKERFILES, ids=lambda p: p.name)
def test_dockerignore_lets_through_what_the_image_copies(dockerfile):
    ignore = Path(f"{dockerfile}.dockerignore").read_text().splitlines()
    assert ignore == (DOCKER / "Dockerfile.dockerignore").read_text().splitlines()  # one policy for both
    allowed = {line[1:] for line in ignore if line.startswith("!")}
    for op, arg in dockerfile_instructions(dockerfile):
        if op == "COPY":
            for src in arg.split()[:-1]:
                assert src in allowed, f"{src} is copied but excluded by {dockerfile.name}.dockerignore"
                assert src == "bundles" or (REPO / src).exists(), f"COPY source {src} is missing"


def test_healthcheck_script_passes_only_on_a_ready_200(live_service, pick_port):
    script = [sys.executable, str(DOCKER / "healthcheck.py")]
    ok = subprocess.run(script, env={"FOREWARN_PORT": str(live_service.port)}, capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    missing = subprocess.run(script, env={"FOREWARN_HEALTHCHECK_URL": f"{live_service.url}/no-such-path"},
                             capture_output=True, text=True)
    assert missing.returncode == 1 and "404" in missing.stderr
    down = subprocess.run(script, env={"FOREWARN_PORT": str(pick_port())}, capture_output=True, text=True)
    assert down.returncode == 1 and "not ready" in down.stderr


# ------------------------------------------------------------------ compose


def test_compose_runs_two_replicas_a_zenoh_router_prometheus_and_grafana():
    assert set(SERVICES) == {"forewarn", "zenoh", "prometheus", "grafana"}
    svc = SERVICES["forewarn"]
    assert svc["deploy"]["replicas"] == 2
    assert (DOCKER / svc["build"]["context"] / svc["build"]["dockerfile"]).resolve() == DOCKER / "Dockerfile"
    # one host port per replica, each onto the port the server listens on
    (published,) = svc["ports"]
    hosts, container = published.rsplit(":", 1)
    first, _, last = hosts.partition("-")
    assert int(last or first) - int(first) + 1 == svc["deploy"]["replicas"]
    assert container == svc["environment"]["FOREWARN_PORT"]
    assert svc["healthcheck"]["test"] == ["CMD", "python", "/usr/local/bin/forewarn-healthcheck"]
    assert svc["stop_grace_period"].endswith("s")
    # the zenoh router image matches the zenoh version the service is built with
    image, tag = SERVICES["zenoh"]["image"].split(":")
    assert image == "eclipse/zenoh" and tag == version("eclipse-zenoh")
    assert "7447:7447" in SERVICES["zenoh"]["ports"]
    assert "9090:9090" in SERVICES["prometheus"]["ports"] and "3000:3000" in SERVICES["grafana"]["ports"]
    named = {spec.split(":")[0] for s in SERVICES.values() for spec in s.get("volumes", [])
             if not interpolate(spec).startswith((".", "/"))}
    assert named == set(COMPOSE["volumes"])
    for service in SERVICES:
        for src, _ in bind_mounts(service):
            assert src.exists() or src == REPO / "bundles", f"{service}: bind mount source {src} is missing"


def test_compose_replica_environment_is_accepted_by_the_service_settings(monkeypatch):
    from service.settings import Settings

    env = {k: interpolate(str(v)) for k, v in SERVICES["forewarn"]["environment"].items()}
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    s = Settings()
    assert s.zenoh and s.zenoh_mode == "client" and s.zenoh_listen == [] and not s.zenoh_multicast_scouting
    assert str(s.bundle) == "/app/bundles/cup" and s.port == 8000
    # the replicas connect to the router service on the port its config listens on
    router_port = zenoh_router_listen_port()
    assert s.zenoh_connect == [f"tcp/zenoh:{router_port}"]
    assert f"{router_port}:{router_port}" in SERVICES["zenoh"]["ports"]


def zenoh_router_config(listen: list[str] | None = None):
    """docker/zenoh/router.json5, parsed by zenoh itself (the file the router container reads)."""
    import zenoh

    (path,) = [src for src, dst in bind_mounts("zenoh") if dst == SERVICES["zenoh"]["command"][-1]]
    cfg = zenoh.Config.from_file(str(path))
    if listen is not None:
        cfg.insert_json5("listen/endpoints", json.dumps(listen))
    return cfg


def zenoh_router_listen_port() -> int:
    cfg = zenoh_router_config()
    assert json.loads(cfg.get_json("mode")) == "router"
    (endpoint,) = json.loads(cfg.get_json("listen/endpoints"))
    return int(endpoint.rsplit(":", 1)[1])


def test_a_replica_configured_as_in_compose_serves_robots_through_the_router(start_service, pick_port, monkeypatch):
    """The compose topology on loopback: a router opened from router.json5, a replica with the compose
    environment (endpoints pointed at loopback), and a robot client that finds it through the router."""
    import zenoh
    from forewarn_client import Client

    router_endpoint = f"tcp/127.0.0.1:{pick_port()}"
    router = zenoh.open(zenoh_router_config(listen=[router_endpoint]))
    for key, value in SERVICES["forewarn"]["environment"].items():
        monkeypatch.setenv(key, interpolate(str(value)))
    replica = None
    try:
        replica = start_service(zenoh_connect=[router_endpoint])
        for _ in range(100):  # /readyz turns ready with the engine; the bridge opens right after
            status = replica.client.get("/readyz").json()["zenoh"]
            if status["state"] == "open" and status.get("routers"):
                break
            time.sleep(0.05)
        assert status["mode"] == "client" and status["state"] == "open" and status["routers"] == 1
        with Client.zenoh([router_endpoint], mode="client", timeout_s=60) as robot:
            answer = robot.steer(**replica.steer_body("lift the cup", n=6, k=2))
        assert answer["bundle"] == replica.info["bundle"]["id"] and 0 <= answer["chosen"] < 2
    finally:
        if replica is not None:
            replica.close()
        router.close()


# ------------------------------------------------------------------ PromQL against the real /metrics

PROMQL_FUNCTIONS = {"sum", "avg", "min", "max", "count", "rate", "increase", "irate", "histogram_quantile",
                    "max_over_time", "avg_over_time", "clamp_min", "label_values"}
PROMQL_KEYWORDS = {"by", "without", "on", "ignoring", "group_left", "group_right", "bool", "and", "or", "unless"}
TARGET_LABELS = {"instance", "job"}  # added by Prometheus at scrape time
_MATCHER = re.compile(r'(\w+)\s*(=~|!~|!=|=)\s*"((?:[^"\\]|\\.)*)"')


def promql_parts(expr: str) -> dict:
    """The metric names, function names, grouping labels and label matchers of a PromQL expression
    (Grafana's $variables allowed)."""
    matchers = [m for block in re.findall(r"\{([^}]*)\}", expr) for m in _MATCHER.findall(block)]
    rest = re.sub(r"\{[^}]*\}|\[[^\]]*\]", " ", expr)
    grouping = {w for g in re.findall(r"\b(?:by|without)\s*\(([^)]*)\)", rest) for w in re.findall(r"\w+", g)}
    rest = re.sub(r"\b(?:by|without)\s*\([^)]*\)", " ", rest)
    calls, names = set(), set()
    for m in re.finditer(r"(?<![\w.$])[A-Za-z_:][\w:]*", rest):  # identifiers, not digits or $variables
        is_call = rest[m.end():].lstrip().startswith("(")
        (calls if is_call else names).add(m.group())
    names -= PROMQL_KEYWORDS
    ranged = set(re.findall(r"\b(?:rate|increase|irate)\s*\(\s*([A-Za-z_:][\w:]*)", expr))
    return {"metrics": names, "functions": calls, "grouping": grouping, "matchers": matchers, "ranged": ranged}


def check_promql(expr: str, families: dict, where: str) -> None:
    samples = {s.name: s for f in families.values() for s in f.samples}
    kinds = {s.name: f.type for f in families.values() for s in f.samples}
    for f in families.values():  # families without samples yet still name their series
        for suffix in {"histogram": ("_bucket", "_sum", "_count"), "counter": ("",), "gauge": ("",)}.get(f.type, ()):
            kinds.setdefault(f.name + suffix if f.type != "counter" else f.name + "_total", f.type)
    labels = {k for s in samples.values() for k in s.labels} | TARGET_LABELS
    values: dict[str, set] = {}
    for f in families.values():
        for s in f.samples:
            for k, v in s.labels.items():
                values.setdefault(k, set()).add(v)
    parts = promql_parts(expr)
    assert parts["metrics"], f"{where}: no metric in {expr!r}"
    for name in parts["metrics"]:
        assert name in kinds, f"{where}: {name} is not exported by the service ({expr!r})"
    assert parts["functions"] <= PROMQL_FUNCTIONS, f"{where}: unknown function in {expr!r}"
    for name in parts["ranged"]:  # rate() and friends only make sense on counters and histogram series
        assert kinds[name] in ("counter", "histogram"), f"{where}: rate over the gauge {name}"
    if "histogram_quantile" in parts["functions"]:
        assert "le" in parts["grouping"] and any(n.endswith("_bucket") for n in parts["metrics"]), where
    for label in parts["grouping"] | {m[0] for m in parts["matchers"]}:
        assert label in labels, f"{where}: label {label!r} is not on any exported series ({expr!r})"
    for label, op, value in parts["matchers"]:
        if "$" in value:
            continue
        if op in ("=", "!="):
            assert value in values.get(label, set()), f"{where}: no series has {label}={value!r}"
        else:
            re.compile(value)
            literals = value.split("|") if re.fullmatch(r"[\w/|-]+", value) else []
            for literal in literals:
                assert literal in values.get(label, set()), f"{where}: no series has {label}={literal!r}"


def dashboard_panels(panels: list) -> list:
    out = []
    for p in panels:
        out.append(p)
        out += dashboard_panels(p.get("panels", []))  # collapsed rows hold panels
    return out


def test_grafana_dashboard_queries_name_exported_metrics(exported_metrics):
    panels = dashboard_panels(DASHBOARD["panels"])
    exprs = [(f"panel {p['title']!r}", t["expr"]) for p in panels for t in p.get("targets", [])]
    for v in DASHBOARD["templating"]["list"]:  # Grafana's label_values(metric, label) -> the metric, grouped by label
        metric, label = re.fullmatch(r"label_values\((\w+),\s*(\w+)\)", v["query"]["query"]).groups()
        exprs.append((f"variable {v['name']}", f"max by ({label}) ({metric})"))
    assert len(exprs) >= 10
    for where, expr in exprs:
        check_promql(expr, exported_metrics, where)
    stages = [p for p in panels if "stage" in p["title"].lower() and p["type"] == "timeseries"]
    assert {t["legendFormat"] for p in stages for t in p["targets"]} == {"{{stage}}"}
    assert sorted(p["title"] for p in stages) == ["Stage latency p50", "Stage latency p95"]


def test_grafana_dashboard_is_well_formed():
    assert DASHBOARD["uid"] and DASHBOARD["title"] and DASHBOARD["schemaVersion"] >= 36
    panels = dashboard_panels(DASHBOARD["panels"])
    assert len({p["id"] for p in panels}) == len(panels), "panel ids must be unique"
    cells = set()
    for p in panels:
        g = p["gridPos"]
        assert g["x"] >= 0 and g["w"] > 0 and g["x"] + g["w"] <= 24 and g["h"] > 0, p["title"]
        mine = {(x, y) for x in range(g["x"], g["x"] + g["w"]) for y in range(g["y"], g["y"] + g["h"])}
        assert not mine & cells, f"panel {p['title']!r} overlaps another"
        cells |= mine
        refs = [t["refId"] for t in p.get("targets", [])]
        assert refs and len(set(refs)) == len(refs), p["title"]
    datasource = yaml.safe_load((DOCKER / "grafana/provisioning/datasources/prometheus.yaml").read_text())
    (ds,) = datasource["datasources"]
    used = {json.dumps(x["datasource"], sort_keys=True) for p in panels for x in [p, *p.get("targets", [])]}
    assert used == {json.dumps({"type": "prometheus", "uid": ds["uid"]}, sort_keys=True)}
    assert ds["type"] == "prometheus"
    assert ds["url"] == "http://prometheus:9090" and "9090:9090" in SERVICES["prometheus"]["ports"]


def test_grafana_provisioning_finds_the_dashboard_through_the_compose_mounts():
    providers = yaml.safe_load((DOCKER / "grafana/provisioning/dashboards/forewarn.yaml").read_text())["providers"]
    (provider,) = providers
    folder = host_path("grafana", provider["options"]["path"])
    assert (folder / "forewarn.json").is_file()
    home = SERVICES["grafana"]["environment"]["GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH"]
    assert json.loads(host_path("grafana", home).read_text())["uid"] == DASHBOARD["uid"]
    assert host_path("grafana", "/etc/grafana/provisioning/datasources/prometheus.yaml").is_file()


def test_prometheus_scrapes_every_replica_and_its_alerts_name_exported_metrics(exported_metrics):
    cfg = yaml.safe_load((DOCKER / "prometheus/prometheus.yml").read_text())
    args = SERVICES["prometheus"]["command"]
    assert host_path("prometheus", next(a.split("=", 1)[1] for a in args if a.startswith("--config.file="))).is_file()
    (job,) = cfg["scrape_configs"]
    assert job["metrics_path"] == "/metrics"
    (sd,) = job["dns_sd_configs"]  # one A record per compose replica
    assert sd["names"] == ["forewarn"] and sd["type"] == "A"
    assert str(sd["port"]) == SERVICES["forewarn"]["environment"]["FOREWARN_PORT"]
    files = [yaml.safe_load(host_path("prometheus", path).read_text()) for path in cfg["rule_files"]]
    rules = [r for doc in files for g in doc["groups"] for r in g["rules"]]
    assert len(rules) >= 3
    for rule in rules:
        check_promql(rule["expr"], exported_metrics, f"alert {rule['alert']}")
        assert rule["labels"]["severity"] in ("warning", "critical") and rule["annotations"]["summary"]


def test_promql_check_rejects_unknown_metrics_labels_and_values(exported_metrics):
    """The checker above is what keeps the dashboards honest: it must fail on typos."""
    check_promql('sum by (le, stage) (rate(forewarn_stage_seconds_bucket{stage="total"}[5m]))', exported_metrics, "ok")
    for bad in ('rate(forewarn_stage_second_bucket[5m])',  # misspelt metric
                'sum by (phase) (rate(forewarn_stage_seconds_bucket[5m]))',  # no such label
                'rate(forewarn_stage_seconds_bucket{stage="imagine"}[5m])',  # no such stage
                'rate(forewarn_queue_depth[5m])',  # rate over a gauge
                'histogram_quantile(0.9, sum by (stage) (rate(forewarn_stage_seconds_bucket[5m])))'):  # no le
        with pytest.raises(AssertionError):
            check_promql(bad, exported_metrics, "bad")


@pytest.mark.parametrize("dockerfile", DOCKERFILES, ids=lambda p: p.name)
def test_the_image_copies_every_package_the_project_installs(dockerfile):
    """`pip install -e .` in the image finds only what was copied: a package left out (the `forewarn`
    command's own, say) would install and then fail at its first import."""
    import tomllib

    include = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]["include"]
    copied = {src for op, arg in dockerfile_instructions(dockerfile) if op == "COPY" for src in arg.split()[:-1]}
    assert {pattern.rstrip("*") for pattern in include} <= copied
