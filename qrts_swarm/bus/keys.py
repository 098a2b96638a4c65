"""Every key expression of a run, all under `qrts/<run_id>/` (docs/bus.md lists each with its payload).

    keys.tick(run)                 qrts/<run>/tick              world -> all, one per tick
    keys.carry(run)                qrts/<run>/tick/carry        world -> agents: carried rows a tick cannot hold
    keys.tick(run, site)           qrts/<run>/site/<s>/tick     with sites > 1: site s's world -> all (and its carry)
    keys.roster(run, site)         qrts/<run>/site/<s>/roster   site s's world -> the other worlds: its members, one per tick
    keys.act(run, agent)           qrts/<run>/act/<agent>       agent -> world
    keys.q_rows(run, agent)        qrts/<run>/q/<agent>         agent -> coordinator/peers, one per learning phase per tick
    keys.qsw(run)                  qrts/<run>/qsw               coordinator -> agents, one per tick
    keys.qsw_table(run)            qrts/<run>/qsw/table         queryable: the whole Q_sw
    keys.q_table(run, agent)       qrts/<run>/q/<agent>/table   queryable: an agent's whole Q_i
    keys.qsw_member(run, agent)    qrts/<run>/qsw/member/<agent> queryable (coordinator): its copy of an agent's Q_i
    keys.config(run)               qrts/<run>/config            queryable (world): a `reply` whose result is the Config
    keys.alive(run, role, id)      qrts/<run>/alive/<role>/<id> liveliness token
    keys.metrics(run, role, id)    qrts/<run>/metrics/<role>/<id>
    keys.ctl(run, target)          qrts/<run>/ctl/req/<target>  control directive (target: node id or "all")
    keys.ctl_reply(run, request)   qrts/<run>/ctl/reply/<request_id>
    keys.fault(run)                qrts/<run>/fault/req         fault directive
    keys.fault_reply(run, request) qrts/<run>/fault/reply/<request_id>

The `*_all` functions give the wildcard expressions a subscriber uses. Ids (run ids, node ids,
request ids) match `[A-Za-z0-9_-]{1,64}`; anything else raises `BadKey` with one line.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

PREFIX = "qrts"
ROLES = ("world", "agent", "coordinator", "launcher", "monitor", "router")
ID_PATTERN = re.compile(r"[A-Za-z0-9_-]{1,64}")
ALL_TARGETS = "all"  # ctl target meaning every node
# the one node of each singleton role has the role's name as its id
WORLD_ID, COORDINATOR_ID, LAUNCHER_ID = "world", "coordinator", "launcher"


class BadKey(ValueError):
    """An id or role that cannot be part of a key; the message says what is accepted."""


def check_id(value: str, what: str = "node id") -> str:
    """Return `value` if it is a valid id, else raise `BadKey` naming it."""
    if not isinstance(value, str) or not ID_PATTERN.fullmatch(value):
        raise BadKey(f"invalid {what} {value!r}: use 1-64 characters from A-Z a-z 0-9 _ -")
    return value


def check_role(role: str) -> str:
    if role not in ROLES:
        raise BadKey(f"invalid role {role!r}: use one of {', '.join(ROLES)}")
    return role


def root(run_id: str) -> str:
    return f"{PREFIX}/{check_id(run_id, 'run id')}"


def everything(run_id: str) -> str:
    """Every key of the run (a monitor's subscription)."""
    return f"{root(run_id)}/**"


def world_id(site: int, sites: int) -> str:
    """The node id of site `site`'s world: "world" when the run has one site, else "world-<site>"."""
    return WORLD_ID if sites == 1 else site_world_id(site)


def site_world_id(site: int) -> str:
    return f"{WORLD_ID}-{site}"


def _site_root(run_id: str, site: int | None) -> str:
    """A run of one site keeps the keys it had before sites; with sites, each world's keys are under site/<s>."""
    if site is None:
        return root(run_id)
    if type(site) is not int or site < 0:
        raise BadKey(f"invalid site {site!r}: use an integer >= 0")
    return f"{root(run_id)}/site/{site}"


def tick(run_id: str, site: int | None = None) -> str:
    return f"{_site_root(run_id, site)}/tick"


def carry(run_id: str, site: int | None = None) -> str:
    """Row messages the world carries on unchanged, each on its own, when the next tick cannot hold them all."""
    return f"{_site_root(run_id, site)}/tick/carry"


def tick_all(run_id: str, site: int | None = None) -> str:
    """The tick and `carry` in one subscription (`**` matches `tick` itself): one callback thread gets them in the
    world's order, so the rows it puts on `carry` before a tick are in before that tick."""
    return f"{_site_root(run_id, site)}/tick/**"


def site_ticks_all(run_id: str) -> str:
    """Every site's tick (the coordinator's subscription when the run has sites)."""
    return f"{root(run_id)}/site/*/tick"


def roster(run_id: str, site: int) -> str:
    return f"{_site_root(run_id, site)}/roster"


def roster_all(run_id: str) -> str:
    return f"{root(run_id)}/site/*/roster"


def act(run_id: str, agent: str) -> str:
    return f"{root(run_id)}/act/{check_id(agent, 'agent id')}"


def act_all(run_id: str) -> str:
    return f"{root(run_id)}/act/*"


def two_chunks_all(run_id: str) -> str:
    """Every key of two chunks under the run: `act/<agent>` and `q/<agent>` (and `fault/req`). One
    subscriber gets an agent's rows and act in the order it sent them (one callback thread)."""
    return f"{root(run_id)}/*/*"


def q_rows(run_id: str, agent: str) -> str:
    return f"{root(run_id)}/q/{check_id(agent, 'agent id')}"


def q_rows_all(run_id: str) -> str:
    """Every agent's row messages; `*` is one chunk, so `q/<agent>/table` is not matched."""
    return f"{root(run_id)}/q/*"


def q_table(run_id: str, agent: str) -> str:
    return f"{root(run_id)}/q/{check_id(agent, 'agent id')}/table"


def q_table_all(run_id: str) -> str:
    return f"{root(run_id)}/q/*/table"


def q_view(run_id: str, agent: str) -> str:
    """An agent's swarm view (what it decides on): for monitors and the chaos report's knowledge check."""
    return f"{root(run_id)}/q/{check_id(agent, 'agent id')}/view"


def q_view_all(run_id: str) -> str:
    return f"{root(run_id)}/q/*/view"


def qsw(run_id: str) -> str:
    return f"{root(run_id)}/qsw"


def qsw_table(run_id: str) -> str:
    return f"{root(run_id)}/qsw/table"


def qsw_member(run_id: str, agent: str) -> str:
    """The coordinator's copy of `agent`'s table: every row it published, for a restarted agent to catch up."""
    return f"{root(run_id)}/qsw/member/{check_id(agent, 'agent id')}"


def qsw_member_all(run_id: str) -> str:
    return f"{root(run_id)}/qsw/member/*"


def config(run_id: str) -> str:
    return f"{root(run_id)}/config"


def alive(run_id: str, role: str, node_id: str) -> str:
    return f"{root(run_id)}/alive/{check_role(role)}/{check_id(node_id)}"


def alive_all(run_id: str, role: str | None = None) -> str:
    if role is None:
        return f"{root(run_id)}/alive/**"
    return f"{root(run_id)}/alive/{check_role(role)}/*"


def metrics(run_id: str, role: str, node_id: str) -> str:
    return f"{root(run_id)}/metrics/{check_role(role)}/{check_id(node_id)}"


def metrics_all(run_id: str) -> str:
    return f"{root(run_id)}/metrics/**"


def ctl(run_id: str, target: str) -> str:
    return f"{root(run_id)}/ctl/req/{check_id(target, 'ctl target')}"


def ctl_all(run_id: str) -> str:
    """Every directive (a node filters on target == its id or "all")."""
    return f"{root(run_id)}/ctl/req/*"


def ctl_reply(run_id: str, request_id: str) -> str:
    return f"{root(run_id)}/ctl/reply/{check_id(request_id, 'request id')}"


def fault(run_id: str) -> str:
    return f"{root(run_id)}/fault/req"


def fault_reply(run_id: str, request_id: str) -> str:
    return f"{root(run_id)}/fault/reply/{check_id(request_id, 'request id')}"


@dataclass(frozen=True)
class ParsedKey:
    """What a concrete key names: the run, the channel (tick, carry, roster, act, q, q_table, q_view, qsw, qsw_table,
    alive, metrics, ctl, ctl_reply, fault, fault_reply), and the node id / role / request id it carries (a site's
    keys: its world's id, world-<s>, so a fault on that node reaches its ticks and rosters)."""

    run_id: str
    channel: str
    node_id: str | None = None
    role: str | None = None


_PARSERS: tuple[tuple[re.Pattern[str], str], ...] = tuple(
    (re.compile(rf"^{PREFIX}/(?P<run>[A-Za-z0-9_-]{{1,64}})/{pattern}$"), channel)
    for pattern, channel in (
        (r"tick", "tick"),
        (r"tick/carry", "carry"),
        (r"site/(?P<site>[0-9]{1,9})/tick", "tick"),
        (r"site/(?P<site>[0-9]{1,9})/tick/carry", "carry"),
        (r"site/(?P<site>[0-9]{1,9})/roster", "roster"),
        (r"act/(?P<id>[A-Za-z0-9_-]{1,64})", "act"),
        (r"q/(?P<id>[A-Za-z0-9_-]{1,64})", "q"),
        (r"q/(?P<id>[A-Za-z0-9_-]{1,64})/table", "q_table"),
        (r"q/(?P<id>[A-Za-z0-9_-]{1,64})/view", "q_view"),
        (r"qsw", "qsw"),
        (r"qsw/table", "qsw_table"),
        (r"qsw/member/(?P<id>[A-Za-z0-9_-]{1,64})", "qsw_member"),
        (r"config", "config"),
        (r"alive/(?P<role>[a-z]+)/(?P<id>[A-Za-z0-9_-]{1,64})", "alive"),
        (r"metrics/(?P<role>[a-z]+)/(?P<id>[A-Za-z0-9_-]{1,64})", "metrics"),
        (r"ctl/req/(?P<id>[A-Za-z0-9_-]{1,64})", "ctl"),
        (r"ctl/reply/(?P<id>[A-Za-z0-9_-]{1,64})", "ctl_reply"),
        (r"fault/req", "fault"),
        (r"fault/reply/(?P<id>[A-Za-z0-9_-]{1,64})", "fault_reply"),
    )
)


def parse(key: str) -> ParsedKey:
    """Split a concrete key into its parts; raise `BadKey` if it is not one of the run's keys."""
    for pattern, channel in _PARSERS:
        match = pattern.match(str(key))
        if match:
            groups = match.groupdict()
            role = groups.get("role")
            if role is not None and role not in ROLES:
                break
            node_id = site_world_id(int(groups["site"])) if groups.get("site") else groups.get("id")
            return ParsedKey(groups["run"], channel, node_id, role)
    raise BadKey(f"not a qrts-swarm key: {key!r}; keys look like {PREFIX}/<run_id>/tick (see docs/bus.md)")
