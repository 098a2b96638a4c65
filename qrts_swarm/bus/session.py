"""One way to open a Zenoh session, shared by every entry point (world, agent, coordinator, router, tools).

    opts = SessionOptions(mode="peer", listen=[loopback_endpoint(free_port())])
    session = open_session(opts)          # always pair with session.close() (or use `with`)
    wait_for_listener(port, router_process.is_alive, 10.0)   # a router just started: it listens, or it died

A command line builds them from the values of the five options below with `SessionOptions.from_flags`
(the `qrts-swarm` commands through cli/options.py's `bus_options`):

    opts = SessionOptions.from_flags(mode="client", connect=["tcp/127.0.0.1:7447"])

Options (and what they map to in the Zenoh config; the same in every node):
    --mode peer|client|router        mode                        (default peer)
    --connect ENDPOINT (repeatable)  connect/endpoints           (a peer: connect/exit_on_failure, fails after 3 s;
                                                                 a lost link is retried every 0.1 s, doubling to 0.5 s)
    --listen ENDPOINT (repeatable)   listen/endpoints            (default: none; a router gets tcp/127.0.0.1:7447)
    --zenoh-config FILE              a JSON5 Zenoh config used as the base; the options above override it
    --lease-ms MS                    transport/link/tx/lease     (default 1000: a SIGSTOPped peer is dropped in ~1 s)

Multicast scouting is off unless the config file turns it on (it costs 500 ms per open and floods
the LAN); without a config file, so is shared memory (no payload of ours uses it).
Endpoints are `<proto>/<host>:<port>`; the loopback convention is `tcp/127.0.0.1:<port>`.
Every failure to open raises `BusError` with one line naming the option and the fix.
"""

from __future__ import annotations

import ipaddress
import json
import re
import signal
import socket
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import zenoh

MODES = ("peer", "client", "router")
TOPOLOGIES = ("auto", "mesh", "star")  # how a launched run's nodes reach each other (nodes/launcher.node_topology)
# processes: auto's full peer mesh up to here, a star through the router above (the star ran faster from 32 agents
# on 4 sites, 38 processes, on; the mesh at 4 agents; 16 on 2 sites, 20 processes, were even: docs/bus.md)
MESH_UP_TO = 24
CONNECT_RETRY = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2.0}
DEFAULT_LEASE_MS = 1000
DEFAULT_ROUTER_PORT = 7447
PEER_CONNECT_TIMEOUT_MS = 3000  # a peer whose --connect endpoint does not answer in this long fails to open
# Zenoh sends keep-alives lease/KEEP_ALIVE times per lease: 4 per second with the 1 s lease.
KEEP_ALIVE_PER_LEASE = 4
_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_HOSTNAME = re.compile(r"^[A-Za-z0-9]([A-Za-z0-9.-]{0,252})$")


class BusError(RuntimeError):
    """The bus cannot be set up; the message is one line naming the option and the fix."""


@dataclass
class SessionOptions:
    """How a node joins the bus. See the module docstring for the option <-> config mapping."""

    mode: str = "peer"
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    config_file: str | None = None
    lease_ms: int = DEFAULT_LEASE_MS

    @classmethod
    def from_flags(cls, mode: str = "peer", connect: Sequence[str] = (), listen: Sequence[str] = (),
                   zenoh_config: str | None = None, lease_ms: int = DEFAULT_LEASE_MS) -> "SessionOptions":
        """The options of --mode, --connect, --listen, --zenoh-config and --lease-ms, checked (`BusError`)."""
        return cls(mode=mode, connect=list(connect), listen=list(listen), config_file=zenoh_config,
                   lease_ms=lease_ms).validate()

    def validate(self) -> "SessionOptions":
        """Check every option; raise `BusError` naming the first bad one."""
        if self.mode not in MODES:
            raise BusError(f"--mode {self.mode!r}: not a Zenoh mode; use one of {', '.join(MODES)}")
        if not isinstance(self.lease_ms, int) or not 100 <= self.lease_ms <= 600_000:
            raise BusError(f"--lease-ms {self.lease_ms!r}: use an integer number of milliseconds from 100 to 600000")
        for endpoint in self.connect:
            check_endpoint(endpoint, "--connect", allow_port_zero=False)
        for endpoint in self.listen:
            check_endpoint(endpoint, "--listen", allow_port_zero=True)
        if self.mode == "client" and not self.connect and not self.config_file:  # a file may list them
            raise BusError("--mode client needs at least one --connect ENDPOINT (a router or peer), e.g. tcp/127.0.0.1:7447")
        return self


