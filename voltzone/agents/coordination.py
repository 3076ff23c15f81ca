"""Consensus on the duplicated boundary voltages (the maths of ``exchange``; see docs/decentralized.md).

Every zone models its own buses and its boundary buses (the neighbours' buses at the ends of
its tie lines).  A *shared* bus b is modelled by every zone in ``holders(b)``: its owner and the
zones it borders.  Each zone adds to its objective, for x in {V_b, theta_b},

    lambda_x (x - z_x) + rho / 2 (x - z_x)^2

where z_x is the mean of the holders' values from the last round and lambda_x the zone's
multiplier; after each round lambda_x += rho (x - z_x) (ADMM).  rho adapts by an increasing
rule suited to non-convex problems: doubled (up to 1e6) whenever the primal residual
max|x - z| fails to shrink by 10 % in a round.  Residual balancing (Boyd et al., 2011, 3.4.1)
was tried first: with angles and voltages in pu its dual residual rho max|z - z_prev| dominates
early and drives rho down until the primal residual stalls near 4e-3.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyomo.environ as pyo

from voltzone.control.formulation import V_BOUNDS_PU, hold

RHO0 = 1e5
"""initial penalty (objective units per pu^2 or rad^2).  Large: a zone's copies of its neighbours'
voltages must stay near the measured state while its integer steps are decided in the first rounds
(with 1e3 the zones bent the copies and coupled far more banks than the centralized optimum)."""
RHO_MAX = 1e6


@dataclass
class ConsensusState:
    shared: list[int]  # bus ids this zone models and shares
    z_vm: dict[int, float]
    z_va: dict[int, float]
    lam_vm: dict[int, float]
    lam_va: dict[int, float]
    rho: float = RHO0
    last_primal: float = float("inf")


def add_consensus_terms(m: pyo.ConcreteModel, shared_positions: list[int]) -> None:
    """Declare the consensus targets, multipliers and penalty (held variables) and the objective term."""
    m.SH = pyo.Set(initialize=shared_positions, ordered=True)
    for name in ("z_vm", "z_va", "l_vm", "l_va"):
        setattr(m, name, pyo.Var(m.SH, initialize=0.0, bounds=(0.0, 0.0)))
    m.rho = pyo.Var(initialize=RHO0, bounds=(RHO0, RHO0))
    m.coordination.set_value(
        sum(m.l_vm[i] * (m.vm[i] - m.z_vm[i]) + 0.5 * m.rho * (m.vm[i] - m.z_vm[i]) ** 2
            + m.l_va[i] * (m.va[i] - m.z_va[i]) + 0.5 * m.rho * (m.va[i] - m.z_va[i]) ** 2 for i in m.SH)
    )
    m._structure_version += 1


def free_boundary(m: pyo.ConcreteModel) -> None:
    """Let the boundary voltages move (exchange): they are tied to the neighbours by the consensus term."""
    for i in m.BND:
        m.vm[i].setlb(V_BOUNDS_PU[0])
        m.vm[i].setub(V_BOUNDS_PU[1])
        m.va[i].setlb(-np.pi)
        m.va[i].setub(np.pi)


def load_consensus(m: pyo.ConcreteModel, state: ConsensusState) -> None:
    idx = m._net.bus_index
    for b in state.shared:
        i = idx[b]
        hold(m.z_vm[i], state.z_vm[b])
        hold(m.z_va[i], state.z_va[b])
        hold(m.l_vm[i], state.lam_vm[b])
        hold(m.l_va[i], state.lam_va[b])
    hold(m.rho, state.rho)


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
           others: list[dict[int, tuple[float, float]]], global_spread: float | None = None) -> tuple[float, float]:
    """One ADMM update from this zone's values and the holders' values; returns (primal, dual) residuals.

    The penalty rule is driven by the zone's own residual, or by ``global_spread`` (the same number
    in every zone, see :func:`spread`), which keeps rho equal in all zones as the plain-mean z-update
    assumes.  Measured on south_norway16 heavy (3 zones, 12 steps) the zone's own residual ends
    closer to the centralized objective on 9 of the 11 warm steps, so the agents use that.
    """
    z_prev_vm, z_prev_va = dict(state.z_vm), dict(state.z_va)
    primal = dual = 0.0
    for b in state.shared:
        vals = [mine[b]] + [o[b] for o in others if b in o]
        zv = float(np.mean([v for v, _ in vals]))
        za = float(np.mean([a for _, a in vals]))
        state.z_vm[b], state.z_va[b] = zv, za
        state.lam_vm[b] += state.rho * (mine[b][0] - zv)
        state.lam_va[b] += state.rho * (mine[b][1] - za)
        primal = max(primal, max(abs(v - zv) for v, _ in vals), max(abs(a - za) for _, a in vals))
        dual = max(dual, state.rho * abs(zv - z_prev_vm[b]), state.rho * abs(za - z_prev_va[b]))
    driver = primal if global_spread is None else global_spread
    if driver > 0.9 * state.last_primal:
        state.rho = min(2.0 * state.rho, RHO_MAX)
    state.last_primal = driver
    return primal, dual
