"""The ``voltzone`` command line: one argparse subcommand per job, each turning its options into
library calls.

Output paths are checked before any work (:mod:`voltzone.outputs`); any
:class:`~voltzone.errors.VoltzoneError` becomes a one-line message on stderr and exit code 2;
Ctrl-C becomes "voltzone: interrupted" and exit code 130, with nothing written as if complete.
"""

from __future__ import annotations

import argparse
import csv
import sys
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from voltzone import interrupts
from voltzone.agents.settings import COORDINATIONS, AgentSettings
from voltzone.control.formulation import DEFAULT_STABILITY_LIMIT
from voltzone.control.options import SolverOptions
from voltzone.errors import InputError, VoltzoneError
from voltzone.grid.cases import case_listing, load_case
from voltzone.grid.powerflow import run_pf
from voltzone.orchestrator import tables as T
from voltzone.orchestrator.runs import CONTROLLERS, METHODS, RunConfig, execute, fill_run, prepare, write_run
from voltzone.orchestrator.tables import bus_ranges, format_table, kpi_rows
from voltzone.outputs import REPLACE_HELP, atomic_dir, atomic_file, claim_dir, claim_file, first_line
from voltzone.zones.partition import METIS_FROM_BUSES

BUS_CSV_HEADER = ["bus", "name", "vm_pu", "v_kv", "va_deg", "p_mw", "q_mvar"]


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


START_LABEL = {"stored": "case's stored voltages", "given": "given voltages",
               "dc": "DC start (the stored start diverged)"}


def cmd_pf(args: argparse.Namespace) -> int:
    if args.csv:
        claim_file("--csv", args.csv, lambda p: first_line(p) == ",".join(BUS_CSV_HEADER), "a voltzone bus table")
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
    print(f"AC power flow: {title}: converged in {res.iterations} iterations "
          f"from the {START_LABEL[res.start]}")
    print(format_table(BUS_CSV_HEADER, bus_rows))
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
            w.writerow(BUS_CSV_HEADER)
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
        start=args.start,
        path=args.path,
    )


SUMMARY_ROWS = [
    ("objective of the decisions (sum)", "objective", ".4f"),
    (T.GRID_OBJECTIVE, "grid_objective", ".4f"),
    ("study objective at the plant (sum)", "study_objective", ".4f"),
    (T.VIOLATIONS.format(t=0.1), "violations_above_0.1_kv", "d"),
    (T.VIOLATIONS.format(t=0.05), "violations_above_0.05_kv", "d"),
    (T.VIOLATIONS.format(t=0.01), "violations_above_0.01_kv", "d"),
    ("largest violation (kV)", "max_violation_kv", ".3f"),
    (T.SWITCHINGS, "switches", "d"),
    (T.SVC_USE, "svc_mvar_abs", ".1f"),
    (T.LOSSES, "losses_mw", ".1f"),
    (T.PLANT_FAILURES, "plant_failures", "d"),
    ("optimiser-plant |dV| max (pu)", "max_opt_plant_dv_pu", ".2g"),
    ("optimiser-plant |dQsvc| max (MVAr)", "max_svc_dev_mvar", ".2g"),
    ("largest gap to the step's bound (%)", "gap_to_bound_pct_max", ".3g"),
    ("time total (s)", "seconds_total", ".2f"),
    ("time median per step (s)", "seconds_median", ".2f"),
]


def summary_table(columns: dict[str, dict]) -> str:
    """KPI rows, one column per run."""
    rows = kpi_rows(SUMMARY_ROWS, list(columns.values()))
    rows.append(T.counts_row("statuses", "statuses", list(columns.values())))
    return format_table(["KPI", *columns], rows) + T.failure_note(columns.values())


def cmd_run(args: argparse.Namespace) -> int:
    if args.out:
        claim_dir("--out", args.out, "run")
    cfg = _run_config(args, args.controller)
    prep = prepare(cfg)
    records, summary = execute(cfg, prep)
    print(summary_table({cfg.controller: summary}))
    if cfg.out:
        write_run(cfg.out, cfg, prep, records, summary, figures=args.figures)
        print(f"results written to {cfg.out}/ (steps.csv, summary.json{', figures' if args.figures else ''})")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    """The main job: the heavy day with the centralized MINLP and with the rule controller, side by side."""
    claim_dir("--out", args.out, "demo")
    columns = {}
    with atomic_dir(args.out, "demo") as tmp:
        for controller in ("centralized", "rule"):
            cfg = RunConfig(case="south_norway16", profile="heavy", controller=controller, steps=args.steps,
                            progress=not args.quiet)
            prep = prepare(cfg)
            records, summary = execute(cfg, prep)
            fill_run(tmp / controller, cfg, prep, records, summary)
            columns[controller] = summary
    print(f"\nsouth_norway16, heavy profile, {len(records)} steps (results in {args.out}/):")
    print(summary_table(columns))
    return 0


