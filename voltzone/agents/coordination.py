"""Consensus on the duplicated boundary voltages (the maths of ``exchange``; see docs/decentralized.md).

Every zone models its own buses and its boundary buses (the neighbours' buses at the ends of
its tie lines).  A *shared* bus b is modelled by every zone in ``holders(b)``: its owner and the
zones it borders.  Each zone adds to its objective, for x in {V_b, theta_b},

    lambda_x (x - z_x) + rho / 2 (x - z_x)^2

where z_x is the mean of the holders' values from the last round and lambda_x the zone's
multiplier; after each round lambda_x += rho (x^ - z_x) (ADMM), with the over-relaxed value
x^ = alpha x + (1 - alpha) z_prev.  rho adapts by an increasing rule suited to non-convex
problems: doubled (up to ``rho_max``) whenever the primal residual max|x - z| has not shrunk by 10 %
over the last ``stall_rounds`` rounds (:class:`Coordination` holds these constants).  Residual
balancing (Boyd et al., 2011, 3.4.1) does not suit these units: with angles and voltages in pu
its dual residual rho max|z - z_prev| dominates early and drives rho down until the primal
residual stalls.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import pyomo.environ as pyo
from scipy import sparse

from voltzone.control.formulation import V_BOUNDS_PU, declare_parameters, hold

REACTIVE_WALLS = ("generators", "all", "none")


@dataclass(frozen=True)
class Coordination:
    """The constants of the coordination maths (objective units per pu^2 or rad^2 for penalties)."""

    rho0: float = 1e3
    """initial ADMM penalty: a large one (1e5-1e6) makes the copies agree at once but far from the
    optimum (the multipliers have not converged); this one converges close to it"""
    rho_max: float = 1e6
    """largest ADMM penalty, and the largest eigenvalue kept in the integer round's curvature"""
    stall_rounds: int = 20
    """rounds over which the primal residual must shrink by 10 %, or rho doubles"""
    curvature_rho: float = 1e6
    """penalty of the solves that measure a zone's curvature (voltzone.control.envelope.value_curvature)"""
    curvature_floor: float = 1.0
    """smallest eigenvalue kept in the integer round's penalty"""
    newton_rho: float = 1e6
    """penalty pulling a zone's copies to the common targets in the Newton rounds: the copies end
    within |gradient| / newton_rho of the targets"""
    newton_rho_max: float = 1e8
    """largest penalty of the Newton rounds.  Between the multiplier updates of a candidate the copies'
    spread shrinks by about H / (H + rho) at a zone curvature H in them; where an update leaves more
    than ``multiplier_stall`` of the spread at the previous one (a stressed step: zones at their band
    walls and reactive limits, H far above newton_rho), the penalty grows tenfold for the rest of the step"""
    multiplier_stall: float = 0.5
    """the share of the copies' spread that a multiplier update may leave before the penalty grows"""
    newton_max_step: float = 0.01
    """largest change of a target in the first Newton round of a candidate (pu or rad): the trust
    radius, doubled after each accepted step that went the whole radius, cut fourfold after a rejected one"""
    newton_max_radius: float = 0.08
    """largest trust radius of the Newton rounds (pu or rad)"""
    newton_min_radius: float = 0.01
    """smallest trust radius a rejected step cuts it to (pu or rad)"""
    newton_damping: tuple[float, float, float] = (1.0, 1e-3, 1e9)
    """Levenberg-Marquardt damping: start, smallest, largest"""
    backtrack: tuple[float, float] = (0.1, 0.5)
    """bounds of :meth:`NewtonModel.backtrack` (the usual safeguards of a quadratic line search)"""
    newton_walls: bool = True
    """each zone sends the :class:`Walls` of its envelope (the band limits within reach) and the Newton
    model holds them; off: the second-order model alone"""
    limit_walls: bool = True
    """the walls also hold the output limits of the zones' free-P generators (with ``newton_walls``)"""
    reactive_walls: str = "generators"
    """... and the reactive limits of their free-Q generators (``generators``), of every SVC
    (``all``) or of none (``none``): past one a zone's voltages lose that means, which its envelope
    at the last active set does not see"""

    def check(self, source: str = "settings") -> None:
        """Refuse constants that cannot work, naming the field (InputError)."""
        from voltzone.errors import InputError

        for name in ("rho0", "rho_max", "curvature_rho", "curvature_floor", "newton_rho", "newton_rho_max",
                     "newton_max_step", "newton_max_radius", "newton_min_radius"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not 0 < v < float("inf"):
                raise InputError(source, f"coordination.{name}", v, "must be a positive number")
        if self.rho0 > self.rho_max:
            raise InputError(source, "coordination.rho0", self.rho0, f"exceeds rho_max={self.rho_max:g}")
        if self.newton_rho > self.newton_rho_max:
            raise InputError(source, "coordination.newton_rho", self.newton_rho,
                             f"exceeds newton_rho_max={self.newton_rho_max:g}")
        if isinstance(self.multiplier_stall, bool) or not isinstance(self.multiplier_stall, int | float) \
                or not 0 < self.multiplier_stall <= 1:
            raise InputError(source, "coordination.multiplier_stall", self.multiplier_stall, "must lie in (0, 1]")
        if self.newton_max_step > self.newton_max_radius:
            raise InputError(source, "coordination.newton_max_step", self.newton_max_step, "exceeds newton_max_radius")
        if isinstance(self.stall_rounds, bool) or not isinstance(self.stall_rounds, int) or self.stall_rounds < 1:
            raise InputError(source, "coordination.stall_rounds", self.stall_rounds, "must be a whole number >= 1")
        start, low, high = self.newton_damping
        if not 0 < low <= start <= high:
            raise InputError(source, "coordination.newton_damping", self.newton_damping,
                             "needs 0 < smallest <= start <= largest")
        for name in ("newton_walls", "limit_walls"):
            if not isinstance(getattr(self, name), bool):
                raise InputError(source, f"coordination.{name}", getattr(self, name), "must be true or false")
        if self.reactive_walls not in REACTIVE_WALLS:
            raise InputError(source, "coordination.reactive_walls", self.reactive_walls,
                             f"known: {', '.join(REACTIVE_WALLS)}")
        lo, hi = self.backtrack
        if not 0 < lo <= hi < 1:
            raise InputError(source, "coordination.backtrack", self.backtrack, "needs 0 < low <= high < 1")


@dataclass
class ConsensusState:
    shared: list[int]  # bus ids this zone models and shares
    z_vm: dict[int, float]
    z_va: dict[int, float]
    lam_vm: dict[int, float]
    lam_va: dict[int, float]
    rho: float = Coordination.rho0
    history: list[float] = field(default_factory=list)
    """primal residuals since rho last changed"""


FULL_CURVATURE_MAX = 100
"""shared copies (V and theta of the shared buses) up to which the penalty matrix is held entry by
entry; above, as a floor times I plus :data:`CURVATURE_RANK` directions (:func:`add_consensus_terms`)"""
CURVATURE_RANK = 24


def add_consensus_terms(m: pyo.ConcreteModel, shared_positions: list[int], curvature: bool = False,
                        rho0: float = Coordination.rho0) -> None:
    """Declare the consensus targets, multipliers and penalty (held variables) and the objective term.

    The penalty is 1/2 d' Q d over the deviations d = x - z of the shared copies, ordered
    [V of the shared buses, theta of the shared buses].  In the ADMM rounds Q = rho I; with
    ``curvature`` Q is a matrix (held as parameters), so the integer round can put the
    neighbours' curvature there (:func:`load_curvature`): entry by entry up to
    :data:`FULL_CURVATURE_MAX` copies, above as f I + sum_k w_k (u_k' d)^2, the link r_k = u_k' d a
    constraint per direction: a full matrix of n copies costs every Hessian n^2 entries, whose
    symbolic derivatives take minutes to build at a few hundred copies.
    """
    m.SH = pyo.Set(initialize=shared_positions, ordered=True)
    for name in ("z_vm", "z_va", "l_vm", "l_va"):
        setattr(m, name, pyo.Var(m.SH, initialize=0.0, bounds=(0.0, 0.0)))
    m.rho = pyo.Var(initialize=rho0, bounds=(rho0, rho0))
    dev = [m.vm[i] - m.z_vm[i] for i in m.SH] + [m.va[i] - m.z_va[i] for i in m.SH]
    linear = sum(m.l_vm[i] * (m.vm[i] - m.z_vm[i]) + m.l_va[i] * (m.va[i] - m.z_va[i]) for i in m.SH)
    n = len(dev)
    if curvature and n <= FULL_CURVATURE_MAX:
        m.QP = pyo.Set(initialize=[(a, b) for a in range(n) for b in range(a + 1, n)], dimen=2, ordered=True)
        m.q_diag = pyo.Var(range(n), initialize=rho0, bounds=(rho0, rho0))
        m.q_off = pyo.Var(m.QP, initialize=0.0, bounds=(0.0, 0.0))
        quad = sum(0.5 * m.q_diag[a] * dev[a] ** 2 for a in range(n)) + sum(
            m.q_off[a, b] * dev[a] * dev[b] for a, b in m.QP)
        declare_parameters(m, "q_diag", "q_off")
    elif curvature:
        m.QR = pyo.RangeSet(0, CURVATURE_RANK - 1)
        m.q_floor = pyo.Var(initialize=rho0, bounds=(rho0, rho0))
        m.q_w = pyo.Var(m.QR, initialize=0.0, bounds=(0.0, 0.0))
        m.q_u = pyo.Var(range(n), m.QR, initialize=0.0, bounds=(0.0, 0.0))
        m.q_r = pyo.Var(m.QR, initialize=0.0)
        m.q_link = pyo.Constraint(m.QR, rule=lambda m, k: m.q_r[k] == sum(m.q_u[a, k] * dev[a] for a in range(n)))
        quad = 0.5 * m.q_floor * sum(d**2 for d in dev) + sum(0.5 * m.q_w[k] * m.q_r[k] ** 2 for k in m.QR)
        declare_parameters(m, "q_floor", "q_w", "q_u")
    else:
        quad = sum(0.5 * m.rho * d**2 for d in dev)
    m.coordination.set_value(linear + quad)
    m.structure_version += 1


def free_boundary(m: pyo.ConcreteModel) -> None:
    """Let the boundary voltages move (exchange): they are tied to the neighbours by the consensus term."""
    for i in m.BND:
        m.vm[i].setlb(V_BOUNDS_PU[0])
        m.vm[i].setub(V_BOUNDS_PU[1])
        m.va[i].setlb(-np.pi)
        m.va[i].setub(np.pi)


_Q_LOADED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
"""model -> the rho its penalty matrix holds as rho I (None: a curvature matrix)"""


def load_consensus(m: pyo.ConcreteModel, state: ConsensusState) -> None:
    """Targets, multipliers and the penalty rho I of the ADMM rounds."""
    idx = m.grid.bus_index
    for b in state.shared:
        i = idx[b]
        hold(m.z_vm[i], state.z_vm[b])
        hold(m.z_va[i], state.z_va[b])
        hold(m.l_vm[i], state.lam_vm[b])
        hold(m.l_va[i], state.lam_va[b])
    hold(m.rho, state.rho)
    # the matrix penalty rho I (only these two functions hold its entries): a 20-bus boundary has
    # 820 of them, held again every Newton round at the same rho before
    if hasattr(m, "q_diag") and _Q_LOADED.get(m) != state.rho:
        for a in m.q_diag:
            hold(m.q_diag[a], state.rho)
        for ab in m.QP:
            hold(m.q_off[ab], 0.0)
        _Q_LOADED[m] = state.rho
    elif hasattr(m, "q_floor") and _Q_LOADED.get(m) != state.rho:
        hold(m.q_floor, state.rho)
        for k in m.QR:
            hold(m.q_w[k], 0.0)
        _Q_LOADED[m] = state.rho


def load_curvature(m: pyo.ConcreteModel, q: np.ndarray) -> None:
    """Put the matrix ``q`` (symmetric, in the order of :func:`add_consensus_terms`) in the penalty:
    in the directions form, its largest :data:`CURVATURE_RANK` eigenvalues above the next one,
    which is the floor (exact where q has no more distinct eigenvalues above its least)."""
    _Q_LOADED[m] = None
    if hasattr(m, "q_floor"):
        w, u = np.linalg.eigh(0.5 * (q + q.T))
        r = min(len(m.QR), len(w) - 1)
        floor = float(w[-r - 1])
        hold(m.q_floor, floor)
        for k in m.QR:
            j = len(w) - 1 - k
            top = k < r
            hold(m.q_w[k], float(w[j] - floor) if top else 0.0)
            for a in range(len(w)):
                hold(m.q_u[a, k], float(u[a, j]) if top else 0.0)
        return
    for a in m.q_diag:
        hold(m.q_diag[a], float(q[a, a]))
    for a, b in m.QP:
        hold(m.q_off[a, b], float(q[a, b]))


def shared_variables(m: pyo.ConcreteModel) -> list:
    """The model's shared copies in the order of the penalty: V of the shared buses, then theta."""
    return [m.vm[i] for i in m.SH] + [m.va[i] for i in m.SH]


def target_variables(m: pyo.ConcreteModel) -> list:
    """The targets z of the shared copies, in the order of :func:`shared_variables`."""
    return [m.z_vm[i] for i in m.SH] + [m.z_va[i] for i in m.SH]


def coordination_variables(m: pyo.ConcreteModel) -> list:
    """The held variables of the consensus term (targets, multipliers, penalty)."""
    out = [m.rho] + [v[i] for v in (m.z_vm, m.z_va, m.l_vm, m.l_va) for i in m.SH]
    if hasattr(m, "q_diag"):
        out += [m.q_diag[a] for a in m.q_diag] + [m.q_off[ab] for ab in m.QP]
    if hasattr(m, "q_floor"):
        out += [m.q_floor, *m.q_w.values(), *m.q_u.values()]
    return out


def spread(states: list[dict[int, tuple[float, float]]]) -> tuple[float, float]:
    """Largest |x - mean of the holders' x| over all shared buses, for V (pu) and theta (rad).

    Computed from every zone's boundary message of a round, so every zone gets the same number.
    """
    by_bus: dict[int, list[tuple[float, float]]] = {}
    for st in states:
        for b, va in st.items():
            by_bus.setdefault(b, []).append(va)
    pv = pa = 0.0
    for vals in by_bus.values():
        if len(vals) < 2:
            continue
        arr = np.asarray(vals)
        dev = np.abs(arr - arr.mean(axis=0)).max(axis=0)
        pv, pa = max(pv, float(dev[0])), max(pa, float(dev[1]))
    return pv, pa


def update(state: ConsensusState, mine: dict[int, tuple[float, float]],
           others: list[dict[int, tuple[float, float]]], global_spread: float | None = None,
           alpha: float = 1.0, c: Coordination = Coordination()) -> tuple[float, float]:
    """One ADMM update from this zone's values and the holders' values; returns (primal, dual) residuals.

    The penalty rule is driven by the zone's own residual, or by ``global_spread`` (the same number
    in every zone, see :func:`spread`), which keeps rho equal in all zones as the plain-mean z-update
    assumes; the agents use their own residual (it ended closer to the centralized objective).
    """
    z_prev_vm, z_prev_va = dict(state.z_vm), dict(state.z_va)
    primal = dual = 0.0
    for b in state.shared:
        vals = [mine[b]] + [o[b] for o in others if b in o]
        # over-relaxation (Boyd et al., 2011, 3.4.3): x^ = alpha x + (1 - alpha) z_prev
        zp = (z_prev_vm[b], z_prev_va[b])
        rel = [(alpha * v + (1 - alpha) * zp[0], alpha * a + (1 - alpha) * zp[1]) for v, a in vals]
        zv = float(np.mean([v for v, _ in rel]))
        za = float(np.mean([a for _, a in rel]))
        state.z_vm[b], state.z_va[b] = zv, za
        state.lam_vm[b] += state.rho * (rel[0][0] - zv)
        state.lam_va[b] += state.rho * (rel[0][1] - za)
        primal = max(primal, max(abs(v - zv) for v, _ in vals), max(abs(a - za) for _, a in vals))
        dual = max(dual, state.rho * abs(zv - z_prev_vm[b]), state.rho * abs(za - z_prev_va[b]))
    driver = primal if global_spread is None else global_spread
    state.history.append(driver)
    if len(state.history) > c.stall_rounds and driver > 0.9 * state.history[-c.stall_rounds - 1]:
        state.rho = min(2.0 * state.rho, c.rho_max)
        state.history.clear()
    return primal, dual


def combined_curvature(shared: list[int], shared_of: dict[int, list[int]], theirs: dict[int, np.ndarray | None],
                       rho: float, c: Coordination = Coordination()) -> np.ndarray:
    """The integer round's penalty matrix of a zone: the sum of its neighbours' value-function
    Hessians, each restricted to the shared buses the zone models too.

    ``theirs``: zone -> its Hessian over its own shared copies (order of :func:`add_consensus_terms`
    with ``shared_of[zone]``), or None (not received: rho on those copies).  Made positive definite
    by clipping its eigenvalues to [``c.curvature_floor``, ``c.rho_max``], so the zonal MINLP stays bounded.
    """
    n = len(shared)
    pos = {b: a for a, b in enumerate(shared)}
    q = np.zeros((2 * n, 2 * n))
    for z, h in theirs.items():
        their = shared_of.get(z, [])
        common = [b for b in their if b in pos]
        mine = [pos[b] for b in common] + [n + pos[b] for b in common]
        if h is None:
            q[mine, mine] += rho
            continue
        tpos = {b: a for a, b in enumerate(their)}
        idx = [tpos[b] for b in common] + [len(their) + tpos[b] for b in common]
        q[np.ix_(mine, mine)] += h[np.ix_(idx, idx)]
    w, v = np.linalg.eigh(0.5 * (q + q.T))
    return (v * np.clip(w, c.curvature_floor, c.rho_max)) @ v.T


@dataclass(frozen=True)
class Walls:
    """A zone's soft limits that the active set of its envelope leaves out: the voltage band of the
    buses inside it that a target step within the largest trust radius could push out.  Wall i costs
    w_i max(0, a_i + s_i' dz)^2: a_i the margin (pu, <= 0 inside the band), s_i its derivative in the
    zone's targets (order of :func:`shared_variables`), w_i the band's weight (objective units per pu^2).
    Without them the second-order model of an envelope is flat up to a band limit and steep past it
    (w_v), so its steps overshoot the limit and are rejected round after round."""

    margin: np.ndarray
    weight: np.ndarray
    rows: np.ndarray
    """(walls, targets): the sensitivities s_i"""

    @classmethod
    def near(cls, margins: np.ndarray, rows: np.ndarray, weights: np.ndarray | float, reach: float) -> Walls:
        """The walls a step of at most ``reach`` per target can get to: a_i + reach |s_i|_1 > 0."""
        keep = margins + reach * np.abs(rows).sum(axis=1) > 0.0
        return cls(margins[keep], np.broadcast_to(np.asarray(weights, dtype=float), margins.shape)[keep], rows[keep])

    def flat(self) -> list[float]:
        """Row by row [a_i, w_i, s_i...] (a boundary message's ``walls``)."""
        return [float(x) for x in np.column_stack([self.margin, self.weight, self.rows]).ravel()]

    @classmethod
    def of_flat(cls, flat: list, n: int) -> Walls | None:
        """From :meth:`flat` with ``n`` targets; None if the numbers do not fit."""
        if not isinstance(flat, list) or len(flat) % (n + 2):
            return None
        arr = np.asarray(flat, dtype=float).reshape(-1, n + 2)
        if np.any(arr[:, 1] < 0.0):
            return None
        return cls(arr[:, 0], arr[:, 1], arr[:, 2:])


class ZoneEnvelope(NamedTuple):
    """What a zone sends of its envelope in the targets of its copies (order of ``shared_variables``)."""

    hessian: np.ndarray
    gradient: np.ndarray
    value: float
    """its optimal value (objective units)"""
    walls: Walls | None = None
    bank_slopes: dict[int, tuple[float, float]] | None = None
    """steps held: bank bus -> (the value's slope per step, the objective's own curvature per step^2),
    what a move of that bank costs to first order (:func:`voltzone.agents.candidates.swap_bound`)"""


class NewtonModel:
    """The summed second-order model of every zone's envelope on the common targets z of the shared
    buses, built once a round from the same messages in every zone (so all get the same numbers).

    Zone j's optimal value as a function of the targets of its copies, V_j(z), has gradient g_j and
    Hessian E_j (:func:`voltzone.control.envelope.envelope`; order: V of ``shared_of[j]``, then
    theta).  The model of sum_j V_j has gradient g = sum_j P_j' g_j and Hessian K = sum_j P_j' E_j P_j,
    P_j picking zone j's copies out of z, plus the zones' :class:`Walls` (piecewise quadratic, 0 at z).
    """

    def __init__(self, shared_of: dict[int, list[int]], data: dict[int, tuple[np.ndarray, np.ndarray]],
                 walls: dict[int, Walls] | None = None) -> None:
        self.buses = sorted(set().union(*(set(shared_of[z]) for z in data)))
        self.pos = {b: k for k, b in enumerate(self.buses)}
        n = len(self.buses)
        self.k_mat = np.zeros((2 * n, 2 * n))
        self.grad = np.zeros(2 * n)
        # a zone's walls move only its own copies: their rows are held sparse (as dense rows across
        # every target of the sum, the walls of a large grid's zones outgrew the zone models)
        margins, weights, at, cols, vals = [np.zeros(0)], [np.zeros(0)], [np.zeros(0, int)], [np.zeros(0, int)], \
            [np.zeros(0)]
        for z in sorted(data):
            e, g = data[z]
            idx = [self.pos[b] for b in shared_of[z]] + [n + self.pos[b] for b in shared_of[z]]
            self.k_mat[np.ix_(idx, idx)] += 0.5 * (e + e.T)
            self.grad[idx] += g
            w = (walls or {}).get(z)
            if w is not None and len(w.margin):
                r, c = np.nonzero(w.rows)
                at.append(sum(len(m) for m in margins) + r)
                cols.append(np.asarray(idx, dtype=int)[c])
                vals.append(w.rows[r, c])
                margins.append(w.margin)
                weights.append(w.weight)
        self.wall_margin, self.wall_weight = np.concatenate(margins), np.concatenate(weights)
        self.wall_rows = sparse.csr_array((np.concatenate(vals), (np.concatenate(at), np.concatenate(cols))),
                                          shape=(len(self.wall_margin), 2 * n))
        self._eig: tuple[np.ndarray, np.ndarray] | None = None

    def _wall_cost(self, dz: np.ndarray) -> float:
        r = np.maximum(self.wall_margin + self.wall_rows @ dz, 0.0)
        return float(self.wall_weight @ r**2)

    def _past_walls(self, k_mat: np.ndarray, dz: np.ndarray) -> np.ndarray:
        """The minimum of g'd + d'K d / 2 + the walls' cost (convex: ``k_mat`` positive definite), by
        Newton's method on the walls each point is past (a semismooth Newton iteration) with an
        Armijo line search, from the minimum ``dz`` without walls."""

        def cost(d: np.ndarray) -> float:
            return float(self.grad @ d + 0.5 * d @ k_mat @ d) + self._wall_cost(d)

        s, a, w = self.wall_rows, self.wall_margin, self.wall_weight
        for _ in range(50):
            r = a + s @ dz
            on = np.flatnonzero(r > 0.0)
            s_on = s[on]
            sw = sparse.diags_array(2.0 * w[on]) @ s_on
            grad = self.grad + k_mat @ dz + sw.T @ r[on]
            d = -np.linalg.solve(k_mat + (sw.T @ s_on).toarray(), grad)
            slope, base, t = float(grad @ d), cost(dz), 1.0
            while cost(dz + t * d) > base + 1e-4 * t * slope and t > 1e-6:
                t *= 0.5
            dz = dz + t * d
            if t * float(np.max(np.abs(d), initial=0.0)) <= 1e-9:
                break
        return dz

    def vector(self, step: dict[int, tuple[float, float]]) -> np.ndarray:
        """``step`` (bus -> (dV, dtheta)) as a vector of the model's order (buses it lacks left out)."""
        n = len(self.buses)
        dz = np.zeros(2 * n)
        for b, (dv, da) in step.items():
            if b in self.pos:
                dz[self.pos[b]], dz[n + self.pos[b]] = dv, da
        return dz

    def step(self, damping: float = 0.0,
             max_step: float = Coordination.newton_max_step) -> dict[int, tuple[float, float]]:
        """The damped Newton step: (K+ + damping I) dz = -g, K+ being K made positive semidefinite (its
        negative eigenvalues, from non-convex zones, set to 0; Levenberg-Marquardt), scaled so no
        component exceeds ``max_step``.  K is decomposed once per model.  Returns bus -> (dV, dtheta)."""
        if self._eig is None:
            self._eig = np.linalg.eigh(self.k_mat)
        w, v = self._eig
        floor = 1e-9 * max(1.0, float(np.max(np.abs(w), initial=0.0)))
        dz = -(v / (np.maximum(w, 0.0) + damping + floor)) @ (v.T @ self.grad)
        if len(self.wall_margin) and np.any(self.wall_margin + self.wall_rows @ dz > 0.0):
            dz = self._past_walls((v * (np.maximum(w, 0.0) + damping + floor)) @ v.T, dz)
        biggest = float(np.max(np.abs(dz), initial=0.0))
        if biggest > max_step:
            dz *= max_step / biggest
        n = len(self.buses)
        return {b: (float(dz[self.pos[b]]), float(dz[n + self.pos[b]])) for b in self.buses}

    def decrease(self, step: dict[int, tuple[float, float]]) -> float:
        """The decrease of the summed value the model predicts for ``step``: -(g'dz + dz'K dz / 2 + the
        walls' cost), K as given (not projected)."""
        dz = self.vector(step)
        return float(-(self.grad @ dz + 0.5 * dz @ self.k_mat @ dz)) - self._wall_cost(dz)

    def backtrack(self, step: dict[int, tuple[float, float]], base_value: float, value: float,
                  bounds: tuple[float, float] = Coordination.backtrack) -> float | None:
        """The fraction of a rejected ``step`` at which the quadratic through the base value, the model's
        slope g'd there and the ``value`` found at the full step is lowest, clipped to ``bounds``;
        None if d is no descent direction of the model (then only the damping rises)."""
        slope = float(self.grad @ self.vector(step))
        rise = value - base_value - slope
        if slope >= 0.0 or rise <= 0.0:
            return None
        return float(np.clip(-slope / (2.0 * rise), *bounds))


def newton_step(shared_of: dict[int, list[int]], data: dict[int, tuple[np.ndarray, np.ndarray]],
                damping: float = 0.0, max_step: float = Coordination.newton_max_step) -> dict[int, tuple[float, float]]:
    """The damped Newton step on the common targets from every zone's envelope (:meth:`NewtonModel.step`)."""
    return NewtonModel(shared_of, data).step(damping, max_step)


def model_decrease(shared_of: dict[int, list[int]], data: dict[int, tuple[np.ndarray, np.ndarray]],
                   step: dict[int, tuple[float, float]]) -> float:
    """The decrease the second-order model predicts for ``step`` (:meth:`NewtonModel.decrease`)."""
    return NewtonModel(shared_of, data).decrease(step)


Targets = dict[int, tuple[float, float]]
"""bus id -> (V pu, theta rad): the common targets of the shared buses"""


@dataclass
class NewtonRounds:
    """The trust-region Newton iteration on the common targets of a pass or candidate.

    Every zone runs the same iteration on the same numbers (the envelopes all zones sent in a
    round), so all move the targets alike and settle in the same round.  Pure: no messages, no
    clock; :meth:`advance` takes one round's envelopes and moves :attr:`targets`.
    """

    c: Coordination
    targets: Targets
    lam: tuple[dict[int, float], dict[int, float]]
    """the consensus multipliers (V, theta), held through the rounds: each zone's value is a function of z"""
    damping: float
    radius: float
    """trust radius of the target steps (pu, rad)"""
    base: tuple[Targets, NewtonModel, float] | None = None
    """(targets, model, summed value) of the last accepted point"""
    clipped: bool = False
    """the last accepted step went the whole radius"""
    rejections: int = 0
    """rejected rounds since the last accepted one"""
    expected: float = float("-inf")
    """the summed value the model expects at its minimum (-inf: not trusted)"""
    optimistic: float = float("-inf")
    """the model's minimum wherever it lies (-inf: not every zone's value is in it)"""

    @classmethod
    def start(cls, c: Coordination, targets: Targets, lam: tuple[dict, dict]) -> NewtonRounds:
        return cls(c, dict(targets), lam, c.newton_damping[0], c.newton_max_step)

    def restart(self) -> None:
        """After a multiplier update: the value functions changed, so no point is accepted yet."""
        self.base, self.damping, self.rejections = None, self.c.newton_damping[0], 0

    def advance(self, shared_of: dict[int, list[int]], data: dict[int, tuple[np.ndarray, np.ndarray]],
                total: float, complete: bool, settle_tol: float, kink_tol: float, step_tol: float,
                walls: dict[int, Walls] | None = None) -> bool:
        """One round: ``data`` zone -> (Hessian, gradient) of its envelope at :attr:`targets` (and its
        :class:`Walls`), ``total``
        their summed value (``complete``: every zone's is in it).  A point whose value rose is rejected
        (a line search back along the step, else a damped step from the last accepted point, the
        damping ten times higher); an accepted one lowers the damping threefold.  True once settled:
        the step is below ``step_tol``, or the model expects less than ``settle_tol`` from going on,
        or a twice cut-back step is still above by no more than ``kink_tol`` (a kink where a limit binds)."""
        start, low, high = self.c.newton_damping
        base = self.base
        worse = complete and base is not None and total > base[2] + 1e-9 * max(1.0, abs(base[2]))
        if worse and self.damping < high:
            self.rejections += 1
            if self.rejections >= 2 and total - base[2] <= kink_tol:
                self.base = (dict(self.targets), NewtonModel(shared_of, data, walls), total)  # settle at this point
                return True
            self.damping = min(high, 10.0 * self.damping)
            self.radius, self.clipped = max(self.c.newton_min_radius, self.radius / 4.0), False
            targets, base_model, value = base
            tried = {b: (self.targets[b][0] - v, self.targets[b][1] - a) for b, (v, a) in targets.items()}
            frac = base_model.backtrack(tried, value, total, self.c.backtrack)
            step = ({b: (frac * dv, frac * da) for b, (dv, da) in tried.items()} if frac is not None
                    else base_model.step(self.damping, self.radius))
            self.targets = {b: (v + step[b][0], a + step[b][1]) for b, (v, a) in targets.items()}
            return False
        self.rejections = 0
        self.damping = start if base is None else max(low, self.damping / 3.0)
        if base is not None and self.clipped:  # a whole-radius step was accepted: allow a longer one
            self.radius = min(self.c.newton_max_radius, 2.0 * self.radius)
        model = NewtonModel(shared_of, data, walls)
        step = model.step(self.damping, self.radius)
        # the value the model expects at its own minimum, where that lies within the trust radius
        # (farther out the model is not trusted): a candidate whose expected value is clearly above an
        # agreed one is not agreed further
        full = model.step(low, float("inf"))
        near = max((max(abs(dv), abs(da)) for dv, da in full.values()), default=0.0) <= self.radius
        self.optimistic = total - model.decrease(full) if complete else float("-inf")
        self.expected = self.optimistic if near else float("-inf")
        self.base = (dict(self.targets), model, total if complete else float("inf"))
        self.targets = {b: (v + step[b][0], a + step[b][1]) for b, (v, a) in self.targets.items()}
        biggest = max((max(abs(dv), abs(da)) for dv, da in step.values()), default=0.0)
        self.clipped = biggest >= 0.999 * self.radius
        return complete and (biggest <= step_tol or total - self.expected <= settle_tol)
