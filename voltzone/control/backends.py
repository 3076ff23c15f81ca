"""Solver backends behind one small interface: ``solve(model, options, time_limit_s) -> SolveResult``.

* ``bonmin``: BONMIN (B-BB) from the casadi wheel.  The Pyomo model goes
  through the AMPL NL format: Pyomo writes it (numeric labels), casadi's
  ``NlpBuilder.import_nl`` reads it, and values come back through the writer's
  symbol map.
* ``ipopt``: the continuous relaxation (or a model whose integers are fixed) through the same bridge.
* ``scip``: SCIP through Pyomo's ``scip_direct`` (global; reports its dual bound).

A backend sees a Pyomo model, not the physics: of the formulation it knows only the bank-step
variables ``model.n`` over ``model.K`` (to hold them or warm-start them) and
:func:`~voltzone.control.formulation.weight_key` (when a cached NL session is stale).  On success
the solution is loaded into the model's variables.
"""

from __future__ import annotations

import logging
import math
import os
import re
import sys
import tempfile
import time
import weakref
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace

import numpy as np
import pyomo.environ as pyo

from voltzone import interrupts
from voltzone.control.options import SolverOptions
from voltzone.control.status import Status
from voltzone.errors import SolverError

logger = logging.getLogger(__name__)

WARM_IPOPT = {
    "ipopt.warm_start_init_point": "yes",
    "ipopt.mu_init": 1e-8,
    "ipopt.warm_start_bound_push": 1e-9,
    "ipopt.warm_start_bound_frac": 1e-9,
    "ipopt.warm_start_slack_bound_frac": 1e-9,
    "ipopt.warm_start_slack_bound_push": 1e-9,
    "ipopt.warm_start_mult_bound_push": 1e-9,
    "ipopt.max_iter": 30,
}
"""Ipopt started from the primal-dual point of the model's last solve (its targets moved a little):
a few iterations a solve instead of a cold barrier start.  A warm start that needs many more (a move
that changes which limits bind leaves the tiny barrier far from the new active set) stops at
``max_iter`` and is repeated from Ipopt's default start.  The cap is about a cold solve's count: the
re-solve of rounded steps from the relaxation takes nearly that many warm iterations, so a lower cap
would throw them away and then pay the cold solve too."""

FAR_WARM_IPOPT = {**WARM_IPOPT, "ipopt.mu_init": 1e-6,
                  **{k: 1e-6 for k in WARM_IPOPT if "bound_push" in k or "bound_frac" in k}}
"""Ipopt warm-started from farther away: the re-solve of the rounded steps from the relaxation's
primal-dual point (each bank moved by up to half a step).  From the tight barrier of
:data:`WARM_IPOPT` such a start can stall at the cap and is then solved again from the default
start; a moderate barrier and bound push take fewer iterations than either."""

WARM_PLUGINS = {True: "ipopt-warm", "far": "ipopt-far"}
"""``warm`` of :meth:`NlSession.ipopt` -> the Ipopt solver it takes"""
WARM_OPTIONS = {WARM_PLUGINS[True]: WARM_IPOPT, WARM_PLUGINS["far"]: FAR_WARM_IPOPT}
"""each warm-start solver's Ipopt options on top of the cold one's"""

IPOPT_DONE = ("Solve_Succeeded", "Solved_To_Acceptable_Level")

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
    step_gradient: np.ndarray | None = None
    """with the bank steps held (casadi backend): d(optimal objective)/dn per bank (objective units per
    step), the negated bound multipliers of the held steps"""
    step_curvature: np.ndarray | None = None
    """with the bank steps held (casadi backend): half the objective's own second derivative in each
    step, the exact quadratic of the switching and compensation costs (objective units per step^2)"""
    iterations: int | None = None
    """Ipopt's iterations (a failed warm start's included); None for the other solvers"""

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


