"""deploy/k8s, checked without a cluster: the base and both overlays rendered as `kustomize build` renders
them (a renderer of the kustomize features they use, below), every object validated against the schemas
of Kubernetes 1.37 (kubernetes-validate) or, for the Prometheus Operator's ServiceMonitor, against the
schema stated here, and every probe path, port, setting, zenoh endpoint and metric name checked against
the service itself: its routes, its Settings, the images' Dockerfiles, the router config as zenoh parses
it, and the metrics a live replica exports on /metrics."""

from __future__ import annotations

import copy
import functools
import hashlib
import json
import os
import re
import shlex
from pathlib import Path

import jsonschema
import kubernetes_validate
import pytest
import yaml

from tests.deploy import test_config as compose_checks
from tests.deploy.test_config import check_promql, dockerfile_instructions

REPO = Path(__file__).resolve().parents[2]
K8S = REPO / "deploy" / "k8s"
KUBERNETES = "1.37"  # the minor whose schemas kubernetes-validate (pinned in pyproject.toml) ships
BUILDS = ("base", "overlays/cpu", "overlays/gpu")

# ------------------------------------------------------------------ kustomize, for the features used

KUSTOMIZATION_FIELDS = {"apiVersion", "kind", "resources", "patches", "images", "configMapGenerator"}
GENERATOR_FIELDS = {"name", "envs", "files", "options"}
# the strategic-merge keys of the pod spec lists a patch may touch; other lists are replaced whole
MERGE_KEYS = {"containers": "name", "initContainers": "name", "env": "name", "volumes": "name",
              "volumeMounts": "mountPath", "ports": "containerPort"}


def kustomize(root: Path) -> list[dict]:
    """`kustomize build root` (kustomize v5, api v0.21) for the fields in KUSTOMIZATION_FIELDS; any other
    field is an error, so an overlay cannot quietly use a feature rendered wrong here."""
    k = yaml.safe_load((root / "kustomization.yaml").read_text())
    assert set(k) <= KUSTOMIZATION_FIELDS, f"{root}: not rendered here: {set(k) - KUSTOMIZATION_FIELDS}"
    docs = []
    for entry in k.get("resources", []):
        path = root / entry
        docs += kustomize(path) if path.is_dir() else [d for d in yaml.safe_load_all(inside(root, entry).read_text())]
    renames = {}
    for generator in k.get("configMapGenerator", []):
        cm = config_map(root, generator)
        renames[generator["name"]] = cm["metadata"]["name"]
        docs.append(cm)
    for entry in k.get("patches", []):
        assert set(entry) == {"path"}, "patches: only strategic-merge files that name their target"
        patch = yaml.safe_load(inside(root, entry["path"]).read_text())
        assert patch["kind"] == "Deployment", "MERGE_KEYS covers pod specs only"
        (i,) = [i for i, d in enumerate(docs) if (d["kind"], d["metadata"]["name"]) == (patch["kind"],
                                                                                         patch["metadata"]["name"])]
        docs[i] = merge(docs[i], patch)
    for image in k.get("images", []):
        set_image(docs, **image)
    rename_config_maps(docs, renames)
    return docs


def inside(root: Path, relative: str) -> Path:
    """kustomize's default load restriction: files (symbolic links resolved) from the kustomization's own tree."""
    path = (root / relative).resolve()
    assert path.is_relative_to(root.resolve()), f"kustomize reads no file outside {root}: {relative}"
    return path


def config_map(root: Path, generator: dict) -> dict:
    options = generator.get("options", {})
    assert set(generator) <= GENERATOR_FIELDS and set(options) <= {"labels", "disableNameSuffixHash"}, generator
    data = {}
    for env_file in generator.get("envs", []):
        for line in inside(root, env_file).read_text().splitlines():
            if line.strip() and not line.lstrip().startswith("#"):
                key, sep, value = line.lstrip().partition("=")
                assert sep, f"{env_file}: {line!r} has no '=' (kustomize would take the value from its environment)"
                data[key] = value
    for item in generator.get("files", []):
        key, _, relative = item.rpartition("=")
        path = inside(root, relative)
        data[key or path.name] = path.read_text()
    name = generator["name"] if options.get("disableNameSuffixHash") else f"{generator['name']}-{name_hash(data)}"
    metadata = {"name": name, **({"labels": options["labels"]} if "labels" in options else {})}
    return {"apiVersion": "v1", "kind": "ConfigMap", "metadata": metadata, "data": data}


