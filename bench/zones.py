"""Partition time for large grids, k = 8 (median of 5 runs; sensitivity and partition separately).

Run: .venv/bin/python bench/zones.py
case1354pegase needs the optional pandapower package (pip install '.[pegase]'); it is skipped
with a message where it is missing.  Goal: under 2 s for case1354pegase.
"""

from __future__ import annotations

import statistics
import time

from record import recorded

from voltzone.control.placement import case_device_set
from voltzone.grid.cases import load_case
from voltzone.grid.pegase import available
from voltzone.grid.powerflow import run_pf
from voltzone.grid.sensitivity import sensitivity
from voltzone.zones.model import make_zones

RUNS = 5


def main() -> None:
    names = ["case118", "case300"]
    if available():
        names.append("case1354pegase")
    else:
        print("case1354pegase skipped: the optional pandapower package is not installed (pip install '.[pegase]')")
    print(f"{'case':>15} {'buses':>6} {'devices':>8} {'sensitivity s':>14} {'zoning s':>9} {'CI':>7}")
    for name in names:
        case = load_case(name)
        net = case.network
        devs = case_device_set(case)
        pf = run_pf(net)
        sens, total = [], []
        zoning = None
        for _ in range(RUNS):
            t = time.perf_counter()
            sensitivity(net, pf)
            sens.append(time.perf_counter() - t)
            t = time.perf_counter()
            zoning = make_zones(net, devs, 8, pf=pf)
            total.append(time.perf_counter() - t)
        print(f"{name:>15} {net.n_bus:6d} {len(devs.banks) + len(devs.svcs):8d} {statistics.median(sens):14.3f} "
              f"{statistics.median(total):9.3f} {zoning.coupling_index:7.4f}")
    print("zoning s includes the sensitivity; goal: case1354pegase under 2 s")


if __name__ == "__main__":
    with recorded("zones"):
        main()
