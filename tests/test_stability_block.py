"""The voltage-stability block of the formulation."""

from __future__ import annotations

import numpy as np
import pyomo.environ as pyo
import pytest

from voltzone.control import formulation as F
from voltzone.control.options import Weights
from voltzone.control.placement import case_device_set
from voltzone.grid.cases import load_case
from voltzone.grid.powerflow import qv_sensitivity, run_pf
from voltzone.orchestrator.runs import RunConfig, execute


def test_block_rows_are_the_power_flow_jacobian() -> None:
    """At a solved power flow, the numerical sensitivity satisfies the model's J s = e rows exactly."""
    case = load_case("south_norway16")
    net = case.network
    devs = case_device_set(case, "centralized").without_svcs()
    m = F.build_model(net, devs, Weights())
    res = run_pf(net, *case.injections("light", 4))
    s_v = qv_sensitivity(res)
    assert np.all(s_v[net.bus_types == 1] > 0)  # a light grid is on the stable branch
    for i in range(net.n_bus):
        m.vm[i].set_value(res.vm_pu[i])
        m.va[i].set_value(res.va_rad[i])
    # angle part of s from the same linear system
    from voltzone.grid import powerflow as pf

    pq = np.flatnonzero(net.bus_types == 1)
    v = res.vm_pu * np.exp(1j * res.va_rad)
    jac = pf.Jacobian(net.admittance.ybus, pq, pq, pq, None)(v, net.admittance.ybus @ v).toarray()
    s = np.linalg.solve(jac, np.r_[np.zeros(len(pq)), np.ones(len(pq))])
    assert np.allclose(s[len(pq):], s_v[pq])
    for k, i in enumerate(pq):
        m.s_va[i].set_value(s[k])
        m.s_vm[i].set_value(s[len(pq) + k])
    rows = list(m.stab_p.values()) + list(m.stab_q.values())
    assert max(abs(pyo.value(c.body) - pyo.value(c.upper)) for c in rows) < 1e-9


@pytest.mark.parametrize("steps", [1, pytest.param(4, marks=pytest.mark.slow)])
def test_without_svcs_the_optimiser_stays_on_the_physical_branch(steps: int) -> None:
    """Heavy day, no SVCs: every decision's voltages are the ones the plant flow finds (the cold
    step from the flat start in the default suite, 4 steps in the slow one)."""
    cfg = RunConfig(profile="heavy", controller="centralized", no_svc=True, steps=steps, progress=False)
    records, summary = execute(cfg)
    assert summary["plant_failures"] == 0
    assert all(r.max_opt_plant_dv_pu <= 1e-4 for r in records)
