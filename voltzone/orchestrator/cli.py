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
from pathlib import Path

import numpy as np

from voltzone.agents.zone_agent import DEFAULT_MAX_ROUNDS
from voltzone.control.formulation import DEFAULT_STABILITY_LIMIT
from voltzone.control.options import SolverOptions
from voltzone.errors import InputError, VoltzoneError
from voltzone.grid.cases import case_listing, load_case
from voltzone.grid.powerflow import run_pf
from voltzone.orchestrator.atomic import atomic_file
from voltzone.orchestrator.runs import CONTROLLERS, RunConfig, execute, prepare, write_run
from voltzone.orchestrator.tables import format_table, kpi_rows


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


def _positive(kind: type, name: str):
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}={text!r}: not a number") from None
        if value <= 0:
            raise argparse.ArgumentTypeError(f"{name}={text!r}: must be positive")
        return value

    return parse


def _limit(text: str) -> float | None:
    if text == "off":
        return None
    return _positive(float, "--stability-limit")(text)


def _run_config(args: argparse.Namespace, controller: str) -> RunConfig:
    return RunConfig(
        case=args.case,
        profile=args.profile,
        controller=controller,
        solver=args.solver,
        devices=args.devices,
        no_svc=args.no_svc,
        steps=args.steps,
        weights=args.weights,
        time_limit_s=args.time_limit,
        first_step_time_limit_s=args.first_time_limit,
        out=args.out,
        progress=not args.quiet,
        stability_limit=args.stability_limit,
        free_q=args.free_q,
    )


SUMMARY_ROWS = [
    ("objective (sum)", "objective", ".4f"),
    ("study objective (sum)", "study_objective", ".4f"),
    ("violations > 0.1 kV (bus-steps)", "violations_above_0.1_kv", "d"),
    ("violations > 0.05 kV", "violations_above_0.05_kv", "d"),
    ("violations > 0.01 kV", "violations_above_0.01_kv", "d"),
    ("largest violation (kV)", "max_violation_kv", ".3f"),
    ("switchings", "switches", "d"),
    ("SVC use (sum |MVAr|)", "svc_mvar_abs", ".1f"),
    ("losses (sum MW)", "losses_mw", ".1f"),
    ("plant failures (steps)", "plant_failures", "d"),
    ("optimiser-plant |dV| max (pu)", "max_opt_plant_dv_pu", ".2g"),
    ("optimiser-plant |dQsvc| max (MVAr)", "max_svc_dev_mvar", ".2g"),
    ("time total (s)", "seconds_total", ".2f"),
    ("time median per step (s)", "seconds_median", ".2f"),
]


def summary_table(columns: dict[str, dict]) -> str:
    """KPI rows, one column per run."""
    rows = kpi_rows(SUMMARY_ROWS, list(columns.values()))
    statuses = [", ".join(f"{k} {v}" for k, v in s["statuses"].items()) for s in columns.values()]
    rows.append(["statuses", *statuses])
    return format_table(["KPI", *columns], rows)


def cmd_run(args: argparse.Namespace) -> int:
    cfg = _run_config(args, args.controller)
    prep = prepare(cfg)
    records, summary = execute(cfg, prep)
    print(summary_table({cfg.controller: summary}))
    if cfg.out:
        write_run(cfg.out, cfg, prep, records, summary)
        print(f"results written to {cfg.out}/ (steps.csv, summary.json, figures)")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    """The main job: the heavy day with the centralized MINLP and with the rule controller, side by side."""
    columns = {}
    for controller in ("centralized", "rule"):
        cfg = RunConfig(case="south_norway16", profile="heavy", controller=controller,
                        out=str(Path(args.out) / controller))
        prep = prepare(cfg)
        records, summary = execute(cfg, prep)
        write_run(cfg.out, cfg, prep, records, summary)
        columns[controller] = summary
    print(f"\nsouth_norway16, heavy profile, 12 steps (results in {args.out}/):")
    print(summary_table(columns))
    return 0


