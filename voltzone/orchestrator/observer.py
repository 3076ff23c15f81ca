"""An observer of a running decentralized control: what a read-only identity hears on the bus.

:class:`BusObserver` subscribes to every key of the bus, follows one run (given, or the first one
it hears a well-formed, signed record of) and passes every record through a
:class:`~voltzone.bus.guard.MessageGuard`, so that where the deployment has identities only the
senders' signed records count.  It keeps, per zone, what the agents' health panel of the console
shows: the liveliness token, the age of the zone's latest message (heartbeat or any other), the
step, round and phase it is in and why it stopped; and the orchestrator's plant-verified step
records (:class:`~voltzone.bus.codec.RecordBody`), in order.  A zone's heartbeats are taken in at
most every :data:`REFRESH_S`, its round messages once per round, exact repeats not at all (each
is a signature to check).
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass

from voltzone.bus.codec import DecodeError, Message, open_record
from voltzone.bus.guard import MessageGuard
from voltzone.bus.transport import Transport

REFRESH_S = 0.1
"""a zone's round messages and heartbeats are taken in at most this often (s)"""
POLL_S = 0.05


@dataclass
class ZoneView:
    """One zone as heard on the bus."""

    heard: float | None = None
    """monotonic time of its latest message taken in"""
    step: int | None = None
    round: int = 0
    phase: str | None = None
    boundary: tuple[int, int] | None = None
    """(step, round) of its latest round message taken in"""
    decided: int | None = None
    """the step of its latest decision"""
    stop: str | None = None
    status: str | None = None


class BusObserver:
    """The zones' health and the step records of one run, from the bus (read only)."""

    def __init__(self, transport: Transport, zones: set[int], run: str | None = None, keyring=None) -> None:
        """``keyring``: the deployment's public keys: only records their senders signed are taken in."""
        self.transport, self.keyring = transport, keyring
        self.zones = {z: ZoneView() for z in sorted(zones)}
        self.records: list[dict] = []
        self.step: int | None = None
        self.ended = False
        self.run: str | None = None
        self.guard: MessageGuard | None = None
        self.alive = None
        self.lock = threading.Lock()
        self.sub = transport.subscribe("voltzone/**")
        if run is not None:
            self._follow(run)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="bus-observer", daemon=True)

    def start(self) -> BusObserver:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        self.sub.close()
        if self.alive is not None:
            self.alive.close()

    def _loop(self) -> None:
        while not self._stop.is_set():
            self.poll()
            self._stop.wait(POLL_S)

    def _follow(self, run: str) -> None:
        self.run = run
        self.guard = MessageGuard(run, set(self.zones), self.keyring)
        self.alive = self.transport.watch_alive(run)

    def poll(self) -> None:
        """Take in what arrived since the last poll (under :attr:`lock`: :meth:`health` reads the
        guard's counts and the views from another thread)."""
        while not self.sub.queue.empty():
            on_key, data = self.sub.queue.get_nowait()
            with self.lock:
                if self.guard is None and not self._first(data):
                    continue
                msg = self.guard.admit(data, None, on_key, self._wanted)
                if msg is not None:
                    self._take(msg, time.monotonic())

    def _first(self, data: bytes) -> bool:
        """Follow the run of the first well-formed record (signed by its sender, with identities)."""
        try:
            opened = open_record(data, self.keyring is not None)
        except DecodeError:
            return False
        if self.keyring is not None and not opened.verify(self.keyring):
            return False
        self._follow(opened.msg.run)
        return True

    def _wanted(self, m: Message) -> bool:
        """Not an exact repeat; a zone's heartbeat only every :data:`REFRESH_S`, its round message where
        it starts a round (or as a heartbeat)."""
        if m.seq == self.guard.last_seq.get((m.sender, m.kind)):
            return False
        view = self.zones.get(m.sender)
        if m.kind not in ("boundary", "heartbeat") or view is None or view.heard is None:
            return True
        new_round = m.kind == "boundary" and (m.step, m.round) != view.boundary
        return new_round or time.monotonic() - view.heard >= REFRESH_S

    def _take(self, m: Message, now: float) -> None:
        if m.kind == "step":
            self.step = m.step
        elif m.kind == "stop":
            self.ended = True
        elif m.kind == "record":
            self.records.append(json.loads(m.body.record))
        else:
            view = self.zones[m.sender]
            view.heard, view.step, view.round = now, m.step, m.round
            if m.kind == "boundary":
                view.phase, view.boundary = m.body.phase, (m.step, m.round)
            elif m.kind == "decision":
                d = m.body
                view.decided, view.stop, view.status, view.round = m.step, d.stop, d.status, d.rounds
                view.phase = d.phase or view.phase

    def health(self) -> dict:
        """Each zone now: liveliness, seconds since its latest message, step, round, phase, and why it
        stopped (where it decided the current step); the shape of a step record's ``zones_health``."""
        now = time.monotonic()
        alive = self.alive.names() if self.alive is not None else set()
        with self.lock:
            zones = {str(z): {"alive": f"zone{z}" in alive,
                              "heartbeat_age_s": None if v.heard is None else round(now - v.heard, 3),
                              "step": v.step, "round": v.round, "phase": v.phase,
                              "stop": v.stop if v.decided is not None and v.decided == self.step else None}
                     for z, v in self.zones.items()}
            return {"run": self.run, "step": self.step, "ended": self.ended, "zones": zones,
                    "rejected": dict(self.guard.rejected) if self.guard is not None else {}}


__all__ = ["BusObserver", "ZoneView"]
