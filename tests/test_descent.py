"""The scalable centralized path: relaxation, rounding, descent with swaps, BONMIN as improver."""

from __future__ import annotations

import numpy as np
import pytest

from tests.test_centralized_hand_case import STEP_MVAR, expected_steps, network
from voltzone.control.controllers import StepInput
from voltzone.control.descent import DescentController, relaxation_gap_pct
from voltzone.control.devices import Bank, DeviceSet
from voltzone.control.options import SolverOptions, Weights
from voltzone.control.status import Status


def _hand(options: SolverOptions, second_bank: bool = False):
    w = Weights(w_loss=0.0)
    banks = (Bank(2, STEP_MVAR, -5, 5),) * second_bank + (Bank(3, STEP_MVAR, 0, 30),)
    devices = DeviceSet("hand", 100.0, banks, ())
    net = network()
    p, q = net.scheduled_mw_mvar()
    return DescentController(net, devices, w, options), StepInput(
        step=0, p_mw=p, q_mvar=q, prev_steps=np.zeros(len(banks), dtype=int), prev_svc_mvar=np.zeros(0))


@pytest.mark.parametrize("improve", [0.0, 30.0])
def test_descent_path_decides_the_hand_step_and_reports_its_bound(improve) -> None:
    """The 3-bus hand case: the descent ends at the hand answer n* (with or without the BONMIN improver),
    its bound is the relaxation's objective below it, and the gap in the message is the one computed."""
    ctrl, inp = _hand(SolverOptions(absolute_gap=1e-9, relative_gap=0.0, improve_time_s=improve, descent_effort=100.0))
    d = ctrl.decide(inp)
    assert d.status == Status.OPTIMAL
    assert d.bank_steps[-1] == expected_steps()
    assert d.bound is not None and d.bound <= d.objective + 1e-9
    assert f"gap {relaxation_gap_pct(d.objective, d.bound):.3g} %" in d.message


def test_swaps_are_tried_where_no_single_move_improves() -> None:
    """Two banks on the hand case's feeder; from the relaxation the descent and its swaps reach a point no
    single or swap move improves: checked by re-solving every such neighbour."""
    from voltzone.control.backends import solve

    opts = SolverOptions(absolute_gap=1e-9, relative_gap=0.0, descent_moves=1000, descent_effort=100.0)
    ctrl, inp = _hand(opts, second_bank=True)
    d = ctrl.decide(inp)
    m = ctrl.model
    base = d.bank_steps
    for change in ([(0, 1)], [(0, -1)], [(1, 1)], [(1, -1)], [(0, 1), (1, -1)], [(0, -1), (1, 1)]):
        trial = base.copy()
        for k, s in change:
            trial[k] += s
        banks = ctrl.devices.banks
        if all(banks[k].min_steps <= trial[k] <= banks[k].max_steps for k in range(2)):
            r = solve(m, opts, 60.0, fixed_steps=trial)
            assert not r.has_solution or r.objective >= d.objective - 1e-7, (change, r.objective, d.objective)


def test_case300_defaults_are_decided_without_infeasible_steps() -> None:
    """case300 at its first hour with the defaults (free-Q generators, the soft stability block with bounds
    from the grid): relax-round decides the step, the plant holds it, no bus more than 0.1 kV out of band
    (issue 21: the hard block made this step infeasible)."""
    from voltzone.orchestrator.runs import RunConfig, execute

    records, summary = execute(RunConfig(case="case300", controller="relax-round", steps=1, progress=False))
    assert [r.status for r in records] == ["optimal"]
    assert summary["plant_failures"] == 0 and summary["violations_above_0.1_kv"] == 0
    assert summary["gap_to_bound_pct_max"] is None or summary["gap_to_bound_pct_max"] >= 0


