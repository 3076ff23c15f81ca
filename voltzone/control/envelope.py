"""The envelope of a solved model: its optimal value's gradient and Hessian in held targets.

A zone pulled to targets z by rho/2 |s - z|^2 has an optimal value whose gradient and Hessian in z
come from the KKT system of one Ipopt solve at its active set (the sensitivity of the solution to
z).  This is the maths of the ``exchange`` coordination's curvature and Newton rounds; the solver
backend (:mod:`voltzone.control.backends`) only solves.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
import pyomo.environ as pyo
from scipy import sparse
from scipy.sparse.linalg import splu

from voltzone.control.backends import IPOPT_DONE, NlSession, SolveResult, session
from voltzone.control.options import SolverOptions
from voltzone.control.status import Status

logger = logging.getLogger(__name__)


ACTIVE_TOL = 1e-6
"""a constraint or bound this close to its limit is in the active set of :func:`envelope`"""


def prepare_sensitivity(model: pyo.ConcreteModel) -> None:
    """Build the KKT functions of :func:`envelope` for a model before its first step."""
    sess, _ = session(model)
    if not hasattr(sess, "kkt"):
        sess.kkt = KktParts(sess)


class KktParts:
    """The Hessian of the Lagrangian and the constraint Jacobian of a session as casadi functions of
    (x, parameters, multipliers) that return their structural nonzeros, with the (row, column) of each."""

    def __init__(self, sess: NlSession) -> None:
        import casadi

        lam = casadi.SX.sym("lam", sess.g.shape[0])
        hess = casadi.hessian(sess.f + casadi.dot(lam, sess.g), sess.x)[0]
        jac = casadi.jacobian(sess.g, sess.x)
        self.h_row, self.h_col = (np.asarray(a, dtype=int) for a in hess.sparsity().get_triplet())
        self.j_row, self.j_col = (np.asarray(a, dtype=int) for a in jac.sparsity().get_triplet())
        self.fun = casadi.Function("kkt_nz", [sess.x, sess.p, lam],
                                   [casadi.vertcat(*hess.nonzeros()), casadi.vertcat(*jac.nonzeros())])

    def values(self, x: np.ndarray, p: np.ndarray, lam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The nonzeros at the point ``x``, the parameters ``p`` and the constraint multipliers ``lam``."""
        h, j = self.fun(x, p, lam)
        return np.asarray(h).ravel(), np.asarray(j).ravel()


def _kkt_solve(parts: KktParts, h_val: np.ndarray, j_val: np.ndarray, shape: tuple[int, int], free: np.ndarray,
               rows_g: np.ndarray, tpos: list[int], dense_max: int, forces: np.ndarray) -> np.ndarray:
    """Solve [H_ff + reg I, A_f'; A_f, -reg I] [dx_f; dmu] = -[H_ft; A_t] (see :func:`envelope`): H the
    Hessian of the Lagrangian and A the active constraint rows ``rows_g`` (nonzeros ``h_val``, ``j_val``),
    f the ``free`` variables, t the targets ``tpos``; then one more column per index into ``free`` of
    ``forces``: a unit force on that variable, [e; 0].  Active rows without a free variable constrain
    nothing that moves and are left out; a tiny regularisation keeps the system regular where active
    rows repeat each other."""
    nx, ng = shape
    reg = 1e-10
    nf = len(free)
    if nx <= dense_max:
        hess = np.zeros((nx, nx))
        hess[parts.h_row, parts.h_col] = h_val
        jac = np.zeros((ng, nx))
        jac[parts.j_row, parts.j_col] = j_val
        act = jac[rows_g]
        act = act[np.any(act[:, free] != 0.0, axis=1)]
        na = len(act)
        kkt = np.zeros((nf + na, nf + na))
        kkt[:nf, :nf] = hess[np.ix_(free, free)] + reg * np.eye(nf)
        kkt[nf:, :nf] = act[:, free]
        kkt[:nf, nf:] = act[:, free].T
        kkt[nf:, nf:] = -reg * np.eye(na)
        push = np.zeros((nf + na, len(forces)))
        push[forces, np.arange(len(forces))] = 1.0
        return np.linalg.solve(kkt, np.hstack([-np.vstack([hess[np.ix_(free, tpos)], act[:, tpos]]), push]))
    # sparse: the system's triplets picked out of H's and A's by index arithmetic, one sparse LU
    col = np.full(nx, -1)
    col[free] = np.arange(len(free))
    tcol = np.full(nx, -1)
    tcol[tpos] = np.arange(len(tpos))
    active = np.zeros(ng, dtype=bool)
    active[rows_g] = True
    jr, jc = parts.j_row, parts.j_col
    in_act = active[jr]
    moving_rows = np.unique(jr[in_act & (col[jc] >= 0) & (j_val != 0.0)])  # as the dense path: by value
    row = np.full(ng, -1)
    row[moving_rows] = np.arange(len(moving_rows))
    na = len(moving_rows)
    hr, hc = col[parts.h_row], col[parts.h_col]
    hh = (hr >= 0) & (hc >= 0)
    ja = (row[jr] >= 0) & (col[jc] >= 0)
    a_r, a_c, a_v = row[jr[ja]] + nf, col[jc[ja]], j_val[ja]
    diag = np.arange(nf + na)
    kkt = sparse.csc_array((np.concatenate([h_val[hh], a_v, a_v, np.r_[np.full(nf, reg), np.full(na, -reg)]]),
                            (np.concatenate([hr[hh], a_r, a_c, diag]), np.concatenate([hc[hh], a_c, a_r, diag]))),
                           shape=(nf + na, nf + na))
    rhs = np.zeros((nf + na, len(tpos) + len(forces)))
    rhs[forces, len(tpos) + np.arange(len(forces))] = 1.0
    ht = (hr >= 0) & (tcol[parts.h_col] >= 0)
    np.add.at(rhs, (hr[ht], tcol[parts.h_col][ht]), -h_val[ht])
    jt = (row[jr] >= 0) & (tcol[jc] >= 0)
    np.add.at(rhs, (row[jr[jt]] + nf, tcol[jc[jt]]), -j_val[jt])
    return splu(kkt).solve(rhs)