def loopback_endpoint(port: int) -> str:
    """The project's loopback endpoint convention: `tcp/127.0.0.1:<port>`."""
    return f"tcp/127.0.0.1:{int(port)}"


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (bind port 0 and release it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def wait_for_listener(port: int, alive: Callable[[], bool], timeout_s: float, what: str = "the router") -> None:
    """Return once something listens on 127.0.0.1:`port`; RuntimeError if `alive()` turns False first (the
    process that should listen died) or after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not alive():
            raise RuntimeError(f"{what} exited before it listened on 127.0.0.1:{port}")
        with socket.socket() as sock:
            if sock.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.02)
    raise RuntimeError(f"{what} did not listen on 127.0.0.1:{port} within {timeout_s:.0f} s")


def check_endpoint(endpoint: str, option: str = "--connect", *, allow_port_zero: bool = True) -> str:
    """Validate `<proto>/<host>:<port>` for IP protocols (Zenoh accepts some bad ones on connect silently)."""
    example = "e.g. tcp/127.0.0.1:7447"
    if not isinstance(endpoint, str) or "/" not in endpoint:
        raise BusError(f"{option} {endpoint!r}: not an endpoint; write <proto>/<host>:<port>, {example}")
    proto, _, address = endpoint.partition("/")
    address = address.split("?", 1)[0].split("#", 1)[0]  # drop Zenoh metadata/config suffixes
    if proto not in _IP_PROTOCOLS:
        return endpoint  # unixsock-stream/..., serial/...: left to Zenoh
    host, sep, port_text = address.rpartition(":")
    if not sep or not port_text.isdigit():
        raise BusError(f"{option} {endpoint!r}: missing or non-numeric port; write {proto}/<host>:<port>, {example}")
    port = int(port_text)
    if not (0 if allow_port_zero else 1) <= port <= 65535:
        raise BusError(f"{option} {endpoint!r}: port {port} out of range; use 1..65535 ({example})")
    bare = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    try:
        ipaddress.ip_address(bare)
    except ValueError:
        if not _HOSTNAME.match(bare) or bare.replace(".", "").isdigit():
            raise BusError(f"{option} {endpoint!r}: {host!r} is not an IP address or host name ({example})") from None
    return endpoint


def build_config(opts: SessionOptions) -> zenoh.Config:
    """The Zenoh config for `opts`: the config file (if any) as base, then the options on top."""
    opts.validate()
    if opts.config_file:
        try:
            config = zenoh.Config.from_file(opts.config_file)
        except zenoh.ZError as exc:
            raise BusError(f"--zenoh-config {opts.config_file!r}: cannot be read as a Zenoh JSON5 config: "
                           f"{_first_line(exc)}; fix the file or drop the option") from None
    else:
        config = zenoh.Config()
    # Endpoints a config file lists (a list; Zenoh's default is a per-mode map) stand unless the options give some.
    file_listen = _config_value(config, "listen/endpoints") if opts.config_file else None
    file_connect = _config_value(config, "connect/endpoints") if opts.config_file else None
    listen = list(opts.listen) or (file_listen if isinstance(file_listen, list) else [])
    connect = list(opts.connect) or (file_connect if isinstance(file_connect, list) else [])
    if opts.mode == "router" and not listen:
        listen = [loopback_endpoint(DEFAULT_ROUTER_PORT)]
    config.insert_json5("mode", json.dumps(opts.mode))
    config.insert_json5("connect/endpoints", json.dumps(connect))
    # An empty list overrides Zenoh's default of listening on every interface (tcp/[::]:0).
    config.insert_json5("listen/endpoints", json.dumps(listen))
    if _config_value(config, "scouting/multicast/enabled") is None:
        config.insert_json5("scouting/multicast/enabled", "false")
    multicast = _config_value(config, "scouting/multicast/enabled")
    if not connect and not multicast and _config_value(config, "scouting/delay") is None:
        # Nothing to wait for: open would sleep scouting/delay (500 ms). With --connect the delay is kept:
        # open then returns as soon as the endpoint is connected, so the first put is not lost.
        config.insert_json5("scouting/delay", "0")
    if opts.mode == "peer" and connect and _config_value(config, "connect/exit_on_failure") is None:
        # A peer's --connect is its way into the run (the local router): unreachable is an error, not a
        # silent retry for ever. Routers keep retrying other machines' routers, which may start later.
        config.insert_json5("connect/exit_on_failure", "true")
        if _config_value(config, "connect/timeout_ms") is None:
            config.insert_json5("connect/timeout_ms", str(PEER_CONNECT_TIMEOUT_MS))
    if connect and _config_value(config, "connect/retry") is None:
        # Zenoh's default retries a lost link after 1, 2 then every 4 s: a restarted router went unused for up to
        # 4 s (docs/operations.md)
        config.insert_json5("connect/retry", json.dumps(CONNECT_RETRY))
    if not opts.config_file:  # (a config file's setting, or Zenoh's default, stands)
        # Our payloads are < 10 KB and never use an SHM provider; with Zenoh's defaults a node grew by
        # 15-25 MB on its first queries (docs/performance.md, bus_memory).
        config.insert_json5("transport/shared_memory/enabled", "false")
    config.insert_json5("transport/link/tx/lease", str(opts.lease_ms))
    config.insert_json5("transport/link/tx/keep_alive", str(KEEP_ALIVE_PER_LEASE))
    return config


def open_session(opts: SessionOptions) -> zenoh.Session:
    """Open a session for `opts`; the caller must `close()` it (a callback process that doesn't, hangs)."""
    config = build_config(opts)
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        raise BusError(_explain_open_error(opts, exc)) from None


def run_router(opts: SessionOptions, stop: threading.Event | None = None,
               on_ready: Callable[[zenoh.Session], None] | None = None) -> None:
    """Run a Zenoh router in this process until `stop` is set or SIGINT/SIGTERM arrives; always closes.

    The router listens on `opts.listen` (default tcp/127.0.0.1:7447) and connects to `opts.connect`
    (other machines' routers). `on_ready(session)` runs once the router is up (print the endpoint there).
    """
    opts = SessionOptions(mode="router", connect=list(opts.connect), listen=list(opts.listen),
                          config_file=opts.config_file, lease_ms=opts.lease_ms)
    stop = stop or threading.Event()
    previous: dict[int, object] = {}
    if threading.current_thread() is threading.main_thread():
        for signum in (signal.SIGINT, signal.SIGTERM):
            previous[signum] = signal.signal(signum, lambda *_: stop.set())
    session = open_session(opts)
    try:
        if on_ready is not None:
            on_ready(session)
        while not stop.wait(0.25):  # the router works in Zenoh's threads; we only wait to be told to stop
            pass
    finally:
        session.close()
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def _config_value(config: zenoh.Config, key: str) -> object:
    """A config entry as Python data (zenoh 1.10 `get_json` returns JSON text; null = unset)."""
    return json.loads(config.get_json(key))


def _first_line(exc: BaseException) -> str:
    """Zenoh errors end with ' at /path/to/source.rs:NN.' and may span lines; keep the useful part."""
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return re.sub(r" at /\S+\.rs:\d+\.?", "", text).strip()


def _explain_open_error(opts: SessionOptions, exc: zenoh.ZError) -> str:
    text = str(exc)
    if "Address already in use" in text or "listener bound to" in text:
        bad = next((ep for ep in opts.listen if ep in text), ", ".join(opts.listen) or loopback_endpoint(DEFAULT_ROUTER_PORT))
        return f"--listen {bad}: cannot listen there (port in use?); pick a free port or stop the process using it"
    if "Unable to connect" in text:
        return (f"--connect {', '.join(opts.connect) or '(from --zenoh-config)'}: nothing answers (mode={opts.mode} needs a reachable "
                f"router or peer); start it first or fix the address")
    return f"cannot open a Zenoh session (mode={opts.mode}): {_first_line(exc)}"
