"""The run directory (docs/design.md, "The run directory"), written atomically, and the checkpoint format.

    run.json        at start: run id, engine, the endpoint to connect to, the config
    summary.json    at the end: the figures of the run (SUMMARY_SCHEMA)
    rewards.npz     per-iteration rewards (T, A) and inside flags (T, A)
    tables.npz      q (S, 3) the swarm table, q_local (A, S, 3), meta (a JSON string)
    poses.npz       poses (T', 3, A) float32 every `every`-th tick, avoiding (T', A) (write_poses)

The engine writes data only; the pictures beside it (mcr.png, trajectories.png, srp.png) are drawn
from these files by ops/analysis/figures.py.

Every file is written to a temporary file in the same folder, fsynced, then renamed, so a crash
never leaves a half-written file under the final name.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from qrts_swarm.core.state import N_ACTIONS, N_STATES

log = logging.getLogger("qrts_swarm.engine.rundir")
SUMMARY_SCHEMA = "qrts-swarm/summary/1"
TABLES_SCHEMA = "qrts-swarm/tables/1"


_UMASK = os.umask(0o022)
os.umask(_UMASK)


class CheckpointError(ValueError):
    """A table file is missing, corrupt or of the wrong shape; the message names the file."""


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the file the mode open() would
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)  # make the rename itself durable
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def write_json(path: str | Path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n").encode())


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def q_swarm_sha256(q_swarm: np.ndarray) -> str:
    """sha256 of the swarm table's bytes, float64, C order (the determinism fingerprint)."""
    return hashlib.sha256(np.ascontiguousarray(q_swarm, dtype=np.float64).tobytes()).hexdigest()


def previous_path(path: str | Path) -> Path:
    """Where a checkpoint's previous version is kept: `<dir>/<stem>.prev.npz`."""
    path = Path(path)
    return path.with_name(f"{path.stem}.prev{path.suffix}")


def _rotate(path: Path) -> None:
    """Make the current file the previous one, atomically, keeping the current one in place (hard link, then
    rename over `.prev`), so that at every instant both names hold complete files or are absent."""
    if not path.exists():
        return
    prev = previous_path(path)
    link = path.with_name(f".{prev.name}.{os.getpid()}.link")
    link.unlink(missing_ok=True)
    try:
        os.link(path, link)
    except OSError:  # no hard links on this file system: copy (still atomic under the final name)
        atomic_write_bytes(prev, path.read_bytes())
        return
    os.replace(link, prev)


def save_tables(path: str | Path, q: np.ndarray, meta: dict[str, Any], q_local: np.ndarray | None = None, *,
                keep_previous: bool = False) -> None:
    """Write a table file: array `q` (S, 3) float64, optional `q_local`, and a JSON `meta` string.
    keep_previous: first rotate the current file to `previous_path(path)` (checkpoints; see load_checkpoint)."""
    arrays = {"q": np.ascontiguousarray(q, dtype=np.float64),
              "meta": np.array(json.dumps({"schema": TABLES_SCHEMA, **meta}, default=_json_default))}
    if q_local is not None:
        arrays["q_local"] = np.ascontiguousarray(q_local, dtype=np.float64)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    if keep_previous:
        _rotate(Path(path))
    atomic_write_bytes(path, buf.getvalue())


def load_tables(path: str | Path) -> tuple[np.ndarray, dict[str, Any], np.ndarray | None]:
    """Read a table file written by save_tables; CheckpointError (one line) if it is not one."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            q = np.array(data["q"], dtype=np.float64)
            meta = json.loads(str(data["meta"])) if "meta" in data else {}
            q_local = np.array(data["q_local"], dtype=np.float64) if "q_local" in data else None
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such table file; pass the tables.npz of a finished run") from None
    except Exception as exc:  # zip, npy and JSON errors all mean the same thing to the user
        raise CheckpointError(f"{path}: not a readable table file ({type(exc).__name__}: {exc}); "
                              "it may be truncated: use an earlier checkpoint") from None
    if q.shape != (N_STATES, N_ACTIONS) or not np.all(np.isfinite(q)):
        raise CheckpointError(f"{path}: array q has shape {q.shape} or non-finite values; "
                              f"expected finite ({N_STATES}, {N_ACTIONS})")
    return q, meta, q_local


def load_checkpoint(path: str | Path) -> tuple[np.ndarray, dict[str, Any], np.ndarray | None, Path]:
    """load_tables of a checkpoint, falling back to its previous version: (q, meta, q_local, the file used).
    A bad current file is logged in one line naming it; CheckpointError if neither file is readable."""
    path = Path(path)
    prev = previous_path(path)
    try:
        return (*load_tables(path), path)
    except CheckpointError as exc:
        if not prev.exists():
            raise
        first = str(exc)
    try:
        q, meta, q_local = load_tables(prev)
    except CheckpointError as exc:
        raise CheckpointError(f"{first}; and the previous checkpoint is bad too: {exc}") from None
    log.error("%s; using the previous checkpoint %s (tick %s)", first, prev, meta.get("tick"))
    return q, meta, q_local, prev


def write_rewards(path: str | Path, rewards: np.ndarray, inside: np.ndarray) -> None:
    buf = io.BytesIO()
    np.savez_compressed(buf, rewards=rewards, inside=inside)
    atomic_write_bytes(path, buf.getvalue())


def write_poses(path: str | Path, poses: np.ndarray, every: int, avoiding: np.ndarray) -> None:
    """poses.npz: poses (T', 3, A) float32 at ticks 0, every, 2*every, ...; avoiding (T', A) bool,
    True where the robot was in collision avoidance at any tick of the `every` ticks from that sample."""
    avoiding = np.asarray(avoiding, dtype=bool)
    if len(avoiding):
        avoided = np.logical_or.reduceat(avoiding, np.arange(0, len(avoiding), every), axis=0)
    else:
        avoided = np.zeros((0,) + avoiding.shape[1:], dtype=bool)
    buf = io.BytesIO()
    np.savez_compressed(buf, poses=np.asarray(poses, dtype=np.float32), every=np.int64(every), avoiding=avoided)
    atomic_write_bytes(path, buf.getvalue())


def load_poses(path: str | Path) -> tuple[np.ndarray, int, np.ndarray]:
    """(poses (T', 3, A) float32, every, avoiding (T', A) bool) of a poses.npz; CheckpointError if unreadable."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            return np.array(data["poses"]), int(data["every"]), np.array(data["avoiding"], dtype=bool)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no poses file; runs record poses.npz since the render command "
                              "existed: re-run with `qrts-swarm run`") from None
    except Exception as exc:
        raise CheckpointError(f"{path}: not a readable poses file ({type(exc).__name__}: {exc})") from None


def smoothing_window(n_agents: int, n_ticks: int) -> int:
    """The paper's movmean window (50,000 for one agent, 15,000 for several), capped for short runs."""
    paper = 50_000 if n_agents == 1 else 15_000
    return max(1, min(paper, n_ticks // 10))
