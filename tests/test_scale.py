"""Beyond 16 buses: default device placement, generated daily profiles, and runs on IEEE cases."""

from __future__ import annotations

import numpy as np
import pytest

from voltzone.control.devices import device_file_dict, device_set_from_dict
from voltzone.control.placement import case_device_set
from voltzone.grid.cases import load_case
from voltzone.grid.network import BusType
from voltzone.grid.profiles import RTS_WINTER_WEEKDAY_PCT, daily_profile
from voltzone.grid.scenarios import MonteCarloRules, scenario
from voltzone.orchestrator.compare import run_method, zoning_of
from voltzone.orchestrator.runs import RunConfig, prepare
from voltzone.orchestrator.simulate import summarize


@pytest.mark.parametrize("name", ["case14", "case118"])
def test_placement_is_deterministic_and_within_limits(name):
    case = load_case(name)
    net = case.network
    a, b = case_device_set(case), case_device_set(load_case(name))
    assert a == b and a.banks and a.svcs
    pq = {bus.id for bus in net.buses if bus.type == BusType.PQ}
    from voltzone.control.placement import MIN_SHUNT_BANK_MVAR

    shunts = {sh.bus for sh in net.shunts if abs(sh.b_mvar) >= MIN_SHUNT_BANK_MVAR}
    gens = {g.bus for g in net.generators}
    b_of = {sh.bus: sh.b_mvar for sh in net.shunts}
    for bank in a.banks:
        assert bank.bus in pq | shunts
        assert bank.min_steps <= 0 <= bank.max_steps and bank.min_steps < bank.max_steps
        if bank.replaces_shunt:  # the case's own shunt, switchable in halves, starting full
            assert bank.step_mvar == pytest.approx(abs(b_of[bank.bus]) / 2)
            assert bank.initial_steps * bank.step_mvar == pytest.approx(b_of[bank.bus])
        else:
            assert 5.0 <= bank.step_mvar <= 100.0 and bank.initial_steps == 0
    for svc in a.svcs:
        assert svc.bus in pq and svc.bus not in gens and svc.bus not in {bk.bus for bk in a.banks}
        assert -300.0 <= svc.min_mvar < 0 < svc.max_mvar <= 300.0
    assert len(a.banks) >= net.n_bus // 10 and len(a.svcs) == max(1, net.n_bus // 25)
    # the file form reads back to the same set
    assert device_set_from_dict(device_file_dict(a), net, a.name, "test") == a


def test_daily_profile_follows_the_shape_and_is_reproducible():
    net = load_case("case30").network
    p1, q1 = daily_profile(net, seed=4)
    p2, q2 = daily_profile(net, seed=4)
    assert p1.tobytes() == p2.tobytes() and q1.tobytes() == q2.tobytes()
    assert daily_profile(net, seed=5)[0].tobytes() != p1.tobytes()
    assert p1.shape == (24, net.n_bus)
    free = np.isnan(p1[0])
    ref = [i for i, b in enumerate(net.buses) if b.type == BusType.REF]
    assert all(free[ref])
    load = -np.nansum(np.where(p1 < 0, p1, 0.0), axis=1)  # consumption per hour
    shape = np.asarray(RTS_WINTER_WEEKDAY_PCT) / 100.0
    assert np.corrcoef(load, shape)[0, 1] > 0.95  # the day has the RTS shape (noise is per bus)
    assert np.argmax(load) in (16, 17, 18)


def test_monte_carlo_family_generalises_to_ieee_cases():
    case = load_case("case57")
    rules = MonteCarloRules.from_profiles(case.profiles)
    fixed = ~rules.free
    s = scenario(rules, 6, seed=2, index=0)
    assert np.all(np.abs(np.diff(s[:, fixed], axis=0)) <= rules.max_step_mw[fixed] + 1e-9)
    assert np.all(s[:, fixed].sum(axis=1) <= 0)


@pytest.mark.parametrize("method", ["centralized", "exchange"])
def test_case30_three_steps_verified_by_the_plant(method):
    cfg = RunConfig(case="case30", profile="day", steps=3, progress=False)
    prep = prepare(cfg)
    zoning = zoning_of(prep, 2) if method == "exchange" else None
    records = run_method(method, prep, zoning, "inprocess", cfg, 60)
    s = summarize(prep.case.network, records)
    assert len(records) == 3 and s["plant_failures"] == 0
    for r in records:
        assert r.plant_ok and r.status in ("optimal", "interrupted")
        assert r.max_opt_plant_dv_pu is None or r.max_opt_plant_dv_pu < 1e-3
    assert s["violations_above_0.1_kv"] == 0


def test_free_q_generators_bring_their_buses_into_the_band():
    """case14's generators hold 1.045-1.09 pu against a 1.06 pu limit; free-Q within their limits they may
    move their set points, and the optimiser brings every bus into the band."""
    from voltzone.orchestrator.runs import execute

    held, s_held = execute(RunConfig(case="case14", profile="day", steps=2, progress=False, free_q=False))
    free, s_free = execute(RunConfig(case="case14", profile="day", steps=2, progress=False, free_q=True))
    assert s_held["violations_above_0.1_kv"] > 0 and s_free["violations_above_0.1_kv"] == 0
    assert s_free["plant_failures"] == 0 and s_free["grid_objective"] < s_held["grid_objective"]
    prep = prepare(RunConfig(case="case14", profile="day", free_q=True, progress=False))
    gens = [s for s in prep.devices.svcs if s.cost == 0.0]
    assert {s.bus for s in gens} == {2, 3, 6, 8}  # the PV buses; the reference bus 1 keeps its set point
    assert all(s.initial_setpoint_pu is not None and s.min_mvar <= 0 <= s.max_mvar for s in gens)