@dataclass(frozen=True)
class Envelope:
    """One solve of a model pulled to targets z by rho/2 |copies - z|^2, and its sensitivity."""

    result: SolveResult
    copies: np.ndarray
    """s*(z): the copies at the solution"""
    hessian: np.ndarray
    """E = rho (I - ds*/dz): the Hessian of the optimal value in z (objective units per unit^2)"""
    watched: np.ndarray | None = None
    """the values of the ``watched`` variables at the solution"""
    watched_sensitivity: np.ndarray | None = None
    """their derivatives in the targets at the solution's active set (one row per watched variable)"""
    watched_compliance: np.ndarray | None = None
    """how far each watched variable moves under a unit force on it (unit^2 per objective unit), the
    targets held: a limit it is pushed past by d costs about d^2 / (2 compliance) to hold (0: it does
    not move, held or at an active bound)"""


def envelope(
    model: pyo.ConcreteModel,
    opts: SolverOptions,
    time_limit_s: float,
    held: list[tuple[pyo.Var, float]],
    targets: list[pyo.Var],
    copies: list[pyo.Var],
    rho: float,
    watched: list[pyo.Var] = (),
) -> Envelope | None:
    """Solve a model whose objective pulls its ``copies`` to ``targets`` with rho/2 |copies - targets|^2
    (continuous, Ipopt) and differentiate the solution in the targets (also the ``watched`` variables').

    ``held``: (Pyomo variable, value) pairs held for this solve besides the model's own held
    variables (``rho`` and the targets are held by the model).  The optimal value as a function of
    the targets z is the Moreau envelope of the value function V(s) of the copies; its gradient is
    rho (z - s*) and its Hessian E = rho (I - ds*/dz).  ds*/dz comes from the KKT system at the
    solution with its active set: [H A'; A 0] [dx; dmu] = [0; e_z], H the Hessian of the Lagrangian,
    A the active constraints and bounds.  The result's ``step_gradient`` and ``step_curvature`` are
    the optimal value's slope in each ``held`` value and the objective's curvature there, in the
    order of ``held``.  On success the solution is loaded into the model.  None if the solve fails
    or the KKT matrix is singular.
    """

    t0 = time.perf_counter()
    sess, build = session(model)
    lbx, ubx = sess.bounds()
    for var, val in held:
        if id(var) in sess.position:
            lbx[sess.position[id(var)]] = ubx[sess.position[id(var)]] = val
    tpos = [sess.position[id(v)] for v in targets]
    cpos = [sess.position.get(id(v)) for v in copies]
    t1 = time.perf_counter()
    out, ret, _ = sess.ipopt(opts, time_limit_s, lbx, ubx, warm=True)
    seconds = time.perf_counter() - t1
    if ret not in IPOPT_DONE:
        if logger.isEnabledFor(logging.DEBUG):
            logger.debug(f"[envelope] {ret}")
        return None
    x = np.asarray(out["x"]).ravel()
    lam_g = np.asarray(out["lam_g"]).ravel()
    if not hasattr(sess, "kkt"):
        sess.kkt = KktParts(sess)
    parts = sess.kkt
    h_val, j_val = parts.values(x, sess.parameter_values(), lam_g)
    # the active set from the primal slacks: Ipopt's barrier leaves multipliers of ~1e-7 on
    # constraints far from their bounds, so their size would mark inactive rows as active
    g = np.asarray(out["g"]).ravel()
    near = ACTIVE_TOL
    rows_g = np.flatnonzero((sess.lbg == sess.ubg) | (g - sess.lbg <= near) | (sess.ubg - g <= near))
    rows_x = np.flatnonzero((lbx == ubx) | (x - lbx <= near) | (ubx - x <= near))
    # the held variables and those at an active bound do not move (dx = 0), except the targets (dx = e_z):
    # the system is solved for the free variables only (:func:`_kkt_solve`)
    nx = len(x)
    fixed = np.zeros(nx, dtype=bool)
    fixed[rows_x] = True
    free = np.flatnonzero(~fixed)
    free_at = np.full(nx, -1)
    free_at[free] = np.arange(len(free))
    wpos = [sess.position.get(id(v)) for v in watched]
    pushed = [k for k, p in enumerate(wpos) if p is not None and free_at[p] >= 0]
    try:
        with np.errstate(all="raise"):
            sol_f = _kkt_solve(parts, h_val, j_val, (nx, len(sess.lbg)), free, rows_g, tpos, opts.dense_kkt_max,
                               np.array([free_at[wpos[k]] for k in pushed], dtype=int))
        if not np.all(np.isfinite(sol_f)):
            raise FloatingPointError("non-finite sensitivity")
    except (np.linalg.LinAlgError, RuntimeError, FloatingPointError) as exc:
        if logger.isEnabledFor(logging.DEBUG):
            logger.debug(f"[envelope] KKT: {exc}")
        return None
    nf = len(free)
    n = len(tpos)
    dx = np.zeros((nx, n))
    dx[free] = sol_f[:nf, :n]
    compliance = np.zeros(len(wpos))
    compliance[pushed] = sol_f[[free_at[wpos[k]] for k in pushed], n + np.arange(len(pushed))]
    dx[tpos, np.arange(n)] = 1.0
    ds = np.array([dx[p] if p is not None else np.zeros(n) for p in cpos])
    w_val = np.array([x[p] if p is not None else float(v.value) for p, v in zip(wpos, watched, strict=True)])
    w_sens = np.array([dx[p] if p is not None else np.zeros(n) for p in wpos]).reshape(len(wpos), n)
    for var, val in zip(sess.variables, x, strict=True):
        var.set_value(float(val), skip_validation=True)
    s_star = np.array([float(v.value) for v in copies])
    # what moving a held bank costs, to first order (nan: not in the model)
    grad, curv = sess.held_slopes(out, x, np.array([sess.position.get(id(var), -1) for var, _ in held], dtype=int))
    result = SolveResult(Status.OPTIMAL, float(out["f"]), None, seconds,
                         build + time.perf_counter() - t0 - seconds, None, "ipopt", ret, grad, curv)
    return Envelope(result, s_star, rho * (np.eye(n) - ds), w_val, w_sens, compliance)


def value_curvature(
    model: pyo.ConcreteModel,
    opts: SolverOptions,
    time_limit_s: float,
    held: list[tuple[pyo.Var, float]],
    targets: list[pyo.Var],
    copies: list[pyo.Var],
    rho: float,
) -> np.ndarray | None:
    """Hessian of the value function V(s) of a model's ``copies`` (see :func:`envelope`).

    From the envelope's E by :func:`unsmoothed` (a copy that cannot move gets 99 rho).  The
    solution is left in the model.  None if :func:`envelope` fails.
    """
    env = envelope(model, opts, time_limit_s, held, targets, copies, rho)
    return None if env is None else unsmoothed(env.hessian, rho)


def unsmoothed(e: np.ndarray, rho: float) -> np.ndarray:
    """The Hessian of a value function from that of its Moreau envelope with penalty ``rho``:
    E (I - E / rho)^-1, through E's eigenvalues clipped to [0, 0.99 rho]."""
    w, v = np.linalg.eigh(0.5 * (e + e.T))
    w = np.clip(w, 0.0, 0.99 * rho)
    return (v * (w / (1.0 - w / rho))) @ v.T



__all__ = ["Envelope", "envelope", "value_curvature", "unsmoothed", "prepare_sensitivity"]
