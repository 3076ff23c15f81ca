"""A transport wrapper that injects network faults on publish: drop, delay, duplicate, reorder, corrupt."""

from __future__ import annotations

import threading
from collections import Counter
from dataclasses import dataclass

import numpy as np

from voltzone.bus.transport import Transport


@dataclass(frozen=True)
class FaultSpec:
    drop: float = 0.0
    """probability a message is lost"""
    delay_ms: float = 0.0
    """every message is delivered this much later"""
    duplicate: float = 0.0
    """probability a message is delivered twice"""
    reorder: float = 0.0
    """probability a message is held back and sent after the next one"""
    corrupt: float = 0.0
    """probability one byte of a message is flipped"""
    seed: int = 0


_SPEC_KEYS = {"drop": "drop", "delay": "delay_ms", "duplicate": "duplicate", "reorder": "reorder",
              "corrupt": "corrupt"}


def parse_fault_spec(text: str, seed: int = 0) -> FaultSpec:
    """``"drop=0.2,delay=50"`` -> FaultSpec (delay in ms, the others probabilities)."""
    from voltzone.errors import InputError

    values: dict[str, float] = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        name, _, val = part.partition("=")
        if name not in _SPEC_KEYS:
            raise InputError("--net-faults", name, val, f"known: {', '.join(_SPEC_KEYS)}")
        try:
            values[_SPEC_KEYS[name]] = float(val)
        except ValueError:
            raise InputError("--net-faults", name, val, "needs a number") from None
    return FaultSpec(**values, seed=seed)


class FaultyTransport:
    """Wraps any transport; subscriptions and liveliness pass through unchanged."""

    def __init__(self, inner: Transport, spec: FaultSpec) -> None:
        self.inner = inner
        self.spec = spec
        self.rng = np.random.default_rng(spec.seed)
        self.held: tuple[str, bytes] | None = None
        self.counts: Counter[str] = Counter()
        self.lock = threading.Lock()

    def _send(self, key: str, data: bytes) -> None:
        if self.spec.delay_ms > 0:
            threading.Timer(self.spec.delay_ms / 1000.0, self.inner.publish, (key, data)).start()
        else:
            self.inner.publish(key, data)

    def publish(self, key: str, data: bytes) -> None:
        with self.lock:
            s, r = self.spec, self.rng
            if r.random() < s.drop:
                self.counts["dropped"] += 1
                return
            if r.random() < s.corrupt and data:
                buf = bytearray(data)
                buf[int(r.integers(len(buf)))] ^= 0xFF
                data = bytes(buf)
                self.counts["corrupted"] += 1
            copies = 2 if r.random() < s.duplicate else 1
            self.counts["duplicated"] += copies - 1
            if self.held is None and r.random() < s.reorder:
                self.held = (key, data)
                self.counts["reordered"] += 1
                return
            held, self.held = self.held, None
        for _ in range(copies):
            self._send(key, data)
        if held is not None:
            self._send(*held)

    def subscribe(self, pattern: str):
        return self.inner.subscribe(pattern)

    def wait(self, timeout_s: float) -> None:
        self.inner.wait(timeout_s)

    def declare_alive(self, name: str, run: str) -> None:
        self.inner.declare_alive(name, run)

    def alive(self, run: str) -> set[str]:
        return self.inner.alive(run)

    def watch_alive(self, run: str):
        return self.inner.watch_alive(run)

    def close(self) -> None:
        with self.lock:
            held, self.held = self.held, None
        if held is not None:
            self._send(*held)
        self.inner.close()
