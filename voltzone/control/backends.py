"""Solver backends behind one small interface: ``solve(model, options, time_limit_s) -> SolveResult``.

* ``bonmin``: BONMIN (B-BB) from the casadi wheel.  The Pyomo model goes
  through the AMPL NL format: Pyomo writes it (numeric labels), casadi's
  ``NlpBuilder.import_nl`` reads it, and values come back through the writer's
  symbol map.
* ``ipopt``: the continuous relaxation (or a model whose integers are fixed) through the same bridge.
* ``scip``: SCIP through Pyomo's ``scip_direct`` (global; reports its dual bound).

A backend never knows which formulation it got; on success the solution is
loaded into the Pyomo model's variables.
"""

from __future__ import annotations

import math
import os
import re
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
import pyomo.environ as pyo

from voltzone.control.options import SolverOptions
from voltzone.errors import SolverError

FEAS_TOL = 1e-4
"""largest constraint, bound or integrality violation accepted in a returned point (polished afterwards)"""


class Status(StrEnum):
    OPTIMAL = "optimal"
    INTERRUPTED = "interrupted"
    """stopped by a limit, with a feasible incumbent"""
    INFEASIBLE = "infeasible"
    ERROR = "error"
    """no usable solution (solver failure, or a limit hit before any incumbent)"""
    NOT_OPTIMISED = "not-optimised"
    """a controller that does not optimise (rule, none)"""


@dataclass(frozen=True)
class SolveResult:
    status: Status
    objective: float | None
    bound: float | None
    seconds: float
    """wall time inside the solver"""
    overhead_seconds: float
    """wall time outside the solver: NL writing, reading, mapping values back"""
    nodes: int | None
    solver: str
    message: str = ""

    @property
    def has_solution(self) -> bool:
        return self.status in (Status.OPTIMAL, Status.INTERRUPTED)

    @property
    def gap(self) -> float | None:
        if self.objective is None or self.bound is None or not math.isfinite(self.bound):
            return None
        return self.objective - self.bound


# ---------------------------------------------------------------------------- NL bridge (casadi)


@contextmanager
def _captured_fds() -> Iterator[list[str]]:
    """Send the C libraries' stdout/stderr to a temporary file; yields a list that receives its text."""
    out: list[str] = []
    sys.stdout.flush()
    sys.stderr.flush()
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        saved = [os.dup(1), os.dup(2)]
        os.dup2(tmp.fileno(), 1)
        os.dup2(tmp.fileno(), 2)
        try:
            yield out
        finally:
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in saved:
                os.close(fd)
            tmp.seek(0)
            out.append(tmp.read().decode("utf-8", errors="replace"))


_CBC_DONE = re.compile(r"took \d+ iterations and (\d+) nodes")
_CBC_BOUND = re.compile(r"best possible (-?[0-9.eE+-]+)")


@dataclass
class _NlProblem:
    builder: object
    variables: list  # Pyomo VarData in NL order


def _to_nl(model: pyo.ConcreteModel) -> _NlProblem:
    import casadi

    fd, path = tempfile.mkstemp(suffix=".nl", prefix="voltzone-")
    os.close(fd)
    try:
        _, smap_id = model.write(path, format="nl", io_options={"symbolic_solver_labels": False})
        smap = model.solutions.symbol_map[smap_id]
        n = sum(1 for s in smap.bySymbol if s.startswith("v"))
        variables = [smap.bySymbol[f"v{i}"] for i in range(n)]
        model.solutions.delete_symbol_map(smap_id)
        builder = casadi.NlpBuilder()
        builder.import_nl(path)
    finally:
        os.unlink(path)
    return _NlProblem(builder=builder, variables=variables)


def _violation(nlp: _NlProblem, g_fun, x: np.ndarray) -> float:
    b = nlp.builder
    g = np.asarray(g_fun(x)).ravel() if g_fun is not None else np.zeros(0)
    lbg, ubg = np.asarray(b.g_lb), np.asarray(b.g_ub)
    lbx, ubx = np.asarray(b.x_lb), np.asarray(b.x_ub)
    worst = 0.0
    if g.size:
        worst = max(worst, float(np.max(np.maximum(lbg - g, 0.0))), float(np.max(np.maximum(g - ubg, 0.0))))
    worst = max(worst, float(np.max(np.maximum(lbx - x, 0.0), initial=0.0)),
                float(np.max(np.maximum(x - ubx, 0.0), initial=0.0)))
    disc = np.asarray(b.discrete, dtype=bool)
    if disc.any():
        worst = max(worst, float(np.max(np.abs(x[disc] - np.round(x[disc])))))
    return worst