class IpoptDeadline:
    """The time limit of a session's Ipopt solves, checked after every iteration (casadi's
    ``iteration_callback``): one solver serves every limit, where Ipopt's own ``max_cpu_time`` is an
    option fixed when a solver is built, and building one differentiates the whole model again.
    CPU seconds of this process, as ``max_cpu_time``; :meth:`arm` before each call."""

    def __init__(self, nx: int, ng: int) -> None:
        import casadi

        sizes = {"f": (1, 1), "x": (nx, 1), "lam_x": (nx, 1), "g": (ng, 1), "lam_g": (ng, 1), "lam_p": (0, 1)}

        class _Stop(casadi.Callback):
            def __init__(self, owner: IpoptDeadline) -> None:
                casadi.Callback.__init__(self)
                self.owner = owner
                self.construct("voltzone_deadline", {})

            def get_n_in(self) -> int:
                return casadi.nlpsol_n_out()

            def get_n_out(self) -> int:
                return 1

            def get_name_in(self, i: int) -> str:
                return casadi.nlpsol_out(i)

            def get_name_out(self, i: int) -> str:
                return "stop"

            def get_sparsity_in(self, i: int):
                return casadi.Sparsity.dense(*sizes.get(casadi.nlpsol_out(i), (0, 1)))

            def eval(self, arg):
                owner = self.owner
                owner.calls += 1
                owner.expired = time.process_time() > owner.until
                owner.capped = owner.calls > owner.iterations
                return [int(owner.expired or owner.capped)]

        self.until, self.iterations, self.calls = float("inf"), float("inf"), 0
        self.expired = self.capped = False
        self.callback = _Stop(self)

    def arm(self, time_limit_s: float, iterations: int | None = None) -> None:
        """Stop the solves that follow once ``time_limit_s`` CPU seconds from now have passed, or
        (``iterations``) after that many iterations in all."""
        self.until, self.expired = time.process_time() + time_limit_s, False
        self.iterations, self.calls, self.capped = float("inf") if iterations is None else iterations, 0, False

    def status(self, ret: str) -> str:
        """A solve's return status: Ipopt's own for a stop at a limit (a ``User_Requested_Stop`` is
        otherwise a Ctrl-C, :data:`voltzone.interrupts.USER_STOPS`)."""
        if ret != "User_Requested_Stop":
            return ret
        return "Maximum_CpuTime_Exceeded" if self.expired else "Maximum_Iterations_Exceeded" if self.capped else ret