def name_hash(data: dict) -> str:
    """kustomize's suffix for a generated ConfigMap (api/hasher): sha256 of the Go JSON of its kind, name and
    data, 10 hex digits with 0, 1, 3, a, e spelt g, h, k, m, t. api v0.21 finds no name there: it hashes ""."""
    encoded = json.dumps({"data": data, "kind": "ConfigMap", "name": ""}, sort_keys=True, separators=(",", ":"),
                         ensure_ascii=False)
    encoded = encoded.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")  # Go escapes HTML
    return hashlib.sha256(encoded.encode()).hexdigest()[:10].translate(str.maketrans("013ae", "ghkmt"))


def merge(target, patch, key: str | None = None):
    """A strategic-merge patch: maps merge (null deletes), lists in MERGE_KEYS merge item by item on their
    key (new items last), anything else is replaced."""
    if isinstance(patch, dict) and isinstance(target, dict):
        assert not any(k.startswith("$") for k in patch), "strategic-merge directives are not rendered here"
        out = dict(target)
        for k, v in patch.items():
            if v is None:
                out.pop(k, None)
            else:
                out[k] = merge(target[k], v, k) if k in target else v
        return out
    if isinstance(patch, list) and isinstance(target, list) and key in MERGE_KEYS:
        out = list(target)
        for item in patch:
            same = [i for i, t in enumerate(out) if t[MERGE_KEYS[key]] == item[MERGE_KEYS[key]]]
            if same:
                out[same[0]] = merge(out[same[0]], item)
            else:
                out.append(item)
        return out
    return patch


def pod_spec(doc: dict) -> dict:
    return doc.get("spec", {}).get("template", {}).get("spec", {})


def set_image(docs: list[dict], name: str, newName: str | None = None, newTag: str | None = None) -> None:
    for doc in docs:
        pod = pod_spec(doc)
        for c in pod.get("containers", []) + pod.get("initContainers", []):
            assert "@" not in c["image"], "digests are not rendered here"
            repo, _, tag = c["image"].rpartition(":") if ":" in c["image"].rsplit("/", 1)[-1] else (c["image"], "", "")
            if repo == name:
                c["image"] = f"{newName or repo}:{newTag or tag}" if newTag or tag else newName or repo


def rename_config_maps(docs: list[dict], renames: dict[str, str]) -> None:
    """kustomize's name references: pods that name a generated ConfigMap get its hashed name."""
    for doc in docs:
        pod = pod_spec(doc)
        refs = [v["configMap"] for v in pod.get("volumes", []) if "configMap" in v]
        for c in pod.get("containers", []) + pod.get("initContainers", []):
            refs += [e["configMapRef"] for e in c.get("envFrom", []) if "configMapRef" in e]
            refs += [e["valueFrom"]["configMapKeyRef"] for e in c.get("env", [])
                     if "configMapKeyRef" in e.get("valueFrom", {})]
        for ref in refs:
            ref["name"] = renames.get(ref["name"], ref["name"])


def test_renderer_matches_kustomize_on_what_it_renders():
    # kustomize v5 (api v0.21.3) named `configMapGenerator: [{name: s, literals: [A=1, B=two]}]` s-6b56fdfggc
    # and [A=1] s-89g4tffbfk, whatever the name
    assert name_hash({"A": "1", "B": "two"}) == "6b56fdfggc" and name_hash({"A": "1"}) == "89g4tffbfk"
    target = {"spec": {"containers": [{"name": "a", "image": "x", "env": [{"name": "K", "value": "1"}]},
                                      {"name": "b", "image": "y"}], "tolerations": [{"key": "t"}]}}
    patch = {"spec": {"containers": [{"name": "a", "env": [{"name": "J", "value": "2"}], "image": None}],
                      "tolerations": [{"key": "u"}]}}
    assert merge(target, patch) == {"spec": {"containers": [
        {"name": "a", "env": [{"name": "K", "value": "1"}, {"name": "J", "value": "2"}]}, {"name": "b", "image": "y"}],
        "tolerations": [{"key": "u"}]}}
    docs = [{"kind": "Deployment", "spec": {"template": {"spec": {"containers": [
        {"name": "a", "image": "forewarn"}, {"name": "b", "image": "eclipse/zenoh:1.10.2"},
        {"name": "c", "image": "registry.example:5000/forewarn:old"}]}}}}]
    set_image(docs, name="forewarn", newTag="cpu")
    set_image(docs, name="registry.example:5000/forewarn", newName="forewarn")
    assert [c["image"] for c in pod_spec(docs[0])["containers"]] == ["forewarn:cpu", "eclipse/zenoh:1.10.2",
                                                                    "forewarn:old"]


