"""A zone agent's side of the message bus: what it sends and takes in, and its heartbeat.

:class:`AgentLink` holds the subscriptions, the liveliness token and watch, the message guard and
the sequence numbers, and a heartbeat thread that runs beside the solver: it beats every
``heartbeat_s`` (so a long solve does not look like a dead agent), repeats the zone's last
decision a few times until the next step (one lost decision does not cost the zone its step), and
while the zone waits for a round repeats its boundary message, ``resend_s`` after sending it and
then at twice the last gap, up to the heartbeat period (a lost one costs a round that long, not a
heartbeat; a neighbour solving for a minute is not sent a thousand copies to queue).  The message
of the round before goes with each copy, and the last round's with each repeated decision: a
zone that has every message of a round moves on, while a neighbour that lost its message still
waits for that round.  Over a transport that loses nothing (in process, no fault injected)
nothing is repeated.  The agent's coordination never touches the transport.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from enum import StrEnum

from voltzone.bus.codec import BoundaryBody, DecisionBody, HeartbeatBody, Message, encode
from voltzone.bus.guard import MessageGuard, sequence_start
from voltzone.bus.pki import Credentials, crypto_seconds
from voltzone.bus.transport import Transport, key


class Mode(StrEnum):
    """What the agent is doing, as the heartbeat thread needs to know it."""

    IDLE = "idle"
    """between steps: its decision is out (and repeated)"""
    SOLVE = "solve"
    """a round is to be solved"""
    WAIT = "wait"
    """its message of a round is out (and repeated): waiting for the other zones'"""


