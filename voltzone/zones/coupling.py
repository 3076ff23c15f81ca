"""How strongly a zoning's zones are coupled: the share of dV/dQ sensitivity between them.

The sensitivities come from :mod:`voltzone.grid.sensitivity`.  The coupling index of a zoning is
the share of sum_{i != j} |S_ij| over PQ pairs that lies between zones.
"""

from __future__ import annotations

import numpy as np

from voltzone.grid.sensitivity import Coupling


def coupling_index(coupling: Coupling, zone_of: np.ndarray) -> float:
    """Share of the total off-diagonal |dV/dQ| that crosses zone borders (0 = fully decoupled).

    ``zone_of`` gives the zone of every network bus position.
    """
    z = zone_of[coupling.index]
    s = np.abs(coupling.s)
    off = ~np.eye(len(z), dtype=bool)
    cross = (z[:, None] != z[None, :]) & off
    total = s[off].sum()
    return float(s[cross].sum() / total) if total > 0 else 0.0


__all__ = ["coupling_index"]