def find(docs: list[dict], kind: str, name: str) -> dict:
    (doc,) = [d for d in docs if d["kind"] == kind and d["metadata"]["name"] == name]
    return doc


def mutate(docs: list[dict], kind: str, name: str, path: str, value) -> list[dict]:
    """A copy of docs with one field, named by a '/'-path of keys and list indexes, set to value."""
    docs = copy.deepcopy(docs)
    *parents, last = [int(p) if p.isdigit() else p for p in path.split("/")]
    node = find(docs, kind, name)
    for p in parents:
        node = node[p]
    node[last] = value
    return docs


CONTAINER = "spec/template/spec/containers/0"


@pytest.fixture(scope="module")
def rendered() -> dict[str, list[dict]]:
    return {build: kustomize(K8S / build) for build in BUILDS}


# ------------------------------------------------------------------ schemas

# The fields of monitoring.coreos.com/v1 ServiceMonitor that deploy/k8s uses, typed as the Prometheus
# Operator's CRD types them; an unknown field is an error, as under kubectl's strict field validation.
DURATION = {"type": "string", "pattern": r"^(0|(([0-9]+)y)?(([0-9]+)w)?(([0-9]+)d)?(([0-9]+)h)?(([0-9]+)m)?"
                                         r"(([0-9]+)s)?(([0-9]+)ms)?)$"}
LABELS = {"type": "object", "additionalProperties": {"type": "string"}}


def strict(required=(), **properties) -> dict:
    return {"type": "object", "properties": properties, "required": list(required), "additionalProperties": False}


SERVICE_MONITOR = strict(
    ("apiVersion", "kind", "metadata", "spec"), apiVersion={"const": "monitoring.coreos.com/v1"},
    kind={"const": "ServiceMonitor"}, metadata=strict(("name",), name={"type": "string"}, labels=LABELS),
    spec=strict(("selector", "endpoints"), selector=strict(("matchLabels",), matchLabels=LABELS),
                endpoints={"type": "array", "minItems": 1, "items": strict(
                    ("port",), port={"type": "string"}, path={"type": "string"}, interval=DURATION)}))
DNS_LABEL = re.compile(r"[a-z0-9]([-a-z0-9]*[a-z0-9])?")
QUANTITY = re.compile(r"[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+|[KMGTPE]i|[numkMGTPE])?")


def validate(doc: dict) -> None:
    assert DNS_LABEL.fullmatch(doc["metadata"]["name"]) and len(doc["metadata"]["name"]) <= 63, doc["metadata"]
    if doc["kind"] == "ServiceMonitor":
        jsonschema.validate(doc, SERVICE_MONITOR)
    else:
        kubernetes_validate.validate(doc, KUBERNETES, strict=True)
    for c in pod_spec(doc).get("containers", []):
        for value in [*c.get("resources", {}).get("requests", {}).values(),
                      *c.get("resources", {}).get("limits", {}).values()]:
            assert QUANTITY.fullmatch(str(value)), f"{c['name']}: {value!r} is not a quantity"


@pytest.mark.parametrize("build", BUILDS)
def test_every_object_validates_against_the_kubernetes_schemas(rendered, build):
    docs = rendered[build]
    assert len({(d["kind"], d["metadata"]["name"]) for d in docs}) == len(docs), "two objects of one kind and name"
    assert {d["kind"] for d in docs} >= {"Deployment", "Service", "ConfigMap", "PodDisruptionBudget", "NetworkPolicy",
                                         "HorizontalPodAutoscaler", "ServiceMonitor"}
    for doc in docs:
        validate(doc)


