"""Monte Carlo study: scenario rules, reproducibility, resume after a kill, KPI counters, the CLI."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from voltzone.control.options import Weights
from voltzone.grid.cases import load_case
from voltzone.grid.scenarios import MonteCarloRules, scenario
from voltzone.orchestrator.cli import main
from voltzone.orchestrator.report import cost_level, model_kpis


@pytest.fixture(scope="module")
def case():
    return load_case("south_norway16")


@pytest.fixture(scope="module")
def rules(case):
    return MonteCarloRules.from_profiles(case.profiles)


def test_rules_follow_the_profiles(case, rules):
    light, heavy = case.profiles["light"], case.profiles["heavy"]
    bus = 0  # bus 1: 820..990 MW light, heavy reaches lower
    both = np.concatenate([light[:, bus], heavy[:, bus]])
    assert rules.lower_mw[bus] == both.min() and rules.upper_mw[bus] == both.max()
    d = max(np.abs(np.diff(light[:, bus])).max(), np.abs(np.diff(heavy[:, bus])).max())
    assert rules.max_step_mw[bus] == d
    assert list(np.flatnonzero(rules.free)) == [8, 15]  # buses 9 and 16


def test_scenario_rules_hold_on_1000_scenarios(rules):
    fixed = ~rules.free
    for k in range(1000):
        s = scenario(rules, 12, seed=7, index=k)
        assert np.all(np.isnan(s[:, rules.free]))
        p = s[:, fixed]
        assert np.all(p[0] >= rules.lower_mw[fixed]) and np.all(p[0] <= rules.upper_mw[fixed])
        assert np.all(np.abs(np.diff(p, axis=0)) <= rules.max_step_mw[fixed] + 1e-9)
        assert np.all(p.sum(axis=1) <= 0.0)


def test_variant_bounds_are_reduced(case):
    base = MonteCarloRules.from_profiles(case.profiles)
    var = MonteCarloRules.from_profiles(case.profiles, 2.0, 1.5)
    fixed = ~base.free
    assert np.all(var.lower_mw[fixed] <= var.upper_mw[fixed])
    span_b = np.maximum(abs(base.lower_mw[fixed]), abs(base.upper_mw[fixed]))
    span_v = np.maximum(abs(var.lower_mw[fixed]), abs(var.upper_mw[fixed]))
    assert np.all(span_v < span_b)


def test_scenarios_reproducible_by_seed(rules):
    a = scenario(rules, 12, seed=3, index=5)
    b = scenario(rules, 12, seed=3, index=5)
    assert a.tobytes() == b.tobytes()
    assert scenario(rules, 12, seed=4, index=5).tobytes() != a.tobytes()
    assert scenario(rules, 12, seed=3, index=6).tobytes() != a.tobytes()


def _record(step, v_kv, steps, status="optimal", svc=(), obj=0.0, plant_ok=True, switches=0):
    whole = None if obj is None else obj + 1.0
    return {"step": step, "status": status, "study_objective": obj, "grid_objective": whole,
            "seconds": 1.0, "overhead_seconds": 0.5, "switches": switches,
            "bank_steps": {str(b): n for b, n in steps.items()},
            "svc_mvar": {str(b): q for b, q in svc}, "plant_v_kv": {str(b): v for b, v in v_kv.items()},
            "losses_mw": 10.0, "plant_ok": plant_ok}


def test_kpi_counters_on_a_hand_built_two_case_result(case):
    net = case.network
    w = Weights.from_case(case.data, case.name)
    ids = [b.id for b in net.buses]
    ok = dict.fromkeys(ids, 410.0)
    hot = {**ok, 3: 420.2, 4: 420.07}  # 0.2 kV above: counts at all three thresholds; 0.07: at 0.05 and 0.01
    cold = {**ok, 5: 399.98}  # 0.02 kV below: only at 0.01
    c1 = {"records": [
        _record(0, ok, {1: 2, 2: -1}, obj=0.05),  # capacitors and reactors at once; no cost
        _record(1, hot, {1: 4, 2: 0}, obj=0.5, switches=3, svc=[(5, 30.0), (6, -20.0)]),  # low cost
    ]}
    c2 = {"records": [
        _record(0, cold, {1: 0, 2: -3}, status="interrupted", obj=5.0),  # medium
        _record(1, ok, {1: 0, 2: -3}, status="error", plant_ok=False, obj=None),  # collapsed: high, all buses
    ]}
    k = model_kpis(net, w, [c1, c2, {"error": "boom"}])
    n = net.n_bus
    assert k["total_optimizations"] == 4 and k["voltage_levels_controlled"] == 4 * n
    assert k["violations_above_0.1_kv"] == 1 + n
    assert k["violations_above_0.05_kv"] == 2 + n
    assert k["violations_above_0.01_kv"] == 3 + n
    assert k["highest_capacitors_one_bus"] == 4 and k["highest_reactors_one_bus"] == 3
    assert k["both_coupled"] == 1 and k["both_coupled_rate"] == 0.25
    assert k["statuses"]["optimal"] == 2 and k["statuses"]["interrupted"] == 1 and k["statuses"]["error"] == 1
    assert k["cost_levels"] == {"no": 1, "low": 1, "medium": 1, "high": 1}
    assert k["cases_failed"] == 1 and k["errors"] == ["boom"]
    assert k["per_simulation"]["switchings"] == [3, 0]
    assert k["per_simulation"]["svc_generation_mvar"] == [30.0, 0.0]
    assert k["per_simulation"]["svc_consumption_mvar"] == [20.0, 0.0]
    assert k["per_simulation"]["seconds"] == [3.0, 3.0]
    assert k["plant_failures"] == 1


def test_cost_levels_follow_the_study_thresholds(case):
    w = Weights.from_case(case.data, case.name)
    assert [cost_level(c, w) for c in (0.0, w.w_switch, w.w_svc, 10 * w.w_svc, None)] == [
        "no", "low", "medium", "high", "high"]


def test_study_cli_small_runs_and_reports(tmp_path, capsys):
    out = tmp_path / "study"
    rc = main(["study", "--cases", "2", "--steps", "1", "--jobs", "2", "--out", str(out), "--quiet"])
    assert rc == 0
    kpis = json.loads((out / "kpis.json").read_text())
    models = ["centralized", "centralized-nosvc", "variant", "exchange", "independent", "rule"]
    assert list(kpis["models"]) == models
    for m in models:
        files = sorted((out / "cases" / m).glob("case-*.json"))
        assert len(files) == 2
        k = kpis["models"][m]
        assert k["cases_failed"] == 0 and k["total_optimizations"] == 2
        # the table counts what the case files hold
        sw = [sum(r["switches"] for r in json.loads(f.read_text())["records"]) for f in files]
        assert k["per_simulation"]["switchings"] == sw
    assert kpis["models"]["centralized"]["violations_above_0.1_kv"] == 0
    assert kpis["models"]["centralized-nosvc"]["per_simulation"]["svc_generation_mvar"] == [0.0, 0.0]
    report = (out / "report.md").read_text()
    assert "## Who wins" in report and "Total optimizations | 2" in report
    assert all((out / f).exists() for f in ("voltage_histogram.png", "switchings.png", "cost_levels.png"))
    # the same scenarios for every model of a family, recorded in the case files
    a = json.loads((out / "cases" / "centralized" / "case-0001.json").read_text())["scenario_mw"]
    b = json.loads((out / "cases" / "rule" / "case-0001.json").read_text())["scenario_mw"]
    assert a == b


def test_study_bad_input_one_line_nothing_written(tmp_path, capsys):
    out = tmp_path / "s"
    assert main(["study", "--models", "centralized,bogus", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bogus" in err[0] and "--models" in err[0]
    assert not out.exists()


def test_study_refuses_to_mix_seeds(tmp_path, capsys):
    out = tmp_path / "s"
    assert main(["study", "--models", "rule", "--cases", "1", "--steps", "2", "--jobs", "1", "--out", str(out),
                 "--quiet"]) == 0
    capsys.readouterr()
    assert main(["study", "--models", "rule", "--cases", "1", "--steps", "2", "--seed", "9", "--jobs", "1",
                 "--out", str(out), "--quiet"]) == 2
    assert "seed" in capsys.readouterr().err


def test_resume_after_kill_runs_only_the_missing_cases(tmp_path):
    out = tmp_path / "s"
    cmd = [sys.executable, "-m", "voltzone.orchestrator.cli", "study", "--models", "relax-round", "--cases", "4",
           "--steps", "2", "--jobs", "1", "--out", str(out), "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        folder = out / "cases" / "relax-round"
        deadline = time.monotonic() + 300
        while not list(folder.glob("case-*.json")) and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    before = {f.name: f.stat().st_mtime_ns for f in folder.glob("case-*.json")}
    assert 1 <= len(before) < 4
    assert not list(folder.glob(".*.tmp"))  # nothing half-written survives as a case
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert f"ran {4 - len(before)} cases" in done.stdout
    after = {f.name: f.stat().st_mtime_ns for f in folder.glob("case-*.json")}
    assert sorted(after) == [f"case-{i:04d}.json" for i in range(4)]
    assert all(after[n] == t for n, t in before.items())  # finished cases were not run again
