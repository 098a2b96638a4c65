"""The README's live-view picture: a bus run of 4 agents, `qrts-swarm view` recording, a2 killed, a5 spawned.

    python scripts/live_view_demo.py --out docs/figures/live_view.png

Writes the first frame that shows both the killed robot (grey, `gone`) and the spawned one, and
keeps every frame in --frames (default: a temporary folder).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def qrts(*args: str) -> list[str]:
    return [sys.executable, "-m", "qrts_swarm", *args]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="the PNG to write")
    parser.add_argument("--frames", type=Path, default=None, help="keep every frame here")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="qrts-view-"))
    run, frames = work / "run", args.frames or work / "frames"
    launcher = subprocess.Popen(qrts("run", "--agents", "4", "--episodes", "1", "--iterations", "20000", "--seed", "3",
                                     "--out", str(run), "--quiet"), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        while not (run / "run.json").exists():
            time.sleep(0.1)
        time.sleep(8)  # the swarm spreads out
        viewer = subprocess.Popen(qrts("view", "--run", str(run), "--frames", str(frames), "--seconds", "8"))
        time.sleep(2)
        subprocess.run(qrts("ctl", "--run", str(run), "kill", "a2"), check=True, capture_output=True)
        time.sleep(1)
        subprocess.run(qrts("ctl", "--run", str(run), "spawn", "--id", "a5"), check=True, capture_output=True)
        viewer.wait(timeout=60)
    finally:
        launcher.send_signal(2)
        launcher.wait(timeout=60)
    states = json.loads((frames / "frames.json").read_text())
    both = [i for i, s in enumerate(states) if {r["id"]: r["state"] for r in s["robots"]}.get("a2") == "gone"
            and any(r["id"] == "a5" for r in s["robots"])]
    if not both:
        print("no frame shows both the kill and the spawn; see", frames, file=sys.stderr)
        return 1
    shutil.copyfile(frames / f"frame-{both[0]:04d}.png", args.out)
    print(f"wrote {args.out} (frame {both[0]}, tick {states[both[0]]['tick']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
