"""Key numbers of a Monte Carlo study in the form of the study's Tables 7.1-7.3, and the report.

All counters work on the case files' step records (plant-verified voltages, bank steps, SVC
outputs, statuses), so they can be checked by hand on a small result.  A step whose plant flow
failed counts as a violation at every bus (the grid has collapsed) and as a high-cost step.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from voltzone.control.options import Weights
from voltzone.grid.network import Network
from voltzone.orchestrator import tables as T
from voltzone.orchestrator.simulate import PLANT_FAILED, VIOLATION_THRESHOLDS_KV
from voltzone.orchestrator.tables import format_table
from voltzone.outputs import atomic_file

COST_LEVELS = ("no", "low", "medium", "high")
STATUSES = ("optimal", "interrupted", "infeasible", "error", "not-optimised", PLANT_FAILED)


def cost_level(cost: float | None, weights: Weights) -> str:
    """The study's levels: no < w_switch <= low < w_svc <= medium < 10 w_svc <= high."""
    if cost is None or not np.isfinite(cost):
        return "high"
    if cost < weights.w_switch:
        return "no"
    if cost < weights.w_svc:
        return "low"
    if cost < 10 * weights.w_svc:
        return "medium"
    return "high"


PER_SIMULATION = ("switchings", "svc_use_mvar", "svc_generation_mvar", "svc_consumption_mvar", "losses_mw",
                  "seconds", "mean_voltage_kv", "capacitors", "reactors", "grid_objective")


@dataclass
class _CaseSums:
    """One simulation's sums over its steps."""

    switchings: float = 0.0
    svc_generation_mvar: float = 0.0
    svc_consumption_mvar: float = 0.0
    losses_mw: float = 0.0
    seconds: float = 0.0
    grid_objective: float = 0.0
    capacitors: int = 0
    reactors: int = 0
    v_sum: float = 0.0
    v_count: int = 0
    collapsed: bool = False

    def series(self) -> dict[str, float]:
        nan = float("nan")  # a plant sum without a collapsed step would look cheapest: not given
        gone = self.collapsed
        return {"switchings": self.switchings, "svc_use_mvar": nan if gone else self.svc_generation_mvar
                + self.svc_consumption_mvar, "svc_generation_mvar": self.svc_generation_mvar,
                "svc_consumption_mvar": self.svc_consumption_mvar, "losses_mw": nan if gone else self.losses_mw,
                "seconds": self.seconds, "capacitors": self.capacitors, "reactors": self.reactors,
                "grid_objective": nan if gone else self.grid_objective,
                "mean_voltage_kv": self.v_sum / self.v_count if self.v_count else nan}


@dataclass
class _Tally:
    """The counts of every step of a model's simulations."""

    net: Network
    weights: Weights
    viol: dict = field(default_factory=lambda: dict.fromkeys(VIOLATION_THRESHOLDS_KV, 0))
    statuses: dict = field(default_factory=lambda: dict.fromkeys(STATUSES, 0))
    stops: dict = field(default_factory=dict)
    costs: dict = field(default_factory=lambda: dict.fromkeys(COST_LEVELS, 0))
    max_cap: int = 0
    max_reac: int = 0
    both: int = 0
    optimizations: int = 0
    plant_failures: int = 0
    voltages: list = field(default_factory=list)
    largest_cap_bus: dict = field(default_factory=dict)
    largest_reac_bus: dict = field(default_factory=dict)

    def add(self, r: dict, case: _CaseSums) -> None:
        """One step's record into the counts and into its simulation's sums."""
        self.optimizations += 1
        self.statuses[r["status"]] = self.statuses.get(r["status"], 0) + 1
        if r.get("stop_reason"):
            self.stops[r["stop_reason"]] = self.stops.get(r["stop_reason"], 0) + 1
        steps = {int(b): int(n) for b, n in r["bank_steps"].items()}
        pos = [n for n in steps.values() if n > 0]
        neg = [-n for n in steps.values() if n < 0]
        self.max_cap, self.max_reac = max(self.max_cap, max(pos, default=0)), max(self.max_reac, max(neg, default=0))
        for b, n in steps.items():
            self.largest_cap_bus[b] = max(self.largest_cap_bus.get(b, 0), max(n, 0))
            self.largest_reac_bus[b] = max(self.largest_reac_bus.get(b, 0), max(-n, 0))
        self.both += bool(pos) and bool(neg)
        case.capacitors += sum(pos)
        case.reactors += sum(neg)
        case.switchings += r["switches"]
        case.seconds += r["seconds"] + r["overhead_seconds"]
        if not r["plant_ok"]:
            self.plant_failures += 1
            case.collapsed = True
            for t in self.viol:
                self.viol[t] += self.net.n_bus
            self.costs["high"] += 1
            return
        v = np.array([r["plant_v_kv"][str(b.id)] for b in self.net.buses])
        d = self.net.band_excess_kv(v)
        for t in self.viol:
            self.viol[t] += int(np.sum(d > t))
        self.voltages.extend(v.tolist())
        case.v_sum += float(v.sum())
        case.v_count += len(v)
        q = np.array(list(r["svc_mvar"].values()), dtype=float)
        case.svc_generation_mvar += float(q[q > 0].sum())
        case.svc_consumption_mvar += float(-q[q < 0].sum())
        case.losses_mw += r["losses_mw"] or 0.0
        case.grid_objective += r["grid_objective"] or 0.0
        self.costs[cost_level(r["study_objective"], self.weights)] += 1


