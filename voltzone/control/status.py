"""What a step ended with: the solver's status, and why a coordination stopped."""

from __future__ import annotations

from enum import StrEnum


class Status(StrEnum):
    OPTIMAL = "optimal"
    INTERRUPTED = "interrupted"
    """stopped by a limit, with a feasible incumbent"""
    INFEASIBLE = "infeasible"
    ERROR = "error"
    """no usable solution (solver failure, or a limit hit before any incumbent)"""
    NOT_OPTIMISED = "not-optimised"
    """a controller that does not optimise (rule, none)"""


class StopReason(StrEnum):
    """Why the zone agents of a step stopped; the worst zone's reason is the step's (order below)."""

    CONVERGED = "converged"
    """the copies agreed within the tolerances (``independent``: its one solve)"""
    ROUND_CAP = "round-cap"
    """``max_rounds`` ran out before they agreed: the best candidate agreed so far"""
    DEADLINE = "deadline"
    """the step's deadline came first: the best candidate agreed so far"""
    LAST_RESORT = "last-resort"
    """the zones stopped before their copies agreed, and the orchestrator's centralized controller
    decided the step (``last_resort``)"""
    FALLBACK = "fallback"
    """a zone had nothing safe and held its previous steps"""
    TAKEOVER = "takeover"
    """a zone was dead, hung, silent or refused, and the rule controller took over its banks"""

    @staticmethod
    def worst(reasons: list[StopReason]) -> StopReason:
        order = list(StopReason)
        return max(reasons, key=order.index, default=StopReason.TAKEOVER)


__all__ = ["Status", "StopReason"]
