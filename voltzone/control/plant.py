"""The plant: an independent AC power flow of the whole grid with the decided device settings.

Every KPI uses the plant's voltages, never the optimiser's.  Banks are constant
reactive injections of their coupled steps (the study's device model, which
the optimiser uses too).  SVCs are what they are in a real grid: voltage
regulators.  A decision gives each SVC a voltage set point (an optimiser
passes its own voltage at the SVC bus; the rule controller a fixed one), and
the SVC holds it while its output stays within limits, else it sits at the
violated limit.  Where the optimiser's point is the physical operating point
the plant reproduces it, SVC outputs included.  Free-P buses take the
optimiser's dispatch when it made one (the reference bus closes the balance),
otherwise they share the balance by participation (the study's buses 9 and 16:
equal shares).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from voltzone.control.controllers import Decision
from voltzone.control.devices import DeviceSet
from voltzone.errors import PowerFlowError
from voltzone.grid.network import BusType, Network
from voltzone.grid.powerflow import PowerFlowResult, run_pf


@dataclass(frozen=True)
class PlantResult:
    pf: PowerFlowResult
    svc_mvar: np.ndarray
    """SVC outputs in the plant (= the decision, unless the SVCs regulate their voltage)"""


def _injections(
    net: Network, p_mw: np.ndarray, q_mvar: np.ndarray, devices: DeviceSet, steps: np.ndarray, svc: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    idx = net.bus_index
    q = q_mvar + devices.bank_mvar(steps, net.n_bus, idx) + devices.svc_mvar_by_bus(svc, net.n_bus, idx)
    return p_mw.copy(), q


def plant_flow(
    net: Network,
    p_mw: np.ndarray,
    q_mvar: np.ndarray,
    devices: DeviceSet,
    steps: np.ndarray,
    svc_mvar: np.ndarray,
    p_free_mw: dict[int, float] | None = None,
    svc_setpoint_pu: np.ndarray | None = None,
    v0: np.ndarray | None = None,
) -> PlantResult:
    """Run the plant flow; raises :class:`PowerFlowError` when it has no solution.

    With ``svc_setpoint_pu`` (per SVC) the SVCs regulate their bus voltage;
    without, they inject ``svc_mvar`` as a fixed output.  ``v0`` (complex pu per bus): where the
    grid is now (the last plant flow's voltages), Newton's first start; then the case's stored
    voltages and a DC start (:func:`~voltzone.grid.powerflow.run_pf`).
    """
    regulate_svcs = svc_setpoint_pu is not None and len(devices.svcs) > 0
    p, q = _injections(net, p_mw, q_mvar, devices, steps, np.zeros(len(devices.svcs)) if regulate_svcs else svc_mvar)
    distributed = p_free_mw is None
    if p_free_mw is not None:
        ref = net.buses[net.ref_index].id
        for bus, val in p_free_mw.items():
            if bus != ref:
                p[net.bus_index[bus]] = val
    if not regulate_svcs:
        res = _flow(net, p, q, distributed and bool(net.free_p_mask.any()), v0)
        return PlantResult(res, np.asarray(svc_mvar, dtype=float).copy())
    return _regulated(net, p, q, devices, np.asarray(svc_setpoint_pu, dtype=float), distributed, v0)


def _flow(net: Network, p: np.ndarray, q: np.ndarray, distributed: bool, v0: np.ndarray | None) -> PowerFlowResult:
    """The power flow from ``v0``, else from the stored and the DC starts."""
    if v0 is not None:
        try:
            return run_pf(net, p, q, distributed_slack=distributed, v0=v0, dc_fallback=False)
        except PowerFlowError:
            pass
    return run_pf(net, p, q, distributed_slack=distributed)


def _regulated(
    net: Network, p: np.ndarray, q: np.ndarray, devices: DeviceSet, vset: np.ndarray, distributed: bool,
    v0: np.ndarray | None,
) -> PlantResult:
    """SVCs as voltage regulators: PV at ``vset`` while within limits, PQ at the violated limit otherwise."""
    idx = net.bus_index
    at_limit: dict[int, float] = {}  # svc position -> MVAr held at a limit
    for _ in range(2 * len(devices.svcs) + 2):
        buses = list(net.buses)
        qq = q.copy()
        for k, s in enumerate(devices.svcs):
            i = idx[s.bus]
            if k in at_limit:
                qq[i] += at_limit[k]
            elif buses[i].type == BusType.PQ:
                buses[i] = replace(buses[i], type=BusType.PV, vm_pu=float(vset[k]))
        reg_net = replace(net, buses=tuple(buses))
        res = _flow(reg_net, p, qq, distributed and bool(net.free_p_mask.any()), v0)
        v0 = res.voltage  # the next pass starts here
        out = np.zeros(len(devices.svcs))
        changed = False
        for k, s in enumerate(devices.svcs):
            i = idx[s.bus]
            if k in at_limit:
                out[k] = at_limit[k]
                continue
            if net.buses[i].type != BusType.PQ:
                continue  # a generator already holds this bus
            need = res.q_mvar[i] - q[i]
            if need > s.max_mvar or need < s.min_mvar:
                at_limit[k] = float(np.clip(need, s.min_mvar, s.max_mvar))
                changed = True
            out[k] = need
        if not changed:
            final = replace(res, network=net)
            return PlantResult(final, out)
    raise PowerFlowError(f"{net.name}: SVC regulation did not settle")


def verify(
    net: Network, p_mw: np.ndarray, q_mvar: np.ndarray, devices: DeviceSet, decision: Decision,
    v0: np.ndarray | None = None,
) -> PlantResult:
    """The plant flow of ``decision``, from ``v0`` where the grid is now (see :func:`plant_flow`)."""
    return plant_flow(
        net, p_mw, q_mvar, devices, decision.bank_steps, decision.svc_mvar, decision.p_free_mw,
        decision.svc_setpoint_pu, v0,
    )
