"""Control of a live run from another process: find it, join its bus, ask its launcher to spawn/kill/stop/cont.

    from qrts_swarm.ops.live.control import Control
    with Control("runs/first") as ctl:            # a run directory (run.json) or a run id with connect=[...]
        ctl.kill("a1")                            # SIGKILL, through the launcher (the supervisor)
        ctl.spawn("a1")                           # a new agent process with that id (it resumes its checkpoint)
        [m["id"] for m in ctl.list() if m["alive"]]

A directive is a `ctl` message on `ctl/req/launcher`; the launcher answers on `ctl/reply/<request_id>`.
The request is re-sent (same request_id; the launcher answers a repeat from its cache) until a reply
comes, because a reply can be published before this client's subscription has reached the launcher.
The reply travels through the router like everything else: a directive that stops or kills the router
is answered only once the router carries traffic again (`Pending` waits for that without blocking).
"""

from __future__ import annotations

import json
import os
import secrets
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from qrts_swarm.bus import Bus, BusError, Inbox, Membership, SessionOptions, keys

REQUEST_TIMEOUT_S = 5.0
RESEND_EVERY_S = 0.5  # a ctl or fault directive is sent again this often until it is answered


class OpsError(RuntimeError):
    """A live-run operation failed; the message is one line naming what and why."""


@dataclass(frozen=True)
class RunRef:
    """Where a live run is: its id, the endpoints to connect to and (if known) its directory."""

    run_id: str
    connect: tuple[str, ...]
    out: Path | None = None


def resolve(run: str | os.PathLike, connect: tuple[str, ...] | list[str] = ()) -> RunRef:
    """`run`: a run directory (or its run.json), whose endpoint is used unless `connect` is given; else a run id."""
    path = Path(run)
    run_json = path / "run.json" if path.is_dir() else path if path.name == "run.json" else None
    if run_json is not None:
        try:
            data = json.loads(run_json.read_text())
            run_id, endpoint = data["run_id"], data["endpoint"]
        except FileNotFoundError:
            raise OpsError(f"--run {run}: no run.json in it; pass a run directory of `qrts-swarm run` or a run id") from None
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise OpsError(f"--run {run}: {run_json} is not a run.json of `qrts-swarm run` ({exc})") from None
        return RunRef(run_id, tuple(connect) or (endpoint,), run_json.parent)
    try:
        keys.check_id(str(run), "run id")
    except keys.BadKey as exc:
        raise OpsError(f"--run {run}: neither a run directory nor a run id ({exc})") from None
    if not connect:
        raise OpsError(f"--run {run}: a bare run id needs --connect ENDPOINT (or pass the run directory)")
    return RunRef(str(run), tuple(connect))


def open_bus(ref: RunRef, options: SessionOptions | None = None, name: str = "ops") -> Bus:
    """A client session on the run (role "monitor", a unique id); --listen given: the options as they are."""
    opts = options or SessionOptions()
    if not opts.connect:
        opts = SessionOptions(mode=opts.mode, connect=list(ref.connect), listen=opts.listen,
                              config_file=opts.config_file, lease_ms=opts.lease_ms)
    if opts.mode == "peer" and not opts.listen:  # a tool is a leaf: one link to the router, no mesh
        opts = SessionOptions(mode="client", connect=opts.connect, config_file=opts.config_file, lease_ms=opts.lease_ms)
    try:
        return Bus.open(opts.validate(), ref.run_id, "monitor", f"{name}-{os.getpid()}-{secrets.token_hex(3)}")
    except BusError as exc:
        raise OpsError(str(exc)) from None


def new_request_id() -> str:
    return f"r{int(time.time() * 1000)}-{secrets.token_hex(4)}"


