"""The coordination of one zone over one step: which solve a round runs, what ends it, what is decided.

:class:`ZoneRounds` is built when a step begins, from the zone's model (:class:`ZoneModel`), the
step's state (:class:`StepState`) and the settings.  The agent hands it each round's time limit
(:meth:`ZoneRounds.solve`, which returns the round's message) and every zone's messages of the
round (:meth:`ZoneRounds.end`); once :attr:`ZoneRounds.decided` is set, the step is decided.  No
messages are sent here and no clock is read, so a test drives it with made-up messages.  The
phases and their order are described in docs/decentralized.md.
"""

from __future__ import annotations

import logging
from enum import StrEnum
from typing import NamedTuple

import numpy as np

from voltzone.agents.candidates import Candidate, CandidateSearch
from voltzone.agents.coordination import NewtonRounds, Walls, ZoneEnvelope, combined_curvature, spread, update
from voltzone.agents.settings import AgentSettings
from voltzone.agents.step_state import StepState
from voltzone.agents.zone_model import ZoneModel
from voltzone.bus.codec import BoundaryBody, DecisionBody, Message, StepBody
from voltzone.control.controllers import StepInput
from voltzone.control.devices import DeviceSet
from voltzone.control.envelope import unsmoothed
from voltzone.control.options import SolverOptions
from voltzone.control.status import StopReason
from voltzone.zones.model import Zone

logger = logging.getLogger(__name__)


class Phase(StrEnum):
    """The kind of round an ``exchange`` zone is in (sent in its boundary messages)."""

    RELAX = "relax"
    """bank steps continuous, agreed by Newton rounds (ADMM: a cold model without the walls)"""
    CURVATURE = "curvature"
    """every zone sends the curvature of its value function in its shared voltages"""
    INTEGER = "integer"
    """the zonal MINLP (or the descent) decides the bank steps"""
    NEWTON = "newton"
    """steps frozen: Newton rounds on common targets of the shared voltages"""
    POLISH = "polish"
    """steps frozen: ADMM rounds (``polish="admm"``)"""


class Decided(NamedTuple):
    rounds: int
    mismatch: float
    """the spread of the shared copies (pu / rad)"""
    stop: StopReason