def _add_run_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--case", default="south_norway16", help="case name or .m/.json file (default south_norway16)")
    p.add_argument("--profile", default="heavy", help="load profile of the case (default heavy)")
    p.add_argument("--solver", default="bonmin", choices=SolverOptions.SOLVERS, help="MINLP backend (default bonmin)")
    p.add_argument("--devices", help="device set of the case or a .json/.toml device file")
    p.add_argument("--no-svc", action="store_true", help="drop the SVCs from the device set")
    p.add_argument("--free-q", action="store_true",
                   help="generators become free-Q within their limits (their voltage set points are decided)")
    p.add_argument("--steps", type=_positive(int, "--steps"), help="run only the first N steps")
    p.add_argument("--weights", help="objective weight overrides, e.g. w_loss=0,w_flat=0 (the study's objective)")
    p.add_argument("--time-limit", type=_positive(float, "--time-limit"), help="solver time limit per step (s)")
    p.add_argument("--first-time-limit", type=_positive(float, "--first-time-limit"),
                   help="solver time limit of the first step (s)")
    p.add_argument("--out", help="write steps.csv, summary.json and figures into this folder")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    p.add_argument("--stability-limit", type=_limit, default=DEFAULT_STABILITY_LIMIT,
                   help="voltage-stability constraint: largest dV/dQ response, pu/pu (default %(default)s; 'off')")


def _k_arg(text: str) -> int | str:
    if text == "auto":
        return "auto"
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--k={text!r}: an integer or 'auto'") from None


def cmd_zones(args: argparse.Namespace) -> int:
    from voltzone.control.devices import case_device_set
    from voltzone.grid.powerflow import run_pf
    from voltzone.zones.figure import zones_figure
    from voltzone.zones.model import load_zones, make_zones, write_zones

    case = load_case(args.case)
    devices = case_device_set(case, args.devices)
    profile = args.profile if case.profiles else None
    case.check_profile(profile)
    pf = run_pf(case.network, *case.injections(profile, 0))
    if args.zones:
        zoning = load_zones(args.zones, case.network, devices, pf)
    else:
        zoning = make_zones(case.network, devices, args.k, method=args.method, max_share=args.max_share,
                            seed=args.seed, pf=pf)
    rows = [(z.id, len(z.buses), " ".join(map(str, z.buses)) if len(z.buses) <= 20 else f"{z.buses[0]}..",
             len(z.banks), len(z.svcs), len(z.boundary_buses), " ".join(map(str, z.tie_lines)) or "-")
            for z in zoning.zones]
    print(f"{case.name}: {len(zoning.zones)} zones ({zoning.method}, seed {zoning.seed}), "
          f"coupling index {zoning.coupling_index:.4f}")
    print(format_table(["zone", "buses", "bus ids", "banks", "svcs", "boundary", "tie lines"], rows))
    if args.out:
        from voltzone.orchestrator.atomic import atomic_dir

        with atomic_dir(args.out) as tmp:
            write_zones(zoning, tmp / "zones.json")
            zones_figure(case.network, zoning, tmp / "zones.png", seed=args.seed)
        print(f"written {args.out}/zones.json and {args.out}/zones.png")
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from voltzone.orchestrator import compare as C

    cfg = _run_config(args, "centralized")
    prep = prepare(cfg)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    out = C.compare(cfg, prep, methods, args.zones, args.transport, args.max_rounds)
    print(f"\n{prep.case.name}, {prep.profile}, {len(prep.injections)} steps, {args.zones} zones:")
    print(format_table(["KPI", *out["results"]], C.table(out)))
    if cfg.out:
        C.write(cfg.out, cfg, prep, out)
        print(f"written {cfg.out}/compare.json and figures per method")
    return 0


def cmd_agents(args: argparse.Namespace) -> int:
    """One agent process per zone, kept until they stop (the orchestrator's ``stop``) or Ctrl-C."""
    from voltzone.agents.process import AgentConfig, launch, terminate, zoning_for
    from voltzone.control.devices import case_device_set

    case = load_case(args.case)
    zoning = zoning_for(case, case_device_set(case, args.devices), args.zones)
    cfg = AgentConfig(case=args.case, zones=args.zones, zone=-1, run=args.run, method=args.method,
                      connect=tuple(args.endpoint or ()), max_rounds=args.max_rounds, devices=args.devices)
    procs = launch(cfg, [z.id for z in zoning.zones])
    print(f"started {len(procs)} agents (pids {' '.join(str(p.pid) for p in procs)}) for run {args.run}")
    try:
        for p in procs:
            p.wait()
    finally:
        terminate(procs)
    return 0


