"""Power-flow speed against PYPOWER's runpf, measured in the same run.

Run: .venv/bin/python bench/pf.py   (prints medians of 20 runs and the ratio voltzone / PYPOWER)
"""

from __future__ import annotations

import statistics
import time
from dataclasses import replace

from pypower.api import ppoption, runpf
from record import recorded

from voltzone.grid.cases import load_case
from voltzone.grid.matpower import pypower_case
from voltzone.grid.powerflow import run_pf

RUNS = 20


def median_seconds(fn) -> float:
    times = []
    for _ in range(RUNS):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> None:
    opt = ppoption(VERBOSE=0, OUT_ALL=0)
    print(f"{'case':>8} {'voltzone ms':>12} {'cold ms':>9} {'pypower ms':>11} {'ratio':>6}")
    for name in ("case118", "case300"):
        net = load_case(name).network
        ppc = pypower_case(name)
        warm = median_seconds(lambda net=net: run_pf(net))
        # cold: a fresh network object each run, so the Ybus is rebuilt as PYPOWER does
        cold = median_seconds(lambda net=net: run_pf(replace(net)))
        ref = median_seconds(lambda ppc=ppc: runpf(ppc, opt))
        print(f"{name:>8} {warm * 1e3:12.2f} {cold * 1e3:9.2f} {ref * 1e3:11.2f} {cold / ref:6.2f}")
    print("ratio = cold voltzone / PYPOWER runpf (goal <= 1.0)")


if __name__ == "__main__":
    with recorded("pf"):
        main()
