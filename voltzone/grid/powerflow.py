"""Newton-Raphson AC power flow in polar coordinates, sparse.

Bus types: PQ, PV and one reference bus.  Optionally the buses flagged
``free_p`` (and the reference bus) share the real-power balance in proportion
to their ``participation`` (distributed slack); otherwise the reference bus
takes all of it.

Starts, tried in order until one converges (:data:`STARTS`): the given voltages or else the
case's stored ones (``"stored"``: the buses' magnitudes and angles, flat where a case has none),
then a DC start (``"dc"``: the angles of the DC power flow, with the phase shifters' injections,
and the stored magnitudes).  Large grids with phase shifters and long angle spreads (the RTE
grids) need the DC start, as in MATPOWER and pandapower.  The result says which start converged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as spla

from voltzone.errors import PowerFlowError
from voltzone.grid.network import BusType, Network


@dataclass(frozen=True)
class PowerFlowResult:
    """Solved operating point.  Powers are net injections per bus (generation positive)."""

    network: Network
    vm_pu: np.ndarray
    va_rad: np.ndarray
    p_mw: np.ndarray
    q_mvar: np.ndarray
    pf_mw: np.ndarray
    qf_mvar: np.ndarray
    pt_mw: np.ndarray
    qt_mvar: np.ndarray
    losses_mw: float
    iterations: int
    max_mismatch_pu: float
    start: str = "stored"
    """the start that converged: "given" (``v0``), "stored" or "dc" """

    @property
    def v_kv(self) -> np.ndarray:
        return self.vm_pu * self.network.base_kv

    @property
    def va_deg(self) -> np.ndarray:
        return np.rad2deg(self.va_rad)

    @property
    def voltage(self) -> np.ndarray:
        """Complex bus voltages (pu)."""
        return self.vm_pu * np.exp(1j * self.va_rad)


def islands_without_reference(net: Network) -> list[list[int]]:
    """Groups of bus ids that have no in-service path to the reference bus."""
    f, t = net.branch_ends
    n = net.n_bus
    graph = sp.csr_matrix((np.ones(len(f)), (f, t)), shape=(n, n))
    _, labels = csgraph.connected_components(graph, directed=False)
    refs = np.flatnonzero(net.bus_types == BusType.REF)
    ok = set(labels[refs].tolist())
    groups: dict[int, list[int]] = {}
    for i, lab in enumerate(labels):
        if lab not in ok:
            groups.setdefault(int(lab), []).append(int(net.bus_ids[i]))
    return list(groups.values())


class Jacobian:
    """Assembles the polar power-flow Jacobian straight from Ybus's sparsity pattern.

    Entries, for S_i = V_i conj(sum_j Y_ij V_j):
      dS_i/dVa_j = j V_i (delta_ij conj(I_i) - conj(Y_ij V_j))
      dS_i/dVm_j = V_i conj(Y_ij) conj(V_j)/|V_j| + delta_ij conj(I_i) V_i/|V_i|
    Rows are the P equations of ``p_rows`` and the Q equations of ``pq``;
    columns the angles of ``pvpq``, the magnitudes of ``pq`` and, for a
    distributed slack, the slack variable.
    """

    def __init__(
        self, ybus: sp.csr_matrix, p_rows: np.ndarray, pvpq: np.ndarray, pq: np.ndarray, alpha: np.ndarray | None
    ) -> None:
        n = ybus.shape[0]
        y = (ybus + sp.diags(np.full(n, 1e-300 + 0j))).tocoo()  # make every diagonal entry explicit
        self.r, self.c, self.y = y.row, y.col, y.data
        self.diag = self.r == self.c

        def position(idx: np.ndarray, offset: int = 0) -> np.ndarray:
            pos = np.full(n, -1)
            pos[idx] = np.arange(len(idx)) + offset
            return pos

        prow, qrow = position(p_rows), position(pq, len(p_rows))
        acol, mcol = position(pvpq), position(pq, len(pvpq))
        self.size = len(p_rows) + len(pq)  # square: with a distributed slack, the ref P row meets the slack column
        blocks = []  # (mask of Ybus entries, row positions, col positions, take (dva|dvm, real|imag))
        for rowpos, part in ((prow, "real"), (qrow, "imag")):
            for colpos, wrt in ((acol, "va"), (mcol, "vm")):
                mask = (rowpos[self.r] >= 0) & (colpos[self.c] >= 0)
                blocks.append((mask, rowpos[self.r[mask]], colpos[self.c[mask]], wrt, part))
        self.blocks = blocks
        self.extra: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        if alpha is not None:
            rows = np.flatnonzero(alpha[p_rows] != 0)
            self.extra = (rows, np.full(len(rows), self.size - 1), -alpha[p_rows][rows])

    def __call__(self, v: np.ndarray, ibus: np.ndarray) -> sp.csc_matrix:
        r, c, y, d = self.r, self.c, self.y, self.diag
        yv = y * v[c]
        dva = -1j * v[r] * np.conj(yv)
        dva[d] += 1j * v[r[d]] * np.conj(ibus[r[d]])
        vn = v / np.abs(v)
        dvm = v[r] * np.conj(y * vn[c])
        dvm[d] += np.conj(ibus[r[d]]) * vn[r[d]]
        rows, cols, vals = [], [], []
        for mask, rp, cp, wrt, part in self.blocks:
            src = dva if wrt == "va" else dvm
            vals.append(src[mask].real if part == "real" else src[mask].imag)
            rows.append(rp)
            cols.append(cp)
        if self.extra is not None:
            rows.append(self.extra[0])
            cols.append(self.extra[1])
            vals.append(self.extra[2])
        return sp.csc_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(self.size, self.size)
        )


def run_pf(
    net: Network,
    p_mw: np.ndarray | None = None,
    q_mvar: np.ndarray | None = None,
    *,
    distributed_slack: bool | None = None,
    v0: np.ndarray | None = None,
    tol: float = 1e-10,
    max_iter: int = 30,
    dc_fallback: bool = True,
) -> PowerFlowResult:
    """Solve the AC power flow.

    ``p_mw``/``q_mvar`` are net scheduled injections per bus (default: the
    network's generators minus loads).  On PV and REF buses Q is free, on the
    REF bus P is free; with ``distributed_slack`` (default: when the network
    has ``free_p`` buses) the free-P buses and the reference bus share the
    balance by participation.  Starts from ``v0`` (pu, complex; the PV and REF buses at their set
    points, the REF bus at its angle) or the stored voltages, then, with ``dc_fallback``, from a DC
    start.  Raises :class:`PowerFlowError` with the first start's reason.
    """
    sbus = _checked_injections(net, p_mw, q_mvar)
    types = net.bus_types
    ref = np.flatnonzero(types == BusType.REF)
    pvpq = np.r_[np.flatnonzero(types == BusType.PV), np.flatnonzero(types == BusType.PQ)]
    if distributed_slack is None:
        distributed_slack = bool(net.free_p_mask.any())
    alpha = _participation(net, ref) if distributed_slack else np.zeros(net.n_bus)
    p_rows = np.r_[ref, pvpq] if distributed_slack else pvpq
    starts = [("stored", net.initial_voltage)] if v0 is None else [("given", lambda: _held_at_setpoints(net, v0))]
    if dc_fallback:
        starts.append(("dc", lambda: dc_start(net, sbus)))
    first: PowerFlowError | None = None
    for label, make in starts:
        try:
            vm, va, it, err = _newton(net, sbus, make(), p_rows, alpha if distributed_slack else None, tol, max_iter)
        except PowerFlowError as exc:
            first = first or exc
            continue
        return _result(net, vm, va, it, err, label)
    assert first is not None
    raise first


def dc_start(net: Network, sbus: np.ndarray) -> np.ndarray:
    """Start voltages (pu, complex): DC power-flow angles, the stored magnitudes.

    B_ij = 1/(x tap) per in-service branch; a phase shifter of angle phi adds the injections
    -/+ phi/(x tap) at its ends; the reference angle is held; the net injections are ``sbus``'s
    real parts less the shunt conductances (as MATPOWER's DC flow).
    """
    brs = net.in_service_branches
    f, t = net.branch_ends
    x = np.array([br.x_pu for br in brs])
    x = np.where(np.abs(x) < 1e-6, np.copysign(1e-6, x + 1e-300), x)
    b = 1.0 / (x * np.array([br.tap if br.tap else 1.0 for br in brs]))
    shift = np.deg2rad([br.shift_deg for br in brs])
    n, nl = net.n_bus, len(brs)
    inc = sp.csr_matrix((np.r_[np.ones(nl), -np.ones(nl)], (np.r_[np.arange(nl), np.arange(nl)], np.r_[f, t])),
                        shape=(nl, n))
    bbus = (inc.T @ sp.diags(b) @ inc).tocsc()
    p_shift = inc.T @ (b * -shift)
    gsh = np.zeros(n)
    for sh in net.shunts:
        gsh[net.bus_index[sh.bus]] += sh.g_mw / net.base_mva
    ref = net.ref_index
    va = np.full(n, np.deg2rad(net.buses[ref].va_deg))
    rest = np.flatnonzero(np.arange(n) != ref)
    rhs = (sbus.real - p_shift - gsh)[rest] - bbus[rest][:, [ref]].toarray().ravel() * va[ref]
    try:
        va[rest] = spla.spsolve(bbus[rest][:, rest].tocsc(), rhs)
    except RuntimeError as exc:
        raise PowerFlowError(f"{net.name}: the DC start has a singular B matrix ({exc})") from None
    if not np.all(np.isfinite(va)):
        raise PowerFlowError(f"{net.name}: the DC start has a singular B matrix")
    vm = np.abs(net.initial_voltage())
    return vm * np.exp(1j * va)


def _checked_injections(net: Network, p_mw: np.ndarray | None, q_mvar: np.ndarray | None) -> np.ndarray:
    """Scheduled complex injections (pu) of a network that has a solvable structure."""
    if not any(b.type == BusType.REF for b in net.buses):
        raise PowerFlowError(f"{net.name}: no reference bus")
    islands = islands_without_reference(net)
    if islands:
        raise PowerFlowError(f"{net.name}: buses {islands[0]} form an island without a reference bus")
    if p_mw is None or q_mvar is None:
        p0, q0 = net.scheduled_mw_mvar()
        p_mw = p0 if p_mw is None else p_mw
        q_mvar = q0 if q_mvar is None else q_mvar
    sbus = net.injections_pu(p_mw, q_mvar)
    if not np.all(np.isfinite(sbus)):
        raise PowerFlowError(f"{net.name}: scheduled injections contain NaN or infinite values")
    return sbus


def _held_at_setpoints(net: Network, v0: np.ndarray) -> np.ndarray:
    """``v0`` with the PV and REF buses' magnitudes at their set points and the REF angle at its own."""
    v = np.asarray(v0, complex).copy()
    types = net.bus_types
    stored = net.initial_voltage()
    held = types != BusType.PQ
    v[held] = np.abs(stored[held]) * np.exp(1j * np.angle(v[held]))
    ref = np.flatnonzero(types == BusType.REF)
    v *= np.exp(1j * (np.angle(stored[ref[0]]) - np.angle(v[ref[0]]))) if len(ref) else 1.0
    return v


def _participation(net: Network, ref: np.ndarray) -> np.ndarray:
    """Shares of the free-P buses and the reference bus in the balance (summing to 1)."""
    alpha = np.array([b.participation if (b.free_p or b.type == BusType.REF) else 0.0 for b in net.buses])
    if alpha.sum() <= 0:
        alpha[ref] = 1.0
    return alpha / alpha.sum()


def _newton(net: Network, sbus: np.ndarray, v: np.ndarray, p_rows: np.ndarray, alpha: np.ndarray | None,
            tol: float, max_iter: int) -> tuple[np.ndarray, np.ndarray, int, float]:
    """Newton-Raphson in polar form from ``v``; with ``alpha`` the distributed slack's variable too.
    Returns V (pu) and theta (rad), the iterations and the largest mismatch (pu)."""
    ybus = net.admittance.ybus
    types = net.bus_types
    pq = np.flatnonzero(types == BusType.PQ)
    pvpq = np.r_[np.flatnonzero(types == BusType.PV), pq]
    share = np.zeros(net.n_bus) if alpha is None else alpha
    vm, va = np.abs(v), np.angle(v)
    lam = 0.0
    n_va, n_vm = len(pvpq), len(pq)
    jacobian = Jacobian(ybus, p_rows, pvpq, pq, alpha)

    def mismatch() -> np.ndarray:
        s = v * np.conj(ybus @ v) - sbus
        return np.r_[(s.real - share * lam)[p_rows], s.imag[pq]]

    f = mismatch()
    it = 0
    while True:
        err = float(np.max(np.abs(f))) if f.size else 0.0
        if not np.isfinite(err):
            raise PowerFlowError(f"{net.name}: power flow diverged (NaN mismatch) after {it} iterations")
        if err < tol:
            return vm, va, it, err
        if it >= max_iter:
            worst = int(np.argmax(np.abs(f)))
            raise PowerFlowError(f"{net.name}: power flow did not converge in {max_iter} iterations "
                                 f"(largest mismatch {err:.3g} pu, equation {worst})")
        try:
            dx = spla.splu(jacobian(v, ybus @ v)).solve(-f)
        except RuntimeError as exc:  # SuperLU: "Factor is exactly singular"
            raise PowerFlowError(f"{net.name}: singular Jacobian at iteration {it + 1} ({exc})") from None
        va[pvpq] += dx[:n_va]
        vm[pq] += dx[n_va : n_va + n_vm]
        if alpha is not None:
            lam += dx[-1]
        v = vm * np.exp(1j * va)
        it += 1
        f = mismatch()


def _result(net: Network, vm: np.ndarray, va: np.ndarray, it: int, err: float, start: str) -> PowerFlowResult:
    """Injections, branch flows (MW, MVAr) and losses at the solved voltages."""
    v = vm * np.exp(1j * va)
    ybus = net.admittance.ybus
    s_calc = v * np.conj(ybus @ v) * net.base_mva
    adm = net.admittance
    fb, tb = net.branch_ends
    sf = v[fb] * np.conj(adm.yf @ v) * net.base_mva
    st = v[tb] * np.conj(adm.yt @ v) * net.base_mva
    return PowerFlowResult(
        network=net, vm_pu=vm.copy(), va_rad=va.copy(), p_mw=s_calc.real, q_mvar=s_calc.imag,
        pf_mw=sf.real, qf_mvar=sf.imag, pt_mw=st.real, qt_mvar=st.imag,
        losses_mw=float(np.sum(sf.real + st.real)), iterations=it, max_mismatch_pu=err, start=start,
    )


def qv_sensitivity(res: PowerFlowResult) -> np.ndarray:
    """Voltage response (pu) of every PQ bus to 1 pu of extra reactive injection at every PQ bus.

    Solves J s = e at the solved point (e = 1 on the Q rows).  Positive on the
    stable branch, unbounded at voltage collapse, negative beyond it: its
    largest entry is a voltage-stability index (about 0.2 on a lightly loaded
    grid).  Zeros on PV/REF buses.
    """
    net = res.network
    types = net.bus_types
    pq = np.flatnonzero(types == BusType.PQ)
    pvpq = np.flatnonzero(types != BusType.REF)
    v = res.voltage
    ybus = net.admittance.ybus
    jac = Jacobian(ybus, pvpq, pvpq, pq, None)(v, ybus @ v)
    rhs = np.r_[np.zeros(len(pvpq)), np.ones(len(pq))]
    out = np.zeros(net.n_bus)
    try:
        s = spla.splu(jac).solve(rhs)
    except RuntimeError:
        out[pq] = np.inf
        return out
    out[pq] = s[len(pvpq) :]
    return out
