"""Everything a zone agent knows about the step under way, in one record built at the step's start.

A new step replaces the whole record (:meth:`ZoneAgent._begin`), so nothing of the last step can
leak into the next; what outlives a step (the zone model, its warm start, the zones heard from)
stays on the agent.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from voltzone.agents.candidates import CandidateSearch
from voltzone.agents.coordination import ConsensusState, NewtonRounds, ZoneEnvelope
from voltzone.control.controllers import StepInput

Values = dict[int, tuple[float, float]]
"""bus id -> (V pu, theta rad) of shared buses"""


@dataclass
class StepState:
    inp: StepInput
    t0: float
    """when the step began (the agent's clock, s)"""
    deadline: float
    """by then the decision is out, converged or not (s)"""
    time_limit: float
    """the solver time limit of a round this step (s)"""
    last_values: dict[int, Values]
    """per zone, its latest values of its shared buses (the measured state until heard from)"""
    phase: str
    """the :class:`~voltzone.agents.zone_agent.Phase` of the current round"""
    search: CandidateSearch
    """the candidates agreed so far and those still to try"""
    cons: ConsensusState | None = None
    """targets, multipliers and penalty of the consensus (``exchange``)"""
    silent: set[int] = field(default_factory=set)
    """zones not heard from in time this step"""
    gone: set[int] = field(default_factory=set)
    """silent zones whose liveliness token is down too (a subset)"""
    last_mismatch: float = float("nan")
    phase_round: int = 0
    residual: float = float("inf")
    dual_residual: float = float("inf")
    stable: int = 0
    """rounds this zone's steps have not changed"""
    last_steps: np.ndarray | None = None
    frozen: np.ndarray | None = None
    """the bank steps held in the current rounds (None: free)"""
    decision: object | None = None
    """this zone's best decision so far"""
    my_curvature: np.ndarray | None = None
    my_envelope: ZoneEnvelope | None = None
    newton: NewtonRounds | None = None
    """the Newton rounds under way (their targets, trust region and damping)"""
    q_integer: np.ndarray | None = None
    """the integer round's penalty matrix from the neighbours' curvature"""
    admm_step: bool = False
    """the step's relaxed phase is ADMM (a zone's model was cold), from round 1"""
    most_agreed: tuple[float, object] = (float("inf"), None)
    """(spread, decision) of the most agreed round"""
    mine: Values = field(default_factory=dict)
    """this zone's values of its shared buses this round"""
    wait_deadline: float = 0.0
    """until then the zone waits for the other zones' messages of a round (s)"""
    spread_now: tuple[float, float] = (float("inf"), float("inf"))
    """the spread (V pu, theta rad) of the round just ended"""
    newton_rho: float = 0.0
    """the penalty of this step's Newton rounds (grows where the multiplier updates stall)"""
    updated_spread: float = float("inf")
    """the copies' spread (in tolerances) at the candidate's last multiplier update"""


__all__ = ["StepState", "Values"]