def test_stability_bounds_come_from_the_grid() -> None:
    """case300's own state has responses above the default limit and one negative one (a negative-reactance
    branch): the derived bounds hold that state, and the study's grid keeps the default limit."""
    from voltzone.control.formulation import DEFAULT_STABILITY_LIMIT, stability_margin
    from voltzone.control.placement import controlled_case
    from voltzone.grid.cases import load_case

    case, devs = controlled_case(load_case("case300"), free_q=False)
    mg = stability_margin(case.network, devs, DEFAULT_STABILITY_LIMIT)
    assert mg.upper > 2 * DEFAULT_STABILITY_LIMIT and mg.lower.min() < 0
    sn, sdevs = controlled_case(load_case("south_norway16"))
    assert stability_margin(sn.network, sdevs, DEFAULT_STABILITY_LIMIT).upper == DEFAULT_STABILITY_LIMIT


def test_the_descent_spends_its_share_of_the_relaxations_iterations(monkeypatch) -> None:
    """case57's evening step: a fixed-step re-solve is started only while the step's budget
    (``descent_effort`` times the relaxation's Ipopt iterations, at least ``descent_floor`` / buses)
    is not spent, and a larger budget never decides a dearer step."""
    import dataclasses
    import math

    import voltzone.control.descent as D
    from voltzone.orchestrator.runs import RunConfig, prepare
    from voltzone.orchestrator.simulate import PlantState

    prep = prepare(RunConfig(case="case57", start=18, steps=1, progress=False))
    inp = PlantState.initial(prep.devices).step_input(0, prep.case.network, prep.devices, *prep.injections[0])
    solve = D.solve
    objective = {}
    log: list = []

    def logged(*a, **k):
        log.append((k.get("fixed_steps") is None, solve(*a, **k)))
        return log[-1][1]

    monkeypatch.setattr(D, "solve", logged)
    for effort in (0.0, 0.75, 20.0):
        log.clear()
        opts = dataclasses.replace(prep.options, descent_effort=effort, descent_moves=1000, relative_gap=0.0,
                                   descent_floor=0.0 if effort < 1.0 else 3000.0)
        ctrl = D.DescentController(prep.case.network, prep.devices, prep.weights, opts, prep.stability_limit)
        d = ctrl.decide(inp)
        relaxation = [r for relaxed, r in log if relaxed]
        fixed = [r.iterations for relaxed, r in log if not relaxed]
        budget = math.ceil(max(effort * relaxation[0].iterations, opts.descent_floor / prep.case.network.n_bus))
        assert len(relaxation) == 1 and fixed
        assert all(sum(fixed[:k]) < budget for k in range(1, len(fixed))), (effort, budget, fixed)
        objective[effort] = d.objective
    assert objective[20.0] <= objective[0.75] + 1e-9 <= objective[0.0] + 2e-9
    assert objective[20.0] < objective[0.0] - 1e-4  # the descent moved


def test_a_small_grid_gets_the_descents_floor_of_work() -> None:
    """south_norway16's relaxation takes a handful of Ipopt iterations, so its share alone left the
    descent almost no move (the heavy day with the study's weights ended 39 % above the tree path's
    objective); the floor of ``descent_floor`` / buses iterations decides cheaper steps."""
    import dataclasses

    from voltzone.orchestrator.runs import RunConfig, execute, prepare

    cfg = RunConfig(profile="heavy", controller="centralized", path="descent", weights="w_loss=0,w_flat=0",
                    progress=False)
    prep = prepare(cfg)
    assert prep.options.descent_floor / prep.case.network.n_bus > 100
    floorless = dataclasses.replace(prep, options=dataclasses.replace(prep.options, descent_floor=0.0))
    _, with_floor = execute(cfg, prep)
    _, without = execute(cfg, floorless)
    assert with_floor["plant_failures"] == without["plant_failures"] == 0
    assert with_floor["grid_objective"] < without["grid_objective"] - 0.5


