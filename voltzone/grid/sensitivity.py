"""Electrical coupling between buses: voltage-to-reactive-power sensitivity.

S = dV/dQ (pu voltage per pu reactive injection) comes from the power-flow
Jacobian at an operating point, reduced to the PQ buses' voltage magnitudes
(generator and reference buses hold their voltage, so they are grounded here):

    S = (J_QV - J_Qtheta J_Ptheta^-1 J_PV)^-1

``method="bpp"`` uses the fast-decoupled B'' matrix instead (S = B''^-1 over
the PQ buses; no operating point needed).  S is nearly symmetric; the
symmetric similarity used for zoning is W_ij = (|S_ij| + |S_ji|) / 2 (pu/pu).
A bus that holds its voltage (PV, REF) takes the mean row of its PQ
neighbours, scaled by 1e-3, so it joins the zone around it without counting
in the cut (:mod:`voltzone.zones.coupling` measures a zoning's cut).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse.linalg as spla

from voltzone.grid.network import BusType, Network
from voltzone.grid.powerflow import Jacobian, PowerFlowResult


@dataclass(frozen=True)
class Coupling:
    """Sensitivities among the PQ buses (positions ``index`` in network bus order)."""

    index: np.ndarray
    s: np.ndarray
    """dV/dQ, pu/pu, shape (m, m)"""

    def similarity(self, net: Network) -> np.ndarray:
        """Symmetric W over every bus position (n x n), zero diagonal."""
        n = net.n_bus
        w = np.zeros((n, n))
        sym = 0.5 * (np.abs(self.s) + np.abs(self.s.T))
        w[np.ix_(self.index, self.index)] = sym
        pq = np.zeros(n, dtype=bool)
        pq[self.index] = True
        idx, ids = net.bus_index, net.bus_ids
        f, t = net.branch_ends
        for v in np.flatnonzero(~pq):
            near = [idx[u] for u in net.graph.neighbors(int(ids[v])) if pq[idx[u]]]
            if near:  # scaled down: it guides where the bus goes, but hardly counts in the cut
                w[v, :] = 1e-3 * w[near, :].mean(axis=0)
                w[:, v] = w[v, :]
        np.fill_diagonal(w, 0.0)
        scale = w.max()
        small = (scale if scale > 0 else 1.0) * 1e-6
        for a, b in zip(f.tolist(), t.tolist(), strict=True):  # neighbours are never unrelated
            if w[a, b] < small:
                w[a, b] = w[b, a] = small
        return w


def sensitivity(net: Network, pf: PowerFlowResult | None = None, method: str = "jacobian") -> Coupling:
    """dV/dQ among the PQ buses, from the Jacobian at ``pf`` (flat start if None) or from B''."""
    types = net.bus_types
    pq = np.flatnonzero(types == BusType.PQ)
    pvpq = np.flatnonzero(types != BusType.REF)
    ybus = net.admittance.ybus
    if method == "bpp":
        b = -ybus.imag.toarray()[np.ix_(pq, pq)]
        return Coupling(pq, np.linalg.inv(b))
    if method != "jacobian":
        raise ValueError(f"unknown coupling method {method!r}")
    v = net.initial_voltage() if pf is None else pf.voltage
    na = len(pvpq)
    jac = Jacobian(ybus, pvpq, pvpq, pq, None)(v, ybus @ v).tocsc()
    j11, j12 = jac[:na, :na], jac[:na, na:].toarray()
    j21, j22 = jac[na:, :na], jac[na:, na:].toarray()
    reduced = j22 - j21 @ spla.splu(j11).solve(j12)
    return Coupling(pq, np.linalg.inv(reduced))


__all__ = ["Coupling", "sensitivity"]
