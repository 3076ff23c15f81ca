"""Fail-safe decentralized control: faults of every kind over Zenoh on loopback, the decision log,
the message guard, TLS, and bad input."""

from __future__ import annotations

from pathlib import Path

import pytest

from voltzone.agents.settings import DEFAULT_MAX_ROUNDS
from voltzone.bus.codec import BoundaryBody, HeartbeatBody, Message, RecordBody, StopBody, encode
from voltzone.bus.guard import MessageGuard
from voltzone.control.placement import case_device_set
from voltzone.errors import InputError
from voltzone.grid.cases import load_case
from voltzone.orchestrator.cli import main
from voltzone.orchestrator.decision_log import HEADER, DecisionLog
from voltzone.orchestrator.fault_campaign import campaign, run_fault
from voltzone.orchestrator.supervisor import (
    SuperviseConfig,
    centralized_with_outages,
    parse_fault,
    parse_faults,
    prepare_supervised,
    supervised_run,
)
from voltzone.zones.model import zoning_for

SPECS = ["kill:1@2", "hang:2@2", "drop:0.2", "delay:50", "duplicate:0.3", "reorder:0.3", "corrupt:0.2",
         "partition:0@2-3", "solver-timeout:1@3", "line-out:5@3", "line-out:2@3", "kill-orchestrator@3"]
"""the campaign (3 steps of the heavy day, `make study`); the default suite runs each but line 2's outage
on 2 steps of the light day, the fault at step 2 (:data:`FAST`)"""
MESSAGE_FAULTS = ("drop:0.2", "delay:50", "duplicate:0.3", "reorder:0.3", "corrupt:0.2")
"""faults of the messages only: the default suite injects them together, in one run"""
FAST = [s.replace("@3", "@2").replace("0@2-3", "0@1-2") for s in SPECS if s not in MESSAGE_FAULTS]
FAST.insert(2, ",".join(MESSAGE_FAULTS))
FAST = [pytest.param(s, marks=pytest.mark.slow) if s == "line-out:2@2" else s for s in FAST]
"""line 2's outage is the heavy day's step the zones do not agree on (the campaign's); on the light day line 5's
outage covers the same path (the grid rebuilt, centralized with the outage as the reference)"""
DEADLINE_S = 30.0
SETTINGS = {"profile": "heavy", "zones": "3", "deadline_s": DEADLINE_S, "heartbeat_s": 0.25,
            "heartbeat_timeout_s": 2.0, "progress": False}
FAST_SETTINGS = {**SETTINGS, "profile": "light"}
"""the default suite's fault runs: the light day, whose steps agree in a fifth of the heavy day's
rounds (the campaign, `make study`, keeps the heavy day and its last-resort step)"""

LAST_RESORT = {
    # line 1-16 carries bus 1's 1460 MW load: without it the heavy day is near voltage collapse for
    # every model (centralized: 13 bus-steps above 0.1 kV); a meshed line (5: 4-5) is survived cleanly
    "line-out:2@3": "exchange does not agree on the tripped grid (spread 4.4e-3 after 600 rounds): the "
                    "centralized last resort decides that step, and no violation is new (on its own "
                    "exchange had 15 bus-steps above 0.1 kV where centralized has 13)",
}
"""faults whose steps the zones do not agree on, decided by the last resort (on by default)"""


def _check_row(row: dict, log: Path, steps: int) -> None:
    """What every fault must leave: each step on time, decided for every zone, logged once in order."""
    assert row["steps_completed"] == steps
    assert row["max_step_s"] <= 1.2 * DEADLINE_S
    assert row["every_zone_decided"]
    entries = DecisionLog(log).entries
    assert [e["step"] for e in entries] == list(range(steps))
    n_banks = len(case_device_set(load_case("south_norway16")).banks)
    assert all(len(e["bank_steps"]) == n_banks and len(e["record"]["bank_steps"]) == n_banks for e in entries)
    assert row["objective"] == pytest.approx(sum(e["record"]["grid_objective"] for e in entries), rel=1e-12)
    assert row["reference_objective"] > 0.0


@pytest.fixture(scope="module")
def two_step_baseline(tmp_path_factory):
    cfg = SuperviseConfig(**FAST_SETTINGS, steps=2, log=str(tmp_path_factory.mktemp("base") / "d.jsonl"))
    return prepare_supervised(cfg), supervised_run(cfg, [])


