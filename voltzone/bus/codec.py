"""Versioned msgpack records of the message bus, decoded then validated; never pickle, never eval.

Every message carries ``v`` (format version), ``kind``, ``run`` (run id), ``step``,
``round``, ``sender`` (zone id, or -1 for the orchestrator), ``seq`` (the sender's
application sequence number) and a ``payload`` map whose fields depend on the kind.

The payload of each kind is one frozen record (:data:`BODIES`: :class:`StepBody`,
:class:`BoundaryBody`, :class:`DecisionBody`, :class:`HeartbeatBody`, :class:`StopBody`,
:class:`RecordBody`); senders build the record (:meth:`Message.of`), the codec checks a received
payload against the record's fields and their types, and receivers read :attr:`Message.body`.

On the wire a record is its msgpack bytes followed by their CRC-32, so a corrupted message is
rejected before it is unpacked.  In a deployment with identities (:mod:`voltzone.bus.pki`) the
sender's Ed25519 signature of the msgpack bytes comes between them: a receiver holding the
keyring refuses a record its sender did not sign (:class:`SignatureError`), whoever forwarded it.
Numbers inside lists and maps must be finite.  Malformed input raises :class:`DecodeError` and
is counted in :data:`REJECTED`.
"""

from __future__ import annotations

import math
import zlib
from collections import Counter
from dataclasses import MISSING, dataclass, field, fields
from typing import Any

import msgpack

VERSION = 2
SIGNATURE_BYTES = 64
"""an Ed25519 signature"""
KINDS = ("step", "boundary", "decision", "heartbeat", "stop", "record")
REJECTED: Counter[str] = Counter()
"""reason -> count of rejected messages in this process"""

@dataclass(frozen=True)
class StepBody:
    """The orchestrator's start of a step: what every zone needs to decide it."""

    p_mw: list
    """scheduled real injection per bus (MW, network bus order)"""
    q_mvar: list
    prev_steps: list
    """every bank's steps before this step (device set order)"""
    prev_svc_mvar: list
    boundary_vm: dict
    """measured V per bus id (pu): where boundaries are held (``independent``) or start (``exchange``)"""
    boundary_va: dict
    """measured theta per bus id (rad)"""
    deadline_s: float
    out_branches: list
    """ids of tripped branches"""
    solver_time_limit_s: dict
    """{zone: s} solver time limits of this step"""
    settings: str
    """the run's :class:`voltzone.settings.Settings` as JSON text"""


@dataclass(frozen=True)
class BoundaryBody:
    """A zone's message of a round: its copies of the shared buses and what the phase needs."""

    vm: dict
    """V (pu) per shared bus id"""
    va: dict
    """theta (rad) per shared bus id"""
    steps: dict
    """the zone's bank steps, per bank bus id"""
    phase: str
    """the :class:`~voltzone.agents.zone_agent.Phase` of the round"""
    residual: float
    stable: int
    """rounds its steps have not changed"""
    curvature: list | None = None
    """row-major Hessian of its value (curvature round) or of its envelope in the targets (Newton)"""
    gradient: list | None = None
    value: float | None = None
    walls: list | None = None
    """Newton rounds: the band limits within reach, row by row [margin, weight, sensitivities...]
    (:class:`~voltzone.agents.coordination.Walls`)"""
    bank_slope: dict | None = None
    """Newton rounds with steps held: bank bus -> the slope of the zone's value in that bank's steps
    (objective units per step), from which every zone ranks the same swaps across a boundary"""
    bank_curvature: dict | None = None
    """... and the objective's own curvature in them (objective units per step^2)"""
    sent_at: float | None = None
    """the sender's wall clock when the round's message was first sent (s since the epoch): its
    receivers measure the message latency (meaningful where the clocks agree, as on one host)"""


