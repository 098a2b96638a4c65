"""`--executor ray` on a real Ray cluster that this module starts as its own processes (`ray start --head
--block`, 2 CPUs, a temporary directory, free ports, its own token) and stops in a `finally`: the --quick
study through --address against the local pool run by run, a Ray worker killed with SIGKILL mid-run,
Ctrl-C, progress from the workers, and the one-line errors (flags, a wrong token, an address that is not Ray)."""

from __future__ import annotations

import http.server
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from qrts_swarm.ops.analysis import study

pytestmark = pytest.mark.timeout(600)
QUICK_RUNS = sorted(s.name for s in study.plan(study.QUICK))
TIMING = {"train_wall_s", "ticks_per_s", "wall_s"}  # what a run measures of its machine, not what it computed


def _ray_or_skip() -> None:
    try:
        import ray  # noqa: F401
    except ImportError:
        if os.environ.get("CI"):  # the test extra brings Ray: in CI these tests must run, not skip
            pytest.fail("Ray is not installed: pip install -e '.[test]'")
        pytest.skip("Ray is not installed (pip install -e '.[test]')")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _session(sid: int) -> dict[int, str]:
    """pid -> title (argv[0]) of every process in session `sid`."""
    found = {}
    for entry in Path("/proc").iterdir():
        try:
            if entry.name.isdigit() and os.getsid(int(entry.name)) == sid:
                found[int(entry.name)] = (entry / "cmdline").read_bytes().split(b"\0")[0].decode(errors="replace")
        except (OSError, ValueError):  # gone meanwhile
            pass
    return found


