"""A run: case + profile + controller -> verified step records -> files.

``RunConfig`` is the validated set of options shared by ``voltzone run`` and
``voltzone compare``; :func:`make_controller` is the one place controllers are built.
"""

from __future__ import annotations

import csv
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from voltzone.agents.settings import COORDINATIONS, AgentSettings
from voltzone.control.controllers import (
    Controller,
    NoneController,
    OptimalController,
    RelaxRoundController,
    RuleController,
)
from voltzone.control.descent import DescentController
from voltzone.control.devices import DeviceSet
from voltzone.control.formulation import DEFAULT_STABILITY_LIMIT
from voltzone.control.options import SolverOptions, Weights
from voltzone.control.placement import controlled_case
from voltzone.errors import InputError
from voltzone.grid.cases import Case, load_case
from voltzone.grid.network import Network
from voltzone.orchestrator.simulate import StepRecord, simulate, summarize
from voltzone.outputs import atomic_dir
from voltzone.settings import Settings

CONTROLLERS = ("centralized", "rule", "relax-round", "none")
"""the methods one controller in this process decides"""
METHODS = CONTROLLERS + COORDINATIONS
"""every method a run or a comparison can use"""


@dataclass(frozen=True)
class RunConfig:
    case: str = "south_norway16"
    profile: str | None = "heavy"
    """a profile of the case; "heavy" on a case without one means its default profile"""
    controller: str = "centralized"
    solver: str = "bonmin"
    devices: str | None = None
    """device set of the case, or a .json/.toml device file (default: the case's first set)"""
    no_svc: bool = False
    steps: int | None = None
    weights: str | None = None
    """overrides, e.g. "w_loss=0,w_flat=0" """
    time_limit_s: float | None = None
    first_step_time_limit_s: float | None = None
    out: str | None = None
    progress: bool = True
    stability_limit: float | None = DEFAULT_STABILITY_LIMIT
    """voltage-stability constraint of the formulation (pu/pu); None switches it off"""
    free_q: bool | None = None
    """generators' voltage set points are decisions within their reactive limits
    (voltzone.control.devices.with_free_q); None: the case's default (not for the study's own cases)"""
    start: int = 1
    """the profile step to begin at (1-based)"""
    path: str = "auto"
    """the centralized controller's path (SolverOptions.path)"""
    extra: dict = field(default_factory=dict)


@dataclass
class Prepared:
    case: Case
    devices: DeviceSet
    weights: Weights
    options: SolverOptions
    injections: list[tuple[np.ndarray, np.ndarray]]
    stability_limit: float | None = DEFAULT_STABILITY_LIMIT
    profile: str | None = None
    """the profile the injections come from (resolved: a case's default where "heavy" is absent)"""
    config: RunConfig | None = None
    """what it was prepared from (agent processes load the same case, devices and options)"""

    def settings(self, agent: AgentSettings | None = None) -> Settings:
        """This run's settings, with ``agent`` for its zone agents."""
        return Settings(self.weights, self.options, agent or AgentSettings(), self.stability_limit)


def prepare(cfg: RunConfig) -> Prepared:
    """Load and validate everything a run needs, before anything is solved or written."""
    if cfg.controller not in CONTROLLERS:
        raise InputError("--controller", "controller", cfg.controller, f"known: {', '.join(CONTROLLERS)}")
    case = load_case(cfg.case)
    profile = cfg.profile if case.profiles else None
    if profile is not None and profile not in case.profiles and profile == "heavy":
        profile = case.default_profile
    case.check_profile(profile)
    case, devices = controlled_case(case, cfg.devices, no_svc=cfg.no_svc, free_q=cfg.free_q)
    weights = Weights.from_case(case.data, case.name).with_overrides(cfg.weights)
    options = SolverOptions.from_case(
        case.data, solver=cfg.solver, time_limit_s=cfg.time_limit_s,
        first_step_time_limit_s=cfg.first_step_time_limit_s, path=cfg.path,
    )
    n = case.n_steps(profile)
    if not 1 <= cfg.start <= n:
        raise InputError("--start", "start", cfg.start, f"must be between 1 and {n} (the steps of the profile)")
    left = n - cfg.start + 1
    steps = left if cfg.steps is None else cfg.steps
    if not 1 <= steps <= left:
        raise InputError("--steps", "steps", cfg.steps, f"must be between 1 and {left} from step {cfg.start}")
    injections = [case.injections(profile, k) for k in range(cfg.start - 1, cfg.start - 1 + steps)]
    if cfg.stability_limit is not None and not cfg.stability_limit > 0:
        raise InputError("--stability-limit", "stability_limit", cfg.stability_limit, "must be positive (or 'off')")
    return Prepared(case, devices, weights, options, injections, cfg.stability_limit, profile, cfg)


LARGE_GRID_BUSES = 1000
"""from this size on a run says that it builds its model (minutes on the largest grids) before step 1"""


