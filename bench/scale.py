"""Scaling: centralized (the default path), relax-round and decentralized ``exchange`` (agents as
processes over Zenoh) from 14 to 2869 buses, in one run so the ratios compare like with like.

Run: .venv/bin/python bench/scale.py [--cases case14,case30,case57,case118,case300,case1354pegase,
     case2869pegase] [--large] [--k 2,4,8] [--steps 3] [--start 17] [--max-share S] [--max-rounds 60]
     [--methods centralized,relax-round,exchange] [--transport zenoh] [--out out/bench-scale]
``--large`` adds case9241pegase.  ``--transport inprocess`` runs the agents as threads of this
process (one copy of the case for all of them, where one process per zone does not fit the
memory; the peak memory is then that of the whole process, centralized's model included).  Each
grid runs ``--steps`` hours of its generated day (from hour ``--start``, the evening peak by
default) with the defaults a user gets (device placement, free-Q generators, the soft stability
block).  Prints one row per grid and method: cold-step seconds,
median warm-step seconds, the same for the continuous relaxation inside the step (where the method
solves one), objective at the plant, its gap to centralized's and the largest gap to the step's
bound (the relaxation's objective), violations above 0.1 kV (bus-steps), switchings, median rounds;
for exchange also the median bytes of boundary messages per round (all zones), the critical path of
the cold and the median warm step (per round the slowest zone's solve plus the message latency:
the step's time with one core per zone), the largest agent process's peak memory (MiB), and every
method's wall time; writes scale.json and a log-log figure of seconds per step against buses.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

from record import recorded

from voltzone.errors import InputError, VoltzoneError
from voltzone.orchestrator.compare import run_method, zoning_of
from voltzone.orchestrator.runs import RunConfig, prepare
from voltzone.orchestrator.simulate import summarize
from voltzone.zones.model import Zoning

BALANCE = 1.4
"""default size cap of a zone: 1.4 times the mean zone size (the largest zone sets the pace of every
round; case118, k=4: zones of 57/33/18/10 buses took 6.7 s a step, 37/35/35/11 took 4.5 s)"""


def _zoning(prep, k: int, max_share: float | None) -> Zoning:
    """The k zones, none above ``max_share`` of the buses (default: BALANCE times the mean, or the
    partitioner's 0.6 where no connected partition with a device in every zone fits that cap)."""
    if max_share is not None:
        return zoning_of(prep, k, max_share)
    try:
        return zoning_of(prep, k, min(0.6, BALANCE / k))
    except InputError:
        return zoning_of(prep, k)


MAX_ROUNDS = 60
"""default round cap of the agents here (the agents' own default is 600): a step that reaches it
settles on its cheapest agreed candidate.  case14 with 2 zones needs 64-67 rounds a step and so
ends at the cap; case118 needs 2-3 a warm step and 13-20 the cold one"""


def measure(case: str, ks: list[int], steps: int, start: int, first_limit: float | None = None,
            methods: tuple[str, ...] = ("centralized", "relax-round", "exchange"), max_share: float | None = None,
            max_rounds: int = MAX_ROUNDS, path: str = "auto", transport: str = "zenoh") -> list[dict]:
    cfg = RunConfig(case=case, profile="heavy", progress=False, first_step_time_limit_s=first_limit, path=path)
    prep = prepare(cfg)
    prep = replace(prep, injections=prep.injections[start:start + steps])
    rows: list[dict] = []
    runs = [(m, None) for m in methods if m != "exchange"] + [("exchange", k) for k in ks if "exchange" in methods]
    for method, k in runs:
        _row(case, prep, cfg, method, k, max_share, max_rounds, rows, transport)
    return rows


def _row(case: str, prep, cfg: RunConfig, method: str, k: int | None, max_share: float | None, max_rounds: int,
         rows: list[dict], transport: str = "zenoh") -> dict | None:
    """Run one method on the prepared steps; the row (also appended to ``rows``, whose centralized row
    gives the gap)."""
    net = prep.case.network
    cen_obj = next((r["objective"] for r in rows if r["method"] == "centralized"), None)
    t0 = time.perf_counter()
    try:
        zoning = _zoning(prep, k, max_share) if k else None
        records = run_method(method, prep, zoning, transport, cfg, max_rounds)
    except (VoltzoneError, RuntimeError) as exc:
        rows.append({"case": case, "buses": net.n_bus, "method": method, "k": k, "error": str(exc)})
        print(f"{case} {method} k={k}: {exc}", file=sys.stderr)
        return None
    s = summarize(net, records)
    secs = [r.seconds + r.overhead_seconds for r in records]
    relax = [r.extra.get("relaxation_s") for r in records]
    relax = None if None in relax else relax
    obj = s["grid_objective"] if not s["plant_failures"] else None
    gap = None if obj is None or cen_obj is None else 100.0 * (obj - cen_obj) / abs(cen_obj)
    rounds = [r.extra.get("rounds", 0) for r in records]
    per_round = [r.extra["bytes_per_round"] for r in records if "bytes_per_round" in r.extra]
    critical = [r.extra["critical_path_s"] for r in records if "critical_path_s" in r.extra]
    memory = [r.extra["agent_peak_rss_mb"] for r in records if "agent_peak_rss_mb" in r.extra]
    rows.append({
        "case": case, "buses": net.n_bus, "method": method, "k": k,
        "zones": len(zoning.zones) if zoning else None,
        "zone_sizes": sorted((len(z.buses) for z in zoning.zones), reverse=True) if zoning else None,
        "median_s": statistics.median(secs), "max_s": max(secs), "objective": obj, "gap_pct": gap,
        "violations_0.1kv": s["violations_above_0.1_kv"], "plant_failures": s["plant_failures"],
        "switches": s["switches"], "median_rounds": statistics.median(rounds) if k else None,
        "wall_s": time.perf_counter() - t0, "banks": len(prep.devices.banks), "svcs": len(prep.devices.svcs),
        "first_s": secs[0], "warm_median_s": statistics.median(secs[1:]) if len(secs) > 1 else None,
        "relax_first_s": relax[0] if relax else None,
        "relax_warm_median_s": statistics.median(relax[1:]) if relax and len(relax) > 1 else None,
        "bound_gap_pct_max": s["gap_to_bound_pct_max"], "statuses": s["statuses"],
        "bytes_per_round_median": statistics.median(per_round) if per_round else None,
        "critical_first_s": critical[0] if critical else None,
        "critical_warm_median_s": statistics.median(critical[1:]) if len(critical) > 1 else None,
        "agent_peak_rss_mb": max(memory) if memory else None, "transport": transport if k else None,
    })
    r = rows[-1]
    print(f"{case:>15} {net.n_bus:5d} {method:>11} {('k=' + str(k)) if k else '':>5} "
          f"{r['first_s']:8.2f} {_fmt(r['warm_median_s'], '8.2f')} {_fmt(r['relax_first_s'], '8.2f')} "
          f"{_fmt(r['relax_warm_median_s'], '8.2f')} {_fmt(obj, '10.4f')} {_fmt(gap, '8.2f')} "
          f"{_fmt(r['bound_gap_pct_max'], '8.3f')} {r['violations_0.1kv']:5d} {r['switches']:5d} "
          f"{'' if r['median_rounds'] is None else r['median_rounds']:>6} "
          f"{_fmt(r['bytes_per_round_median'], '9.0f')} {_fmt(r['critical_first_s'], '8.2f')} "
          f"{_fmt(r['critical_warm_median_s'], '8.2f')} {_fmt(r['agent_peak_rss_mb'], '7.0f')} "
          f"{r['wall_s']:8.1f}", flush=True)
    return r


def _fmt(v: float | None, spec: str) -> str:
    return format("", spec.split(".")[0]) if v is None else format(v, spec)


def figure(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for label in sorted({(r["method"], r["k"]) for r in rows if "median_s" in r}, key=str):
        pts = sorted((r["buses"], r["median_s"]) for r in rows if (r["method"], r["k"]) == label and "median_s" in r)
        ax.loglog([p[0] for p in pts], [p[1] for p in pts], "o-",
                  label=label[0] if label[1] is None else f"exchange k={label[1]}")
    ax.set_xlabel("buses")
    ax.set_ylabel("median s per step")
    ax.set_title("Time per step against grid size")
    ax.grid(True, which="both", alpha=0.3)
    if ax.lines:  # nothing ran (every grid skipped): no legend to draw
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", default="case14,case30,case57,case118,case300,case1354pegase,case2869pegase")
    ap.add_argument("--large", action="store_true", help="add case9241pegase")
    ap.add_argument("--methods", default="centralized,relax-round,exchange")
    ap.add_argument("--path", default="auto", help="the centralized path (auto, descent, tree)")
    ap.add_argument("--k", default="2,4,8")
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--start", type=int, default=17, help="first hour of the generated day (0-23)")
    ap.add_argument("--out", default="out/bench-scale")
    ap.add_argument("--first-time-limit", type=float, help="solver time limit of the cold first step (s)")
    ap.add_argument("--max-share", type=float, default=None,
                    help="largest zone as a share of the buses (as voltzone zones --max-share; "
                         f"default min(0.6, {BALANCE}/k))")
    ap.add_argument("--max-rounds", type=int, default=MAX_ROUNDS, help="the agents' round cap (default %(default)s)")
    ap.add_argument("--transport", choices=("zenoh", "inprocess"), default="zenoh",
                    help="exchange's agents as processes over Zenoh (default) or as threads of this process")
    args = ap.parse_args()
    ks = [int(x) for x in args.k.split(",") if x]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"{'case':>15} {'buses':>5} {'method':>11} {'':>5} {'cold s':>8} {'warm s':>8} {'rx cold':>8} "
          f"{'rx warm':>8} {'objective':>10} {'gap %':>8} {'bound %':>8} {'viol':>5} {'sw':>5} {'rounds':>6} "
          f"{'B/round':>9} {'cp cold':>8} {'cp warm':>8} {'MiB':>7} {'wall s':>8}")
    rows: list[dict] = []
    cases = args.cases.split(",") + (["case9241pegase"] if args.large else [])
    methods = tuple(m for m in args.methods.split(",") if m)
    for case in cases:
        try:
            rows += measure(case, ks, args.steps, args.start, args.first_time_limit, methods,
                            args.max_share, args.max_rounds, args.path, args.transport)
        except VoltzoneError as exc:  # e.g. the optional pandapower extra is not installed
            print(f"{case}: skipped ({exc})", flush=True)
        (out / "scale.json").write_text(json.dumps(rows, indent=1))
    figure(rows, out / "scale.png")
    print(f"written {out}/scale.json and {out}/scale.png")


if __name__ == "__main__":
    with recorded("scale"):
        main()