class NlSession:
    """A model exported once through NL and kept as casadi functions; solves only change bounds.

    Valid while :func:`~voltzone.control.formulation.weight_key` of the model is unchanged:
    step data live in variable bounds, so a new step reuses everything built here.
    """

    def __init__(self, model: pyo.ConcreteModel) -> None:
        import casadi

        from voltzone.control.formulation import parameters

        t0 = time.perf_counter()
        fd, path = tempfile.mkstemp(suffix=".nl", prefix="voltzone-")
        os.close(fd)
        try:
            _, smap_id = model.write(
                path, format="nl", io_options={"symbolic_solver_labels": False, "linear_presolve": False}
            )
            smap = model.solutions.symbol_map[smap_id]
            n = sum(1 for s in smap.bySymbol if s.startswith("v"))
            every = [smap.bySymbol[f"v{i}"] for i in range(n)]
            model.solutions.delete_symbol_map(smap_id)
            builder = casadi.NlpBuilder()
            builder.import_nl(path)
        finally:
            os.unlink(path)
        data = {id(v) for v in parameters(model)}
        par = [k for k, v in enumerate(every) if id(v) in data]
        dec = [k for k, v in enumerate(every) if id(v) not in data]
        self.variables = [every[k] for k in dec]
        self.parameters = [every[k] for k in par]
        """data held as variables that the solvers take as parameters: no derivatives in them"""
        x = casadi.vertcat(*builder.x)
        g = casadi.vertcat(*builder.g) if len(builder.g) else casadi.MX(0, 1)
        fg = casadi.Function("fg", [x], [builder.f, g]).expand()
        self.x = casadi.SX.sym("x", len(dec))
        self.p = casadi.SX.sym("p", len(par))
        self.f, self.g = fg(casadi.vertcat(self.x, self.p)[np.argsort(dec + par).tolist()])
        self.lbg = np.asarray(builder.g_lb, dtype=float)
        self.ubg = np.asarray(builder.g_ub, dtype=float)
        self.discrete = np.asarray(builder.discrete, dtype=bool)[dec]
        self.g_fun = casadi.Function("g", [self.x, self.p], [self.g])
        self._f_diag: object | None = None
        self.position = {id(v): k for k, v in enumerate(self.variables)}
        self.solvers: dict[tuple, object] = {}
        self.multipliers: tuple[np.ndarray, np.ndarray] | None = None
        """(bound, constraint) multipliers of the last successful Ipopt solve, for a warm start"""
        self.warm_fallbacks = 0
        """warm-started solves that failed and were repeated from the default start"""
        self.last_iterations = 0
        """Ipopt iterations of the last :meth:`ipopt` call (a failed warm start's included)"""
        self._domain_lb, self._domain_ub = _bound_arrays([v.domain.bounds() for v in self.variables])
        self.deadline = IpoptDeadline(len(dec), len(self.lbg))
        self.build_seconds = time.perf_counter() - t0

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Every variable's (lower, upper) bounds, its domain's included (-inf/inf: none).

        Read from the variables' own numeric bounds (what :func:`~voltzone.control.formulation.hold`
        sets; Pyomo's ``bounds`` resolves the domain of every variable on every call, the cost of a
        step's re-solves on a large grid), all through Pyomo's ``bounds`` where one is an expression;
        the domains are those of the build (``relax_integers`` switches only between the unbounded
        Reals and Integers)."""
        own = [(v._lb, v._ub) for v in self.variables]
        try:
            lb, ub = _bound_arrays(own)
        except (TypeError, ValueError):  # a bound that is an expression
            lb, ub = _bound_arrays([v.bounds for v in self.variables])
        return np.maximum(lb, self._domain_lb), np.minimum(ub, self._domain_ub)

    def parameter_values(self) -> np.ndarray:
        """The parameters' values now (held: their bounds are their value)."""
        return np.array([v.value for v in self.parameters], dtype=float)

    def start(self, lb: np.ndarray, ub: np.ndarray) -> np.ndarray:
        x0 = np.array([0.0 if v.value is None else v.value for v in self.variables], dtype=float)
        return np.clip(x0, lb, ub)

    def objective_curvature(self, x: np.ndarray, positions: np.ndarray) -> np.ndarray:
        """Half the diagonal of the objective's Hessian at ``x`` at ``positions`` (built on first use)."""
        import casadi

        if self._f_diag is None:
            self._f_diag = casadi.Function("f_diag", [self.x, self.p],
                                           [casadi.diag(casadi.hessian(self.f, self.x)[0])])
        return 0.5 * np.asarray(self._f_diag(x, self.parameter_values())).ravel()[positions]

    def held_slopes(self, out: dict, x: np.ndarray, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """At Ipopt's solution ``out`` (point ``x``) with variables held at ``positions`` (-1: not in the
        NL): the optimal value's slope in each held value (the negated multiplier of its bound) and the
        objective's own curvature there, nan where not in the NL.  What moving a held bank costs, to
        first order (:func:`voltzone.control.descent.change_bound`)."""
        positions = np.asarray(positions, dtype=int)
        grad, curv = np.full(len(positions), np.nan), np.full(len(positions), np.nan)
        on = positions >= 0
        if on.any():
            grad[on] = -np.asarray(out["lam_x"]).ravel()[positions[on]]
            curv[on] = self.objective_curvature(x, positions[on])
        return grad, curv

    def violation(self, x: np.ndarray, lbx: np.ndarray, ubx: np.ndarray, integral: bool = True) -> float:
        """Largest constraint, bound or (``integral``) integrality violation of ``x``."""
        if not np.all(np.isfinite(x)):
            return float("inf")
        g = np.asarray(self.g_fun(x, self.parameter_values())).ravel()
        worst = 0.0
        if g.size:
            worst = max(float(np.max(self.lbg - g)), float(np.max(g - self.ubg)), 0.0)
        worst = max(worst, float(np.max(lbx - x, initial=0.0)), float(np.max(x - ubx, initial=0.0)))
        if integral and self.discrete.any():
            worst = max(worst, float(np.max(np.abs(x[self.discrete] - np.round(x[self.discrete])))))
        return worst

    def solver(self, plugin: str, opts: SolverOptions, time_limit_s: float, cutoff: float | None = None):
        """The casadi solver for ``plugin``, built once per option set (an Ipopt one once: its time
        limit is :attr:`deadline`'s, ``time_limit_s`` counts for BONMIN only).

        BONMIN's ``cutoff`` is an option (a constraint f <= c would make Ipopt prove
        infeasibility at every pruned node, which is slower), so a BONMIN solver with a
        cutoff is built for its call only.
        """
        import casadi

        if plugin == "bonmin":
            extra = tuple((k, v) for k, v in opts.extra if k.startswith("bonmin."))
            key = ("bonmin", time_limit_s, opts.absolute_gap, opts.num_resolve_at_root, opts.node_comparison, extra,
                   cutoff)
        else:
            key = (plugin,)  # one per plugin: the time limit is the deadline callback's, set per call
        if key in self.solvers:
            return self.solvers[key]
        common = {"print_time": False}
        if plugin == "bonmin":
            options = {
                **common,
                "discrete": self.discrete.tolist(),
                "bonmin.algorithm": "B-BB",
                "bonmin.allowable_gap": opts.absolute_gap,
                "bonmin.time_limit": time_limit_s,
                # BONMIN checks its time limit between NLPs only, and the root's re-solves from
                # random starts can each take as long as the limit; each Ipopt call gets a share of
                # the limit, so the root phase fits in it
                "bonmin.max_cpu_time": time_limit_s / (opts.num_resolve_at_root + 1),
                "bonmin.max_random_point_radius": opts.random_point_radius,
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
            options.update(dict(extra))
            if cutoff is not None:
                options["bonmin.cutoff"] = cutoff
        else:
            options = {**common, "ipopt.print_level": 0, "ipopt.sb": "yes",
                       "iteration_callback": self.deadline.callback}
            options.update(WARM_OPTIONS.get(plugin, {}))
        problem = {"x": self.x, "p": self.p, "f": self.f, "g": self.g}
        built = casadi.nlpsol("voltzone", "bonmin" if plugin == "bonmin" else "ipopt", problem, options)
        if cutoff is None:
            self.solvers[key] = built
        return built


    def ipopt(self, opts: SolverOptions, time_limit_s: float, lbx: np.ndarray, ubx: np.ndarray,
              warm: bool | str = False, iterations: int | None = None) -> tuple[dict, str, object]:
        """One Ipopt solve from the model's current values: (output, return status, solver).

        ``warm``: start from the multipliers of this session's last successful Ipopt solve as well
        (:data:`WARM_IPOPT`; ``"far"``: :data:`FAR_WARM_IPOPT`); a warm solve that fails is repeated
        from Ipopt's default start.
        ``iterations``: at most that many, the repeat's included.
        """
        x0, p = self.start(lbx, ubx), self.parameter_values()
        ret = ""
        self.last_iterations = 0
        self.deadline.arm(time_limit_s, iterations)
        if warm and self.multipliers is not None:
            solver = self.solver(WARM_PLUGINS[warm], opts, time_limit_s)
            with _captured_fds():
                out = solver(x0=x0, p=p, lbx=lbx, ubx=ubx, lbg=self.lbg, ubg=self.ubg,
                             lam_x0=self.multipliers[0], lam_g0=self.multipliers[1])
            ret = self.deadline.status(str(solver.stats().get("return_status", "")))
            self.last_iterations += int(solver.stats().get("iter_count", 0))
            self.warm_fallbacks += ret not in IPOPT_DONE
        if ret not in IPOPT_DONE:
            solver = self.solver("ipopt", opts, time_limit_s)
            with _captured_fds():
                out = solver(x0=x0, p=p, lbx=lbx, ubx=ubx, lbg=self.lbg, ubg=self.ubg)
            ret = self.deadline.status(str(solver.stats().get("return_status", "")))
            self.last_iterations += int(solver.stats().get("iter_count", 0))
        if ret in IPOPT_DONE:
            self.multipliers = (np.asarray(out["lam_x"]).ravel(), np.asarray(out["lam_g"]).ravel())
        return out, ret, solver


def _bound_arrays(pairs: list[tuple]) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) pairs as arrays, None as -inf / inf."""
    lb = np.array([-np.inf if lo is None else lo for lo, _ in pairs], dtype=float)
    ub = np.array([np.inf if hi is None else hi for _, hi in pairs], dtype=float)
    return lb, ub


_SESSIONS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
"""model -> {structure key: its NL session}; an entry goes with its model"""


def sessions(model: pyo.ConcreteModel) -> dict:
    """The NL sessions built for ``model`` so far, by structure key."""
    return _SESSIONS.setdefault(model, {})


def session(model: pyo.ConcreteModel) -> tuple[NlSession, float]:
    """The model's NL session for its current structure (built on first use); seconds spent building."""
    from voltzone.control.formulation import weight_key

    cache = sessions(model)
    key = weight_key(model)
    if key not in cache:
        if len(cache) > 4:
            cache.clear()
        cache[key] = NlSession(model)
        return cache[key], cache[key].build_seconds
    return cache[key], 0.0


def prepare_solvers(model: pyo.ConcreteModel, opts: SolverOptions, warm: bool = False, far: bool = False) -> None:
    """Build the model's NL session and its Ipopt solver (with ``warm`` also the warm-start one, with
    ``far`` the one warm-started from farther away)
    before the first step: building one differentiates the whole model, which costs a first step
    noticeably when left to first use.  Only for the casadi backends; the model's structure must
    be final."""
    if opts.solver not in ("bonmin", "ipopt"):
        return
    sess, _ = session(model)
    wanted = {"ipopt": True, WARM_PLUGINS[True]: warm, WARM_PLUGINS["far"]: far}
    for plugin in (p for p, build in wanted.items() if build):
        sess.solver(plugin, opts, opts.time_limit_s)


def _status(plugin: str, ret: str, feasible: bool) -> Status:
    """The status of a casadi solve from its return status and whether the point is feasible."""
    if plugin == "bonmin":
        ok = ret == "SUCCESS"
        limited = ret in ("LIMIT_EXCEEDED", "USER_INTERRUPT")
        infeasible = ret == "INFEASIBLE"
    else:
        ok = ret in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
        limited = ret in ("Maximum_CpuTime_Exceeded", "Maximum_Iterations_Exceeded", "Maximum_WallTime_Exceeded")
        infeasible = ret in ("Infeasible_Problem_Detected", "Restoration_Failed")
    if ok and feasible:
        return Status.OPTIMAL
    if (ok or limited) and feasible:
        return Status.INTERRUPTED
    return Status.INFEASIBLE if infeasible else Status.ERROR


def _casadi_solve(
    model: pyo.ConcreteModel,
    plugin: str,
    opts: SolverOptions,
    time_limit_s: float,
    fixed: dict[int, float] | None = None,
    cutoff: float | None = None,
    warm: bool | str = False,
    iterations: int | None = None,
) -> SolveResult:
    """Solve through the cached NL session.  ``fixed``: NL position -> value (integer steps held);
    ``warm``: Ipopt starts from the session's last multipliers (:meth:`NlSession.ipopt`)."""
    t0 = time.perf_counter()
    sess, build = session(model)
    lbx, ubx = sess.bounds()
    if fixed:
        pos = np.fromiter(fixed.keys(), dtype=int)
        vals = np.fromiter(fixed.values(), dtype=float)
        lbx[pos] = vals
        ubx[pos] = vals
    x0 = sess.start(lbx, ubx)
    log: list[str] = []
    try:
        if plugin != "ipopt":
            solver = sess.solver(plugin, opts, time_limit_s, cutoff if plugin == "bonmin" else None)
    except RuntimeError as exc:
        return SolveResult(Status.ERROR, None, None, 0.0, time.perf_counter() - t0, None, plugin, str(exc)[:200])
    prep = time.perf_counter() - t0
    t1 = time.perf_counter()
    try:
        if plugin == "ipopt":
            out, ret, solver = sess.ipopt(opts, time_limit_s, lbx, ubx, warm=warm, iterations=iterations)
        else:
            with _captured_fds() as log:
                out = solver(x0=x0, p=sess.parameter_values(), lbx=lbx, ubx=ubx, lbg=sess.lbg, ubg=sess.ubg)
            ret = str(solver.stats().get("return_status", ""))
    except RuntimeError as exc:
        return SolveResult(Status.ERROR, None, None, time.perf_counter() - t1, prep, None, plugin, str(exc)[:200])
    seconds = time.perf_counter() - t1
    t2 = time.perf_counter()
    xs = np.asarray(out["x"]).ravel()
    relaxed = plugin == "ipopt" and not fixed  # Ipopt without held steps: the continuous relaxation
    worst = sess.violation(xs, lbx, ubx, integral=not relaxed)
    feasible = worst <= opts.feas_tol
    if logger.isEnabledFor(logging.DEBUG):
        logger.debug(f"[{plugin}] {ret} violation {worst:.3g} in {seconds:.3f} s")
    status = _status(plugin, ret, feasible)
    objective = None
    if status in (Status.OPTIMAL, Status.INTERRUPTED):
        for var, val, disc in zip(sess.variables, xs, sess.discrete, strict=True):
            var.set_value(float(round(val)) if disc and not relaxed else float(val), skip_validation=True)
        # casadi's f is the NL objective at xs; with integers rounded, evaluate it at the rounded point
        exact = relaxed or sum(sess.discrete) == len(fixed or ())  # nothing was rounded
        objective = float(out["f"]) if exact else float(pyo.value(model.objective))
    held_grad = held_curv = None
    if objective is not None and plugin == "ipopt" and fixed:
        held_grad, held_curv = sess.held_slopes(out, xs, np.fromiter(fixed.keys(), dtype=int))
    nodes = bound = None
    text = log[0] if log else ""
    if plugin == "bonmin":
        found = _CBC_DONE.findall(text)
        nodes = int(found[-1]) if found else None
        bounds = _CBC_BOUND.findall(text)
        bound = float(bounds[-1]) if bounds else None
    overhead = prep + build + time.perf_counter() - t2
    iterations = sess.last_iterations if plugin == "ipopt" else None
    return SolveResult(status, objective, bound, seconds, overhead, nodes, plugin, ret, held_grad, held_curv,
                       iterations)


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
    nodes = int(nodes) if isinstance(nodes, int | float) else None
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


def solve(
    model: pyo.ConcreteModel,
    opts: SolverOptions,
    time_limit_s: float,
    solver: str | None = None,
    *,
    fixed_steps: np.ndarray | None = None,
    cutoff: float | None = None,
    warm: bool | str = False,
    iterations: int | None = None,
) -> SolveResult:
    """Solve ``model``; on success its variables hold the solution.

    ``fixed_steps`` holds the bank steps (``model.n``) at the given integers: a continuous
    re-solve.  ``cutoff`` (BONMIN) prunes every node whose objective cannot go below it.
    ``solver="ipopt"`` solves the continuous relaxation.  ``warm`` (Ipopt): start from the
    primal-dual point of the model's last Ipopt solve, for a sequence of nearby problems
    (``"far"``: from farther away, :data:`FAR_WARM_IPOPT`).
    ``iterations`` (Ipopt): stop after that many.
    """
    name = solver or opts.solver
    if name in ("bonmin", "ipopt"):
        fixed = None
        if fixed_steps is not None:
            sess, _ = session(model)
            held = [k for k in model.K if id(model.n[k]) in sess.position]
            fixed = {sess.position[id(model.n[k])]: float(fixed_steps[k]) for k in held}
            name = "ipopt"
        r = _casadi_solve(model, name, opts, time_limit_s, fixed=fixed, cutoff=cutoff, warm=warm,
                          iterations=iterations)
        interrupts.after_solver(r.message)  # a Ctrl-C comes back as a "user interrupt" status
        if r.step_gradient is not None and len(held) != len(model.K):
            # a bank outside the NL (it affects nothing): no information on its moves
            grad, curv = np.full(len(model.K), np.nan), np.full(len(model.K), np.nan)
            grad[held], curv[held] = r.step_gradient, r.step_curvature
            r = replace(r, step_gradient=grad, step_curvature=curv)
        return r
    if name == "scip":
        from voltzone.control.formulation import fix_steps

        if fixed_steps is not None:
            fix_steps(model, fixed_steps)
        try:
            r = _scip_solve(model, opts, time_limit_s)
        finally:
            if fixed_steps is not None:
                fix_steps(model, None)
        interrupts.after_solver(r.message)
        return r
    raise SolverError(f"unknown solver backend {name!r}")
