"""Decentralized control seen from the orchestrator: one Controller that talks to the zone agents.

Per step it measures the plant's state with the previous settings (the boundary voltages an
``independent`` agent holds and an ``exchange`` agent starts from), publishes the step, waits for
every zone's decision (driving in-process agents itself, or listening to agent processes over
Zenoh) and assembles them into one decision for the plant.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import json
import math
import os
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace

import numpy as np

from voltzone.agents.zone_agent import ZoneAgent, drive
from voltzone.bus.codec import DecisionBody, Message, RecordBody, StepBody, StopBody, encode
from voltzone.bus.guard import ORCHESTRATOR, MessageGuard, sequence_start
from voltzone.bus.pki import Credentials, crypto_seconds
from voltzone.bus.transport import InProcessHub, InProcessTransport, Transport, key, wait_alive
from voltzone.control.controllers import Controller, Decision, RuleController, StepInput, deciding_with
from voltzone.control.devices import DeviceSet
from voltzone.control.options import SolverOptions
from voltzone.control.plant import plant_flow
from voltzone.control.status import Status, StopReason
from voltzone.errors import PowerFlowError, VoltzoneError
from voltzone.grid.network import Network, band_excess
from voltzone.settings import Settings
from voltzone.zones.model import Zoning, with_outages

_STATUS_ORDER = ["error", "infeasible", "interrupted", "optimal"]
_STOPS = {str(r) for r in StopReason}


@dataclass(frozen=True)
class FailSafe:
    """Deadlines and timeouts of the orchestrator's fail-safe behaviour (docs/failsafe.md)."""

    step_deadline_s: float = 900.0
    """every step ends by then: zones without a decision are taken over by the rule controller"""
    heartbeat_timeout_s: float = 10.0
    """a zone whose heartbeat (or any message) is older than this is hung and taken over at once"""


def step_traffic(decisions: list[DecisionBody]) -> dict:
    """What the zones' step cost, from their decisions: bytes of boundary messages (in all, and per
    round), the largest agent process's peak memory (MiB), and the critical path (s): per round the
    slowest zone's solve time plus the message latency (the largest zone median), summed over the
    rounds: the step's time with one core per zone, which the wall time on fewer cores cannot show.
    Empty where no decision reports them (agents of an older version)."""
    reports = [d for d in decisions if d.compute_s is not None]
    if not reports:
        return {}
    rounds = max(d.rounds for d in decisions)
    latency = max((d.latency_s for d in reports if d.latency_s is not None), default=0.0)
    slowest = [max(r) for r in itertools.zip_longest(*(d.compute_s for d in reports), fillvalue=0.0)]
    sent = sum(d.bytes_sent or 0 for d in reports)
    crypto = [d.crypto_s for d in reports if d.crypto_s is not None]
    return {"bytes_sent": sent, "bytes_per_round": sent / max(rounds, 1), "latency_s": latency,
            "critical_path_s": sum(slowest) + latency * len(slowest),
            "agent_peak_rss_mb": max(d.peak_rss_mb or 0.0 for d in reports),
            **({"zones_crypto_s": sum(crypto), "zone_crypto_max_s": max(crypto)} if crypto else {})}


STEP_RESEND_S = 1.0
"""a step message is sent again this long after it (or twice the heartbeat period, if longer) while a
zone has not been heard of at that step (s)"""

LIVENESS_REFRESH_S = 0.25
"""a zone's boundary messages are news that it is alive at most this often (s), as its heartbeats
are by default: the orchestrator takes in (and checks the signature of) one per zone in that
time, and counts the rest"""