class Pending:
    """One ctl directive in flight: sent at once, re-sent (same request_id) every RESEND_EVERY_S while `wait`
    polls, until its reply comes; `answered_at` is the time.monotonic() the reply arrived at (None before)."""

    def __init__(self, bus: Bus, op: str, args: dict[str, Any] | None = None, *, target: str = keys.LAUNCHER_ID):
        self.bus, self.op, self.args, self.target = bus, op, dict(args or {}), target
        self.request_id = new_request_id()
        self.answered_at: float | None = None
        self._reply: dict[str, Any] | None = None
        self._replies = Inbox()
        bus.subscribe(keys.ctl_reply(bus.run_id, self.request_id), "reply",
                      lambda _k, m: self._replies(time.monotonic(), m))  # stamped on arrival, not when polled
        self._send()

    def _send(self) -> None:
        self.bus.put(keys.ctl(self.bus.run_id, self.target), "ctl", op=self.op, target=self.target, args=self.args,
                     request_id=self.request_id)
        self._sent_at = time.monotonic()

    def wait(self, timeout: float) -> dict[str, Any] | None:
        """The reply's result if it comes within `timeout` seconds (0: only look), else None; OpsError if refused."""
        deadline = time.monotonic() + timeout
        while self._reply is None:
            if time.monotonic() - self._sent_at >= RESEND_EVERY_S:
                self._send()
            item = self._replies.get(max(0.0, min(deadline, self._sent_at + RESEND_EVERY_S) - time.monotonic()))
            if item is not None:
                self.answered_at, self._reply = item
            elif time.monotonic() >= deadline:
                return None
        if not self._reply["ok"]:
            raise OpsError(f"{self.op}: {self._reply.get('error', 'refused')}")
        return dict(self._reply.get("result") or {})


def request(bus: Bus, op: str, args: dict[str, Any] | None = None, *, target: str = keys.LAUNCHER_ID,
            timeout: float = REQUEST_TIMEOUT_S) -> dict[str, Any]:
    """Send one ctl directive to `target` and return the reply's result; OpsError if refused or unanswered."""
    result = Pending(bus, op, args, target=target).wait(timeout)
    if result is None:
        raise OpsError(f"{op}: no answer from {target} of run {bus.run_id} within {timeout:.0f} s "
                       f"(is `qrts-swarm run` still running? check --connect)")
    return result


@dataclass
class Control:
    """A control session on a live run (a context manager; `close()` ends the session)."""

    run: str | os.PathLike
    options: SessionOptions | None = None
    timeout: float = REQUEST_TIMEOUT_S
    ref: RunRef = field(init=False)
    bus: Bus = field(init=False)

    needs_launcher = True  # class setting: fault directives go to every node, not through the launcher

    def __post_init__(self) -> None:
        self.ref = resolve(self.run, self.options.connect if self.options else ())
        self.bus = open_bus(self.ref, self.options, "ctl")
        self.membership = Membership(self.bus)
        if self.needs_launcher and not self.membership.wait_for("launcher", 1, timeout=self.timeout):
            self.bus.close()
            raise OpsError(f"run {self.ref.run_id}: no launcher on {', '.join(self.ref.connect)} within "
                           f"{self.timeout:.0f} s (ctl needs the `qrts-swarm run` that started the run)")

    def list(self) -> list[dict[str, Any]]:
        """Every node: id, role, pid, host, alive (token), started_by (launcher | external), running."""
        return request(self.bus, "list", timeout=self.timeout)["members"]

    def spawn(self, agent_id: str | None = None, role: str = "agent", site: int | None = None) -> dict[str, Any]:
        """Start a new process: an agent (a fresh id a<k> if None, of `site` if given; a known id resumes its
        checkpoint), or the world (of `site`, on a run with sites) / coordinator again after a kill."""
        return request(self.bus, "spawn", {"role": role, **({"id": agent_id} if agent_id else {}),
                                           **({"site": site} if site is not None else {})}, timeout=self.timeout)

    def kill(self, node_id: str) -> dict[str, Any]:
        """SIGKILL (kill -9) one node by id."""
        return request(self.bus, "kill", {"id": node_id}, timeout=self.timeout)

    def stop(self, node_id: str, for_s: float | None = None) -> dict[str, Any]:
        """SIGSTOP one node (it hangs; its token goes after one lease); `for_s`: the launcher sends SIGCONT
        itself after that long (the only way to stop the router, which carries the `cont`)."""
        args = {"id": node_id, **({"for_s": float(for_s)} if for_s is not None else {})}
        # a stopped router carries the reply only after the launcher's SIGCONT: wait that long as well
        return request(self.bus, "stop", args, timeout=self.timeout + (float(for_s) if for_s is not None else 0.0))

    def cont(self, node_id: str) -> dict[str, Any]:
        """SIGCONT a stopped node."""
        return request(self.bus, "cont", {"id": node_id}, timeout=self.timeout)

    def begin(self, op: str, args: dict[str, Any] | None = None) -> Pending:
        """Send a directive without waiting for its reply (`Pending.wait` polls it): e.g. a stop of the router,
        whose reply can only come once the router runs again."""
        return Pending(self.bus, op, args)

    def close(self) -> None:
        self.bus.close()

    def __enter__(self) -> "Control":
        return self

    def __exit__(self, *_exc: Any) -> None:
        self.close()