def test_validation_rejects_what_a_cluster_would(rendered):
    docs = rendered["overlays/cpu"]
    for path, value in ((f"{CONTAINER}/readinessProbe/httpGet/pth", "/readyz"),  # a misspelt field
                        (f"{CONTAINER}/ports/0/containerPort", "8000"),  # a string where an integer goes
                        (f"{CONTAINER}/resources/limits/memory", "4GB")):  # no quantity
        with pytest.raises((kubernetes_validate.ValidationError, AssertionError)):
            validate(find(mutate(docs, "Deployment", "forewarn", path, value), "Deployment", "forewarn"))
    with pytest.raises(jsonschema.ValidationError):
        validate(find(mutate(docs, "ServiceMonitor", "forewarn", "spec/endpoints/0/intervall", "15s"),
                      "ServiceMonitor", "forewarn"))


# ------------------------------------------------------------------ against the service

def replica(docs: list[dict]) -> tuple[dict, dict]:
    pod = pod_spec(find(docs, "Deployment", "forewarn"))
    (container,) = pod["containers"]
    return pod, container


def selects(selector: dict, labels: dict) -> bool:
    return selector.items() <= labels.items()


def image_dockerfiles() -> dict[str, Path]:
    """The images docs/deployment.md builds: `docker build -f <Dockerfile> -t <image> .`"""
    doc = (REPO / "docs" / "deployment.md").read_text()
    return {image: REPO / path for path, image in re.findall(r"docker build -f (\S+) -t (\S+) \.", doc)}


def replica_environment(docs: list[dict]) -> tuple[dict[str, str], Path]:
    """The FOREWARN_* variables a replica starts with (the image's ENV, then envFrom's ConfigMaps, then env: a
    pod name for the fieldRef, a key for the Secret), and the Dockerfile of its image."""
    pod, c = replica(docs)
    dockerfile = image_dockerfiles()[c["image"]]
    env = {k: v for op, arg in dockerfile_instructions(dockerfile) if op == "ENV"
           for k, v in (w.split("=", 1) for w in shlex.split(arg)) if k.startswith("FOREWARN_")}
    for source in c.get("envFrom", []):
        env |= find(docs, "ConfigMap", source["configMapRef"]["name"])["data"]
    for e in c.get("env", []):
        ref = e.get("valueFrom", {})
        if "fieldRef" in ref:
            assert ref["fieldRef"]["fieldPath"] == "metadata.name"
            env[e["name"]] = "forewarn-6f7d9c8b5-x2k4q"
        elif "secretKeyRef" in ref:
            assert not ref["secretKeyRef"].get("optional"), "without the Secret a replica would serve without a key"
            env[e["name"]] = "a-key-from-the-secret"
        else:
            env[e["name"]] = e["value"]
    return env, dockerfile


def replica_settings(docs: list[dict], monkeypatch):
    from service.settings import Settings

    env, _ = replica_environment(docs)
    assert set(env) <= {f"FOREWARN_{name.upper()}" for name in Settings.model_fields}, "not a setting"
    for key in [k for k in os.environ if k.startswith("FOREWARN_")]:
        monkeypatch.delenv(key)
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    return Settings()


@functools.cache
def routes() -> frozenset[str]:
    from service.app import create_app
    from service.settings import Settings

    return frozenset(r.path for r in create_app(Settings(zenoh=False)).routes)


def check_replica_pod(docs: list[dict], monkeypatch) -> None:
    s = replica_settings(docs, monkeypatch)
    pod, c = replica(docs)
    _, dockerfile = replica_environment(docs)
    steps = dockerfile_instructions(dockerfile)
    assert pod["enableServiceLinks"] is False  # test_service_links_would_break_the_port_setting
    ports = {p["name"]: p["containerPort"] for p in c["ports"]}
    assert ports == {"http": s.port}
    for probe, path in (("startupProbe", "/readyz"), ("readinessProbe", "/readyz"), ("livenessProbe", "/healthz")):
        assert c[probe]["httpGet"] == {"path": path, "port": "http"} and path in routes(), f"{probe}: {c[probe]}"
    start_period = int(re.search(r"--start-period=(\d+)s", next(a for op, a in steps if op == "HEALTHCHECK"))[1])
    assert c["startupProbe"]["periodSeconds"] * c["startupProbe"]["failureThreshold"] >= start_period
    # queued requests may run to the longest deadline after SIGTERM, and the pod outlives the drain
    assert s.drain_timeout_s >= s.max_deadline_ms / 1000
    assert pod["terminationGracePeriodSeconds"] > c["lifecycle"]["preStop"]["sleep"]["seconds"] + s.drain_timeout_s
    uid = re.search(r"useradd --uid (\d+)", dockerfile.read_text())[1]
    assert pod["securityContext"]["runAsUser"] == int(uid) and pod["securityContext"]["runAsNonRoot"]
    assert s.api_key is not None and s.server_id == "forewarn-6f7d9c8b5-x2k4q"
    assert "cpu" in c["resources"]["requests"], "the autoscaler's CPU target is a share of the request"
    labels = find(docs, "Deployment", "forewarn")["spec"]["template"]["metadata"]["labels"]
    service = find(docs, "Service", "forewarn")
    assert selects(service["spec"]["selector"], labels)
    assert [(p["name"], p["targetPort"]) for p in service["spec"]["ports"]] == [("http", "http")]
    assert selects(find(docs, "PodDisruptionBudget", "forewarn")["spec"]["selector"]["matchLabels"], labels)


