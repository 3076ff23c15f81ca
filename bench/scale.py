"""Scaling: per-step wall time of centralized BONMIN and of decentralized ``exchange`` (agents as
processes over Zenoh) from 14 to 1354 buses.

Run: .venv/bin/python bench/scale.py [--cases case14,case30,case57,case118,case300,case1354pegase]
     [--k 2,4,8] [--steps 3] [--start 17] [--max-share S] [--max-rounds 60] [--out out/bench-scale]
Each grid runs ``--steps`` hours of its generated day (from hour ``--start``, the evening peak by
default) with the default device placement.  Prints one row per grid and method: median and
largest seconds per step, objective gap of exchange against centralized (whole objective at the
plant, summed over the steps), plant violations above 0.1 kV (bus-steps), switchings, median
rounds; writes scale.json and a log-log figure of seconds per step against buses.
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
            centralized: bool = True, max_share: float | None = None, max_rounds: int = MAX_ROUNDS) -> list[dict]:
    cfg = RunConfig(case=case, profile="heavy", progress=False, first_step_time_limit_s=first_limit)
    prep = prepare(cfg)
    prep = replace(prep, injections=prep.injections[start:start + steps])
    net = prep.case.network
    rows = []
    methods = ([("centralized", None)] if centralized else []) + [("exchange", k) for k in ks]
    cen_obj = None
    for method, k in methods:
        t0 = time.perf_counter()
        try:
            zoning = _zoning(prep, k, max_share) if k else None
            records = run_method(method, prep, zoning, "zenoh", cfg, max_rounds)
        except (VoltzoneError, RuntimeError) as exc:
            rows.append({"case": case, "buses": net.n_bus, "method": method, "k": k, "error": str(exc)})
            print(f"{case} {method} k={k}: {exc}", file=sys.stderr)
            continue
        s = summarize(net, records)
        secs = [r.seconds + r.overhead_seconds for r in records]
        obj = s["grid_objective"] if not s["plant_failures"] else None
        if method == "centralized":
            cen_obj = obj
        gap = None if obj is None or cen_obj is None else 100.0 * (obj - cen_obj) / abs(cen_obj)
        rounds = [r.extra.get("rounds", 0) for r in records]
        rows.append({
            "case": case, "buses": net.n_bus, "method": method, "k": k,
            "zones": len(zoning.zones) if zoning else None,
            "zone_sizes": sorted((len(z.buses) for z in zoning.zones), reverse=True) if zoning else None,
            "median_s": statistics.median(secs), "max_s": max(secs), "objective": obj, "gap_pct": gap,
            "violations_0.1kv": s["violations_above_0.1_kv"], "plant_failures": s["plant_failures"],
            "switches": s["switches"], "median_rounds": statistics.median(rounds) if k else None,
            "wall_s": time.perf_counter() - t0, "banks": len(prep.devices.banks), "svcs": len(prep.devices.svcs),
            "first_s": secs[0], "warm_median_s": statistics.median(secs[1:]) if len(secs) > 1 else None,
        })
        r = rows[-1]
        print(f"{case:>15} {net.n_bus:5d} {method:>11} {('k=' + str(k)) if k else '':>5} "
              f"{r['median_s']:8.2f} {r['max_s']:8.2f} "
              f"{'' if gap is None else format(gap, '.2f'):>8} {r['violations_0.1kv']:5d} {r['switches']:5d} "
              f"{'' if r['median_rounds'] is None else r['median_rounds']:>6}", flush=True)
    return rows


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
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", default="case14,case30,case57,case118,case300,case1354pegase")
    ap.add_argument("--k", default="2,4,8")
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--start", type=int, default=17, help="first hour of the generated day (0-23)")
    ap.add_argument("--out", default="out/bench-scale")
    ap.add_argument("--first-time-limit", type=float, help="solver time limit of the cold first step (s)")
    ap.add_argument("--max-share", type=float, default=None,
                    help="largest zone as a share of the buses (as voltzone zones --max-share; "
                         f"default min(0.6, {BALANCE}/k))")
    ap.add_argument("--no-centralized", action="store_true", help="only the decentralized runs (no gap then)")
    ap.add_argument("--max-rounds", type=int, default=MAX_ROUNDS, help="the agents' round cap (default %(default)s)")
    args = ap.parse_args()
    ks = [int(x) for x in args.k.split(",") if x]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"{'case':>15} {'buses':>5} {'method':>11} {'':>5} {'med s':>8} {'max s':>8} {'gap %':>8} "
          f"{'viol':>5} {'sw':>5} {'rounds':>6}")
    rows: list[dict] = []
    for case in args.cases.split(","):
        try:
            rows += measure(case, ks, args.steps, args.start, args.first_time_limit, not args.no_centralized,
                            args.max_share, args.max_rounds)
        except VoltzoneError as exc:  # e.g. the optional pandapower extra is not installed
            print(f"{case}: skipped ({exc})", flush=True)
        (out / "scale.json").write_text(json.dumps(rows, indent=1))
    figure(rows, out / "scale.png")
    print(f"written {out}/scale.json and {out}/scale.png")


if __name__ == "__main__":
    with recorded("scale"):
        main()
