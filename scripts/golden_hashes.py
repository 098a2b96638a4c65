"""tests/data/golden_hashes.json: short runs and the tables' hash each must give on every x86-64 CPU.

    python scripts/golden_hashes.py            # run every command, write the hashes it gave (after a change of results)
    python scripts/golden_hashes.py --check    # run them again and compare (tests/test_golden_hashes.py does this)

The contract (docs/design.md, "The same bits on every CPU"): the same package versions and the same seed give the
same bits. Each entry is a `qrts-swarm` command line (without --out); the hash is its summary's q_swarm_sha256.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

GOLDEN = Path(__file__).resolve().parent.parent / "tests" / "data" / "golden_hashes.json"
COMMANDS = [
    "run --engine inprocess --agents 4 --episodes 1 --iterations 3000 --seed 0",
    "run --engine inprocess --agents 8 --aggregation p2p --comm-range 0.5 --episodes 1 --iterations 2000 --seed 1",
    "run --engine inprocess --agents 4 --aggregation relay --loss 0.3 --staleness 1 --episodes 1 --iterations 2000 "
    "--seed 2",
    "run --engine inprocess --agents 3 --aggregation independent --episodes 2 --iterations 1000 --seed 3 "
    "--config qrts_swarm/data/arms/text.json",
    "run --engine bus --agents 3 --episodes 1 --iterations 1000 --seed 4",
]


def no_avx512_env() -> dict[str, str] | None:
    """The environment that turns numpy's AVX-512 kernels off, or None on a CPU without them."""
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

    wide = [f for f in __cpu_dispatch__ if (f.startswith("AVX512") or f == "X86_V4") and __cpu_features__.get(f)]
    return {**os.environ, "NPY_DISABLE_CPU_FEATURES": " ".join(wide)} if wide else None


def table_hash(command: str, env: dict[str, str] | None = None) -> str:
    """Run `qrts-swarm COMMAND --quiet` from the repository's root in a temporary run directory; its q_swarm_sha256."""
    with tempfile.TemporaryDirectory() as out:
        subprocess.run([sys.executable, "-m", "qrts_swarm", *command.split(), "--quiet", "--out", out],
                       cwd=GOLDEN.parent.parent.parent, env=env, check=True, capture_output=True, timeout=600)
        return json.loads((Path(out) / "summary.json").read_text())["q_swarm_sha256"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--check", action="store_true", help="compare with the file instead of writing it")
    args = parser.parse_args()
    if args.check:
        golden = json.loads(GOLDEN.read_text())["runs"]
        changed = [g["command"] for g in golden if table_hash(g["command"]) != g["q_swarm_sha256"]]
        print("\n".join(f"changed: {c}" for c in changed) or f"all {len(golden)} hashes as recorded")
        return 1 if changed else 0
    runs = [{"command": c, "q_swarm_sha256": table_hash(c)} for c in COMMANDS]
    import numpy, numba, osqp  # noqa: E401  the versions the contract holds for

    GOLDEN.write_text(json.dumps({"schema": "qrts-swarm/golden-hashes/1", "made_with": {
        "python": sys.version.split()[0], "numpy": numpy.__version__, "numba": numba.__version__,
        "osqp": osqp.__version__}, "runs": runs}, indent=1) + "\n")
    print(f"wrote {GOLDEN}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