def _add_run_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--case", default="south_norway16", help="case name (see `voltzone cases`) or a .m/.json file")
    p.add_argument("--profile", default="heavy",
                   help="load profile of the case; a case without it falls back to its own main profile")
    p.add_argument("--start", type=_positive(int, "--start"), default=1, help="profile step to begin at (1-based)")
    p.add_argument("--steps", type=_positive(int, "--steps"), help="run only N steps (default: to the profile's end)")
    p.add_argument("--solver", default="bonmin", choices=SolverOptions.MINLP_SOLVERS, help="MINLP backend")
    p.add_argument("--path", default="auto", choices=SolverOptions.PATHS,
                   help="centralized path: descent (relaxation, rounding, descent over single and swap "
                   "moves), tree (BONMIN's branch and bound from bounding points), auto (default: "
                   "the tree on the study's own cases, the descent on every other)")
    p.add_argument("--devices", help="device set of the case or a .json/.toml device file "
                   "(default: the case's first set, or the default placement)")
    p.add_argument("--no-svc", action="store_true", help="drop the SVCs from the device set")
    _add_free_q(p)
    p.add_argument("--weights", help="objective weight overrides, e.g. w_loss=0,w_flat=0 (the study's objective)")
    p.add_argument("--time-limit", type=_positive(float, "--time-limit"),
                   help="solver time limit per step, s (default: the case's)")
    p.add_argument("--first-time-limit", type=_positive(float, "--first-time-limit"),
                   help="solver time limit of the first step, s (default: the case's)")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    p.add_argument("--stability-limit", type=_limit, default=DEFAULT_STABILITY_LIMIT,
                   help="voltage-stability constraint: largest dV/dQ response, pu/pu, or 'off'")


def _k_arg(text: str) -> int | str:
    if text == "auto":
        return "auto"
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--k={text!r}: an integer or 'auto'") from None


def _zones_arg(text: str) -> str:
    if text.isdigit() or Path(text).suffix == ".json":
        return text
    raise argparse.ArgumentTypeError(f"--zones={text!r}: a number of zones or a zones.json file")


def cmd_zones(args: argparse.Namespace) -> int:
    from voltzone.control.placement import controlled_case
    from voltzone.zones.figure import zones_figure
    from voltzone.zones.model import load_zones, make_zones, operating_point, write_zones

    if args.out:
        claim_dir("--out", args.out, "zones")
    case, devices = controlled_case(load_case(args.case), args.devices, free_q=args.free_q)
    coupling, point = operating_point(case, devices, args.profile)
    if args.zones:
        zoning = load_zones(args.zones, case.network, devices, coupling, point)
    else:
        zoning = make_zones(case.network, devices, args.k, method=args.method, max_share=args.max_share,
                            seed=args.seed, coupling=coupling)
        zoning = replace(zoning, operating_point=point)
    rows = [(z.id, len(z.buses), bus_ranges(z.buses), len(z.banks), len(z.svcs), len(z.boundary_buses),
             "-" if z.neighbour_control is None else f"{z.neighbour_control:.2f}",
             " ".join(map(str, z.tie_lines)) or "-") for z in zoning.zones]
    print(f"{case.name}: {len(zoning.zones)} zones ({zoning.method}, seed {zoning.seed}), "
          f"coupling index {zoning.coupling_index:.4f}, sensitivities at {point}")
    print(format_table(["zone", "buses", "bus ids", "banks", "svcs", "boundary", "nbr/own", "tie lines"], rows))
    _warn_poor_cuts(zoning)
    if args.out:
        with atomic_dir(args.out, "zones") as tmp:
            write_zones(zoning, tmp / "zones.json")
            zones_figure(case.network, zoning, tmp / "zones.png", seed=args.seed)
        print(f"written {args.out}/zones.json and {args.out}/zones.png")
    return 0


def _warn_poor_cuts(zoning) -> None:
    """A warning line on stderr for each zone that is a poor cut for ``exchange`` (docs/decentralized.md)."""
    for line in zoning.poor_cuts() if zoning is not None else ():
        print(f"voltzone: warning: {line}", file=sys.stderr)


def _deployment(args: argparse.Namespace):
    from voltzone.agents.process import Deployment

    return Deployment(run=args.run, listen=tuple(args.listen or ()), external=args.agents == "external",
                      wait_s=args.wait, connect=tuple(args.connect or ()), pki=args.pki,
                      launch_prefix=args.launch_prefix or "")