def test_bonmin_keeps_to_its_time_limit_through_the_root_resolves():
    """case118's cold step: BONMIN checks its limit only between NLPs, and each of the root's ten
    re-solves from random starts ran about 9 s, so an 8 s limit ended after 103 s.  Each Ipopt call
    now gets a share of the limit; a tenfold margin leaves room for a loaded machine."""
    import time

    from voltzone.control.controllers import OptimalController, StepInput

    limit = 4.0
    prep = prepare(RunConfig(case="case118", progress=False, free_q=False, first_step_time_limit_s=limit,
                             time_limit_s=limit))
    assert prep.options.num_resolve_at_root == 10
    c = OptimalController(prep.case.network, prep.devices, prep.weights, prep.options,
                          stability_limit=prep.stability_limit)
    p, q = prep.injections[17]
    t = time.perf_counter()
    d = c.decide(StepInput(step=0, p_mw=p, q_mvar=q, prev_steps=prep.devices.initial_steps(),
                           prev_svc_mvar=np.zeros(len(prep.devices.svcs))))
    assert time.perf_counter() - t < 10 * limit
    assert d.status in ("optimal", "interrupted") and d.objective is not None


def test_banks_that_replace_shunts_leave_the_grid_as_the_case_has_it():
    """case118's shunt buses: the controlled grid (shunt B out, banks at their initial steps in) has the
    power flow of the case itself (an invariant: the same admittance at every bus)."""
    from voltzone.control.placement import controlled_case
    from voltzone.control.plant import plant_flow
    from voltzone.grid.powerflow import run_pf

    case = load_case("case118")
    ctrl, devs = controlled_case(case, free_q=False)
    assert any(b.replaces_shunt for b in devs.banks)
    assert sum(abs(sh.b_mvar) for sh in ctrl.network.shunts) < sum(abs(sh.b_mvar) for sh in case.network.shunts)
    own = run_pf(case.network)
    p, q = case.network.scheduled_mw_mvar()
    plant = plant_flow(ctrl.network, p, q, devs, devs.initial_steps(), np.zeros(len(devs.svcs)))
    # a bank is a constant injection, the shunt it replaced a constant admittance: equal where V = 1 pu,
    # close elsewhere (case118's shunt buses sit within 5 % of 1 pu)
    assert np.max(np.abs(plant.pf.vm_pu - own.vm_pu)) < 5e-3


def test_one_ipopt_solver_serves_every_time_limit():
    """A session builds one Ipopt solver (building one differentiates the whole model) and each
    solve keeps to its own limits, checked after every iteration: case118's relaxation stopped at
    1e-4 CPU s, or after 4 iterations, reports Ipopt's status for that limit (not a Ctrl-C), then
    solves in full."""
    from voltzone import interrupts
    from voltzone.control import formulation as F
    from voltzone.control.backends import session, solve
    from voltzone.control.status import Status

    prep = prepare(RunConfig(case="case118", progress=False))
    m = F.build_model(prep.case.network, prep.devices, prep.weights, stability_limit=prep.stability_limit)
    p, q = prep.injections[17]
    F.set_step_data(m, p, q, prep.devices.initial_steps(), prep.weights, first_step=True)
    short = solve(m, prep.options, 1e-4, "ipopt")
    assert short.message == "Maximum_CpuTime_Exceeded" and short.iterations <= 3
    assert not interrupts.requested()
    capped = solve(m, prep.options, 60.0, "ipopt", iterations=4)
    assert capped.message == "Maximum_Iterations_Exceeded" and capped.iterations <= 4
    assert not interrupts.requested()
    full = solve(m, prep.options, 60.0, "ipopt")
    assert full.status == Status.OPTIMAL and full.iterations > 4
    sess, _ = session(m)
    assert [k for k in sess.solvers if k[0].startswith("ipopt")] == [("ipopt",)]


def test_a_large_grids_first_step_starts_from_the_plant_flow(monkeypatch) -> None:
    """From PLANT_START_FROM_BUSES buses on (lowered to case14's size) a whole-grid model's first step
    starts at the plant's flow: every real-power balance holds there, where the model's own start
    (flat angles, idle generators) misses it by far; the step solves to the same decision.  On
    case9241pegase the relaxation from its own start had not converged after 478 s."""
    import pyomo.environ as pyo

    from voltzone.control import controllers as C
    from voltzone.control.controllers import StepInput
    from voltzone.orchestrator.runs import make_controller

    prep = prepare(RunConfig(case="case14", profile="day", steps=1, controller="relax-round", progress=False))
    p, q = prep.injections[0]
    inp = StepInput(0, p, q, prep.devices.initial_steps(), np.zeros(len(prep.devices.svcs)))

    def start_and_decide():
        ctrl = make_controller("relax-round", prep)
        ctrl.load_step(inp)
        balance = max(abs(pyo.value(c.body) - pyo.value(c.upper)) for c in ctrl.model.p_balance.values())
        return balance, ctrl.decide(inp)

    own, by_own = start_and_decide()
    monkeypatch.setattr(C, "PLANT_START_FROM_BUSES", 14)
    plant, by_plant = start_and_decide()
    assert plant < 1e-8 < 0.01 < own
    assert by_plant.status == by_own.status and by_plant.objective == pytest.approx(by_own.objective, rel=1e-6)
    assert list(by_plant.bank_steps) == list(by_own.bank_steps)
