"""Monte Carlo load scenarios (the study's section 5.4.2), seeded and reproducible.

Per non-free bus i, from the case's profiles (all of them together):

* the first step is uniform in [min_i, max_i], the bus's extremes over the profiles;
* each later step adds dP uniform in [-D_i, D_i], D_i the largest one-step change of bus i in
  any profile (later steps are not clipped to [min_i, max_i], as in the study);
* the sum of the non-free injections must be <= 0 at every step (the free buses only
  generate); a step that breaks it is drawn again.

Free-P buses are NaN, as in the case's profiles.  Case ``k`` of a family with seed ``s`` is drawn
from ``numpy.random.default_rng([s, k])``: every case is reproducible on its own, whatever the
order or the process it is drawn in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from voltzone.errors import InputError

MAX_REDRAWS = 10_000


@dataclass(frozen=True)
class MonteCarloRules:
    """Bounds (MW) per bus; NaN at free-P buses."""

    lower_mw: np.ndarray
    upper_mw: np.ndarray
    max_step_mw: np.ndarray

    @property
    def free(self) -> np.ndarray:
        return np.isnan(self.lower_mw)

    @classmethod
    def from_profiles(cls, profiles: dict[str, np.ndarray], lower_factor: float = 1.0,
                      upper_factor: float = 1.0, source: str = "profiles") -> MonteCarloRules:
        """Bounds from the profiles' extremes; the variant divides them (the study's section 5.5
        uses ``lower_factor=2``, ``upper_factor=1.5``: lower / 2, upper / 1.5; where both bounds are
        negative the two scaled values are put back in order)."""
        if not profiles:
            raise InputError(source, "profiles", None, "Monte Carlo scenarios need at least one load profile")
        stack = np.vstack([np.asarray(p, dtype=float) for p in profiles.values()])
        free = np.any(np.isnan(stack), axis=0)
        filled = np.where(np.isnan(stack), 0.0, stack)
        # a bus that only consumes (both bounds < 0) would get lower > upper: keep the scaled pair in order
        a, b = filled.min(axis=0) / lower_factor, filled.max(axis=0) / upper_factor
        lower, upper = np.minimum(a, b), np.maximum(a, b)
        steps = [np.abs(np.diff(np.nan_to_num(np.asarray(p, dtype=float)), axis=0))
                 for p in profiles.values() if len(p) > 1]
        max_step = np.vstack(steps).max(axis=0) if steps else np.zeros_like(lower)
        lower[free] = upper[free] = max_step[free] = np.nan
        if np.any(lower[~free] > upper[~free]):
            bad = int(np.flatnonzero(~free & (lower > upper))[0])
            raise InputError(source, f"bounds[{bad}]", f"{lower[bad]:g} > {upper[bad]:g}", "lower bound above upper")
        return cls(lower, upper, max_step)


def draw_case(rules: MonteCarloRules, steps: int, rng: np.random.Generator) -> np.ndarray:
    """One scenario: ``steps`` x buses MW, NaN at free buses."""
    free = rules.free
    fixed = ~free
    out = np.full((steps, len(free)), np.nan)
    lo, hi, d = rules.lower_mw[fixed], rules.upper_mw[fixed], rules.max_step_mw[fixed]
    if lo.sum() > 0:
        raise InputError("monte_carlo", "lower bounds", f"sum {lo.sum():g} MW", "no draw can have sum <= 0")
    prev = None
    for k in range(steps):
        for _ in range(MAX_REDRAWS):
            p = rng.uniform(lo, hi) if prev is None else prev + rng.uniform(-d, d)
            if p.sum() <= 0.0:
                break
        else:
            raise InputError("monte_carlo", "constraint", "sum <= 0", f"no draw found in {MAX_REDRAWS} tries")
        out[k, fixed] = p
        prev = p
    return out


def scenario(rules: MonteCarloRules, steps: int, seed: int, index: int) -> np.ndarray:
    """Case ``index`` of the family with ``seed`` (steps x buses MW)."""
    return draw_case(rules, steps, np.random.default_rng([seed, index]))


__all__ = ["MonteCarloRules", "draw_case", "scenario"]