def cmd_compare(args: argparse.Namespace) -> int:
    from voltzone.orchestrator import compare as C

    if args.out:
        claim_dir("--out", args.out, "compare")
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    if args.transport == "inprocess" and (args.run or args.listen or args.agents == "external"):
        raise InputError("--transport", "transport", "inprocess", "--run, --listen and --agents need --transport zenoh")
    deployment = _deployment(args)
    deployment.resolve()  # bad endpoints are refused before any work
    cfg = _run_config(args, "centralized")
    prep = prepare(cfg)
    out = C.compare(cfg, prep, methods, args.zones, args.transport, args.max_rounds, deployment, args.last_resort)
    zones = len(out.zoning.zones) if out.zoning else args.zones
    print(f"\n{prep.case.name}, {prep.profile}, {len(prep.injections)} steps, {zones} zones:")
    print(out.table())
    _warn_poor_cuts(out.zoning)
    if args.out:
        C.write(args.out, cfg, prep, out, figures=args.figures)
        print(f"written {args.out}/compare.json and, per method, steps.csv, summary.json"
              + (" and figures" if args.figures else ""))
    return 0


def cmd_agents(args: argparse.Namespace) -> int:
    """One agent process per zone, kept until they stop (the orchestrator's ``stop``) or Ctrl-C."""
    from voltzone.agents.process import AgentConfig, launch, terminate
    from voltzone.control.placement import controlled_case
    from voltzone.zones.model import zoning_for

    case, devices = controlled_case(load_case(args.case), args.devices, no_svc=args.no_svc, free_q=args.free_q)
    zoning = zoning_for(case, devices, args.zones)
    cfg = AgentConfig(connect=tuple(args.endpoint or ()), **_agent_fields(args))
    for z in zoning.zones:  # every identity is checked before any agent starts
        replace(cfg, zone=z.id).credentials()
    procs = launch(cfg, [z.id for z in zoning.zones])
    print(f"started {len(procs)} agents (pids {' '.join(str(p.pid) for p in procs)}) for run {args.run}",
          flush=True)
    try:
        for p in procs:
            p.wait()
    finally:
        terminate(procs)
    return 0


def cmd_agent(args: argparse.Namespace) -> int:
    from voltzone.agents.process import AgentConfig, run_agent

    fields = {**_agent_fields(args), "zone": args.zone}
    cfg = AgentConfig(connect=tuple(args.connect or ()), listen=tuple(args.listen or ()),
                      zenoh_config=args.zenoh_config, net_faults=args.net_faults or "", cut_dir=args.cut_dir,
                      connect_timeout_s=args.connect_timeout, identity=args.identity, **fields)
    cfg.credentials()
    return run_agent(cfg)


def _agent_fields(args: argparse.Namespace) -> dict:
    """The AgentConfig fields shared by ``agent`` and ``agents``; the settings file is read here, so a
    bad one is refused before any agent starts."""
    if args.settings:
        from voltzone.settings import Settings

        Settings.load(args.settings)
    if args.heartbeat_timeout <= args.heartbeat:
        raise InputError("--heartbeat-timeout", "heartbeat_timeout", args.heartbeat_timeout,
                         f"must exceed --heartbeat {args.heartbeat:g}")
    return {"case": args.case, "zones": args.zones, "zone": -1, "run": args.run, "settings": args.settings,
            "method": args.method, "max_rounds": args.max_rounds, "heartbeat_s": args.heartbeat,
            "heartbeat_timeout_s": args.heartbeat_timeout, "weights": args.weights, "devices": args.devices,
            "no_svc": args.no_svc, "free_q": args.free_q, "pki": args.pki}


def cmd_explain(args: argparse.Namespace) -> int:
    from voltzone.orchestrator.explain import explain_text

    print("\n".join(explain_text(args.dir, args.step, args.method)))
    return 0


def cmd_console(args: argparse.Namespace) -> int:
    from voltzone.agents.process import RUN_ID
    from voltzone.orchestrator.console import BusOptions, check_port, open_source, serve

    if args.run_id is not None and not RUN_ID.match(args.run_id):
        raise InputError("--run-id", "run", args.run_id, "letters, digits, '-' and '_' only")
    check_port(args.host, args.port)
    bus = BusOptions(zones=args.zones, pki=args.pki, identity=args.identity, run_id=args.run_id)
    source = open_source(args.run, args.study, args.live, args.case, bus)
    return serve(source, args.host, args.port, args.zones)


def cmd_router(args: argparse.Namespace) -> int:
    from voltzone.bus.router import RouterConfig, serve

    cfg = RouterConfig(listen=tuple(args.listen), connect=tuple(args.connect or ()), pki=args.pki,
                       identity=args.identity)
    cfg.settings().check()
    return serve(cfg)


