"""Default devices for a network that has none (deterministic, documented, editable).

Rule:

1. A bank at every bus with a fixed MATPOWER shunt: step = half the shunt's
   |B| (at least 5 MVAr), 0..2 steps of its own kind (capacitor for B > 0,
   reactor for B < 0), so the existing shunt becomes switchable in halves.
2. A bank at the PQ buses with the largest voltage sensitivity dV_i/dQ_i (the
   weakest buses; one for every ten buses, at least one): step sized for about
   1 % voltage change (0.01 / S_ii pu, rounded to 5 MVAr, 5 to 100 MVAr),
   -3..+3 steps.
3. No SVCs (they are added by hand where a study wants them).

The result can be written as a device file (``voltzone devices``, issue 8) and
edited.
"""

from __future__ import annotations

import numpy as np

from voltzone.control.devices import Bank, DeviceSet
from voltzone.grid.network import BusType, Network
from voltzone.zones.coupling import sensitivity


def default_devices(net: Network) -> DeviceSet:
    banks: dict[int, Bank] = {}
    for sh in net.shunts:
        if sh.b_mvar == 0:
            continue
        step = max(5.0, abs(sh.b_mvar) / 2)
        lo, hi = (0, 2) if sh.b_mvar > 0 else (-2, 0)
        banks[sh.bus] = Bank(bus=sh.bus, step_mvar=round(step, 1), min_steps=lo, max_steps=hi)
    cp = sensitivity(net, method="bpp")
    diag = np.diag(cp.s)
    pq = [k for k, i in enumerate(cp.index) if net.bus_types[i] == BusType.PQ]
    order = sorted(pq, key=lambda k: (-diag[k], int(cp.index[k])))
    wanted = max(1, net.n_bus // 10)
    added = 0
    for k in order:
        if added >= wanted:
            break
        bus = int(net.bus_ids[cp.index[k]])
        if bus in banks:
            continue
        step = float(np.clip(5.0 * round(0.01 / diag[k] * net.base_mva / 5.0), 5.0, 100.0))
        banks[bus] = Bank(bus=bus, step_mvar=step, min_steps=-3, max_steps=3)
        added += 1
    ordered = tuple(banks[b] for b in sorted(banks))
    return DeviceSet(name="default", s_base_mva=net.base_mva, banks=ordered, svcs=())