def model_kpis(net: Network, weights: Weights, cases: Sequence[dict]) -> dict:
    """Every number of the key-number table, the distributions and the per-simulation series."""
    ok_cases = [c for c in cases if "records" in c]
    tally = _Tally(net, weights)
    per_sim: dict[str, list[float]] = {k: [] for k in PER_SIMULATION}
    for c in ok_cases:
        sums = _CaseSums()
        for r in c["records"]:
            tally.add(r, sums)
        for k, v in sums.series().items():
            per_sim[k].append(v)
    t = tally
    levels = t.optimizations * net.n_bus
    out = {
        "cases": len(cases),
        "cases_failed": len(cases) - len(ok_cases),
        "errors": [c["error"] for c in cases if "error" in c],
        "total_optimizations": t.optimizations,
        "voltage_levels_controlled": levels,
        "plant_failures": t.plant_failures,
        "highest_capacitors_one_bus": t.max_cap,
        "highest_reactors_one_bus": t.max_reac,
        "both_coupled": t.both,
        "both_coupled_rate": t.both / t.optimizations if t.optimizations else 0.0,
        "statuses": {k: v for k, v in t.statuses.items() if v or k in STATUSES[:3]},
        "stop_reasons": t.stops,
        "cost_levels": t.costs,
        "per_simulation": per_sim,
        "largest_capacitors_per_bus": {str(b): n for b, n in sorted(t.largest_cap_bus.items())},
        "largest_reactors_per_bus": {str(b): n for b, n in sorted(t.largest_reac_bus.items())},
        "voltage_histogram": _histogram(t.voltages, (net.vmin_pu * net.base_kv).min(),
                                        (net.vmax_pu * net.base_kv).max()),
    }
    for th in VIOLATION_THRESHOLDS_KV:
        out[f"violations_above_{th}_kv"] = t.viol[th]
        out[f"violation_rate_above_{th}_kv"] = t.viol[th] / levels if levels else 0.0
    for k, series in per_sim.items():
        out[f"mean_{k}"] = float(np.mean(series)) if series and not np.isnan(series).any() else None
    return out


def _histogram(values: list[float], lo: float, hi: float) -> dict:
    if not values:
        return {"edges": [], "counts": []}
    span = hi - lo
    edges = np.linspace(min(min(values), lo - 0.25 * span), max(max(values), hi + 0.25 * span), 61)
    counts, edges = np.histogram(values, bins=edges)
    return {"edges": edges.tolist(), "counts": counts.tolist()}


KEY_ROWS = (
    ("Voltage violations > 0.1 kV", "violations_above_0.1_kv", "rate"),
    ("Voltage violations > 0.05 kV", "violations_above_0.05_kv", "rate"),
    ("Voltage violations > 0.01 kV", "violations_above_0.01_kv", "rate"),
    ("Highest number of capacitors in one bus", "highest_capacitors_one_bus", "d"),
    ("Highest number of reactors in one bus", "highest_reactors_one_bus", "d"),
    ("Total optimizations", "total_optimizations", "d"),
    ("Total number of voltage levels controlled", "voltage_levels_controlled", "d"),
    ("Optimizations with reactors and capacitors coupled at once", "both_coupled", "both"),
    ("Plant power flow failures (collapsed steps)", "plant_failures", "d"),
)

COMPARE_ROWS = (
    (T.VIOLATIONS.format(t=0.1), "violations_above_0.1_kv", "d", "low"),
    (T.VIOLATIONS.format(t=0.01), "violations_above_0.01_kv", "d", "low"),
    (T.PLANT_FAILURES, "plant_failures", "d", "low"),
    (f"{T.SWITCHINGS} per simulation", "mean_switchings", ".1f", "low"),
    (f"{T.SVC_USE} per simulation", "mean_svc_use_mvar", ".0f", "low"),
    ("SVC generation (sum over steps, MVAr) per simulation", "mean_svc_generation_mvar", ".0f", "low"),
    ("SVC consumption (sum over steps, MVAr) per simulation", "mean_svc_consumption_mvar", ".0f", "low"),
    (f"{T.LOSSES} per simulation", "mean_losses_mw", ".1f", "low"),
    (f"{T.GRID_OBJECTIVE} per simulation", "mean_grid_objective", ".3f", "low"),
    ("seconds per simulation", "mean_seconds", ".1f", "low"),
    ("reactors+capacitors coupled at once", "both_coupled", "d", "low"),
    ("failed cases", "cases_failed", "d", "low"),
)


