"""Decentralized ``exchange`` with 3 agent processes over Zenoh against centralized, on the same steps.

Run: .venv/bin/python bench/decentralized.py [--profile heavy] [--steps 12] [--zones 3]
Prints per-step wall time, rounds and messages, the objective (whole, at the plant) of both and
their ratio, and the steps where exchange is within 1 % of centralized.
"""

from __future__ import annotations

import argparse
import statistics

from voltzone.orchestrator.compare import compare
from voltzone.orchestrator.runs import RunConfig, prepare


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--profile", default="heavy")
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--zones", type=int, default=3)
    ap.add_argument("--transport", choices=("zenoh", "inprocess"), default="zenoh")
    args = ap.parse_args()
    cfg = RunConfig(profile=args.profile, steps=args.steps, progress=False)
    prep = prepare(cfg)
    out = compare(cfg, prep, ["centralized", "exchange"], args.zones, transport=args.transport)
    cen, exc = out["results"]["centralized"], out["results"]["exchange"]
    print(f"{'step':>4} {'cen obj':>10} {'exc obj':>10} {'gap %':>7} {'cen s':>6} {'exc s':>6} {'rounds':>6} "
          f"{'msgs':>5} {'plant':>6}")
    within = 0
    for rc, re in zip(cen["records"], exc["records"], strict=True):
        gap = None
        if rc.grid_objective and re.grid_objective is not None:
            gap = 100 * (re.grid_objective - rc.grid_objective) / abs(rc.grid_objective)
            within += gap <= 1.0
        print(f"{rc.step + 1:4d} {rc.grid_objective or float('nan'):10.4f} "
              f"{re.grid_objective if re.grid_objective is not None else float('nan'):10.4f} "
              f"{gap if gap is not None else float('nan'):7.2f} {rc.seconds + rc.overhead_seconds:6.2f} "
              f"{re.seconds:6.2f} {re.extra['rounds']:6d} {re.extra['messages']:5d} "
              f"{'ok' if re.plant_ok else 'FAIL':>6}")
    ct = statistics.median(r.seconds + r.overhead_seconds for r in cen["records"])
    et = statistics.median(r.seconds for r in exc["records"])
    print(f"median s per step: centralized {ct:.2f}, exchange {et:.2f}, ratio exchange/centralized {et / ct:.2f}")
    print(f"steps with exchange within 1 % of centralized: {within} of {len(cen['records'])}")


if __name__ == "__main__":
    main()
