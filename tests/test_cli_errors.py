"""Bad command-line input through the real CLI (subprocesses): one line naming the option and what is
accepted, exit code 2, no traceback. tests/test_engine_run.py covers --agents -1/0, an unknown --track,
--epsilon 1.5 and a mistyped option; these are the rest."""

from __future__ import annotations

import json
import socket
import subprocess
import sys

import pytest

pytestmark = pytest.mark.timeout(60)


def run_cli(*args: str, timeout: float = 30) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "qrts_swarm", *args], capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL)


def assert_one_line_error(proc: subprocess.CompletedProcess, *needles: str) -> None:
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2, proc.stderr
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])


@pytest.mark.parametrize("args, needles", [
    (["run", "--iterations", "0"], ["iterations", ">= 1"]),
    (["run", "--episodes", "-2"], ["episodes", ">= 1"]),
    (["run", "--beta", "2"], ["beta", "[0, 1]"]),
    (["run", "--step-delay", "-1"], ["step_delay", "0 to 100"]),
    (["run", "--comm-range", "-1"], ["comm_range", ">= 0"]),
    (["run", "--deadline", "0"], ["--deadline", "0.05<=x<=600"]),
    (["run", "--aggregation", "central"], ["--aggregation", "coordinator", "p2p", "independent"]),
    (["run", "--clock", "fast"], ["--clock", "lockstep", "realtime"]),
    (["run", "--seed", "x"], ["--seed", "integer"]),
    (["run", "--engine", "gpu"], ["--engine", "bus", "inprocess"]),
    (["agent", "--run", "R", "--id", "a/0"], ["agent id", "A-Z a-z 0-9 _ -"]),
    (["agent", "--run", "bad run", "--id", "a0"], ["run id", "A-Z a-z 0-9 _ -"]),
    (["agent", "--run", "R", "--id", "a0", "--lease-ms", "5"], ["--lease-ms", "100<=x<=600000"]),
    (["agent", "--run", "R", "--id", "a0", "--mode", "client"], ["--mode client", "--connect"]),
    (["agent", "--run", "R", "--id", "a0", "--mode", "bridge"], ["--mode", "peer", "client", "router"]),
    (["agent", "--run", "R", "--id", "a0", "--checkpoint-every", "-1"], ["--checkpoint-every", "x>=0"]),
    (["world", "--run", "R", "--connect", "tcp/10.0.0:1"], ["--connect", "not an IP address or host name"]),
    (["world", "--run", "R", "--connect", "127.0.0.1:7447"], ["--connect", "<proto>/<host>:<port>"]),
    (["router", "--listen", "tcp/127.0.0.1:70000"], ["--listen", "1..65535"]),
    (["router", "--listen", "tcp/127.0.0.1:http"], ["--listen", "port"]),
    (["run", "--config", "/nonexistent/cfg.json"], ["--config", "no such file"]),
    (["run", "--engine", "inprocess", "--dashboard"], ["--dashboard", "--engine bus"]),
    (["run", "--engine", "inprocess", "--topology", "star"], ["--topology star", "--engine bus"]),
    (["run", "--dashboard", "localhost"], ["--dashboard localhost", "HOST:PORT"]),
    (["dashboard", "--run", "R", "--listen", "127.0.0.1:99999"], ["--listen", "HOST:PORT"]),
    (["dashboard", "--run", "R", "--zenoh-listen", "tcp/127.0.0.1:http"], ["--listen", "port"]),
])
def test_bad_option_is_one_line_and_exit_2(args, needles):
    assert_one_line_error(run_cli(*args), *needles)


@pytest.mark.parametrize("learning, needles", [
    ({"alpha": 1.5}, ["learning.alpha", "[0, 1]"]),
    ({"alpha": -0.1}, ["learning.alpha", "[0, 1]"]),
    ({"gamma": 1.0}, ["learning.gamma", "[0, 1)"]),
])
def test_out_of_range_learning_rate_in_a_config_file(tmp_path, learning, needles):
    config = tmp_path / "cfg.json"
    config.write_text(json.dumps({"learning": learning}))
    assert_one_line_error(run_cli("run", "--config", str(config), "--out", str(tmp_path / "o")), *needles)


def test_a_broken_zenoh_config_file_names_the_option(tmp_path):
    broken = tmp_path / "router.json5"
    broken.write_text("{ mode: ")
    assert_one_line_error(run_cli("router", "--zenoh-config", str(broken)), "--zenoh-config", str(broken))


@pytest.mark.parametrize("role", ["router", "world"])
def test_a_port_in_use_names_the_listen_option(role):
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        endpoint = f"tcp/127.0.0.1:{held.getsockname()[1]}"
        args = ["router", "--listen", endpoint] if role == "router" else ["world", "--run", "R", "--listen", endpoint]
        assert_one_line_error(run_cli(*args), "--listen", endpoint, "in use")


@pytest.mark.parametrize("mode", ["client", "peer"])
def test_an_unreachable_connect_names_the_connect_option(mode):
    with socket.socket() as probe:  # a port nothing listens on: bound (so nobody else takes it), not listening
        probe.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{probe.getsockname()[1]}"
        proc = run_cli("agent", "--run", "R", "--id", "a0", "--mode", mode, "--connect", endpoint)
    assert_one_line_error(proc, "--connect", endpoint, "nothing answers")
