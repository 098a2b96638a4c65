"""Table hashes of a fixed set of runs, to show a refactor changes no result bit for bit.

    python scripts/behaviour_hashes.py --out before.json          # record
    python scripts/behaviour_hashes.py --check before.json        # run again and compare (exit 1 on a change)

The set: the in-process engine (coordinator, p2p, p2p with a 0.5 m range, independent; step delay 0
and 1) and the bus engine as separate processes (the same four, step delay 0 and 1); each
gives q_swarm_sha256 and every agent's table hash. Hashes depend on numpy's and numba's builds:
compare on one machine.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from qrts_swarm.core.config import Config, LearningConfig, LinkConfig
from qrts_swarm.engine import rundir
from qrts_swarm.engine.train import train

INPROCESS = [(aggregation, comm_range, delay) for aggregation, comm_range in
             (("coordinator", 0.0), ("p2p", 0.0), ("p2p", 0.5), ("independent", 0.0)) for delay in (0, 1)]
BUS = [(aggregation, comm_range, delay) for aggregation, comm_range in
       (("coordinator", 0.0), ("p2p", 0.0), ("p2p", 0.5), ("independent", 0.0)) for delay in (0, 1)]


def record() -> dict[str, dict]:
    hashes = {}
    for aggregation, comm_range, delay in INPROCESS:
        cfg = Config(agents=4, episodes=2, iterations=1500, seed=5, aggregation=aggregation, links=LinkConfig(comm_range=comm_range),
                     learning=LearningConfig(step_delay=delay))
        result = train(cfg)
        hashes[f"inprocess_{aggregation}_r{comm_range}_d{delay}"] = {
            "q_swarm_sha256": rundir.q_swarm_sha256(result.q_swarm),
            "q_local_sha256": [rundir.q_swarm_sha256(q) for q in result.q_local]}
    for aggregation, comm_range, delay in BUS:
        with tempfile.TemporaryDirectory() as tmp:
            subprocess.run([sys.executable, "-m", "qrts_swarm.cli.main", "run", "--engine", "bus", "--agents", "3",
                            "--episodes", "2", "--iterations", "300", "--aggregation", aggregation,
                            "--step-delay", str(delay), "--comm-range", str(comm_range), "--seed", "11", "--out", tmp,
                            "--quiet"],
                           check=True, capture_output=True, timeout=300)
            summary = json.loads((Path(tmp) / "summary.json").read_text())
        hashes[f"bus_{aggregation}_r{comm_range}_d{delay}"] = {k: summary[k] for k in ("q_swarm_sha256", "q_local_sha256")}
    return hashes


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--out", type=Path, help="write the hashes here")
    group.add_argument("--check", type=Path, help="compare with the hashes recorded in this file")
    args = parser.parse_args()
    hashes = record()
    if args.out:
        rundir.write_json(args.out, hashes)
        print(f"wrote {len(hashes)} runs' hashes to {args.out}")
        return 0
    before = json.loads(args.check.read_text())
    changed = sorted(name for name in before if before[name] != hashes.get(name))
    for name in sorted(before):
        print(f"{'CHANGED' if name in changed else 'equal':>8}  {name}")
    return 1 if changed else 0


if __name__ == "__main__":
    sys.exit(main())
