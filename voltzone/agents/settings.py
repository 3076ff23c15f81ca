"""How a zone agent solves and agrees: every tuning constant of the agents, validated, in one record.

:class:`AgentSettings` is one part of :class:`voltzone.settings.Settings`, the object every agent
of a run receives whole (in process, or as JSON over Zenoh).
"""

from __future__ import annotations

from dataclasses import dataclass

from voltzone.agents.coordination import Coordination
from voltzone.errors import InputError

COORDINATIONS = ("independent", "exchange")
"""the decentralized methods: zone agents that coordinate"""
COUPLINGS = ("curvature", "penalty")
POLISHES = ("newton", "admm")
PASSES = ("local", "minlp")
SWEEPS = ("all", "one")
CANDIDATES = ("held", "rounded")
DEFAULT_MAX_ROUNDS = 600


@dataclass(frozen=True)
class AgentSettings:
    method: str = "exchange"
    tol_vm_pu: float = 2e-5
    """spread of the copies of a shared voltage magnitude (pu) at which a candidate is agreed.  An SVC
    holds its bus at its zone's own value, so two of them on either side of a tie line hold set
    points from two zones' copies, and copies a little apart drive reactive power between them in
    the plant; summed values agreed that loosely are optimistic and rank the candidates wrongly
    (docs/decentralized.md; bench/integer_sweep.py's ``tol*`` variants)"""
    tol_va_rad: float = 1e-5
    """the same for a voltage angle (rad), tighter: where SVCs sit at their limits the plant's flow
    follows the angles of a tie line's copies, and copies agreed as loosely as the magnitudes left
    a bus below what the zones' sum predicted (``voltzone faults --inject n-1``)"""
    max_rounds: int = DEFAULT_MAX_ROUNDS
    relax_rounds: int = 300
    """most rounds of the relaxed phase (bank steps continuous) before the integer round; relaxed Newton
    rounds stop at ``relax_newton_rounds`` already"""
    relax_newton_rounds: int = 100
    """most relaxed rounds when they are Newton rounds (``relax="newton"``; at most ``relax_rounds``):
    the integer round then starts from their last accepted targets.  The budget leaves room for a
    step after a line outage, whose boundary targets must travel far from the measured state; cut
    off before they arrive, the integer round starts near the previous steps and cannot reach the
    ones centralized takes (bench/integer_sweep.py's ``relax*`` variants)"""
    relax_tol: float = 1e-4
    """boundary spread (pu and rad) at which the relaxed phase hands over to the integer round"""
    integer_rounds: int = 1
    """rounds in which the zonal MINLP decides the steps; afterwards they are frozen"""
    integer_envelope: bool = True
    """an integer round after agreed Newton rounds also solves the zone pulled to their agreed targets
    with the steps it just decided and sends that envelope, so it is the first Newton round of the
    pass (the Newton rounds start there instead of at the mean of the integer round's copies): one
    round and one sync less a pass (``newton`` polish only)"""
    integer_passes: int = 3
    """times the zones decide their steps: after the first pass agrees, each zone decides again
    against its neighbours' curvature at that agreed point (their steps now whole); of all agreed
    candidates the one with the lowest summed objective is kept (``newton`` polish only)"""
    integer_sweep: str = "all"
    """who re-decides in the integer passes after the first: ``all`` zones at once (against their
    neighbours' curvature at the agreed point), or ``one`` zone a pass, in turn, the others holding
    their steps (a block Gauss-Seidel sweep: no two zones correct the same voltage at once)"""
    warm_passes: str = "local"
    """how the integer passes of a warm step decide: ``local`` (steepest descent over one-step moves of
    single banks, :func:`~voltzone.control.descent.local_search`, pass 1 from the relaxed steps
    rounded, later passes from the last pass's steps: faster, rarely a little dearer) or ``minlp``
    (the zonal MINLP each pass).  The ``scip`` solver (it proves its zonal
    optimum) always runs the MINLP"""
    cold_passes: str = "local"
    """the same for a step that started with ADMM (a zone's model was cold: the first step, a restarted
    agent, a rebuilt model), whose switching is free on the first step (bench/decentralized.py
    compares the two)"""
    candidate_rounds: int = 30
    """Newton rounds a candidate may take to agree before it is dropped (once another one agreed, or
    while another one is queued)"""
    candidate_margin: float = 0.01
    """a candidate is dropped once the Newton model expects its summed objective more than this share
    above the cheapest agreed one (the model's expectation after one round is close to the agreed value)"""
    candidates: tuple[str, ...] = ("held", "rounded")
    """more step candidates agreed and compared after the integer passes: ``held`` (every zone keeps
    its previous steps) and ``rounded`` (the relaxed steps rounded), as the centralized controller's
    upper bounds (``newton`` polish only)"""
    revert_candidates: int = 0
    """most revert candidates a step agrees after the others: the cheapest agreed steps with one bank
    that they switched back at its previous steps, for each such bank in turn, and again from a
    cheaper one (a descent over reverts): a move one zone took against its second-order model of the
    neighbours is so checked against their agreed values (0: none)"""
    zone_swaps: bool = True
    """a zone's descent also tries swaps within the zone (one bank a step up, another a step down)
    where no single move improves, as the centralized descent does, but none that adds a capacitor
    step at one bank and a reactor step at the other: a reactor beside a capacitor, each dear to
    take out alone, can go so.  After a line outage a zone's best steps can lie a swap away from
    where its single moves stop, and the trajectory pays for that step after step (off: fewer
    solves per integer round)"""
    swap_candidates: int = 3
    """most swap candidates a step agrees after the others: the cheapest agreed steps with a bank of
    one zone a step up and a bank of another a step down, the pairs whose first-order change (the
    zones' slopes in their held steps) promises a decrease, most promising first, and again from a
    cheaper one.  No zone's descent can make such a move, each half dear alone (0: none)"""
    move_candidates: int = 3
    """most single-move candidates a step agrees after the swaps: the cheapest agreed steps with one bank a
    step up or down, where the zones' slopes promise a decrease, most promising first, and again
    from a cheaper one.  A zone's descent judges such a move by its second-order model of the
    neighbours, which a line outage can leave far from their response (0: none)"""
    round_timeout_s: float = 30.0
    """how long to wait for the other zones' messages of a round before going on with what arrived"""
    alpha: float = 1.6
    """over-relaxation of the consensus update (1: plain ADMM; Boyd et al. 2011 suggest 1.5-1.8)"""
    overlap: int = 0
    """rings of neighbouring buses a zone models with their power balance and devices (0: none)"""
    rezone_after_outage: bool = False
    """where a line outage leaves a zone in pieces joined only through other zones, its smaller pieces
    join the neighbouring zone they are most tied to (:func:`voltzone.zones.model.after_outage`;
    the orchestrator and every agent derive the same).  Off: the zone keeps its pieces, each held in
    place by the copies of its boundary voltages (bench/n1_rezone.py measures both)"""
    integer_rho: float | None = None
    """consensus penalty during the integer rounds (None: the current one; ``penalty`` coupling only)"""
    switch_envelope: bool = False
    """zone models write the switching cost as its convex envelope over the integers (the same cost
    at whole steps; the relaxed rounds no longer favour half steps everywhere)"""
    relax: str = "newton"
    """how the relaxed phase (bank steps continuous) agrees: ``admm`` or ``newton`` (the Newton rounds
    of the polish; the curvature then comes with them).  Without the Newton model's walls
    (``coordination.newton_walls``) a cold model (its first step, restarted, or rebuilt after an
    outage) starts with ADMM, and then every zone does (from round 2): from the measured state
    Newton rounds without walls did not converge"""
    polish: str = "newton"
    """how the continuous part is agreed after the integer round: ``newton`` (every zone sends the
    gradient and Hessian of its optimal value in the common targets; all take the same Newton
    step) or ``admm`` (the consensus rounds of the relaxed phase)"""
    newton_tol: float = 1e-5
    """largest Newton step (pu or rad) at which the Newton rounds may stop"""
    newton_decrease_tol: float = 1e-4
    """the Newton rounds of a pass or candidate may also stop where their model expects the summed
    objective to fall by less than this (objective units) at its minimum: a tenth of the centralized
    solver's absolute gap, as their values decide between candidates"""
    newton_decrease_rel: float = 1e-3
    """... or by less than this fraction of the summed value, where that is smaller: on a grid whose
    objective is a few times ``newton_decrease_tol`` (case30's losses) the absolute test alone
    stops a candidate a percent short of its optimum"""
    relaxed_decrease_tol: float = 1e-3
    """the same for the relaxed Newton rounds, whose value only bounds the passes (the model's expected
    minimum is taken as that bound) and whose point seeds the integer round: the centralized absolute
    gap"""
    integer_coupling: str = "curvature"
    """what a zone's integer round sees of its neighbours: ``curvature`` (their value functions' Hessians
    in the shared voltages, exchanged in one extra round) or ``penalty`` (the ADMM penalty rho)"""
    heartbeat_s: float = 0.5
    """period of the application heartbeat (s)"""
    resend_s: float = 0.05
    """while waiting for the other zones' messages of a round, the zone's own is repeated this long after
    it was sent, then at twice the last gap up to ``heartbeat_s`` (s)"""
    heartbeat_timeout_s: float = 10.0
    """a zone not heard from for this long is silent for the rest of the step (s)"""
    decision_repeats: int = 3
    """times the decision is repeated (one per heartbeat) until the next step"""
    deadline_share: float = 0.8
    """share of the step's deadline by which the agent publishes its decision, converged or not"""
    coordination: Coordination = Coordination()
    """the constants of the coordination maths (penalties, trust region, damping)"""

    def __post_init__(self) -> None:
        self.check()

    def candidate_decrease_tol(self, value: float) -> float:
        """The settle tolerance of a pass's or candidate's Newton rounds at summed value ``value``:
        ``newton_decrease_tol``, or ``newton_decrease_rel`` of the value where that is smaller."""
        cap = self.newton_decrease_rel * abs(value) if self.newton_decrease_rel else float("inf")
        return min(self.newton_decrease_tol, cap)

    def check(self, source: str = "settings") -> None:
        """Refuse what cannot run, naming the field (InputError); ``max_rounds`` as ``--max-rounds``."""
        for name, known in (("method", COORDINATIONS), ("relax", POLISHES), ("polish", POLISHES),
                            ("warm_passes", PASSES), ("cold_passes", PASSES), ("integer_coupling", COUPLINGS),
                            ("integer_sweep", SWEEPS)):
            if getattr(self, name) not in known:
                raise InputError(source, name, getattr(self, name), f"known: {', '.join(known)}")
        if not isinstance(self.candidates, tuple) or set(self.candidates) - set(CANDIDATES):
            raise InputError(source, "candidates", self.candidates, f"known: {', '.join(CANDIDATES)}")
        _whole(self, source, ("max_rounds", "relax_rounds", "relax_newton_rounds", "integer_rounds", "integer_passes",
                              "candidate_rounds"), 1)
        _whole(self, source, ("decision_repeats", "overlap", "revert_candidates", "swap_candidates",
                              "move_candidates"), 0)
        _positive(self, source, ("newton_decrease_tol", "newton_decrease_rel", "relaxed_decrease_tol"),
                  zero=True)  # 0: that test is off
        _positive(self, source, ("tol_vm_pu", "tol_va_rad", "relax_tol", "newton_tol", "round_timeout_s", "heartbeat_s",
                                 "resend_s", "heartbeat_timeout_s", "candidate_margin", "alpha"))
        if not 0 < self.deadline_share <= 1:
            raise InputError(source, "deadline_share", self.deadline_share, "must be in (0, 1]")
        if not 0 < self.alpha < 2:
            raise InputError(source, "alpha", self.alpha, "over-relaxation needs 0 < alpha < 2")
        if self.heartbeat_timeout_s <= self.heartbeat_s:
            raise InputError(source, "heartbeat_timeout_s", self.heartbeat_timeout_s,
                             f"must exceed heartbeat_s={self.heartbeat_s:g}")
        if self.integer_rho is not None and not self.integer_rho > 0:
            raise InputError(source, "integer_rho", self.integer_rho, "must be positive (or null)")
        self.coordination.check(source)
        if self.max_rounds < self.integer_rounds + 4:
            raise InputError("--max-rounds", "max_rounds", self.max_rounds, f"needs at least {self.integer_rounds + 4} "
                             "(a relaxed, the curvature, the integer and two polishing rounds)")

    @property
    def relax_limit(self) -> int:
        """Relaxed rounds allowed: ``relax_rounds``, but at most half of ``max_rounds``."""
        return max(1, min(self.relax_rounds, self.max_rounds // 2))


def _whole(obj: object, source: str, names: tuple[str, ...], least: int) -> None:
    for name in names:
        v = getattr(obj, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < least:
            raise InputError(source, name, v, f"must be a whole number >= {least}")


def _positive(obj: object, source: str, names: tuple[str, ...], zero: bool = False) -> None:
    for name in names:
        v = getattr(obj, name)
        number = not isinstance(v, bool) and isinstance(v, int | float)
        if not number or not (0 <= v if zero else 0 < v) or v == float("inf"):
            raise InputError(source, name, v, "must be a number >= 0" if zero else "must be a positive number")
