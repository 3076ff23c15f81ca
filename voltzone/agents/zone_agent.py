"""A zone agent: the zonal MINLP (the same formulation as the centralized controller) plus coordination.

Lifecycle hooks are kept apart from the maths: :meth:`ZoneAgent.start` (subscribe, declare the
liveliness token), :meth:`ZoneAgent.poll` (take in messages and advance: solve a round, publish,
wait for the other zones' round), :meth:`ZoneAgent.converged`, :meth:`ZoneAgent.stop`.  The
transport and the clock (every time the agent reads) are injected and the heartbeat thread is
optional, so tests drive several agents in one process deterministically (:func:`drive`), and
``voltzone agent`` runs one per process over Zenoh.

Methods: ``independent`` (the study's scheme: boundary voltages held at the values measured at
the start of the step, one solve) and ``exchange`` (:mod:`voltzone.agents.coordination`,
docs/decentralized.md): ADMM rounds on the shared boundary voltages with the bank steps
continuous until the copies roughly agree; one round in which every zone sends the curvature
of its value function in its shared voltages; the zonal MINLP against that curvature (on a warm
step searched by descent over one-step bank moves, :func:`~voltzone.control.controllers.local_search`); Newton
rounds on common targets (every zone sends its value's gradient and Hessian in them) with the
steps frozen until the copies agree; further integer passes and fixed candidates (previous
steps held, relaxed steps rounded), each agreed the same way; the candidate with the lowest
summed objective is the decision.
All zones wait for every zone's message of a round, so they all see the same residuals, change
phase and stop at the same round.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import threading
import time
from collections.abc import Callable

import numpy as np

from voltzone.agents.coordination import (
    ConsensusState,
    NewtonModel,
    add_consensus_terms,
    combined_curvature,
    coordination_variables,
    free_boundary,
    load_consensus,
    load_curvature,
    shared_variables,
    spread,
    target_variables,
    update,
)
from voltzone.bus.codec import Message, encode
from voltzone.bus.guard import MessageGuard, sequence_start
from voltzone.bus.transport import Transport, key
from voltzone.control import formulation as F
from voltzone.control.backends import envelope, prepare_solvers, solve, unsmoothed, value_curvature
from voltzone.control.controllers import OptimalController, StepInput, local_search
from voltzone.control.devices import DeviceSet
from voltzone.control.status import Status, StopReason
from voltzone.errors import InputError
from voltzone.grid.network import Network
from voltzone.settings import Settings
from voltzone.zones.model import Zoning

logger = logging.getLogger(__name__)

def region(zone, net: Network, overlap: int) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """The buses a zone models with their power balance (its own plus ``overlap`` rings of neighbours)
    and the ring beyond them, whose voltages it models without their balance (bus ids)."""
    adj: dict[int, set[int]] = {}
    for br in net.in_service_branches:
        adj.setdefault(br.from_bus, set()).add(br.to_bus)
        adj.setdefault(br.to_bus, set()).add(br.from_bus)
    inside = set(zone.buses)
    for _ in range(overlap):
        inside |= {n for b in inside for n in adj.get(b, ())}
    ring = {n for b in inside for n in adj.get(b, ())} - inside
    return tuple(sorted(inside)), tuple(sorted(ring))


def shared_buses(zoning: Zoning, net: Network, overlap: int = 0) -> dict[int, list[int]]:
    """Per zone, the buses it models that another zone models too (its copies to agree on).

    Without overlap: its boundary buses and its ends of tie lines.
    """
    scopes = {z.id: set().union(*region(z, net, overlap)) for z in zoning.zones}
    return {z: sorted(sc & set().union(*(o for w, o in scopes.items() if w != z))) for z, sc in scopes.items()}


class ZoneAgent:
    def __init__(self, net: Network, devices: DeviceSet, settings: Settings, zoning: Zoning, zone_id: int,
                 transport: Transport, run: str, clock: Callable[[], float] = time.monotonic,
                 cut: Callable[[], bool] | None = None) -> None:
        self._configure(settings)
        self._settings_text = ""
        self.zoning = zoning
        self.zone = zoning.zones[zone_id]
        self.zone_ids = [z.id for z in zoning.zones]
        self.base_net, self.devices = net, devices
        self.transport, self.run, self.clock = transport, run, clock
        self.cut = cut or (lambda: False)
        """a network cut (fault injection): while it returns True nothing is sent and everything received is lost"""
        self.outages: tuple[int, ...] = ()
        self._build(net)
        self.seq = sequence_start()
        self.guard = MessageGuard(run, set(self.zone_ids))
        self.state = "idle"
        self.step = -1
        self.round = 0
        self.inbox: dict[tuple[int, int], dict[int, Message]] = {}
        self.decisions_sent = 0
        self.stopped = False
        self.heard: dict[int, float] = {}
        self._lock = threading.RLock()
        self._resend: dict | None = None
        self._boundary: tuple[tuple[int, int], dict] | None = None
        self._resend_left = 0
        self._sent_at = 0.0
        self._beating = threading.Event()

    def _configure(self, settings: Settings) -> None:
        """Hold ``settings`` (the model is built, or rebuilt, by :meth:`_build`)."""
        self.config = settings
        self.digest = settings.digest()
        self.settings, self.coord = settings.agent, settings.agent.coordination
        self.weights, self.options = settings.weights, settings.solver

    def _build(self, net: Network) -> None:
        """The zone model on ``net`` (rebuilt when a line trips)."""
        self.net = net
        self.inside, self.ring = region(self.zone, net, self.settings.overlap)
        scope = F.Scope(owned=self.inside, boundary=self.ring)
        self.controller = OptimalController(net, self.devices, self.weights, self.options, scope,
                                            name=f"zone{self.zone.id}", stability_limit=self.config.stability_limit,
                                            switch_envelope=self.settings.switch_envelope, prepare=False)
        self.model = self.controller.model
        self.warm = False
        self.cold = True
        self.shared_of = shared_buses(self.zoning, net, self.settings.overlap)
        self.owned = {z.id: set(z.buses) for z in self.zoning.zones}
        self.shared = self.shared_of[self.zone.id]
        if self.settings.method == "exchange":
            idx = net.bus_index
            add_consensus_terms(self.model, [idx[b] for b in self.shared],
                                curvature=self.settings.integer_coupling == "curvature", rho0=self.coord.rho0)
            free_boundary(self.model)
        exchange = self.settings.method == "exchange"
        prepare_solvers(self.model, self.options, warm=exchange, sensitivity=exchange)

    @property
    def rejected(self) -> int:
        return self.guard.total

    # ------------------------------------------------------------------ lifecycle
    def start(self, heartbeat: bool = True) -> None:
        """Subscribe, declare the liveliness token and (``heartbeat``) start the heartbeat thread; without
        it nothing runs beside :meth:`poll` (a test drives the agent alone, its clock its own)."""
        self.sub_step = self.transport.subscribe(key(self.run, "step"))
        self.sub_bnd = self.transport.subscribe(key(self.run, "zone", "*", "boundary"))
        self.sub_hb = self.transport.subscribe(key(self.run, "zone", "*", "heartbeat"))
        self.transport.declare_alive(f"zone{self.zone.id}", self.run)
        self.alive = self.transport.watch_alive(self.run)
        self._beater = None
        if heartbeat:
            self._beater = threading.Thread(target=self._beat, name=f"zone{self.zone.id}-heartbeat", daemon=True)
            self._beater.start()

    def stop(self) -> None:
        self._beating.set()
        if self._beater is not None:
            self._beater.join(5.0)
        self.sub_step.close()
        self.sub_bnd.close()
        self.sub_hb.close()
        self.alive.close()

    def converged(self) -> bool:
        return self.state == "idle"

    # ------------------------------------------------------------------ messages
    def _send(self, kind: str, k: str, payload: dict, step_round: tuple[int, int] | None = None) -> None:
        with self._lock:  # the heartbeat thread sends too
            self.seq += 1
            step, rnd = step_round or (self.step, self.round)
            msg = Message(kind, self.run, step, rnd, self.zone.id, self.seq, payload)
            if self.cut():
                return
            self.transport.publish(k, encode(msg))

    def _drain(self, sub) -> list[Message]:
        out = []
        cut = self.cut()
        while not sub.queue.empty():
            _, data = sub.queue.get_nowait()
            if cut:
                continue
            msg = self.guard.admit(data, self.step if self.step >= 0 else None)
            if msg is not None:
                out.append(msg)
        return out

    def _beat(self) -> None:
        """Heartbeat thread: step and round counter in the header, every ``heartbeat_s``.

        It runs beside the solver, so a long solve does not look like a dead agent; a stopped or
        frozen process stops it (while its liveliness token can stay up until the lease ends).
        Until the next step it also repeats the last decision a few times, so one lost decision
        message does not cost the zone its step, and while the zone waits for a round it repeats
        its boundary message every ``resend_s``, so a lost one costs a round 50 ms, not a heartbeat.
        """
        tick = min(self.settings.heartbeat_s, self.settings.resend_s)
        next_beat = 0.0
        while not self._beating.wait(tick):
            now = self.clock()
            if now >= next_beat:
                self._send("heartbeat", key(self.run, "zone", self.zone.id, "heartbeat"), {})
                next_beat = now + self.settings.heartbeat_s
                with self._lock:
                    again = self._resend if self._resend_left > 0 and self.state == "idle" else None
                    self._resend_left -= again is not None
                if again is not None:
                    self._send("decision", key(self.run, "zone", self.zone.id, "decision"), again)
            with self._lock:
                boundary = self._boundary if self.state == "wait" and now - self._sent_at >= tick else None
            if boundary is not None:  # still waiting for a round: a lost message is covered by this copy
                self._send("boundary", key(self.run, "zone", self.zone.id, "boundary"), boundary[1], boundary[0])

    def _valid_boundary(self, msg: Message) -> bool:
        """The sender's shared buses exactly, in V and theta, with values a voltage can have."""
        p = msg.payload
        want = set(self.shared_of.get(msg.sender, ()))
        if set(p["vm"]) != want or set(p["va"]) != want:
            return False
        return all(0.3 <= v <= 2.0 for v in p["vm"].values()) and all(abs(a) <= 4.0 for a in p["va"].values())

    def _fresh(self) -> set[int]:
        """Zones heard from (any message or heartbeat) within the heartbeat timeout."""
        now = self.clock()
        return {z for z, t in self.heard.items() if now - t <= self.settings.heartbeat_timeout_s}

    def poll(self) -> bool:
        """Take in messages and advance as far as possible; True if anything happened."""
        acted = False
        now = self.clock()
        for msg in self._drain(self.sub_hb):
            self.heard[msg.sender] = now
        for msg in self._drain(self.sub_step):
            if msg.kind == "step" and msg.step > self.step:
                self._begin(msg)
                acted = True
            elif msg.kind == "stop":
                self.stopped = True
        for msg in self._drain(self.sub_bnd):
            if msg.kind != "boundary" or msg.step != self.step:
                continue
            if not self._valid_boundary(msg):
                self.guard.rejected["content"] += 1
                continue
            self.heard[msg.sender] = now
            if msg.round < self.round:
                self.guard.stale += 1
                continue
            self.inbox.setdefault((msg.step, msg.round), {})[msg.sender] = msg
        if self.state in ("solve", "wait") and self.clock() > self.deadline:
            self._settle()
            self._publish_decision(rounds=self.round, mismatch=self.last_mismatch, stop=StopReason.DEADLINE)
            return True
        if self.state == "solve":
            self._solve_round()
            acted = True
        if self.state == "wait":
            got = self.inbox.get((self.step, self.round), {})
            expected = self._expected()
            if expected <= set(got) or self.clock() > self.wait_deadline:
                # a zone without a message of this round is silent for the rest of the step if it timed
                # out, and gone if its liveliness token is too (a slow zone still counts whole with its
                # last values; a gone one only on the buses it owns)
                self.gone |= set(self.zone_ids) - self._alive() - set(got) - {self.zone.id}
                self.silent |= (expected - set(got)) | self.gone
                self._end_round(got)
                acted = True
        return acted

    def _alive(self) -> set[int]:
        """The zones whose liveliness token is up."""
        return {int(n[4:]) for n in self.alive.names() if n.startswith("zone") and n[4:].isdigit()}

    def _expected(self) -> set[int]:
        """The zones whose message of this round is awaited: alive, heard from lately, and not silent
        earlier in this step."""
        alive = self._alive()
        return ({z for z in self.zone_ids if z in alive and z in self._fresh()} | {self.zone.id}) - self.silent

    # ------------------------------------------------------------------ the step
    def _adopt(self, text: str) -> bool:
        """Take the step's settings (JSON text); a model built with others is rebuilt.  False (and the
        message counted as rejected) where they are not valid settings."""
        if text == self._settings_text:
            return True
        try:
            settings = Settings.from_json(json.loads(text), "step message")
        except (ValueError, InputError):
            self.guard.rejected["settings"] += 1
            return False
        self._settings_text = text
        if settings.digest() != self.digest:
            self._configure(settings)
            self._build(self.net)
        return True

    def _begin(self, msg: Message) -> None:
        p = msg.payload
        if not self._adopt(p["settings"]):
            return
        with self._lock:
            self._resend_left = 0
        now = self.clock()
        for z in self.zone_ids:  # every zone gets a fresh allowance at a new step
            self.heard[z] = max(self.heard.get(z, now), now)
        self.step = msg.step
        self.round = 0
        self.t0 = self.clock()
        self.deadline = self.t0 + self.settings.deadline_share * float(p["deadline_s"])
        self.time_limit = float(p["solver_time_limit_s"].get(self.zone.id, self.options.time_limit_s))
        out = tuple(sorted(int(b) for b in p["out_branches"]))
        if out != self.outages:
            net = self.base_net
            for b in out:
                net = net.without_branch(b)
            self.outages = out
            self._build(net)
        self.inp = StepInput(step=msg.step, p_mw=np.asarray(p["p_mw"]), q_mvar=np.asarray(p["q_mvar"]),
                             prev_steps=np.asarray(p["prev_steps"], dtype=int),
                             prev_svc_mvar=np.asarray(p["prev_svc_mvar"], dtype=float))
        self.silent: set[int] = set()
        self.gone: set[int] = set()  # silent zones whose liveliness token is down (a subset)
        vm, va = p["boundary_vm"], p["boundary_va"]
        # until a zone is heard from, its values are the measured state: a zone silent from the start
        # of the step holds its side at the measured voltages (as in ``independent``)
        self.last_values: dict[int, dict[int, tuple[float, float]]] = {
            z: {b: (vm[b], va[b]) for b in buses} for z, buses in self.shared_of.items()}
        self.last_mismatch = float("nan")
        if self.settings.method == "independent":
            F.set_boundary(self.model, {b: vm[b] for b in self.ring}, {b: va[b] for b in self.ring})
        else:
            self.cons = ConsensusState(self.shared, {b: vm[b] for b in self.shared}, {b: va[b] for b in self.shared},
                                       dict.fromkeys(self.shared, 0.0), dict.fromkeys(self.shared, 0.0),
                                       rho=self.coord.rho0)
            idx = self.net.bus_index
            self.cold = not self.warm
            # start from the measured state: the shared buses always, every bus of the zone when this
            # model has not solved a step yet (a restarted agent, a rebuilt model)
            for b in self.shared if self.warm else (*self.inside, *self.ring):
                self.model.vm[idx[b]].set_value(vm[b], skip_validation=True)
                self.model.va[idx[b]].set_value(va[b], skip_validation=True)
            self.warm = True
        F.set_step_data(self.model, self.inp.p_mw, self.inp.q_mvar, self.controller._local(self.inp.prev_steps),
                        self.controller.weights, first_step=self.inp.step == 0)
        self.phase = "relax" if self.settings.method == "exchange" else "integer"
        self.phase_round = 0
        self.residual = float("inf")
        self.dual_residual = float("inf")
        self.stable = 0
        self.last_steps: np.ndarray | None = None
        self.frozen: np.ndarray | None = None
        self.decision = None
        self.my_curvature: np.ndarray | None = None
        self.my_envelope: tuple[np.ndarray, np.ndarray, float] | None = None
        # (targets, model, value) of the last accepted point of the Newton rounds
        self.newton_base: tuple[dict, NewtonModel, float] | None = None
        self.passes: list[tuple[float, object, float]] = []  # (summed objective, decision, spread) per agreed candidate
        self.fixed_candidates: list[np.ndarray] = []
        self.relaxed_value = float("-inf")  # summed value of the agreed relaxed problem (Newton rounds only)
        self.candidate_configs: list[tuple | None] = []  # every zone's steps of each fixed candidate
        self.evaluated: list[tuple] = []  # every zone's steps of each agreed candidate
        self.integer_left = self.settings.integer_passes  # integer passes still to run
        self.kind = "pass"  # what the current Newton rounds agree: an integer "pass" or a "fixed" candidate
        self.q_integer: np.ndarray | None = None
        self.admm_step = False  # the step's relaxed phase is ADMM (a zone's model was cold), from round 1
        self.most_agreed: tuple[float, object] = (float("inf"), None)  # (spread, decision) of the most agreed round
        if self.settings.method == "exchange" and self.settings.relax == "newton" and not self.cold:
            self.phase = "newton"  # with no steps frozen: the relaxed problem
            self._start_newton(self.last_values)
        self.state = "solve"
        self.round = 1

    def _limit(self) -> float:
        """Solver time limit of a round: this step's limit, or near the step's deadline the largest
        halving of it that ends before the deadline (s).  Halvings keep the distinct limits, and so the
        solvers built for them (one per limit, each costly to build), few."""
        left, limit = self.deadline - self.clock(), self.time_limit
        while limit > left and limit > 0.01:
            limit /= 2.0
        return max(0.01, limit)

    def _solve_round(self) -> None:
        """One round: relaxed (steps continuous), curvature, integer (the zonal MINLP), or Newton / ADMM
        polish (steps frozen)."""
        m = self.model
        self.phase_round += 1
        if self.settings.method == "exchange" and self.phase != "newton":  # Newton rounds load their own
            load_consensus(m, self.cons)
            if self.phase == "integer" and self.settings.integer_coupling == "curvature":
                load_curvature(m, self.q_integer)
            elif self.phase == "integer" and self.settings.integer_rho is not None:
                F.hold(m.rho, self.settings.integer_rho)
        limit = self._limit()
        if self.phase == "curvature":
            self._curvature(limit)
        elif self.phase == "newton":
            self._newton_solve(limit)
        elif self.phase == "relax":
            solve(m, self.options, limit, "ipopt", warm=True)  # on failure the last point stays
        elif self.phase == "integer":
            opts = self.options
            if limit < opts.time_limit_s or limit < opts.first_step_time_limit_s:
                opts = dataclasses.replace(opts, time_limit_s=limit, first_step_time_limit_s=limit)
            self.decision = None
            passes = self.settings.cold_passes if self.admm_step else self.settings.warm_passes
            if passes == "local" and self.options.solver == "bonmin":
                # descend from the relaxed steps rounded (pass 1) or the last pass's steps
                start = self.controller._rounded() if self.frozen is None else self.frozen
                # a warm step tests the gap on the summed values instead (:meth:`_next_candidate`), a
                # cold step's descents on the zone's own relaxation (one NLP of each pass)
                found = local_search(m, self.options, limit, start, gap_test=self.admm_step)
                if found is not None:  # the model is at the descent's end
                    self.decision = self.controller.decision_from_model(self.inp, found[1])
            if self.decision is None:  # the MINLP (also when the descent found no feasible start)
                self.controller.options = opts
                try:
                    self.decision = self.controller.decide(self.inp)
                finally:
                    self.controller.options = self.options
            if self.decision.status in (Status.ERROR, Status.INFEASIBLE):
                self.decision = None  # nothing safe: the previous steps are held
            self.my_envelope = None
            if self._merged_integer_round() and self.decision is not None:
                # the pass's first Newton round: the agreed targets, the steps just decided
                decided = np.array([int(round(m.n[k].value)) for k in m.K], dtype=int)
                frozen, self.frozen = self.frozen, decided
                self.targets = dict(self.newton_base[0])
                self._newton_solve(limit)
                self.frozen = frozen
        else:
            r = solve(m, self.options, limit, fixed_steps=self.frozen)
            if r.has_solution:
                self.decision = self.controller.decision_from_model(self.inp, r)
        steps = np.array([int(round(m.n[k].value)) for k in m.K], dtype=int)
        frozen_phase = self.phase in ("relax", "curvature")
        same = not frozen_phase and self.last_steps is not None and np.array_equal(steps, self.last_steps)
        self.stable = self.stable + 1 if same else 0
        self.last_steps = None if frozen_phase else steps
        if self.settings.method == "independent":
            self._publish_decision(rounds=1, mismatch=0.0)
            return
        idx = self.net.bus_index
        self.mine = {b: (float(m.vm[idx[b]].value), float(m.va[idx[b]].value)) for b in self.shared}
        payload = {
            "vm": {b: v for b, (v, _) in self.mine.items()},
            "va": {b: a for b, (_, a) in self.mine.items()},
            "steps": {b.bus: int(n) for b, n in zip(m._devices.banks, steps, strict=True)},
            "phase": self.phase,
            "residual": self.residual if np.isfinite(self.residual) else 1e9,
            "stable": self.stable,
        }
        if self.phase == "curvature" and self.my_curvature is not None:
            payload["curvature"] = [float(x) for x in self.my_curvature.ravel()]
        if (self.phase == "newton" or self._merged_integer_round()) and self.my_envelope is not None:
            e, g, value = self.my_envelope
            payload.update(curvature=[float(x) for x in e.ravel()], gradient=[float(x) for x in g],
                           value=float(value))
        self._send("boundary", key(self.run, "zone", self.zone.id, "boundary"), payload)
        self.wait_deadline = min(self.clock() + self.settings.round_timeout_s, self.deadline)
        with self._lock:
            self._boundary = ((self.step, self.round), payload)
            self._sent_at = self.clock()
            self.state = "wait"

    def _merged_integer_round(self) -> bool:
        """This integer round is also the first Newton round of its pass (:attr:`AgentSettings.integer_envelope`):
        it follows agreed Newton rounds, whose targets it starts from.  The same in every zone."""
        s = self.settings
        return (self.phase == "integer" and s.integer_envelope and s.polish == "newton" and s.integer_rounds == 1
                and self.newton_base is not None)

    def _curvature(self, limit: float) -> None:
        """This zone's value function in its shared V and theta near the agreed point (its own
        objective, bank steps held at the relaxed values): its Hessian, for the neighbours' integer round."""
        m = self.model
        load_consensus(m, dataclasses.replace(self.cons, rho=self.coord.curvature_rho))
        held = [(v, float(v.value)) for v in coordination_variables(m)] + [(m.n[k], float(m.n[k].value)) for k in m.K]
        self.my_curvature = value_curvature(m, self.options, limit, held, target_variables(m), shared_variables(m),
                                            self.coord.curvature_rho)
        if logger.isEnabledFor(logging.DEBUG):
            diag = np.diag(self.my_curvature) if self.my_curvature is not None else np.zeros(0)
            logger.debug(f"[zone agents] zone {self.zone.id} step {self.step} curvature diag "
                  f"{np.array2string(diag, precision=1)}")

    def _their_curvature(self, msg: Message) -> np.ndarray | None:
        """The sender's curvature matrix, if its message has one of the right size."""
        flat = msg.payload.get("curvature")
        n = 2 * len(self.shared_of.get(msg.sender, ()))
        if not isinstance(flat, list) or len(flat) != n * n:
            return None
        return np.asarray(flat, dtype=float).reshape(n, n)

    # ------------------------------------------------------------------ Newton rounds
    def _start_newton(self, states: dict[int, dict[int, tuple[float, float]]],
                      targets: dict[int, tuple[float, float]] | None = None) -> None:
        """Common targets to start from: ``targets``, or per shared bus the mean of its holders' last values."""
        if targets is None:
            by_bus: dict[int, list[tuple[float, float]]] = {}
            for st in states.values():
                for b, va in st.items():
                    by_bus.setdefault(b, []).append(va)
            targets = {b: (float(np.mean([v for v, _ in x])), float(np.mean([a for _, a in x])))
                       for b, x in by_bus.items()}
        self.targets = dict(targets)
        self.newton_base = None
        # the multipliers stay fixed through the Newton rounds, so each zone's value is a function of z
        self.newton_lam = (dict(self.cons.lam_vm), dict(self.cons.lam_va))
        self.damping = self.coord.newton_damping[0]
        self.radius, self.clipped = self.coord.newton_max_step, False  # trust radius of the target steps (pu, rad)
        self.rejections = 0  # rejected rounds since the last accepted one
        self.expected = float("-inf")

    def _newton_solve(self, limit: float) -> None:
        """Solve the zone pulled to the common targets and take the envelope's gradient and Hessian."""
        m = self.model
        z_vm = {b: self.targets[b][0] for b in self.shared}
        z_va = {b: self.targets[b][1] for b in self.shared}
        # the multipliers of the consensus rounds stay as the linear term: they carry most of the
        # gradient, so the copies end close to the targets
        lam_vm, lam_va = self.newton_lam
        load_consensus(m, ConsensusState(self.shared, z_vm, z_va, lam_vm, lam_va, rho=self.coord.newton_rho))
        held = [] if self.frozen is None else [(m.n[k], float(self.frozen[k])) for k in m.K]
        env = envelope(m, self.options, limit, held, target_variables(m), shared_variables(m), self.coord.newton_rho)
        self.my_envelope = None
        if env is not None:
            z = np.array([z_vm[b] for b in self.shared] + [z_va[b] for b in self.shared])
            lam = np.array([lam_vm[b] for b in self.shared] + [lam_va[b] for b in self.shared])
            # d/dz of lam'(s - z) + rho/2 |s - z|^2 at the solution (envelope theorem)
            self.my_envelope = (env.hessian, self.coord.newton_rho * (z - env.copies) - lam, env.result.objective)
            self.decision = self.controller.decision_from_model(self.inp, env.result)

    def _fixed_candidates(self, got: dict[int, Message]) -> list[np.ndarray]:
        """The fixed step candidates of ``settings.candidates``, taken at the end of the relaxed phase
        (this round's messages ``got``), and in :attr:`candidate_configs` every zone's steps of each."""
        m = self.model
        options = {"held": lambda: self.controller._local(self.inp.prev_steps),
                   "rounded": lambda: np.array([int(round(m.n[k].value)) for k in m.K], dtype=int)}
        mine = [options[c]() for c in self.settings.candidates]
        # the others' steps of each candidate: "held" their previous ones, "rounded" the relaxed steps
        # they sent this round (what their own candidate is); None if a zone's message is missing
        self.candidate_configs: list[tuple | None] = [None] * len(mine)
        if set(got) | {self.zone.id} == set(self.zone_ids):
            pos = {b.bus: k for k, b in enumerate(self.devices.banks)}
            banks = self.model._devices.banks
            for c, (name, steps) in enumerate(zip(self.settings.candidates, mine, strict=True)):
                config = {z: tuple(sorted((b, int(self.inp.prev_steps[pos[b]]) if name == "held" else int(n))
                                          for b, n in msg.payload["steps"].items()))
                          for z, msg in got.items() if z != self.zone.id}
                config[self.zone.id] = tuple(sorted((b.bus, int(n)) for b, n in zip(banks, steps, strict=True)))
                self.candidate_configs[c] = tuple(sorted(config.items()))
        return mine

    def _their_envelope(self, msg: Message) -> tuple[np.ndarray, np.ndarray, float] | None:
        p = msg.payload
        n = 2 * len(self.shared_of.get(msg.sender, ()))
        e, g, value = p.get("curvature"), p.get("gradient"), p.get("value")
        if not (isinstance(e, list) and isinstance(g, list) and len(e) == n * n and len(g) == n
                and isinstance(value, int | float)):
            return None
        return np.asarray(e, dtype=float).reshape(n, n), np.asarray(g, dtype=float), float(value)

    def _newton_round(self, got: dict[int, Message], states: dict[int, dict[int, tuple[float, float]]]) -> bool:
        """Move the common targets; True if this round's point was accepted with a step below ``newton_tol``.

        A zone without envelope data this round counts as a stiff spring: a gone zone (its liveliness
        token down) on the buses it owns (at their last values; it does not keep the round from
        settling), a silent one or one whose solve failed on all its copies.  A point whose summed value rose is
        rejected: the step from the last accepted point is recomputed with ten times the damping;
        an accepted point lowers the damping threefold.
        """
        data: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        total = 0.0
        complete = True
        for z in self.zone_ids:
            env = self.my_envelope if z == self.zone.id else (
                self._their_envelope(got[z]) if z in got else None)
            buses = self.shared_of.get(z, [])
            if not buses:
                continue
            if env is None:
                # a gone zone is a spring on the buses it owns (their last values), nothing on its
                # copies of the others' buses, and does not keep the round from settling; a silent or
                # failed one is a spring on all its copies
                gone = z in self.gone
                complete = complete and gone
                last = self.last_values.get(z, {})
                hold = np.array([not gone or b in self.owned[z] for b in buses] * 2, dtype=float)
                s_last = np.array([last[b][0] for b in buses] + [last[b][1] for b in buses])
                zt = np.array([self.targets[b][0] for b in buses] + [self.targets[b][1] for b in buses])
                data[z] = (self.coord.newton_rho * np.diag(hold), self.coord.newton_rho * hold * (zt - s_last))
                continue
            data[z] = (env[0], env[1])
            total += env[2]
        start, low, high = self.coord.newton_damping
        base = self.newton_base
        worse = complete and base is not None and total > base[2] + 1e-9 * max(1.0, abs(base[2]))
        if worse and self.damping < high:
            self.rejections += 1
            if self.rejections >= 2 and total - base[2] <= self.settings.newton_decrease_tol:
                # cut back twice and still (a little) above: the value rises along the model's direction
                # (a kink where a limit binds);
                # settle there, at this point (the copies are at its targets)
                self.newton_base = (dict(self.targets), NewtonModel(self.shared_of, data), total)
                return True
            self.damping = min(high, 10.0 * self.damping)
            self.radius, self.clipped = max(self.coord.newton_max_step, self.radius / 4.0), False
            targets, base_model, value = base
            # a quadratic line search along the rejected step first (its length from the base value,
            # the model's slope and the value found); where the step is no descent of the model, the
            # damped step from the base point
            tried = {b: (self.targets[b][0] - v, self.targets[b][1] - a) for b, (v, a) in targets.items()}
            frac = base_model.backtrack(tried, value, total, self.coord.backtrack)
            step = ({b: (frac * dv, frac * da) for b, (dv, da) in tried.items()} if frac is not None
                    else base_model.step(self.damping, self.radius))
            if self.zone.id == 0 and logger.isEnabledFor(logging.DEBUG):
                logger.debug(f"[zone agents] step {self.step} round {self.round} newton: rejected {total:.6f} above "
                      f"{value:.6f}, back to {frac if frac is not None else 'a damped step'}")
            self.targets = {b: (v + step[b][0], a + step[b][1]) for b, (v, a) in targets.items()}
            return False
        self.rejections = 0
        self.damping = start if base is None else max(low, self.damping / 3.0)
        if base is not None and self.clipped:  # a whole-radius step was accepted: allow a longer one
            self.radius = min(self.coord.newton_max_radius, 2.0 * self.radius)
        model = NewtonModel(self.shared_of, data)
        step = model.step(self.damping, self.radius)
        # the value the model expects at its own minimum, where that lies within the trust radius
        # (farther out the model is not trusted: a cold step's pass expected 6.3 and agreed at 2.14):
        # a candidate whose expected value is clearly above an agreed one is not agreed further
        full = model.step(low, float("inf"))
        near = max((max(abs(dv), abs(da)) for dv, da in full.values()), default=0.0) <= self.radius
        self.expected = total - model.decrease(full) if complete and near else float("-inf")
        self.newton_base = (dict(self.targets), model, total if complete else float("inf"))
        self.targets = {b: (v + step[b][0], a + step[b][1]) for b, (v, a) in self.targets.items()}
        biggest = max((max(abs(dv), abs(da)) for dv, da in step.values()), default=0.0)
        self.clipped = biggest >= 0.999 * self.radius
        if self.zone.id == 0 and logger.isEnabledFor(logging.DEBUG):
            logger.debug(f"[zone agents] step {self.step} round {self.round} newton: value {total:.6f}, "
                  f"step {biggest:.2e}, damping {self.damping:.1e}, radius {self.radius:.2g}, "
                  f"expected {self.expected:.6f}")
        # settled: the step is tiny, or the model expects less than newton_decrease_tol from going on
        tol = self.settings.relaxed_decrease_tol if self.frozen is None else self.settings.newton_decrease_tol
        small = total - self.expected <= tol
        return complete and (biggest <= self.settings.newton_tol or small)

    def _end_round(self, got: dict[int, Message]) -> None:
        def values(msg: Message) -> dict[int, tuple[float, float]]:
            return {b: (msg.payload["vm"][b], msg.payload["va"][b]) for b in msg.payload["vm"]}

        for z, msg in got.items():
            self.last_values[z] = values(msg)
        self.last_values[self.zone.id] = self.mine
        # a silent zone counts with its last values of this step (the measured ones before its first
        # message), a gone one only on the buses it owns: its copies of the others' buses no longer count
        states = {z: v if z in got or z not in self.gone else {b: x for b, x in v.items() if b in self.owned[z]}
                  for z, v in self.last_values.items() if z in got or z in self.silent or z == self.zone.id}
        others = [v for z, v in sorted(states.items()) if z != self.zone.id]
        s = self.settings
        # every zone sees the same messages of a round, so every zone computes the same spread and
        # takes the same decisions (phase change, stop).  A gone zone's values are a spring in the
        # Newton rounds, not a copy to agree with: the live copies settle lambda / rho_N from them
        # (1.6e-4 pu at a marginal value of 160, where the stop asks 1e-4)
        pv, pa = self._spread_now = spread([v for z, v in states.items() if z not in self.gone])
        if self.phase != "newton":
            self.residual, self.dual_residual = update(self.cons, self.mine, others, alpha=self.settings.alpha,
                                                                c=self.coord)
        mismatch = max(pv, pa)
        self.last_mismatch = mismatch
        if self.phase != "relax" and self.decision is not None and mismatch < self.most_agreed[0]:
            self.most_agreed = (mismatch, self.decision)
        if self.zone.id == 0 and logger.isEnabledFor(logging.DEBUG):
            logger.debug(f"[zone agents] step {self.step} round {self.round} {self.phase}: spread V {pv:.2e} pu, "
                  f"theta {pa:.2e} rad, rho {self.cons.rho:.0e}, dual {self.dual_residual:.2e}")
        if self.round == 1:  # the same messages in every zone
            self.admm_step = any(msg.payload["phase"] == "relax" for msg in got.values())
        if self.round == 1 and self.phase == "newton" and self.admm_step:
            # a zone with a cold model (restarted, rebuilt) relaxes with ADMM: so does every zone
            self.phase, self.phase_round = "relax", 0
        elif self.phase == "relax":
            if mismatch <= s.relax_tol or self.phase_round >= s.relax_limit:
                self.fixed_candidates = self._fixed_candidates(got)
                self.phase = "curvature" if s.integer_coupling == "curvature" else "integer"
                self.phase_round = 0
                if self.phase == "integer":
                    self.kind, self.integer_left = "pass", self.integer_left - 1
        elif self.phase == "curvature":
            theirs = {z: self._their_curvature(msg) for z, msg in got.items() if z != self.zone.id}
            self.q_integer = combined_curvature(self.shared, self.shared_of, theirs, self.cons.rho, self.coord)
            self.phase, self.phase_round, self.kind = "integer", 0, "pass"
            self.integer_left -= 1
        elif self.phase == "integer":
            if self.phase_round >= s.integer_rounds:
                merged = self._merged_integer_round()
                start = dict(self.newton_base[0]) if merged else None
                self.phase = "newton" if s.polish == "newton" else "polish"
                self.phase_round = 0
                self.frozen = self.last_steps
                if self.phase == "newton" and self.passes and self._agreed_before(self._configuration(got)):
                    # every zone decided steps agreed already (this round's messages carry them): the
                    # passes have settled, with no Newton round to find it out
                    self.integer_left = 0
                    if self._next_candidate(got, states, mismatch):
                        return
                else:
                    self._start_newton(states, start)
                    if merged:  # this round was also the pass's first Newton round: on with its envelopes
                        self.phase_round = 1
                        if self._end_newton_round(got, states, mismatch):
                            return
        elif self.phase == "newton":
            if self._end_newton_round(got, states, mismatch):
                return
        else:
            heard = [msg for z, msg in got.items() if z not in self.silent]
            everyone_done = len(heard) == len(self.zone_ids) - len(self.silent) and all(
                msg.payload["stable"] >= 2 for msg in heard)
            if everyone_done and pv <= s.tol_vm_pu and pa <= s.tol_va_rad:
                self._publish_decision(rounds=self.round, mismatch=mismatch)
                return
        if self.round >= s.max_rounds:
            self.last_mismatch = mismatch
            self._settle()
            self._publish_decision(rounds=self.round, mismatch=self.last_mismatch, stop=StopReason.ROUND_CAP)
            return
        self.inbox.pop((self.step, self.round), None)
        self.round += 1
        self.state = "solve"

    def _end_newton_round(self, got: dict[int, Message], states: dict, mismatch: float) -> bool:
        """The end of a Newton round: move the targets, and once settled the next candidate.  True if
        the decision was published."""
        s = self.settings
        pv, pa = self._spread_now
        config = self._configuration(got) if self.frozen is not None and self.phase_round == 1 else None
        settled = self._newton_round(got, states)
        repeated = config is not None and config in self.evaluated
        # a candidate not agreed within its budget is dropped once another one has been agreed
        # (they are the same rounds in every zone)
        over = (self.frozen is not None and self.passes and not settled
                and self.phase_round >= s.candidate_rounds)
        # ... and as soon as the model expects it to end clearly above the cheapest agreed one, except
        # an integer pass of a step that started with ADMM: the next pass starts from its agreed
        # point (a cold step's pass 2, rightly expected at 2.448 against 2.185, led to pass 3 at 2.144)
        hopeless = (self.frozen is not None and self.passes and not settled
                    and (self.kind == "fixed" or not self.admm_step)
                    and self.expected > self._cheapest() + s.candidate_margin * abs(self._cheapest()))
        if repeated or over or hopeless:
            # these steps (every zone's) were agreed already: a repeated integer pass means the
            # passes have settled, a repeated fixed candidate adds nothing
            if self.kind == "pass":
                self.integer_left = 0
            if self._next_candidate(got, states, mismatch):
                return True
        elif settled and not (pv <= s.tol_vm_pu and pa <= s.tol_va_rad):
            # the targets are optimal, the copies still apart: a multiplier update (method of
            # multipliers) moves each zone's linear term to the gradient it reported, then Newton
            # goes on with the new value functions
            z = self.newton_base[0]
            lam_vm, lam_va = self.newton_lam
            for b, (v, a) in self.mine.items():
                lam_vm[b] += self.coord.newton_rho * (v - z[b][0])
                lam_va[b] += self.coord.newton_rho * (a - z[b][1])
            self.newton_base, self.damping, self.rejections = None, self.coord.newton_damping[0], 0
        elif settled:
            if self.frozen is None:  # the relaxed problem agreed: its summed value bounds the steps'
                self.fixed_candidates = self._fixed_candidates(got)
                # the bound of the passes: the model's expected minimum, where it has one
                value = self.newton_base[2]
                self.relaxed_value = min(value, self.expected) if np.isfinite(self.expected) else value
            else:
                self.passes.append((self.newton_base[2], self.decision, mismatch))
                self.evaluated.append(self._configuration(got))
            if self._next_candidate(got, states, mismatch):
                return True
        return False

    def _configuration(self, got: dict[int, Message]) -> tuple | None:
        """Every zone's bank steps of this round (None if a zone's message is missing)."""
        if set(got) | {self.zone.id} != set(self.zone_ids):
            return None
        steps = {z: tuple(sorted(msg.payload["steps"].items())) for z, msg in got.items()}
        steps[self.zone.id] = tuple(sorted((b.bus, int(n)) for b, n in zip(self.model._devices.banks,
                                                                             self.frozen, strict=True)))
        return tuple(sorted(steps.items()))

    def _next_candidate(self, got: dict[int, Message], states: dict, mismatch: float) -> bool:
        """After an agreed point: the next integer pass, else the next fixed candidate, else publish the
        cheapest agreed candidate (every zone saw the same sums, so all keep the same).  True if published.

        A pass agreed within ``options.absolute_gap`` of the agreed relaxed value ends the search, as
        the centralized controller's shortcut: no other steps can be cheaper by more than the gap."""
        if self._within_gap():
            self.integer_left, self.fixed_candidates, self.candidate_configs = 0, [], []
        if self.integer_left > 0:
            self.integer_left -= 1
            theirs = {z: self._their_envelope(msg) for z, msg in got.items() if z != self.zone.id}
            self.q_integer = combined_curvature(
                self.shared, self.shared_of,
                {z: None if e is None else unsmoothed(e[0], self.coord.newton_rho) for z, e in theirs.items()},
                self.cons.rho)
            # the integer round expands the neighbours around the agreed point: the targets there,
            # and the multipliers that agree them (the neighbours' marginal values)
            z = self.newton_base[0]
            self.cons.z_vm.update({b: z[b][0] for b in self.shared})
            self.cons.z_va.update({b: z[b][1] for b in self.shared})
            self.cons.lam_vm.update(self.newton_lam[0])
            self.cons.lam_va.update(self.newton_lam[1])
            self.phase, self.phase_round, self.kind = "integer", 0, "pass"
            return False
        while self.fixed_candidates:
            steps, config = self.fixed_candidates.pop(0), self.candidate_configs.pop(0)
            if self._agreed_before(config):
                continue  # every zone's steps of this candidate were agreed already: not a round more
            self.frozen = steps
            self.phase, self.phase_round, self.kind = "newton", 0, "fixed"
            self._start_newton(states)
            return False
        if self.passes:
            _, self.decision, mismatch = min(self.passes, key=lambda p: p[0])
        self._publish_decision(rounds=self.round, mismatch=mismatch)
        return True

    def _within_gap(self) -> bool:
        """The cheapest agreed pass is within ``options.absolute_gap`` of the agreed relaxed value."""
        return bool(self.passes) and np.isfinite(self.relaxed_value) and (
            self._cheapest() - self.relaxed_value <= self.options.absolute_gap)

    def _agreed_before(self, config: tuple | None) -> bool:
        """Every zone's steps ``config`` (None: unknown) were agreed already this step, known before a
        Newton round: an integer pass that repeats one, or a fixed candidate equal to one, is skipped
        (the Newton rounds would find it repeated in their first round)."""
        return config is not None and config in self.evaluated

    def _cheapest(self) -> float:
        """The lowest summed objective of the candidates agreed so far (inf: none)."""
        return min((p[0] for p in self.passes), default=float("inf"))

    def _settle(self) -> None:
        """Out of rounds or time: the cheapest candidate agreed so far, else the decision of the round
        with the smallest spread (every zone saw the same sums and spreads, so the zones' decisions
        come from the same candidate or round)."""
        if self.passes:
            _, self.decision, self.last_mismatch = min(self.passes, key=lambda p: p[0])
        elif self.most_agreed[1] is not None:
            self.decision = self.most_agreed[1]

    def _publish_decision(self, rounds: int, mismatch: float, stop: StopReason = StopReason.CONVERGED) -> None:
        """Publish this zone's decision: the best found so far, or (nothing safe) the previous steps held."""
        d = self.decision
        late = stop == StopReason.DEADLINE
        m = self.model
        own = set(self.zone.buses)  # with overlap the model also holds the neighbours' devices
        banks = [b.bus for b in m._devices.banks if b.bus in own]
        svcs = [sv.bus for sv in m._devices.svcs if sv.bus in own]
        full_pos = {b.bus: k for k, b in enumerate(self.devices.banks)}
        svc_pos = {sv.bus: k for k, sv in enumerate(self.devices.svcs)}
        if d is None:
            steps = {b: int(self.inp.prev_steps[full_pos[b]]) for b in banks}
            svc = {b: float(self.inp.prev_svc_mvar[svc_pos[b]]) for b in svcs}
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
        payload = {
            "bank_steps": steps, "svc_mvar": svc, "svc_setpoint_pu": setp, "p_free_mw": pfree, "vm": vm,
            "status": status, "objective": obj, "rounds": rounds,
            "mismatch": mismatch if np.isfinite(mismatch) else 1e9,
            "seconds": self.clock() - self.t0, "degraded": int(late or bool(self.silent)),
            "silent": {z: 1 for z in sorted(self.silent)}, "settings": self.digest, "stop": str(stop),
        }
        self._send("decision", key(self.run, "zone", self.zone.id, "decision"), payload)
        self.decisions_sent += 1
        with self._lock:
            self.state = "idle"
            self._resend, self._resend_left = payload, self.settings.decision_repeats


def drive(agents: list[ZoneAgent], until: Callable[[], bool], timeout_s: float = 600.0) -> None:
    """Advance in-process agents round-robin (one thread, deterministic) until ``until()``."""
    deadline = time.monotonic() + timeout_s
    while not until():
        acted = False
        for a in agents:
            acted = a.poll() or acted
        if not acted:
            if time.monotonic() > deadline:
                raise TimeoutError("agents made no progress")
            time.sleep(0.001)


__all__ = ["ZoneAgent", "drive", "region", "shared_buses"]