def key_table(k: dict) -> str:
    rows = []
    for label, key, kind in KEY_ROWS:
        v = k[key]
        if kind == "rate":
            text = f"{v} / {k['voltage_levels_controlled']} = {100 * v / max(k['voltage_levels_controlled'], 1):.3g} %"
        elif kind == "both":
            text = f"{v} / {k['total_optimizations']} = {100 * k['both_coupled_rate']:.3g} %"
        else:
            text = str(v)
        rows.append(f"| {label} | {text} |")
    return "| Key number | Value |\n| --- | --- |\n" + "\n".join(rows)


def winners(kpis: dict[str, dict], ranked: set[str] | None = None,
            without_svc: set[str] = frozenset()) -> list[tuple[str, str, str]]:
    """(KPI, best model(s), value) for every comparison row; ties list every model.

    Only the ``ranked`` models (those on the same scenarios) compete; models ``without_svc``
    do not compete on SVC use.
    """
    out = []
    for label, key, fmt, _ in COMPARE_ROWS:
        vals = {m: k.get(key) for m, k in kpis.items() if k.get(key) is not None
                and (ranked is None or m in ranked) and not (m in without_svc and "svc" in key)}
        if not vals:
            continue
        best = min(vals.values())
        names = [m for m, v in vals.items() if v <= best + 1e-9 * max(1.0, abs(best))]
        out.append((label, ", ".join(names), format(best, fmt) if fmt != "d" else str(int(best))))
    return out


def compare_table(kpis: dict[str, dict]) -> tuple[list[str], list[list[object]]]:
    models = list(kpis)
    rows = []
    for label, key, fmt, _ in COMPARE_ROWS:
        row: list[object] = [label]
        for m in models:
            v = kpis[m].get(key)
            row.append("-" if v is None else str(int(v)) if fmt == "d" else format(v, fmt))
        rows.append(row)
    return ["KPI", *models], rows


def _md_table(headers: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    out = ["| " + " | ".join(headers) + " |", "|" + " --- |" * len(headers)]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def write_report(out: str | Path, net: Network, weights: Weights, results: dict[str, list[dict]],
                 meta: dict, ranked: set[str] | None = None, without_svc: set[str] = frozenset()) -> dict:
    """Write ``report.md``, ``kpis.json`` and the figures into ``out``; returns the KPIs."""
    from voltzone.orchestrator.study_figures import study_figures

    out = Path(out)
    kpis = {m: model_kpis(net, weights, cases) for m, cases in results.items()}
    figs = study_figures(out, net, kpis)
    win = winners(kpis, ranked, without_svc)
    headers, rows = compare_table(kpis)
    lines = [
        f"# Monte Carlo study: {meta.get('case')}",
        "",
        f"{meta.get('cases')} cases x {meta.get('steps')} steps, seed {meta.get('seed')}, "
        f"{meta.get('zones')} zones for the decentralized models. Scenarios: the case's Monte Carlo rules "
        "(initial injections uniform between each bus's extremes over the profiles, steps bounded by the "
        "largest one-step change, sum of the non-free injections <= 0); `variant` draws from bounds "
        "lower / 2 and upper / 1.5 with the `decentralized_variant` device set. Every decision is "
        "verified by the plant power flow; the numbers below are the plant's.",
        "",
        "## Comparison",
        "",
        _md_table(headers, rows),
        "",
        "## Who wins",
        "",
        "Among the models on the same scenarios"
        + (f" ({', '.join(m for m in kpis if m not in ranked)} run on another family and are not ranked)"
           if ranked is not None and set(kpis) - ranked else "") + "; lower is better on every row.",
        "",
        *[f"- **{label}**: {names} ({value})" for label, names, value in win],
        "",
    ]
    for m, k in kpis.items():
        lines += [f"## {m}", "", key_table(k), "", "Status of the optimizations: "
                  + ", ".join(f"{s} {n}" for s, n in k["statuses"].items()) + "."
                  + ("  The zone agents stopped: " + ", ".join(f"{s} {n}" for s, n in k["stop_reasons"].items())
                     + "." if k["stop_reasons"] else ""), "",
                  "Cost levels (study objective at the plant; no < w_switch <= low < w_svc <= medium < "
                  "10 w_svc <= high): " + ", ".join(f"{s} {n}" for s, n in k["cost_levels"].items()) + ".", ""]
        if k["errors"]:
            lines += [f"Failed cases: {len(k['errors'])}; first error: `{k['errors'][0]}`", ""]
    lines += ["## Figures", "", *[f"![{name}]({name})" for name in figs], ""]
    with atomic_file(out / "kpis.json") as fh:
        json.dump({"meta": meta, "models": kpis, "winners": win}, fh, indent=1)
    with atomic_file(out / "report.md") as fh:
        fh.write("\n".join(lines))
    return kpis


def terminal_table(kpis: dict[str, dict]) -> str:
    headers, rows = compare_table(kpis)
    return format_table(headers, rows)


__all__ = ["model_kpis", "cost_level", "write_report", "winners", "terminal_table"]
