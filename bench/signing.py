"""The cost of signed records: per message, and per warm step of south_norway16 over Zenoh.

Run: .venv/bin/python bench/signing.py [--steps 6] [--pairs 3]

1. Encoding and decoding a zone's boundary message of a Newton round, unsigned and signed (median
   of 2000), the signature's share of it.
2. The exchange on the heavy day over Zenoh (3 agent processes), without and with a PKI, runs
   alternating (``--pairs`` of each): the median warm-step wall time of each (the PKI also brings
   TLS), and the CPU time every process spent signing and checking in a warm step, measured
   inside them, in all and in the busiest zone, as a share of the step.  Goal: <= 5 % of a warm
   step.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from record import recorded

from voltzone.agents.process import Deployment
from voltzone.bus import pki
from voltzone.bus.codec import BoundaryBody, Message, decode, encode
from voltzone.bus.pki import Credentials
from voltzone.orchestrator.compare import controller_for, zoning_of
from voltzone.orchestrator.runs import RunConfig, prepare
from voltzone.orchestrator.simulate import simulate

REPEATS = 2000


def _median_us(fn) -> float:
    times = []
    for _ in range(REPEATS):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times) * 1e6


def per_message(folder: Path) -> tuple[float, float]:
    """What signing adds to encoding and checking adds to decoding a Newton round's boundary
    message, µs."""
    n = 6  # shared buses of a south_norway16 zone, about
    body = BoundaryBody(vm={b: 1.01 for b in range(n)}, va={b: 0.1 for b in range(n)}, steps={b: 1 for b in range(3)},
                        phase="newton", residual=1e-3, stable=2, curvature=[0.5] * (2 * n) ** 2,
                        gradient=[0.1] * 2 * n, value=3.2, walls=[0.01, 10.0, *[0.2] * 2 * n] * 4, sent_at=1.0)
    msg = Message.of("bench", 3, 7, 1, 1000, body)
    signer, keyring = Credentials.load(folder, "zone1").signer(), Credentials.load(folder, "zone0").keyring()
    plain, signed = encode(msg), encode(msg, signer)
    enc = (_median_us(lambda: encode(msg)), _median_us(lambda: encode(msg, signer)))
    dec = (_median_us(lambda: decode(plain)), _median_us(lambda: decode(signed, keyring)))
    print(f"boundary message ({len(plain)} bytes): encode {enc[0]:.1f} µs, signed {enc[1]:.1f} µs; "
          f"decode {dec[0]:.1f} µs, checked {dec[1]:.1f} µs")
    return enc[1] - enc[0], dec[1] - dec[0]


def _day(folder: Path | None, steps: int) -> tuple[list[float], list[dict]]:
    """Warm steps' wall times (s) and their records' extras of one run."""
    cfg = RunConfig(profile="heavy", steps=steps, progress=False)
    prep = prepare(cfg)
    deployment = Deployment(pki=str(folder) if folder else None)
    with controller_for("exchange", prep, zoning_of(prep, 3), "zenoh", cfg, 600, deployment) as ctrl:
        records = simulate(prep.case.network, prep.devices, prep.weights, ctrl, prep.injections, False)
    warm = records[1:]
    return [r.seconds for r in warm], [r.extra for r in warm]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--pairs", type=int, default=3)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        pki.init(folder)
        pki.issue(folder, ["orchestrator", "zone0", "zone1", "zone2"])
        sign_us, check_us = per_message(folder)
        walls: dict[str, list[float]] = {"plain": [], "signed": []}
        extras = []
        for _ in range(args.pairs):
            for name, f in (("plain", None), ("signed", folder)):
                w, e = _day(f, args.steps)
                walls[name] += w
                extras += e if f else []
    med = {k: statistics.median(v) for k, v in walls.items()}
    print(f"warm step wall (median of {len(walls['plain'])}): {med['plain']:.3f} s unsigned, "
          f"{med['signed']:.3f} s signed (TLS and signatures), ratio {med['signed'] / med['plain']:.3f}")
    # measured inside the processes (CPU time of each sign and check): summed over the processes,
    # as if they shared one core, and the busiest zone's (its share of the step's critical path)
    total = statistics.median(e["zones_crypto_s"] + e["orchestrator_crypto_s"] for e in extras)
    zone_max = statistics.median(e["zone_crypto_max_s"] for e in extras)
    messages = statistics.median(e["messages"] for e in extras)
    print(f"signing and checking per warm step ({messages:.0f} messages): {total * 1e3:.1f} ms in all processes, "
          f"{100 * total / med['signed']:.2f} % of the step; busiest zone {zone_max * 1e3:.1f} ms, "
          f"{100 * zone_max / med['signed']:.2f} % (goal <= 5 %)")


if __name__ == "__main__":
    with recorded("signing"):
        main()