class AgentLink:
    def __init__(self, transport: Transport, run: str, zone: int, zones: list[int], clock: Callable[[], float],
                 header: Callable[[], tuple[int, int]], cut: Callable[[], bool] | None = None,
                 credentials: Credentials | None = None) -> None:
        """``header``: the (step, round) a heartbeat or a repeated decision carries, read when it is sent;
        ``credentials``: the zone's identity (records signed, and only signed ones taken in)."""
        self.transport, self.run, self.zone, self.clock, self.header = transport, run, zone, clock, header
        self.repeats = cut is not None or not getattr(transport, "lossless", False)
        """boundary messages are repeated while the zone waits (the transport can lose them)"""
        self.cut = cut or (lambda: False)
        """a network cut (fault injection): while it returns True nothing is sent and everything received is lost"""
        self.seq = sequence_start()
        self.signer = credentials.signer() if credentials is not None else None
        self.guard = MessageGuard(run, set(zones), credentials.keyring() if credentials is not None else None)
        self.mode = Mode.IDLE
        self._lock = threading.RLock()  # the heartbeat thread sends too
        self._decision: DecisionBody | None = None
        self._repeats_left = 0
        self._boundary: tuple[tuple[int, int], BoundaryBody] | None = None
        self._previous: tuple[tuple[int, int], BoundaryBody] | None = None
        """the message of the round before: a zone that ended that round may be the only one that got
        everything; a neighbour that lost this message still waits for it"""
        self._sent_at = 0.0
        self._gap = 0.0
        """seconds from the boundary message's last copy to its next"""
        self._stopping = threading.Event()
        self._beater: threading.Thread | None = None
        self.timing: tuple[float, float] | None = None
        """(heartbeat period, resend period), s: set by :meth:`start`, read by the heartbeat thread as it goes"""

    def start(self, heartbeat_s: float | None, resend_s: float) -> None:
        """Subscribe, declare the liveliness token, and (``heartbeat_s`` given) start the heartbeat thread."""
        self.steps = self.transport.subscribe(key(self.run, "step"))
        self.boundaries = self.transport.subscribe(key(self.run, "zone", "*", "boundary"))
        self.heartbeats = self.transport.subscribe(key(self.run, "zone", "*", "heartbeat"))
        self.transport.declare_alive(f"zone{self.zone}", self.run)
        self.alive = self.transport.watch_alive(self.run)
        if heartbeat_s is not None:
            self.timing = (heartbeat_s, resend_s)
            self._beater = threading.Thread(target=self._beat, name=f"zone{self.zone}-heartbeat", daemon=True)
            self._beater.start()

    def stop(self) -> None:
        self._stopping.set()
        if self._beater is not None:
            self._beater.join(5.0)
        for sub in (self.steps, self.boundaries, self.heartbeats, self.alive):
            sub.close()

    @property
    def closed(self) -> bool:
        """:meth:`stop` was called: the heartbeat thread has ended and the subscriptions are closed."""
        return self._stopping.is_set()

    def send(self, body: object, step: int, rnd: int) -> int:
        """Publish one message of this zone (its kind from the record ``body``) on its key of that kind;
        its size in bytes (0 where the link is cut)."""
        with self._lock:
            self.seq += 1
            msg = Message.of(self.run, step, rnd, self.zone, self.seq, body)
            if self.cut():
                return 0
            data = encode(msg, self.signer)
            if self.signer is not None:
                self.guard.sent(data)
            self.transport.publish(key(self.run, "zone", self.zone, msg.kind), data)
            return len(data)

    def drain(self, sub, step: int, wanted: Callable[[Message], bool] | None = None) -> list[Message]:
        """The admitted messages waiting on ``sub`` (those of steps before ``step`` are dropped, counted;
        ``wanted``: see :meth:`MessageGuard.admit`)."""
        return self.guard.drain(sub, step if step >= 0 else None, discard=self.cut(), wanted=wanted)

    def crypto_s(self) -> float:
        """Time this link spent signing and checking signatures so far (s; 0 without identities)."""
        return crypto_seconds(self.signer, self.guard.keyring)

    def zones_alive(self) -> set[int]:
        """The zones whose liveliness token is up."""
        return {int(n[4:]) for n in self.alive.names() if n.startswith("zone") and n[4:].isdigit()}

    def solving(self) -> None:
        """A round is to be solved: nothing is repeated meanwhile."""
        with self._lock:
            self.mode = Mode.SOLVE

    def new_step(self) -> None:
        """A step began: the last one's decision is no longer repeated."""
        with self._lock:
            self._repeats_left = 0

    def offer_boundary(self, step: int, rnd: int, body: BoundaryBody) -> int:
        """Send this zone's message of a round, and repeat it until the round ends; its size (bytes)."""
        size = self.send(body, step, rnd)
        with self._lock:
            last = self._boundary
            self._previous = last if last is not None and last[0] == (step, rnd - 1) else None
            self._boundary = ((step, rnd), body)
            self._sent_at = self.clock()
            self._gap = self.timing[1] if self.timing is not None else 0.0
            self.mode = Mode.WAIT
        return size

    def offer_decision(self, step: int, rnd: int, body: DecisionBody, repeats: int) -> None:
        """Send this zone's decision of the step, and repeat it ``repeats`` times (one per heartbeat)."""
        self.send(body, step, rnd)
        with self._lock:
            self.mode = Mode.IDLE
            self._decision, self._repeats_left = body, repeats

    def _beat(self) -> None:
        tick = min(self.timing)
        next_beat = 0.0
        while not self._stopping.wait(tick):
            now = self.clock()
            if now >= next_beat:
                self.send(HeartbeatBody(), *self.header())
                next_beat = now + self.timing[0]
                with self._lock:
                    again = self._decision if self._repeats_left > 0 and self.mode == Mode.IDLE else None
                    self._repeats_left -= again is not None
                    last = [self._boundary] if again is not None and self.repeats and self._boundary else []
                if again is not None:
                    self.send(again, *self.header())
                for (step, rnd), body in last:  # the step's last round: a neighbour may still wait for it
                    self.send(body, step, rnd)
            with self._lock:
                copies = []
                if self.repeats and self.mode == Mode.WAIT and now - self._sent_at >= self._gap:
                    copies, self._sent_at = [b for b in (self._previous, self._boundary) if b is not None], now
                    self._gap = min(2.0 * self._gap, max(self.timing))
            for (step, rnd), body in copies:  # still waiting for a round: a lost message is covered by a copy
                self.send(body, step, rnd)


__all__ = ["AgentLink", "Mode"]
