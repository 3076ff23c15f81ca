"""``voltzone faults``: the same supervised run without and with each injected fault, side by side.

Each SPEC gets its own run (fresh agents, its own decision log) and one row: steps completed,
steps degraded, fallbacks used, plant violations above 0.1 kV against the fault-free run (for a
line-out against the centralized controller facing the same outage from the same state), the new
ones among them, the summed objectives, the longest step and the rejected messages.
``n-1[@STEP]`` stands for one ``line-out`` run per in-service branch whose outage leaves the grid
connected (:func:`contingencies`).
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from collections import Counter
from dataclasses import replace
from pathlib import Path

import networkx as nx
import numpy as np

from voltzone.errors import InputError
from voltzone.grid.network import Network
from voltzone.orchestrator.decision_log import DecisionLog
from voltzone.orchestrator.runs import Prepared
from voltzone.orchestrator.supervisor import (
    Fault,
    SuperviseConfig,
    centralized_with_outages,
    parse_faults,
    prepare_supervised,
    supervised_run,
)
from voltzone.outputs import atomic_dir

THRESHOLD_KV = 0.1
N_MINUS_1 = re.compile(r"n-1(?:@(\d+))?")


def contingencies(specs: list[str], net: Network, steps: int) -> tuple[list[str], list[int]]:
    """``specs`` with each ``n-1[@STEP]`` replaced by ``line-out:LINE@STEP`` for every in-service branch
    (STEP 1-based, by default 2, or 1 on a one-step run), except those whose outage islands part of
    the grid; returns the specs and the branches left out so."""
    out: list[str] = []
    islanding: list[int] | None = None
    for spec in specs:
        m = N_MINUS_1.fullmatch(spec.strip())
        if m is None:
            out.append(spec)
            continue
        step = int(m[1]) if m[1] else min(2, steps)
        if not 1 <= step <= steps:
            raise InputError("--inject", "SPEC", spec.strip(), f"step must be between 1 and {steps}")
        if islanding is None:
            islanding = _islanding_branches(net)
        out += [f"line-out:{br.id}@{step}" for br in net.in_service_branches if br.id not in islanding]
    return out, islanding or []


def _islanding_branches(net: Network) -> list[int]:
    """The in-service branches whose outage splits the grid: bridges of the graph with no parallel twin."""
    pairs = [tuple(sorted((br.from_bus, br.to_bus))) for br in net.in_service_branches]
    twins = Counter(pairs)
    bridges = {tuple(sorted(e)) for e in nx.bridges(net.graph)}
    return [br.id for br, e in zip(net.in_service_branches, pairs, strict=True) if e in bridges and twins[e] == 1]


def violating(net: Network, records: list[dict], threshold_kv: float = THRESHOLD_KV) -> set[tuple[int, int]]:
    """(step, bus id) where the plant is outside the band by more than ``threshold_kv`` (collapse: every bus)."""
    out = set()
    for r in records:
        if not r["plant_ok"]:
            out |= {(r["step"], b.id) for b in net.buses}
            continue
        v = np.array([r["plant_v_kv"][str(b.id)] for b in net.buses])
        bad = net.band_excess_kv(v) > threshold_kv
        out |= {(r["step"], net.buses[i].id) for i in np.flatnonzero(bad)}
    return out


def _slug(spec: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "-", spec).strip("-") or "none"


def _kill_orchestrator_run(cfg: SuperviseConfig, spec: str, step: int) -> list[dict]:
    """Run the orchestrator as a child process, SIGKILL it once ``step`` steps are logged, start it again."""
    pids = Path(cfg.log).with_suffix(".pids")
    argv = [sys.executable, "-m", "voltzone.orchestrator.cli", "supervise", "--case", cfg.case, "--zones", cfg.zones,
            "--method", cfg.method, "--log", cfg.log, "--pids-file", str(pids), "--deadline", str(cfg.deadline_s),
            "--heartbeat", str(cfg.heartbeat_s), "--heartbeat-timeout", str(cfg.heartbeat_timeout_s),
            "--max-rounds", str(cfg.max_rounds), "--quiet", "--last-resort" if cfg.last_resort else "--no-last-resort"]
    if cfg.profile:
        argv += ["--profile", cfg.profile]
    if cfg.steps:
        argv += ["--steps", str(cfg.steps)]
    dep = cfg.deployment
    for opt, val in (("--devices", cfg.devices), ("--weights", cfg.weights), ("--pki", dep.pki),
                     ("--launch-prefix", dep.launch_prefix), ("--run", dep.run)):
        if val:
            argv += [opt, val]
    for opt, ends in (("--listen", dep.listen), ("--connect", dep.connect)):
        argv += [x for e in ends for x in (opt, e)]
    log = Path(cfg.log)
    child = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 600
        while child.poll() is None and time.monotonic() < deadline:
            if log.exists() and log.read_bytes().count(b"\n") >= step + 1:  # the header line, then one line a step
                break
            time.sleep(0.05)
        if child.poll() is None:
            os.kill(child.pid, signal.SIGKILL)
        child.wait(30)
        _end_orphans(pids)
        again = subprocess.run(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, timeout=1800)
        if again.returncode != 0:
            raise RuntimeError(f"restarted orchestrator exited with {again.returncode}")
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        _end_orphans(pids)
    return [e["record"] for e in DecisionLog(cfg.log).entries]


def _end_orphans(pids: Path, grace_s: float = 10.0) -> None:
    """Agents of a killed orchestrator leave on their own when their parent is gone; end stragglers by id."""
    if not pids.exists():
        return
    ids = [int(x) for x in pids.read_text().split()]
    deadline = time.monotonic() + grace_s
    for pid in ids:
        while time.monotonic() < deadline and _running(pid):
            time.sleep(0.05)
        if _running(pid):
            os.kill(pid, signal.SIGCONT)
            os.kill(pid, signal.SIGKILL)
    pids.unlink(missing_ok=True)


def _running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie child of ours does not count; /proc tells (Linux)
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return True


def objective_sum(records: list[dict]) -> float | None:
    """The plant's objective summed over the run; None where a step's plant flow failed."""
    values = [r.get("grid_objective") for r in records]
    return None if any(v is None for v in values) else float(sum(values))


def row(spec: str, net: Network, records: list[dict], reference: list[dict], deadline_s: float,
        reference_name: str, n_zones: int) -> dict:
    """One line of the fault table against the ``reference`` run's records; ``every_zone_decided``: each
    step has each zone's decision, from its agent or from the rule controller's takeover."""
    viol, ref_viol = violating(net, records), violating(net, reference)
    walls = [r["extra"].get("wall_seconds", r["seconds"]) for r in records]
    return {
        "fault": spec,
        "steps_completed": len(records),
        "steps_degraded": sum(bool(r["extra"].get("degraded")) for r in records),
        "fallbacks_used": sum(len(r["extra"].get("fallback_zones", [])) for r in records),
        "last_resort_steps": sum(r.get("stop_reason") == "last-resort" for r in records),
        "violations_0.1kv": len(viol),
        "reference_violations_0.1kv": len(ref_viol),
        "reference": reference_name,
        "new_violations_0.1kv": len(viol - ref_viol),
        "objective": objective_sum(records),
        "reference_objective": objective_sum(reference),
        "max_step_s": max(walls, default=0.0),
        "deadline_s": deadline_s,
        "rejected": max((r["extra"].get("rejected", 0) for r in records), default=0),
        "every_zone_decided": all(len(r["extra"].get("decided_by", {})) == n_zones for r in records),
    }


def campaign(cfg: SuperviseConfig, specs: list[str], out: str | Path, progress: bool = True) -> dict:
    """The fault-free run, then one run per SPEC; writes the folder ``out`` (``faults.json`` and one decision
    log per run, paths relative to it) atomically; returns the table."""
    prep = prepare_supervised(cfg)
    net = prep.case.network
    from voltzone.zones.model import zoning_for

    zoning = zoning_for(prep.case, prep.devices, cfg.zones)
    zone_ids = [z.id for z in zoning.zones]
    n = len(prep.injections)
    specs, islanding = contingencies(specs, net, n)
    if islanding and progress:
        print(f"n-1: {len(islanding)} branches left out, their outage islands part of the grid: "
              f"{' '.join(map(str, islanding))}", file=sys.stderr)
    parsed = [(s, parse_faults(s, net, zone_ids, n)) for s in specs]  # all specs checked before anything runs

    def say(text: str) -> None:
        if progress:
            print(text, file=sys.stderr, flush=True)

    with atomic_dir(out, "faults") as tmp:
        def log_of(name: str) -> str:
            (tmp / name).mkdir()
            return str(tmp / name / "decisions.jsonl")

        say("fault-free run ...")
        base_cfg = replace(cfg, log=log_of("none"), progress=False)
        baseline = supervised_run(base_cfg, [])
        rows = [row("none", net, baseline, baseline, cfg.deadline_s, "itself", len(zone_ids))]
        rows[0]["log"] = "none/decisions.jsonl"
        for k, (spec, faults) in enumerate(parsed, start=1):
            say(f"[{k}/{len(parsed)}] {spec} ...")
            name = f"{k:02d}-{_slug(spec)}"
            rows.append(run_fault(replace(cfg, log=log_of(name), progress=False), prep, spec, faults, baseline,
                                  len(zone_ids)))
            rows[-1]["log"] = f"{name}/decisions.jsonl"
        result = {"case": prep.case.name, "profile": cfg.profile, "zones": cfg.zones, "steps": n,
                  "method": cfg.method, "deadline_s": cfg.deadline_s, "rows": rows}
        (tmp / "faults.json").write_text(json.dumps(result, indent=1))
    return result


def run_fault(cfg: SuperviseConfig, prep: Prepared, spec: str, faults: list[Fault], baseline: list[dict],
              n_zones: int) -> dict:
    """One supervised run with ``faults`` (logged to ``cfg.log``) and its row against ``baseline``, the
    fault-free run's records.  A line-out is measured against centralized control facing the same
    outage from the state the run was in when the line tripped, closed loop from there; its
    ``same_state_gap_pct`` is the largest gap of a step from the outage on to centralized's decision
    from the same state (% of centralized's objective)."""
    net = prep.case.network
    orch = [f for f in faults if f.kind == "kill-orchestrator"]
    records = _kill_orchestrator_run(cfg, spec, orch[0].step) if orch else supervised_run(cfg, faults)
    outages = {f.line: f.step for f in faults if f.kind == "line-out"}
    if not outages:
        return row(spec, net, records, baseline, cfg.deadline_s, "fault-free run", n_zones)
    entries = DecisionLog(cfg.log).entries
    reference = centralized_with_outages(prep, outages, entries)
    out = row(spec, net, records, reference, cfg.deadline_s, "centralized facing the same outage", n_zones)
    same = centralized_with_outages(prep, outages, entries, same_state=True)
    first = min(outages.values())
    out["same_state_gap_pct"] = same_state_gap_pct(records[first:], same[first:])
    return out


def same_state_gap_pct(records: list[dict], same_state: list[dict]) -> float | None:
    """The largest gap (% of the yardstick's objective) of a step to the yardstick's decision from the
    same state; None where a plant flow failed."""
    pairs = [(r.get("grid_objective"), c.get("grid_objective")) for r, c in zip(records, same_state, strict=True)]
    if not pairs or any(a is None or b is None for a, b in pairs):
        return None
    return float(max(100.0 * (a / b - 1.0) for a, b in pairs))


COLUMNS = (("fault", "fault"), ("steps", "steps_completed"), ("degraded", "steps_degraded"),
           ("fallbacks", "fallbacks_used"), ("last resort", "last_resort_steps"), ("viol>0.1kV", "violations_0.1kv"),
           ("reference", "reference_violations_0.1kv"), ("new", "new_violations_0.1kv"),
           ("objective", "objective"), ("ref objective", "reference_objective"),
           ("same-state gap %", "same_state_gap_pct"),
           ("max step s", "max_step_s"), ("rejected", "rejected"))


def table_rows(result: dict) -> tuple[list[str], list[list[object]]]:
    return [c for c, _ in COLUMNS], [["-" if r.get(k) is None else r[k] for _, k in COLUMNS] for r in result["rows"]]


__all__ = ["campaign", "contingencies", "run_fault", "violating", "objective_sum", "same_state_gap_pct", "table_rows"]