def test_a_failed_warm_first_start_is_not_tried_again(monkeypatch) -> None:
    """Once the warm re-solve of the rounded steps fell back to Ipopt's default start, later steps take
    that start at once (a failed warm start costs about a relaxation), and decide the same steps."""
    import voltzone.control.descent as D
    from voltzone.control.backends import session

    ctrl, inp = _hand(SolverOptions(absolute_gap=1e-9, relative_gap=0.0, descent_effort=100.0))
    reference = ctrl.decide(inp)
    assert ctrl.warm_first_start  # the hand case's warm start holds
    real, calls = D.solve, []

    def failing_warm(m, options, limit, *args, **kw):
        r = real(m, options, limit, *args, **kw)
        if kw.get("fixed_steps") is not None:
            calls.append(kw.get("warm"))
            if kw.get("warm") and len(calls) == 1:  # as if that warm start had failed
                session(m)[0].warm_fallbacks += 1
        return r

    monkeypatch.setattr(D, "solve", failing_warm)
    ctrl.decide(inp)
    assert calls[0] == "far" and not ctrl.warm_first_start  # warm, from the relaxation's point
    calls.clear()
    again = ctrl.decide(inp)
    assert calls[0] is False  # the first start of the next step: Ipopt's default start
    assert again.bank_steps.tolist() == reference.bank_steps.tolist()
    assert again.objective == pytest.approx(reference.objective, rel=1e-4)  # Ipopt tolerance: 1e-11 here


def test_the_rounded_steps_warm_started_from_farther_away_reach_the_default_starts_point() -> None:
    """case300, hour 17: the re-solve of the rounded relaxed steps warm-started from the relaxation's
    primal-dual point with a moderate barrier (``warm="far"``) ends at the objective of Ipopt's
    default start (to its tolerance) in fewer iterations."""
    from voltzone.control import formulation as F
    from voltzone.control.backends import solve
    from voltzone.orchestrator.runs import RunConfig, make_controller, prepare
    from voltzone.orchestrator.simulate import PlantState

    prep = prepare(RunConfig(case="case300", profile="day", progress=False))
    ctrl = make_controller("centralized", prep)
    net, devices, (p, q) = prep.case.network, prep.devices, prep.injections[17]
    inp = PlantState.initial(devices).step_input(1, net, devices, p, q)
    m, opts = ctrl.model, ctrl.options
    F.set_step_data(m, inp.p_mw, inp.q_mvar, ctrl.local_steps(inp.prev_steps), ctrl.weights, first_step=False)
    runs = {}
    for warm in (False, "far"):
        assert solve(m, opts, 60.0, "ipopt").has_solution
        runs[warm] = solve(m, opts, 60.0, fixed_steps=ctrl.rounded_steps(), warm=warm)
        assert runs[warm].status == Status.OPTIMAL
    assert runs["far"].objective == pytest.approx(runs[False].objective, rel=1e-5)  # 1.6e-6 apart here
    assert runs["far"].iterations < runs[False].iterations, (runs["far"].iterations, runs[False].iterations)


def test_no_move_is_started_with_fewer_iterations_left_than_a_move_has_needed() -> None:
    """The descent's budget: once a move has been solved in 12 Ipopt iterations, 10 left start no
    further move (it would only be cut short, as a descent on case1354pegase did at each step);
    unsolved moves do not count, and without any solved move the iterations left decide alone."""
    from voltzone.control.backends import SolveResult
    from voltzone.control.descent import Budget

    def result(status: Status, iterations: int) -> SolveResult:
        return SolveResult(status, 1.0, None, 0.1, 0.0, None, "ipopt", iterations=iterations)

    budget = Budget(iterations=40)
    budget.take(result(Status.ERROR, 6))  # cut short: says nothing of what a move needs
    assert budget.least is None and not budget.spent()
    budget.take(result(Status.OPTIMAL, 12))
    assert budget.iterations == 22 and budget.least == 12 and not budget.spent()
    budget.take(result(Status.OPTIMAL, 12))
    assert budget.iterations == 10 and budget.spent() and budget.cut
    assert not Budget(iterations=10).spent()  # no move solved yet: one may start
    assert Budget(iterations=10, least=12).spent()  # what earlier steps' moves needed counts
