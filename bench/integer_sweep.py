"""Exchange's search over bank steps, variant against variant: who re-decides in the integer passes
(every zone at once, or one zone a pass in turn), the revert and swap candidates, the Newton model
without the walls of the free-P generators' limits, the spread at which the copies count as
agreed (``tol*``), and the Newton penalty held at its start where multiplier updates stall
(``rhofixed``).

Run: .venv/bin/python bench/integer_sweep.py [--problems south_norway16:heavy:3:12,mc0,mc1,...]
[--variants all3,revert8]
A problem is ``CASE:PROFILE:ZONES:STEPS`` (the profile's first steps) or ``mcI`` (scenario I of the
Monte Carlo study, seed 1, 12 steps, south_norway16 in 3 zones).  Every variant decides every step
from the same state as centralized (``side_by_side``, in process), in one run; per problem and
variant it prints the steps within 1 % of centralized, the largest gap, the summed objective's gap
and the rounds of the cold step and the median warm step.
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
from dataclasses import replace

from record import recorded

from voltzone.agents.coordination import Coordination
from voltzone.agents.settings import DEFAULT_MAX_ROUNDS, AgentSettings
from voltzone.orchestrator.compare import controller_for, zoning_of
from voltzone.orchestrator.runs import RunConfig, make_controller, prepare
from voltzone.orchestrator.simulate import side_by_side
from voltzone.orchestrator.study import StudyConfig, prepare_model, scenario

VARIANTS = {"all3": {}, "one4": {"integer_sweep": "one", "integer_passes": 4},
            "one7": {"integer_sweep": "one", "integer_passes": 7}, "revert8": {"revert_candidates": 8},
            "nolimits": {"coordination": Coordination(limit_walls=False)},
            "noreactive": {"coordination": Coordination(reactive_walls="none")},
            "allreactive": {"coordination": Coordination(reactive_walls="all")},
            "minradius": {"coordination": Coordination(newton_min_radius=1e-3)},
            **{f"relax{n}": {"relax_newton_rounds": n} for n in (20, 30, 45, 100, 300)},
            **{f"swap{n}": {"swap_candidates": n} for n in (0, 1, 2, 6)}, "nozoneswaps": {"zone_swaps": False},
            "tolva2e-5": {"tol_va_rad": 2e-5},
            **{f"moves{n}": {"move_candidates": n} for n in (0, 6)},
            "n1": {"zone_swaps": True, "tol_vm_pu": 1e-5, "tol_va_rad": 1e-5},
            "before": {"move_candidates": 0, "zone_swaps": False, "tol_va_rad": 2e-5},
            **{f"tol{t}": {"tol_vm_pu": float(t), "tol_va_rad": float(t)} for t in ("1e-4", "3e-5", "2e-5", "1e-5")},
            "rhofixed": {"coordination": Coordination(newton_rho_max=Coordination().newton_rho)}}
"""name -> the agents' settings that differ from the defaults (all zones re-decide, 3 passes, no reverts,
3 swaps across boundaries and swaps within a zone, 3 single moves, the walls of the free-P
generators' limits, the default relaxed-round budget, copies agreed to 2e-5 pu and 1e-5 rad);
``before``: the defaults before the single moves, zone swaps and tighter angles"""
DEFAULT_VARIANTS = "all3,one4,one7"


def problem(spec: str):
    """(prepared steps, run config, zones) of a problem spec."""
    if spec.startswith("mc"):
        cfg = StudyConfig(cases=100, steps=12, seed=1, models=("exchange",), out="unused")
        prep, rules = prepare_model(cfg, "exchange")
        rows = scenario(rules, 12, 1, int(spec[2:]))
        return replace(prep, injections=[prep.case.injections_of(r) for r in rows]), RunConfig(profile=None), 3
    case, profile, zones, steps = spec.split(":")
    cfg = RunConfig(case=case, profile=profile, progress=False)
    prep = prepare(cfg)
    return replace(prep, injections=prep.injections[:int(steps)]), cfg, int(zones)


def compare_variants(spec: str, names: list[str]) -> None:
    prep, run, k = problem(spec)
    zoning = zoning_of(prep, k)
    with contextlib.ExitStack() as stack:
        ctrls = [stack.enter_context(controller_for("exchange", prep, zoning, "inprocess", run, DEFAULT_MAX_ROUNDS,
                                                    agent=AgentSettings(**VARIANTS[n]))) for n in names]
        cen, *exchanges = side_by_side(prep.case.network, prep.devices, prep.weights,
                                       make_controller("centralized", prep), ctrls, prep.injections, progress=False)
    total = sum(r.grid_objective for r in cen)
    for name, exc in zip(names, exchanges, strict=True):
        gaps = [100 * (e.grid_objective - c.grid_objective) / c.grid_objective for e, c in zip(exc, cen, strict=True)]
        rounds = [e.extra["rounds"] for e in exc]
        warm = statistics.median(rounds[1:]) if len(rounds) > 1 else float("nan")
        print(f"{spec:24s} {name:14s} {sum(g <= 1.0 for g in gaps):2d}/{len(gaps):<2d} {max(gaps):7.2f} "
              f"{100 * (sum(e.grid_objective for e in exc) / total - 1):7.2f} {rounds[0]:5d} {warm:6.1f}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--problems", default="south_norway16:heavy:3:12,mc0,mc1,mc2,mc3,mc4,case118:day:3:6,"
                    "case57:day:4:4")
    ap.add_argument("--variants", default=DEFAULT_VARIANTS, help=f"of: {', '.join(VARIANTS)}")
    args = ap.parse_args()
    names = args.variants.split(",")
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        ap.error(f"--variants: unknown {', '.join(unknown)} (known: {', '.join(VARIANTS)})")
    print(f"{'problem':24s} {'variant':14s} {'<=1%':5s} {'max %':>7s} {'sum %':>7s} {'cold':>5s} {'warm':>6s}")
    for spec in args.problems.split(","):
        compare_variants(spec, names)


if __name__ == "__main__":
    with recorded("integer_sweep"):
        main()
