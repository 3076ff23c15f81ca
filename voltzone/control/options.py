"""Objective weights and solver settings: one validated, documented place.

Objective (all reactive powers in per unit of the device set's base, voltages in pu,
losses in pu of the network base):

    w_v * sum(eps^2) + w_switch * sum((Q - Q_prev)^2) + w_comp * sum(Q^2)
    + w_svc * sum(Qsvc^2) + w_loss * P_loss + w_flat * sum((V - 1)^2)

Default ``w_loss`` = 1.0 per pu (0.01 per MW on a 100 MVA base): one bank switching
(w_switch * 1^2 = 0.1) is worth 10 MW of loss reduction, and 1 kV outside the band
(w_v * (1/410)^2 = 5.9) outweighs 590 MW: the priority order stays voltage band >
switching > losses.  ``w_loss=0, w_flat=0`` is the study's objective exactly.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from typing import Any

from voltzone.errors import InputError

DEFAULT_W_LOSS = 1.0


@dataclass(frozen=True)
class Weights:
    w_v: float = 1e6
    """voltage-band deviation, per pu^2"""
    w_switch: float = 0.1
    """bank switching (Q - Q_prev)^2, per device-pu^2"""
    w_comp: float = 1e-3
    """banks in use Q^2, per device-pu^2"""
    w_svc: float = 1.0
    """SVC use Qsvc^2, per device-pu^2"""
    w_loss: float = DEFAULT_W_LOSS
    """real-power loss of the grid, per network-pu"""
    w_flat: float = 0.0
    """flat voltage profile (V - 1)^2, per pu^2 (the study's section 11.2.1)"""
    w_stability: float = 1e3
    """voltage-stability margin exceeded, per pu/pu (linear: an exact penalty, see the formulation)"""
    first_step_w_switch: float | None = None
    """w_switch on the first step; None: the same as every later step's (the banks start from the
    case's own state).  The study's case sets 0: its first step settles the banks freely."""

    MODEL_WEIGHTS = ("w_v", "w_comp", "w_svc", "w_loss", "w_flat", "w_stability")
    """the weights a model holds as parameters (w_switch differs between steps: see switch_weight)"""

    def __post_init__(self) -> None:
        self.validate("settings")

    def switch_weight(self, first_step: bool) -> float:
        """The switching weight of a step."""
        if first_step and self.first_step_w_switch is not None:
            return self.first_step_w_switch
        return self.w_switch

    def validate(self, source: str = "--weights") -> Weights:
        for f in fields(self):
            v = getattr(self, f.name)
            if v is None and f.name == "first_step_w_switch":
                continue
            if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v) or v < 0:
                raise InputError(source, f.name, v, "must be a finite number >= 0")
        return self

    @classmethod
    def from_case(cls, data: Mapping[str, Any], source: str = "case") -> Weights:
        """The case file's ``objective_weights`` (the study's), plus the default loss weight."""
        raw = data.get("objective_weights", {})
        where = f"{source}:objective_weights"
        if not isinstance(raw, Mapping):
            raise InputError(where, "objective_weights", type(raw).__name__, "expected an object")
        names = {f.name for f in fields(cls)}
        for k, v in raw.items():
            if k in names and (isinstance(v, bool) or not isinstance(v, int | float)):
                raise InputError(where, k, v, "must be a number")
        kwargs = {k: float(v) for k, v in raw.items() if k in names}
        return _made(f"{source}:objective_weights", cls, **kwargs)

    def with_overrides(self, spec: str | Mapping[str, float] | None, source: str = "--weights") -> Weights:
        """Apply ``"w_loss=0,w_flat=0"`` (CLI) or a mapping (API)."""
        if not spec:
            return self
        items: dict[str, Any] = {}
        if isinstance(spec, str):
            for part in spec.split(","):
                if "=" not in part:
                    raise InputError(source, "weights", part, "expected name=value")
                k, v = (s.strip() for s in part.split("=", 1))
                try:
                    items[k] = float(v)
                except ValueError:
                    raise InputError(source, k, v, "not a number") from None
        else:
            items = dict(spec)
        names = {f.name for f in fields(self)}
        for k in items:
            if k not in names:
                raise InputError(source, k, items[k], f"unknown weight (known: {', '.join(sorted(names))})")
        return _made(source, replace, self, **items)


