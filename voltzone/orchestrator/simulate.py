"""Time-stepped simulation: scenario -> controller -> plant power flow -> step record."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from voltzone import interrupts
from voltzone.control.controllers import Controller, Decision, StepInput
from voltzone.control.devices import DeviceSet
from voltzone.control.formulation import study_objective
from voltzone.control.options import Weights
from voltzone.control.plant import plant_flow, verify
from voltzone.control.status import Status
from voltzone.errors import PowerFlowError
from voltzone.grid.network import Network, band_excess
from voltzone.orchestrator.explain import explain_step

VIOLATION_THRESHOLDS_KV = (0.1, 0.05, 0.01)
PLANT_FAILED = "plant-failed"
"""the status of a step whose decision the plant flow could not solve (the grid collapsed); the
controller's own status is kept in ``extra["controller_status"]``"""


@dataclass
class StepRecord:
    """One step as the plant saw it.  Per-bus maps are keyed by bus id (as strings in JSON)."""

    step: int
    status: str
    objective: float | None
    study_objective: float | None
    seconds: float
    overhead_seconds: float
    nodes: int | None
    bound: float | None
    switches: int
    bank_steps: dict[int, int]
    svc_mvar: dict[int, float]
    plant_v_kv: dict[int, float]
    max_violation_kv: float
    losses_mw: float | None
    max_opt_plant_dv_pu: float | None
    """largest |V optimiser - V plant| over the buses (pu)"""
    max_svc_dev_mvar: float | None
    """largest |Q_svc decided - Q_svc in the plant| (MVAr): the SVCs regulate voltage in the plant"""
    plant_ok: bool
    message: str = ""
    grid_objective: float | None = None
    """the whole objective evaluated at the plant's state: comparable across controllers"""
    stop_reason: str | None = None
    """why the zone agents stopped (a :class:`~voltzone.control.status.StopReason`); None: one controller"""
    extra: dict = field(default_factory=dict)
    explanations: dict | None = None
    """why each device moved, measured in the plant (:func:`voltzone.orchestrator.explain.explain_step`);
    worked out when first asked for (:meth:`explained`, and whenever the record is written)"""
    plant_voltage: np.ndarray | None = field(default=None, repr=False, compare=False)
    explain_later: Callable[[], dict] | None = field(default=None, repr=False, compare=False)
    """the plant's complex bus voltages (pu), where the next step's plant flow starts; not written"""

    def explained(self) -> dict | None:
        """:attr:`explanations`, worked out now if they were left for later."""
        if self.explanations is None and self.explain_later is not None:
            self.explanations, self.explain_later = self.explain_later(), None
        return self.explanations

    def to_json(self) -> dict:
        self.explained()
        d = asdict(self)
        d.pop("plant_voltage")
        d.pop("explain_later")
        for key in ("bank_steps", "svc_mvar", "plant_v_kv"):
            d[key] = {str(k): v for k, v in d[key].items()}
        return d


def violation_kv(net: Network, vm_pu: np.ndarray) -> np.ndarray:
    """Distance outside the band per bus (kV, 0 inside)."""
    return band_excess(vm_pu, net.vmin_pu, net.vmax_pu) * net.base_kv


class Progress:
    """One line per step on stderr (rewritten in place on a terminal): step, status, time, ETA."""

    def __init__(self, total: int, label: str, enabled: bool = True) -> None:
        self.total, self.label, self.enabled = total, label, enabled
        self.start = time.perf_counter()
        self.tty = sys.stderr.isatty()

    def update(self, done: int, note: str) -> None:
        if not self.enabled:
            return
        elapsed = time.perf_counter() - self.start
        eta = elapsed / done * (self.total - done) if done else 0.0
        line = f"{self.label}: step {done}/{self.total}  {note}  elapsed {elapsed:.1f} s  ETA {eta:.1f} s"
        if self.tty:
            end = "\n" if done == self.total else ""
            sys.stderr.write("\r" + line.ljust(100) + end)
        else:
            sys.stderr.write(line + "\n")
        sys.stderr.flush()


