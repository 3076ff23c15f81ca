"""The Python API: a problem, its zones, controllers, decentralized control, simulation, comparison.

    import voltzone as vz
    problem = vz.problem("case118", start=12, steps=2)
    zoning = vz.partition(problem, 3)
    result = vz.compare(problem, ["centralized", "exchange"], zoning)
    print(result.table())

Every function returns the records the command line writes; :func:`decentralized` is a context
manager that stops its agents when the block ends.
"""

from __future__ import annotations

from collections.abc import Sequence

from voltzone.agents.settings import AgentSettings
from voltzone.control.controllers import Controller
from voltzone.control.formulation import DEFAULT_STABILITY_LIMIT
from voltzone.orchestrator.compare import Comparison, attach_last_resort
from voltzone.orchestrator.compare import compare as _compare
from voltzone.orchestrator.decentralized import DecentralizedController, in_process
from voltzone.orchestrator.runs import METHODS, Prepared, RunConfig, make_controller, prepare
from voltzone.orchestrator.simulate import StepRecord
from voltzone.orchestrator.simulate import simulate as _simulate
from voltzone.zones.model import Zoning, zoning_for

Problem = Prepared
"""a case, its device set, weights, solver options and the load steps to run (validated)"""


def problem(case: str = "south_norway16", profile: str | None = None, start: int = 1, steps: int | None = None,
            devices: str | None = None, weights: str | None = None, solver: str = "bonmin",
            stability_limit: float | None = DEFAULT_STABILITY_LIMIT, no_svc: bool = False,
            free_q: bool | None = None) -> Problem:
    """Load and check a case (a name of ``voltzone cases`` or a .m/.json file) and its profile's steps
    ``start`` .. ``start + steps - 1`` (1-based; the case's own profile where ``profile`` is None)."""
    cfg = RunConfig(case=case, profile=profile or "heavy", start=start, steps=steps, devices=devices,
                    weights=weights, solver=solver, stability_limit=stability_limit, no_svc=no_svc,
                    free_q=free_q, progress=False)
    return prepare(cfg)


def partition(p: Problem, k: int | str = 3, max_share: float = 0.6) -> Zoning:
    """Partition the grid into ``k`` weakly coupled zones ("auto": the partitioner picks k), or load a
    zones.json; the same zoning every agent computes."""
    return zoning_for(p.case, p.devices, str(k), max_share)


def controller(p: Problem, method: str = "centralized") -> Controller:
    """A controller in this process: centralized (the MINLP), relax-round, rule or none."""
    return make_controller(method, p)


def decentralized(p: Problem, zoning: Zoning, method: str = "exchange",
                  agent: AgentSettings | None = None, last_resort: bool = False) -> DecentralizedController:
    """One agent per zone in this process (``independent`` or ``exchange``); use with ``with``.
    ``last_resort``: a step the zones stop before they agree, or agree only on fixed candidates, is decided by the
    centralized controller."""
    settings = p.settings(agent or AgentSettings(method=method))
    central = make_controller("centralized", p) if last_resort else None  # built before any agent starts
    ctrl = in_process(p.case.network, p.devices, zoning, settings)
    attach_last_resort(ctrl, p, central)
    return ctrl


def simulate(p: Problem, ctrl: Controller, progress: bool = False) -> list[StepRecord]:
    """Every step decided by ``ctrl`` and verified by an independent power flow of the whole grid."""
    return _simulate(p.case.network, p.devices, p.weights, ctrl, p.injections, progress)


def compare(p: Problem, methods: Sequence[str], zoning: Zoning | int = 3, transport: str = "inprocess") -> Comparison:
    """Every method on the same steps (decentralized ones on ``zoning``); ``transport="zenoh"`` runs one
    agent process per zone on loopback."""
    return _compare(p.config or RunConfig(), p, list(methods), zoning, transport)


__all__ = ["Problem", "problem", "partition", "controller", "decentralized", "simulate", "compare", "Comparison",
           "StepRecord", "METHODS"]