def cmd_agent(args: argparse.Namespace) -> int:
    from voltzone.agents.process import AgentConfig, run_agent

    return run_agent(AgentConfig(case=args.case, zones=args.zones, zone=args.zone, run=args.run, method=args.method,
                                 connect=tuple(args.connect or ()), listen=tuple(args.listen or ()),
                                 zenoh_config=args.zenoh_config, max_rounds=args.max_rounds, devices=args.devices,
                                 weights=args.weights, net_faults=args.net_faults or "", cut_dir=args.cut_dir,
                                 heartbeat_s=args.heartbeat, heartbeat_timeout_s=args.heartbeat_timeout,
                                 free_q=args.free_q))


def cmd_devices(args: argparse.Namespace) -> int:
    """Show a case's device set (its own, or the default placement) and write it as a device file."""
    import json

    from voltzone.control.devices import case_device_set, device_file_dict

    case = load_case(args.case)
    devs = case_device_set(case, args.devices)
    rows = [("bank", b.bus, f"{b.min_steps}..{b.max_steps} x {b.step_mvar:g} MVAr") for b in devs.banks]
    rows += [("SVC", s.bus, f"{s.min_mvar:g}..{s.max_mvar:g} MVAr") for s in devs.svcs]
    print(f"{case.name}: device set {devs.name}, {len(devs.banks)} banks, {len(devs.svcs)} SVCs")
    print(format_table(["device", "bus", "range"], rows))
    if args.out:
        if Path(args.out).suffix != ".json":
            raise InputError("--out", "out", args.out, "device files are written as .json")
        with atomic_file(args.out) as fh:
            json.dump(device_file_dict(devs), fh, indent=1)
        print(f"written {args.out} (edit it and load it back with --devices {args.out})")
    return 0


def cmd_study(args: argparse.Namespace) -> int:
    """Run (or resume) a Monte Carlo study, then write its report from every case on disk."""
    from voltzone.orchestrator import report as R
    from voltzone.orchestrator import study as S

    models = tuple(m.strip() for m in args.models.split(",") if m.strip())
    cfg = S.StudyConfig(case=args.case, cases=args.cases, steps=args.steps, seed=args.seed, models=models,
                        zones=args.zones, jobs=args.jobs, out=args.out, time_limit_s=args.time_limit,
                        first_step_time_limit_s=args.first_time_limit, progress=not args.quiet)
    if not args.report_only:
        done = S.run_study(cfg)
        print(f"ran {done['ran']} cases ({done['failed']} failed) in {done['seconds']:.1f} s on {done['jobs']} "
              f"workers; {cfg.out}/cases holds every finished case")
    else:
        S.check(cfg)
    prep, _ = S.prepare_model(cfg, models[0])
    results = S.load_results(cfg.out, models, cfg.cases)
    if not results:
        raise InputError(cfg.out, "cases", None, "no finished cases to report on")
    meta = {"case": prep.case.name, "cases": cfg.cases, "steps": cfg.steps, "seed": cfg.seed, "zones": cfg.zones}
    specs = {m: S.MODELS[m] for m in results}
    ranked = {m for m, sp in specs.items() if sp.family == specs[models[0]].family}
    without_svc = {m for m, sp in specs.items() if sp.no_svc}
    kpis = R.write_report(cfg.out, prep.case.network, prep.weights, results, meta, ranked, without_svc)
    print(R.terminal_table(kpis))
    print(f"written {cfg.out}/report.md, {cfg.out}/kpis.json and figures")
    return 0


def _supervise_config(args: argparse.Namespace, log: str) -> object:
    from voltzone.orchestrator.supervisor import SuperviseConfig

    if args.deadline <= 0 or args.heartbeat <= 0 or args.heartbeat_timeout <= args.heartbeat:
        raise InputError("--deadline/--heartbeat", "timing", f"{args.deadline}/{args.heartbeat}/"
                         f"{args.heartbeat_timeout}", "need deadline > 0 and heartbeat timeout > heartbeat > 0")
    return SuperviseConfig(case=args.case, profile=args.profile, zones=args.zones, steps=args.steps,
                           method=args.method, devices=args.devices, weights=args.weights, deadline_s=args.deadline,
                           heartbeat_s=args.heartbeat, heartbeat_timeout_s=args.heartbeat_timeout, log=log,
                           progress=not args.quiet)


