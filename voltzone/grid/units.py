"""Conversions of physical line data to per unit (the only place where ohms and farads appear)."""

from __future__ import annotations

import math


def impedance_base_ohm(base_kv: float, base_mva: float) -> float:
    """Z_base = V_base^2 / S_base (ohm), with V in kV and S in MVA."""
    return base_kv**2 / base_mva


def line_pu_from_km(
    length_km: float,
    r_ohm_per_km: float,
    x_ohm_per_km: float,
    c_nf_per_km: float,
    *,
    base_kv: float,
    base_mva: float,
    frequency_hz: float,
) -> tuple[float, float, float]:
    """Series r, x and total charging b of a pi-equivalent line, in pu.

    b = 2*pi*f*C*length (S) times Z_base; half of it sits at each end of the line.
    """
    zb = impedance_base_ohm(base_kv, base_mva)
    r = r_ohm_per_km * length_km / zb
    x = x_ohm_per_km * length_km / zb
    b = 2.0 * math.pi * frequency_hz * c_nf_per_km * 1e-9 * length_km * zb
    return r, x, b
