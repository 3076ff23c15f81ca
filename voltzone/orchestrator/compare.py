"""``voltzone compare``: every method on the same steps, verified by the plant, side by side."""

from __future__ import annotations

import json
import statistics
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path

from voltzone.agents.process import AgentConfig, Deployment, launch, terminate
from voltzone.agents.settings import COORDINATIONS, DEFAULT_MAX_ROUNDS, AgentSettings
from voltzone.bus.transport import ZenohTransport
from voltzone.control.controllers import Controller
from voltzone.errors import InputError
from voltzone.orchestrator import tables as T
from voltzone.orchestrator.decentralized import DecentralizedController, in_process
from voltzone.orchestrator.runs import METHODS, Prepared, RunConfig, centralized_on, fill_run, make_controller, meta
from voltzone.orchestrator.simulate import StepRecord, simulate, summarize
from voltzone.orchestrator.tables import format_table, kpi_rows
from voltzone.outputs import atomic_dir
from voltzone.zones.model import Zoning, write_zones, zoning_for


def zoning_of(prep: Prepared, zones: int | str, max_share: float = 0.6) -> Zoning:
    """The zoning every process computes the same way (see :func:`voltzone.zones.model.zoning_for`)."""
    return zoning_for(prep.case, prep.devices, str(zones), max_share)


@contextmanager
def controller_for(method: str, prep: Prepared, zoning: Zoning, transport: str, cfg: RunConfig,
                   max_rounds: int, deployment: Deployment | None = None,
                   agent: AgentSettings | None = None, last_resort: bool = False) -> Iterator[Controller]:
    """The controller of ``method``; decentralized ones with their agents (in process, or one
    process each over Zenoh, launched here or, with ``deployment.external``, started elsewhere),
    stopped when the block ends; ``agent``: the agents' settings (default: the defaults);
    ``last_resort``: the centralized controller decides a step the zones did not agree on."""
    net = prep.case.network
    if method not in COORDINATIONS:
        yield make_controller(method, prep, cfg.progress)
        return
    settings = prep.settings(replace(agent or AgentSettings(), method=method, max_rounds=max_rounds))
    central = make_controller("centralized", prep, cfg.progress) if last_resort else None
    if transport == "inprocess":
        with in_process(net, prep.devices, zoning, settings) as ctrl:
            attach_last_resort(ctrl, prep, central)
            yield ctrl
        return
    deployment = deployment or Deployment()
    run, endpoints = deployment.resolve()
    deployment.check_agents([z.id for z in zoning.zones])
    # the agents read the zoning and the settings from files, so they hold exactly the orchestrator's
    with tempfile.TemporaryDirectory(prefix="voltzone-zones-") as tmp:
        zones_file, settings_file = Path(tmp) / "zones.json", Path(tmp) / "settings.json"
        write_zones(zoning, zones_file)
        settings.write(settings_file)
        zt = ZenohTransport(deployment.session(endpoints))
        ctrl = DecentralizedController(net, prep.devices, zoning, zt, run, settings,
                                       credentials=deployment.credentials())
        attach_last_resort(ctrl, prep, central)
        ctrl.time_limits = (prep.options.first_step_time_limit_s, prep.options.time_limit_s)
        procs = []
        try:
            if deployment.external:
                deployment.announce(run, endpoints, str(len(zoning.zones)))
            else:
                procs = launch(AgentConfig(case=cfg.case, zones=str(zones_file), zone=-1, run=run,
                                           settings=str(settings_file), connect=endpoints, devices=cfg.devices,
                                           no_svc=cfg.no_svc, free_q=cfg.free_q, pki=deployment.pki,
                                           launch_prefix=deployment.launch_prefix),
                               [z.id for z in zoning.zones])
            launched = dict(zip([z.id for z in zoning.zones], procs, strict=True)) if procs else None
            ctrl.wait_for_agents(deployment.wait_s, endpoints, launched, cfg.progress)
            yield ctrl
        finally:
            ctrl.close()
            terminate(procs)
            zt.close()


def attach_last_resort(ctrl, prep: Prepared, central: Controller | None) -> None:
    """``central`` (built before any agent starts) decides the unagreed steps, rebuilt when lines trip."""
    if central is not None:
        ctrl.use_last_resort(lambda net: central if net is prep.case.network else centralized_on(prep, net))


