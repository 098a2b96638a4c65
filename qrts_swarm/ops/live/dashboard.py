"""`qrts-swarm dashboard`: a live run in the browser, from any machine that reaches the page.

    dashboard = Dashboard("runs/first")               # joins the run's bus read-only, as `view` and `monitor` do
    dashboard.serve("127.0.0.1", 8765)                # the page, its JSON and its stream, until Ctrl-C

One poller thread reads the bus (ops/live/view.py's ArenaView, with its Monitor) every POLL_S and keeps
the latest frame; the HTTP side (starlette, served by uvicorn) only reads that frame, so a slow or hostile
client never slows the run. Routes:

    GET  /              the page (qrts_swarm/data/dashboard/: HTML, JS and CSS of the package, nothing fetched)
    GET  /api/run       once: run id, config, arena, the track's borders (`tracks`: one per site), whether control is on
    GET  /api/frame     the latest frame (JSON, below)
    GET  /api/stream    Server-Sent Events: one `frame` event of the same JSON every STREAM_S
    POST /api/control   {"op": kill | spawn | stop | cont | heal, "id": node} with the header
                        `Authorization: Bearer <token>`; 404 unless started with --allow-control

A frame: {"time", "run_id", "tick", "ticks_per_s", "mcr", "srp" (eq. 5 over the ticks between the world's last
two reports, about a second),
"robots": [{"id", "pose" [x, y, theta], "state" (learning | avoiding | holding | gone), "group"}], "members":
monitor's rows (role, id, pid, tick, ticks/s, messages/s, rejected, dropped, alive), "swarm", "partition",
"faults" (every directive since the last heal), "curves": {"tick", "mcr", "srp"} (CURVE_POINTS at most, the
older half thinned when full)}. Bad requests get a 4xx and a log line; none reaches the run.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import json
import logging
import os
import secrets
import subprocess
import sys
import threading
import time
from importlib import resources
from pathlib import Path
from typing import Any, Iterator

from qrts_swarm.bus import SessionOptions
from qrts_swarm.bus.session import wait_for_listener
from qrts_swarm.ops.live.control import OpsError, resolve
from qrts_swarm.ops.live.view import ArenaView

log = logging.getLogger("qrts_swarm.ops.live.dashboard")
POLL_S = 0.2  # the bus is read this often: a kill shows within POLL_S + STREAM_S + a token's lease
STREAM_S = 0.5
CURVE_POINTS = 2000
CONTROL_OPS = ("kill", "spawn", "stop", "cont", "heal")
LOOPBACK_NAMES = ("127.0.0.1", "localhost", "::1")
PAGE_FILES = {"/": ("index.html", "text/html"), "/dashboard.js": ("dashboard.js", "text/javascript"),
              "/dashboard.css": ("dashboard.css", "text/css")}


class Curves:
    """(tick, MCR, SRP) points of the run, at most CURVE_POINTS: when full, every other of the older half goes."""

    def __init__(self, limit: int = CURVE_POINTS):
        self.limit = limit
        self.tick: list[int] = []
        self.mcr: list[float | None] = []
        self.srp: list[float | None] = []

    def add(self, tick: int, mcr: float | None, srp: float | None) -> None:
        if self.tick and tick <= self.tick[-1]:
            if tick < self.tick[-1] - 1:  # a world restarted from an older snapshot: its ticks again
                self.tick, self.mcr, self.srp = self.tick[:0], self.mcr[:0], self.srp[:0]
            else:
                return
        for series, value in ((self.tick, tick), (self.mcr, mcr), (self.srp, srp)):
            series.append(value)
        if len(self.tick) > self.limit:
            half = len(self.tick) // 2
            for name in ("tick", "mcr", "srp"):
                series = getattr(self, name)
                setattr(self, name, series[:half:2] + series[half:])

    def as_dict(self) -> dict[str, list]:
        return {"tick": list(self.tick), "mcr": list(self.mcr), "srp": list(self.srp)}


class Dashboard:
    """The run's latest frame, kept up to date by a poller thread, and the app that serves it."""

    def __init__(self, run: str | os.PathLike, options: SessionOptions | None = None, *,
                 allow_control: bool = False, token: str | None = None):
        self.ref = resolve(run, options.connect if options else ())
        self.run, self.options = run, options
        self.view = ArenaView(self.ref, options)
        self.cfg = json.loads((self.ref.out / "run.json").read_text())["config"]
        self.allow_control = allow_control
        self.token = token or (secrets.token_urlsafe(24) if allow_control else None)
        self.curves = Curves()
        self.hosts = ["*"]  # the Host headers served (serve() narrows them to its address)
        self.srp: float | None = None  # eq. 5 over the ticks between the curves' last two points
        self.frame: dict[str, Any] = {}
        self.rejected = 0  # bad requests, for the log and the page's footer
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._counted = (0, 0)  # (inside robot-ticks, robot-ticks) at the curves' last point
        self._world_report = None  # the time of the world's metrics behind the curves' last point
        self._faults = None  # the control session, opened at the first control request
        self._control_lock = threading.Lock()  # requests run in a thread pool: one session, one request at a time
        self._poller = threading.Thread(target=self._poll_loop, name="dashboard-poller", daemon=True)

    # ---- the bus side ----

    def _poll_loop(self) -> None:
        next_at = time.monotonic()
        while not self._stop.is_set():
            next_at = max(next_at + POLL_S, time.monotonic())  # after a stall (SIGSTOP): on, not a burst
            try:
                self.view.poll(max(0.0, next_at - time.monotonic()))
                self._refresh()
                self._stop.wait(max(0.0, next_at - time.monotonic()))
            except Exception:  # a bad message or a closing session: logged, the page keeps its last frame
                log.exception("dashboard: polling the bus failed; retrying")
                self._stop.wait(POLL_S)

    def _refresh(self) -> None:
        frame = self.view.frame()
        report = max((m["time"] for (role, _), m in self.view.monitor.latest.items() if role == "world"), default=None)
        if frame["tick"] is not None and report != self._world_report:  # a point per world report (~1 s)
            inside, total = self.view.inside_robot_ticks, self.view.robot_ticks
            done = total - self._counted[1]
            self.srp = round(100.0 * (inside - self._counted[0]) / done, 2) if done else None
            self._counted, self._world_report = (inside, total), report
            self.curves.add(frame["tick"], frame["mcr"], self.srp)
        monitor = self.view.monitor.view()
        with self._lock:
            self.frame = {**frame, "run_id": self.ref.run_id, "srp": self.srp, "members": monitor["members"],
                          "swarm": monitor["swarm"], "curves": self.curves.as_dict(), "rejected_requests": self.rejected}

    def latest(self) -> dict[str, Any]:
        with self._lock:
            return self.frame

    def run_info(self) -> dict[str, Any]:
        tracks = [{"name": t.name, "inner": t.inner.round(4).tolist(), "outer": t.outer.round(4).tolist()}
                  for t in self.view.tracks]
        return {"run_id": self.ref.run_id, "config": self.cfg, "arena": list(self.view.arena),
                "track": tracks[0], "tracks": tracks, "control": self.allow_control}

    # ---- control ----

    def control(self, op: str, node: str | None) -> dict[str, Any]:
        from qrts_swarm.ops.live.faults import Faults

        if op not in ("heal", "spawn") and not node:
            raise OpsError(f"{op}: name the node, e.g. {{\"op\": \"{op}\", \"id\": \"a1\"}}")
        with self._control_lock:
            if self._stop.is_set():
                raise OpsError("the dashboard is stopping")
            if self._faults is None:
                self._faults = Faults(self.run, self.options)
            if op == "heal":
                return {"replies": self._faults.heal()}
            if op == "spawn":
                return self._faults.spawn(node)
            return getattr(self._faults, op)(node)

    def authorised(self, header: str | None) -> bool:
        scheme, _, given = (header or "").partition(" ")
        return self.token is not None and scheme == "Bearer" and hmac.compare_digest(given.encode(), self.token.encode())

    # ---- the HTTP side ----

    def app(self):
        """The starlette application (routes in the module docstring)."""
        from starlette.applications import Starlette
        from starlette.middleware import Middleware
        from starlette.middleware.trustedhost import TrustedHostMiddleware
        from starlette.requests import Request
        from starlette.responses import JSONResponse, Response, StreamingResponse
        from starlette.routing import Route

        page = resources.files("qrts_swarm") / "data" / "dashboard"

        def static(request: Request) -> Response:
            name, media = PAGE_FILES[request.url.path]
            return Response((page / name).read_bytes(), media_type=media, headers={"Cache-Control": "no-cache"})

        async def stream(request: Request) -> StreamingResponse:
            async def events():
                while not self._stop.is_set():
                    yield f"event: frame\ndata: {json.dumps(self.latest())}\n\n"
                    await asyncio.sleep(STREAM_S)
                    if await request.is_disconnected():
                        return
            return StreamingResponse(events(), media_type="text/event-stream", headers={"Cache-Control": "no-cache"})

        def refuse(request: Request, status: int, why: str) -> JSONResponse:
            self.rejected += 1
            log.warning("dashboard: %s %s from %s refused (%d): %s", request.method, request.url.path,
                        request.client.host if request.client else "?", status, why)
            return JSONResponse({"ok": False, "error": why}, status_code=status)

        async def control(request: Request) -> JSONResponse:
            if not self.allow_control:
                return refuse(request, 404, "control is off: start the dashboard with --allow-control")
            if not self.authorised(request.headers.get("authorization")):
                return refuse(request, 403, "missing or wrong token: send the header 'Authorization: Bearer <token>' "
                                            "with the token the dashboard printed")
            try:
                body = json.loads(await request.body())
                op, node = body["op"], body.get("id")
                if op not in CONTROL_OPS or not (node is None or isinstance(node, str)):
                    raise ValueError
            except (ValueError, KeyError, TypeError):
                return refuse(request, 400, f'a JSON object {{"op": one of {", ".join(CONTROL_OPS)}, "id": node}}')
            try:
                result = await asyncio.to_thread(self.control, op, node)
            except OpsError as exc:
                return refuse(request, 409, str(exc))
            log.info("dashboard: %s %s done", op, node or "")
            return JSONResponse({"ok": True, "result": result})

        routes = [Route(path, static) for path in PAGE_FILES] + [
            Route("/api/run", lambda request: JSONResponse(self.run_info())),
            Route("/api/frame", lambda request: JSONResponse(self.latest())),
            Route("/api/stream", stream),
            Route("/api/control", control, methods=["POST"]),
        ]
        # the Host header must name this address (or loopback's names when on loopback): a page elsewhere that
        # rebinds its DNS name to 127.0.0.1 cannot read the stream
        return Starlette(routes=routes, middleware=[Middleware(TrustedHostMiddleware, allowed_hosts=self.hosts)])

    def serve(self, host: str, port: int, on_ready=None) -> None:
        """Poll the bus and serve the page until Ctrl-C or SIGTERM; `on_ready(url)` once it listens."""
        import uvicorn

        self.hosts = ["*"] if host in ("0.0.0.0", "::") else sorted({host, *LOOPBACK_NAMES} if host in LOOPBACK_NAMES
                                                                    else {host})
        self._poller.start()
        # open event streams never end by themselves: on Ctrl-C or SIGTERM they get a second, then are cut
        server = uvicorn.Server(uvicorn.Config(self.app(), host=host, port=port, log_level="warning", access_log=False,
                                               lifespan="off", timeout_graceful_shutdown=1))
        if on_ready is not None:
            threading.Thread(target=self._announce, args=(server, host, port, on_ready), daemon=True).start()
        try:
            server.run()
        finally:
            self.close()

    def _announce(self, server, host: str, port: int, on_ready) -> None:
        while not server.started and not self._stop.is_set():
            time.sleep(0.05)
        if server.started:
            address = f"[{host}]" if ":" in host else host
            on_ready(f"http://{address}:{port}/" + (f"?token={self.token}" if self.allow_control else ""))

    def close(self) -> None:
        self._stop.set()
        if self._poller.is_alive():
            self._poller.join(timeout=2)
        if self._faults is not None:
            self._faults.close()
        self.view.close()


