"""Line outages that split a zone: exchange keeping the split zone against re-zoning it, same state.

Run: .venv/bin/python bench/n1_rezone.py [--profile heavy] [--steps 3] [--zones 3] [--lines 1,13]
For every single line outage of south_norway16 that leaves a zone in pieces joined only through
other zones (or the ``--lines`` given), the line is out from the first step; centralized control
on the tripped grid decides every step, and exchange decides the same steps from the same state
twice: the zones as they are (``AgentSettings.rezone_after_outage`` off, the default) and
re-zoned (:func:`voltzone.zones.model.after_outage`).  Prints per outage and step the gap of each
to centralized (% of its objective) and the rounds, then the largest gap and median rounds of each.
"""

from __future__ import annotations

import argparse
import contextlib
import statistics

import networkx as nx
from record import recorded

from voltzone.agents.settings import AgentSettings
from voltzone.orchestrator.compare import zoning_of
from voltzone.orchestrator.decentralized import in_process
from voltzone.orchestrator.fault_campaign import contingencies
from voltzone.orchestrator.runs import RunConfig, centralized_on, prepare
from voltzone.orchestrator.simulate import side_by_side

VARIANTS = {"kept": False, "rezoned": True}


def splitting_lines(prep, zoning) -> list[int]:
    """The branches whose outage keeps the grid whole but splits a zone."""
    net = prep.case.network
    _, islanding = contingencies(["n-1"], net, 1)
    lines = [br.id for br in net.in_service_branches if br.id not in islanding]
    return [line for line in lines if any(not nx.is_connected(net.without_branch(line).graph.subgraph(z.buses))
                                          for z in zoning.zones)]


def outage(prep, zoning, line: int) -> list[tuple[str, list[float], list[int]]]:
    """(variant, gaps %, rounds) of each variant with ``line`` out from the first step."""
    with contextlib.ExitStack() as stack:
        ctrls = []
        for rezone in VARIANTS.values():
            ctrl = stack.enter_context(in_process(prep.case.network, prep.devices, zoning,
                                                  prep.settings(AgentSettings(rezone_after_outage=rezone))))
            ctrl.set_outages((line,))
            ctrls.append(ctrl)
        net = ctrls[0].net
        cen, *excs = side_by_side(net, prep.devices, prep.weights, centralized_on(prep, net), ctrls, prep.injections,
                                  progress=False)
    out = []
    for name, exc in zip(VARIANTS, excs, strict=True):
        gaps = [100 * (e.grid_objective / c.grid_objective - 1) for e, c in zip(exc, cen, strict=True)]
        out.append((name, gaps, [e.extra["rounds"] for e in exc]))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--profile", default="heavy")
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--zones", type=int, default=3)
    ap.add_argument("--lines", help="comma-separated branch ids (default: every outage that splits a zone)")
    args = ap.parse_args()
    prep = prepare(RunConfig(profile=args.profile, steps=args.steps, progress=False))
    zoning = zoning_of(prep, args.zones)
    lines = [int(x) for x in args.lines.split(",")] if args.lines else splitting_lines(prep, zoning)
    print(f"south_norway16, {args.profile}, {args.steps} steps, {args.zones} zones; lines {lines}")
    print(f"{'line':>5} {'variant':>8} " + " ".join(f"{'step ' + str(k + 1):>14}" for k in range(args.steps)))
    summary: dict[str, tuple[list[float], list[int]]] = {name: ([], []) for name in VARIANTS}
    for line in lines:
        for name, gaps, rounds in outage(prep, zoning, line):
            print(f"{line:>5} {name:>8} " + " ".join(f"{g:+7.2f}% r={r:<4}" for g, r in zip(gaps, rounds,
                                                                                           strict=True)))
            summary[name][0].extend(gaps)
            summary[name][1].extend(rounds)
    for name, (gaps, rounds) in summary.items():
        within = sum(g <= 1.0 for g in gaps)
        print(f"{name}: largest gap {max(gaps):+.2f} %, {within}/{len(gaps)} steps within 1 %, "
              f"median rounds {statistics.median(rounds):g}")


if __name__ == "__main__":
    with recorded("n1_rezone"):
        main()
