"""Three zone agents as processes over Zenoh on loopback; every process is gone afterwards."""

from __future__ import annotations

import uuid

from voltzone.agents.process import AgentConfig, launch, terminate
from voltzone.agents.settings import AgentSettings
from voltzone.bus.transport import ZenohSettings, ZenohTransport, free_loopback_port
from voltzone.grid.powerflow import run_pf
from voltzone.orchestrator.decentralized import DecentralizedController, FailSafe, in_process
from voltzone.orchestrator.runs import RunConfig, prepare
from voltzone.orchestrator.simulate import simulate
from voltzone.zones.model import make_zones


def test_agent_processes_adopt_the_orchestrators_settings_and_decide() -> None:
    """The agents start with their defaults (600 rounds, the case's weights); the step message brings
    the orchestrator's settings (8 rounds, other weights and heartbeat), which they adopt: their
    decisions carry the same digest as an agent in process holds, so none is refused."""
    prep = prepare(RunConfig(profile="heavy", steps=2, weights="w_loss=0.5", progress=False))
    net = prep.case.network
    zoning = make_zones(net, prep.devices, 3, pf=run_pf(net, *prep.case.injections("light", 0)))
    settings = prep.settings(AgentSettings(max_rounds=8, heartbeat_s=0.3))
    with in_process(net, prep.devices, zoning, settings) as local:
        assert {a.digest for a in local.agents} == {settings.digest()}
    run = uuid.uuid4().hex[:8]
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    transport = ZenohTransport(ZenohSettings(listen=(endpoint,)))
    ctrl = DecentralizedController(net, prep.devices, zoning, transport, run, settings,
                                   failsafe=FailSafe(step_deadline_s=300))
    procs = launch(AgentConfig(case="south_norway16", zones="3", zone=-1, run=run, connect=(endpoint,)),
                   [z.id for z in zoning.zones])
    try:
        ctrl.wait_for_agents(timeout_s=120)
        records = simulate(net, prep.devices, prep.weights, ctrl, prep.injections, progress=False)
        assert len(records) == 2
        for r in records:
            assert r.extra["missing_zones"] == [] and r.extra["rejected"] == 0
            assert r.extra["rounds"] <= 8  # the adopted round cap, not the default 600
            assert set(r.bank_steps) == {b.bus for b in prep.devices.banks}
            assert r.extra["messages"] > len(zoning.zones)
        ctrl.close()
        for p in procs:  # the stop message ends them by themselves
            p.wait(timeout=60)
    finally:
        terminate(procs)
        transport.close()
    assert all(p.poll() is not None for p in procs)


def test_a_decision_made_with_other_settings_is_refused() -> None:
    """An agent whose settings differ (it could not adopt the step's) is taken over, not obeyed."""
    prep = prepare(RunConfig(profile="heavy", steps=1, progress=False))
    net = prep.case.network
    zoning = make_zones(net, prep.devices, 2, pf=run_pf(net, *prep.case.injections("light", 0)))
    with in_process(net, prep.devices, zoning, prep.settings()) as ctrl:
        ctrl.digest = "0" * 16  # the orchestrator now expects other settings than the agents hold
        records = simulate(net, prep.devices, prep.weights, ctrl, prep.injections, progress=False)
    assert sorted(records[0].extra["fallback_zones"]) == [0, 1]
    assert ctrl.guard.rejected["settings"] == 2