def plant_voltmeter(net: Network, devices: DeviceSet, p_mw: np.ndarray, q_mvar: np.ndarray,
                    start: np.ndarray | None = None):
    """The plant's bus voltages (pu) for given bank steps and SVC set points, at this step's loads;
    each flow starts from ``start`` (complex pu), then from the last measurement's voltages."""
    idle = np.zeros(len(devices.svcs))
    last = [start]

    def measure(steps: np.ndarray, setpoints: np.ndarray | None) -> np.ndarray:
        pf = plant_flow(net, p_mw, q_mvar, devices, steps, idle, None, setpoints, last[0]).pf
        last[0] = pf.voltage
        return pf.vm_pu

    return measure


def present_voltage(net: Network, devices: DeviceSet, inp: StepInput) -> np.ndarray | None:
    """The plant's complex bus voltages (pu) before the step's decision: its loads with the devices
    as the previous step left them; None where that flow has no solution."""
    try:
        pf = plant_flow(net, inp.p_mw, inp.q_mvar, devices, inp.prev_steps, inp.prev_svc_mvar, None,
                        inp.prev_svc_setpoint_pu).pf
    except PowerFlowError:
        return None
    return pf.voltage


def record_step(
    net: Network,
    devices: DeviceSet,
    weights: Weights,
    inp: StepInput,
    decision: Decision,
    start: np.ndarray | None = None,
) -> StepRecord:
    """Verify ``decision`` in the plant and turn it into a step record.  ``start``: the plant's
    voltages now (complex pu), where its flow starts (:func:`~voltzone.control.plant.plant_flow`)."""
    banks = [b.bus for b in devices.banks]
    svcs = [s.bus for s in devices.svcs]
    switches = int(np.abs(decision.bank_steps - inp.prev_steps).sum())
    start = present_voltage(net, devices, inp) if start is None else start
    try:
        plant = verify(net, inp.p_mw, inp.q_mvar, devices, decision, start)
    except PowerFlowError as exc:
        extra = {**(decision.extra or {}), "controller_status": str(decision.status)}
        return StepRecord(
            step=inp.step, status=PLANT_FAILED, objective=decision.objective, study_objective=None,
            seconds=decision.seconds, overhead_seconds=decision.overhead_seconds, nodes=decision.nodes,
            bound=decision.bound, switches=switches,
            bank_steps=dict(zip(banks, decision.bank_steps.tolist(), strict=True)),
            svc_mvar=dict(zip(svcs, decision.svc_mvar.tolist(), strict=True)),
            plant_v_kv={}, max_violation_kv=float("inf"), losses_mw=None, max_opt_plant_dv_pu=None,
            max_svc_dev_mvar=None, plant_ok=False, message=f"{decision.message}; plant: {exc}".strip("; "),
            stop_reason=extra.get("stop_reason"), extra=extra,
        )
    pf = plant.pf
    dv = None
    if decision.predicted_vm:
        dv = max(abs(decision.predicted_vm[b.id] - pf.vm_pu[i]) for i, b in enumerate(net.buses)
                 if b.id in decision.predicted_vm)
    args = (weights, devices, pf.vm_pu, net.vmin_pu, net.vmax_pu, decision.bank_steps, inp.prev_steps,
            plant.svc_mvar, inp.step == 0)
    study = study_objective(*args)
    whole = study_objective(*args, injection_sum_pu=float(pf.p_mw.sum()) / net.base_mva)
    return StepRecord(
        step=inp.step,
        status=str(decision.status),
        objective=decision.objective,
        study_objective=study,
        seconds=decision.seconds,
        overhead_seconds=decision.overhead_seconds,
        nodes=decision.nodes,
        bound=decision.bound,
        switches=switches,
        bank_steps=dict(zip(banks, decision.bank_steps.tolist(), strict=True)),
        svc_mvar=dict(zip(svcs, plant.svc_mvar.tolist(), strict=True)),
        plant_v_kv={b.id: float(pf.v_kv[i]) for i, b in enumerate(net.buses)},
        max_violation_kv=float(violation_kv(net, pf.vm_pu).max()),
        losses_mw=pf.losses_mw,
        max_opt_plant_dv_pu=dv,
        max_svc_dev_mvar=float(np.max(np.abs(plant.svc_mvar - decision.svc_mvar), initial=0.0))
        if decision.predicted_vm else None,
        plant_ok=True,
        message=decision.message,
        grid_objective=whole,
        stop_reason=(decision.extra or {}).get("stop_reason"),
        extra=dict(decision.extra or {}),
        explain_later=lambda: explain_step(net, devices, weights, inp, decision, start, plant.svc_mvar),
        plant_voltage=pf.voltage,
    )


