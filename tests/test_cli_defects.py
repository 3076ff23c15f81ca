"""The defects a new user met (issue 19, items 4-11): each test failed before its fix."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pytest

from voltzone.errors import InputError, PowerFlowError
from voltzone.grid.cases import load_case
from voltzone.orchestrator import figures
from voltzone.orchestrator.cli import main
from voltzone.orchestrator.runs import Prepared, RunConfig, execute, prepare
from voltzone.zones.model import operating_point, zoning_for


def _err(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


# item 4: zones on a case without a 'light' profile
def test_zones_takes_the_cases_own_profile(capsys):
    assert main(["zones", "--case", "case118", "--k", "3"]) == 0
    head = capsys.readouterr().out.splitlines()[0]
    assert "profile day, step 1" in head
    assert main(["zones", "--case", "case118", "--profile", "light"]) == 2
    assert "profile='light'" in _err(capsys)


# item 5: the zoning's operating point converges on case300 with free-Q generators
def test_case300_free_q_zoning_starts_from_a_converged_point():
    prep = prepare(RunConfig(case="case300", free_q=True, steps=1, stability_limit=None))
    a = zoning_for(prep.case, prep.devices, "8")
    b = zoning_for(prep.case, prep.devices, "8")
    assert a.operating_point == "profile day, step 1"
    assert [z.buses for z in a.zones] == [z.buses for z in b.zones]  # every process derives the same
    assert sum(len(z.buses) for z in a.zones) == 300


def test_zoning_falls_back_to_b_double_prime_when_no_flow_converges(monkeypatch):
    case = load_case("south_norway16")
    from voltzone.control.placement import case_device_set

    def diverge(*args, **kwargs):
        raise PowerFlowError("diverged")

    monkeypatch.setattr("voltzone.zones.model.plant_flow", diverge)
    coupling, point = operating_point(case, case_device_set(case))
    assert point.startswith("B''")
    zoning = zoning_for(case, case_device_set(case), "3")
    assert len(zoning.zones) == 3 and zoning.operating_point.startswith("B''")


# item 6: an orchestrator that waits for agents started elsewhere; agents that say what they cannot reach
@pytest.mark.timeout(300)
def test_supervise_waits_for_agents_started_by_hand(tmp_path):
    from voltzone.bus.transport import free_loopback_port

    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    base = [sys.executable, "-m", "voltzone.orchestrator.entry"]
    orch = subprocess.Popen([*base, "supervise", "--run", "byhand", "--listen", endpoint, "--agents", "external",
                             "--steps", "2", "--log", "log.jsonl", "--quiet"], cwd=tmp_path, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    agents = None
    try:
        time.sleep(1.0)
        agents = subprocess.Popen([*base, "agents", "--run", "byhand", "--zones", "3", "--endpoint", endpoint],
                                  cwd=tmp_path, text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        out, err = orch.communicate(timeout=240)
        assert orch.returncode == 0, err
        assert "voltzone agents --run byhand --zones 3" in err  # it says what to start
        assert agents.wait(60) == 0  # the orchestrator's stop ends them
    finally:
        for p in (orch, agents):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    assert (tmp_path / "log.jsonl").read_text().count("\n") == 3  # header and two steps


@pytest.mark.timeout(120)
def test_an_orchestrator_names_the_zones_that_never_came(tmp_path, capsys):
    argv = ["supervise", "--run", "nobody", "--agents", "external", "--wait", "2", "--steps", "1",
            "--log", str(tmp_path / "l.jsonl"), "--quiet"]
    assert main(argv) == 2
    said, line = capsys.readouterr().err.strip().splitlines()
    assert said.startswith("waiting up to 2 s for the agents of run nobody")  # what to start
    assert line.startswith("voltzone: error: ") and "zone0" in line and "zone2" in line and "within 2 s" in line
    assert main(["supervise", "--listen", "127.0.0.1:7447", "--log", str(tmp_path / "l.jsonl")]) == 2
    assert "--listen" in _err(capsys)


@pytest.mark.timeout(120)
def test_an_agent_says_which_endpoint_it_cannot_reach(tmp_path):
    from voltzone.bus.transport import free_loopback_port

    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    agent = subprocess.Popen([sys.executable, "-m", "voltzone.orchestrator.entry", "agent", "--zone", "0", "--run",
                              "alone", "--connect", endpoint, "--connect-timeout", "1"], cwd=tmp_path, text=True,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        line = agent.stderr.readline()
    finally:
        agent.kill()
        agent.wait()
    assert f"cannot reach {endpoint}" in line and "still trying" in line


# item 8: errors name the option typed; compare takes a zone file; zones.json records its case
def test_zone_errors_name_the_option_typed(capsys):
    assert main(["compare", "--zones", "1", "--steps", "1"]) == 2
    line = _err(capsys)
    assert line.startswith("voltzone: error: --zones: zones=1") and "--max-share" not in line
    assert main(["compare", "--zones", "99", "--steps", "1"]) == 2
    assert _err(capsys).startswith("voltzone: error: --zones: zones=99")


def test_compare_takes_a_zone_file_and_the_file_knows_its_case(tmp_path, capsys):
    assert main(["zones", "--k", "3", "--out", str(tmp_path / "z")]) == 0
    doc = json.loads((tmp_path / "z" / "zones.json").read_text())
    assert doc["case"] == "south_norway16" and doc["operating_point"] == "profile light, step 1"
    capsys.readouterr()
    assert main(["compare", "--zones", str(tmp_path / "z" / "zones.json"), "--steps", "1",
                 "--methods", "independent", "--quiet"]) == 0
    assert main(["compare", "--case", "case14", "--zones", str(tmp_path / "z" / "zones.json"), "--steps", "1",
                 "--quiet"]) == 2
    assert "zones.json" in _err(capsys)


# item 9: output that misleads
def _collapsing() -> tuple[RunConfig, Prepared]:
    """The rule controller without SVCs on the heavy day, its loads (and generation) half as large
    again from step 3: the grid has no operating point there (the plant flow fails from every start)."""
    cfg = RunConfig(profile="heavy", controller="rule", no_svc=True, progress=False, steps=4)
    prep = prepare(cfg)
    loads = [(p, q) if k < 2 else (1.5 * p, 1.5 * q) for k, (p, q) in enumerate(prep.injections)]
    return cfg, replace(prep, injections=loads)


def test_a_collapsing_run_has_no_sums_and_its_failed_steps_say_so():
    records, summary = execute(*_collapsing())
    failed = [r for r in records if not r.plant_ok]
    assert failed and all(r.status == "plant-failed" and r.extra["controller_status"] for r in failed)
    for key in ("losses_mw", "svc_mvar_abs", "grid_objective", "study_objective"):
        assert summary[key] is None
    # the rule controller never switches into steps whose plant flow has no solution, and says so
    assert any(r.extra.get("rule_note") for r in records)


def test_exchange_records_carry_the_summed_zone_objective():
    from voltzone.orchestrator.compare import compare

    cfg = RunConfig(steps=2, progress=False)
    out = compare(cfg, prepare(cfg), ["exchange"], 3)
    records = out.results["exchange"].records
    assert all(r.objective is not None and np.isfinite(r.objective) for r in records)
    assert out.results["exchange"].summary["objective"] == pytest.approx(sum(r.objective for r in records))


def test_one_name_per_kpi_in_every_table():
    from voltzone.orchestrator import compare, report, tables
    from voltzone.orchestrator.cli import SUMMARY_ROWS

    for label in (tables.LOSSES, tables.SVC_USE):
        assert label in [r[0] for r in SUMMARY_ROWS] and label in [r[0] for r in compare.ROWS]
        assert f"{label} per simulation" in [r[0] for r in report.COMPARE_ROWS]


def test_compare_writes_what_its_help_promises(tmp_path, capsys):
    out = tmp_path / "cmp"
    assert main(["compare", "--steps", "1", "--methods", "rule,none", "--quiet", "--out", str(out)]) == 0
    for m in ("rule", "none"):
        assert (out / m / "steps.csv").exists() and (out / m / "summary.json").exists()
    assert json.loads((out / "rule" / "summary.json").read_text())["controller"] == "rule"


def test_study_models_all_means_every_model():
    from voltzone.orchestrator.study import MODELS, parse_models

    assert parse_models("all") == tuple(MODELS) and len(MODELS) == 8


# item 10: figures
def _figures(monkeypatch, records, prep):
    saved = {}
    monkeypatch.setattr(figures, "_save", lambda fig, path: saved.__setitem__(path.name, fig))
    figures.run_figures(Path("."), prep, records, "t")
    return saved


def test_figures_say_what_is_empty_mark_failures_and_keep_legends_clear(monkeypatch):
    cfg, prep = _collapsing()
    records, _ = execute(cfg, prep)
    figs = _figures(monkeypatch, records, prep)
    reactors = figs["reactors.png"].axes[0]
    assert any("no reactors" in t.get_text() for t in reactors.texts)
    volts = figs["voltages.png"].axes[0]
    labels = volts.get_legend().get_texts()
    assert any("band 400-420 kV" in t.get_text() for t in labels)
    assert any("plant flow failed" in t.get_text() for t in labels)
    assert volts.get_legend().get_bbox_to_anchor().x0 >= volts.get_window_extent().x1 - 1  # beside the axes
    colours = [tuple(line.get_color()) if not isinstance(line.get_color(), str) else line.get_color()
               for line in volts.get_lines() if line.get_label().startswith("bus")]
    assert len(colours) == 15 and len(set(colours)) == 15
    assert "1 h" in volts.get_xlabel()
    assert all(float(t).is_integer() for t in figs["switchings.png"].axes[0].get_yticks())
    cost = figs["cost.png"].axes[0].get_lines()[0].get_ydata()
    assert np.isfinite(cost).sum() == sum(r.plant_ok for r in records)  # the rule's cost is drawn
    svc = figs["svc.png"].axes[0]
    assert "|Q|" in svc.get_ylabel()
    for fig in figs.values():
        plt.close(fig)


def test_large_grids_draw_the_spread_and_the_worst_buses(monkeypatch):
    cfg = RunConfig(case="case118", steps=2, controller="none", progress=False)
    prep = prepare(cfg)
    records, _ = execute(cfg, prep)
    volts = _figures(monkeypatch, records, prep)["voltages.png"].axes[0]
    assert len(volts.get_lines()) <= 2 + figures.WORST_BUSES + 1


# item 11: smaller
def test_cases_lists_the_pegase_grids_and_cites_the_study_not_a_path(capsys):
    assert main(["cases"]) == 0
    out = capsys.readouterr().out
    assert "case1354pegase" in out and "case9241pegase" in out
    assert "shared/" not in out and "thesis.txt" not in out
    assert "Optimal Voltage Control of the Southern Norwegian Power Grid" in out and "2011" in out


def test_version_start_defaults_and_solver_choices(capsys):
    with pytest.raises(SystemExit) as ex:
        main(["--version"])
    assert ex.value.code == 0 and capsys.readouterr().out.startswith("voltzone ")
    with pytest.raises(SystemExit) as ex:
        main(["run", "--solver", "ipopt", "--steps", "1"])  # not a MINLP backend
    assert ex.value.code == 2 and "invalid choice: 'ipopt'" in capsys.readouterr().err
    prep = prepare(RunConfig(profile="heavy", start=11, steps=2))
    whole = prepare(RunConfig(profile="heavy"))
    assert all(np.array_equal(a[0], b[0]) for a, b in zip(prep.injections, whole.injections[10:], strict=True))
    with pytest.raises(InputError, match="--start"):
        prepare(RunConfig(profile="heavy", start=13))
    assert main(["pf"]) == 0 and main(["devices"]) == 0  # --case defaults to the built-in case
    capsys.readouterr()
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    text = capsys.readouterr().out
    assert "(default: heavy)" in text and "(default: centralized)" in text and "(default: 10.0)" in text


def test_the_zones_table_shows_every_bus(capsys):
    assert main(["zones", "--case", "case118", "--k", "2"]) == 0
    out = capsys.readouterr().out
    assert ".." not in out
    from voltzone.orchestrator.tables import bus_ranges

    assert bus_ranges([5, 1, 2, 3, 8, 9, 12]) == "1-3 5 8-9 12"


def test_too_few_rounds_is_one_line_before_any_agent_starts(capsys):
    assert main(["compare", "--steps", "1", "--methods", "exchange", "--transport", "zenoh", "--max-rounds", "3",
                 "--quiet"]) == 2
    assert _err(capsys).startswith("voltzone: error: --max-rounds: max_rounds=3: needs at least 5")
