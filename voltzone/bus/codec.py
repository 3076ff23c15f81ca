"""Versioned msgpack records of the message bus, decoded then validated; never pickle, never eval.

Every message carries ``v`` (format version), ``kind``, ``run`` (run id), ``step``,
``round``, ``sender`` (zone id, or -1 for the orchestrator), ``seq`` (the sender's
application sequence number) and a ``payload`` map whose fields depend on the kind:

Payload fields by kind:

* ``step``: ``p_mw``, ``q_mvar`` (per bus), ``prev_steps`` (per bank), ``prev_svc_mvar``,
  ``boundary_vm``, ``boundary_va`` (measured voltages, per bus id), ``deadline_s`` (the step's
  deadline, s), ``out_branches`` (ids of tripped branches), ``solver_time_limit_s`` ({zone: s},
  overrides of the solver time limit), ``settings`` (the run's :class:`voltzone.settings.Settings`
  as JSON text: every agent solves with exactly these).
* ``boundary``: ``vm``, ``va`` (this zone's values of the shared buses), ``steps`` (its bank
  steps), ``residual`` (its consensus residual after the previous round), ``stable`` (rounds its
  steps have not changed); optional ``curvature`` (row-major Hessian of the zone's value function
  in its shared V then theta, sent once per step before the integer round, and in the Newton
  rounds the Hessian of its optimal value in the targets), ``gradient`` and ``value`` (that
  optimal value's gradient and value, Newton rounds).
* ``decision``: ``bank_steps``, ``svc_mvar``, ``svc_setpoint_pu``, ``p_free_mw``, ``vm``
  ({bus: value}), ``status``, ``objective``, ``rounds``, ``mismatch``, ``seconds``, ``degraded``
  (1 if late or a neighbour was silent), ``silent`` ({zone: 1} of the zones not heard from),
  ``settings`` (the digest of the settings the decision was made with), ``stop`` (why the zone
  stopped: a :class:`voltzone.control.status.StopReason`).
* ``heartbeat`` (the round counter is in the header), ``stop``: empty.

On the wire a record is its msgpack bytes followed by their CRC-32, so a corrupted message is
rejected before it is unpacked.  Numbers inside lists and maps must be finite.  Malformed input
raises :class:`DecodeError` and is counted in :data:`REJECTED`.
"""

from __future__ import annotations

import math
import zlib
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import msgpack

VERSION = 2
KINDS = ("step", "boundary", "decision", "heartbeat", "stop")
REJECTED: Counter[str] = Counter()
"""reason -> count of rejected messages in this process"""

_PAYLOAD_FIELDS: dict[str, dict[str, type | tuple[type, ...]]] = {
    "step": {"p_mw": list, "q_mvar": list, "prev_steps": list, "prev_svc_mvar": list, "boundary_vm": dict,
             "boundary_va": dict, "deadline_s": (int, float), "out_branches": list, "solver_time_limit_s": dict,
             "settings": str},
    "boundary": {"vm": dict, "va": dict, "steps": dict, "residual": (int, float), "stable": int},
    "decision": {"bank_steps": dict, "svc_mvar": dict, "svc_setpoint_pu": dict, "p_free_mw": dict, "vm": dict,
                 "status": str, "objective": (int, float), "rounds": int, "mismatch": (int, float),
                 "seconds": (int, float), "degraded": int, "silent": dict, "settings": str,
                 "stop": str},
    "heartbeat": {},
    "stop": {},
}
_OPTIONAL_FIELDS: dict[str, dict[str, type | tuple[type, ...]]] = {
    "boundary": {"curvature": list, "gradient": list, "value": (int, float)}}


class DecodeError(ValueError):
    """A payload that is not a valid voltzone message."""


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


def seal(body: bytes) -> bytes:
    """``body`` followed by its CRC-32 (4 bytes, big-endian): corruption anywhere is detected."""
    return body + zlib.crc32(body).to_bytes(4, "big")


def encode(msg: Message) -> bytes:
    return seal(msgpack.packb(
        {"v": msg.v, "kind": msg.kind, "run": msg.run, "step": msg.step, "round": msg.round, "sender": msg.sender,
         "seq": msg.seq, "payload": msg.payload},
        use_bin_type=True,
    ))


def _reject(reason: str) -> DecodeError:
    REJECTED[reason] += 1
    return DecodeError(reason)


_NUMBER_TYPES = {int, float}


def _numbers(xs: Any) -> bool:
    """Every item a finite int or float (not a bool; a scalar field such as ``objective`` may be NaN),
    checked by builtins: a Newton round's curvature holds up to a few hundred numbers."""
    return set(map(type, xs)) <= _NUMBER_TYPES and all(map(math.isfinite, xs))


def decode(data: bytes) -> Message:
    """Check the seal, decode and validate; raise :class:`DecodeError` (counted) on anything malformed."""
    if len(data) < 5 or zlib.crc32(data[:-4]).to_bytes(4, "big") != data[-4:]:
        raise _reject("checksum")
    try:
        raw = msgpack.unpackb(data[:-4], raw=False, strict_map_key=False)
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
