"""Centralized BONMIN on the study's 12-step days, with and without SVCs.

Run: .venv/bin/python bench/centralized.py [--weights study|default]
Prints, per day and device set: total and median seconds per step, objective sum,
switchings, plant violations, and the share of time spent outside the solver.
Then the effect of the loss weight on the heavy day (w_loss = 0 vs the default).
"""

from __future__ import annotations

import argparse
import statistics

from record import recorded

from voltzone.orchestrator.runs import RunConfig, execute

STUDY = "w_loss=0,w_flat=0"


def one(profile: str, no_svc: bool, weights: str | None) -> dict:
    cfg = RunConfig(profile=profile, controller="centralized", no_svc=no_svc, weights=weights, progress=False)
    records, s = execute(cfg)
    per_step = [r.seconds + r.overhead_seconds for r in records]
    return {
        "total_s": s["wall_seconds"],
        "median_s": statistics.median(per_step),
        "objective": s["objective"],
        "study_objective": s["study_objective"],
        "switches": s["switches"],
        "violations": s["violations_above_0.1_kv"],
        "max_violation_kv": s["max_violation_kv"],
        "losses_mw": s["losses_mw"],
        "outside_share": s["overhead_seconds"] / max(s["seconds_total"], 1e-9),
        "statuses": s["statuses"],
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--weights", choices=["study", "default"], default="study")
    args = ap.parse_args()
    weights = STUDY if args.weights == "study" else None
    print(f"weights: {args.weights} ({weights or 'case weights + default w_loss'})")
    head = f"{'day':>6} {'svc':>4} {'total s':>8} {'median s':>9} {'objective':>10} {'switch':>7} " \
           f"{'viol>0.1kV':>10} {'max kV':>7} {'outside %':>9}  statuses"
    print(head)
    for profile in ("light", "heavy"):
        for no_svc in (False, True):
            r = one(profile, no_svc, weights)
            print(f"{profile:>6} {'no' if no_svc else 'yes':>4} {r['total_s']:8.1f} {r['median_s']:9.2f} "
                  f"{r['objective']:10.4f} {r['switches']:7d} {r['violations']:10d} {r['max_violation_kv']:7.2f} "
                  f"{100 * r['outside_share']:9.1f}  {r['statuses']}", flush=True)
    print("\nloss weight on the heavy day with SVCs:")
    for label, w in (("w_loss=0", "w_loss=0"), ("default w_loss", None)):
        r = one("heavy", False, w)
        print(f"  {label:>15}: losses {r['losses_mw']:8.1f} MW (sum over 12 steps), switchings {r['switches']}, "
              f"study objective {r['study_objective']:.4f}, violations>0.1kV {r['violations']}", flush=True)


if __name__ == "__main__":
    with recorded("centralized"):
        main()
