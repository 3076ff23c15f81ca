"""How strongly a zoning's zones are coupled: the share of dV/dQ sensitivity between them.

The sensitivities come from :mod:`voltzone.grid.sensitivity`.  The coupling index of a zoning is
the share of sum_{i != j} |S_ij| over PQ pairs that lies between zones.  The neighbour-control
ratio of a zone says whether it can move its own voltages: for each of its PQ buses i, the largest
|dV_i/dQ_j| of a device bus j of another zone against the largest of a device bus of its own; the
zone's figure is the largest over its buses that some device moves.  Above :data:`POOR_CUT` some
bus of the zone answers a neighbour's device more than any of its own, and ``exchange`` has to
agree it by coordination alone.
"""

from __future__ import annotations

import numpy as np

from voltzone.grid.sensitivity import Coupling


def coupling_index(coupling: Coupling, zone_of: np.ndarray) -> float:
    """Share of the total off-diagonal |dV/dQ| that crosses zone borders (0 = fully decoupled).

    ``zone_of`` gives the zone of every network bus position.
    """
    z = zone_of[coupling.index]
    if coupling.s is None:
        return _blocked_index(coupling, z)
    s = np.abs(coupling.s)
    off = ~np.eye(len(z), dtype=bool)
    cross = (z[:, None] != z[None, :]) & off
    total = s[off].sum()
    return float(s[cross].sum() / total) if total > 0 else 0.0


def _blocked_index(coupling: Coupling, z: np.ndarray) -> float:
    """:func:`coupling_index` from S's columns a block at a time (S held as factors)."""
    total = cross = 0.0
    for part, blk in coupling.blocks():
        a = np.abs(blk)
        a[part, np.arange(len(part))] = 0.0
        total += float(a.sum())
        cross += float(a[z[:, None] != z[None, part]].sum())
    return cross / total if total > 0 else 0.0


NOISE = 1e-9
"""|dV/dQ| below this share of the largest device column is rounding, not coupling"""
POOR_CUT = 2.0
"""a zone whose neighbour-control ratio exceeds this is a poor cut for ``exchange`` (a warning); a
heuristic threshold, between the zonings of the small grids that exchange agrees on and case300's"""


def neighbour_control(coupling: Coupling, zone_of: np.ndarray, device: np.ndarray) -> list[float | None]:
    """Per zone (0 .. max(zone_of)): its neighbour-control ratio (see the module), None where no PQ
    bus of the zone answers a device of its own (it has no device at a PQ bus).  ``zone_of`` gives
    the zone of every network bus position, ``device`` whether a bank or SVC sits there."""
    z = zone_of[coupling.index]
    dev = device[coupling.index]
    # per PQ row: the largest |S| to a device column of its own zone, and of another zone
    inside, outside = np.zeros(len(z)), np.zeros(len(z))
    for part, blk in coupling.blocks(np.flatnonzero(dev)):
        a = np.abs(blk)
        same = z[:, None] == z[None, part]
        inside = np.maximum(inside, np.where(same, a, 0.0).max(axis=1))
        outside = np.maximum(outside, np.where(same, 0.0, a).max(axis=1))
    # a bus that no device moves above the solves' rounding (|S| ~ 1e-20 behind a transformer whose
    # far side holds its voltage) has no ratio: its figure would be a quotient of rounding errors
    heard = np.maximum(inside, outside) > NOISE * max(float(inside.max(initial=0.0)), float(outside.max(initial=0.0)))
    out: list[float | None] = []
    for zone in range(int(zone_of.max()) + 1):
        mine = z == zone
        rows = mine & heard
        if not rows.any() or not (mine & dev).any():
            out.append(None)
            continue
        out.append(float(np.max(outside[rows] / np.maximum(inside[rows], 1e-300))))
    return out


__all__ = ["coupling_index", "neighbour_control", "POOR_CUT"]