class ZoneRounds:
    def __init__(self, zm: ZoneModel, st: StepState, agent: AgentSettings, options: SolverOptions, zone: Zone,
                 zone_ids: list[int], devices: DeviceSet, step: int) -> None:
        self.zm, self.st, self.settings, self.coord, self.options = zm, st, agent, agent.coordination, options
        self.zone, self.zone_ids, self.devices, self.step = zone, zone_ids, devices, step
        self.shared, self.shared_of, self.owned = zm.shared, zm.shared_of, zm.owned
        self.round = 1
        self.decided: Decided | None = None
        """set once the step is decided (its round count, spread and stop reason)"""

    @classmethod
    def begin(cls, zm: ZoneModel, body: StepBody, step: int, agent: AgentSettings, options: SolverOptions,
              zone: Zone, zone_ids: list[int], devices: DeviceSet, t0: float) -> ZoneRounds:
        """A step from its message: the zone model loaded, the step's state, the first phase."""
        deadline = t0 + agent.deadline_share * float(body.deadline_s)
        time_limit = float(body.solver_time_limit_s.get(zone.id, options.time_limit_s))
        inp = StepInput(step=step, p_mw=np.asarray(body.p_mw), q_mvar=np.asarray(body.q_mvar),
                        prev_steps=np.asarray(body.prev_steps, dtype=int),
                        prev_svc_mvar=np.asarray(body.prev_svc_mvar, dtype=float))
        vm, va = body.boundary_vm, body.boundary_va
        exchange = agent.method == "exchange"
        # until a zone is heard from, its values are the measured state: a zone silent from the start
        # of the step holds its side at the measured voltages (as in ``independent``)
        st = StepState(
            inp=inp, t0=t0, deadline=deadline, time_limit=time_limit,
            last_values={z: {b: (vm[b], va[b]) for b in buses} for z, buses in zm.shared_of.items()},
            phase=Phase.RELAX if exchange else Phase.INTEGER, search=CandidateSearch(
                agent.integer_passes, reverts_left=agent.revert_candidates, swaps_left=agent.swap_candidates,
                moves_left=agent.move_candidates),
            newton_rho=agent.coordination.newton_rho)
        cold = zm.begin(inp, vm, va)
        if exchange:
            st.cons = zm.consensus(vm, va)
        rounds = cls(zm, st, agent, options, zone, zone_ids, devices, step)
        if exchange and agent.relax == "newton" and (not cold or agent.coordination.newton_walls):
            st.phase = Phase.NEWTON  # with no steps frozen: the relaxed problem
            rounds.start_newton(st.last_values)
        return rounds

    def solve(self, limit: float) -> BoundaryBody | None:
        """This zone's solve of the round (relaxed, curvature, integer, Newton or ADMM polish) within
        ``limit`` s; returns the round's message (None where the zone decided: ``independent``)."""
        self.st.phase_round += 1
        if self.settings.method == "exchange" and self.st.phase != Phase.NEWTON:  # Newton rounds load their own
            integer = self.st.phase == Phase.INTEGER
            curv = integer and self.settings.integer_coupling == "curvature"
            self.zm.load(self.st.cons, self.st.q_integer if curv else None,
                         self.settings.integer_rho if integer and not curv else None)
        if self.st.phase == Phase.CURVATURE:
            self._curvature(limit)
        elif self.st.phase == Phase.NEWTON:
            self._newton_solve(limit)
        elif self.st.phase == Phase.RELAX:
            self.zm.relaxed(limit)
        elif self.st.phase == Phase.INTEGER:
            self._solve_integer(limit)
        else:
            self.st.decision = self.zm.fixed(self.st.inp, self.st.frozen, limit)
        return self._message()

    def _solve_integer(self, limit: float) -> None:
        """The integer round: the pruned descent over one-step bank moves (pass 1 from the relaxed steps
        rounded, later passes from the last pass's steps), else the zonal MINLP; where this round is
        also the pass's first Newton round, the envelope at the agreed targets too.  A warm step tests
        the gap on the summed values (:meth:`_next_candidate`), a cold step's descents on the zone's
        own relaxation."""
        passes = self.settings.cold_passes if self.st.admm_step else self.settings.warm_passes
        turn = self._turn()
        if turn is not None and turn != self.zone.id:  # one zone re-decides a pass: the others hold theirs
            self.st.decision = self.zm.fixed(self.st.inp, self.st.frozen, limit)
        else:
            self.st.decision = self.zm.integer(self.st.inp, limit, self.st.frozen, passes == "local",
                                               self.st.admm_step)
        self.st.my_envelope = None
        if self._merged_integer_round() and self.st.decision is not None:
            # the pass's first Newton round: the agreed targets, the steps just decided
            frozen, self.st.frozen = self.st.frozen, self.zm.steps()
            self.st.newton.targets = dict(self.st.newton.base[0])
            self._newton_solve(limit)
            self.st.frozen = frozen

    def _turn(self) -> int | None:
        """The zone that re-decides its steps this integer pass (``integer_sweep`` ``one``: after the
        first pass, where every zone decides, one zone a pass in turn); None: every zone."""
        if self.settings.integer_sweep != "one":
            return None
        p = self.settings.integer_passes - self.st.search.integer_left
        return None if p <= 1 else self.zone_ids[(p - 2) % len(self.zone_ids)]

    def _settled_passes(self) -> None:
        """A pass repeated steps agreed before: the passes end (with ``integer_sweep`` ``one``, once
        every zone in turn had nothing to change)."""
        search = self.st.search
        search.unchanged += 1
        if self.settings.integer_sweep != "one" or search.unchanged >= len(self.zone_ids):
            search.integer_left = 0

    def _message(self) -> BoundaryBody | None:
        """After a round's solve: this zone's steps and copies of the shared buses for the others (or,
        ``independent``, its decision)."""
        steps = self.zm.steps()
        frozen_phase = self.st.phase in (Phase.RELAX, Phase.CURVATURE)
        same = not frozen_phase and self.st.last_steps is not None and np.array_equal(steps, self.st.last_steps)
        self.st.stable = self.st.stable + 1 if same else 0
        self.st.last_steps = None if frozen_phase else steps
        if self.settings.method == "independent":
            self._publish_decision(rounds=1, mismatch=0.0)
            return None
        self.st.mine = self.zm.shared_values()
        extra: dict = {}
        if self.st.phase == Phase.CURVATURE and self.st.my_curvature is not None:
            extra["curvature"] = [float(x) for x in self.st.my_curvature.ravel()]
        if (self.st.phase == Phase.NEWTON or self._merged_integer_round()) and self.st.my_envelope is not None:
            e, g, value, walls, slopes = self.st.my_envelope
            extra = {"curvature": [float(x) for x in e.ravel()], "gradient": [float(x) for x in g],
                     "value": float(value), "walls": None if walls is None else walls.flat()}
            if slopes is not None:  # empty for a zone without banks: the same in every zone's sums
                extra["bank_slope"] = {b: sc[0] for b, sc in slopes.items()}
                extra["bank_curvature"] = {b: sc[1] for b, sc in slopes.items()}
        body = BoundaryBody(
            vm={b: v for b, (v, _) in self.st.mine.items()}, va={b: a for b, (_, a) in self.st.mine.items()},
            steps={b.bus: int(n) for b, n in zip(self.zm.banks, steps, strict=True)}, phase=str(self.st.phase),
            residual=self.st.residual if np.isfinite(self.st.residual) else 1e9, stable=self.st.stable, **extra)
        return body

    def _merged_integer_round(self) -> bool:
        """This integer round is also the first Newton round of its pass (:attr:`AgentSettings.integer_envelope`):
        it follows agreed Newton rounds, whose targets it starts from.  The same in every zone."""
        s = self.settings
        return (self.st.phase == Phase.INTEGER and s.integer_envelope and s.polish == "newton" and s.integer_rounds == 1
                and self.st.newton is not None and self.st.newton.base is not None)

    def _curvature(self, limit: float) -> None:
        """This zone's value-function curvature in its shared voltages, for the neighbours' integer round."""
        self.st.my_curvature = self.zm.curvature(self.st.cons, limit)
        if logger.isEnabledFor(logging.DEBUG):
            diag = np.diag(self.st.my_curvature) if self.st.my_curvature is not None else np.zeros(0)
            logger.debug(f"[zone agents] zone {self.zone.id} step {self.step} curvature diag "
                         f"{np.array2string(diag, precision=1)}")

    def _their_curvature(self, msg: Message) -> np.ndarray | None:
        """The sender's curvature matrix, if its message has one of the right size."""
        flat = msg.body.curvature
        n = 2 * len(self.shared_of.get(msg.sender, ()))
        if not isinstance(flat, list) or len(flat) != n * n:
            return None
        return np.asarray(flat, dtype=float).reshape(n, n)

    # ------------------------------------------------------------------ Newton rounds
    def start_newton(self, states: dict[int, dict[int, tuple[float, float]]],
                      targets: dict[int, tuple[float, float]] | None = None) -> None:
        """Common targets to start from: ``targets``, or per shared bus the mean of its holders' last values."""
        if targets is None:
            by_bus: dict[int, list[tuple[float, float]]] = {}
            for st in states.values():
                for b, va in st.items():
                    by_bus.setdefault(b, []).append(va)
            targets = {b: (float(np.mean([v for v, _ in x])), float(np.mean([a for _, a in x])))
                       for b, x in by_bus.items()}
        # the multipliers stay fixed through the Newton rounds, so each zone's value is a function of z
        self.st.updated_spread = float("inf")
        self.st.newton = NewtonRounds.start(self.coord, targets, (dict(self.st.cons.lam_vm), dict(self.st.cons.lam_va)))

    def _newton_solve(self, limit: float) -> None:
        """Solve the zone pulled to the common targets and take the envelope's gradient and Hessian."""
        n = self.st.newton
        env, decision = self.zm.envelope(self.st.inp, n.targets, n.lam, self.st.frozen, limit, self.st.newton_rho)
        self.st.my_envelope = env
        if decision is not None:
            self.st.decision = decision

    def _fixed_candidates(self, got: dict[int, Message]) -> list[np.ndarray]:
        """The fixed step candidates of ``settings.candidates``, taken at the end of the relaxed phase
        (this round's messages ``got``), and in :attr:`candidate_configs` every zone's steps of each."""
        mine = [self.zm.controller.candidate_steps(c, self.st.inp.prev_steps) for c in self.settings.candidates]
        # the others' steps of each candidate: "held" their previous ones, "rounded" the relaxed steps
        # they sent this round (what their own candidate is); None if a zone's message is missing
        self.st.search.configs = [None] * len(mine)
        if set(got) | {self.zone.id} == set(self.zone_ids):
            pos = self.devices.bank_position
            banks = self.zm.banks
            for c, (name, steps) in enumerate(zip(self.settings.candidates, mine, strict=True)):
                config = {z: tuple(sorted((b, int(self.st.inp.prev_steps[pos[b]]) if name == "held" else int(n))
                                          for b, n in msg.body.steps.items()))
                          for z, msg in got.items() if z != self.zone.id}
                config[self.zone.id] = tuple(sorted((b.bus, int(n)) for b, n in zip(banks, steps, strict=True)))
                self.st.search.configs[c] = tuple(sorted(config.items()))
        return mine

    def _their_envelope(self, msg: Message) -> ZoneEnvelope | None:
        b: BoundaryBody = msg.body
        n = 2 * len(self.shared_of.get(msg.sender, ()))
        e, g, value = b.curvature, b.gradient, b.value
        if not (isinstance(e, list) and isinstance(g, list) and len(e) == n * n and len(g) == n
                and isinstance(value, int | float)):
            return None
        walls = None if b.walls is None else Walls.of_flat(b.walls, n)
        slopes = None
        if isinstance(b.bank_slope, dict) and isinstance(b.bank_curvature, dict):
            slopes = {bus: (float(g), float(b.bank_curvature[bus])) for bus, g in b.bank_slope.items()
                      if bus in b.bank_curvature}
        return ZoneEnvelope(np.asarray(e, dtype=float).reshape(n, n), np.asarray(g, dtype=float), float(value), walls,
                            slopes)

    def _newton_round(self, got: dict[int, Message], states: dict[int, dict[int, tuple[float, float]]]) -> bool:
        """Every zone's envelope of this round into :meth:`NewtonRounds.advance`; True once settled.

        A zone without envelope data this round counts as a stiff spring: a gone zone (its liveliness
        token down) on the buses it owns (at their last values; it does not keep the round from
        settling), a silent one or one whose solve failed on all its copies.
        """
        data: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        walls: dict[int, Walls] = {}
        total = 0.0
        complete = True
        for z in self.zone_ids:
            env = self.st.my_envelope if z == self.zone.id else (
                self._their_envelope(got[z]) if z in got else None)
            buses = self.shared_of.get(z, [])
            if not buses:
                continue
            if env is None:
                # a gone zone is a spring on the buses it owns (their last values), nothing on its
                # copies of the others' buses, and does not keep the round from settling; a silent or
                # failed one is a spring on all its copies
                gone = z in self.st.gone
                complete = complete and gone
                last = self.st.last_values.get(z, {})
                hold = np.array([not gone or b in self.owned[z] for b in buses] * 2, dtype=float)
                s_last = np.array([last[b][0] for b in buses] + [last[b][1] for b in buses])
                tg = self.st.newton.targets
                zt = np.array([tg[b][0] for b in buses] + [tg[b][1] for b in buses])
                data[z] = (self.st.newton_rho * np.diag(hold), self.st.newton_rho * hold * (zt - s_last))
                continue
            data[z] = (env.hessian, env.gradient)
            total += env.value
            if env.walls is not None:
                walls[z] = env.walls
        relaxed = self.st.frozen is None
        s = self.settings
        # a candidate's value decides between candidates: its test is relative as well where the
        # objective is small (the relaxed rounds' value only bounds the passes)
        tol = s.relaxed_decrease_tol if relaxed else s.candidate_decrease_tol(total)
        # no settling at a kink in the relaxed rounds: they have their own budget, and a point where
        # two cut-back steps still rise need not be an optimum of the relaxed problem (on case14 it
        # lay above the integer optimum), yet it seeds every pass and bounds them
        kink = 0.0 if relaxed else tol
        settled = self.st.newton.advance(self.shared_of, data, total, complete, tol, kink, s.newton_tol, walls)
        if self.zone.id == 0 and logger.isEnabledFor(logging.DEBUG):
            n = self.st.newton
            logger.debug(f"[zone agents] step {self.step} round {self.round} newton: value {total:.6f}, "
                         f"damping {n.damping:.1e}, radius {n.radius:.2g}, expected {n.expected:.6f}")
        return settled

    def end(self, got: dict[int, Message]) -> None:
        """Every zone's message of the round in (``got``, this zone's own included where it arrived): the
        consensus update, the phase's ending, and the next round (or :attr:`decided`).  The messages are
        taken in zone order, not in the order they arrived: sums over them (the neighbours' curvature)
        come out the same to the last bit in every run, over Zenoh as in process."""
        got = dict(sorted(got.items()))

        def values(msg: Message) -> dict[int, tuple[float, float]]:
            body: BoundaryBody = msg.body
            return {b: (body.vm[b], body.va[b]) for b in body.vm}

        for z, msg in got.items():
            self.st.last_values[z] = values(msg)
        self.st.last_values[self.zone.id] = self.st.mine
        # a silent zone counts with its last values of this step (the measured ones before its first
        # message), a gone one only on the buses it owns: its copies of the others' buses no longer count
        states = {z: v if z in got or z not in self.st.gone else {b: x for b, x in v.items() if b in self.owned[z]}
                  for z, v in self.st.last_values.items() if z in got or z in self.st.silent or z == self.zone.id}
        others = [v for z, v in sorted(states.items()) if z != self.zone.id]
        s = self.settings
        # every zone sees the same messages of a round, so every zone computes the same spread and
        # takes the same decisions (phase change, stop).  A gone zone's values are a spring in the
        # Newton rounds, not a copy to agree with: the live copies settle lambda / rho_N from them
        # (1.6e-4 pu at a marginal value of 160, where the stop asks 1e-4)
        pv, pa = self.st.spread_now = spread([v for z, v in states.items() if z not in self.st.gone])
        if self.st.phase != Phase.NEWTON:
            self.st.residual, self.st.dual_residual = update(self.st.cons, self.st.mine, others,
                                                             alpha=self.settings.alpha, c=self.coord)
        mismatch = max(pv, pa)
        self.st.last_mismatch = mismatch
        if self.st.phase != Phase.RELAX and self.st.decision is not None and mismatch < self.st.most_agreed[0]:
            self.st.most_agreed = (mismatch, self.st.decision)
        if self.zone.id == 0 and logger.isEnabledFor(logging.DEBUG):
            logger.debug(f"[zone agents] step {self.step} round {self.round} {self.st.phase}: spread V {pv:.2e} pu, "
                  f"theta {pa:.2e} rad, rho {self.st.cons.rho:.0e}, dual {self.st.dual_residual:.2e}")
        if self.round == 1:  # the same messages in every zone
            self.st.admm_step = any(msg.body.phase == Phase.RELAX for msg in got.values())
        if self.round == 1 and self.st.phase == Phase.NEWTON and self.st.admm_step:
            # a zone with a cold model (restarted, rebuilt) and no walls relaxes with ADMM: so does every zone
            self.st.phase, self.st.phase_round = Phase.RELAX, 0
        elif self._END[self.st.phase](self, got, states, mismatch):
            return
        if self.round >= s.max_rounds:
            self.st.last_mismatch = mismatch
            self._settle()
            self._publish_decision(rounds=self.round, mismatch=self.st.last_mismatch, stop=StopReason.ROUND_CAP)
            return
        self.round += 1

    def _end_relax(self, got: dict[int, Message], states: dict, mismatch: float) -> bool:
        """Relaxed (ADMM) rounds until the copies roughly agree; then the fixed candidates are taken and
        the curvature round (or the integer round) follows."""
        s = self.settings
        if mismatch <= s.relax_tol or self.st.phase_round >= s.relax_limit:
            self.st.search.fixed = self._fixed_candidates(got)
            self.st.phase = Phase.CURVATURE if s.integer_coupling == "curvature" else Phase.INTEGER
            self.st.phase_round = 0
            if self.st.phase == Phase.INTEGER:
                self.st.search.kind, self.st.search.integer_left = Candidate.PASS, self.st.search.integer_left - 1
        return False

    def _end_curvature(self, got: dict[int, Message], states: dict, mismatch: float) -> bool:
        """The neighbours' curvature in: the integer round's penalty matrix."""
        theirs = {z: self._their_curvature(msg) for z, msg in got.items() if z != self.zone.id}
        self.st.q_integer = combined_curvature(self.shared, self.shared_of, theirs, self.st.cons.rho, self.coord)
        self.st.phase, self.st.phase_round, self.st.search.kind = Phase.INTEGER, 0, Candidate.PASS
        self.st.search.integer_left -= 1
        return False

    def _end_integer(self, got: dict[int, Message], states: dict, mismatch: float) -> bool:
        """The steps decided: frozen for the Newton (or ADMM polish) rounds that agree the rest, unless
        every zone's steps were agreed already.  True if the decision was published."""
        s = self.settings
        if self.st.phase_round < s.integer_rounds:
            return False
        merged = self._merged_integer_round()
        start = dict(self.st.newton.base[0]) if merged else None
        self.st.phase = Phase.NEWTON if s.polish == "newton" else Phase.POLISH
        self.st.phase_round = 0
        self.st.frozen = self.st.last_steps
        search = self.st.search
        if self.st.phase == Phase.NEWTON and search.passes and search.agreed_before(self._configuration(got)):
            # every zone decided steps agreed already (this round's messages carry them): the passes
            # have settled, with no Newton round to find it out
            self._settled_passes()
            return self._next_candidate(got, states, mismatch)
        self.start_newton(states, start)
        if merged:  # this round was also the pass's first Newton round: on with its envelopes
            self.st.phase_round = 1
            return self._end_newton_round(got, states, mismatch)
        return False

    def _end_polish(self, got: dict[int, Message], states: dict, mismatch: float) -> bool:
        """ADMM polish: done once every zone's steps held for two rounds and the copies agree."""
        s = self.settings
        pv, pa = self.st.spread_now
        heard = [msg for z, msg in got.items() if z not in self.st.silent]
        everyone_done = len(heard) == len(self.zone_ids) - len(self.st.silent) and all(
            msg.body.stable >= 2 for msg in heard)
        if everyone_done and pv <= s.tol_vm_pu and pa <= s.tol_va_rad:
            self._publish_decision(rounds=self.round, mismatch=mismatch)
            return True
        return False

    def _end_newton_round(self, got: dict[int, Message], states: dict, mismatch: float) -> bool:
        """The end of a Newton round: move the targets, and once settled the next candidate.  True if
        the decision was published."""
        s = self.settings
        pv, pa = self.st.spread_now
        config = self._configuration(got) if self.st.frozen is not None and self.st.phase_round == 1 else None
        settled = self._newton_round(got, states)
        repeated = config is not None and config in self.st.search.evaluated
        # a candidate not agreed within its budget is dropped once another one has been agreed, or
        # while one is still queued (they are the same rounds in every zone): steps whose copies only
        # meet at multipliers that grow round after round must not hold the step to its round cap
        over = (self.st.frozen is not None and (self.st.search.passes or self.st.search.fixed) and not settled
                and self.st.phase_round >= s.candidate_rounds)
        # ... and as soon as the model expects it to end clearly above the cheapest agreed one, except
        # an integer pass of a step that started with ADMM: the next pass starts from its agreed
        # point (a cold step's pass 2, rightly expected at 2.448 against 2.185, led to pass 3 at 2.144)
        # (a revert, one bank away from an agreed candidate, by the model's minimum wherever it lies:
        # from that candidate's point the first trust radii cannot reach it)
        kind = self.st.search.kind
        neighbour = kind in (Candidate.REVERT, Candidate.SWAP, Candidate.MOVE)
        expected = self.st.newton.optimistic if neighbour else self.st.newton.expected
        hopeless = (self.st.frozen is not None and self.st.search.passes and not settled
                    and (kind != Candidate.PASS or not self.st.admm_step)
                    and expected > (cheapest := self.st.search.cheapest()) + s.candidate_margin * abs(cheapest))
        # the relaxed Newton rounds have a budget: a relaxed problem the zones do not agree within it
        # (a value with kinks the trust region keeps stepping back from) goes on to the integer
        # round from its last accepted targets, with no bound for the passes
        relaxed_over = (self.st.frozen is None and not settled
                        and self.st.phase_round >= min(s.relax_newton_rounds, s.relax_limit))
        if repeated or over or hopeless:
            # these steps (every zone's) were agreed already: a repeated integer pass means the
            # passes have settled, a repeated fixed candidate adds nothing
            if self.st.search.kind == Candidate.PASS:
                if repeated:
                    self._settled_passes()
                else:
                    self.st.search.integer_left = 0
            if self._next_candidate(got, states, mismatch):
                return True
        elif settled and not (pv <= s.tol_vm_pu and pa <= s.tol_va_rad):
            # the targets are optimal, the copies still apart: a multiplier update (method of
            # multipliers) moves each zone's linear term to the gradient it reported, then Newton
            # goes on with the new value functions
            self._update_multipliers(max(pv / s.tol_vm_pu, pa / s.tol_va_rad))
        elif settled or relaxed_over:
            if self.st.frozen is None:  # the relaxed phase ends; the passes start from its accepted targets
                self.st.search.fixed = self._fixed_candidates(got)
                if settled:  # agreed: its summed value bounds the steps', the model's expected minimum where it has one
                    value = self.st.newton.base[2]
                    expected = self.st.newton.expected
                    self.st.search.relaxed_value = min(value, expected) if np.isfinite(expected) else value
            else:
                self.st.search.agreed(self.st.newton.base[2], self.st.decision, mismatch, self._configuration(got),
                                      self._slopes(got))
                if self.zone.id == 0 and logger.isEnabledFor(logging.DEBUG):
                    logger.debug(f"[zone agents] step {self.step} round {self.round}: {self.st.search.kind} agreed at "
                                 f"{self.st.newton.base[2]:.6f}")
                self.st.search.unchanged = 0
            if self._next_candidate(got, states, mismatch):
                return True
        return False

    def _update_multipliers(self, spread_now: float) -> None:
        """Method of multipliers at the settled targets; the Newton penalty grows tenfold (to
        ``newton_rho_max``) where the spread shrank by less than ``multiplier_stall`` since the last
        update.  Every zone sees the same spread, so all raise it in the same round."""
        z = self.st.newton.base[0]
        lam_vm, lam_va = self.st.newton.lam
        rho = self.st.newton_rho
        for b, (v, a) in self.st.mine.items():
            lam_vm[b] += rho * (v - z[b][0])
            lam_va[b] += rho * (a - z[b][1])
        if spread_now > self.coord.multiplier_stall * self.st.updated_spread:
            self.st.newton_rho = min(10.0 * rho, self.coord.newton_rho_max)
        if self.zone.id == 0 and logger.isEnabledFor(logging.DEBUG):
            logger.debug(f"[zone agents] step {self.step} round {self.round}: multiplier update at spread "
                         f"{spread_now:.3g} tolerances (last {self.st.updated_spread:.3g}), "
                         f"rho_N {self.st.newton_rho:.0e}")
        self.st.updated_spread = spread_now
        self.st.newton.restart()

    def _configuration(self, got: dict[int, Message]) -> tuple | None:
        """Every zone's bank steps of this round (None if a zone's message is missing)."""
        if set(got) | {self.zone.id} != set(self.zone_ids):
            return None
        steps = {z: tuple(sorted(msg.body.steps.items())) for z, msg in got.items()}
        steps[self.zone.id] = tuple(sorted((b.bus, int(n)) for b, n in zip(self.zm.banks,
                                                                             self.st.frozen, strict=True)))
        return tuple(sorted(steps.items()))

    def _next_candidate(self, got: dict[int, Message], states: dict, mismatch: float) -> bool:
        """After an agreed point: the next integer pass, else the next fixed candidate, else publish the
        cheapest agreed candidate (every zone saw the same sums, so all keep the same).  True if published.

        A pass agreed within ``options.absolute_gap`` of the agreed relaxed value ends the search, as
        the centralized controller's shortcut: no other steps can be cheaper by more than the gap."""
        search = self.st.search
        if search.within_gap(self.options):
            search.end()
        if search.integer_left > 0:
            search.integer_left -= 1
            theirs = {z: self._their_envelope(msg) for z, msg in got.items() if z != self.zone.id}
            self.st.q_integer = combined_curvature(
                self.shared, self.shared_of,
                {z: None if e is None else unsmoothed(e.hessian, self.st.newton_rho) for z, e in theirs.items()},
                self.st.cons.rho)
            # the integer round expands the neighbours around the agreed point: the targets there,
            # and the multipliers that agree them (the neighbours' marginal values)
            z = self.st.newton.base[0]
            self.st.cons.z_vm.update({b: z[b][0] for b in self.shared})
            self.st.cons.z_va.update({b: z[b][1] for b in self.shared})
            self.st.cons.lam_vm.update(self.st.newton.lam[0])
            self.st.cons.lam_va.update(self.st.newton.lam[1])
            self.st.phase, self.st.phase_round, self.st.search.kind = Phase.INTEGER, 0, Candidate.PASS
            return False
        steps = search.next_fixed()
        if steps is None and self._queue_neighbours():
            steps = search.next_fixed()
        if steps is not None:  # those agreed already (every zone's steps) take no round
            self.st.frozen = steps
            self.st.phase, self.st.phase_round = Phase.NEWTON, 0
            self.start_newton(states)
            return False
        best = search.best()
        if best is not None:
            self.st.decision, mismatch = best
        self._publish_decision(rounds=self.round, mismatch=mismatch)
        return True

    def _slopes(self, got: dict[int, Message]) -> dict[int, tuple[float, float]] | None:
        """Every zone's bank slopes of this round's envelopes (None if a zone's are missing)."""
        out: dict[int, tuple[float, float]] = {}
        for z in self.zone_ids:
            env = self.st.my_envelope if z == self.zone.id else (
                self._their_envelope(got[z]) if z in got else None)
            if env is None or env.bank_slopes is None:
                return None
            out.update(env.bank_slopes)
        return out

    def _queue_neighbours(self) -> bool:
        """Queue the revert candidates of the cheapest agreed configuration, else its swap candidates,
        else its single moves (every zone computes the same ones from the same configurations and
        slopes); True if any was queued.  Moves that a zone's own descent took or left against its
        model of the neighbours are so checked against their agreed values, and pairs of moves
        across a boundary are tried."""
        search = self.st.search
        pos = self.devices.bank_position
        prev = {b: int(self.st.inp.prev_steps[p]) for b, p in pos.items()}
        configs, search.queued = search.reverts(prev), Candidate.REVERT
        if not configs:
            lo = {b.bus: b.min_steps for b in self.devices.banks}
            hi = {b.bus: b.max_steps for b in self.devices.banks}
            below = self.settings.candidate_decrease_tol(search.cheapest())
            configs, search.queued = search.swaps(lo, hi, below), Candidate.SWAP
            if not configs:
                configs, search.queued = search.moves(lo, hi, below), Candidate.MOVE
        if not configs:
            return False
        if self.zone.id == 0 and logger.isEnabledFor(logging.DEBUG):
            logger.debug(f"[zone agents] step {self.step} round {self.round}: {len(configs)} {search.queued} "
                         f"candidates queued (cheapest agreed {search.cheapest():.6f})")
        banks = [b.bus for b in self.zm.banks]
        for config in configs:
            mine = dict(dict(config)[self.zone.id])
            search.fixed.append(np.array([mine[b] for b in banks], dtype=int))
            search.configs.append(config)
        return True

    def _settle(self) -> None:
        """Out of rounds or time: the cheapest candidate agreed so far, else the decision of the round
        with the smallest spread (every zone saw the same sums and spreads, so the zones' decisions
        come from the same candidate or round)."""
        best = self.st.search.best()
        if best is not None:
            self.st.decision, self.st.last_mismatch = best
        elif self.st.most_agreed[1] is not None:
            self.st.decision = self.st.most_agreed[1]

    def _publish_decision(self, rounds: int, mismatch: float, stop: StopReason = StopReason.CONVERGED) -> None:
        """The step is decided: :attr:`decided` holds the round count, spread and stop reason."""
        self.decided = Decided(rounds, mismatch, stop)

    def late(self) -> None:
        """The step's deadline came first: the best found so far."""
        self._settle()
        self._publish_decision(rounds=self.round, mismatch=self.st.last_mismatch, stop=StopReason.DEADLINE)

    def decision_body(self, seconds: float, digest: str) -> DecisionBody:
        """This zone's decision message: the best found so far, or (nothing safe) the previous steps held."""
        rounds, mismatch, stop = self.decided
        d = self.st.decision
        late = stop == StopReason.DEADLINE
        own = set(self.zone.buses)  # with overlap the model also holds the neighbours' devices
        banks = [b.bus for b in self.zm.banks if b.bus in own]
        svcs = [sv.bus for sv in self.zm.svcs if sv.bus in own]
        full_pos, svc_pos = self.devices.bank_position, self.devices.svc_position
        if d is None:
            steps = {b: int(self.st.inp.prev_steps[full_pos[b]]) for b in banks}
            svc = {b: float(self.st.inp.prev_svc_mvar[svc_pos[b]]) for b in svcs}
            setp, pfree, vm, status, obj = {}, {}, {}, "error", float("nan")
            stop = StopReason.FALLBACK
        else:
            steps = {b: int(d.bank_steps[full_pos[b]]) for b in banks}
            lim = {sv.bus: (sv.min_mvar, sv.max_mvar) for sv in self.devices.svcs}
            # the solver may end a hair outside a bound (Ipopt relaxes them by 1e-8): publish within them
            svc = {b: float(np.clip(d.svc_mvar[svc_pos[b]], *lim[b])) for b in svcs}
            setp = {b: float(d.svc_setpoint_pu[svc_pos[b]]) for b in svcs} if d.svc_setpoint_pu is not None else {}
            pfree = {b: float(v) for b, v in (d.p_free_mw or {}).items() if b in own}
            vm = {b: float(v) for b, v in (d.predicted_vm or {}).items() if b in self.zone.buses}
            status, obj = str(d.status), float(d.objective if d.objective is not None else float("nan"))
            if late and status == "optimal":
                status = "interrupted"
        body = DecisionBody(
            bank_steps=steps, svc_mvar=svc, svc_setpoint_pu=setp, p_free_mw=pfree, vm=vm, status=status,
            objective=obj, rounds=rounds, mismatch=mismatch if np.isfinite(mismatch) else 1e9,
            seconds=seconds, degraded=int(late or bool(self.st.silent)),
            silent={z: 1 for z in sorted(self.st.silent)}, settings=digest, stop=str(stop), phase=str(self.st.phase),
            passes_agreed=self.st.search.passes_agreed if self.settings.method == "exchange" else None)
        return body


ZoneRounds._END = {Phase.RELAX: ZoneRounds._end_relax, Phase.CURVATURE: ZoneRounds._end_curvature,
                   Phase.INTEGER: ZoneRounds._end_integer, Phase.NEWTON: ZoneRounds._end_newton_round,
                   Phase.POLISH: ZoneRounds._end_polish}
"""how a round of each phase ends: True where the step was decided"""


__all__ = ["ZoneRounds", "Phase", "Decided"]