@dataclass(frozen=True)
class PlantState:
    """What a step starts from: the devices as the previous step left them in the plant."""

    steps: np.ndarray
    """every bank's steps"""
    svc_mvar: np.ndarray
    """every SVC's output (MVAr), as the plant gave it"""
    setpoints: np.ndarray | None
    """the SVCs' voltage set points (pu); None: idle"""
    voltage: np.ndarray | None = None
    """the plant's complex bus voltages (pu) after the previous step; None: not known"""

    @classmethod
    def initial(cls, devices: DeviceSet) -> PlantState:
        return cls(devices.initial_steps(), np.zeros(len(devices.svcs)), devices.initial_setpoints())

    def step_input(self, k: int, net: Network, devices: DeviceSet, p: np.ndarray, q: np.ndarray) -> StepInput:
        """Step ``k`` (0-based) with loads ``p``, ``q`` from this state, measured on ``net``."""
        return StepInput(step=k, p_mw=p, q_mvar=q, prev_steps=self.steps, prev_svc_mvar=self.svc_mvar,
                         prev_svc_setpoint_pu=self.setpoints, measure=plant_voltmeter(net, devices, p, q, self.voltage))

    @staticmethod
    def after(decision: Decision, rec: StepRecord, devices: DeviceSet) -> PlantState:
        """The state a decision leaves (the SVCs' outputs from the plant, or as decided where it failed)."""
        svc = np.array([rec.svc_mvar[s.bus] for s in devices.svcs]) if rec.plant_ok else decision.svc_mvar
        return PlantState(decision.bank_steps.copy(), svc, decision.svc_setpoint_pu, rec.plant_voltage)


def simulate(
    net: Network,
    devices: DeviceSet,
    weights: Weights,
    controller: Controller,
    injections: Sequence[tuple[np.ndarray, np.ndarray]],
    progress: bool = True,
    on_step: Callable[[StepRecord], None] | None = None,
) -> list[StepRecord]:
    """Run ``controller`` over the steps; every decision is verified by the plant flow."""
    state = PlantState.initial(devices)
    bar = Progress(len(injections), controller.name, progress)
    records = []
    for k, (p, q) in enumerate(injections):
        interrupts.check()  # a Ctrl-C that a finaliser could only report stops the run here
        inp = state.step_input(k, net, devices, p, q)
        decision = controller.decide(inp)
        rec = record_step(net, devices, weights, inp, decision, state.voltage)
        records.append(rec)
        if on_step:
            on_step(rec)
        state = PlantState.after(decision, rec, devices)
        bar.update(k + 1, f"{rec.status:<11} {rec.seconds:6.2f} s")
    return records


def side_by_side(
    net: Network,
    devices: DeviceSet,
    weights: Weights,
    reference: Controller,
    others: Sequence[Controller],
    injections: Sequence[tuple[np.ndarray, np.ndarray]],
    progress: bool = True,
) -> list[list[StepRecord]]:
    """Every controller decides every step from the same state: the one ``reference``'s decisions
    lead to.  Per-step objectives are then those of one problem (in :func:`simulate` each
    controller's own earlier decisions set its next starting state).  Returns the records of the
    reference, then of each other controller; every decision is verified by the plant flow."""
    state = PlantState.initial(devices)
    bar = Progress(len(injections), f"{reference.name} side by side", progress)
    out: list[list[StepRecord]] = [[] for _ in range(1 + len(others))]
    for k, (p, q) in enumerate(injections):
        interrupts.check()
        inp = state.step_input(k, net, devices, p, q)
        ref = reference.decide(inp)
        rec = record_step(net, devices, weights, inp, ref, state.voltage)
        out[0].append(rec)
        for records, ctrl in zip(out[1:], others, strict=True):
            records.append(record_step(net, devices, weights, inp, ctrl.decide(inp), state.voltage))
        state = PlantState.after(ref, rec, devices)
        bar.update(k + 1, f"{rec.status:<11} {rec.seconds:6.2f} s")
    return out