@dataclass
class Cluster:
    address: str
    env: dict[str, str]  # a driver's environment: the cluster's token
    session: int  # the session of every process the head started (its workers have groups of their own)

    def task_processes(self) -> dict[int, str]:
        """pid -> title of this cluster's workers that are running a run now ("ray::run NAME")."""
        return {pid: title for pid, title in _session(self.session).items() if title.startswith("ray::run ")}

    def available_cpus(self) -> float:
        probe = ("import ray; ray.init(address=%r, logging_level='ERROR'); "
                 "print(ray.available_resources().get('CPU', 0.0))" % self.address)
        done = subprocess.run([sys.executable, "-c", probe], env=self.env, capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
        return float(done.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def cluster():
    _ray_or_skip()
    temp = Path(tempfile.mkdtemp(prefix="qray", dir="/tmp"))  # short: Ray's socket paths must fit 107 bytes
    (temp / "auth_token").write_text(secrets.token_hex(32))  # Ray's default token auth, with a token of its own
    env = {**os.environ, "RAY_AUTH_TOKEN_PATH": str(temp / "auth_token")}
    port = _free_port()
    command = [str(Path(sys.executable).with_name("ray")), "start", "--head", "--block", "--port", str(port),
               "--num-cpus", "2", "--include-dashboard=false", "--disable-usage-stats", "--temp-dir", str(temp),
               "--object-store-memory", str(100 * 2**20),  # small: it sits beside the other tests' memory
               *[arg for flag in ("--dashboard-port", "--dashboard-agent-listen-port")
                 for arg in (flag, str(_free_port()))]]  # free ports: another Ray on this machine keeps its own
    log = open(temp / "start.log", "w")
    head = subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + 180
        while "block forever" not in (temp / "start.log").read_text():
            assert head.poll() is None and time.monotonic() < deadline, (temp / "start.log").read_text()
            time.sleep(0.25)
        yield Cluster(f"127.0.0.1:{port}", env, head.pid)
    finally:
        head.send_signal(signal.SIGTERM)  # --block: the head stops every process it started, then exits
        try:
            head.wait(60)
        except subprocess.TimeoutExpired:
            pass
        log.close()
        for signum in (0, signal.SIGKILL):  # first give its processes time to end, then end what is left
            deadline = time.monotonic() + 15
            while (left := _session(head.pid)) and time.monotonic() < deadline:
                for pid in left if signum else ():  # only processes of the session the head started, by pid
                    try:
                        os.kill(pid, signum)
                    except ProcessLookupError:
                        pass
                time.sleep(0.25)
        shutil.rmtree(temp, ignore_errors=True)
        assert not _session(head.pid) and not temp.exists()  # the cluster stopped and its files are gone


def _study(out: Path, *flags: str, env: dict[str, str] | None = None, background: bool = False):
    command = [sys.executable, "-m", "qrts_swarm.cli.main", "experiment", "study", "--quick", "--out", str(out),
               "--quiet", *flags]
    if background:
        return subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    return subprocess.run(command, env=env, capture_output=True, text=True, timeout=500)


def _ray_flags(cluster: Cluster) -> tuple[str, ...]:
    return ("--executor", "ray", "--address", cluster.address)


@pytest.fixture(scope="module")
def local_runs(tmp_path_factory):
    """The --quick study on the local pool: the reference every Ray run must equal."""
    out = tmp_path_factory.mktemp("local") / "study"
    done = _study(out)
    assert done.returncode == 0, done.stdout + done.stderr
    return json.loads((out / "results.json").read_text())["runs"]


def _computed(run: dict) -> dict:
    """A run's result without what it measured of its machine (wall times, ticks/s)."""
    return {k: _computed(v) if isinstance(v, dict) else v for k, v in run.items() if k not in TIMING}


def _assert_same_runs(runs: dict, local_runs: dict) -> None:
    assert sorted(runs) == QUICK_RUNS == sorted(local_runs)
    for name, run in runs.items():
        assert (run["q_swarm_sha256"], run["q_local_sha256"]) == (local_runs[name]["q_swarm_sha256"],
                                                                  local_runs[name]["q_local_sha256"]), name
        assert _computed(run) == _computed(local_runs[name]), name


def _done_lines(output: str) -> list[str]:
    return sorted(line.split(" done ")[1].split(" (")[0] for line in output.splitlines() if " done " in line)


def test_the_quick_study_on_ray_matches_the_local_pool_run_by_run(cluster, local_runs, tmp_path):
    out = tmp_path / "study"
    done = _study(out, *_ray_flags(cluster), env=cluster.env)
    assert done.returncode == 0, done.stdout + done.stderr
    results = json.loads((out / "results.json").read_text())
    _assert_same_runs(results["runs"], local_runs)
    assert results["executor"]["kind"] == "ray" and results["executor"]["cpus"] == 2
    assert f"--executor ray --address {cluster.address}" in results["command"]
    assert [entry["runs"] for entry in results["invocations"]] == [len(QUICK_RUNS)]
    assert _done_lines(done.stdout) == QUICK_RUNS  # each run reported once
    assert sorted(p.stem for p in (out / "runs").glob("*.json")) == QUICK_RUNS


def test_a_worker_killed_mid_run_is_retried_and_every_run_is_there_once(cluster, local_runs, tmp_path):
    out = tmp_path / "study"
    driver = _study(out, *_ray_flags(cluster), env=cluster.env, background=True)
    try:
        deadline = time.monotonic() + 120
        while not (running := cluster.task_processes()):
            assert driver.poll() is None and time.monotonic() < deadline, "no Ray worker ever ran a run"
            time.sleep(0.02)
        victim, title = next(iter(running.items()))
        os.kill(victim, signal.SIGKILL)
        output, _ = driver.communicate(timeout=400)
    finally:
        if driver.poll() is None:
            driver.kill()
    assert driver.returncode == 0, output
    assert f"Worker PID: {victim}" in output  # Ray saw the worker die while it held the run (and retried it)
    killed = title.removeprefix("ray::run ")
    results = json.loads((out / "results.json").read_text())
    assert killed in results["runs"]
    _assert_same_runs(results["runs"], local_runs)  # the retried run computed what the local pool did
    assert _done_lines(output) == QUICK_RUNS  # none lost, none counted twice
    assert [entry["runs"] for entry in results["invocations"]] == [len(QUICK_RUNS)]
    assert sorted(p.name for p in (out / "runs").iterdir()) == [f"{name}.json" for name in QUICK_RUNS]


def test_ctrl_c_cancels_the_runs_frees_the_cpus_and_the_same_command_resumes(cluster, local_runs, tmp_path):
    out = tmp_path / "study"
    driver = _study(out, *_ray_flags(cluster), env=cluster.env, background=True)
    try:
        deadline = time.monotonic() + 120
        while len(list((out / "runs").glob("*.json"))) < 2 or not cluster.task_processes():
            assert driver.poll() is None and time.monotonic() < deadline, "the grid ended before it was interrupted"
            time.sleep(0.02)
        driver.send_signal(signal.SIGINT)
        output, _ = driver.communicate(timeout=30)
    finally:
        if driver.poll() is None:
            driver.kill()
    assert driver.returncode != 0 and "Aborted" in output, output
    deadline = time.monotonic() + 30
    while cluster.task_processes():  # every running run's worker is killed
        assert time.monotonic() < deadline, cluster.task_processes()
        time.sleep(0.1)
    assert cluster.available_cpus() == 2.0  # nothing holds a CPU
    finished = sorted(p.stem for p in (out / "runs").glob("*.json"))
    assert 2 <= len(finished) < len(QUICK_RUNS)
    again = _study(out, *_ray_flags(cluster), env=cluster.env)
    assert again.returncode == 0, again.stdout + again.stderr
    results = json.loads((out / "results.json").read_text())
    assert results["reused_runs"] == finished
    assert sorted(_done_lines(again.stdout) + finished) == QUICK_RUNS  # each run trained by one invocation
    _assert_same_runs(results["runs"], local_runs)


def test_the_workers_progress_reaches_the_driver(cluster, monkeypatch):
    from qrts_swarm.ops.analysis import executors
    from qrts_swarm.ops.analysis.experiments import run_job

    monkeypatch.setenv("RAY_AUTH_TOKEN_PATH", cluster.env["RAY_AUTH_TOKEN_PATH"])
    jobs = [run_job(spec) for spec in study.plan(study.QUICK)[:2]]
    seen: dict[str, list[int]] = {job.name: [] for job in jobs}
    with executors.RayExecutor(cluster.address, jobs=2) as executor:
        finished = [job.name for job, _ in executor.completed(jobs, lambda name, tick: seen[name].append(tick))]
    assert sorted(finished) == sorted(seen)
    for job in jobs:  # ticks from inside the run, before its end
        assert any(0 < tick < job.ticks for tick in seen[job.name]), seen


def test_a_driver_without_the_clusters_token_is_one_line_and_exit_2(cluster, tmp_path):
    (tmp_path / "wrong_token").write_text(secrets.token_hex(32))
    done = _study(tmp_path / "study", *_ray_flags(cluster),
                  env={**cluster.env, "RAY_AUTH_TOKEN_PATH": str(tmp_path / "wrong_token")})
    assert done.returncode == 2 and f"--address {cluster.address}: Ray could not connect" in done.stderr, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and not (tmp_path / "study").exists()


@pytest.mark.parametrize("flags, message", [
    (("--executor", "ray", "--address", "no-port"), "use HOST:PORT"),
    (("--executor", "ray", "--address", f"127.0.0.1:{_free_port()}"), "no Ray head answers there"),
    (("--address", "127.0.0.1:6379"), "only with --executor ray"),
])
def test_a_bad_address_is_one_line_and_exit_2(flags, message, tmp_path):
    _ray_or_skip()
    done = _study(tmp_path / "study", *flags)
    assert done.returncode == 2 and message in done.stderr, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and not (tmp_path / "study").exists()


def test_an_address_where_something_else_answers_is_one_line_and_exit_2(tmp_path):
    _ray_or_skip()
    server = http.server.HTTPServer(("127.0.0.1", 0), http.server.BaseHTTPRequestHandler)  # answers, not gRPC
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        started = time.monotonic()
        done = _study(tmp_path / "study", "--executor", "ray", "--address", f"127.0.0.1:{server.server_port}")
    finally:
        server.shutdown()
        server.server_close()
    assert done.returncode == 2 and "not a Ray head" in done.stderr, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and time.monotonic() - started < 60  # ray.init alone: minutes


def test_ray_missing_is_one_line_naming_the_extra(tmp_path):
    hide_ray = ("import sys; sys.modules['ray'] = None; from qrts_swarm.cli.main import main; "
                "sys.argv = ['qrts-swarm', *sys.argv[1:]]; main()")  # this interpreter, as if Ray were not installed
    done = subprocess.run([sys.executable, "-c", hide_ray, "experiment", "study", "--quick", "--out",
                           str(tmp_path / "study"), "--executor", "ray"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "pip install 'qrts-swarm[cluster]'" in done.stderr, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1
