"""Where a grid's runs execute: this machine's process pool (`--executor local`, the default) or a Ray
cluster (`--executor ray [--address HOST:PORT]`, the `cluster` extra; docs/cluster.md).

    executor = LocalExecutor(jobs=2)                 # or RayExecutor("10.0.0.1:6379", jobs=2)
    for job, result in executor.completed(jobs, on_progress):
        ...                                          # the driver writes result to <out>/runs/<name>.json

Every grid (experiments, study, resilience) hands its runs to experiments.run_jobs as Jobs, and run_jobs
hands them to one executor; the executor only runs them and gives back each result once, as it finishes.
What it does not do is the same for both: the driver's run directory is the one source of truth (the
driver writes each result there atomically, and a run already there is never sent out), the progress
bar, the log lines. Workers write nothing the driver needs: a Job's function returns its result.

On Ray each Job is one task (not a Tune trial; docs/cluster.md says why): it holds `cpus` CPUs, runs
whole on one node, and is run again by Ray if its worker process or its node dies (RETRIES); an
exception raised by the run itself is not retried, as in the local pool. Ctrl-C cancels every task
still pending or running (their workers are killed) before the driver disconnects.
"""

from __future__ import annotations

import concurrent.futures as futures
import contextlib
import logging
import multiprocessing
import os
import queue as queue_module
import socket
import sys
import tempfile
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Protocol

from qrts_swarm import __version__

THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")  # one core per run: BLAS threads
# would fight the other runs for the cores
RETRIES = 3  # times Ray runs a task again after its worker process or node died (Ray's own default, stated)
POLL_S = 0.25  # how often the driver collects finished runs and the workers' progress
PROBE_TIMEOUT_S = 5.0  # ray.init waits minutes on an address nothing answers at: look first
HTTP2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + b"\x00\x00\x00\x04\x00\x00\x00\x00\x00"  # and an empty SETTINGS
HTTP2_SETTINGS = 0x4  # the frame type a gRPC server's first frame has


class ExecutorError(RuntimeError):
    """The executor cannot start (Ray missing, a bad or silent --address, another qrts-swarm on a node): one
    line that names the fix."""


@dataclass(frozen=True)
class Job:
    """One run for an executor: `fn(*args)` returns its (small, JSON-ready) result."""

    name: str
    fn: Callable[..., dict[str, Any]]  # a module-level function, so workers import it by name
    args: tuple
    ticks: int  # for the progress bar
    cpus: int = 1  # CPUs it holds while it runs: an in-process run 1, a bus run its process count


class Executor(Protocol):
    """What run_jobs needs of an executor (a context manager: leaving it releases what it holds)."""

    kind: str

    def describe(self) -> dict[str, Any]: ...

    def completed(self, jobs: list[Job], on_progress: Callable[[str, int], None]) -> Iterator[tuple[Job, dict]]:
        """Run every job; yield each (job, result) once, as it finishes; on_progress(name, tick) meanwhile.
        Closing the iterator early cancels the runs not yet yielded."""

    def __enter__(self) -> "Executor": ...

    def __exit__(self, *exc: Any) -> None: ...


# ---- progress, from a run's worker to the driver's bar -----------------------------------------

_sink: Any = None  # in a worker: where report() sends (run name, tick); set by the executor that started it


def _init_worker(sink: Any) -> None:
    global _sink
    _sink = sink


def report(name: str, tick: int) -> None:
    """A run's progress (ticks done), from inside the worker; nothing outside an executor's worker."""
    if _sink is not None:
        _sink.put((name, tick))


# ---- local: a pool of spawned processes on this machine ----------------------------------------

