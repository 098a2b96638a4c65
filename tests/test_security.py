"""The secure deploy profile (deploy/make_certs.py) on a real router and real sessions on 127.0.0.1:
a session with no, wrong or unknown credentials, or an authenticated observer, gets not one message
into the run; a node with the right credentials does. Over TLS (openssl certificates) and over tcp."""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from qrts_swarm.bus import Bus, BusError, SessionOptions, free_port, keys

pytestmark = pytest.mark.timeout(90)
REPO = Path(__file__).resolve().parents[1]
RUN = "secure-run"
PUTS = 50  # per attacker and per key


def make_profile(out: Path, tls: bool) -> None:
    args = [sys.executable, str(REPO / "deploy" / "make_certs.py"), "--out", str(out),
            "--user", "node:n0de-pass", "--user", "observer:obs-pass"]
    subprocess.run(args + ([] if tls else ["--no-tls"]), check=True, capture_output=True, timeout=60)


def raw_session(endpoint: str, config_file: Path | None = None, auth: dict | None = None,
                tls_ca: Path | None = None) -> zenoh.Session:
    config = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    if auth is not None:
        config.insert_json5("transport/auth/usrpwd", json.dumps(auth))
    if tls_ca is not None:
        config.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(tls_ca)))
    return zenoh.open(config)


@pytest.fixture(params=["tls", "tcp"])
def secure_router(request, tmp_path):
    tls = request.param == "tls"
    if tls and shutil.which("openssl") is None:
        pytest.skip("openssl is not installed: no certificates for the TLS profile")
    profile = tmp_path / "profile"
    make_profile(profile, tls)
    port = free_port()
    endpoint = f"{'tls' if tls else 'tcp'}/127.0.0.1:{port}"
    router = subprocess.Popen([sys.executable, "-m", "qrts_swarm", "router", "--zenoh-config",
                               str(profile / "router.json5"), "--listen", endpoint],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 20
        while True:
            with socket.socket() as sock:
                if sock.connect_ex(("127.0.0.1", port)) == 0:
                    break
            assert router.poll() is None, router.stderr.read().decode()[-1000:]
            assert time.monotonic() < deadline, "the secure router did not listen in 20 s"
            time.sleep(0.05)
        yield {"endpoint": endpoint, "profile": profile, "tls": tls}
    finally:
        router.terminate()
        try:
            router.wait(timeout=5)
        except subprocess.TimeoutExpired:
            router.kill()
            router.wait(timeout=5)


def test_only_authenticated_nodes_get_messages_into_the_run(secure_router):
    endpoint, profile, tls = secure_router["endpoint"], secure_router["profile"], secure_router["tls"]
    node_opts = SessionOptions(mode="client", connect=[endpoint], config_file=str(profile / "node-node.json5"))
    received: list[bytes] = []
    with Bus.open(node_opts, RUN, "world", "world") as world:
        world.session.declare_subscriber(f"qrts/{RUN}/**", lambda s: received.append(s.payload.to_bytes()))
        time.sleep(0.3)  # the subscription reaches the router
        ca = profile / "ca.pem" if tls else None
        attackers = {
            "no credentials": dict(auth=None, tls_ca=ca),
            "wrong password": dict(auth={"user": "node", "password": "guess"}, tls_ca=ca),
            "unknown user": dict(auth={"user": "mallory", "password": "n0de-pass"}, tls_ca=ca),
            "observer (authenticated, read only)": dict(config_file=profile / "node-observer.json5"),
        }
        if tls:  # the right password, but without the CA the router's certificate is not trusted
            attackers["right password, untrusted certificate"] = dict(auth={"user": "node", "password": "n0de-pass"})
        opened = {}
        for name, how in attackers.items():
            try:
                session = raw_session(endpoint, **how)
            except zenoh.ZError:
                opened[name] = False
                continue
            opened[name] = True
            try:
                for i in range(PUTS):
                    for key in (keys.tick(RUN), keys.act(RUN, "a0"), keys.q_rows(RUN, "a0"), keys.qsw(RUN)):
                        session.put(key, f"forged by {name} #{i}".encode())
                time.sleep(0.2)
            finally:
                session.close()
        with Bus.open(node_opts, RUN, "agent", "a0") as agent:  # the right credentials: every message arrives
            for i in range(PUTS):
                agent.put(keys.act(RUN, "a0"), "act", tick=i, agent="a0", action=1)
            deadline = time.monotonic() + 5
            while len(received) < PUTS and time.monotonic() < deadline:
                time.sleep(0.02)
        time.sleep(0.3)
    forged = [m for m in received if m.startswith(b"forged")]
    assert forged == [], f"forged messages reached the run: {sorted({m.split(b' #')[0] for m in forged})}"
    assert len(received) == PUTS, f"{len(received)} of the node's {PUTS} messages arrived"
    # Authentication refuses the connection itself; the observer connects and is stopped by access control.
    assert opened["observer (authenticated, read only)"] is True
    assert not any(v for k, v in opened.items() if not k.startswith("observer")), opened


def test_the_project_session_names_the_option_when_credentials_are_refused(secure_router, tmp_path):
    wrong = tmp_path / "wrong.json5"
    config = json.loads((secure_router["profile"] / "node-node.json5").read_text())
    config["transport"]["auth"]["usrpwd"]["password"] = "guess"
    wrong.write_text(json.dumps(config))
    with pytest.raises(BusError) as info:
        Bus.open(SessionOptions(mode="client", connect=[secure_router["endpoint"]], config_file=str(wrong)),
                 RUN, "agent", "a0")
    assert "--connect" in str(info.value) and "\n" not in str(info.value)