def router_listen_ports(docs: list[dict], tmp_path: Path) -> set[int]:
    """The ports of the router's listen endpoints, from the config file its container reads, parsed by zenoh."""
    import zenoh

    pod = pod_spec(find(docs, "Deployment", "zenoh-router"))
    (c,) = pod["containers"]
    path = Path(c["args"][c["args"].index("-c") + 1])
    (mount,) = [m for m in c["volumeMounts"] if Path(m["mountPath"]) == path.parent]
    (volume,) = [v for v in pod["volumes"] if v["name"] == mount["name"]]
    config = tmp_path / path.name
    config.write_text(find(docs, "ConfigMap", volume["configMap"]["name"])["data"][path.name])
    cfg = zenoh.Config.from_file(str(config))
    assert json.loads(cfg.get_json("mode")) == "router" and not json.loads(cfg.get_json("scouting/multicast/enabled"))
    return {int(e.rsplit(":", 1)[1]) for e in json.loads(cfg.get_json("listen/endpoints"))}


def check_zenoh(docs: list[dict], monkeypatch, tmp_path: Path) -> None:
    s = replica_settings(docs, monkeypatch)
    assert s.zenoh and s.zenoh_mode == "client" and s.zenoh_listen == [] and not s.zenoh_multicast_scouting
    (endpoint,) = s.zenoh_connect
    host, port = re.fullmatch(r"tcp/([\w.-]+):(\d+)", endpoint).groups()
    service = find(docs, "Service", host)
    router = find(docs, "Deployment", "zenoh-router")
    assert selects(service["spec"]["selector"], router["spec"]["template"]["metadata"]["labels"])
    (c,) = pod_spec(router)["containers"]
    container_ports = {p["name"]: p["containerPort"] for p in c["ports"]}
    service_ports = {p["name"]: container_ports[p["targetPort"]] for p in service["spec"]["ports"]}
    assert service_ports["replicas"] == int(port) == [p["port"] for p in service["spec"]["ports"]
                                                      if p["name"] == "replicas"][0]
    assert router_listen_ports(docs, tmp_path) == set(container_ports.values()) == set(service_ports.values())


def check_network_policies(docs: list[dict], monkeypatch) -> None:
    s = replica_settings(docs, monkeypatch)
    _, c = replica(docs)
    replica_labels = find(docs, "Deployment", "forewarn")["spec"]["template"]["metadata"]["labels"]
    router_labels = find(docs, "Deployment", "zenoh-router")["spec"]["template"]["metadata"]["labels"]
    router_port = int(s.zenoh_connect[0].rsplit(":", 1)[1])
    policies = [d for d in docs if d["kind"] == "NetworkPolicy"]
    (mine,) = [p for p in policies if selects(p["spec"]["podSelector"]["matchLabels"], replica_labels)]
    assert set(mine["spec"]["policyTypes"]) == {"Ingress", "Egress"}
    http = {p["name"] for p in c["ports"]} | {p["containerPort"] for p in c["ports"]}
    admitted = [p["port"] for rule in mine["spec"]["ingress"] for p in rule["ports"]]
    assert admitted and set(admitted) <= http, f"the replicas admit only HTTP, not {admitted}"
    to_router = [r for r in mine["spec"]["egress"] if any(selects(peer["podSelector"]["matchLabels"], router_labels)
                                                         for peer in r.get("to", []))]
    assert [p["port"] for r in to_router for p in r["ports"]] == [router_port]
    (theirs,) = [p for p in policies if selects(p["spec"]["podSelector"]["matchLabels"], router_labels)]
    from_replicas = [r for r in theirs["spec"]["ingress"] if router_port in [p["port"] for p in r["ports"]]]
    assert [[peer["podSelector"]["matchLabels"] for peer in r["from"]] for r in from_replicas] == [[replica_labels]]


