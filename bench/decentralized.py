"""Decentralized ``exchange`` with 3 agent processes over Zenoh against centralized, on the same steps.

Run: .venv/bin/python bench/decentralized.py [--case south_norway16] [--profile heavy] [--steps 12] [--start 0]
     [--zones 3] [--max-share 0.6] [--own-trajectory] [--no-walls] [--sweep all|one] [--passes N]
Prints per-step wall time, rounds and messages, the objective (whole, at the plant) of both and
their ratio, and the steps where exchange is within 1 % of centralized.  By default both decide
every step from the same state (centralized's trajectory, ``side_by_side``); ``--own-trajectory``
runs each closed loop on its own decisions (``voltzone compare``).  ``--no-walls``: the agents'
Newton model without the zones' band walls (``coordination.newton_walls``; a cold step then starts
with ADMM), the coordination before them.  ``--sweep one --passes 4``: after the first integer pass
one zone re-decides a pass, in turn (``AgentSettings.integer_sweep``).
"""

from __future__ import annotations

import argparse
import statistics
from dataclasses import replace

from record import recorded

from voltzone.agents.coordination import Coordination
from voltzone.agents.settings import DEFAULT_MAX_ROUNDS, AgentSettings
from voltzone.orchestrator.compare import MethodResult, compare, controller_for, zoning_of
from voltzone.orchestrator.runs import RunConfig, make_controller, prepare
from voltzone.orchestrator.simulate import side_by_side


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--case", default="south_norway16", help="an embedded case (the IEEE ones with a generated day)")
    ap.add_argument("--profile", default="heavy")
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--start", type=int, default=0, help="first step of the profile (0-based)")
    ap.add_argument("--zones", type=int, default=3)
    ap.add_argument("--transport", choices=("zenoh", "inprocess"), default="zenoh")
    ap.add_argument("--own-trajectory", action="store_true")
    ap.add_argument("--no-walls", action="store_true", help="the Newton model without the zones' band walls")
    ap.add_argument("--sweep", choices=("all", "one"), default=AgentSettings.integer_sweep,
                    help="who re-decides in the integer passes after the first (AgentSettings.integer_sweep; "
                         "same-state runs only)")
    ap.add_argument("--passes", type=int, default=AgentSettings.integer_passes, help="integer passes in all")
    ap.add_argument("--max-share", type=float, default=0.6,
                    help="largest zone as a share of the buses (the partitioner's cap)")
    args = ap.parse_args()
    cfg = RunConfig(case=args.case, profile=args.profile, progress=False)
    prep = prepare(cfg)
    prep = replace(prep, injections=prep.injections[args.start:args.start + args.steps])
    if not prep.injections:
        raise SystemExit(f"bench/decentralized.py: --start {args.start}: the profile has no step there")
    if args.own_trajectory:
        out = compare(cfg, prep, ["centralized", "exchange"], args.zones, transport=args.transport)
        cen, exc = out.results["centralized"], out.results["exchange"]
    else:
        zoning = zoning_of(prep, args.zones, args.max_share)
        print(f"{args.case}, {args.profile}, steps {args.start + 1}-{args.start + len(prep.injections)}: zones of "
              f"{'/'.join(str(len(z.buses)) for z in zoning.zones)} buses")
        agent = AgentSettings(coordination=Coordination(newton_walls=not args.no_walls), integer_sweep=args.sweep,
                              integer_passes=args.passes)
        with controller_for("exchange", prep, zoning, args.transport, cfg, DEFAULT_MAX_ROUNDS, agent=agent) as ctrl:
            c, e = side_by_side(prep.case.network, prep.devices, prep.weights, make_controller("centralized", prep),
                                [ctrl], prep.injections, progress=False)
        cen, exc = MethodResult(c, {}), MethodResult(e, {})
    print(f"{'step':>4} {'cen obj':>10} {'exc obj':>10} {'gap %':>7} {'cen s':>6} {'exc s':>6} {'rounds':>6} "
          f"{'msgs':>5} {'plant':>6}")
    within = 0
    for rc, re in zip(cen.records, exc.records, strict=True):
        gap = None
        if rc.grid_objective and re.grid_objective is not None:
            gap = 100 * (re.grid_objective - rc.grid_objective) / abs(rc.grid_objective)
            within += gap <= 1.0
        print(f"{rc.step + 1:4d} {rc.grid_objective or float('nan'):10.4f} "
              f"{re.grid_objective if re.grid_objective is not None else float('nan'):10.4f} "
              f"{gap if gap is not None else float('nan'):7.2f} {rc.seconds + rc.overhead_seconds:6.2f} "
              f"{re.seconds:6.2f} {re.extra['rounds']:6d} {re.extra['messages']:5d} "
              f"{'ok' if re.plant_ok else 'FAIL':>6}")
    ct = statistics.median(r.seconds + r.overhead_seconds for r in cen.records)
    et = statistics.median(r.seconds for r in exc.records)
    print(f"median s per step: centralized {ct:.2f}, exchange {et:.2f}, ratio exchange/centralized {et / ct:.2f}")
    ct_day = sum(r.seconds + r.overhead_seconds for r in cen.records)
    et_day = sum(r.seconds for r in exc.records)
    print(f"s over all steps: centralized {ct_day:.2f}, exchange {et_day:.2f}, ratio {et_day / ct_day:.2f}")
    day_c = sum(r.grid_objective or 0.0 for r in cen.records)
    day_e = sum(r.grid_objective or 0.0 for r in exc.records)
    warm = [r.extra["rounds"] for r in exc.records[1:]]
    if warm:
        print(f"rounds: cold step {exc.records[0].extra['rounds']}, warm steps median {statistics.median(warm):g}, "
              f"mean {statistics.mean(warm):.1f}")
    print(f"steps with exchange within 1 % of centralized: {within} of {len(cen.records)}; "
          f"day {day_e:.4f} against {day_c:.4f} ({100 * (day_e - day_c) / day_c:+.2f} %)")


if __name__ == "__main__":
    with recorded("decentralized"):
        main()