def make_controller(kind: str, prep: Prepared, progress: bool = False) -> Controller:
    """The controller ``kind`` for a prepared run; with ``progress`` on a large grid a line on stderr
    before and after the model's build (its NL export and its solvers)."""
    net = prep.case.network
    say = progress and net.n_bus >= LARGE_GRID_BUSES and kind in ("centralized", "relax-round")
    if say:
        print(f"{kind}: building the model of {prep.case.name} ({net.n_bus} buses, {len(prep.devices.banks)} banks, "
              f"{len(prep.devices.svcs)} SVCs) ...", file=sys.stderr, flush=True)
    controller = _controller(kind, prep)
    if say:
        print(f"{kind}: model built in {controller.build_seconds:.1f} s", file=sys.stderr, flush=True)
    return controller


def centralized_on(prep: Prepared, net: Network) -> Controller:
    """The centralized controller of ``prep`` on another network of the same buses (lines out)."""
    return _controller("centralized", prep, net)


def _controller(kind: str, prep: Prepared, net: Network | None = None) -> Controller:
    net = prep.case.network if net is None else net
    if kind == "centralized" and prep.options.centralized_path(prep.case.study_model) == "descent":
        return DescentController(net, prep.devices, prep.weights, prep.options, prep.stability_limit)
    if kind == "centralized":
        return OptimalController(net, prep.devices, prep.weights, prep.options,
                                 stability_limit=prep.stability_limit)
    if kind == "relax-round":
        return RelaxRoundController(net, prep.devices, prep.weights, prep.options, prep.stability_limit)
    if kind == "rule":
        return RuleController(net, prep.devices)
    if kind == "none":
        return NoneController(prep.devices)
    raise InputError("--controller", "controller", kind, f"known: {', '.join(CONTROLLERS)}")


def execute(cfg: RunConfig, prep: Prepared | None = None) -> tuple[list[StepRecord], dict]:
    prep = prep or prepare(cfg)
    controller = make_controller(cfg.controller, prep, cfg.progress)
    t0 = time.perf_counter()
    records = simulate(prep.case.network, prep.devices, prep.weights, controller, prep.injections, cfg.progress)
    summary = summarize(prep.case.network, records)
    summary["wall_seconds"] = time.perf_counter() - t0
    return records, summary


def meta(cfg: RunConfig, prep: Prepared) -> dict:
    return {
        "case": prep.case.name,
        "profile": prep.profile,
        "start": cfg.start,
        "controller": cfg.controller,
        "solver": prep.options.solver,
        "devices": prep.devices.name,
        "weights": vars(prep.weights),
        "termination": {
            "absolute_gap": prep.options.absolute_gap,
            "time_limit_s": prep.options.time_limit_s,
            "first_step_time_limit_s": prep.options.first_step_time_limit_s,
            "num_resolve_at_root": prep.options.num_resolve_at_root,
        },
    }


def write_steps_csv(path: Path, prep: Prepared, records: list[StepRecord]) -> None:
    net = prep.case.network
    banks = [b.bus for b in prep.devices.banks]
    svcs = [s.bus for s in prep.devices.svcs]
    head = (["step", "status", "objective", "study_objective", "solve_s", "switches", "losses_mw", "max_violation_kv"]
            + [f"v_kv_{b.id}" for b in net.buses] + [f"steps_{b}" for b in banks] + [f"svc_mvar_{s}" for s in svcs])
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(head)
        for r in records:
            solve_s = f"{r.seconds + r.overhead_seconds:.3f}"
            w.writerow(
                [r.step + 1, r.status, _fmt(r.objective), _fmt(r.study_objective), solve_s,
                 r.switches, _fmt(r.losses_mw), _fmt(r.max_violation_kv)]
                + [_fmt(r.plant_v_kv.get(b.id)) for b in net.buses]
                + [r.bank_steps[b] for b in banks] + [_fmt(r.svc_mvar[s]) for s in svcs]
            )


def _fmt(x: float | None) -> str:
    return "" if x is None else f"{x:.6g}"


def fill_run(folder: Path, cfg: RunConfig, prep: Prepared, records: list[StepRecord], summary: dict,
             title: str | None = None, figures: bool = True) -> None:
    """Write steps.csv, summary.json and (``figures``) the figures of one run into the existing ``folder``."""
    from voltzone.orchestrator.figures import run_figures

    folder.mkdir(parents=True, exist_ok=True)
    write_steps_csv(folder / "steps.csv", prep, records)
    doc = {**meta(cfg, prep), "steps": [r.to_json() for r in records], "totals": _jsonable(summary)}
    (folder / "summary.json").write_text(json.dumps(doc, indent=1, allow_nan=True))
    if figures:
        run_figures(folder, prep, records, title=title or f"{prep.case.name} {prep.profile or ''} {cfg.controller}")


def write_run(out: str | Path, cfg: RunConfig, prep: Prepared, records: list[StepRecord], summary: dict,
              figures: bool = True) -> Path:
    """Write steps.csv, summary.json and (``figures``) the figures into ``out`` atomically (a ``run``
    output folder)."""
    with atomic_dir(out, "run") as tmp:
        fill_run(tmp, cfg, prep, records, summary, figures=figures)
    return Path(out)


def _jsonable(d: dict) -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, np.generic):
            v = v.item()
        out[k] = v
    return out
