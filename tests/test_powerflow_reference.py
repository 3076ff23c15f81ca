"""The power flow against PYPOWER's runpf, an independent implementation."""

from __future__ import annotations

import numpy as np
import pytest
from pypower.api import ppoption, runpf

from voltzone.grid.cases import load_case
from voltzone.grid.matpower import load_matpower, parse_matpower, pypower_case
from voltzone.grid.powerflow import run_pf

TOL_V_PU = 1e-6
TOL_VA_RAD = 1e-6
TOL_LOSS_MW = 1e-4


def _pypower(ppc: dict) -> tuple[np.ndarray, np.ndarray, float]:
    res, ok = runpf(ppc, ppoption(VERBOSE=0, OUT_ALL=0, PF_TOL=1e-10))
    assert ok
    loss = float((res["branch"][:, 13] + res["branch"][:, 15]).sum())
    return res["bus"][:, 7], np.deg2rad(res["bus"][:, 8]), loss


@pytest.mark.parametrize("name", ["case14", "case30", "case57", "case118", "case300"])
def test_matches_pypower(name: str) -> None:
    vm, va, loss = _pypower(pypower_case(name))
    res = run_pf(load_case(name).network)
    assert np.max(np.abs(res.vm_pu - vm)) <= TOL_V_PU
    assert np.max(np.abs(res.va_rad - va)) <= TOL_VA_RAD
    assert abs(res.losses_mw - loss) <= TOL_LOSS_MW


def test_matpower_file_matches_pypower(case3_m) -> None:
    """The .m parser feeds the same numbers to both solvers (tap ratio, shunt, PV bus)."""
    ppc, _ = parse_matpower(case3_m.read_text(), str(case3_m))
    ppc = {k: np.array(v) if isinstance(v, list) else v for k, v in ppc.items()}
    vm, va, loss = _pypower(ppc)
    res = run_pf(load_matpower(case3_m))
    assert np.max(np.abs(res.vm_pu - vm)) <= TOL_V_PU
    assert np.max(np.abs(res.va_rad - va)) <= TOL_VA_RAD
    assert abs(res.losses_mw - loss) <= TOL_LOSS_MW
    assert res.vm_pu[2] == pytest.approx(1.01)  # PV set point held


def test_branch_flows_balance_at_every_bus() -> None:
    """Kirchhoff: a bus's injection equals the sum of its branch-end flows plus its shunt."""
    net = load_case("case118").network
    res = run_pf(net)
    f, t = net.branch_ends
    p_out = np.zeros(net.n_bus)
    np.add.at(p_out, f, res.pf_mw)
    np.add.at(p_out, t, res.pt_mw)
    gs = np.zeros(net.n_bus)
    for s in net.shunts:
        gs[net.bus_index[s.bus]] += s.g_mw
    assert np.allclose(res.p_mw, p_out + gs * res.vm_pu**2, atol=1e-7)
