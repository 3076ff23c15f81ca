"""The built-in study network."""

from __future__ import annotations

import math

import numpy as np

from voltzone.grid.cases import load_case
from voltzone.grid.powerflow import run_pf


def test_ybus_entry_of_one_line_by_hand() -> None:
    """Line 1 (bus 1 - bus 2, 35 km Grackle): series and charging admittance computed by hand."""
    case = load_case("south_norway16")
    net = case.network
    zb = 410.0**2 / 100.0  # 1681 ohm
    z = (0.02 + 0.32j) * 35.0 / zb
    y_series = 1.0 / z
    b_half = 2 * math.pi * 50 * 11e-9 * 35.0 * zb / 2
    ybus = net.admittance.ybus.toarray()
    i, j = net.bus_index[1], net.bus_index[2]
    assert np.isclose(ybus[i, j], -y_series, rtol=1e-12)
    # bus 1 has lines 1 (to 2, 35 km) and 2 (to 16, 88.5 km)
    z2 = (0.02 + 0.32j) * 88.5 / zb
    b2_half = 2 * math.pi * 50 * 11e-9 * 88.5 * zb / 2
    assert np.isclose(ybus[i, i], y_series + 1 / z2 + 1j * (b_half + b2_half), rtol=1e-12)


def test_case_facts() -> None:
    case = load_case("south_norway16")
    net = case.network
    assert net.n_bus == 16 and len(net.branches) == 19
    assert net.base_mva == 100.0 and net.frequency_hz == 50
    assert set(case.profiles) == {"light", "heavy"}
    assert all(p.shape == (12, 16) for p in case.profiles.values())
    assert np.allclose(net.vmin_pu * 410, 400) and np.allclose(net.vmax_pu * 410, 420)
    assert "RECONSTRUCTED" in case.provenance["topology"]


def test_light_profile_first_step_solves_and_free_buses_share_balance() -> None:
    case = load_case("south_norway16")
    p, q = case.injections("light", 0)
    res = run_pf(case.network, p, q)
    idx = case.network.bus_index
    assert res.vm_pu[idx[16]] == 1.0 and res.va_rad[idx[16]] == 0.0
    # buses 9 and 16 take equal shares of (losses - sum of scheduled injections)
    share = (res.losses_mw - np.sum(p)) / 2
    assert np.isclose(res.p_mw[idx[9]], share, atol=1e-6)
    assert np.isclose(res.p_mw[idx[16]], share, atol=1e-6)
    # no reactive load in the study's model: Q is zero everywhere but at the reference bus
    others = np.arange(16) != idx[16]
    assert np.allclose(res.q_mvar[others], 0.0, atol=1e-6)