def run_method(method: str, prep: Prepared, zoning: Zoning, transport: str, cfg: RunConfig,
               max_rounds: int, deployment: Deployment | None = None, last_resort: bool = False) -> list[StepRecord]:
    with controller_for(method, prep, zoning, transport, cfg, max_rounds, deployment,
                        last_resort=last_resort) as ctrl:
        return simulate(prep.case.network, prep.devices, prep.weights, ctrl, prep.injections, cfg.progress)


@dataclass(frozen=True)
class MethodResult:
    """One method's run: its verified step records and their totals (the KPIs of ``summary.json``)."""

    records: list[StepRecord]
    summary: dict


@dataclass(frozen=True)
class Comparison:
    """Every method on the same steps: the zoning the decentralized ones used, and each method's result."""

    zoning: Zoning | None
    results: dict[str, MethodResult]

    def table(self) -> str:
        """The KPI table as the command line prints it."""
        summaries = [res.summary for res in self.results.values()]
        rows = [*kpi_rows(ROWS, summaries), T.counts_row("coordination stopped", "stop_reasons", summaries)]
        return format_table(["KPI", *self.results], rows) + T.failure_note(r.summary for r in self.results.values())


def compare(cfg: RunConfig, prep: Prepared, methods: list[str], zones: int | str | Zoning,
            transport: str = "inprocess", max_rounds: int = DEFAULT_MAX_ROUNDS,
            deployment: Deployment | None = None, last_resort: bool = False) -> Comparison:
    """Every method on the same steps; ``zones``: a number of zones, a zones.json or a zoning;
    ``last_resort``: the coordinations' unagreed steps decided by the centralized controller."""
    for m in methods:
        if m not in METHODS:
            raise InputError("--methods", "methods", m, f"known: {', '.join(METHODS)}")
    if transport not in ("inprocess", "zenoh"):
        raise InputError("--transport", "transport", transport, "inprocess or zenoh")
    zoning = None
    if any(m in COORDINATIONS for m in methods):
        zoning = zones if isinstance(zones, Zoning) else zoning_of(prep, zones)
    results = {}
    for m in methods:
        t0 = time.perf_counter()
        records = run_method(m, prep, zoning, transport, cfg, max_rounds, deployment, last_resort)
        summary = summarize(prep.case.network, records)
        summary["wall_seconds_per_step"] = (time.perf_counter() - t0) / len(records)
        summary["rounds_per_step"] = statistics.mean(r.extra.get("rounds", 0) for r in records)
        summary["messages_per_step"] = statistics.mean(r.extra.get("messages", 0) for r in records)
        results[m] = MethodResult(records, summary)
    return Comparison(zoning, results)


ROWS = [
    (T.GRID_OBJECTIVE, "grid_objective", ".4f"),
    (T.VIOLATIONS.format(t=0.1), "violations_above_0.1_kv", "d"),
    (T.VIOLATIONS.format(t=0.05), "violations_above_0.05_kv", "d"),
    (T.VIOLATIONS.format(t=0.01), "violations_above_0.01_kv", "d"),
    (T.SWITCHINGS, "switches", "d"),
    (T.SVC_USE, "svc_mvar_abs", ".1f"),
    (T.LOSSES, "losses_mw", ".1f"),
    (T.PLANT_FAILURES, "plant_failures", "d"),
    ("wall s per step", "wall_seconds_per_step", ".2f"),
    ("rounds per step", "rounds_per_step", ".1f"),
    ("messages per step", "messages_per_step", ".1f"),
]


def write(out_dir: str | Path, cfg: RunConfig, prep: Prepared, out: Comparison, figures: bool = True) -> None:
    """``compare.json`` and, per method, a run folder (steps.csv, summary.json, and with ``figures``
    the figures), atomically."""
    with atomic_dir(out_dir, "compare") as tmp:
        doc = {**meta(cfg, prep), "zoning": out.zoning.to_json() if out.zoning else None, "methods": {}}
        for m, res in out.results.items():
            steps = []
            for r in res.records:
                d = r.to_json()
                d["rounds"] = r.extra.get("rounds", 0)
                d["messages"] = r.extra.get("messages", 0)
                steps.append(d)
            doc["methods"][m] = {"steps": steps, "totals": dict(res.summary)}
            fill_run(tmp / m, replace(cfg, controller=m), prep, res.records, res.summary,
                     title=f"{prep.case.name} {prep.profile or ''} {m}", figures=figures)
        (tmp / "compare.json").write_text(json.dumps(doc, indent=1, default=float))
