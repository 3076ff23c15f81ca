"""Admission of bus messages: schema, run, sender, replay and staleness checks, each counted.

Every receiver (zone agent, orchestrator) passes raw payloads through a :class:`MessageGuard`.
A message is dropped, and its reason counted, when it

* fails the codec's schema (``schema``),
* is not signed by its sender, where the run has identities (``signature``),
* belongs to another run (``run``),
* comes from a sender that is not part of this run or is the wrong sender for its kind
  (``sender``: only the orchestrator, id -1, sends ``step``, ``stop`` and ``record``; only zones send the rest),
  or arrived on a key that is not its sender's (``key``: zone Z publishes on ``zone/Z/...`` only),
* repeats or precedes a sequence number already seen from that sender for that kind of message
  (``replay``; each kind travels on its own key, ordered within it but not across keys); senders
  start their sequence at a microsecond clock, so a restarted sender is not mistaken for a replay;
  a record is checked (signature included) before its number is taken, so a forged record with a
  huge number cannot lock the real sender out,
* is about an earlier step (``stale``; heartbeats excepted).  Stale messages are ordinary in an
  asynchronous system (a repeated decision that crossed the next step), so they are counted
  apart from the rejections.

The signature is checked last, and only for a record the receiver will use: one its ``wanted``
test declines (a repeat of a round message it holds) is dropped uncounted before, and the bytes
a process signed itself need no check when they come back.
"""

from __future__ import annotations

import time
from collections import Counter, deque
from collections.abc import Callable

from voltzone.bus.codec import DecodeError, Message, SignatureError, open_record
from voltzone.bus.transport import key

ORCHESTRATOR = -1
_ORCHESTRATOR_KEYS = {"step": "step", "stop": "step", "record": "record"}
"""the kinds only the orchestrator sends, and the key each travels on"""


def sequence_start() -> int:
    """A sender's first sequence number: microseconds since the epoch, so a restarted sender starts
    above its last run's numbers (as long as the wall clock does not step back)."""
    return time.time_ns() // 1000


def key_of(msg: Message) -> str:
    """The key its sender publishes ``msg`` on."""
    if msg.kind in _ORCHESTRATOR_KEYS:
        return key(msg.run, _ORCHESTRATOR_KEYS[msg.kind])
    return key(msg.run, "zone", msg.sender, msg.kind)


class MessageGuard:
    def __init__(self, run: str, zones: set[int], keyring=None) -> None:
        """``keyring``: the senders' public keys (:class:`~voltzone.bus.pki.Keyring`); every record must
        then carry its sender's signature."""
        self.run = run
        self.zones = set(zones)
        self.keyring = keyring
        self._sent: deque[bytes] = deque(maxlen=8)
        self.last_seq: dict[tuple[int, str], int] = {}
        self.rejected: Counter[str] = Counter()
        self.stale = 0

    def admit(self, data: bytes, current_step: int | None = None, on_key: str | None = None,
              wanted: Callable[[Message], bool] | None = None) -> Message | None:
        """The decoded message, or None (counted) if it must be dropped; ``on_key``: the key it came on.
        ``wanted``: a receiver's test of a well-formed, current message (e.g. not a repeat of one it
        holds); one it does not want is dropped uncounted before its signature is checked."""
        try:
            opened = open_record(data, self.keyring is not None)
        except SignatureError:
            self.rejected["signature"] += 1
            return None
        except DecodeError:
            self.rejected["schema"] += 1
            return None
        msg = opened.msg
        reason = self._header_fault(msg, on_key)
        if reason:
            self.rejected[reason] += 1
            return None
        if current_step is not None and msg.kind not in ("stop", "heartbeat") and msg.step < current_step:
            self.stale += 1
            return None
        if wanted is not None and not wanted(msg):
            return None
        if self.keyring is not None and data not in self._sent and not opened.verify(self.keyring):
            self.rejected["signature"] += 1
            return None
        stream = (msg.sender, msg.kind)  # one key per kind: ordered within it, not across keys
        if msg.seq <= self.last_seq.get(stream, -1):
            self.rejected["replay"] += 1
            return None
        self.last_seq[stream] = msg.seq
        return msg

    def _header_fault(self, msg: Message, on_key: str | None) -> str:
        """Why the header refuses ``msg`` ('' if it does not): run, sender, key."""
        if msg.run != self.run:
            return "run"
        if (msg.kind in _ORCHESTRATOR_KEYS) != (msg.sender == ORCHESTRATOR) or (
                msg.sender != ORCHESTRATOR and msg.sender not in self.zones):
            return "sender"
        if on_key is not None and on_key != key_of(msg):
            return "key"
        return ""

    def sent(self, data: bytes) -> None:
        """Bytes this process signed and published: when they come back they need no check."""
        self._sent.append(data)

    def drain(self, sub, current_step: int | None = None, discard: bool = False,
              wanted: Callable[[Message], bool] | None = None) -> list[Message]:
        """Every message waiting on the subscription ``sub`` that :meth:`admit` lets through (with
        ``discard``, as under a network cut, all are taken off and lost)."""
        out = []
        while not sub.queue.empty():
            on_key, data = sub.queue.get_nowait()
            if discard:
                continue
            msg = self.admit(data, current_step, on_key, wanted)
            if msg is not None:
                out.append(msg)
        return out

    def refuse(self, reason: str) -> None:
        """Count a well-formed message refused for its content (``reason``: content, settings, ...)."""
        self.rejected[reason] += 1

    def late(self) -> None:
        """Count a message of an earlier round, dropped."""
        self.stale += 1

    @property
    def total(self) -> int:
        """Rejected messages (schema, signature, run, sender, key, replay); stale ones are in :attr:`stale`."""
        return sum(self.rejected.values())


__all__ = ["MessageGuard", "sequence_start", "key_of", "ORCHESTRATOR"]
