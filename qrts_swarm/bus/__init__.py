"""bus: Zenoh sessions and configuration, key expressions, msgpack codec with validation, liveliness and membership. The only package that imports zenoh.

    from qrts_swarm.bus import Bus, Membership, SessionOptions, keys
    with Bus.open(SessionOptions(connect=["tcp/127.0.0.1:7447"]), run_id, "agent", "a0") as bus: ...

Modules: session (options, open_session, run_router), keys (every key under qrts/<run_id>/),
codec (schemas, encode/decode, Rejected), node (Bus), membership (Membership). See docs/bus.md.
"""

from qrts_swarm.bus import keys
from qrts_swarm.bus.codec import Rejected, decode, encode, q_bound
from qrts_swarm.bus.membership import Member, Membership
from qrts_swarm.bus.node import Bus, Inbox, LinkFault
from qrts_swarm.bus.session import BusError, SessionOptions, free_port, loopback_endpoint, open_session, run_router

__all__ = ["keys", "Rejected", "decode", "encode", "q_bound", "Member", "Membership", "Bus", "Inbox",
           "LinkFault", "BusError", "SessionOptions", "free_port", "loopback_endpoint",
           "open_session", "run_router"]