@dataclass(frozen=True)
class DecisionBody:
    """A zone's decision of the step."""

    bank_steps: dict
    svc_mvar: dict
    svc_setpoint_pu: dict
    p_free_mw: dict
    vm: dict
    """V (pu) the zone's model predicts at its own buses"""
    status: str
    objective: float
    rounds: int
    mismatch: float
    seconds: float
    degraded: int
    """1 if late or a neighbour was silent"""
    silent: dict
    """{zone: 1} of the zones not heard from"""
    settings: str
    """the digest of the settings the decision was made with"""
    stop: str
    """why the zone stopped (a :class:`~voltzone.control.status.StopReason`)"""
    compute_s: list | None = None
    """the zone's solve time of each round of the step (CPU s)"""
    bytes_sent: int | None = None
    """bytes of the zone's boundary messages of the step, each round's counted once (not its repeats)"""
    latency_s: float | None = None
    """median latency of the boundary messages the zone received in the step (s)"""
    peak_rss_mb: float | None = None
    """peak resident memory of the zone's process so far (MiB)"""
    rejected: int | None = None
    """messages the zone's guard rejected so far (schema, signature, run, sender, key, replay)"""
    crypto_s: float | None = None
    """CPU time the zone spent signing its records and checking others' in the step (s)"""
    phase: str | None = None
    """the :class:`~voltzone.agents.zone_agent.Phase` of the zone's last round"""
    passes_agreed: int | None = None
    """integer passes agreed in the step (``exchange``): 0 where only fixed or neighbour candidates were"""


@dataclass(frozen=True)
class HeartbeatBody:
    """A zone is alive (its step and round are in the header)."""


@dataclass(frozen=True)
class StopBody:
    """The orchestrator ends the run: every agent leaves."""


@dataclass(frozen=True)
class RecordBody:
    """The orchestrator's step record, as the plant verified it: for observers (``voltzone console
    --live ENDPOINT``); the zones do not subscribe to it."""

    record: str
    """the step record as JSON text (the decision log's ``record``)"""


BODIES: dict[str, type] = {"step": StepBody, "boundary": BoundaryBody, "decision": DecisionBody,
                           "heartbeat": HeartbeatBody, "stop": StopBody, "record": RecordBody}
"""the one record of each message kind: the codec validates a payload against its fields"""

_WIRE = {"list": list, "dict": dict, "float": (int, float), "int": int, "str": str}


def _field_types(body: type) -> tuple[dict, dict]:
    """(required, optional) payload fields of a record and the types they take on the wire."""
    required, optional = {}, {}
    for f in fields(body):
        kind = _WIRE[str(f.type).split(" |")[0]]
        (required if f.default is MISSING else optional)[f.name] = kind
    return required, optional


_PAYLOAD_FIELDS = {kind: _field_types(body)[0] for kind, body in BODIES.items()}
_OPTIONAL_FIELDS = {kind: _field_types(body)[1] for kind, body in BODIES.items()}


def payload_of(body: object) -> dict[str, Any]:
    """A record as the payload map of its message (optional fields left out where None)."""
    return {f.name: getattr(body, f.name) for f in fields(body)
            if not (f.default is not MISSING and getattr(body, f.name) is None)}


class DecodeError(ValueError):
    """A payload that is not a valid voltzone message."""


class SignatureError(DecodeError):
    """A well-formed record its sender did not sign (forged, altered, or signed by another key)."""


@dataclass(frozen=True)
class Message:
    kind: str
    run: str
    step: int
    round: int
    sender: int
    seq: int
    payload: dict[str, Any] = field(default_factory=dict)
    v: int = VERSION

    @classmethod
    def of(cls, run: str, step: int, rnd: int, sender: int, seq: int, body: object) -> Message:
        """A message carrying ``body`` (its kind from the record's type)."""
        kind = next(k for k, t in BODIES.items() if type(body) is t)
        return cls(kind, run, step, rnd, sender, seq, payload_of(body))

    @property
    def body(self):
        """The payload as its kind's record (:data:`BODIES`); decoded messages were checked against it."""
        return BODIES[self.kind](**self.payload)


def seal(body: bytes) -> bytes:
    """``body`` followed by its CRC-32 (4 bytes, big-endian): corruption anywhere is detected."""
    return body + zlib.crc32(body).to_bytes(4, "big")


def encode(msg: Message, signer=None) -> bytes:
    """The wire bytes of ``msg``; with a :class:`~voltzone.bus.pki.Signer`, signed by it."""
    body = msgpack.packb(
        {"v": msg.v, "kind": msg.kind, "run": msg.run, "step": msg.step, "round": msg.round, "sender": msg.sender,
         "seq": msg.seq, "payload": msg.payload},
        use_bin_type=True,
    )
    return seal(body + signer.sign(body) if signer is not None else body)


