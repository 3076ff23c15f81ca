"""The candidates the zones of a step agree one after the other, and which one wins.

Pure bookkeeping, the same in every zone (every zone sees the same summed values): the integer
passes still to run, the fixed candidates still to try (``held``: every zone keeps its previous
steps; ``rounded``: the relaxed steps rounded), the reverts and swaps of the cheapest agreed
steps, every candidate agreed so far with its summed objective, and the agreed relaxed value that
bounds them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from voltzone.control.descent import is_circle
from voltzone.control.options import SolverOptions


class Candidate(StrEnum):
    """What the current Newton rounds agree."""

    PASS = "pass"
    """the steps an integer pass decided"""
    FIXED = "fixed"
    """a fixed candidate: every zone's previous steps held, or the relaxed steps rounded"""
    REVERT = "revert"
    """the cheapest agreed steps with one switched bank back at its previous steps"""
    SWAP = "swap"
    """the cheapest agreed steps with a bank of one zone a step up and a bank of another a step down"""
    MOVE = "move"
    """the cheapest agreed steps with one bank a step up or down"""


Config = tuple
"""every zone's bank steps: ((zone, ((bus, steps), ...)), ...), the same in every zone"""

Slopes = dict[int, tuple[float, float]]
"""bank bus -> (slope of the summed value per step, the objective's own curvature per step^2) at an
agreed candidate, from every zone's envelope of the round that agreed it"""


def swap_bound(slopes: Slopes, up: int, down: int) -> float:
    """The first-order change of the summed value when bank ``up`` goes a step up and ``down`` a step
    down, g_u - g_d + c_u + c_d.  At agreed targets the zones' slopes in the targets sum to zero, so
    a zone's slope in its own steps, targets held, is the whole grid's (the envelope theorem); the
    centralized descent orders its swaps by the same sum (:func:`voltzone.control.descent.change_bound`)."""
    (gu, cu), (gd, cd) = slopes[up], slopes[down]
    return gu - gd + cu + cd


def move_bound(slopes: Slopes, bus: int, d: int) -> float:
    """The first-order change of the summed value when bank ``bus`` moves ``d`` steps, g d + c d^2 (as
    the centralized descent's bound of a single move)."""
    g, c = slopes[bus]
    return g * d + c * d * d