def adapter_rules() -> list[dict]:
    return yaml.safe_load((K8S / "prometheus-adapter/values.yaml").read_text())["rules"]["custom"]


def check_autoscaling_and_monitoring(docs: list[dict], rules: list[dict], families: dict, monkeypatch) -> None:
    hpa = find(docs, "HorizontalPodAutoscaler", "forewarn")["spec"]
    assert hpa["scaleTargetRef"] == {"apiVersion": "apps/v1", "kind": "Deployment", "name": "forewarn"}
    assert {m["type"] for m in hpa["metrics"]} == {"Pods", "Resource"}
    assert [m["resource"]["name"] for m in hpa["metrics"] if m["type"] == "Resource"] == ["cpu"]
    rules = {r["name"]["as"]: r for r in rules}
    # the ServiceMonitor's targets carry these labels, which the rules map to pods and namespaces
    monkeypatch.setattr(compose_checks, "TARGET_LABELS", compose_checks.TARGET_LABELS | {"namespace", "pod"})
    for metric in [m["pods"]["metric"]["name"] for m in hpa["metrics"] if m["type"] == "Pods"]:
        assert metric in rules, f"the autoscaler reads {metric}, which no adapter rule serves"
        rule = rules[metric]
        check_promql(rule["seriesQuery"], families, f"adapter seriesQuery for {metric}")
        (series,) = compose_checks.promql_parts(rule["seriesQuery"])["metrics"]
        assert re.search(rule["name"]["matches"], series) and families[series].type == "gauge"
        assert rule["resources"]["overrides"] == {"namespace": {"resource": "namespace"}, "pod": {"resource": "pod"}}
        query = (rule["metricsQuery"].replace("<<.Series>>", series).replace("<<.GroupBy>>", "pod")
                 .replace("<<.LabelMatchers>>", 'namespace="$namespace",pod=~"$pods"'))
        check_promql(query, families, f"adapter metricsQuery for {metric}")
    monitor = find(docs, "ServiceMonitor", "forewarn")["spec"]
    service = find(docs, "Service", "forewarn")
    assert selects(monitor["selector"]["matchLabels"], service["metadata"]["labels"])
    _, c = replica(docs)
    for endpoint in monitor["endpoints"]:
        assert endpoint["path"] in routes() and endpoint["path"] == "/metrics"
        (port,) = [p for p in service["spec"]["ports"] if p["name"] == endpoint["port"]]
        assert port["targetPort"] in {p["name"] for p in c["ports"]}


def check_all(docs: list[dict], families: dict, monkeypatch, tmp_path: Path) -> None:
    check_replica_pod(docs, monkeypatch)
    check_zenoh(docs, monkeypatch, tmp_path)
    check_network_policies(docs, monkeypatch)
    check_autoscaling_and_monitoring(docs, adapter_rules(), families, monkeypatch)


@pytest.mark.parametrize("overlay", ["overlays/cpu", "overlays/gpu"])
def test_probes_ports_settings_zenoh_and_metrics_match_the_service(rendered, overlay, exported_metrics, monkeypatch,
                                                                   tmp_path):
    check_all(rendered[overlay], exported_metrics, monkeypatch, tmp_path)


BREAKS = {
    "readiness probe path": ("Deployment", "forewarn", f"{CONTAINER}/readinessProbe/httpGet/path", "/ready"),
    "liveness probe port": ("Deployment", "forewarn", f"{CONTAINER}/livenessProbe/httpGet/port", 8080),
    "container port": ("Deployment", "forewarn", f"{CONTAINER}/ports/0/containerPort", 8080),
    "autoscaling metric": ("HorizontalPodAutoscaler", "forewarn", "spec/metrics/0/pods/metric/name",
                           "forewarn_queue_length"),
    "scrape path": ("ServiceMonitor", "forewarn", "spec/endpoints/0/path", "/stats/metrics"),
    "grace period": ("Deployment", "forewarn", "spec/template/spec/terminationGracePeriodSeconds", 45),
    "service links": ("Deployment", "forewarn", "spec/template/spec/enableServiceLinks", True),
    "router port": ("Service", "zenoh-router", "spec/ports/1/port", 7449),
    "policy port": ("NetworkPolicy", "forewarn", "spec/ingress/0/ports/0/port", 7447),
}