def cmd_pki(args: argparse.Namespace) -> int:
    from voltzone.bus import pki

    if args.action == "init":
        if args.names:
            raise InputError("pki init", "names", " ".join(args.names), "init takes only the folder")
        path = pki.init(args.dir, **({"days": args.days} if args.days else {}))
        print(f"CA written: {path} (its key {Path(args.dir) / pki.CA_KEY} stays here: issue certificates on this "
              "host, copy ca.pem and the certificates to every host)")
        return 0
    if not args.names:
        raise InputError("pki issue", "names", "", "name at least one identity (orchestrator, zoneN, router...)")
    hosts = tuple(args.host) if args.host else pki.DEFAULT_HOSTS
    paths = pki.issue(args.dir, args.names, hosts, **({"days": args.days} if args.days else {}))
    for p in paths:
        print(f"issued {p} and its key {p.with_suffix('.key')} (TLS hosts: {', '.join(hosts)})")
    return 0


def _is_device_file(path: Path) -> bool:
    import json

    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and "banks" in doc and "svcs" in doc


def cmd_devices(args: argparse.Namespace) -> int:
    """Show a case's device set (its own, or the default placement) and write it as a device file."""
    import json

    from voltzone.control.devices import device_file_dict
    from voltzone.control.placement import case_device_set

    if args.out:
        if Path(args.out).suffix != ".json":
            raise InputError("--out", "out", args.out, "device files are written as .json")
        claim_file("--out", args.out, _is_device_file, "a voltzone device file")
    case = load_case(args.case)
    devs = case_device_set(case, args.devices)
    rows = [("bank", b.bus, f"{b.min_steps}..{b.max_steps} x {b.step_mvar:g} MVAr") for b in devs.banks]
    rows += [("SVC", s.bus, f"{s.min_mvar:g}..{s.max_mvar:g} MVAr") for s in devs.svcs]
    print(f"{case.name}: device set {devs.name}, {len(devs.banks)} banks, {len(devs.svcs)} SVCs")
    print(format_table(["device", "bus", "range"], rows))
    if args.out:
        with atomic_file(args.out) as fh:
            json.dump(device_file_dict(devs), fh, indent=1)
        print(f"written {args.out} (edit it and load it back with --devices {args.out})")
    return 0


def cmd_study(args: argparse.Namespace) -> int:
    """Run (or resume) a Monte Carlo study, then write its report from every case on disk."""
    from voltzone.orchestrator import report as R
    from voltzone.orchestrator import study as S

    if args.report_only:  # the study's own configuration, whatever else the command line says
        cfg = S.stored_config(args.out, progress=not args.quiet)
        models = cfg.models
        S.check(cfg)
    else:
        models = S.parse_models(args.models)
        cfg = S.StudyConfig(case=args.case, cases=args.cases, steps=args.steps, seed=args.seed, models=models,
                            zones=args.zones, jobs=args.jobs, out=args.out, time_limit_s=args.time_limit,
                            first_step_time_limit_s=args.first_time_limit, progress=not args.quiet,
                            scheduler=args.scheduler)
        S.check(cfg)
        done = S.run_study(cfg)
        print(f"ran {done['ran']} cases ({done['failed']} failed) in {done['seconds']:.1f} s on {done['jobs']} "
              f"workers; {cfg.out}/cases holds every finished case")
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
                           method=args.method, max_rounds=args.max_rounds, devices=args.devices,
                           weights=args.weights, deadline_s=args.deadline, heartbeat_s=args.heartbeat,
                           heartbeat_timeout_s=args.heartbeat_timeout, log=log,
                           progress=not args.quiet, deployment=_deployment(args), last_resort=args.last_resort)


def cmd_supervise(args: argparse.Namespace) -> int:
    """Operate decentralized control step by step with the fail-safe; resumes from its decision log."""
    from voltzone.control.placement import controlled_case
    from voltzone.orchestrator.decision_log import claim_log
    from voltzone.orchestrator.supervisor import parse_faults, supervised_run
    from voltzone.zones.model import zoning_for

    claim_log("--log", args.log)
    if args.pids_file:
        claim_file("--pids-file", args.pids_file, lambda p: first_line(p).replace(" ", "").isdigit(),
                   "a voltzone pids file")
    cfg = replace(_supervise_config(args, args.log), pids_file=args.pids_file)
    cfg.deployment.resolve()
    case, devices = controlled_case(load_case(cfg.case), cfg.devices)
    zoning = zoning_for(case, devices, cfg.zones)
    steps = len(prepare(RunConfig(case=cfg.case, profile=cfg.profile, steps=cfg.steps, progress=False)).injections)
    faults = parse_faults(args.inject or "", case.network, [z.id for z in zoning.zones], steps)
    records = supervised_run(cfg, faults)
    print(f"{len(records)} steps in {cfg.log}")
    return 0