@pytest.mark.timeout(300)
@pytest.mark.parametrize("fast", FAST)
def test_each_fault_on_two_steps_is_survived_and_seen(two_step_baseline, fast, tmp_path):
    """Each fault of the campaign on 2 steps of the light day (at step 2), the faults of the messages
    all in one run."""
    prep, baseline = two_step_baseline
    cfg = SuperviseConfig(**FAST_SETTINGS, steps=2, log=str(tmp_path / "d.jsonl"))
    zone_ids = [z.id for z in zoning_for(prep.case, prep.devices, "3").zones]
    faults = parse_faults(fast, prep.case.network, zone_ids, 2)
    row = run_fault(cfg, prep, fast, faults, baseline, len(zone_ids))
    _check_row(row, tmp_path / "d.jsonl", 2)
    kinds = {f.kind for f in faults}
    if kinds & {"kill", "hang"}:
        assert row["fallbacks_used"] >= 1  # the zone was taken over at step 2
    if "partition" in kinds:
        assert row["steps_degraded"] == 2
    if "corrupt" in kinds:
        assert row["rejected"] > 0  # corrupted messages were rejected, not acted on
    if "line-out" in kinds:
        _check_outage_yardstick(prep, faults, row, DecisionLog(tmp_path / "d.jsonl").entries)
    assert row["new_violations_0.1kv"] == 0, row  # the light day has no known shortfall


def _check_outage_yardstick(prep, faults, row: dict, entries: list[dict]) -> None:
    """A line-out's yardstick: the run's own steps before the trip, then centralized control from the
    state the run was in; each step from the trip on within 1 % of centralized from the same state."""
    assert row["reference"] == "centralized facing the same outage"
    outages = {f.line: f.step for f in faults if f.kind == "line-out"}
    first = min(outages.values())
    reference = centralized_with_outages(prep, outages, entries)
    assert reference[:first] == [e["record"] for e in entries[:first]]
    same = centralized_with_outages(prep, outages, entries, same_state=True)
    assert same[first]["bank_steps"] == reference[first]["bank_steps"]  # both start where the run was
    assert row["reference_objective"] == pytest.approx(sum(r["grid_objective"] for r in reference), rel=1e-9)
    assert row["same_state_gap_pct"] is not None and row["same_state_gap_pct"] <= 1.0, row


@pytest.fixture(scope="module")
def fault_table(tmp_path_factory):
    out = tmp_path_factory.mktemp("faults")
    # three steps: every fault of SPECS acts at step 2 or 3 (1-based)
    return out, campaign(SuperviseConfig(**SETTINGS, steps=3), SPECS, out, progress=False)


@pytest.mark.slow
@pytest.mark.timeout(1800)  # the first one runs the whole campaign (several minutes on 2 cores)
@pytest.mark.parametrize("spec", ["none", *SPECS])
def test_every_fault_ends_every_step_on_time_with_a_safe_decision(fault_table, spec):
    out, result = fault_table
    row = next(r for r in result["rows"] if r["fault"] == spec)
    _check_row(row, out / row["log"], 3)
    assert row["new_violations_0.1kv"] == 0, row
    if spec in LAST_RESORT:  # measured: the zones alone do not agree there, so the last resort decides
        assert row["last_resort_steps"] >= 1, f"agreed now? {LAST_RESORT[spec]}: update LAST_RESORT ({row})"


@pytest.mark.slow
def test_faults_are_seen_where_they_should_be(fault_table):
    out, result = fault_table
    rows = {r["fault"]: r for r in result["rows"]}
    assert rows["none"]["fallbacks_used"] == 0
    assert rows["kill:1@2"]["fallbacks_used"] >= 1  # the dead zone was taken over at step 2
    # the survivors agree without it, and all three again once it has restarted with a cold model
    kill = [e["record"]["extra"] for e in DecisionLog(out / rows["kill:1@2"]["log"]).entries]
    assert kill[1]["rounds"] < DEFAULT_MAX_ROUNDS and not kill[1]["unconverged"], kill[1]
    assert kill[2]["rounds"] < DEFAULT_MAX_ROUNDS and not kill[2]["unconverged"], kill[2]
    assert rows["hang:2@2"]["fallbacks_used"] >= 1
    assert rows["partition:0@2-3"]["steps_degraded"] >= 2
    assert rows["corrupt:0.2"]["rejected"] > 0  # corrupted messages were rejected, not acted on
    assert rows["line-out:2@3"]["reference"] == "centralized facing the same outage"


def test_decision_log_cuts_a_torn_line_and_refuses_gaps(tmp_path):
    path = tmp_path / "log.jsonl"
    log = DecisionLog(path)
    log.append({"step": 0, "x": 1})
    log.append({"step": 1, "x": 2})
    with open(path, "a") as fh:
        fh.write('{"step": 2, "x"')  # the process died while writing step 2
    again = DecisionLog(path)
    assert again.next_step == 2 and path.read_text().count("\n") == 3  # the header and two steps
    again.append({"step": 2, "x": 3})
    assert [e["step"] for e in DecisionLog(path).entries] == [0, 1, 2]
    with pytest.raises(ValueError):
        again.append({"step": 2, "x": 4})  # never twice
    path.write_text(HEADER + '\n{"step": 0}\n{"step": 2}\n')
    with pytest.raises(InputError, match="line 3"):
        DecisionLog(path)


