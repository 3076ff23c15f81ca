"""A zone agent: one zone's model, its coordination and its link to the bus, as one process would run it.

:class:`ZoneAgent` is the runtime: :meth:`~ZoneAgent.start` (subscribe, declare the liveliness
token, start the heartbeat), :meth:`~ZoneAgent.poll` (take in messages and advance: begin a step,
solve a round, end it when every zone's message is in or the wait times out, publish the
decision), :meth:`~ZoneAgent.stop`.  The maths is :class:`~voltzone.agents.zone_model.ZoneModel`'s,
the coordination of a step :class:`~voltzone.agents.rounds.ZoneRounds`', the bus
:class:`~voltzone.agents.link.AgentLink`'s.  The transport and the clock (every time the agent
reads) are injected and the heartbeat thread is optional, so tests drive several agents in one
process deterministically (:func:`drive`), and ``voltzone agent`` runs one per process over Zenoh.

Methods: ``independent`` (the study's scheme: boundary voltages held at the values measured at
the start of the step, one solve) and ``exchange`` (docs/decentralized.md).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import resource
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from voltzone.agents.link import AgentLink, Mode
from voltzone.agents.rounds import Phase, ZoneRounds
from voltzone.agents.step_state import StepState
from voltzone.agents.zone_model import ZoneModel
from voltzone.bus.codec import BoundaryBody, Message, StepBody
from voltzone.bus.pki import Credentials
from voltzone.bus.transport import Transport
from voltzone.control.devices import DeviceSet
from voltzone.errors import InputError
from voltzone.grid.network import Network
from voltzone.settings import Settings
from voltzone.zones.model import Zoning, with_outages

logger = logging.getLogger(__name__)


@dataclass
class StepTraffic:
    """What one zone's step cost: its solve time per round (CPU s of the agent's thread), the bytes it
    sent, the latencies it saw."""

    compute_s: list[float] = field(default_factory=list)
    bytes_sent: int = 0
    crypto: Callable[[], float] = lambda: 0.0
    """the link's time spent signing and checking so far (s)"""
    crypto_at_start: float = 0.0
    latencies_s: dict[tuple[int, int], float] = field(default_factory=dict)
    """(sender, round) -> latency of the first copy received (s)"""

    def heard(self, msg: Message, now: float) -> None:
        """A boundary message arrived at wall-clock time ``now``."""
        sent = msg.payload.get("sent_at")
        if sent is not None:
            self.latencies_s.setdefault((msg.sender, msg.round), max(0.0, now - float(sent)))

    def fields(self) -> dict:
        """The decision's traffic fields (:class:`~voltzone.bus.codec.DecisionBody`)."""
        lat = sorted(self.latencies_s.values())
        rss_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
        return {"compute_s": [round(t, 6) for t in self.compute_s], "bytes_sent": self.bytes_sent,
                "crypto_s": self.crypto() - self.crypto_at_start,
                "latency_s": lat[len(lat) // 2] if lat else None, "peak_rss_mb": rss_kib / 1024.0}


class ZoneAgent:
    def __init__(self, net: Network, devices: DeviceSet, settings: Settings, zoning: Zoning, zone_id: int,
                 transport: Transport, run: str, clock: Callable[[], float] = time.monotonic,
                 cut: Callable[[], bool] | None = None, credentials: Credentials | None = None) -> None:
        self._configure(settings)
        self._settings_text = ""
        self.base_zoning = self.zoning = zoning
        """the run's zoning, and the one on the grid as it stands (:func:`~voltzone.zones.model.with_outages`)"""
        self.zone = zoning.zones[zone_id]
        self.zone_ids = [z.id for z in zoning.zones]
        self.base_net, self.devices = net, devices
        self.run, self.clock = run, clock
        self.link = AgentLink(transport, run, self.zone.id, self.zone_ids, clock, lambda: (self.step, self.round), cut,
                              credentials)
        self.outages: tuple[int, ...] = ()
        self._build(net)
        self.step = -1
        self.rounds: ZoneRounds | None = None
        """the coordination of the step under way"""
        self.inbox: dict[tuple[int, int], dict[int, Message]] = {}
        self.decisions_sent = 0
        self.stopped = False
        """the orchestrator said stop"""
        self.heard: dict[int, float] = {}
        self.traffic = self._new_traffic()
        """the step's solve times, bytes sent and latencies seen"""

    def _new_traffic(self) -> StepTraffic:
        return StepTraffic(crypto=self.link.crypto_s, crypto_at_start=self.link.crypto_s())

    def _configure(self, settings: Settings) -> None:
        """Hold ``settings`` (the model is built, or rebuilt, by :meth:`_build`)."""
        self.config = settings
        self.digest = settings.digest()
        self.settings, self.options = settings.agent, settings.solver

    def _build(self, net: Network) -> None:
        """The zone model on ``net`` (rebuilt when a line trips or the settings change)."""
        self.zm = ZoneModel(net, self.devices, self.zoning, self.zone, self.config)

    @property
    def model(self):
        """The zone's Pyomo model."""
        return self.zm.model

    @property
    def round(self) -> int:
        """The round under way (0 before the first step)."""
        return self.rounds.round if self.rounds is not None else 0

    @property
    def st(self) -> StepState:
        return self.rounds.st

    @property
    def rejected(self) -> int:
        return self.guard.total

    @property
    def guard(self):
        return self.link.guard

    @property
    def state(self) -> Mode:
        return self.link.mode

    # ------------------------------------------------------------------ lifecycle
    def start(self, heartbeat: bool = True) -> None:
        """Subscribe, declare the liveliness token and (``heartbeat``) start the heartbeat thread; without
        it nothing runs beside :meth:`poll` (a test drives the agent alone, its clock its own)."""
        self.link.start(self.settings.heartbeat_s if heartbeat else None, self.settings.resend_s)

    def stop(self) -> None:
        self.link.stop()

    def converged(self) -> bool:
        return self.state == Mode.IDLE

    # ------------------------------------------------------------------ messages
    def _valid_boundary(self, msg: Message) -> bool:
        """The sender's shared buses exactly, in V and theta, with values a voltage can have."""
        b: BoundaryBody = msg.body
        want = set(self.zm.shared_of.get(msg.sender, ()))
        if set(b.vm) != want or set(b.va) != want:
            return False
        return all(0.3 <= v <= 2.0 for v in b.vm.values()) and all(abs(a) <= 4.0 for a in b.va.values())

    def _fresh(self) -> set[int]:
        """Zones heard from (any message or heartbeat) within the heartbeat timeout."""
        now = self.clock()
        return {z for z, t in self.heard.items() if now - t <= self.settings.heartbeat_timeout_s}

    def poll(self) -> bool:
        """Take in messages and advance as far as possible; True if anything happened."""
        acted = False
        now = self.clock()
        for msg in self.link.drain(self.link.heartbeats, self.step):
            self.heard[msg.sender] = now
        for msg in self.link.drain(self.link.steps, self.step):
            if msg.kind == "step" and msg.step > self.step:
                self._begin(msg)
                acted = True
            elif msg.kind == "stop":
                self.stopped = True
        for msg in self.link.drain(self.link.boundaries, self.step, self._new_boundary):
            if not self._valid_boundary(msg):
                self.guard.refuse("content")
                continue
            self.heard[msg.sender] = now
            self.traffic.heard(msg, time.time())
            self.inbox.setdefault((msg.step, msg.round), {})[msg.sender] = msg
        if self.state in (Mode.SOLVE, Mode.WAIT) and self.clock() > self.st.deadline:
            self.rounds.late()
            self._publish()
            return True
        if self.state == Mode.SOLVE:
            self._solve_round()
            acted = True
        if self.state == Mode.WAIT:
            got = self.inbox.get((self.step, self.round), {})
            expected = self._expected()
            if expected <= set(got) or self.clock() > self.st.wait_deadline:
                # a zone without a message of this round is silent for the rest of the step if it timed
                # out, and gone if its liveliness token is too (a slow zone still counts whole with its
                # last values; a gone one only on the buses it owns)
                self.st.gone |= set(self.zone_ids) - self._alive() - set(got) - {self.zone.id}
                self.st.silent |= (expected - set(got)) | self.st.gone
                self._end_round(got)
                acted = True
        return acted

    def _new_boundary(self, msg: Message) -> bool:
        """A boundary message of this step's current or a later round that the inbox does not hold (a
        repeat is dropped before its signature is checked; one of an earlier round is counted late)."""
        if msg.kind != "boundary" or msg.step != self.step:
            return False
        if msg.round < self.round:
            self.guard.late()
            return False
        return msg.sender not in self.inbox.get((msg.step, msg.round), {})

    def _alive(self) -> set[int]:
        """The zones whose liveliness token is up."""
        return self.link.zones_alive()

    def _expected(self) -> set[int]:
        """The zones whose message of this round is awaited: alive, heard from lately, and not silent
        earlier in this step."""
        alive = self._alive()
        return ({z for z in self.zone_ids if z in alive and z in self._fresh()} | {self.zone.id}) - self.st.silent

    # ------------------------------------------------------------------ the step
    def _adopt(self, text: str) -> bool:
        """Take the step's settings (JSON text); a model built with others is rebuilt.  False (and the
        message counted as rejected) where they are not valid settings."""
        if text == self._settings_text:
            return True
        try:
            settings = Settings.from_json(json.loads(text), "step message")
        except (ValueError, InputError):
            self.guard.refuse("settings")
            return False
        self._settings_text = text
        if settings.digest() != self.digest:
            self._configure(settings)
            self._build(self.zm.net)
            self.link.timing = (self.settings.heartbeat_s, self.settings.resend_s)
        return True

    def _begin(self, msg: Message) -> None:
        p: StepBody = msg.body
        if not self._adopt(p.settings):
            return
        self.link.new_step()
        now = self.clock()
        for z in self.zone_ids:  # every zone gets a fresh allowance at a new step
            self.heard[z] = max(self.heard.get(z, now), now)
        self.step = msg.step
        self.rounds = None
        self.traffic = self._new_traffic()
        t0 = self.clock()
        out = tuple(sorted(int(b) for b in p.out_branches))
        if out != self.outages:
            net, self.zoning = with_outages(self.base_zoning, self.base_net, self.devices, out,
                                            self.settings.rezone_after_outage)
            self.outages = out
            self.zone = self.zoning.zones[self.zone.id]
            self._build(net)
        self.rounds = ZoneRounds.begin(self.zm, p, msg.step, self.settings, self.options, self.zone, self.zone_ids,
                                       self.devices, t0)
        self.link.solving()

    def _limit(self) -> float:
        """Solver time limit of a round: this step's limit, or near the step's deadline the largest
        halving of it that ends before the deadline (s).  Halvings keep the distinct limits, and so the
        BONMIN solvers built for them (one per limit, each costly to build), few; Ipopt's limit is
        set per call (:class:`~voltzone.control.backends.IpoptDeadline`)."""
        left, limit = self.st.deadline - self.clock(), self.st.time_limit
        while limit > left and limit > 0.01:
            limit /= 2.0
        return max(0.01, limit)

    def _solve_round(self) -> None:
        """Solve this round and send its message (or, decided, the decision)."""
        t = time.thread_time()  # CPU time: on a machine with fewer cores than zones a wall time would
        body = self.rounds.solve(self._limit())  # count the other zones' solves too
        self.traffic.compute_s.append(time.thread_time() - t)
        if self.rounds.decided is not None:
            self._publish()
            return
        self.st.wait_deadline = min(self.clock() + self.settings.round_timeout_s, self.st.deadline)
        body = dataclasses.replace(body, sent_at=time.time())
        self.traffic.bytes_sent += self.link.offer_boundary(self.step, self.round, body)

    def _end_round(self, got: dict[int, Message]) -> None:
        rnd = self.round
        self.rounds.end(got)
        if self.rounds.decided is not None:
            self._publish()
            return
        self.inbox.pop((self.step, rnd), None)
        self.link.solving()

    def _publish(self) -> None:
        """Send the step's decision (repeated with the next heartbeats)."""
        body = dataclasses.replace(self.rounds.decision_body(self.clock() - self.st.t0, self.digest),
                                   **self.traffic.fields(), rejected=self.rejected)
        self.link.offer_decision(self.step, self.round, body, self.settings.decision_repeats)
        self.decisions_sent += 1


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


__all__ = ["ZoneAgent", "Phase", "drive"]
