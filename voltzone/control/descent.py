"""The scalable centralized path, and the descent over bank steps that it shares with the zone agents.

:func:`local_search` is a steepest descent over one-step moves of single banks and, where none
improves, over swaps (one bank a step up, another a step down), each move's continuous part re-solved
with the steps held.  :class:`DescentController` decides a step by relaxation, rounding, fixed-step
re-solve and that descent, then lets BONMIN improve on the result in what is left of the step's
time limit.  The relaxation's objective is a (local) lower bound that every decision reports beside
its objective; the entries of ARPA-E's GO Competition (Challenge 2) handled integer shunts on
large grids the same way (relax, snap, re-solve).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np
import pyomo.environ as pyo

from voltzone.control import formulation as F
from voltzone.control.backends import SolveResult, prepare_solvers, session, solve
from voltzone.control.controllers import Decision, OptimalController, StepInput, hold_decision
from voltzone.control.devices import DeviceSet
from voltzone.control.options import SolverOptions, Weights
from voltzone.control.status import Status
from voltzone.grid.network import Network


@dataclass
class Budget:
    """What a descent may still spend: moves to re-solve and Ipopt iterations (None: any number), and a
    wall-clock deadline (a ``time.perf_counter`` value; None: none).  ``cut`` records that it ran
    out before the descent ended by its own rule."""

    moves: int | None = None
    iterations: int | None = None
    deadline: float | None = None
    cut: bool = False
    least: int | None = None
    """the fewest Ipopt iterations a move has needed (None: none solved yet): with fewer left, a move
    would only be cut short, so none is started"""

    def spent(self) -> bool:
        """True once nothing is left, or too little for a move (and the descent is then cut)."""
        left = self.iterations
        out = ((self.moves is not None and self.moves <= 0) or (left is not None and left <= 0)
               or (left is not None and self.least is not None and left < self.least)
               or (self.deadline is not None and time.perf_counter() >= self.deadline))
        self.cut = self.cut or out
        return out

    def take(self, r: SolveResult | None = None) -> None:
        """Count one move, and the iterations of its solve ``r`` (and, solved, what a move needs)."""
        if self.moves is not None:
            self.moves -= 1
        self.charge(r)
        if r is not None and r.status == Status.OPTIMAL and r.iterations:
            self.least = r.iterations if self.least is None else min(self.least, r.iterations)

    def charge(self, r: SolveResult | None) -> None:
        """Count the iterations of the solve ``r`` (not a move: a start of the descent)."""
        if self.iterations is not None and r is not None and r.iterations is not None:
            self.iterations -= r.iterations


def local_search(m: pyo.ConcreteModel, options: SolverOptions, time_limit_s: float,
                 steps: np.ndarray, gap_test: bool = True, *, bound: float | None = None,
                 swaps: bool = False, budget: Budget | None = None, relative: bool = False,
                 solved: SolveResult | None = None, circles: bool = True) -> tuple[np.ndarray, SolveResult] | None:
    """Steepest descent over the bank steps from ``steps``: each round looks at every bank one step up
    and one down (the continuous part re-solved with the steps held, Ipopt warm-started) and takes
    the best move that lowers the objective, until none does, or until the current point is
    within ``options.absolute_gap`` of the relaxation's objective (as the controller's shortcut).
    ``bound``: that objective, where the caller has it; else, with ``gap_test``, it is solved here
    (without, the descent ends by local minimality only).  ``swaps``: where no single move improves,
    pairs of opposite moves are tried too (without ``circles``, none that adds a capacitor step at one
    bank and a reactor step at the other).  ``budget``: no move is started once it is spent, and a
    move's solve stops at the iterations left (it then records that the descent was cut).
    ``relative``: the gap test takes ``options.relative_gap`` too.  ``solved``: the solve at
    ``steps`` already done, the model (and its session's multipliers) left there.  The result is the
    best point found and the solve there; None if ``steps`` itself has no solution.  The model is
    left at the result.

    Moves are re-solved in the order of a lower bound on their change, ``g d + c d^2`` (g the
    objective's gradient in the held steps, :attr:`SolveResult.step_gradient`, c its exact quadratic;
    a swap's is the sum of its two moves'), and no further once that bound reaches the best change
    found: the bound holds wherever the optimal value is convex in the steps beyond their own
    quadratic costs.
    """
    lo = np.array([b.min_steps for b in m.device_set.banks])
    hi = np.array([b.max_steps for b in m.device_set.banks])
    best = np.clip(np.asarray(steps, dtype=int), lo, hi)
    if bound is None:
        bound = float("-inf")
        if gap_test:
            relaxed = solve(m, options, time_limit_s, "ipopt", warm=True)
            bound = relaxed.objective if relaxed.has_solution else float("-inf")
    r = solved if solved is not None else solve(m, options, time_limit_s, fixed_steps=best, warm=True)
    if not r.has_solution:
        return None
    value, at_best, here = r.objective, F.ModelSnapshot(m), r

    budget = budget or Budget()
    late = budget.spent
    within = options.within_descent_gap if relative else options.within_gap
    while not within(value, bound) and not late():
        found = _best_move(m, options, time_limit_s, _single_moves(here, best, lo, hi), best, value, at_best, budget)
        if found is None and swaps and not late():
            found = _best_move(m, options, time_limit_s, _swap_moves(here, best, lo, hi, circles), best, value,
                               at_best, budget)
        if found is None:
            break
        value, best, at_best, here = found
    at_best.restore()
    return best, here


Move = tuple[float, tuple[tuple[int, int], ...]]
"""(lower bound on the objective's change, ((bank, steps), ...))"""


def is_circle(up_steps: int, down_steps: int) -> bool:
    """A swap from these steps (one bank a step up from ``up_steps``, another a step down from
    ``down_steps``) adds a capacitor step at one bank and a reactor step at the other: reactive
    power sent in a circle, and a reactor coupled beside a capacitor."""
    return up_steps >= 0 and down_steps <= 0


def _single_moves(r: SolveResult, best: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> list[Move]:
    return sorted((_move_bound(r, k, d), ((k, d),)) for k in range(len(best)) for d in (-1, 1)
                  if lo[k] <= best[k] + d <= hi[k])


def _swap_moves(r: SolveResult, best: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                circles: bool = True) -> list[Move]:
    """One bank up a step and another down, ordered by the sum of their bounds; the 4 n most promising
    (without ``circles``: none that adds a capacitor step at one and a reactor step at the other)."""
    up = [(_move_bound(r, k, 1), k) for k in range(len(best)) if best[k] + 1 <= hi[k]]
    down = [(_move_bound(r, k, -1), k) for k in range(len(best)) if best[k] - 1 >= lo[k]]
    moves = sorted((a + b, ((k, 1), (j, -1))) for a, k in up for b, j in down
                   if k != j and (circles or not is_circle(best[k], best[j])))
    return moves[: 4 * len(best)]


def _best_move(m: pyo.ConcreteModel, options: SolverOptions, time_limit_s: float, moves: list[Move],
               best: np.ndarray, value: float, at_best: F.ModelSnapshot, budget: Budget) -> tuple | None:
    """The move of ``moves`` that lowers the objective most (re-solved in bound order, pruned)."""
    found: tuple[float, np.ndarray, F.ModelSnapshot, SolveResult] | None = None
    sess, _ = session(m)
    duals = sess.multipliers
    for low, change in moves:
        if low >= (-1e-7 if found is None else found[0] - value):
            break  # no move left can improve on the best one found
        if budget.spent():
            break
        trial = best.copy()
        for k, d in change:
            trial[k] += d
        at_best.restore()  # every neighbour starts from the current best point, primal and dual
        sess.multipliers = duals
        r = solve(m, options, time_limit_s, fixed_steps=trial, warm=True, iterations=budget.iterations)
        budget.take(r)
        if r.has_solution and r.objective < (value - 1e-7 if found is None else found[0]):
            found = (r.objective, trial, F.ModelSnapshot(m), r)
            best_duals = sess.multipliers
    if found is not None:
        sess.multipliers = best_duals
    return found


def _move_bound(r: SolveResult, k: int, d: int) -> float:
    """Lower bound on the objective's change when bank ``k`` moves ``d`` steps from the held point of
    ``r`` (-inf without the gradient: the move is always re-solved)."""
    if r.step_gradient is None or not np.isfinite(r.step_gradient[k]) or not np.isfinite(r.step_curvature[k]):
        return float("-inf")
    return float(r.step_gradient[k] * d + r.step_curvature[k] * d * d)


def change_bound(r: SolveResult, d: np.ndarray) -> float:
    """Lower bound on the objective's change when the held steps of ``r`` move by ``d`` (the sum of
    the banks' :func:`_move_bound`; -inf without the gradient)."""
    return float(sum(_move_bound(r, k, int(dk)) for k, dk in enumerate(d) if dk))


def relaxation_gap_pct(objective: float, bound: float) -> float:
    """How far above the relaxation's objective a decision's is, in % of the decision's."""
    return 100.0 * (objective - bound) / max(abs(objective), 1e-9)


class DescentController(OptimalController):
    """Relaxation -> rounding -> fixed-step re-solve -> descent (single and swap moves) -> BONMIN.

    Per step: the continuous relaxation (Ipopt; its objective is the decision's ``bound``), then the
    descent from the better of the rounded relaxed steps and the previous steps (:meth:`_descend`),
    ending within the gap of the bound, at a point no single or swap move improves, or once its
    :class:`Budget` is spent: ``descent_moves`` moves and ``descent_effort`` times the relaxation's
    Ipopt iterations, at least ``descent_floor`` / buses (counts, so that a step decides the same on
    every machine; a solve stops where the iterations run out; the time limit also ends it).  Such
    a cut step has status ``interrupted``.  Then, with the ``bonmin`` solver and ``improve_time_s``
    > 0, BONMIN searches below the descent's objective from its point (cutoff) for that long, at
    most until the time limit; its result replaces the descent's only if cheaper.  The re-solve of
    the rounded steps always runs.
    """

    def __init__(self, net: Network, devices: DeviceSet, weights: Weights, options: SolverOptions,
                 stability_limit: float | None = F.DEFAULT_STABILITY_LIMIT) -> None:
        super().__init__(net, devices, weights, options, name="centralized", stability_limit=stability_limit,
                         prepare=False)
        # the cold and the warm Ipopt solver, costly to build on a large grid, are built once, here
        t = time.perf_counter()
        prepare_solvers(self.model, options, warm=True, far=True)
        self.build_seconds += time.perf_counter() - t
        self.warm_first_start = True
        """the re-solve of the rounded steps starts from the relaxation's multipliers too (a warm start
        from farther away, :data:`~voltzone.control.backends.FAR_WARM_IPOPT`); once such a start has
        failed (and was repeated from Ipopt's default start), later steps take the default start at
        once, from the relaxation's point: a failed warm start costs about a relaxation"""
        self.move_iterations: int | None = None
        """the fewest Ipopt iterations a descent move has needed in any step so far (:attr:`Budget.least`)"""

    @property
    def nlp_limit_s(self) -> float:
        """The time limit of every NLP solve of the descent path (s)."""
        return self.options.time_limit_s

    def decide(self, inp: StepInput) -> Decision:
        m, opts = self.model, self.options
        t0 = time.perf_counter()
        self.load_step(inp)
        deadline = t0 + (opts.first_step_time_limit_s if inp.step == 0 else opts.time_limit_s)
        limit = self.nlp_limit_s
        relaxed = solve(m, opts, limit, "ipopt")  # a cold start: after a step's moves the duals mislead
        if not relaxed.has_solution:
            return hold_decision(inp, relaxed.status, f"relaxation failed ({relaxed.message}): previous steps held",
                                 relaxed)
        bound = relaxed.objective
        if not len(m.K):
            return self._decision(inp, relaxed, bound, t0, "no banks: the relaxation is the decision", Status.OPTIMAL,
                                  relaxed.seconds)
        effort = None if relaxed.iterations is None else math.ceil(
            max(opts.descent_effort * relaxed.iterations, opts.descent_floor / self.net.n_bus))
        budget = Budget(moves=opts.descent_moves, iterations=effort, deadline=deadline, least=self.move_iterations)
        found = self._descend(inp, bound, limit, budget)
        self.move_iterations = budget.least
        if found is None:
            return hold_decision(inp, Status.INFEASIBLE, "no start of the descent has a solution: previous steps held")
        res, how = found, "descent"
        status = Status.INTERRUPTED if budget.cut else Status.OPTIMAL
        left = min(deadline - time.perf_counter(), opts.improve_time_s)
        if opts.solver == "bonmin" and not opts.within_descent_gap(res.objective, bound) and left > 0.0:
            better = self._improve(res.objective, left)
            if better is not None:
                res, how = better, "descent, improved by BONMIN"
        return self._decision(inp, res, bound, t0, how, status, relaxed.seconds)

    def _descend(self, inp: StepInput, bound: float, limit: float, budget: Budget) -> SolveResult | None:
        """The descent from the cheaper of the rounded relaxed steps and the previous steps.

        The rounded steps are re-solved from the relaxation, the previous steps from that solution
        (the same loads, a few banks apart: a few iterations), and only where its bound on the change
        (:func:`change_bound`) leaves room for them to be cheaper by more than the absolute gap."""
        m, opts = self.model, self.options
        sess, _ = session(m)
        rounded, prev = self.rounded_steps(), self.local_steps(inp.prev_steps)
        order = [rounded, prev] if inp.step > 0 else [rounded]
        best: tuple[SolveResult, np.ndarray, F.ModelSnapshot, object] | None = None
        for steps in order:
            if best is not None and (np.array_equal(steps, best[1]) or budget.spent()
                                     or change_bound(best[0], steps - best[1]) >= -opts.absolute_gap):
                continue
            if best is not None:
                best[2].restore()
                sess.multipliers = best[3]
            # the first start is solved whole (the decision needs it), the other within the budget
            cap = None if best is None else budget.iterations
            warm, failed = True if best is not None else "far" if self.warm_first_start else False, sess.warm_fallbacks
            r = solve(m, opts, limit, fixed_steps=steps, warm=warm, iterations=cap)
            if best is None and sess.warm_fallbacks > failed:
                self.warm_first_start = False
            budget.charge(r)
            if r.has_solution and (best is None or r.objective < best[0].objective):
                best = (r, steps, F.ModelSnapshot(m), sess.multipliers)
        if best is None:
            return None
        best[2].restore()
        sess.multipliers = best[3]
        out = local_search(m, opts, limit, best[1], bound=bound, swaps=True, budget=budget, relative=True,
                           solved=best[0])
        return None if out is None else out[1]

    def _improve(self, value: float, left: float) -> SolveResult | None:
        """BONMIN below ``value`` from the model's point within ``left`` seconds; the model is left at
        the cheaper of the two points (None: BONMIN found nothing cheaper)."""
        m, opts = self.model, self.options
        keep = F.ModelSnapshot(m)
        run = dataclasses.replace(opts, num_resolve_at_root=0, extra=(("bonmin.warm_start", "optimum"), *opts.extra))
        r = solve(m, run, left, "bonmin", cutoff=value - opts.absolute_gap)
        if r.has_solution and r.objective < value - 1e-9:
            polished = solve(m, opts, self.nlp_limit_s, fixed_steps=self.rounded_steps(), warm=True)
            if polished.has_solution and polished.objective < value:
                return dataclasses.replace(polished, seconds=r.seconds + polished.seconds)
        keep.restore()
        return None

    def _decision(self, inp: StepInput, res: SolveResult, bound: float, t0: float, how: str,
                  status: Status, relaxation_s: float) -> Decision:
        gap = relaxation_gap_pct(res.objective, bound)
        d = self.decision_from_model(inp, res, status=status,
                                     message=f"{how}; relaxation bound {bound:.6g}, gap {gap:.3g} %")
        return dataclasses.replace(d, bound=bound, seconds=time.perf_counter() - t0, overhead_seconds=0.0,
                                   extra={"relaxation_s": relaxation_s})


__all__ = ["Budget", "DescentController", "change_bound", "is_circle", "local_search", "relaxation_gap_pct"]