def cmd_faults(args: argparse.Namespace) -> int:
    from voltzone.orchestrator.fault_campaign import campaign, table_rows

    claim_dir("--out", args.out, "faults")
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
    p.add_argument("--case", default="south_norway16", help="case name or .m/.json file")
    p.add_argument("--profile", default="heavy", help="load profile of the case")
    p.add_argument("--zones", type=_zones_arg, default="3", help="number of zones or a zones.json")
    p.add_argument("--steps", type=_positive(int, "--steps"), help="run only the first N steps (default: all)")
    p.add_argument("--devices", help="device set of the case or a device file")
    p.add_argument("--weights", help="objective weight overrides, e.g. w_loss=0")
    p.add_argument("--inject", help="comma-separated fault specs: " + "kill:ZONE@STEP, hang:ZONE@STEP, drop:RATE, "
                   "delay:MS, duplicate:RATE, reorder:RATE, corrupt:RATE, partition:ZONE@STEP-STEP, "
                   "solver-timeout:ZONE@STEP, line-out:LINE@STEP, kill-orchestrator@STEP (steps 1-based); "
                   "voltzone faults also takes n-1[@STEP]: every single line outage that islands nothing")
    p.add_argument("--deadline", type=float, default=60.0, help="every step ends by then, s")
    p.add_argument("--last-resort", action=argparse.BooleanOptionalAction, default=True,
                   help="a step the zones stop before they agree, agree on steps whose flow has no solution, "
                        "or agree only on fixed candidates (none of their integer passes), is decided by the "
                        "centralized controller (on the tripped grid while lines are out); the "
                        "step record says so and why (default: on; --no-last-resort: the automatics' safety "
                        "check only)")
    _add_agent_settings(p, "a zone silent this long is taken over")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    _add_deployment_options(p)


def _add_deployment_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", help="run id shared with the agents (default: a random one)")
    p.add_argument("--listen", action="append",
                   help="Zenoh endpoint this orchestrator listens on, e.g. tcp/0.0.0.0:7447 "
                        "(default: a free port on 127.0.0.1)")
    p.add_argument("--connect", action="append",
                   help="a Zenoh router to go through (voltzone router), e.g. tls/ROUTER:7447: this orchestrator "
                        "and the agents it launches connect to it (then it listens only on --listen)")
    _add_pki(p, "the orchestrator's identity is 'orchestrator', each launched agent's 'zoneN'")
    p.add_argument("--launch-prefix", help="a command each launched agent runs under, {zone} its zone id, e.g. "
                   "'ip netns exec site{zone}' (it must exec the agent, keeping its process id)")
    p.add_argument("--agents", default="launch", choices=["launch", "external"],
                   help="launch one agent process per zone here, or wait for agents started elsewhere "
                        "(`voltzone agents --run RUN --endpoint ...`)")
    p.add_argument("--wait", type=_positive(float, "--wait"), default=120.0,
                   help="how long to wait for every zone's agent, s (for agents launched here: that long per agent "
                        "a core builds in turn, from the last one that showed up, while their processes run)")


def _add_pki(p: argparse.ArgumentParser, who: str) -> None:
    p.add_argument("--pki", help=f"a PKI folder (voltzone pki): mutual TLS on every link (tls/ endpoints) and every "
                   f"record signed by its sender and checked; {who}")


def _add_free_q(p: argparse.ArgumentParser) -> None:
    p.add_argument("--free-q", action=argparse.BooleanOptionalAction, default=None,
                   help="generators' voltage set points are decisions within their reactive limits "
                   "(default: yes, except on the study's own cases; --no-free-q keeps them fixed)")


def _agent_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--case", default="south_norway16", help="case name or .m/.json file")
    p.add_argument("--zones", type=_zones_arg, default="3",
                   help="number of zones or a zones.json (the same as the orchestrator's)")
    p.add_argument("--run", required=True, help="run id shared with the orchestrator")
    p.add_argument("--settings", help="a settings JSON file (as the orchestrator writes it); without one the "
                   "case's weights and solver options and the options below; the orchestrator's step messages "
                   "bring its settings either way")
    _add_agent_settings(p)
    p.add_argument("--weights", help="objective weight overrides, e.g. w_loss=0")
    p.add_argument("--devices", help="device set of the case or a device file")
    p.add_argument("--no-svc", action="store_true", help="drop the SVCs from the device set")
    _add_free_q(p)
    _add_pki(p, "an agent's identity is 'zoneN' (its zone)")


