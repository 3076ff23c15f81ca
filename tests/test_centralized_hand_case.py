"""A 3-bus radial case whose optimal bank step follows from the closed-form two-bus voltage."""

from __future__ import annotations

import math

import numpy as np
import pyomo.environ as pyo
import pytest

from voltzone.control import formulation as F
from voltzone.control.backends import solve
from voltzone.control.devices import Bank, DeviceSet
from voltzone.control.options import SolverOptions, Weights
from voltzone.control.status import Status
from voltzone.grid.network import Branch, Bus, BusType, Load, Network

P_LOAD, Q_LOAD = 1.0, 0.5  # pu on 100 MVA
X_TOTAL = 0.1  # two lossless lines of 0.05 pu in series
STEP_MVAR = 10.0
VMIN3 = 0.95


def receiving_voltage(q_bank_pu: float) -> float:
    """Upper solution of V^4 + (2 Q x - 1) V^2 + x^2 (P^2 + Q^2) = 0 (sending end 1 pu, lossless line)."""
    q = Q_LOAD - q_bank_pu
    b = 2 * q * X_TOTAL - 1.0
    c = X_TOTAL**2 * (P_LOAD**2 + q**2)
    return math.sqrt((-b + math.sqrt(b * b - 4 * c)) / 2)


def network() -> Network:
    buses = (
        Bus(1, "source", 400.0, BusType.REF, vm_pu=1.0, vmin_pu=0.9, vmax_pu=1.1),
        Bus(2, "middle", 400.0, vmin_pu=0.8, vmax_pu=1.2),
        Bus(3, "load", 400.0, vmin_pu=VMIN3, vmax_pu=1.05),
    )
    branches = (Branch(1, 1, 2, 0.0, 0.05), Branch(2, 2, 3, 0.0, 0.05))
    return Network("hand3", 100.0, buses, branches, loads=(Load(3, P_LOAD * 100, Q_LOAD * 100),))


def expected_steps() -> int:
    for n in range(0, 31):
        if receiving_voltage(n * STEP_MVAR / 100) >= VMIN3:
            return n
    raise AssertionError("no step count reaches the band")


@pytest.mark.parametrize("solver", ["bonmin", "scip"])
def test_optimal_step_matches_hand_calculation(solver: str) -> None:
    n_star = expected_steps()
    assert 1 <= n_star < 30
    # the step below leaves a violation whose cost dwarfs the extra bank's w_comp cost
    w = Weights(w_loss=0.0, first_step_w_switch=0.0)  # the study's free first step
    short = VMIN3 - receiving_voltage((n_star - 1) * STEP_MVAR / 100)
    assert w.w_v * short**2 > 10 * w.w_comp * (2 * n_star - 1) * (STEP_MVAR / 100) ** 2
    devices = DeviceSet("hand", 100.0, (Bank(3, STEP_MVAR, 0, 30),), ())
    net = network()
    m = F.build_model(net, devices, w)
    p, q = net.scheduled_mw_mvar()
    F.set_step_data(m, p, q, np.zeros(1, dtype=int), w, first_step=True)
    # a tight gap: the hand answer is a matter of w_comp differences of 1e-5 (the default gap is 1e-3)
    res = solve(m, SolverOptions(solver=solver, absolute_gap=1e-9), 60.0)
    assert res.status == Status.OPTIMAL
    sol = F.extract(m)
    assert sol.bank_steps[0] == n_star
    assert sol.vm_pu[3] == pytest.approx(receiving_voltage(n_star * STEP_MVAR / 100), abs=1e-6)
    expected_obj = w.w_comp * (n_star * STEP_MVAR / 100) ** 2
    # the stability margin is far from binding: its slack is zero up to the solver's tolerance (1e-8)
    stab = pyo.value(m.cost_stability)
    assert abs(stab) < 1e-8
    # the solver's feasibility tolerance (Ipopt 1e-8; SCIP 1e-6 on each row, eps up to 2e-6) bounds w_v eps^2
    tol = 1e-7 if solver == "bonmin" else 5e-6
    assert res.objective - w.w_stability * stab == pytest.approx(expected_obj, abs=tol)


def test_bonmin_and_scip_agree_within_gap() -> None:
    w = Weights(w_loss=0.0, first_step_w_switch=0.0)  # the study's free first step
    devices = DeviceSet("hand", 100.0, (Bank(3, STEP_MVAR, 0, 30),), ())
    objs = []
    for solver in ("bonmin", "scip"):
        m = F.build_model(network(), devices, w)
        p, q = network().scheduled_mw_mvar()
        F.set_step_data(m, p, q, np.zeros(1, dtype=int), w, first_step=True)
        objs.append(solve(m, SolverOptions(solver=solver), 60.0).objective)
    assert abs(objs[0] - objs[1]) <= SolverOptions().absolute_gap


