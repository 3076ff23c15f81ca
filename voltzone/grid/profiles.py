"""A day of load for any network: a documented 24-hour shape times seeded per-bus noise.

Shape: the IEEE Reliability Test System's hourly load of a winter weekday, in % of the daily
peak (IEEE RTS Task Force, "IEEE Reliability Test System", IEEE Trans. PAS-98(6), 1979, Table 4;
the same table in the RTS-96 update).  The case's own loads are taken as the peak.

Per hour h and bus b with a load:  P_load(h, b) = P_load(b) * shape(h) * (1 + noise * e(h, b)),
e ~ N(0, 1) from ``numpy.random.default_rng(seed)``, the factor clipped to [0.5, 1.5]; the load's
reactive power follows with the same factor (constant power factor).  Dispatchable generation
(every generator not on a free-P or reference bus) follows the system shape, so the reference
bus does not carry the whole daily swing.  Free-P and reference buses are NaN (the optimiser or
the power flow sets them), as in the study case's profiles.
"""

from __future__ import annotations

import numpy as np

from voltzone.grid.network import BusType, Network

RTS_WINTER_WEEKDAY_PCT = (67, 63, 60, 59, 59, 60, 74, 86, 95, 96, 96, 95,
                          95, 95, 93, 94, 99, 100, 100, 96, 91, 83, 73, 63)
"""hourly load of a winter weekday in % of the daily peak, hours 0-1 ... 23-24 (IEEE RTS, Table 4)"""
DEFAULT_NOISE = 0.05


def daily_profile(net: Network, seed: int = 0, noise: float = DEFAULT_NOISE,
                  shape: tuple[float, ...] = RTS_WINTER_WEEKDAY_PCT) -> tuple[np.ndarray, np.ndarray]:
    """(P, Q): hours x buses net injections, MW and MVAr; P is NaN at free-P and reference buses."""
    rng = np.random.default_rng(seed)
    s = np.asarray(shape, dtype=float) / 100.0
    hours, n = len(s), net.n_bus
    idx = net.bus_index
    load_p, load_q = np.zeros(n), np.zeros(n)
    for ld in net.loads:
        load_p[idx[ld.bus]] += ld.p_mw
        load_q[idx[ld.bus]] += ld.q_mvar
    gen_p, gen_q = np.zeros(n), np.zeros(n)
    for g in net.generators:
        if g.in_service:
            gen_p[idx[g.bus]] += g.p_mw
            gen_q[idx[g.bus]] += g.q_mvar
    factor = np.clip(1.0 + noise * rng.standard_normal((hours, n)), 0.5, 1.5) * s[:, None]
    p = gen_p[None, :] * s[:, None] - load_p[None, :] * factor
    q = gen_q[None, :] - load_q[None, :] * factor
    free = net.free_p_mask | (np.array([b.type for b in net.buses]) == BusType.REF)
    p[:, free] = np.nan
    return p, q


__all__ = ["daily_profile", "RTS_WINTER_WEEKDAY_PCT"]