def _add_agent_settings(p: argparse.ArgumentParser, heartbeat_help: str = "a zone silent this long is skipped") -> None:
    """The agent settings a command line sets; defaults are :class:`AgentSettings`'."""
    p.add_argument("--method", default=AgentSettings.method, choices=COORDINATIONS, help="coordination")
    p.add_argument("--max-rounds", type=_positive(int, "--max-rounds"), default=AgentSettings.max_rounds,
                   help="coordination rounds per step at most")
    p.add_argument("--heartbeat", type=_positive(float, "--heartbeat"), default=AgentSettings.heartbeat_s,
                   help="agent heartbeat period, s")
    p.add_argument("--heartbeat-timeout", type=_positive(float, "--heartbeat-timeout"),
                   default=AgentSettings.heartbeat_timeout_s, help=f"{heartbeat_help}, s")


class _Help(argparse.HelpFormatter):
    """Shows every option's default where it has one (not for flags, nor where the help names it)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if action.default in (None, False, argparse.SUPPRESS) or "default" in text or not action.option_strings:
            return text
        return f"{text} (default: %(default)s)"


def _sub(sub, name: str, help_text: str, func) -> argparse.ArgumentParser:
    p = sub.add_parser(name, help=help_text, description=help_text, formatter_class=_Help)
    p.set_defaults(func=func)
    return p


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="voltzone", description="Optimal voltage control of transmission grids.")
    parser.add_argument("--version", action="version", version=f"voltzone {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    _sub(sub, "cases", "list built-in and bundled cases", cmd_cases)
    for add in (_grid_parsers, _run_parsers, _agent_parsers, _operation_parsers):
        add(sub)
    return parser


def _grid_parsers(sub) -> None:
    """pf, zones, devices: the grid and what it holds."""
    p = _sub(sub, "pf", "run an AC power flow and print bus voltages, flows and losses", cmd_pf)
    p.add_argument("--case", default="south_norway16", help="case name (see `voltzone cases`) or a .m/.json file")
    p.add_argument("--profile", help="load profile of the case (e.g. light, heavy; default: the case's own "
                   "injections)")
    p.add_argument("--step", type=int, help="profile step, 1-based (default 1)")
    p.add_argument("--csv", help="also write the bus table to this CSV file (an earlier voltzone bus table there "
                   "is replaced; any other file is refused)")

    p = _sub(sub, "zones", "partition a grid into weakly coupled voltage-control zones", cmd_zones)
    p.add_argument("--case", default="south_norway16", help="case name or .m/.json file")
    p.add_argument("--k", type=_k_arg, default=3, help="number of zones, or 'auto' (Louvain chooses)")
    p.add_argument("--method", help="greedy, spectral, louvain or metis (default: greedy; metis from "
                   f"{METIS_FROM_BUSES} buses on)")
    p.add_argument("--max-share", type=float, default=0.6, help="largest zone as a share of the buses")
    p.add_argument("--seed", type=int, default=0, help="seed of the randomised methods")
    p.add_argument("--devices", help="device set of the case or a device file")
    p.add_argument("--profile", help="operating point of the sensitivities: step 1 of this profile (default: "
                   "'light' where the case has it, else its first profile; the base case or B'' where the "
                   "power flow does not converge)")
    p.add_argument("--zones", type=_zones_arg, help="load and check a zones.json instead of partitioning")
    _add_free_q(p)
    p.add_argument("--out", help=f"write zones.json and zones.png into this folder ({REPLACE_HELP})")

    p = _sub(sub, "devices", "a case's switchable banks and SVCs (default placement where it has none)",
             cmd_devices)
    p.add_argument("--case", default="south_norway16", help="case name or .m/.json file")
    p.add_argument("--devices", help="a device set of the case or a device file (default: the case's first set, "
                   "or the default placement)")
    p.add_argument("--out", help="write the device set as a .json device file (an earlier voltzone device file "
                   "there is replaced; any other file is refused)")


NO_FIGURES_HELP = ("with --out: the records only, no PNG figures (scripted runs: on a small grid the figures "
                   "take longer than the steps)")


def _run_parsers(sub) -> None:
    """run, compare, study, demo: simulations verified by the plant."""
    p = _sub(sub, "run", "simulate a controller over a load profile, verified by the plant flow", cmd_run)
    _add_run_options(p)
    p.add_argument("--controller", default="centralized", choices=CONTROLLERS, help="what decides the steps")
    p.add_argument("--out", help=f"write steps.csv, summary.json and figures into this folder ({REPLACE_HELP})")
    p.add_argument("--no-figures", dest="figures", action="store_false", help=NO_FIGURES_HELP)

    p = _sub(sub, "compare", "run several methods on the same steps and compare them", cmd_compare)
    _add_run_options(p)
    p.add_argument("--zones", type=_zones_arg, default="3", help="number of zones or a zones.json")
    p.add_argument("--methods", default="centralized,independent,exchange,rule",
                   help=f"comma-separated: {', '.join(METHODS)}")
    p.add_argument("--transport", default="inprocess", choices=["inprocess", "zenoh"],
                   help="zone agents in this process, or one process each over Zenoh")
    p.add_argument("--max-rounds", type=_positive(int, "--max-rounds"), default=AgentSettings.max_rounds,
                   help="coordination rounds per step at most")
    p.add_argument("--last-resort", action="store_true",
                   help="a step the zones stop before they agree (round cap or deadline), or agree only on fixed "
                        "candidates (none of their integer passes), is decided by the centralized controller; "
                        "the step record says so and why")
    p.add_argument("--out", help="write compare.json and, per method, steps.csv, summary.json and figures into "
                   f"this folder ({REPLACE_HELP})")
    p.add_argument("--no-figures", dest="figures", action="store_false", help=NO_FIGURES_HELP)
    _add_deployment_options(p)

    _study_parser(_sub(sub, "study", "Monte Carlo study of several models (parallel, resumable) and its report",
                       cmd_study))

    p = _sub(sub, "explain", "why each switching and SVC move of a step was made (measured in the plant)",
             cmd_explain)
    p.add_argument("dir", help="a run folder (voltzone run --out), a compare folder or a decision log")
    p.add_argument("--step", type=_positive(int, "--step"), required=True, help="the step, 1-based")
    p.add_argument("--method", help="in a compare folder: only this method's run")

    p = _sub(sub, "console", "the operator console in a browser: the grid, its zones, every decision and why",
             cmd_console)
    p.add_argument("--run", help="a run or compare folder, or a decision log: replay it")
    p.add_argument("--study", help="a Monte Carlo study folder: browse its cases")
    p.add_argument("--live", help="follow a running voltzone supervise: its decision log (LOG), or its bus "
                   "(a Zenoh ENDPOINT such as tls/HOST:7447: the step records and the agents' health as they are "
                   "heard)")
    p.add_argument("--case", help="the grid (default: the run's own, else south_norway16)")
    p.add_argument("--zones", type=_zones_arg, default="3", help="zones to colour: a number or a zones.json")
    _add_pki(p, "with --live ENDPOINT the console reads the bus as --identity")
    p.add_argument("--identity", default="observer", help="with --live ENDPOINT and --pki: the console's identity, "
                   "a read-only observer... one (default: observer)")
    p.add_argument("--run-id", help="with --live ENDPOINT: the run to follow (default: the first one heard)")
    p.add_argument("--host", default="127.0.0.1", help="address to serve on")
    p.add_argument("--port", type=int, default=8750, help="port to serve on")

    p = _sub(sub, "demo", "the main job: heavy day, centralized MINLP vs rule controller", cmd_demo)
    p.add_argument("--out", default="out/demo", help=f"output folder ({REPLACE_HELP})")
    p.add_argument("--steps", type=_positive(int, "--steps"), help="run only N steps (default: the whole day, 12)")
    p.add_argument("--quiet", action="store_true", help="no progress display")


def _agent_parsers(sub) -> None:
    """agents, agent: zone agents over Zenoh."""
    p = _sub(sub, "agents", "launch one zone agent process per zone (each its own Zenoh peer)", cmd_agents)
    _agent_options(p)
    p.add_argument("--endpoint", action="append", help="the orchestrator's Zenoh endpoint, e.g. tcp/HOST:7447")

    p = _sub(sub, "agent", "run one zone agent over Zenoh (started by hand or by the orchestrator)", cmd_agent)
    _agent_options(p)
    p.add_argument("--zone", type=int, required=True, help="this agent's zone id")
    p.add_argument("--connect", action="append", help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--listen", action="append", help="Zenoh endpoint to listen on")
    p.add_argument("--zenoh-config", help="a full Zenoh JSON5 config (routers, TLS, authentication)")
    p.add_argument("--connect-timeout", type=_positive(float, "--connect-timeout"), default=30.0,
                   help="say which endpoints cannot be reached after this long, s (the agent keeps trying)")
    p.add_argument("--net-faults", help="fault injection on this agent's messages, e.g. drop=0.2,delay=50")
    p.add_argument("--cut-dir", help="fault injection: cut off the bus while DIR/cut-ZONE exists")
    p.add_argument("--identity", help="this agent's identity in --pki (default: zoneN of its zone)")

    p = _sub(sub, "router", "run a site's Zenoh router (mutual TLS and access control with --pki)", cmd_router)
    p.add_argument("--listen", action="append", required=True, help="endpoint to listen on, e.g. tls/0.0.0.0:7447")
    p.add_argument("--connect", action="append", help="the router of another site, e.g. tls/SITE2:7447")
    p.add_argument("--pki", help="a PKI folder (voltzone pki): mutual TLS on every link, access control by identity")
    p.add_argument("--identity", default="router", help="the router's identity in --pki")

    p = _sub(sub, "pki", "identities of a deployment: a CA, and a key and certificate per process", cmd_pki)
    p.add_argument("action", choices=["init", "issue"], help="init: create the CA; issue: certificates for NAMEs")
    p.add_argument("dir", help="the PKI folder")
    p.add_argument("names", nargs="*", help="issue: identities (orchestrator, zoneN, router..., observer...)")
    p.add_argument("--host", action="append", help="issue: host name or IP address the certificates are valid "
                   "for in TLS (repeatable; default: localhost and 127.0.0.1)")
    p.add_argument("--days", type=_positive(int, "--days"), help="validity, days (default: CA 3650, others 365)")



def _operation_parsers(sub) -> None:
    """supervise, faults: operation with the fail-safe."""
    p = _sub(sub, "supervise", "operate decentralized control with the fail-safe (agent processes over Zenoh), "
             "resumable from its append-only decision log", cmd_supervise)
    _add_supervise_options(p)
    p.add_argument("--log", default="out/decisions.jsonl",
                   help="decision log, JSON lines (resumed if present; any other existing file is refused)")
    p.add_argument("--pids-file", help="write the agents' process ids here")

    p = _sub(sub, "faults", "fault-injection campaign: the supervised run without and with each fault", cmd_faults)
    _add_supervise_options(p)
    p.add_argument("--out", default="out/faults",
                   help=f"faults.json and one decision log per run: output folder ({REPLACE_HELP})")


def _study_parser(p: argparse.ArgumentParser) -> None:
    from voltzone.orchestrator.study import DEFAULT_MODELS, MODELS

    p.add_argument("--case", default="south_norway16", help="case name or .m/.json file (needs load profiles)")
    p.add_argument("--cases", type=_positive(int, "--cases"), default=100, help="random days per model")
    p.add_argument("--steps", type=_positive(int, "--steps"), default=12, help="steps per day")
    p.add_argument("--seed", type=int, default=1, help="seed of the scenarios (case k of seed s is always the same)")
    p.add_argument("--models", default=",".join(DEFAULT_MODELS),
                   help=f"comma-separated, or 'all' ({', '.join(MODELS)})")
    p.add_argument("--zones", type=_positive(int, "--zones"), default=3, help="zones of the decentralized models")
    p.add_argument("--jobs", type=int, default=0, help="worker processes (0: one per core)")
    p.add_argument("--scheduler", help="run the cases on a Dask distributed cluster, e.g. tcp://HOST:8786 "
                   "(its workers need voltzone installed, not this machine's files); default: local processes")
    p.add_argument("--out", default="out/study", help="study folder (a second run resumes it; a folder that holds "
                   "anything else is refused)")
    p.add_argument("--time-limit", type=_positive(float, "--time-limit"), help="solver time limit per step, s")
    p.add_argument("--first-time-limit", type=_positive(float, "--first-time-limit"),
                   help="solver time limit of the first step, s")
    p.add_argument("--report-only", action="store_true",
                   help="only (re)write the report from the cases on disk (the study's own settings are used)")
    p.add_argument("--quiet", action="store_true", help="no progress display")


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("voltzone")
    except PackageNotFoundError:
        return "unknown (not installed)"


def main(argv: Sequence[str] | None = None) -> int:
    interrupts.install()
    try:
        np.set_printoptions(suppress=True)
        parser = build_parser()
        args = parser.parse_args(argv)
        return int(args.func(args))
    except KeyboardInterrupt:
        print("voltzone: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        # A Ctrl-C raised inside a native callback (casadi's DM.__array__) comes out as another
        # error (SystemError "returned a result with an exception set"): once one was received,
        # every error is the interrupt.
        if interrupts.requested():
            print("voltzone: interrupted", file=sys.stderr)
            return 130
        if isinstance(exc, VoltzoneError):
            print(f"voltzone: error: {exc}", file=sys.stderr)
            return 2
        if isinstance(exc, BrokenPipeError):  # output piped into e.g. `head`
            sys.stderr.close()
            return 0
        raise


if __name__ == "__main__":
    sys.exit(main())