@dataclass(frozen=True)
class SolverOptions:
    """Termination rules and backend settings (defaults: the study's, from the case file)."""

    solver: str = "bonmin"
    absolute_gap: float = 0.00099
    time_limit_s: float = 300.0
    first_step_time_limit_s: float = 900.0
    num_resolve_at_root: int = 10
    node_comparison: str = "best-bound"
    """BONMIN node selection: best-bound, depth-first, breadth-first, dynamic, best-guess"""
    warm_start: bool = True
    """start every step from the previous step's solution"""
    extra: tuple[tuple[str, object], ...] = ()
    """further raw solver options, e.g. (("bonmin.variable_selection", "most-fractional"),)"""
    feas_tol: float = 1e-4
    """largest constraint, bound or integrality violation accepted in a returned point"""
    random_point_radius: float = 1.0
    """largest coordinate of BONMIN's random starting points for the root re-solves: its default (1e5)
    reaches the unbounded stability sensitivities, and such starts fail after thousands of iterations"""
    dense_kkt_max: int = 300
    """largest model (variables) whose sensitivity (KKT) system is assembled and solved dense; above,
    by sparse LU (bench/profile_step.py times both)"""

    path: str = "auto"
    """how the centralized controller decides a step: ``descent`` (relaxation, rounding, re-solve,
    descent over single and swap moves, then BONMIN as an improver within the step's budget),
    ``tree`` (BONMIN's branch and bound from bounding points, the earlier path), or ``auto``: the tree
    on the study's own cases (where it finds cheaper steps than the descent at the study's sizes),
    the descent on every other (see :meth:`centralized_path`)"""

    relative_gap: float = 1e-3
    """the descent path stops, and skips the improver, within this share of its objective above the
    relaxation's (or within ``absolute_gap``, whichever is wider)"""
    descent_moves: int = 8
    """the descent path re-solves at most this many moves a step (a count, not a time, so a step
    decides the same on every machine)"""
    descent_effort: float = 0.75
    """the descent path's fixed-step re-solves (its starts and moves) may take this many times the
    Ipopt iterations of the step's relaxation (a count, as ``descent_moves``): the discrete part of a
    step then costs about one more relaxation"""
    descent_floor: float = 2000.0
    """... but at least this many Ipopt iterations times buses (a count of work, the same small amount
    on any grid): on a small grid a share of a relaxation of a few iterations leaves the descent no
    move at all"""
    improve_time_s: float = 0.0
    """the descent path's BONMIN improver: its time per step (s), at most until the time limit;
    0: no improver"""

    SOLVERS = ("bonmin", "scip", "ipopt")
    PATHS = ("auto", "descent", "tree")
    MINLP_SOLVERS = ("bonmin", "scip")
    """the backends that decide integer steps (Ipopt solves only the continuous relaxation)"""

    def __post_init__(self) -> None:
        self.validate("settings")

    def centralized_path(self, study_model: bool) -> str:
        """The path a centralized controller takes (``descent`` or ``tree``) on a case that is (or is not)
        one of the study's own (:attr:`voltzone.grid.cases.Case.study_model`)."""
        if self.path != "auto":
            return self.path
        return "tree" if study_model else "descent"

    def within_descent_gap(self, upper: float, lower: float) -> bool:
        """``upper`` is within the absolute or the relative gap of ``lower`` (the descent path's test)."""
        return upper - lower <= max(self.absolute_gap, self.relative_gap * abs(upper))

    def within_gap(self, upper: float, lower: float) -> bool:
        """``upper`` (a feasible objective) is within the absolute gap of ``lower`` (a bound): nothing
        can be cheaper by more than the gap, so the search may stop there."""
        return upper - lower <= self.absolute_gap

    def validate(self, source: str = "--solver") -> SolverOptions:
        if self.solver not in self.SOLVERS:
            raise InputError(source, "solver", self.solver, f"unknown solver (known: {', '.join(self.SOLVERS)})")
        for name in ("absolute_gap", "time_limit_s", "first_step_time_limit_s"):
            v = getattr(self, name)
            if not math.isfinite(v) or v < 0 or (name != "absolute_gap" and v == 0):
                raise InputError(source, name, v, "must be a positive number")
        b = self.descent_moves
        if isinstance(b, bool) or not isinstance(b, int) or b < 0:
            raise InputError(source, "descent_moves", b, "must be a whole number >= 0")
        for name in ("descent_effort", "descent_floor", "improve_time_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not 0 <= v < math.inf:
                raise InputError(source, name, v, "must be a number >= 0")
        if self.path not in self.PATHS:
            raise InputError(source, "path", self.path, f"unknown centralized path (known: {', '.join(self.PATHS)})")
        if self.num_resolve_at_root < 0:
            raise InputError(source, "num_resolve_at_root", self.num_resolve_at_root, "must be >= 0")
        if self.node_comparison not in ("best-bound", "depth-first", "breadth-first", "dynamic", "best-guess"):
            raise InputError(source, "node_comparison", self.node_comparison, "unknown BONMIN node comparison")
        if isinstance(self.relative_gap, bool) or not isinstance(self.relative_gap, int | float) or not (
                0 <= self.relative_gap < 1):
            raise InputError(source, "relative_gap", self.relative_gap, "must be a number in [0, 1)")
        for name in ("feas_tol", "random_point_radius"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not 0 < v < math.inf:
                raise InputError(source, name, v, "must be a positive number")
        if isinstance(self.dense_kkt_max, bool) or not isinstance(self.dense_kkt_max, int) or self.dense_kkt_max < 0:
            raise InputError(source, "dense_kkt_max", self.dense_kkt_max, "must be a whole number >= 0")
        return self

    @classmethod
    def from_case(cls, data: Mapping[str, Any], **overrides: Any) -> SolverOptions:
        raw = data.get("termination", {})
        if not isinstance(raw, Mapping):
            raise InputError("case:termination", "termination", type(raw).__name__, "expected an object")
        kwargs: dict[str, Any] = {}
        for src, dst in (
            ("absolute_gap", "absolute_gap"),
            ("time_limit_s", "time_limit_s"),
            ("first_step_time_limit_s", "first_step_time_limit_s"),
            ("num_resolve_at_root", "num_resolve_at_root"),
        ):
            if src in raw:
                v = raw[src]
                integer = dst == "num_resolve_at_root"
                if isinstance(v, bool) or not isinstance(v, int if integer else int | float):
                    kind = "must be an integer" if integer else "must be a number"
                    raise InputError("case:termination", src, v, kind)
                kwargs[dst] = v
        kwargs.update({k: v for k, v in overrides.items() if v is not None})
        return _made("--solver", cls, **kwargs)


def _made(source: str, make: Any, *args: Any, **kwargs: Any) -> Any:
    """``make(*args, **kwargs)``, its InputError (a record checks itself when built) naming ``source``."""
    try:
        return make(*args, **kwargs)
    except InputError as exc:
        raise InputError(source, exc.field, exc.value, exc.reason) from None
    except TypeError as exc:  # an unknown field
        raise InputError(source, "fields", sorted(kwargs), str(exc)) from None