def test_decision_log_refuses_a_file_it_did_not_write(tmp_path):
    notes = tmp_path / "notes.txt"
    notes.write_text("my notes, no newline at the end")
    with pytest.raises(InputError, match="not a voltzone decision log"):
        DecisionLog(notes)
    assert notes.read_text() == "my notes, no newline at the end"


def test_guard_drops_and_counts_what_it_must():
    g = MessageGuard("run1", {0, 1, 2})

    def msg(kind="boundary", run="run1", step=3, sender=1, seq=10):
        body = {"boundary": BoundaryBody(vm={}, va={}, steps={}, phase="newton", residual=0.0, stable=0),
                "stop": StopBody(), "record": RecordBody("{}")}.get(kind, HeartbeatBody())
        return encode(Message.of(run, step, 1, sender, seq, body))

    assert g.admit(msg(), 3) is not None
    assert g.admit(msg(seq=10), 3) is None  # replay
    assert g.admit(msg(seq=9), 3) is None  # older than the last one seen
    assert g.admit(msg(run="other", seq=11), 3) is None
    assert g.admit(msg(sender=7, seq=12), 3) is None  # not a zone of this run
    assert g.admit(msg(kind="stop", sender=1, seq=13), 3) is None  # only the orchestrator may stop a run
    assert g.admit(b"\x93garbage", 3) is None
    assert g.admit(msg(step=2, seq=14), 3) is None  # stale step: counted apart
    assert g.admit(msg(kind="heartbeat", step=2, seq=15), 3) is not None  # heartbeats are never stale
    assert g.admit(msg(kind="record", sender=1, seq=16), 3) is None  # only the orchestrator's records
    assert g.admit(msg(kind="record", sender=-1, seq=17), 3, on_key="voltzone/run1/step") is None  # its key
    assert g.admit(msg(kind="record", sender=-1, seq=18), 3, on_key="voltzone/run1/record") is not None
    assert dict(g.rejected) == {"replay": 2, "run": 1, "sender": 3, "schema": 1, "key": 1} and g.stale == 1


@pytest.mark.parametrize("spec, field", [("kill:9@2", "zone"), ("kill:1@0", "step"), ("drop:2", "rate"),
                                         ("explode:1@2", "known"), ("line-out:999@2", "branch"),
                                         ("partition:1@3-2", "ends before"), ("kill-orchestrator@1", "step 2")])
def test_bad_fault_specs_are_named(spec, field):
    net = load_case("south_norway16").network
    with pytest.raises(InputError, match=field) as exc:
        parse_fault(spec, net, [0, 1, 2], 4)
    assert spec in str(exc.value)


def test_n_minus_1_is_every_line_outage_that_islands_nothing():
    """case14: 20 branches, branch 14 (7-8) the only link of bus 8, so 19 outages; south_norway16's
    19 branches form no radial link.  Other specs stay as they are, in order."""
    from voltzone.orchestrator.fault_campaign import contingencies

    net = load_case("case14").network
    specs, left_out = contingencies(["kill:1@2", "n-1@3"], net, 3)
    assert left_out == [14] and specs[0] == "kill:1@2"
    assert specs[1:] == [f"line-out:{b.id}@3" for b in net.branches if b.id != 14]
    sn = load_case("south_norway16").network
    specs, left_out = contingencies(["n-1"], sn, 4)
    assert left_out == [] and specs == [f"line-out:{b.id}@2" for b in sn.branches]  # step 2 by default
    with pytest.raises(InputError, match="n-1@5"):
        contingencies(["n-1@5"], sn, 4)


def test_faults_cli_bad_spec_one_line_nothing_written(tmp_path, capsys):
    out = tmp_path / "f"
    assert main(["faults", "--steps", "2", "--inject", "kill:1@2,hang:7@1", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "hang:7@1" in err[0]
    assert not out.exists()


@pytest.mark.slow
@pytest.mark.timeout(3600)  # every outage of the whole heavy day, each a 12-step supervised run
def test_every_line_out_on_the_whole_heavy_day_adds_no_violation_and_costs_at_most_1pct(tmp_path):
    """`voltzone faults --inject n-1` with its defaults (12 steps, the outage at step 2, the last
    resort held): against centralized control facing the same outage from the state at the trip,
    no row has a new bus-step above 0.1 kV or a failed plant flow, and none ends more than 1 % above
    it over the run."""
    result = campaign(SuperviseConfig(profile="heavy", zones="3", progress=False), ["n-1"], tmp_path / "n1",
                      progress=False)
    rows = [r for r in result["rows"] if r["fault"].startswith("line-out:")]
    assert len(rows) == 19
    for row in rows:
        assert row["steps_completed"] == 12 and row["new_violations_0.1kv"] == 0, row
        assert row["objective"] is not None and row["objective"] <= 1.01 * row["reference_objective"], row