def cmd_supervise(args: argparse.Namespace) -> int:
    """Operate decentralized control step by step with the fail-safe; resumes from its decision log."""
    from dataclasses import replace

    from voltzone.agents.process import zoning_for
    from voltzone.control.devices import case_device_set
    from voltzone.orchestrator.supervisor import parse_faults, supervised_run

    cfg = replace(_supervise_config(args, args.log), pids_file=args.pids_file)
    case = load_case(cfg.case)
    zoning = zoning_for(case, case_device_set(case, cfg.devices), cfg.zones)
    steps = len(prepare(RunConfig(case=cfg.case, profile=cfg.profile, steps=cfg.steps, progress=False)).injections)
    faults = parse_faults(args.inject or "", case.network, [z.id for z in zoning.zones], steps)
    records = supervised_run(cfg, faults)
    print(f"{len(records)} steps in {cfg.log}")
    return 0


def cmd_faults(args: argparse.Namespace) -> int:
    from voltzone.orchestrator.fault_campaign import campaign, table_rows

    cfg = _supervise_config(args, "")
    specs = [s.strip() for s in (args.inject or "").split(",") if s.strip()]
    result = campaign(cfg, specs, args.out, progress=not args.quiet)
    headers, rows = table_rows(result)
    print(f"\n{result['case']}, {result['profile']}, {result['steps']} steps, {result['zones']} zones, "
          f"{result['method']}, deadline {result['deadline_s']:g} s:")
    print(format_table(headers, rows, floatfmt=".2f"))
    print(f"written {args.out}/faults.json and one decision log per run")
    return 0