def totals(records: Sequence[StepRecord]) -> dict:
    """Totals over a run (violation counts need the network: see :func:`summarize`).  Sums of plant
    quantities (objectives, losses, SVC use) are None where a step's plant flow failed: leaving the
    collapsed step out would make a collapsing run look cheapest."""
    ok = [r for r in records if r.plant_ok]
    statuses: dict[str, int] = {}
    stops: dict[str, int] = {}
    for r in records:
        statuses[r.status] = statuses.get(r.status, 0) + 1
        if r.stop_reason is not None:
            stops[r.stop_reason] = stops.get(r.stop_reason, 0) + 1
    seconds = [r.seconds + r.overhead_seconds for r in records]
    whole = len(ok) == len(records)  # a sum over the plant's steps means nothing once one has collapsed
    objs = [r.objective for r in records]
    out = {
        "steps": len(records),
        "plant_failures": len(records) - len(ok),
        "objective": float(sum(objs)) if objs and None not in objs else None,
        "study_objective": float(sum(r.study_objective for r in ok)) if whole else None,
        "grid_objective": float(sum(r.grid_objective for r in ok)) if whole else None,
        "switches": int(sum(r.switches for r in records)),
        "svc_mvar_abs": float(sum(sum(abs(v) for v in r.svc_mvar.values()) for r in ok)) if whole else None,
        "losses_mw": float(sum(r.losses_mw for r in ok)) if whole else None,
        "max_violation_kv": float(max((r.max_violation_kv for r in records), default=0.0)),
        "max_opt_plant_dv_pu": max((r.max_opt_plant_dv_pu for r in ok if r.max_opt_plant_dv_pu is not None),
                                   default=None),
        "max_svc_dev_mvar": max((r.max_svc_dev_mvar for r in ok if r.max_svc_dev_mvar is not None), default=None),
        "seconds_total": float(sum(seconds)),
        "seconds_median": float(np.median(seconds)) if seconds else 0.0,
        "solver_seconds": float(sum(r.seconds for r in records)),
        "overhead_seconds": float(sum(r.overhead_seconds for r in records)),
        "statuses": statuses,
        "stop_reasons": stops,
        "gap_to_bound_pct_max": _largest_gap(records),
    }
    return out


def _largest_gap(records: Sequence[StepRecord]) -> float | None:
    """The largest gap (% of the decision's objective) between a step's objective and its bound (the
    relaxation's objective of the descent path, BONMIN's dual bound of the tree); None without bounds."""
    from voltzone.control.descent import relaxation_gap_pct

    gaps = [relaxation_gap_pct(r.objective, r.bound) for r in records
            if r.bound is not None and r.objective is not None]
    return float(max(gaps)) if gaps else None


def count_violations(net: Network, records: Sequence[StepRecord]) -> dict[str, int]:
    """Bus-steps whose plant voltage is outside the band by more than each threshold (kV)."""
    counts = {f"violations_above_{t}_kv": 0 for t in VIOLATION_THRESHOLDS_KV}
    for r in records:
        if not r.plant_ok:
            for t in VIOLATION_THRESHOLDS_KV:
                counts[f"violations_above_{t}_kv"] += net.n_bus  # a collapsed step violates everywhere
            continue
        v = np.array([r.plant_v_kv[b.id] for b in net.buses])
        d = net.band_excess_kv(v)
        for t in VIOLATION_THRESHOLDS_KV:
            counts[f"violations_above_{t}_kv"] += int(np.sum(d > t))
    return counts


def summarize(net: Network, records: Sequence[StepRecord]) -> dict:
    out = totals(records)
    out.update(count_violations(net, records))
    return out


__all__ = ["StepRecord", "simulate", "summarize", "Status"]
