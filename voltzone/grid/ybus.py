"""Bus and branch admittance matrices (pu) as scipy sparse matrices."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp

if TYPE_CHECKING:  # the network builds its admittance with this module
    from voltzone.grid.network import Network


@dataclass(frozen=True)
class Admittance:
    """``ybus`` (n x n), ``yf``/``yt`` (branches x n): I_bus = Ybus V, I_from = Yf V, I_to = Yt V."""

    ybus: sp.csr_matrix
    yf: sp.csr_matrix
    yt: sp.csr_matrix


def branch_admittances(net: Network) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pi-model entries (Yff, Yft, Ytf, Ytt) of every in-service branch, pu."""
    brs = net.in_service_branches
    r = np.array([b.r_pu for b in brs])
    x = np.array([b.x_pu for b in brs])
    bc = np.array([b.b_pu for b in brs])
    ratio = np.array([b.tap if b.tap != 0.0 else 1.0 for b in brs])
    tap = ratio * np.exp(1j * np.deg2rad([b.shift_deg for b in brs]))
    ys = 1.0 / (r + 1j * x)
    ytt = ys + 0.5j * bc
    yff = ytt / (tap * np.conj(tap))
    yft = -ys / np.conj(tap)
    ytf = -ys / tap
    return yff, yft, ytf, ytt


def make_ybus(net: Network) -> Admittance:
    """Build Ybus, Yf and Yt from the in-service branches and the fixed shunts."""
    n = net.n_bus
    f, t = net.branch_ends
    nl = len(f)
    yff, yft, ytf, ytt = branch_admittances(net)
    rows = np.arange(nl)
    yf = sp.csr_matrix((np.r_[yff, yft], (np.r_[rows, rows], np.r_[f, t])), shape=(nl, n))
    yt = sp.csr_matrix((np.r_[ytf, ytt], (np.r_[rows, rows], np.r_[f, t])), shape=(nl, n))
    ysh = np.zeros(n, dtype=complex)
    idx = net.bus_index
    for s in net.shunts:
        ysh[idx[s.bus]] += (s.g_mw + 1j * s.b_mvar) / net.base_mva
    cf = sp.csr_matrix((np.ones(nl), (rows, f)), shape=(nl, n))
    ct = sp.csr_matrix((np.ones(nl), (rows, t)), shape=(nl, n))
    ybus = (cf.T @ yf + ct.T @ yt + sp.diags(ysh)).tocsr()
    return Admittance(ybus=ybus, yf=yf, yt=yt)