def _add_supervise_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--case", default="south_norway16")
    p.add_argument("--profile", default="heavy")
    p.add_argument("--zones", default="3", help="number of zones or a zones.json")
    p.add_argument("--steps", type=_positive(int, "--steps"), help="run only the first N steps")
    p.add_argument("--method", default="exchange", choices=["independent", "exchange"])
    p.add_argument("--devices")
    p.add_argument("--weights")
    p.add_argument("--inject", help="comma-separated fault specs: " + "kill:ZONE@STEP, hang:ZONE@STEP, drop:RATE, "
                   "delay:MS, duplicate:RATE, reorder:RATE, corrupt:RATE, partition:ZONE@STEP-STEP, "
                   "solver-timeout:ZONE@STEP, line-out:LINE@STEP, kill-orchestrator@STEP (steps 1-based)")
    p.add_argument("--deadline", type=float, default=60.0, help="every step ends by then (s, default 60)")
    p.add_argument("--heartbeat", type=float, default=0.25, help="agent heartbeat period (s)")
    p.add_argument("--heartbeat-timeout", type=float, default=2.0, help="a zone silent this long is taken over (s)")
    p.add_argument("--quiet", action="store_true")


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

    p = sub.add_parser("run", help="simulate a controller over a load profile, verified by the plant flow")
    _add_run_options(p)
    p.add_argument("--controller", default="centralized", choices=CONTROLLERS)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("zones", help="partition a grid into weakly coupled voltage-control zones")
    p.add_argument("--case", default="south_norway16")
    p.add_argument("--k", type=_k_arg, default=3, help="number of zones, or 'auto' (default 3)")
    p.add_argument("--method", default="greedy", help="greedy (default), spectral or louvain")
    p.add_argument("--max-share", type=float, default=0.6, help="largest zone as a share of the buses (0.6)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--devices", help="device set of the case or a device file")
    p.add_argument("--profile", default="light", help="operating point for the sensitivities (profile step 1)")
    p.add_argument("--zones", help="load and check a zones.json instead of partitioning")
    p.add_argument("--out", help="write zones.json and zones.png into this folder")
    p.set_defaults(func=cmd_zones)

    p = sub.add_parser("compare", help="run several methods on the same steps and compare them")
    _add_run_options(p)
    p.add_argument("--zones", type=_positive(int, "--zones"), default=3, help="number of zones (default 3)")
    p.add_argument("--methods", default="centralized,independent,exchange,rule",
                   help="comma-separated: centralized, independent, exchange, rule, relax-round, none")
    p.add_argument("--transport", default="inprocess", choices=["inprocess", "zenoh"],
                   help="zone agents in this process, or one process each over Zenoh on 127.0.0.1")
    p.add_argument("--max-rounds", type=_positive(int, "--max-rounds"), default=DEFAULT_MAX_ROUNDS)
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("agents", help="launch one zone agent process per zone (each its own Zenoh peer)")
    p.add_argument("--case", default="south_norway16")
    p.add_argument("--zones", default="3", help="number of zones or a zones.json")
    p.add_argument("--run", required=True, help="run id shared with the orchestrator")
    p.add_argument("--method", default="exchange", choices=["independent", "exchange"])
    p.add_argument("--endpoint", action="append", help="the orchestrator's Zenoh endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--max-rounds", type=_positive(int, "--max-rounds"), default=DEFAULT_MAX_ROUNDS)
    p.add_argument("--devices")
    p.set_defaults(func=cmd_agents)

    p = sub.add_parser("agent", help="run one zone agent over Zenoh (started by hand or by the orchestrator)")
    p.add_argument("--case", default="south_norway16")
    p.add_argument("--zones", default="3", help="number of zones or a zones.json (the same in every agent)")
    p.add_argument("--zone", type=int, required=True, help="this agent's zone id")
    p.add_argument("--run", required=True, help="run id shared by the orchestrator and its agents")
    p.add_argument("--method", default="exchange", choices=["independent", "exchange"])
    p.add_argument("--connect", action="append", help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--listen", action="append", help="Zenoh endpoint to listen on")
    p.add_argument("--zenoh-config", help="a full Zenoh JSON5 config (routers, TLS, authentication)")
    p.add_argument("--max-rounds", type=_positive(int, "--max-rounds"), default=DEFAULT_MAX_ROUNDS)
    p.add_argument("--devices")
    p.add_argument("--weights")
    p.add_argument("--heartbeat", type=float, default=0.5, help="heartbeat period (s)")
    p.add_argument("--heartbeat-timeout", type=float, default=10.0, help="a zone silent this long is skipped (s)")
    p.add_argument("--net-faults", help="fault injection on this agent's messages, e.g. drop=0.2,delay=50")
    p.add_argument("--cut-dir", help="fault injection: cut off the bus while DIR/cut-ZONE exists")
    p.add_argument("--free-q", action="store_true", help="generators free-Q within their limits")
    p.set_defaults(func=cmd_agent)

    p = sub.add_parser("devices", help="a case's switchable banks and SVCs (default placement where it has none)")
    p.add_argument("--case", required=True)
    p.add_argument("--devices", help="a device set of the case or a device file (default: the case's first set, or "
                   "the default placement)")
    p.add_argument("--out", help="write the device set as a .json device file")
    p.set_defaults(func=cmd_devices)

    p = sub.add_parser("study", help="Monte Carlo study of several models (parallel, resumable) and its report")
    p.add_argument("--case", default="south_norway16")
    p.add_argument("--cases", type=_positive(int, "--cases"), default=100, help="random days per model (100)")
    p.add_argument("--steps", type=_positive(int, "--steps"), default=12, help="steps per day (12)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--models", default="centralized,centralized-nosvc,variant,exchange,independent,rule",
                   help="comma-separated: centralized, centralized-nosvc, variant, exchange, independent, "
                        "relax-round, rule, none")
    p.add_argument("--zones", type=_positive(int, "--zones"), default=3, help="zones of the decentralized models")
    p.add_argument("--jobs", type=int, default=0, help="worker processes (default: one per core)")
    p.add_argument("--out", default="out/study", help="study folder (a second run resumes it)")
    p.add_argument("--time-limit", type=float, help="solver time limit per step (s)")
    p.add_argument("--first-time-limit", type=float, help="solver time limit of the first step (s)")
    p.add_argument("--report-only", action="store_true", help="only (re)write the report from the cases on disk")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    p.set_defaults(func=cmd_study)

    p = sub.add_parser("supervise", help="operate decentralized control with the fail-safe (agent processes "
                       "over Zenoh), resumable from its append-only decision log")
    _add_supervise_options(p)
    p.add_argument("--log", default="out/decisions.jsonl", help="decision log (JSON lines; resumed if present)")
    p.add_argument("--pids-file", help="write the agents' process ids here")
    p.set_defaults(func=cmd_supervise)

    p = sub.add_parser("faults", help="fault-injection campaign: the supervised run without and with each fault")
    _add_supervise_options(p)
    p.add_argument("--out", default="out/faults", help="output folder (faults.json, decision logs)")
    p.set_defaults(func=cmd_faults)

    p = sub.add_parser("demo", help="the main job: heavy day, centralized MINLP vs rule controller")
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