class DecentralizedController:
    """``independent`` or ``exchange`` over a transport; ``agents`` given: in-process, driven here."""

    def __init__(self, net: Network, devices: DeviceSet, zoning: Zoning, transport: Transport, run: str,
                 settings: Settings, agents: list[ZoneAgent] | None = None, failsafe: FailSafe | None = None,
                 credentials: Credentials | None = None) -> None:
        """``credentials``: the orchestrator's identity: its records are signed, and only the zones'
        signed records are taken in."""
        self.name = settings.agent.method
        self.settings, self.digest = settings, settings.digest()
        self._settings_text = json.dumps(settings.to_json(), separators=(",", ":"))
        self.base_net, self.net, self.devices = net, net, devices
        self.base_zoning = self.zoning = zoning
        """the run's zoning, and the one on the grid as it stands (the agents derive the same)"""
        self.transport, self.run, self.agents = transport, run, agents
        self.failsafe = failsafe or FailSafe()
        self.check_agreed_flows = False
        """the runs that operate the grid (``voltzone supervise``) also check an agreed step for a flow
        without a solution (:meth:`_checked`); a comparison measures each method as it is"""
        self.present: np.ndarray | None = None
        """the plant's complex bus voltages (pu) measured before the step under way: where the
        orchestrator's checks of a decision start their flows"""
        self.sub_dec = transport.subscribe(key(run, "zone", "*", "decision"))
        self.sub_bnd = transport.subscribe(key(run, "zone", "*", "boundary"))
        self.sub_hb = transport.subscribe(key(run, "zone", "*", "heartbeat"))
        self.alive = transport.watch_alive(run)
        self.guard = MessageGuard(run, {z.id for z in zoning.zones},
                                  credentials.keyring() if credentials is not None else None)
        self.signer = credentials.signer() if credentials is not None else None
        self.seq = sequence_start()
        self.rule = RuleController(net, devices)
        self.outages: tuple[int, ...] = ()
        self.time_limit_overrides: dict[int, float] = {}
        """{zone: s} solver time limits of the next step (fault injection, operator overrides)"""
        self.time_limits: tuple[float, float] | None = None
        """(first step, other steps) solver time limits for every zone (s); None: each agent's own"""
        self.last_seen: dict[int, float] = {}
        self.closed = False
        self.last_resort: Controller | None = None
        """a centralized controller of the whole grid that decides a step the zones stopped before they
        agreed (round cap or deadline, copies apart); None: the zones' decision, safety-checked"""
        self.last_resort_on: Callable[[Network], Controller] | None = None
        """builds the last resort on the tripped grid when lines go out (:meth:`set_outages`); None: no
        last resort while a line is out"""

    @property
    def rejected(self) -> int:
        return self.guard.total

    def use_last_resort(self, make: Callable[[Network], Controller]) -> None:
        """Decide the steps the zones do not agree on with ``make(net)``, a centralized controller of
        the grid (rebuilt on the tripped grid when lines go out)."""
        self.last_resort_on = make
        self.last_resort = make(self.net)

    def set_outages(self, branch_ids: tuple[int, ...]) -> None:
        """Tripped branches from the next step on (the plant and every model lose them)."""
        net, self.zoning = with_outages(self.base_zoning, self.base_net, self.devices, branch_ids,
                                        self.settings.agent.rezone_after_outage)
        self.net, self.outages = net, tuple(sorted(branch_ids))
        self.rule = RuleController(net, self.devices)
        if self.last_resort is not None and self.last_resort_on is not None:
            self.last_resort = self.last_resort_on(net)

    def _measure(self, inp: StepInput) -> tuple[np.ndarray, np.ndarray] | None:
        try:
            pf = plant_flow(self.net, inp.p_mw, inp.q_mvar, self.devices, inp.prev_steps, inp.prev_svc_mvar, None,
                            inp.prev_svc_setpoint_pu).pf
            return pf.vm_pu, pf.va_rad
        except PowerFlowError:
            return None

    def _valid_decision(self, m: Message) -> bool:
        """Only the sender zone's own devices, bank steps within their limits, SVC outputs within theirs."""
        zone = set(self.zoning.zones[m.sender].buses)
        banks = {b.bus: b for b in self.devices.banks if b.bus in zone}
        svcs = {s.bus: s for s in self.devices.svcs if s.bus in zone}
        d: DecisionBody = m.body
        if d.settings != self.digest:  # made with other settings than this run's
            self.guard.refuse("settings")
            return False
        ok = (set(d.bank_steps) == set(banks) and set(d.svc_mvar) <= set(svcs)
              and all(isinstance(n, int) and banks[b].min_steps <= n <= banks[b].max_steps
                      for b, n in d.bank_steps.items())
              and all(svcs[b].min_mvar - 1e-3 <= q <= svcs[b].max_mvar + 1e-3 for b, q in d.svc_mvar.items())
              and set(d.p_free_mw) <= zone and set(d.svc_setpoint_pu) <= set(svcs) and d.stop in _STOPS)
        if not ok:
            self.guard.refuse("content")
        return ok

    def _limits(self, step: int) -> dict[int, float]:
        limits: dict[int, float] = {}
        if self.time_limits is not None:
            limits = dict.fromkeys((z.id for z in self.zoning.zones), self.time_limits[0 if step == 0 else 1])
        limits.update(self.time_limit_overrides)
        return limits

    def _lost(self, zone: int, now: float, alive: set[str]) -> bool:
        """Dead (liveliness token gone) or hung (no heartbeat nor message for the heartbeat timeout)."""
        if f"zone{zone}" not in alive:
            return True
        return now - self.last_seen.get(zone, now) > self.failsafe.heartbeat_timeout_s

    def _health(self, zones: set[int], got: dict[int, Message], seen: dict[int, tuple[int, str | None]]) -> dict:
        """Each zone as the step ended: liveliness token held, age of its latest message (s), the round
        and phase it reached, and why it stopped (None: no decision taken in)."""
        now, alive = time.monotonic(), self.alive.names()
        out = {}
        for z in sorted(zones):
            rnd, phase = seen.get(z, (0, None))
            d = got[z].body if z in got else None
            out[str(z)] = {"alive": f"zone{z}" in alive, "heartbeat_age_s": round(now - self.last_seen.get(z, now), 3),
                           "round": d.rounds if d is not None else rnd,
                           "phase": d.phase if d is not None and d.phase is not None else phase,
                           "stop": d.stop if d is not None else None}
        return out

    def crypto_s(self) -> float:
        """Time this orchestrator spent signing and checking signatures so far (s)."""
        return crypto_seconds(self.signer, self.guard.keyring)

    def decide(self, inp: StepInput) -> Decision:
        t0 = time.perf_counter()
        crypto0 = self.crypto_s()
        measured = self._measure(inp)
        vm, va = measured if measured is not None else (np.ones(self.net.n_bus), np.zeros(self.net.n_bus))
        self.present = None if measured is None else vm * np.exp(1j * va)
        ids = self.net.bus_ids
        self.seq += 1
        msg = Message.of(self.run, inp.step, 0, ORCHESTRATOR, self.seq, StepBody(
            p_mw=[float(x) for x in inp.p_mw], q_mvar=[float(x) for x in inp.q_mvar],
            prev_steps=[int(x) for x in inp.prev_steps], prev_svc_mvar=[float(x) for x in inp.prev_svc_mvar],
            boundary_vm={int(b): float(v) for b, v in zip(ids, vm, strict=True)},
            boundary_va={int(b): float(a) for b, a in zip(ids, va, strict=True)},
            deadline_s=self.failsafe.step_deadline_s, out_branches=list(self.outages),
            solver_time_limit_s=self._limits(inp.step), settings=self._settings_text))
        self.transport.publish(key(self.run, "step"), encode(msg, self.signer))
        got: dict[int, Message] = {}
        boundary_msgs = 0
        zones = {z.id for z in self.zoning.zones}
        lost: set[int] = set()
        seen: dict[int, tuple[int, str | None]] = {}
        """zone -> (round, phase) of its latest message taken in"""
        start = time.monotonic()
        deadline = start + self.failsafe.step_deadline_s
        for z in zones:  # a step starts with a fresh heartbeat allowance
            self.last_seen[z] = max(self.last_seen.get(z, start), start)

        def take(sub, wanted=None) -> list[Message]:
            return [m for m in self.guard.drain(sub, inp.step, wanted=wanted) if m.step == inp.step]

        def boundary(m: Message) -> bool:
            """Counted; taken in (its signature checked) only as fresh news that the zone is alive."""
            nonlocal boundary_msgs
            boundary_msgs += m.kind == "boundary" and m.step == inp.step
            return time.monotonic() - self.last_seen.get(m.sender, -math.inf) >= LIVENESS_REFRESH_S

        def collect() -> bool:
            now = time.monotonic()
            for m in take(self.sub_hb) + take(self.sub_bnd, boundary):
                self.last_seen[m.sender] = now
                seen[m.sender] = (m.round, m.body.phase if m.kind == "boundary" else seen.get(m.sender, (0, None))[1])
            for m in take(self.sub_dec, lambda m: m.sender not in got):  # repeats of a held one: unchecked
                self.last_seen[m.sender] = now
                if self._valid_decision(m):
                    got[m.sender] = m
                else:  # a zone that answers out of range is taken over for this step, not waited for
                    lost.add(m.sender)
            alive = self.alive.names()
            lost.update(z for z in zones - set(got) if self._lost(z, now, alive))
            return set(got) | lost >= zones or now > deadline

        if self.agents is not None:
            drive(self.agents, collect, self.failsafe.step_deadline_s + 60.0)
        else:
            gap = max(STEP_RESEND_S, 2.0 * self.settings.agent.heartbeat_s)
            resend = time.monotonic() + gap
            while not collect():
                now = time.monotonic()
                if now > resend and zones - set(seen) - set(got) - lost:
                    # a zone not heard of at this step (each beats every heartbeat_s) may have lost the
                    # step message (a copy under a new sequence number: a zone that has it ignores it)
                    self.seq += 1
                    msg = dataclasses.replace(msg, seq=self.seq)
                    self.transport.publish(key(self.run, "step"), encode(msg, self.signer))
                    resend = now + gap
                self.transport.wait(0.005)
        decision = self._assemble(inp, got, boundary_msgs, time.perf_counter() - t0,
                                  vm if measured is not None else None)
        decision.extra["zones_health"] = self._health(zones, got, seen)
        if self.signer is not None:
            decision.extra["orchestrator_crypto_s"] = self.crypto_s() - crypto0
        why = _last_resort_reason(decision.extra)
        if self.last_resort is not None and why is not None:
            decision = self._decided_centrally(inp, decision, why, deadline - time.monotonic())
        return decision

    def _decided_centrally(self, inp: StepInput, agreed: Decision, why: str, left_s: float) -> Decision:
        """The zones' decision cannot stand as it is (``why``, :func:`_last_resort_reason`): the
        centralized controller decides the step within the ``left_s`` seconds left before the step's
        deadline; the zones' decision (made safe) stays where it finds nothing usable, no time is
        left, or a line is out and it cannot be rebuilt."""
        extra = agreed.extra
        if self.outages and self.last_resort_on is None:
            extra["last_resort"] = f"not used: {why}, but lines {list(self.outages)} are out"
            return agreed
        if left_s < LAST_RESORT_MIN_S:
            extra["last_resort"] = f"not used: {why}, but the step's deadline leaves {max(left_s, 0.0):.2f} s"
            return agreed
        t0 = time.perf_counter()
        with _within(self.last_resort, left_s) as ctrl:
            alt = ctrl.decide(inp)
        if alt.status in (Status.ERROR, Status.INFEASIBLE):
            extra["last_resort"] = f"not used: {why}, and the centralized controller found nothing ({alt.status})"
            return agreed
        extra = {**(alt.extra or {}), **extra, "stop_reason": str(StopReason.LAST_RESORT), "safety": None,
                 "last_resort": f"centralized: {why}",
                 "decided_by": {str(z.id): "centralized" for z in self.zoning.zones}}
        return replace(alt, seconds=agreed.seconds + time.perf_counter() - t0, extra=extra,
                       message=f"{agreed.message}; decided by the centralized last resort")

    def _assemble(self, inp: StepInput, got: dict[int, Message], boundary_msgs: int, wall: float,
                  measured_vm: np.ndarray | None) -> Decision:
        steps = inp.prev_steps.copy()
        svc = inp.prev_svc_mvar.copy()
        setp = (inp.prev_svc_setpoint_pu.copy() if inp.prev_svc_setpoint_pu is not None
                else np.ones(len(self.devices.svcs)))
        bank_pos, svc_pos = self.devices.bank_position, self.devices.svc_position
        p_free: dict[int, float] = {}
        vm: dict[int, float] = {}
        statuses, rounds, mismatch, degraded, stops = [], 0, 0.0, False, []
        silent: set[int] = set()
        objectives = []
        for _, m in sorted(got.items()):  # zone order: the sums come out the same in every run
            d: DecisionBody = m.body
            objectives.append(float(d.objective))
            for b, n in d.bank_steps.items():
                steps[bank_pos[b]] = n
            for b, q in d.svc_mvar.items():
                svc[svc_pos[b]] = q
            for b, v in d.svc_setpoint_pu.items():
                setp[svc_pos[b]] = v
            p_free.update(d.p_free_mw)
            vm.update(d.vm)
            statuses.append(d.status)
            rounds = max(rounds, d.rounds)
            mismatch = max(mismatch, d.mismatch)
            degraded |= bool(d.degraded)
            silent |= set(d.silent)
            stops.append(StopReason(d.stop))
        traffic = step_traffic([m.body for _, m in sorted(got.items())])
        missing = sorted({z.id for z in self.zoning.zones} - set(got))
        if missing:  # fail-safe: the local rule controller takes over the silent zones' banks
            degraded = True
            steps = self._rule_takeover(inp, steps, setp, missing, bank_pos, measured_vm)
            statuses += ["interrupted"] * len(missing)
            stops.append(StopReason.TAKEOVER)
        stop = StopReason.worst(stops)
        # no integer pass agreed (every zone counts the same): the zones' own decisions never met
        no_pass = bool(got) and all(m.body.passes_agreed == 0 for m in got.values())
        # stopped before the copies agreed (out of rounds or time) and they still differ
        tol = max(self.settings.agent.tol_vm_pu, self.settings.agent.tol_va_rad)
        unconverged = self.name == "exchange" and stop in (StopReason.ROUND_CAP, StopReason.DEADLINE) and mismatch > tol
        free = {b.id for b, f in zip(self.net.buses, self.net.free_p_mask, strict=True) if f}
        free.discard(self.net.buses[self.net.ref_index].id)
        if not free <= set(p_free):
            p_free = {}  # a silent zone's free-P bus: the plant shares the balance (as its frequency control would)
        steps, setp, p_free, safety, no_solution = self._checked(inp, steps, svc, setp, p_free,
                                                                 agreed=not (degraded or unconverged))
        worst = min(statuses, key=lambda s: _STATUS_ORDER.index(s) if s in _STATUS_ORDER else 0, default="error")
        # the zones' own objectives summed: the decision's value as the agents see it (None where a zone
        # was taken over or has none); the plant's whole objective is in the step record's grid_objective
        summed = sum(objectives) if objectives and not missing and np.all(np.isfinite(objectives)) else None
        return Decision(
            bank_steps=steps, svc_mvar=svc, status=Status(worst), p_free_mw=p_free or None, objective=summed,
            predicted_vm=vm if len(vm) == self.net.n_bus else None,
            svc_setpoint_pu=setp if self.devices.svcs else None, seconds=wall,
            message=f"{len(got)} zones, {rounds} rounds, mismatch {mismatch:.2g}"
            + (f", zones {missing} taken over by the rule controller" if missing else ""),
            extra={"rounds": rounds, "messages": boundary_msgs + len(got) + 1, "mismatch": mismatch,
                   "missing_zones": missing, "fallback_zones": missing, "degraded": degraded or unconverged,
                   "unconverged": unconverged, "safety": safety, "no_flow_solution": no_solution,
                   "no_pass_agreed": no_pass,
                   "stop_reason": str(stop),
                   "decided_by": {**{str(z): "agent" for z in got}, **{str(z): "rule" for z in missing}},
                   "silent_zones": sorted(silent), "rejected": self.rejected,
                   "rejected_by": dict(sorted(self.guard.rejected.items())),
                   "zones_rejected": {str(z): m.body.rejected for z, m in sorted(got.items())
                                      if m.body.rejected is not None}, **traffic},
        )

    def _rule_takeover(self, inp: StepInput, steps: np.ndarray, setp: np.ndarray, missing: list[int],
                       bank_pos: dict[int, int], measured_vm: np.ndarray | None) -> np.ndarray:
        """Switching rounds of the rule controller on the silent zones' banks only, each on the plant's
        voltages with every other zone's decision applied (as local automatics would act)."""
        mine = np.zeros(len(steps), dtype=bool)
        for z in missing:
            for b in self.zoning.zones[z].buses:
                if b in bank_pos:
                    mine[bank_pos[b]] = True
        return self._rule_rounds(inp, steps, setp, mine, measured_vm)

    def _rule_rounds(self, inp: StepInput, steps: np.ndarray, setp: np.ndarray, mine: np.ndarray,
                     measured_vm: np.ndarray | None) -> np.ndarray:
        vm = measured_vm
        for _ in range(self.rule.settings.max_rounds):
            if inp.measure is not None:
                try:
                    vm = inp.measure(steps, setp if self.devices.svcs else None)
                except PowerFlowError:
                    vm = None
            new = np.where(mine, self.rule.react(steps, vm), steps)
            if np.array_equal(new, steps) or inp.measure is None:
                return new
            steps = new
        return steps

    def _violation(self, inp: StepInput, steps: np.ndarray, svc: np.ndarray, setp: np.ndarray,
                   p_free: dict[int, float] | None) -> tuple[float, np.ndarray | None]:
        """Squared kV outside the band summed over the buses, in the orchestrator's model of the grid
        (inf where the flow has no solution), and the voltages (pu)."""
        try:
            pf = plant_flow(self.net, inp.p_mw, inp.q_mvar, self.devices, steps, svc, p_free or None,
                            setp if self.devices.svcs else None, self.present).pf
        except PowerFlowError:
            return float("inf"), None
        out = band_excess(pf.vm_pu, self.net.vmin_pu, self.net.vmax_pu) * self.net.base_kv
        return float(np.sum(out**2)), pf.vm_pu

    def _checked(self, inp: StepInput, steps: np.ndarray, svc: np.ndarray, setp: np.ndarray,
                 p_free: dict[int, float], agreed: bool
                 ) -> tuple[np.ndarray, np.ndarray, dict[int, float], str | None, bool]:
        """A step is checked in the grid model before it is applied: a degraded or unconverged one for
        any violation (:meth:`_safety_check`); with :attr:`check_agreed_flows`, an ``agreed`` one for
        a flow without a solution (copies can agree at the edge of collapse), which then goes through
        the same check.  Returns what :meth:`_safety_check` does and whether the agreed flow had no
        solution."""
        if not agreed:
            return (*self._safety_check(inp, steps, svc, setp, p_free), False)
        if not self.check_agreed_flows or np.isfinite(self._violation(inp, steps, svc, setp, p_free)[0]):
            return steps, setp, p_free, None, False
        return (*self._safety_check(inp, steps, svc, setp, p_free), True)

    def _safety_check(self, inp: StepInput, steps: np.ndarray, svc: np.ndarray, setp: np.ndarray,
                      p_free: dict[int, float]) -> tuple[np.ndarray, np.ndarray, dict[int, float], str | None]:
        """A step checked for its violations in the grid model before it is applied.

        Candidates: the assembled decision; the local automatics' out-of-band corrections on top of
        it; the previous steps with the automatics' corrections (the plant sharing the balance), with
        the decided and with the previous SVC set points.  The one with the least violation wins (the
        assembled decision on ties).  Returns the steps, the SVC set points, the free-P dispatch and
        which candidate was taken (None: the assembled decision)."""
        def corrected(start: np.ndarray, pf_: dict[int, float], sp: np.ndarray) -> tuple[float, np.ndarray]:
            cur = start
            score, vm = self._violation(inp, cur, svc, sp, pf_)
            for _ in range(self.rule.settings.max_rounds):
                if score == 0.0:
                    break
                # no flow solution: the voltages have collapsed, and undervoltage automatics step
                # every bank towards capacitive until the grid holds again
                new = self.rule.react(cur, vm, release=False)
                new_score, new_vm = self._violation(inp, new, svc, sp, pf_)
                if np.array_equal(new, cur) or (vm is not None and new_score >= score):
                    break
                cur, score, vm = new, new_score, new_vm
            return score, cur

        base, _ = self._violation(inp, steps, svc, setp, p_free)
        if base == 0.0:
            return steps, setp, p_free, None
        best = (base, steps, setp, p_free, None)
        held = inp.prev_svc_setpoint_pu if inp.prev_svc_setpoint_pu is not None else setp
        prev = inp.prev_steps.copy()
        for start, sp, pf_, name in ((steps, setp, p_free, "automatics on the decision"),
                                     (prev, setp, {}, "automatics on the previous steps"),
                                     (prev, held, {}, "automatics on the previous steps and set points")):
            score, cur = corrected(start, pf_, sp)
            if score < best[0]:
                best = (score, cur, sp, pf_, name)
        return best[1], best[2], best[3], best[4]

    def wait_for_agents(self, timeout_s: float = 60.0, endpoints: tuple[str, ...] = (),
                        launched: dict[int, subprocess.Popen] | None = None, progress: bool = False) -> None:
        """Block until every zone agent's liveliness token is visible (publications before are lost).

        ``launched`` (zone -> the agent process this orchestrator started): an agent token appears
        once its zone model is built, which on a large grid with more agents than cores takes longer
        than ``timeout_s``; so launched agents are waited for as long as their processes run (a
        process that ends first is an error naming its zone and exit code), for ``timeout_s`` per
        agent a core builds in turn (launched agents / cores, rounded up) from the last token that
        appeared.  ``progress``: a line on stderr every 10 s."""
        names = {f"zone{z.id}" for z in self.zoning.zones}
        if launched:
            timeout_s *= math.ceil(len(launched) / (os.cpu_count() or 1))
        start = said = last_change = time.monotonic()
        shown = len(names)
        while True:
            missing = wait_alive(self.transport, self.run, names, 1.0)
            now = time.monotonic()
            if not missing:
                return
            if len(missing) != shown:
                last_change, shown = now, len(missing)
            codes = {z: p.poll() for z, p in (launched or {}).items() if f"zone{z}" in missing}
            ended = {z: c for z, c in codes.items() if c is not None}
            if ended:
                raise VoltzoneError("the agent of " + ", ".join(f"zone{z} ended (exit code {c})"
                                                               for z, c in sorted(ended.items()))
                                    + " before it reached the orchestrator")
            if now - (last_change if launched else start) > timeout_s:
                where = f" on {', '.join(endpoints)}" if endpoints else ""
                raise VoltzoneError(f"no agent of {', '.join(sorted(missing))} (run {self.run}) reached this "
                                    f"orchestrator{where} within {timeout_s:g} s")
            if progress and now - said >= 10.0:
                print(f"waiting for the zone agents: {len(names) - len(missing)} of {len(names)} up "
                      "(each builds its zone model first)", file=sys.stderr, flush=True)
                said = now

    def publish_record(self, step: int, record: dict) -> None:
        """The plant-verified step record, signed, on the run's ``record`` key: for observers (the
        console); the zones do not subscribe to it."""
        self.seq += 1
        text = json.dumps(record, separators=(",", ":"))
        self.transport.publish(key(self.run, "record"), encode(Message.of(self.run, step, 0, ORCHESTRATOR, self.seq,
                                                                         RecordBody(text)), self.signer))

    def close(self) -> None:
        """Tell the agents to stop (in-process ones are stopped here), then release the subscriptions."""
        if self.closed:
            return
        self.closed = True
        self.seq += 1
        self.transport.publish(key(self.run, "step"), encode(Message.of(self.run, -1, 0, ORCHESTRATOR, self.seq,
                                                                        StopBody()), self.signer))
        for agent in self.agents or ():
            agent.stop()
        self.sub_dec.close()
        self.sub_bnd.close()
        self.sub_hb.close()
        self.alive.close()

    def __enter__(self) -> DecentralizedController:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


