"""Explanations of each switching and SVC move, checked against plant flows run here, and
``voltzone explain`` on the outputs that hold step records."""

from __future__ import annotations

import numpy as np
import pytest

from voltzone.control.formulation import study_objective
from voltzone.control.plant import plant_flow
from voltzone.orchestrator.cli import main
from voltzone.orchestrator.explain import explanation_order
from voltzone.orchestrator.runs import RunConfig, make_controller, prepare
from voltzone.orchestrator.simulate import simulate


@pytest.fixture(scope="module")
def rule_day():
    """The rule controller on the heavy day's first 2 steps: at step 2 it switches the bank at bus 1,
    which lifts bus 1 into the band."""
    prep = prepare(RunConfig(profile="heavy", steps=2, progress=False))
    records = simulate(prep.case.network, prep.devices, prep.weights, make_controller("rule", prep), prep.injections,
                       progress=False)
    return prep, records


def _steps(prep, record) -> np.ndarray:
    return np.array([record.bank_steps[b.bus] for b in prep.devices.banks])


def test_a_move_that_lifts_a_bus_into_the_band_says_so_and_what_it_saved(rule_day) -> None:
    prep, records = rule_day
    moves = records[1].explained()["moves"]
    bank1 = next(m for m in moves if m["device"] == "bank" and m["bus"] == 1)
    assert (bank1["from"], bank1["to"]) == (1, 2)
    assert [b["bus"] for b in bank1["band"]] == [1]
    net = prep.case.network
    i = net.bus_index[1]
    assert bank1["band"][0]["without_kv"] < net.vmin_pu[i] * net.base_kv[i]  # out of the band without it
    assert records[1].plant_v_kv[1] >= net.vmin_pu[i] * net.base_kv[i] - 1e-6  # in it with it
    assert bank1["saved"] == pytest.approx(sum(bank1["saved_by"].values()), abs=1e-9)
    assert bank1["saved_by"]["band"] > 0 and bank1["saved_by"]["switching"] < 0  # it paid for a switching


def test_what_a_move_saved_is_the_objective_of_a_plant_flow_without_it(rule_day) -> None:
    """Recomputed here from the plant flow with the bank held (independent of the explainer)."""
    prep, records = rule_day
    k, bus = 1, 6
    net, devices = prep.case.network, prep.devices
    decided, prev = _steps(prep, records[k]), _steps(prep, records[k - 1])
    held = decided.copy()
    held[[b.bus for b in devices.banks].index(bus)] = prev[[b.bus for b in devices.banks].index(bus)]
    p, q = prep.injections[k]
    svc = np.array([records[k].svc_mvar[s.bus] for s in devices.svcs])

    def whole(steps):
        # the rule controller's SVCs regulate their buses to 1.0 pu (RuleSettings.svc_setpoint_pu)
        plant = plant_flow(net, p, q, devices, steps, svc, None, np.ones(len(devices.svcs)),
                           records[k - 1].plant_voltage)
        return study_objective(prep.weights, devices, plant.pf.vm_pu, net.vmin_pu, net.vmax_pu, steps, prev,
                               plant.svc_mvar, False, injection_sum_pu=float(plant.pf.p_mw.sum()) / net.base_mva)

    move = next(m for m in records[k].explained()["moves"] if m["device"] == "bank" and m["bus"] == bus)
    assert whole(decided) == pytest.approx(records[k].grid_objective, rel=1e-9)  # the same plant as the record's
    assert move["saved"] == pytest.approx(whole(held) - whole(decided), rel=1e-6, abs=1e-9)


def test_bank_switchings_are_explained_before_larger_svc_moves() -> None:
    moved = [("svc", 0, 150.0), ("bank", 1, 100.0), ("svc", 2, 5.0), ("bank", 0, 200.0), ("svc", 1, 60.0)]
    assert [(k, i) for k, i, _ in explanation_order(moved)] == [("bank", 0), ("bank", 1), ("svc", 0), ("svc", 1),
                                                                  ("svc", 2)]


def test_explain_reads_a_run_a_compare_folder_and_a_decision_log(tmp_path, capsys) -> None:
    run, cmp = tmp_path / "run", tmp_path / "cmp"
    assert main(["run", "--steps", "2", "--controller", "rule", "--quiet", "--out", str(run)]) == 0
    assert main(["compare", "--steps", "2", "--methods", "rule,relax-round", "--out", str(cmp)]) == 0
    capsys.readouterr()
    assert main(["explain", str(run), "--step", "2"]) == 0
    text = capsys.readouterr().out
    assert "bank at bus 1: step 1 -> 2: keeps buses 1 (" in text
    assert main(["explain", str(cmp), "--step", "2"]) == 0
    text = capsys.readouterr().out
    assert "rule, step 2" in text and "relax-round, step 2" in text
    assert main(["explain", str(cmp), "--step", "1", "--method", "relax-round"]) == 0
    assert "rule, step" not in capsys.readouterr().out
    for argv, said in (([str(run), "--step", "3"], "has steps 1 to 2"),
                       ([str(tmp_path), "--step", "1"], "not a voltzone run folder"),
                       ([str(cmp), "--step", "1", "--method", "exchange"], "runs here: ")):
        assert main(["explain", *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and said in err[0], err


def test_a_reader_leaves_a_log_being_written_untouched(tmp_path, rule_day, capsys) -> None:
    """explain (and the console) read a decision log a supervisor may be writing: a torn last line is
    left out, never cut off the file."""
    from voltzone.orchestrator.decision_log import DecisionLog

    _, records = rule_day
    log = tmp_path / "d.jsonl"
    DecisionLog(log).append({"step": 0, "record": records[0].to_json()})
    with open(log, "a", encoding="utf-8") as fh:
        fh.write('{"step": 1, "rec')  # the writer is in the middle of step 2
    before = log.read_bytes()
    assert main(["explain", str(log), "--step", "1"]) == 0
    assert "d.jsonl, step 1" in capsys.readouterr().out
    assert log.read_bytes() == before