@dataclass
class CandidateSearch:
    integer_left: int
    """integer passes still to run"""
    kind: Candidate = Candidate.PASS
    """what the current Newton rounds agree"""
    passes: list[tuple[float, object, float]] = field(default_factory=list)
    """(summed objective, decision, spread) of every agreed candidate"""
    fixed: list[np.ndarray] = field(default_factory=list)
    """this zone's steps of each fixed candidate still to try"""
    configs: list[Config | None] = field(default_factory=list)
    """every zone's steps of each fixed candidate (None: a zone's message was missing)"""
    queued: Candidate = Candidate.FIXED
    """what the candidates in :attr:`fixed` are: the fixed ones, or (once queued) reverts"""
    evaluated: list[Config | None] = field(default_factory=list)
    """every zone's steps of each agreed candidate"""
    unchanged: int = 0
    """integer passes in a row that repeated steps agreed before"""
    relaxed_value: float = float("-inf")
    """summed value of the agreed relaxed problem (Newton rounds only)"""
    reverts_left: int = 0
    """revert candidates still allowed this step"""
    reverted: set = field(default_factory=set)
    """the configurations whose reverts were generated already"""
    slopes: list[Slopes | None] = field(default_factory=list)
    """the bank slopes of each agreed candidate (None: a zone's were missing)"""
    swaps_left: int = 0
    """swap candidates still allowed this step"""
    swapped: set = field(default_factory=set)
    """the configurations whose swaps were generated already"""
    passes_agreed: int = 0
    """integer passes agreed so far: the steps the zones decided themselves, not a fixed or neighbour
    candidate"""
    moves_left: int = 0
    """single-move candidates still allowed this step"""
    moved: set = field(default_factory=set)
    """the configurations whose single moves were generated already"""

    def cheapest(self) -> float:
        """The lowest summed objective of the candidates agreed so far (inf: none)."""
        return min((p[0] for p in self.passes), default=float("inf"))

    def within_gap(self, options: SolverOptions) -> bool:
        """The cheapest agreed candidate is within the absolute gap of the agreed relaxed value: no
        other steps can be cheaper by more than the gap (the centralized controller's shortcut)."""
        return bool(self.passes) and np.isfinite(self.relaxed_value) and options.within_gap(
            self.cheapest(), self.relaxed_value)

    def agreed_before(self, config: Config | None) -> bool:
        """Every zone's steps ``config`` (None: unknown) were agreed already this step."""
        return config is not None and config in self.evaluated

    def agreed(self, value: float, decision: object, spread: float, config: Config | None,
               slopes: Slopes | None = None) -> None:
        """A candidate of :attr:`kind` agreed at summed objective ``value`` (its banks' ``slopes`` where known)."""
        self.passes_agreed += self.kind == Candidate.PASS
        self.passes.append((value, decision, spread))
        self.evaluated.append(config)
        self.slopes.append(slopes)

    def _cheapest(self) -> int | None:
        """The index of the cheapest agreed candidate (None: none was agreed)."""
        return min(range(len(self.passes)), key=lambda i: self.passes[i][0]) if self.passes else None

    def best_config(self) -> Config | None:
        """Every zone's steps of the cheapest agreed candidate (None: none, or unknown)."""
        i = self._cheapest()
        return None if i is None else self.evaluated[i]

    def reverts(self, prev: dict[int, int]) -> list[Config]:
        """The revert candidates of the cheapest agreed configuration not reverted before: for each bank
        it switched (against ``prev``, bus -> previous steps), the same with that bank back, in bus
        order, at most :attr:`reverts_left`; none once it was reverted or is unknown."""
        config = self.best_config()
        if config is None or config in self.reverted or self.reverts_left <= 0:
            return []
        self.reverted.add(config)
        switched = sorted({b for _, steps in config for b, n in steps if n != prev[b]})
        out = []
        for bus in switched[: self.reverts_left]:
            out.append(tuple((z, tuple((b, prev[b] if b == bus else n) for b, n in steps)) for z, steps in config))
        self.reverts_left -= len(out)
        return out

    def swaps(self, lo: dict[int, int], hi: dict[int, int], below: float) -> list[Config]:
        """The swap candidates of the cheapest agreed configuration not swapped before: a bank of one
        zone a step up and a bank of another zone a step down (a capacitor or reactor step moved from
        one bank to the other, or one of each taken out; within the limits ``lo``, ``hi``),
        those whose :func:`swap_bound` is below ``-below``, lowest first (ties by bus), at most
        :attr:`swaps_left`.  None without every zone's slopes.  A zone's own descent tries the moves
        within the zone; a pair across a boundary, each move dear alone, only the zones together.  A
        pair that would add a capacitor step at one bank and a reactor step at the other (reactive
        power sent in a circle: :func:`voltzone.control.descent.is_circle`) is no swap."""
        got = self._unexpanded(self.swapped, self.swaps_left)
        if got is None:
            return []
        config, slopes, at = got
        def moved(u: int, d: int) -> bool:  # u a step up, d a step down, no capacitor and reactor both added
            (zu, nu), (zd, nd) = at[u], at[d]
            return zu != zd and nu < hi[u] and nd > lo[d] and not is_circle(nu, nd)

        pairs = sorted((swap_bound(slopes, u, d), u, d) for u in at for d in at
                       if u in slopes and d in slopes and moved(u, d))
        chosen = [(u, d) for bound, u, d in pairs if bound < -below][: self.swaps_left]
        self.swaps_left -= len(chosen)
        return [_shifted(config, {u: 1, d: -1}) for u, d in chosen]

    def moves(self, lo: dict[int, int], hi: dict[int, int], below: float) -> list[Config]:
        """The single-move candidates of the cheapest agreed configuration not moved before: one bank a
        step up or down (within ``lo``, ``hi``), those whose :func:`move_bound` is below ``-below``,
        lowest first (ties by bus), at most :attr:`moves_left`; none without every zone's slopes.  A
        zone's own descent judges such a move by its second-order model of the neighbours, which a
        line outage or a stressed step can leave far from their true response; the agreed slopes
        are the whole grid's, and the candidate's agreed value is the true sum."""
        got = self._unexpanded(self.moved, self.moves_left)
        if got is None:
            return []
        config, slopes, at = got
        bounds = sorted((move_bound(slopes, b, d), b, d) for b in at if b in slopes for d in (1, -1)
                        if lo[b] <= at[b][1] + d <= hi[b])
        chosen = [(b, d) for bound, b, d in bounds if bound < -below][: self.moves_left]
        self.moves_left -= len(chosen)
        return [_shifted(config, {b: d}) for b, d in chosen]

    def _unexpanded(self, done: set, left: int) -> tuple[Config, Slopes, dict[int, tuple[int, int]]] | None:
        """(configuration, slopes, bus -> (zone, steps)) of the cheapest agreed candidate, marked in
        ``done``; None where nothing is ``left``, its configuration or slopes are unknown, or it is
        in ``done`` already."""
        i = self._cheapest()
        if i is None or left <= 0 or self.evaluated[i] is None or self.slopes[i] is None:
            return None
        config = self.evaluated[i]
        if config in done:
            return None
        done.add(config)
        return config, self.slopes[i], {b: (z, n) for z, steps in config for b, n in steps}

    def best(self) -> tuple[object, float] | None:
        """(decision, spread) of the cheapest agreed candidate, None if none was agreed."""
        i = self._cheapest()
        if i is None:
            return None
        _, decision, spread = self.passes[i]
        return decision, spread

    def end(self) -> None:
        """Nothing more to try (the gap test held, or the passes repeat)."""
        self.integer_left, self.fixed, self.configs, self.reverts_left = 0, [], [], 0

    def next_fixed(self) -> np.ndarray | None:
        """This zone's steps of the next queued candidate not agreed already (None: none is left)."""
        while self.fixed:
            steps, config = self.fixed.pop(0), self.configs.pop(0)
            if not self.agreed_before(config):
                self.kind = self.queued
                return steps
        return None


def _shifted(config: Config, shift: dict[int, int]) -> Config:
    """``config`` with the banks of ``shift`` (bus -> steps) moved so."""
    return tuple((z, tuple((b, n + shift.get(b, 0)) for b, n in steps)) for z, steps in config)


__all__ = ["Candidate", "CandidateSearch", "Config", "Slopes", "move_bound", "swap_bound"]
