"""Three zone agents as processes over Zenoh on loopback; every process is gone afterwards."""

from __future__ import annotations

import socket
import uuid

from voltzone.agents.process import AgentConfig, launch, terminate
from voltzone.bus.transport import ZenohSettings, ZenohTransport
from voltzone.grid.powerflow import run_pf
from voltzone.orchestrator.decentralized import DecentralizedController, FailSafe
from voltzone.orchestrator.runs import RunConfig, prepare
from voltzone.orchestrator.simulate import simulate
from voltzone.zones.model import make_zones


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_three_agent_processes_decide_two_heavy_steps() -> None:
    prep = prepare(RunConfig(profile="heavy", steps=2, progress=False))
    net = prep.case.network
    zoning = make_zones(net, prep.devices, 3, pf=run_pf(net, *prep.case.injections("light", 0)))
    run = uuid.uuid4().hex[:8]
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    transport = ZenohTransport(ZenohSettings(listen=(endpoint,)))
    ctrl = DecentralizedController(net, prep.devices, zoning, transport, run, "exchange",
                                   failsafe=FailSafe(step_deadline_s=300))
    procs = launch(AgentConfig(case="south_norway16", zones="3", zone=-1, run=run, connect=(endpoint,),
                               max_rounds=8), [z.id for z in zoning.zones])
    try:
        ctrl.wait_for_agents(timeout_s=120)
        records = simulate(net, prep.devices, prep.weights, ctrl, prep.injections, progress=False)
        assert len(records) == 2
        for r in records:
            assert r.extra["missing_zones"] == []
            assert set(r.bank_steps) == {b.bus for b in prep.devices.banks}
            assert r.extra["messages"] > len(zoning.zones)
        ctrl.close()
        for p in procs:  # the stop message ends them by themselves
            p.wait(timeout=60)
    finally:
        terminate(procs)
        transport.close()
    assert all(p.poll() is not None for p in procs)