def _casadi_solve(model: pyo.ConcreteModel, plugin: str, opts: SolverOptions, time_limit_s: float) -> SolveResult:
    import casadi

    t0 = time.perf_counter()
    nlp = _to_nl(model)
    b = nlp.builder
    x = casadi.vertcat(*b.x)
    g = casadi.vertcat(*b.g) if len(b.g) else casadi.MX(0, 1)
    problem = {"x": x, "f": b.f, "g": g}
    common = {"print_time": False, "expand": True}
    if plugin == "bonmin":
        options = {
            **common,
            "discrete": b.discrete,
            "bonmin.algorithm": "B-BB",
            "bonmin.allowable_gap": opts.absolute_gap,
            "bonmin.time_limit": time_limit_s,
            "bonmin.num_resolve_at_root": opts.num_resolve_at_root,
            "bonmin.node_comparison": opts.node_comparison,
            "bonmin.bb_log_level": 1,
            "bonmin.nlp_log_level": 0,
            "bonmin.fp_log_level": 0,
            "bonmin.lp_log_level": 0,
            "bonmin.milp_log_level": 0,
            "bonmin.oa_log_level": 0,
            "bonmin.print_level": 0,
            "bonmin.sb": "yes",
        }
        options.update({k: v for k, v in opts.extra if k.startswith("bonmin.")})
    else:
        options = {**common, "ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.max_cpu_time": time_limit_s}
    try:
        solver = casadi.nlpsol("voltzone", plugin, problem, options)
        g_fun = casadi.Function("g", [x], [g]).expand() if len(b.g) else None
        x0 = np.array([v.value if v.value is not None else 0.0 for v in nlp.variables], dtype=float)
        x0 = np.clip(x0, np.asarray(b.x_lb), np.asarray(b.x_ub))
        build = time.perf_counter() - t0
        t1 = time.perf_counter()
        with _captured_fds() as log:
            out = solver(x0=x0, lbx=b.x_lb, ubx=b.x_ub, lbg=b.g_lb, ubg=b.g_ub)
        seconds = time.perf_counter() - t1
    except RuntimeError as exc:
        return SolveResult(Status.ERROR, None, None, 0.0, time.perf_counter() - t0, None, plugin, str(exc)[:200])
    t2 = time.perf_counter()
    stats = solver.stats()
    xs = np.asarray(out["x"]).ravel()
    ret = str(stats.get("return_status", ""))
    worst = _violation(nlp, g_fun, xs) if np.all(np.isfinite(xs)) else float("inf")
    feasible = worst <= FEAS_TOL
    if os.environ.get("VOLTZONE_DEBUG"):
        print(f"[{plugin}] {ret} violation {worst:.3g}", file=sys.stderr)
    if plugin == "bonmin":
        ok = ret == "SUCCESS"
        limited = ret in ("LIMIT_EXCEEDED", "USER_INTERRUPT")
        infeasible = ret == "INFEASIBLE"
    else:
        ok = ret in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
        limited = ret in ("Maximum_CpuTime_Exceeded", "Maximum_Iterations_Exceeded", "Maximum_WallTime_Exceeded")
        infeasible = ret in ("Infeasible_Problem_Detected", "Restoration_Failed")
    if ok and feasible:
        status = Status.OPTIMAL
    elif (ok or limited) and feasible:
        status = Status.INTERRUPTED
    elif infeasible:
        status = Status.INFEASIBLE
    else:
        status = Status.ERROR
    objective = None
    if status in (Status.OPTIMAL, Status.INTERRUPTED):
        for var, val in zip(nlp.variables, xs, strict=True):
            var.set_value(float(round(val)) if var.is_integer() else float(val), skip_validation=True)
        objective = float(pyo.value(model.objective))
    nodes = bound = None
    text = log[0] if log else ""
    if plugin == "bonmin":
        found = _CBC_DONE.findall(text)
        nodes = int(found[-1]) if found else None
        bounds = _CBC_BOUND.findall(text)
        bound = float(bounds[-1]) if bounds else None
    overhead = build + time.perf_counter() - t2
    return SolveResult(status, objective, bound, seconds, overhead, nodes, plugin, ret)


# ---------------------------------------------------------------------------- SCIP (Pyomo scip_direct)


def _scip_solve(model: pyo.ConcreteModel, opts: SolverOptions, time_limit_s: float) -> SolveResult:
    from pyomo.contrib.solver.common.factory import SolverFactory
    from pyomo.contrib.solver.common.results import SolutionStatus, TerminationCondition

    solver = SolverFactory("scip_direct")
    if solver is None or not solver.available():
        raise SolverError("SCIP (pyscipopt) is not available")
    t0 = time.perf_counter()
    try:
        res = solver.solve(
            model,
            load_solutions=False,
            raise_exception_on_nonoptimal_result=False,
            time_limit=time_limit_s,
            abs_gap=opts.absolute_gap,
            warmstart_discrete_vars=opts.warm_start and all(model.n[k].value is not None for k in model.K),
            solver_options={"display/verblevel": 0},
        )
    except Exception as exc:  # pyscipopt raises plain exceptions on unsupported expressions
        return SolveResult(Status.ERROR, None, None, time.perf_counter() - t0, 0.0, None, "scip", str(exc)[:200])
    wall = time.perf_counter() - t0
    seconds = float(res.timing_info.scip_time or wall)
    nodes = res.extra_info.get("NNodes") if hasattr(res, "extra_info") else None
    bound = res.objective_bound
    tc = res.termination_condition
    has = res.solution_status in (SolutionStatus.optimal, SolutionStatus.feasible)
    if tc == TerminationCondition.convergenceCriteriaSatisfied and has:
        status = Status.OPTIMAL
    elif has:
        status = Status.INTERRUPTED
    elif tc in (TerminationCondition.provenInfeasible, TerminationCondition.locallyInfeasible):
        status = Status.INFEASIBLE
    else:
        status = Status.ERROR
    objective = None
    if has:
        res.solution_loader.load_vars()
        objective = float(pyo.value(model.objective))
    return SolveResult(status, objective, None if bound is None else float(bound), seconds,
                       max(wall - seconds, 0.0), nodes, "scip", str(tc.name if tc else ""))


def solve(model: pyo.ConcreteModel, opts: SolverOptions, time_limit_s: float, solver: str | None = None) -> SolveResult:
    """Solve ``model`` with the chosen backend; on success its variables hold the solution."""
    name = solver or opts.solver
    if name == "bonmin":
        return _casadi_solve(model, "bonmin", opts, time_limit_s)
    if name == "ipopt":
        return _casadi_solve(model, "ipopt", opts, time_limit_s)
    if name == "scip":
        return _scip_solve(model, opts, time_limit_s)
    raise SolverError(f"unknown solver backend {name!r}")