@contextlib.contextmanager
def beside(out: Path, run_id: str, listen: str, timeout_s: float = 60.0) -> Iterator[str]:
    """`run --dashboard`: a `qrts-swarm dashboard` process for the run `run_id` about to start in `out`, started once
    its run.json is written and stopped when the block ends; yields the page's URL (the log: <out>/logs/dashboard.log)."""
    procs: list[subprocess.Popen] = []
    done = threading.Event()

    def start() -> None:
        deadline = time.monotonic() + timeout_s
        while not done.is_set() and time.monotonic() < deadline:
            try:
                if json.loads((out / "run.json").read_text())["run_id"] == run_id:
                    break
            except (OSError, ValueError, KeyError):
                pass
            done.wait(0.1)
        else:
            return
        port = int(json.loads((out / "run.json").read_text())["endpoint"].rsplit(":", 1)[1])
        try:  # run.json comes before the router listens: the dashboard's session needs the router
            wait_for_listener(port, lambda: not done.is_set(), max(1.0, deadline - time.monotonic()))
        except RuntimeError:
            return
        (out / "logs").mkdir(parents=True, exist_ok=True)
        with open(out / "logs" / "dashboard.log", "ab") as log_file:
            procs.append(subprocess.Popen([sys.executable, "-m", "qrts_swarm", "dashboard", "--run", str(out), "--listen",
                                           listen], stdin=subprocess.DEVNULL, stdout=log_file, stderr=subprocess.STDOUT))

    starter = threading.Thread(target=start, name="dashboard-starter", daemon=True)
    starter.start()
    try:
        yield f"http://{listen}/"
    finally:
        done.set()
        starter.join(timeout=5)
        for proc in procs:
            proc.terminate()
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