LAST_RESORT_MIN_S = 0.5
"""the least time before a step's deadline that the centralized last resort is started in (s)"""


@contextlib.contextmanager
def _within(ctrl: Controller, left_s: float) -> Iterator[Controller]:
    """``ctrl`` with its solver time limits cut to ``left_s`` (s) for the block, where it has limits."""
    opts = getattr(ctrl, "options", None)
    if not isinstance(opts, SolverOptions):
        yield ctrl
        return
    with deciding_with(ctrl, replace(opts, time_limit_s=min(opts.time_limit_s, left_s),
                                     first_step_time_limit_s=min(opts.first_step_time_limit_s, left_s))):
        yield ctrl


def _last_resort_reason(extra: dict) -> str | None:
    """Why a step's record calls for the last resort: the zones stopped before their copies agreed,
    agreed on steps whose flow has no solution, or agreed on none of their integer passes (only on
    fixed candidates such as the steps held); None: the zones' decision stands."""
    if extra["unconverged"]:
        return f"the zones stopped by {extra['stop_reason']} with the copies {extra['mismatch']:.2g} apart"
    if extra["no_flow_solution"]:
        return "the zones agreed on steps whose flow has no solution"
    if extra["no_pass_agreed"]:
        return "the zones agreed on none of the steps they decided themselves, only on fixed ones"
    return None


def in_process(net: Network, devices: DeviceSet, zoning: Zoning, settings: Settings,
               failsafe: FailSafe | None = None) -> DecentralizedController:
    """Agents and orchestrator in this process on the in-process transport, ``settings.agent.method``
    deciding; use it as a context manager (or call ``close()``): that stops the agents."""
    run = uuid.uuid4().hex[:8]
    hub = InProcessHub()
    agents = [ZoneAgent(net, devices, settings, zoning, z.id, InProcessTransport(hub), run) for z in zoning.zones]
    for a in agents:
        a.start()
    return DecentralizedController(net, devices, zoning, InProcessTransport(hub), run, settings, agents, failsafe)
