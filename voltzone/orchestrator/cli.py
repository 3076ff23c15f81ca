"""The ``voltzone`` command line: thin argparse front ends over the library.

Every subcommand turns its arguments into library calls; any
:class:`~voltzone.errors.VoltzoneError` becomes a one-line message on stderr
and exit code 2.
"""

from __future__ import annotations

import argparse
import csv
import sys
from collections.abc import Sequence

import numpy as np

from voltzone.errors import InputError, VoltzoneError
from voltzone.grid.cases import case_listing, load_case
from voltzone.grid.powerflow import run_pf
from voltzone.orchestrator.atomic import atomic_file
from voltzone.orchestrator.tables import format_table


class _Parser(argparse.ArgumentParser):
    """argparse that reports errors in one line with exit code 2 (its default code)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"voltzone: error: {message}\n")


def cmd_cases(args: argparse.Namespace) -> int:
    rows = [(n, k, b, br, d.split(". ")[0].rstrip(".")) for n, k, b, br, d in case_listing()]
    print(format_table(["case", "kind", "buses", "branches", "description"], rows))
    for name in ("south_norway16",):
        case = load_case(name)
        print(f"\n{name} provenance:")
        for key, text in case.provenance.items():
            print(f"  - {key}: {text}")
    return 0


def _step_arg(value: int | None) -> int | None:
    return None if value is None else value - 1


def cmd_pf(args: argparse.Namespace) -> int:
    case = load_case(args.case)
    step = _step_arg(args.step)
    if args.profile is None and step not in (None, 0):
        raise InputError("--step", "step", args.step, "needs --profile")
    case.check_profile(args.profile, step)
    p, q = case.injections(args.profile, step or 0)
    res = run_pf(case.network, p, q)
    net = case.network
    bus_rows = [
        (
            b.id,
            b.name,
            float(res.vm_pu[i]),
            float(res.v_kv[i]),
            float(res.va_deg[i]),
            float(res.p_mw[i]),
            float(res.q_mvar[i]),
        )
        for i, b in enumerate(net.buses)
    ]
    title = f"{net.name}" + (f", profile {args.profile} step {step + 1}" if args.profile else "")
    print(f"AC power flow: {title}: converged in {res.iterations} iterations")
    print(format_table(["bus", "name", "vm_pu", "v_kv", "va_deg", "p_mw", "q_mvar"], bus_rows))
    br_rows = [
        (
            br.id,
            br.from_bus,
            br.to_bus,
            float(res.pf_mw[k]),
            float(res.qf_mvar[k]),
            float(res.pt_mw[k]),
            float(res.qt_mvar[k]),
            float(res.pf_mw[k] + res.pt_mw[k]),
        )
        for k, br in enumerate(net.in_service_branches)
    ]
    print()
    print(format_table(["branch", "from", "to", "pf_mw", "qf_mvar", "pt_mw", "qt_mvar", "loss_mw"], br_rows, ".2f"))
    print(f"\ntotal losses: {res.losses_mw:.3f} MW")
    if args.csv:
        with atomic_file(args.csv) as fh:
            w = csv.writer(fh)
            w.writerow(["bus", "name", "vm_pu", "v_kv", "va_deg", "p_mw", "q_mvar"])
            for row in bus_rows:
                w.writerow([row[0], row[1], *(f"{x:.8g}" for x in row[2:])])
        print(f"bus table written to {args.csv}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    ns = argparse.Namespace(case="south_norway16", profile="light", step=1, csv=None)
    return cmd_pf(ns)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="voltzone", description="Optimal voltage control of transmission grids.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("cases", help="list built-in and bundled cases")
    p.set_defaults(func=cmd_cases)

    p = sub.add_parser("pf", help="run an AC power flow and print bus voltages, flows and losses")
    p.add_argument("--case", required=True, help="case name (see `voltzone cases`) or a .m/.json file")
    p.add_argument("--profile", help="load profile of the case (e.g. light, heavy)")
    p.add_argument("--step", type=int, help="profile step, 1-based (default 1)")
    p.add_argument("--csv", help="also write the bus table to this CSV file")
    p.set_defaults(func=cmd_pf)

    p = sub.add_parser("demo", help="the main job on the built-in default case")
    p.add_argument("--out", default="out/demo", help="output folder")
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    np.set_printoptions(suppress=True)
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except VoltzoneError as exc:
        print(f"voltzone: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # output piped into e.g. `head`
        sys.stderr.close()
        return 0
    except KeyboardInterrupt:
        print("voltzone: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
