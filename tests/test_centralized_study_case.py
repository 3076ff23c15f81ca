"""The centralized controller on the study's network, verified by the plant flow."""

from __future__ import annotations

import golden
import numpy as np
import pytest

from voltzone.control.controllers import OptimalController, StepInput
from voltzone.orchestrator.runs import RunConfig, execute, prepare

pytestmark = pytest.mark.xdist_group(golden.SHARED)


@pytest.fixture(scope="module", params=["light", "heavy"])
def run(request):
    """The whole day's centralized run; the heavy day's is the golden run's (its compare.json)."""
    cfg = RunConfig(profile=request.param, controller="centralized", progress=False)
    prep = prepare(cfg)
    if request.param == "heavy":
        doc = golden.compare_doc(golden.HEAVY)
        return prep, golden.records(doc, "centralized"), doc["methods"]["centralized"]["totals"]
    records, summary = execute(cfg, prep)
    return prep, records, summary


def test_no_plant_violation_and_plant_agrees(run) -> None:
    _, records, summary = run
    assert summary["plant_failures"] == 0
    assert summary["violations_above_0.1_kv"] == 0
    assert all(r.status in ("optimal", "interrupted") for r in records)
    for r in records:
        assert r.max_opt_plant_dv_pu <= 1e-4
        assert r.max_svc_dev_mvar <= 1e-2  # the SVCs, regulating in the plant, give what the optimiser planned


def test_first_step_switching_is_free_and_later_steps_pay(run) -> None:
    """The study objective of each record, recomputed by hand from the plant's voltages: step 1 has
    no switching term although banks were coupled from their initial steps, step 2 pays w_switch."""
    prep, records, _ = run
    w, devs, net = prep.weights, prep.devices, prep.case.network
    assert w.first_step_w_switch == 0.0 and w.w_switch == 0.1
    step_pu = np.array([b.step_mvar for b in devs.banks]) / devs.s_base_mva
    cost = np.array([s.cost for s in devs.svcs])
    prev = devs.initial_steps()
    for k, r in enumerate(records[:2]):
        steps = np.array([r.bank_steps[b.bus] for b in devs.banks])
        vm = np.array([r.plant_v_kv[b.id] for b in net.buses]) / net.base_kv
        eps = np.maximum(0.0, np.maximum(net.vmin_pu - vm, vm - net.vmax_pu))
        qs = np.array([r.svc_mvar[s.bus] for s in devs.svcs]) / devs.s_base_mva
        switching = np.sum(((steps - prev) * step_pu) ** 2)
        rest = w.w_v * np.sum(eps**2) + w.w_comp * np.sum((steps * step_pu) ** 2) + w.w_svc * np.sum(cost * qs**2)
        if k == 0:
            assert switching > 0  # banks were coupled on the first step ...
            assert r.study_objective == pytest.approx(rest, rel=1e-9)  # ... for free
        else:
            assert r.study_objective == pytest.approx(rest + w.w_switch * switching, rel=1e-9)
        prev = steps


def test_first_step_weight_in_the_model() -> None:
    cfg = RunConfig(profile="light", controller="centralized", steps=2, progress=False)
    prep = prepare(cfg)
    c = OptimalController(prep.case.network, prep.devices, prep.weights, prep.options)
    p, q = prep.injections[0]
    zeros = np.zeros(len(prep.devices.banks), dtype=int)
    c.decide(StepInput(0, p, q, zeros, np.zeros(len(prep.devices.svcs))))
    assert c.model.w_switch.value == 0.0
    c.decide(StepInput(1, p, q, zeros, np.zeros(len(prep.devices.svcs))))
    assert c.model.w_switch.value == pytest.approx(0.1)


def test_study_weights_make_the_objective_the_studys() -> None:
    """With w_loss = w_flat = 0 the model objective is the study's objective evaluated at the plant."""
    cfg = RunConfig(profile="light", controller="centralized", steps=3, weights="w_loss=0,w_flat=0", progress=False)
    records, _ = execute(cfg)
    for r in records:
        assert r.objective == pytest.approx(r.study_objective, abs=1e-6)


def test_whole_objective_at_the_plant_equals_the_optimisers() -> None:
    """Default weights: the objective re-evaluated from the plant's state (losses included) matches."""
    cfg = RunConfig(profile="light", controller="centralized", steps=3, progress=False)
    records, _ = execute(cfg)
    for r in records:
        assert r.grid_objective == pytest.approx(r.objective, rel=1e-6, abs=1e-7)
