"""Zone agents on the in-process transport, driven deterministically in one thread."""

from __future__ import annotations

import pytest

from voltzone.grid.powerflow import run_pf
from voltzone.orchestrator.decentralized import in_process
from voltzone.orchestrator.runs import RunConfig, prepare
from voltzone.orchestrator.simulate import simulate, summarize
from voltzone.zones.model import make_zones


@pytest.fixture(scope="module")
def setup():
    prep = prepare(RunConfig(profile="light", steps=2, progress=False))
    net = prep.case.network
    zoning = make_zones(net, prep.devices, 3, pf=run_pf(net, *prep.case.injections("light", 0)))
    return prep, zoning


@pytest.mark.parametrize("method", ["independent", "exchange"])
def test_every_zone_decides_and_the_plant_verifies(setup, method: str) -> None:
    prep, zoning = setup
    net = prep.case.network
    ctrl = in_process(net, prep.devices, prep.weights, prep.options, zoning, method)
    records = simulate(net, prep.devices, prep.weights, ctrl, prep.injections, progress=False)
    summary = summarize(net, records)
    assert summary["plant_failures"] == 0
    for r in records:
        assert r.extra["missing_zones"] == []
        assert r.extra["rounds"] >= 1 and r.extra["messages"] >= len(zoning.zones) + 1
        assert set(r.bank_steps) == {b.bus for b in prep.devices.banks}
    if method == "exchange":
        for r in records:
            assert r.extra["mismatch"] <= 1e-4  # the zones agree on every shared voltage
            assert r.max_violation_kv <= 0.1
    else:
        assert all(r.extra["rounds"] == 1 for r in records)
    for a in ctrl.agents:
        assert a.rejected == 0 and a.decisions_sent == len(records)


def test_zone_model_takes_its_own_banks_previous_steps(setup) -> None:
    """Regression: a zone's q_prev must be its own banks' entries of the full previous-steps vector."""
    import numpy as np

    from voltzone.control import formulation as F
    from voltzone.control.controllers import OptimalController, StepInput

    prep, zoning = setup
    zone = zoning.zones[-1]
    net = prep.case.network
    c = OptimalController(net, prep.devices, prep.weights, prep.options,
                          F.Scope(owned=zone.buses, boundary=zone.boundary_buses))
    prev = np.arange(len(prep.devices.banks)) % 5 - 2  # distinct, within every bank's range
    p, q = prep.injections[0]
    c.decide(StepInput(1, p, q, prev, np.zeros(len(prep.devices.svcs))))
    full = {b.bus: int(n) for b, n in zip(prep.devices.banks, prev, strict=True)}
    for k, bank in enumerate(c.model._devices.banks):
        assert c.model.q_prev[k].value == full[bank.bus] * bank.step_mvar / prep.devices.s_base_mva
