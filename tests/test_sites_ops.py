"""Operations see sites, on a live bus run of 2 sites: `monitor` has a site column and a line per site, `ctl spawn
--site` starts an agent of that site (and refuses an id of another in one line), `fault partition --sites` splits
the sites without stalling either, and `view` draws a grid of arenas whose frames say each robot's site."""

from __future__ import annotations

import json
import subprocess
import time

import pytest

from qrts_swarm.ops.live.monitor import snapshot
from test_distributed import LiveRun, cli  # tests/test_distributed.py

pytestmark = pytest.mark.timeout(300)
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(cli(*args), capture_output=True, text=True, timeout=60)


def world_ticks(out) -> dict[str, int]:
    view = snapshot(str(out))
    return {m["id"]: m.get("tick", -1) for m in view["members"] if m["role"] == "world"}


def test_monitor_ctl_fault_and_view_see_the_sites_of_a_live_run(tmp_path):
    out, frames = tmp_path / "run", tmp_path / "frames"
    live = LiveRun(out, "--agents", "4", "--sites", "2", "--aggregation", "p2p", "--episodes", "1",
                   "--iterations", "100000", "--deadline", "1")
    try:
        live.connect()
        live_ticks = lambda: world_ticks(out)  # noqa: E731
        deadline = time.monotonic() + 60
        while min(live_ticks().values(), default=-1) < 50 and time.monotonic() < deadline:
            time.sleep(0.5)
        view = snapshot(str(out))
        by_id = {m["id"]: m for m in view["members"]}
        assert {i: by_id[i].get("site") for i in ("world-0", "world-1", "a0", "a1", "a2", "a3")} == \
            {"world-0": 0, "world-1": 1, "a0": 0, "a1": 1, "a2": 0, "a3": 1}
        assert [(s["site"], s["world"], s["agents"], s["alive"]) for s in view["sites"]] == \
            [(0, "world-0", 2, True), (1, "world-1", 2, True)]
        text = run_cli("monitor", "--run", str(out), "--once").stdout
        assert text.splitlines()[1].split()[:3] == ["id", "role", "site"] and "site 1: tick" in text.splitlines()[0]

        spawned = run_cli("ctl", "--run", str(out), "spawn", "--site", "1")
        assert spawned.returncode == 0 and spawned.stdout.startswith("spawned agent a5 "), spawned
        wrong = run_cli("ctl", "--run", str(out), "spawn", "--id", "a4", "--site", "1")
        assert wrong.returncode != 0 and wrong.stderr.strip().splitlines()[-1].endswith(
            "a4 is in site 0 (agents of site s are a<i> with i mod 2 == s): give no --id, or one of site 1")
        deadline = time.monotonic() + 30
        while not any(m["id"] == "a5" and m["alive"] for m in snapshot(str(out), listen_s=0.3)["members"]):
            assert time.monotonic() < deadline, "a5 never joined"

        viewer = subprocess.Popen(cli("view", "--run", str(out), "--frames", str(frames), "--seconds", "300",
                                      "--interval", "0.25"), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 60
        while not (frames / "frame-0004.png").exists() and viewer.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)  # the viewer is drawing before the partition (its start takes seconds on a loaded machine)
        cut = run_cli("fault", "--run", str(out), "partition", "--sites", "0", "1")
        assert cut.returncode == 0, cut
        before = live_ticks()
        time.sleep(6.0)
        during = live_ticks()
        healed = run_cli("fault", "--run", str(out), "heal")
        assert healed.returncode == 0, healed
        time.sleep(3.0)
        viewer.send_signal(2)  # Ctrl-C: the recording ends and keeps its frames
        output, _ = viewer.communicate(timeout=60)
        assert viewer.returncode == 0, output.decode()[-2000:]
    finally:
        live.close()
    # split, each site went on at its pace, not one tick per deadline (1 s)
    assert all(during[w] - before[w] > 30 for w in ("world-0", "world-1")), (before, during)
    states = json.loads((frames / "frames.json").read_text())
    last = states[-1]
    assert {r["id"]: r["site"] for r in last["robots"]} == {"a0": 0, "a1": 1, "a2": 0, "a3": 1, "a5": 1}
    assert [s["site"] for s in last["sites"]] == [0, 1] and last["tick"] == min(s["tick"] for s in last["sites"])
    split = [s for s in states if s["partition"]]
    assert split and split[0]["partition"] == [["world-0", "a0", "a2"], ["world-1", "a1", "a3", "a5"]]
    assert (frames / "frame-0000.png").read_bytes()[:8] == PNG_MAGIC
