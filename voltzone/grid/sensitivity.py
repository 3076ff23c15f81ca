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

Up to :data:`DENSE_MAX_BUSES` buses S is held as a matrix.  Above, it is held as the sparse LU
factors it comes from, and its columns are solved block by block wherever they are read: a dense S
and each of its intermediates take m^2 floats (m the PQ buses), which every process of a
decentralized run would hold.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from voltzone.grid.network import BusType, Network
from voltzone.grid.powerflow import Jacobian, PowerFlowResult

DENSE_MAX_BUSES = 4000
"""grids up to this many buses hold S as a matrix; larger ones as its factors (see the module)"""
BLOCK = 512
"""columns of S solved at a time from the factors"""


@dataclass(frozen=True)
class Coupling:
    """Sensitivities among the PQ buses (positions ``index`` in network bus order): the matrix ``s``,
    or ``columns``, which solves the columns of S at the given PQ positions from its factors."""

    index: np.ndarray
    s: np.ndarray | None = None
    """dV/dQ, pu/pu, shape (m, m); None: held as factors"""
    columns: Callable[[np.ndarray], np.ndarray] | None = None
    """PQ positions (b,) -> S[:, positions] (m, b), where ``s`` is None"""

    def blocks(self, cols: np.ndarray | None = None) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """(positions, S[:, positions]) over ``cols`` (default: every PQ position), :data:`BLOCK` at a time."""
        cols = np.arange(len(self.index)) if cols is None else np.asarray(cols, dtype=int)
        for k in range(0, len(cols), BLOCK):
            part = cols[k:k + BLOCK]
            yield part, (self.s[:, part] if self.s is not None else self.columns(part))

    def diagonal(self) -> np.ndarray:
        """S_ii (pu/pu)."""
        if self.s is not None:
            return np.diag(self.s)
        return np.concatenate([blk[part, np.arange(len(part))] for part, blk in self.blocks()])

    def column_sums(self) -> np.ndarray:
        """sum_i S_ij: how much the reactive injection at j moves every voltage (pu/pu)."""
        if self.s is not None:
            return self.s.sum(axis=0)
        return np.concatenate([blk.sum(axis=0) for _, blk in self.blocks()])

    def _abs_symmetric(self, n: int) -> np.ndarray:
        """(|S| + |S'|) / 2 placed at the PQ positions of an n x n matrix of zeros."""
        w = np.zeros((n, n))
        if self.s is not None:
            w[np.ix_(self.index, self.index)] = 0.5 * (np.abs(self.s) + np.abs(self.s.T))
            return w
        for part, blk in self.blocks():
            w[self.index, self.index[part, None]] = np.abs(blk).T  # w[i, j] = |S_ij|, by columns j
        # symmetrized a pair of blocks at a time, so no second n x n matrix is made
        for a in range(0, len(self.index), BLOCK):
            ia = self.index[a:a + BLOCK]
            for b in range(a, len(self.index), BLOCK):
                ib = self.index[b:b + BLOCK]
                avg = 0.5 * (w[np.ix_(ia, ib)] + w[np.ix_(ib, ia)].T)
                w[np.ix_(ia, ib)], w[np.ix_(ib, ia)] = avg, avg.T
        return w

    def similarity(self, net: Network) -> np.ndarray:
        """Symmetric W over every bus position (n x n), zero diagonal."""
        n = net.n_bus
        w = self._abs_symmetric(n)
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
    dense = net.n_bus <= DENSE_MAX_BUSES
    if method == "bpp":
        if dense:
            return Coupling(pq, np.linalg.inv(-ybus.imag.toarray()[np.ix_(pq, pq)]))
        return Coupling(pq, columns=_solved(sp.csc_matrix(-ybus.imag[pq][:, pq]), 0))
    if method != "jacobian":
        raise ValueError(f"unknown coupling method {method!r}")
    v = net.initial_voltage() if pf is None else pf.voltage
    na = len(pvpq)
    jac = Jacobian(ybus, pvpq, pvpq, pq, None)(v, ybus @ v).tocsc()
    if not dense:  # S e = the V rows of J^-1 [0; e]: the Schur complement is never formed
        return Coupling(pq, columns=_solved(jac, na))
    j11, j12 = jac[:na, :na], jac[:na, na:].toarray()
    j21, j22 = jac[na:, :na], jac[na:, na:].toarray()
    reduced = j22 - j21 @ spla.splu(j11).solve(j12)
    return Coupling(pq, np.linalg.inv(reduced))


def _solved(mat: sp.csc_matrix, skip: int) -> Callable[[np.ndarray], np.ndarray]:
    """Columns of S from the LU factors of ``mat``: S[:, cols] = rows ``skip``: of mat^-1 E, E the unit
    columns at rows ``skip`` + cols (``skip``: the angle rows of a Jacobian ahead of the Q rows)."""
    lu = spla.splu(mat)
    size = mat.shape[0]

    def columns(cols: np.ndarray) -> np.ndarray:
        rhs = np.zeros((size, len(cols)))
        rhs[skip + np.asarray(cols, dtype=int), np.arange(len(cols))] = 1.0
        return lu.solve(rhs)[skip:, :]

    return columns


__all__ = ["Coupling", "sensitivity"]