@pytest.mark.parametrize("what", BREAKS)
def test_a_broken_manifest_fails_the_checks(rendered, what, exported_metrics, monkeypatch, tmp_path):
    with pytest.raises(AssertionError):
        check_all(mutate(rendered["overlays/cpu"], *BREAKS[what]), exported_metrics, monkeypatch, tmp_path)


def test_a_setting_the_service_lacks_or_misreads_fails_the_checks(rendered, exported_metrics, monkeypatch, tmp_path):
    docs = rendered["overlays/cpu"]
    (settings,) = [d["metadata"]["name"] for d in docs if d["metadata"]["name"].startswith("forewarn-settings-")]
    data = find(docs, "ConfigMap", settings)["data"]
    for key, value in (("FOREWARN_ZENOH_MOD", "client"), ("FOREWARN_ZENOH_CONNECT", '["tcp/zenoh-router:7447"]'),
                       ("FOREWARN_DRAIN_TIMEOUT_S", "30")):
        with pytest.raises(AssertionError):
            check_all(mutate(docs, "ConfigMap", settings, "data", {**data, key: value}), exported_metrics,
                      monkeypatch, tmp_path)


def test_an_adapter_rule_on_a_metric_the_service_lacks_fails(rendered, exported_metrics, monkeypatch):
    (rule,) = adapter_rules()
    for field, old, new in (("seriesQuery", "forewarn_queue_depth", "forewarn_queue_size"),
                            ("metricsQuery", "avg_over_time", "rate")):  # a rate over a gauge
        broken = {**rule, field: rule[field].replace(old, new)}
        with pytest.raises(AssertionError):
            check_autoscaling_and_monitoring(rendered["overlays/cpu"], [broken], exported_metrics, monkeypatch)


def test_service_links_would_break_the_port_setting(monkeypatch):
    """With Service links on, a pod gets FOREWARN_PORT=tcp://<ip>:8000 for the Service `forewarn`."""
    from service.settings import Settings

    monkeypatch.setenv("FOREWARN_PORT", "tcp://10.96.0.10:8000")
    with pytest.raises(ValueError):
        Settings()


# ------------------------------------------------------------------ what differs between the overlays


def test_the_gpu_overlay_runs_the_cuda_image_on_a_gpu_node_and_the_cpu_overlay_runs_neither(rendered):
    images = image_dockerfiles()
    for overlay, dockerfile in (("overlays/cpu", "Dockerfile"), ("overlays/gpu", "Dockerfile.cuda")):
        pod, c = replica(rendered[overlay])
        assert images[c["image"]].name == dockerfile
        gpus = {k: v for part in ("requests", "limits") for k, v in c["resources"][part].items() if "gpu" in k}
        if overlay.endswith("gpu"):
            assert gpus == {"nvidia.com/gpu": 1} and c["resources"]["requests"]["nvidia.com/gpu"] == 1
            assert pod["nodeSelector"] == {"nvidia.com/gpu.present": "true"}
            assert {"key": "nvidia.com/gpu", "operator": "Exists", "effect": "NoSchedule"} in pod["tolerations"]
        else:
            assert not gpus and "nodeSelector" not in pod and "tolerations" not in pod
    assert replica(rendered["base"])[1]["image"] == "forewarn"  # the base alone names no image to run


def test_the_grafana_dashboard_configmap_is_the_compose_dashboard(rendered):
    dashboard = find(rendered["overlays/cpu"], "ConfigMap", "forewarn-grafana-dashboard")
    assert dashboard["metadata"]["labels"] == {"grafana_dashboard": "1"}
    assert dashboard["data"] == {"forewarn.json": (REPO / "docker/grafana/dashboards/forewarn.json").read_text()}, \
        "cp docker/grafana/dashboards/forewarn.json deploy/k8s/base/grafana/"