def _reject(reason: str) -> DecodeError:
    REJECTED[reason] += 1
    return DecodeError(reason)


_NUMBER_TYPES = {int, float}


def _numbers(xs: Any) -> bool:
    """Every item a finite int or float (not a bool; a scalar field such as ``objective`` may be NaN),
    checked by builtins: a Newton round's curvature holds up to a few hundred numbers."""
    return set(map(type, xs)) <= _NUMBER_TYPES and all(map(math.isfinite, xs))


@dataclass(frozen=True)
class Opened:
    """A decoded, validated record and what its signature covers (not checked yet)."""

    msg: Message
    body: bytes
    signature: bytes

    def verify(self, keyring) -> bool:
        """Signed by its sender (:class:`~voltzone.bus.pki.Keyring`); counted in :data:`REJECTED` if not."""
        ok = keyring.verify(self.msg.sender, self.body, self.signature)
        if not ok:
            REJECTED["signature"] += 1
        return ok


def open_record(data: bytes, signed: bool = False) -> Opened:
    """Check the seal, decode and validate; raise :class:`DecodeError` (counted) on anything malformed,
    :class:`SignatureError` where a ``signed`` record has no signature.  The signature itself is
    checked by :meth:`Opened.verify`, so that a receiver checks only the records it will use."""
    if len(data) < 5 or zlib.crc32(data[:-4]).to_bytes(4, "big") != data[-4:]:
        raise _reject("checksum")
    body, signature = data[:-4], b""
    if signed:
        body, signature = body[:-SIGNATURE_BYTES], body[-SIGNATURE_BYTES:]
    try:
        return Opened(_decode_body(body), body, signature)
    except DecodeError:
        if signed and _is_record(data[:-4]):  # a well-formed record without a signature
            REJECTED["signature"] += 1
            raise SignatureError("unsigned") from None
        raise


def decode(data: bytes, keyring=None) -> Message:
    """:func:`open_record`; with a :class:`~voltzone.bus.pki.Keyring` the record must carry its
    sender's signature (:class:`SignatureError`)."""
    opened = open_record(data, keyring is not None)
    if keyring is not None and not opened.verify(keyring):
        raise SignatureError("signature")
    return opened.msg


def _is_record(body: bytes) -> bool:
    try:
        return isinstance(msgpack.unpackb(body, raw=False, strict_map_key=False), dict)
    except Exception:  # noqa: BLE001 - any garbage
        return False


def _decode_body(body: bytes) -> Message:
    try:
        raw = msgpack.unpackb(body, raw=False, strict_map_key=False)
    except Exception as exc:  # msgpack raises several types for truncated or garbage input
        raise _reject(f"unpack: {type(exc).__name__}") from None
    if not isinstance(raw, dict):
        raise _reject("not a map")
    if raw.get("v") != VERSION:
        raise _reject(f"version {raw.get('v')!r}")
    for name, kind in (("kind", str), ("run", str), ("step", int), ("round", int), ("sender", int), ("seq", int),
                       ("payload", dict)):
        if name not in raw:
            raise _reject(f"missing {name}")
        if not isinstance(raw[name], kind) or isinstance(raw[name], bool):
            raise _reject(f"type of {name}")
    if raw["kind"] not in KINDS:
        raise _reject(f"kind {raw['kind']!r}")
    payload = raw["payload"]
    optional = _OPTIONAL_FIELDS.get(raw["kind"], {})
    for name, kind in {**_PAYLOAD_FIELDS[raw["kind"]], **optional}.items():
        if name not in payload:
            if name in optional:
                continue
            raise _reject(f"{raw['kind']}: missing {name}")
        value = payload[name]
        if not isinstance(value, kind) or isinstance(value, bool):
            raise _reject(f"{raw['kind']}: type of {name}")
        if isinstance(value, list) and not _numbers(value):
            raise _reject(f"{raw['kind']}: {name} holds a non-number")
        if isinstance(value, dict) and not (set(map(type, value)) <= {int} and _numbers(value.values())):
            raise _reject(f"{raw['kind']}: {name} must map bus ids to numbers")
    return Message(kind=raw["kind"], run=raw["run"], step=raw["step"], round=raw["round"], sender=raw["sender"],
                   seq=raw["seq"], payload=payload)
