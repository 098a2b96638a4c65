"""The bus's ceiling (bus/ceiling.py): a bare replay of the bus engine's lockstep traffic, on real Zenoh
sessions and on pipes. No speed thresholds: the figures live in `qrts-swarm bench --only bus_ceiling`."""

from __future__ import annotations

import pytest

from qrts_swarm.bus.ceiling import Plan, replay
from qrts_swarm.core.config import Config, LinkConfig
from qrts_swarm.nodes.sharing import carries_rows
from qrts_swarm.ops.bench import benchmarks as bench

pytestmark = pytest.mark.timeout(120)
LOCKSTEP_KINDS = ("tick", "act", "q_rows", "qsw_rows")


@pytest.mark.parametrize("aggregation", ["coordinator", "p2p"])
@pytest.mark.parametrize("staleness", [0, 1])
def test_the_replay_sends_what_the_engine_sends(aggregation, staleness):
    # a real run's own counters (every node's puts and deliveries) against the plan's per-tick messages
    agents, ticks = 2, 60
    cfg = Config(agents=agents, aggregation=aggregation, links=LinkConfig(staleness=staleness))
    plan = Plan(aggregation, agents, staleness, carried=carries_rows(cfg))
    run = bench.bus_run(agents, aggregation, ticks, staleness=staleness)[0]
    assert run["iterations"] == ticks
    counted = {kind: (run["bus"]["out"][kind]["messages"] / ticks, run["bus"]["in"].get(kind, {"messages": 0})["messages"] / ticks)
               for kind in LOCKSTEP_KINDS if kind in run["bus"]["out"]}
    assert counted == {kind: (float(puts), float(deliveries)) for kind, (puts, deliveries) in plan.messages_per_tick().items()}


@pytest.mark.parametrize("transport", ["zenoh", "pipes"])
@pytest.mark.parametrize("plan", [Plan("coordinator", 3), Plan("p2p", 3), Plan("p2p", 3, 1, carried=True),
                                  Plan("coordinator", 1, 1, carried=True)], ids=str)
def test_a_replay_runs_every_tick_and_reports_its_cpu(transport, plan):
    result = replay(plan, transport, ticks=100)
    assert result["ticks_per_s"] > 0
    roles = {"world", "agent"} | ({"coordinator"} if plan.aggregation == "coordinator" else set())
    assert set(result["cpu_ms_per_tick"]) == roles | {"total"}
    assert result["cpu_ms_per_tick"]["total"] == pytest.approx(sum(result["cpu_ms_per_tick"][r] for r in roles), abs=0.01)


def test_carried_rows_make_the_tick_bigger_and_the_agents_receive_only_ticks():
    n = 4
    plain, carried = Plan("p2p", n, 1), Plan("p2p", n, 1, carried=True)
    assert carried.sizes()["tick"] == plain.sizes()["tick"] + n * plain.sizes()["q_rows"]
    assert plain.messages_per_tick()["q_rows"] == (n, n * n) and carried.messages_per_tick()["q_rows"] == (n, n)


def test_an_unknown_transport_is_refused():
    with pytest.raises(ValueError, match="transport 'udp'"):
        replay(Plan("p2p", 1), "udp", ticks=10)