def test_warm_step_within_the_gap_of_its_relaxation_skips_bonmin_with_its_answer() -> None:
    """A warm step whose best bounding point (the hand answer held) is within the gap of the
    relaxation is decided without BONMIN, and BONMIN, run on the same step, agrees."""
    from voltzone.control.controllers import OptimalController, StepInput

    n_star = expected_steps()
    w = Weights(w_loss=0.0, first_step_w_switch=0.0)  # the study's free first step
    devices = DeviceSet("hand", 100.0, (Bank(3, STEP_MVAR, 0, 30),), ())
    net = network()
    p, q = net.scheduled_mw_mvar()
    inp = StepInput(step=1, p_mw=p, q_mvar=q, prev_steps=np.array([n_star]), prev_svc_mvar=np.zeros(0))
    opts = SolverOptions(solver="bonmin")
    ctrl = OptimalController(net, devices, w, opts)
    d = ctrl.decide(inp)
    assert d.message == "incumbent within the gap of the relaxation"
    assert d.bank_steps[0] == n_star
    assert d.objective - d.bound <= opts.absolute_gap
    m = ctrl.model
    res = solve(m, opts, 60.0)  # BONMIN on the step data decide loaded
    assert res.status == Status.OPTIMAL
    assert F.extract(m).bank_steps[0] == n_star
    assert abs(res.objective - d.objective) <= opts.absolute_gap


@pytest.mark.parametrize("start", [0, 30])
def test_local_search_descends_to_the_hand_step_from_either_end(start: int) -> None:
    """One bank: the objective falls step by step to n* (violation shrinking) and rises above it
    (compensation cost), so single-step descent from either end of the range stops at n*."""
    from voltzone.control.descent import local_search

    n_star = expected_steps()
    w = Weights(w_loss=0.0, first_step_w_switch=0.0)  # the study's free first step
    devices = DeviceSet("hand", 100.0, (Bank(3, STEP_MVAR, 0, 30),), ())
    net = network()
    m = F.build_model(net, devices, w)
    p, q = net.scheduled_mw_mvar()
    F.set_step_data(m, p, q, np.zeros(1, dtype=int), w, first_step=True)
    # a tight gap, as above: steps near n* differ by w_comp amounts of 1e-5 to 1e-3
    found = local_search(m, SolverOptions(absolute_gap=1e-9), 60.0, np.array([start]))
    assert found is not None
    steps, there = found
    assert steps[0] == n_star
    # the model is left at the result
    assert F.extract(m).bank_steps[0] == n_star
    assert F.extract(m).vm_pu[3] == pytest.approx(receiving_voltage(n_star * STEP_MVAR / 100), abs=1e-6)
    # ... and the solve it returns is the one there (to Ipopt's tolerance: warm started, it stops
    # 7e-7 above a cold re-solve on this 1e-5 objective)
    assert there.objective == pytest.approx(solve(m, SolverOptions(), 60.0, fixed_steps=steps).objective, abs=1e-6)
    # with the default gap the descent may stop early, but only within the gap of the optimum
    opts = SolverOptions()
    steps, _ = local_search(m, opts, 60.0, np.array([start]))
    at = solve(m, opts, 60.0, fixed_steps=steps)
    assert at.objective <= w.w_comp * (n_star * STEP_MVAR / 100) ** 2 + opts.absolute_gap + 1e-7


@pytest.mark.parametrize("upper", [None, 1e-3])
def test_the_tree_runs_on_the_hard_stability_block_only_where_the_relaxation_holds_it(
        upper: float | None, monkeypatch: pytest.MonkeyPatch) -> None:
    """BONMIN's tree runs with the stability slacks held at 0 where the step's relaxation needs none
    (the hand answer), and on the soft block where it does (a bound of 1e-3 pu/pu that no point of
    the hand grid meets): decided either way, never infeasible, the slacks released after."""
    from voltzone.control import controllers
    from voltzone.control.controllers import OptimalController, StepInput

    held_in_tree = []

    def spy(model, opts, limit, solver=None, **kw):
        if solver == "bonmin":
            held_in_tree.append(all(v.ub == 0.0 for v in model.s_slack.values()))
        return solve(model, opts, limit, solver, **kw)

    monkeypatch.setattr(controllers, "solve", spy)
    if upper is not None:
        monkeypatch.setattr(F, "stability_margin", lambda net, devices, limit: F.StabilityMargin(
            np.zeros(net.n_bus), upper))
    w = Weights(w_loss=0.0, first_step_w_switch=0.0)
    devices = DeviceSet("hand", 100.0, (Bank(3, STEP_MVAR, 0, 30),), ())
    net = network()
    p, q = net.scheduled_mw_mvar()
    inp = StepInput(step=0, p_mw=p, q_mvar=q, prev_steps=np.array([0]), prev_svc_mvar=np.zeros(0))
    ctrl = OptimalController(net, devices, w, SolverOptions(solver="bonmin"))
    d = ctrl.decide(inp)
    m = ctrl.model
    assert d.status == Status.OPTIMAL
    assert all(v.ub is None and v.lb == 0.0 for v in m.s_slack.values())
    assert held_in_tree == [upper is None]
    if upper is None:
        assert d.bank_steps[0] == expected_steps()
        assert F.stability_slack(m) <= 1e-7
    else:
        assert F.stability_slack(m) > 0.1  # the block is widened, at its cost
