"""docker/zenoh/router-tls.json5, run by real zenoh on loopback with throw-away certificates: robots with
a certificate the router knows steer through it over mutual TLS (queryable and pub/sub); a session
without a client certificate cannot connect; a certificate the access rules do not name gets nothing;
and a robot cannot pose as a server."""

from __future__ import annotations

import json
import shutil
import subprocess
import threading
import time
from pathlib import Path

import pytest

ROUTER_TLS = Path(__file__).resolve().parents[2] / "docker" / "zenoh" / "router-tls.json5"


def make_certificates(folder: Path, names: list[str]) -> Path:
    """A CA and, per name, a key + certificate with that common name (valid for localhost)."""
    openssl = shutil.which("openssl")
    assert openssl, "the zenoh TLS test needs the openssl command (Debian package openssl)"

    def run(*args: str) -> None:
        subprocess.run([openssl, *args], cwd=folder, check=True, capture_output=True)

    ec = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes")
    run("req", "-x509", *ec, "-keyout", "ca-key.pem", "-out", "ca.pem", "-days", "1", "-subj", "/CN=forewarn-test-ca")
    (folder / "san.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    for name in names:
        run("req", *ec, "-keyout", f"{name}-key.pem", "-out", f"{name}.csr", "-subj", f"/CN={name}")
        run("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca-key.pem", "-CAcreateserial",
            "-out", f"{name}.pem", "-days", "1", "-extfile", "san.cnf")
    return folder


def tls_session(certs: Path, endpoint: str, name: str | None):
    """A client-mode zenoh session over TLS, presenting the certificate of `name` (None: none)."""
    import zenoh

    cfg = zenoh.Config()
    for key, value in {"mode": "client", "scouting/multicast/enabled": False, "connect/endpoints": [endpoint],
                       "transport/link/tls/root_ca_certificate": str(certs / "ca.pem")}.items():
        cfg.insert_json5(key, json.dumps(value))
    if name is not None:
        cfg.insert_json5("transport/link/tls/enable_mtls", "true")
        cfg.insert_json5("transport/link/tls/connect_certificate", json.dumps(str(certs / f"{name}.pem")))
        cfg.insert_json5("transport/link/tls/connect_private_key", json.dumps(str(certs / f"{name}-key.pem")))
    return zenoh.open(cfg)


@pytest.fixture
def secure_router(tmp_path, pick_port):
    """The router of router-tls.json5 with the test's certificates and loopback ports."""
    import zenoh

    certs = make_certificates(tmp_path, ["router", "robot-01", "robot-02", "intruder"])
    tls_port, tcp_port = pick_port(), pick_port()
    cfg = zenoh.Config.from_file(str(ROUTER_TLS))
    assert [e.split("/")[0] for e in json.loads(cfg.get_json("listen/endpoints"))] == ["tls", "tcp"]
    cfg.insert_json5("listen/endpoints", json.dumps([f"tls/127.0.0.1:{tls_port}", f"tcp/127.0.0.1:{tcp_port}"]))
    for key, file in (("root_ca_certificate", "ca.pem"), ("listen_certificate", "router.pem"),
                      ("listen_private_key", "router-key.pem")):
        cfg.insert_json5(f"transport/link/tls/{key}", json.dumps(str(certs / file)))
    router = zenoh.open(cfg)
    yield certs, f"tls/localhost:{tls_port}", f"tcp/127.0.0.1:{tcp_port}"
    router.close()


def test_robots_steer_over_mutual_tls_and_others_are_kept_out(secure_router, start_service):
    from forewarn_client import Client
    from forewarn_client.client import TransportError

    certs, tls_endpoint, replica_endpoint = secure_router
    replica = start_service(zenoh_mode="client", zenoh_connect=[replica_endpoint], zenoh_listen=[],
                            zenoh_multicast_scouting=False)
    sessions, posing = [], []
    try:
        body = replica.steer_body("pick up the cup by the handle", n=6, k=2)
        server_id = replica.info["server_id"]

        # robot-02 tries to pose as a server: a queryable on the shared key and a liveliness token
        impostor = tls_session(certs, tls_endpoint, "robot-02")
        sessions.append(impostor)
        posing += [impostor.declare_queryable("forewarn/any/steer", lambda q: q.reply(q.key_expr, b"not the service")),
                   impostor.liveliness().declare_token("forewarn/servers/impostor")]  # kept: dropping undeclares

        robot_session = tls_session(certs, tls_endpoint, "robot-01")
        sessions.append(robot_session)
        robot = Client.zenoh(session=robot_session, timeout_s=60, retries=0)
        assert robot.wait_for_servers(1, timeout_s=10) == [server_id]  # the impostor's token never arrives
        answer = robot.steer(**body)
        assert answer["bundle"] == replica.info["bundle"]["id"] and answer["request_id"]
        assert robot.live_servers() == [server_id]
        replies = list(robot_session.get("forewarn/any/steer", timeout=2.0))
        assert all(b"not the service" not in r.ok.payload.to_bytes() for r in replies if r.ok is not None)

        # pub/sub: the newest-request-wins topic works through the router for a known robot
        results, done = [], threading.Event()
        robot.on_steer_result("robot-01", lambda res, err: (results.append((res, err)), done.set()))
        time.sleep(0.3)  # the subscriber reaches the replica through the router
        robot.publish_steer("robot-01", **body)
        assert done.wait(60), "no pub/sub steer result through the TLS router"
        assert results[0][1] is None and results[0][0]["chosen"] in (0, 1)

        # a certificate from the same CA that the access rules do not name: connected, but nothing passes
        intruder_session = tls_session(certs, tls_endpoint, "intruder")
        sessions.append(intruder_session)
        intruder = Client.zenoh(session=intruder_session, timeout_s=2, retries=0)
        assert intruder.wait_for_servers(1, timeout_s=1.5) == []
        with pytest.raises(TransportError):
            intruder.steer(**body)
    finally:
        posing.clear()
        for s in sessions:
            s.close()
        replica.close()

    # no client certificate: mutual TLS refuses the connection
    with pytest.raises(Exception, match="(?i)unable to connect"):
        tls_session(certs, tls_endpoint, None)


# ---------------------------------------------------------------- TLS on the service's own session

SERVICE_TLS = ROUTER_TLS.with_name("service-tls.json5")


def robot_config(certs: Path, folder: Path, name: str | None) -> Path:
    """A robot's zenoh configuration file for Client.zenoh(config=...): TLS with the test CA, and the
    certificate of `name` for mutual TLS (None: none)."""
    tls = {"root_ca_certificate": str(certs / "ca.pem")}
    if name is not None:
        tls.update(enable_mtls=True, connect_certificate=str(certs / f"{name}.pem"),
                   connect_private_key=str(certs / f"{name}-key.pem"))
    path = folder / f"robot-{name}.json5"
    path.write_text(json.dumps({"mode": "client", "scouting": {"multicast": {"enabled": False}},
                                "transport": {"link": {"tls": tls}}}))
    return path


def test_the_service_session_serves_tls_only_from_forewarn_zenoh_config(tmp_path, pick_port, start_service,
                                                                       monkeypatch):
    """FOREWARN_ZENOH_CONFIG = docker/zenoh/service-tls.json5 (its certificate paths pointed at throw-away
    certificates): no router; a robot with a certificate the CA signed and the file names reaches P/any/info
    over mutual TLS; plain TCP, TLS without a client certificate, and a certificate the access rules do not
    name get nothing."""
    import zenoh
    from forewarn_client import Client
    from forewarn_client.client import TransportError
    from forewarn_wire.zenoh_session import zenoh_config

    certs = make_certificates(tmp_path, ["service", "robot-01", "intruder"])
    config = tmp_path / "service-tls.json5"
    config.write_text(SERVICE_TLS.read_text().replace("/etc/zenoh/tls/", f"{certs}/"))
    monkeypatch.setenv("FOREWARN_ZENOH_CONFIG", str(config))
    port = pick_port()
    endpoint = f"tls/localhost:{port}"
    service = start_service(zenoh_listen=[f"tls/127.0.0.1:{port}"], server_id="tls-only")
    try:
        status = service.client.get("/readyz").json()["zenoh"]
        assert status["state"] == "open" and status["mode"] == "peer"  # the file's mode
        with Client.zenoh([endpoint], config=robot_config(certs, tmp_path, "robot-01"), server_id="any",
                          timeout_s=10, retries=0) as robot:
            assert robot.info()["server_id"] == "tls-only"
            body = service.steer_body("pick up the cup by the handle", n=4, k=2)
            assert len(robot.steer(**body)["candidates"]) == 2

        plain = zenoh_config(mode="client", connect=[f"tcp/127.0.0.1:{port}"], multicast_scouting=False)
        with pytest.raises(zenoh.ZError, match="(?i)unable to connect"):
            zenoh.open(plain).close()
        with pytest.raises(zenoh.ZError, match="(?i)unable to connect"):  # mutual TLS: a certificate is a must
            zenoh.open(zenoh_config(robot_config(certs, tmp_path, None), connect=[endpoint])).close()
        with Client.zenoh([endpoint], config=robot_config(certs, tmp_path, "intruder"), server_id="any",
                          timeout_s=2, retries=0) as intruder, pytest.raises(TransportError):
            intruder.info()  # connected, but the access rules let none of its queries through
    finally:
        service.close()
