"""`qrts-swarm view`, headless, against a live bus run: the frames change and show what the monitor lists,
and a kill, a spawn and a partition are visible within a second."""

from __future__ import annotations

import json
import signal
import subprocess
import time

from qrts_swarm.ops.live.monitor import snapshot
from test_distributed import LiveRun, cli  # tests/test_distributed.py

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_view_frames_follow_a_live_run_through_a_kill_and_a_spawn(tmp_path):
    out, frames = tmp_path / "run", tmp_path / "frames"
    live = LiveRun(out, "--agents", "3", "--episodes", "1", "--iterations", "20000")
    try:
        live.connect()
        live.wait_tick(50)
        # recorded until Ctrl-C, not for a fixed time: a loaded machine stretches the script below (CI once ran past 11 s)
        viewer = subprocess.Popen(cli("view", "--run", str(out), "--frames", str(frames), "--seconds", "300",
                                      "--interval", "0.2"), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 60
        while not (frames / "frame-0004.png").exists() and viewer.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)  # the viewer is drawing before the first fault
        listed = {m["id"] for m in snapshot(str(out))["members"] if m["role"] == "agent" and m["alive"]}
        subprocess.run(cli("ctl", "--run", str(out), "kill", "a2"), check=True, capture_output=True, timeout=30)
        killed_at = time.time()  # the signal is sent before ctl answers
        time.sleep(1.5)
        subprocess.run(cli("ctl", "--run", str(out), "spawn", "--id", "a5"), check=True, capture_output=True, timeout=30)
        alive_at = None
        deadline = time.monotonic() + 60
        while alive_at is None and viewer.poll() is None and time.monotonic() < deadline:
            if any(m["id"] == "a5" and m["alive"] for m in snapshot(str(out), listen_s=0.1)["members"]):
                alive_at = time.time()  # its token, as a monitor sees it
        time.sleep(1.0)
        subprocess.run(cli("fault", "--run", str(out), "partition", "a0,a1", "a5"), check=True, capture_output=True,
                       timeout=30)
        partitioned_at = time.time()
        time.sleep(1.5)
        subprocess.run(cli("fault", "--run", str(out), "heal"), check=True, capture_output=True, timeout=30)
        healed_at = time.time()
        time.sleep(2.0)
        viewer.send_signal(signal.SIGINT)  # Ctrl-C ends the recording and keeps its frames
        output, _ = viewer.communicate(timeout=60)
        assert viewer.returncode == 0, output.decode()[-2000:]
    finally:
        live.close()
    states = json.loads((frames / "frames.json").read_text())
    assert len(states) >= 20 and (frames / "frame-0000.png").read_bytes()[:8] == PNG_MAGIC
    ticks = [s["tick"] for s in states if s["tick"] is not None]
    assert ticks == sorted(ticks) and ticks[-1] > ticks[0]  # the frames follow the run
    assert listed == {"a0", "a1", "a2"}
    assert any(set(s["members"]) == listed and {r["id"] for r in s["robots"]} == listed for s in states)
    gone = [i for i, s in enumerate(states) if any(r["id"] == "a2" and r["state"] == "gone" for r in s["robots"])]
    assert gone, "the kill never showed"
    assert all(r["state"] in ("learning", "avoiding") for s in states[:gone[0] - 10] for r in s["robots"]
               if r["id"] != "a2")
    joined = [i for i, s in enumerate(states) if any(r["id"] == "a5" for r in s["robots"])]
    assert joined and joined[0] > gone[0], "the spawn never showed"
    assert states[gone[0]]["time"] - killed_at <= 1.0  # a kill is visible within a second
    assert alive_at is not None and states[joined[0]]["time"] - alive_at <= 1.0  # so is a spawn, from its token on
    split = [s for s in states if s["partition"]]
    assert split and split[0]["time"] - partitioned_at <= 1.0 and split[0]["partition"] == [["a0", "a1"], ["a5"]]
    assert {r["id"]: r["group"] for r in split[0]["robots"] if r["group"] is not None} == {"a0": 0, "a1": 0, "a5": 1}
    assert any(not s["partition"] and s["time"] - healed_at <= 1.0 for s in states if s["time"] > healed_at)
