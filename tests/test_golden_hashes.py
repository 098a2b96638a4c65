"""The same seed gives the same tables on every x86-64 CPU (docs/design.md, "The same bits on every CPU").

tests/data/golden_hashes.json holds short runs and their q_swarm_sha256 (made by scripts/golden_hashes.py). Each is
run here as it is, and again with numpy's AVX-512 kernels turned off (NPY_DISABLE_CPU_FEATURES): an AVX2 machine's
numpy. Both must give the recorded hash.
"""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numba
import numpy
import osqp
import pytest

from qrts_swarm.core import portable

ROOT = Path(__file__).resolve().parent.parent
spec = importlib.util.spec_from_file_location("golden_hashes", ROOT / "scripts" / "golden_hashes.py")
golden_hashes = importlib.util.module_from_spec(spec)
spec.loader.exec_module(golden_hashes)
GOLDEN = json.loads(golden_hashes.GOLDEN.read_text())

pytestmark = pytest.mark.timeout(900)


def _versions_match() -> bool:
    made = GOLDEN["made_with"]
    return (made["numpy"], made["numba"], made["osqp"]) == (numpy.__version__, numba.__version__, osqp.__version__)


def test_portable_functions_are_the_c_librarys_on_strided_arrays():
    poses = numpy.asfortranarray(numpy.random.default_rng(0).uniform(-4, 4, (3, 257)))  # rows are strided
    for name, reference in (("sin", math.sin), ("cos", math.cos)):
        assert getattr(portable, name)(poses[2]).tolist() == [reference(v) for v in poses[2]]
    assert portable.arctan2(poses[1], poses[0]).tolist() == [math.atan2(y, x) for y, x in zip(poses[1], poses[0])]


def test_the_golden_file_lists_the_scripts_commands_and_the_package_versions():
    assert [run["command"] for run in GOLDEN["runs"]] == golden_hashes.COMMANDS
    made = GOLDEN["made_with"]
    if not _versions_match():
        pytest.skip(f"the hashes hold for numpy {made['numpy']}, numba {made['numba']}, osqp {made['osqp']}; "
                    f"installed: {numpy.__version__}, {numba.__version__}, {osqp.__version__}")


@pytest.mark.parametrize("simd", ["as_is", "without_avx512"])
@pytest.mark.parametrize("run", GOLDEN["runs"], ids=lambda run: " ".join(run["command"].split()[1:6]))
def test_a_golden_run_gives_its_recorded_hash(run, simd):
    if not _versions_match():
        pytest.skip("other package versions than the golden file's (the contract is per version)")
    env = None
    if simd == "without_avx512":
        env = golden_hashes.no_avx512_env()
        if env is None:
            pytest.skip("this CPU has no AVX-512: the run as it is already takes numpy's AVX2 kernels")
    assert golden_hashes.table_hash(run["command"], env) == run["q_swarm_sha256"]
