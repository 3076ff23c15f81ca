"""The device set of a case (:func:`case_device_set`), and default devices for a network that has none.

Rule:

1. A bank at every bus with a fixed MATPOWER shunt of at least
   :data:`MIN_SHUNT_BANK_MVAR`: the shunt itself made switchable in halves
   (step = half its |B|, 0..2 steps of its own kind: capacitor for B > 0,
   reactor for B < 0), starting at the full shunt.  The bank replaces the
   shunt (:func:`~voltzone.control.devices.absorb_shunts`), so the grid starts
   in the case's own state.  Smaller shunts (the PEGASE grids have hundreds of
   a few MVAr) stay fixed: a step below 5 MVAr is no transmission control.
2. A bank at the PQ buses with the largest voltage sensitivity dV_i/dQ_i (the
   weakest buses; one for every ten buses, at least one): step sized for about
   1 % voltage change (0.01 / S_ii pu, rounded to 5 MVAr, 5 to 100 MVAr),
   -3..+3 steps.
3. SVCs at the best-coupled generator-less PQ buses without a bank (one for
   every twenty-five buses, at least one): ranked by the column sum of dV/dQ
   (how much the bus's reactive power moves every voltage), sized for about
   2 % voltage change at their own bus (0.02 / S_ii pu, rounded to 10 MVAr,
   20 to 300 MVAr), symmetric.

The sensitivity is the fast-decoupled B'' approximation of dV/dQ at the flat
start (no power flow needed, so the placement does not depend on a load level).
Ties break by bus id, so the rule is deterministic.  ``voltzone devices --case
NAME --out FILE`` writes the result as a device file to edit and load back with
``--devices FILE``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from voltzone.control.devices import (
    Bank,
    DeviceSet,
    Svc,
    absorb_shunts,
    device_set_from_case_spec,
    load_device_file,
    validate_devices,
    with_free_q,
)
from voltzone.errors import InputError
from voltzone.grid.cases import Case
from voltzone.grid.network import BusType, Network
from voltzone.grid.sensitivity import sensitivity

MIN_SHUNT_BANK_MVAR = 10.0
"""a fixed shunt becomes a switchable bank from this |B| (MVAr at 1 pu): steps of at least 5 MVAr,
the smallest step of the placed banks"""


def default_devices(net: Network) -> DeviceSet:
    banks: dict[int, Bank] = {}
    for sh in net.shunts:
        if abs(sh.b_mvar) < MIN_SHUNT_BANK_MVAR:
            continue
        lo, hi = (0, 2) if sh.b_mvar > 0 else (-2, 0)
        banks[sh.bus] = Bank(bus=sh.bus, step_mvar=abs(sh.b_mvar) / 2, min_steps=lo, max_steps=hi,
                             initial_steps=2 if sh.b_mvar > 0 else -2, replaces_shunt=True)
    cp = sensitivity(net, method="bpp")
    diag = cp.diagonal()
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
    has_gen = {g.bus for g in net.generators}
    influence = cp.column_sums()
    svc_order = sorted((k for k in pq if int(net.bus_ids[cp.index[k]]) not in banks
                        and int(net.bus_ids[cp.index[k]]) not in has_gen),
                       key=lambda k: (-influence[k], int(cp.index[k])))
    svcs = []
    for k in svc_order[:max(1, net.n_bus // 25)]:
        size = float(np.clip(10.0 * round(0.02 / diag[k] * net.base_mva / 10.0), 20.0, 300.0))
        svcs.append(Svc(bus=int(net.bus_ids[cp.index[k]]), min_mvar=-size, max_mvar=size))
    svcs.sort(key=lambda sv: sv.bus)
    return DeviceSet(name="default", s_base_mva=net.base_mva, banks=ordered, svcs=tuple(svcs))


def case_device_set(case: Case, name: str | None = None) -> DeviceSet:
    """A device set named in the case file (default: the first one), or a device file path."""
    sets = case.data.get("devices", {})
    if name is None:
        if not sets:
            return validate_devices(default_devices(case.network), case.network, f"{case.name}:default devices")
        name = next(iter(sets))
    if name in sets:
        return device_set_from_case_spec(sets[name], case.network, name, f"{case.name}:devices")
    if Path(name).suffix in (".json", ".toml"):
        return load_device_file(name, case.network)
    known = ", ".join(sets) or "none"
    raise InputError("--devices", "devices", name, f"unknown device set (case sets: {known}; or a .json/.toml file)")


def controlled_case(case: Case, devices: str | None = None, *, no_svc: bool = False,
                    free_q: bool | None = None) -> tuple[Case, DeviceSet]:
    """The case as the controllers see it, and its device set: the one transformation every process
    (orchestrator, agents, tools) applies, so all of them hold the same grid.

    ``devices`` as :func:`case_device_set`; ``no_svc`` drops the SVCs; banks that replace a fixed
    shunt take it out of the network; ``free_q`` (default: not for the study's own cases, see
    :attr:`Case.study_model`) makes the generators' voltage set points decisions within their
    reactive limits (:func:`~voltzone.control.devices.with_free_q`).
    """
    from dataclasses import replace

    devs = case_device_set(case, devices)
    if no_svc:
        devs = devs.without_svcs()
    net = absorb_shunts(case.network, devs, f"{case.name}:devices")
    if (not case.study_model) if free_q is None else free_q:
        net, devs = with_free_q(net, devs)
    return (case if net is case.network else replace(case, network=net)), devs