class LocalExecutor(contextlib.AbstractContextManager):
    """`jobs` spawned worker processes on this machine, runs started in the order given (largest first)."""

    kind = "local"

    def __init__(self, jobs: int):
        self.jobs = max(1, jobs)

    def describe(self) -> dict[str, Any]:
        return {"kind": self.kind, "jobs": self.jobs}

    def __exit__(self, *exc: Any) -> None:
        return None

    def completed(self, jobs: list[Job], on_progress: Callable[[str, int], None]) -> Iterator[tuple[Job, dict]]:
        if not jobs:
            return
        for var in THREAD_VARS:
            os.environ.setdefault(var, "1")
        # a job of c CPUs takes c of the `jobs` cores: bus runs (more processes than cores) go one at a time
        workers = max(1, min(len(jobs), self.jobs // max(job.cpus for job in jobs)))
        context = multiprocessing.get_context("spawn")
        progress_queue = context.Queue()
        with futures.ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_init_worker,
                                         initargs=(progress_queue,)) as pool:
            pending = {pool.submit(job.fn, *job.args): job for job in jobs}
            try:
                while pending:
                    finished, _ = futures.wait(pending, timeout=POLL_S, return_when=futures.FIRST_COMPLETED)
                    _drain(progress_queue, on_progress)
                    for future in finished:
                        job = pending.pop(future)
                        yield job, future.result()  # a worker's exception surfaces here
            except BaseException:  # a failed run, Ctrl-C or the caller stopping: start none of the queued runs
                pool.shutdown(wait=False, cancel_futures=True)
                raise


def _drain(progress_queue: Any, on_progress: Callable[[str, int], None]) -> None:
    while True:
        try:
            name, tick = progress_queue.get_nowait()
        except queue_module.Empty:
            return
        on_progress(name, tick)


# ---- ray: one task per run on a Ray cluster ----------------------------------------------------

def _run_on_worker(fn: Callable[..., dict[str, Any]], args: tuple, sink: Any) -> tuple[str, dict[str, Any]]:
    """A Ray task: the run, and the qrts-swarm version that ran it (every node must run the driver's)."""
    _init_worker(sink)
    return __version__, fn(*args)


class _Progress:
    """A Ray actor on the driver's node: the latest tick each run's worker reported, taken by the driver."""

    def __init__(self) -> None:
        self.ticks: dict[str, int] = {}

    def report(self, name: str, tick: int) -> None:
        self.ticks[name] = tick

    def take(self) -> dict[str, int]:
        taken, self.ticks = self.ticks, {}
        return taken


class _ActorSink:
    """report()'s sink in a Ray worker: a call to the progress actor that nobody waits for."""

    def __init__(self, actor: Any):
        self.actor = actor

    def put(self, item: tuple[str, int]) -> None:
        self.actor.report.remote(*item)


def parse_address(address: str) -> tuple[str, int]:
    """HOST:PORT of a Ray head (its `ray start --head --port PORT`), or ExecutorError."""
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ExecutorError(f"--address {address}: use HOST:PORT, the head's address "
                            "(`ray start --head --port PORT` prints it)")
    return host.strip("[]"), int(port)


def probe_head(address: str) -> None:
    """One bounded look at a Ray head before ray.init, which retries for minutes on a port that is closed or
    is not Ray's: the head's GCS is a gRPC server, so it answers HTTP/2's client preface with a SETTINGS
    frame (RFC 9113, 3.4). ExecutorError (one line) if nothing, or something else, answers."""
    host, port = parse_address(address)
    try:
        with socket.create_connection((host, port), timeout=PROBE_TIMEOUT_S) as conn:
            if os.environ.get("RAY_USE_TLS", "0").lower() in ("1", "true"):
                return  # a TLS head waits for a TLS handshake first: ray.init does that one
            conn.sendall(HTTP2_PREFACE)
            answer = b""
            while len(answer) < 9 and (chunk := conn.recv(9 - len(answer))):
                answer += chunk
    except OSError as exc:
        raise ExecutorError(f"--address {address}: no Ray head answers there ({exc.strerror or exc}); start one "
                            f"with `ray start --head --port {port}` or pass its address") from None
    if len(answer) < 9 or answer[3] != HTTP2_SETTINGS:
        raise ExecutorError(f"--address {address}: something answers there but it is not a Ray head (no gRPC); "
                            "pass the port `ray start --head --port PORT` was given")


@contextlib.contextmanager
def _native_stderr_held() -> Iterator[None]:
    """Ray's C++ core writes its connection warnings straight to file descriptor 2: held here, and written
    out only if connecting succeeds, so a failed connection is our one line."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as held:
        os.dup2(held.fileno(), 2)
        connected = False
        try:
            yield
            connected = True
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            if connected:
                held.seek(0)
                os.write(2, held.read())


class RayExecutor(contextlib.AbstractContextManager):
    """A Ray cluster: at `address` (HOST:PORT), else RAY_ADDRESS's, else a Ray started for this command with
    `jobs` CPUs. Connects at once, so a missing Ray or a bad address is an ExecutorError before any run."""

    kind = "ray"

    def __init__(self, address: str | None, jobs: int):
        try:
            import ray
        except ImportError:
            raise ExecutorError("--executor ray: Ray is not installed; pip install 'qrts-swarm[cluster]'") from None
        self._ray, self.address = ray, address
        if address:
            probe_head(address)
        options: dict[str, Any] = {"logging_level": logging.WARNING, "log_to_driver": False,
                                   "runtime_env": {"env_vars": {var: "1" for var in THREAD_VARS}}}
        if not address and not os.environ.get("RAY_ADDRESS"):
            options.update(num_cpus=max(1, jobs), include_dashboard=False)  # a Ray of its own, for this command
        try:
            with _native_stderr_held():
                ray.init(address=address or None, **options)
        except (ConnectionError, RuntimeError, ValueError) as exc:  # AuthenticationError is a ConnectionError
            raise ExecutorError(f"--address {address or os.environ.get('RAY_ADDRESS', '(a local Ray)')}: Ray "
                                f"could not connect: {' '.join(str(exc).split())}") from None
        self._task = ray.remote(_run_on_worker)
        self._actor: Any = None

    def _nodes(self) -> list[dict[str, Any]]:
        return [n for n in self._ray.nodes() if n["Alive"]]

    def describe(self) -> dict[str, Any]:
        nodes = self._nodes()
        return {"kind": self.kind, "address": self.address or os.environ.get("RAY_ADDRESS") or "local",
                "nodes": len(nodes), "cpus": sum(int(n["Resources"].get("CPU", 0)) for n in nodes),
                "ray": self._ray.__version__}

    def __exit__(self, *exc: Any) -> None:
        self._ray.shutdown()  # the job ends: Ray ends its workers and the progress actor

    def _progress_actor(self) -> Any:
        if self._actor is None:
            from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

            here = NodeAffinitySchedulingStrategy(self._ray.get_runtime_context().get_node_id(), soft=False)
            self._actor = self._ray.remote(num_cpus=0, max_restarts=-1)(_Progress).options(
                scheduling_strategy=here).remote()  # beside the driver: it lives as long as the driver does
        return self._actor

    def completed(self, jobs: list[Job], on_progress: Callable[[str, int], None]) -> Iterator[tuple[Job, dict]]:
        if not jobs:
            return
        ray = self._ray
        actor = self._progress_actor()
        largest = max(int(n["Resources"].get("CPU", 0)) for n in self._nodes())
        # a job wanting more CPUs than any node has would wait for ever: it gets a whole node instead
        pending = {self._task.options(num_cpus=max(1, min(job.cpus, largest)), max_retries=RETRIES,
                                      retry_exceptions=False, name=f"run {job.name}")
                   .remote(job.fn, job.args, _ActorSink(actor)): job for job in jobs}  # queued largest first
        try:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=len(pending), timeout=POLL_S)
                self._drain(actor, on_progress)
                for ref in ready:
                    job = pending.pop(ref)
                    version, result = ray.get(ref)  # a run's exception, or a task out of retries, surfaces here
                    if version != __version__:
                        raise ExecutorError(f"run {job.name} ran on a node with qrts-swarm {version}, the driver "
                                            f"has {__version__}: install the same version on every node")
                    yield job, result
        finally:  # a failed run, Ctrl-C or the caller stopping: cancel the rest, killing the workers that run them
            for ref in pending:
                ray.cancel(ref, force=True)

    def _drain(self, actor: Any, on_progress: Callable[[str, int], None]) -> None:
        try:
            ticks = self._ray.get(actor.take.remote(), timeout=10)
        except self._ray.exceptions.RayError:  # the actor is restarting: this poll has no progress, runs go on
            return
        for name, tick in ticks.items():
            on_progress(name, tick)


def create(kind: str, jobs: int, address: str | None = None) -> LocalExecutor | RayExecutor:
    """The executor `--executor kind` names; ExecutorError (one line) if it cannot start."""
    if kind == "local":
        if address:
            raise ExecutorError(f"--address {address}: only with --executor ray")
        return LocalExecutor(jobs)
    if kind == "ray":
        return RayExecutor(address, jobs)
    raise ExecutorError(f"--executor {kind}: use local or ray")
