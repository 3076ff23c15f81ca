"""Why each switching and SVC move of a step was made, measured in the plant (``voltzone explain``).

For every device the decision moved, the plant flow is run again with that one device held where
the previous step left it (everything else as decided), and for a bank with each other step
within one of the chosen and the previous one.  Against the decision:

* ``band``: the buses that are in the band with the move and out of it without (it brought them
  back into the band or kept them there), with their voltage without the move (kV);
* ``saved``: the whole objective without the move minus with it (positive: the move pays), and
  ``saved_by`` term (band, switching, compensation, svc, losses, flatness);
* ``next_best``: the cheapest alternative setting and how much more it costs (negative where the
  alternative was better: a rule controller's move, or a zone's that did not see the whole grid).

An SVC regulating its voltage counts as moved where its set point did (holding it means the
voltage it held before the step); an output that changes at the same set point is the plant's
regulation.  An SVC of fixed output counts as moved where its output did.

The counterfactuals are plant flows, whatever controller decided, so a rule controller's moves
are explained as an optimiser's are.  A step's bank switchings are explained first (largest first),
then its largest SVC moves, at most :data:`MAX_MOVES` in all; ``explained_moves`` says how many of
how many.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from voltzone.control.controllers import Decision, StepInput
from voltzone.control.devices import DeviceSet
from voltzone.control.formulation import objective_terms
from voltzone.control.options import Weights
from voltzone.control.plant import verify
from voltzone.errors import InputError, PowerFlowError
from voltzone.grid.network import Network, band_excess

MAX_MOVES = 64
"""moves explained per step at most: every move of a grid with up to this many devices (each costs
one to three plant flows)"""
SVC_MOVE_MVAR = 1.0
"""an SVC output change below this is no move"""
SETPOINT_MOVE_PU = 1e-4
"""an SVC whose set point moved less is following it (the plant's regulation), not moved"""
BAND_TOL_PU = 1e-5


@dataclass(frozen=True)
class _Plant:
    terms: dict[str, float]
    """the whole objective's terms (:func:`~voltzone.control.formulation.objective_terms`)"""
    out_of_band: np.ndarray
    """bool per bus"""
    v_kv: np.ndarray
    voltage: np.ndarray
    """complex bus voltages (pu)"""

    @property
    def objective(self) -> float:
        return sum(self.terms.values())


class Explainer:
    """The plant evaluations of one step's decision and its one-device alternatives."""

    def __init__(self, net: Network, devices: DeviceSet, weights: Weights, inp: StepInput, decision: Decision,
                 start: np.ndarray | None) -> None:
        self.net, self.devices, self.weights, self.inp, self.start = net, devices, weights, inp, start
        self.decision = decision
        self.setpoints = decision.svc_setpoint_pu
        """None: the SVCs inject fixed outputs (the decision's); else they regulate to these (pu)"""
        here = np.ones(len(devices.svcs)) if start is None else np.abs(start[[net.bus_index[s.bus]
                                                                                for s in devices.svcs]])
        self.prev_setpoints = inp.prev_svc_setpoint_pu if inp.prev_svc_setpoint_pu is not None else here
        """where each SVC held its voltage before the step (its set point, or the voltage it found)"""

    def svc_moved(self, j: int, svc_mvar: np.ndarray) -> bool:
        if abs(svc_mvar[j] - self.inp.prev_svc_mvar[j]) < SVC_MOVE_MVAR:
            return False
        return self.setpoints is None or abs(self.setpoints[j] - self.prev_setpoints[j]) >= SETPOINT_MOVE_PU

    def svc_held(self, j: int, svc_mvar: np.ndarray) -> _Plant | None:
        """The plant with SVC ``j`` where it was: its output (fixed outputs) or its voltage (regulated)."""
        q = svc_mvar.copy()
        q[j] = self.inp.prev_svc_mvar[j]
        setp = None
        if self.setpoints is not None:
            setp = self.setpoints.copy()
            setp[j] = self.prev_setpoints[j]
        return self.evaluate(self.decision.bank_steps, q, setp)

    def evaluate(self, steps: np.ndarray, svc_mvar: np.ndarray, setpoints: np.ndarray | None) -> _Plant | None:
        d = replace(self.decision, bank_steps=steps, svc_mvar=svc_mvar, svc_setpoint_pu=setpoints)
        try:
            plant = verify(self.net, self.inp.p_mw, self.inp.q_mvar, self.devices, d, self.start)
        except PowerFlowError:
            return None
        pf, net = plant.pf, self.net
        terms = objective_terms(self.weights, self.devices, pf.vm_pu, net.vmin_pu, net.vmax_pu, steps,
                                self.inp.prev_steps, plant.svc_mvar, self.inp.step == 0,
                                injection_sum_pu=float(pf.p_mw.sum()) / net.base_mva)
        return _Plant(terms, band_excess(pf.vm_pu, net.vmin_pu, net.vmax_pu) > BAND_TOL_PU, pf.v_kv, pf.voltage)

    def bank_alternatives(self, i: int) -> list[int]:
        """Steps of bank ``i`` to compare with the chosen one: the previous one (holding it), one step
        further than chosen, and one step short of it where that is not the previous one."""
        bank, chosen, prev = self.devices.banks[i], int(self.decision.bank_steps[i]), int(self.inp.prev_steps[i])
        way = 1 if chosen > prev else -1
        near = {prev, chosen + way, chosen - way}
        return sorted(s for s in near if bank.min_steps <= s <= bank.max_steps and s != chosen)


def _entry(kind: str, bus: int, was: float, now: float, base: _Plant, held: _Plant | None,
           alternatives: list[tuple[float, _Plant | None]], net: Network) -> dict:
    entry: dict = {"device": kind, "bus": bus, "from": was, "to": now}
    if held is None:
        entry.update(band=[], saved=None, note="without this move the plant flow has no solution")
    else:
        rescued = np.flatnonzero(held.out_of_band & ~base.out_of_band)
        entry.update(band=[{"bus": net.buses[k].id, "without_kv": round(float(held.v_kv[k]), 3)} for k in rescued],
                     saved=held.objective - base.objective,
                     saved_by={t: held.terms[t] - base.terms[t] for t in base.terms})
    costs = [(setting, p.objective - base.objective) for setting, p in alternatives if p is not None]
    if costs:
        setting, more = min(costs, key=lambda c: c[1])
        entry["next_best"] = {"to": setting, "costs_more": more}
    return entry


def explain_step(net: Network, devices: DeviceSet, weights: Weights, inp: StepInput, decision: Decision,
                 start: np.ndarray | None, svc_mvar_plant: np.ndarray) -> dict:
    """The explanations of one verified step: ``moves`` (one entry per device moved: bank switchings,
    then SVC moves, each largest first)
    and ``explained_moves`` ([explained, moved])."""
    ex = Explainer(net, devices, weights, inp, decision, start)
    steps, svc = decision.bank_steps, np.asarray(svc_mvar_plant, dtype=float)
    base = ex.evaluate(steps, svc, ex.setpoints)
    if base is None:
        return {"moves": [], "explained_moves": [0, 0]}
    ex.start = base.voltage  # one device away from the decision: its flow is the nearest start
    moved = [("bank", i, abs(float(steps[i] - inp.prev_steps[i])) * devices.banks[i].step_mvar)
             for i in range(len(steps)) if steps[i] != inp.prev_steps[i]]
    moved += [("svc", j, abs(float(svc[j] - inp.prev_svc_mvar[j]))) for j in range(len(svc)) if ex.svc_moved(j, svc)]
    out = []
    for kind, i, _ in explanation_order(moved)[:MAX_MOVES]:
        if kind == "bank":
            trial = steps.copy()
            alts = []
            for s in ex.bank_alternatives(i):
                trial[i] = s
                alts.append((s, ex.evaluate(trial.copy(), svc, ex.setpoints)))
            held = dict(alts).get(int(inp.prev_steps[i]))
            out.append(_entry("bank", devices.banks[i].bus, int(inp.prev_steps[i]), int(steps[i]), base, held,
                              [a for a in alts if a[0] != int(inp.prev_steps[i])] or alts, net))
        else:
            entry = _entry("svc", devices.svcs[i].bus, round(float(inp.prev_svc_mvar[i]), 3),
                           round(float(svc[i]), 3), base, ex.svc_held(i, svc), [], net)
            if ex.setpoints is not None:
                entry["setpoint_pu"] = [round(float(ex.prev_setpoints[i]), 5), round(float(ex.setpoints[i]), 5)]
            out.append(entry)
    return {"moves": out, "explained_moves": [len(out), len(moved)]}


def explanation_order(moved: list[tuple[str, int, float]]) -> list[tuple[str, int, float]]:
    """Moves (kind, index, size in MVAr) in the order they are explained: every bank switching first,
    then the SVC moves, each largest first (on a large grid the SVCs' many small moves would
    otherwise fill :data:`MAX_MOVES` before a switching an operator asks about)."""
    return sorted(moved, key=lambda m: (m[0] != "bank", -m[2]))


def describe(record: dict) -> list[str]:
    """A step record's explanations as text lines (``voltzone explain``)."""
    ex = record.get("explanations")
    if not ex:
        return ["  no explanation recorded (the plant flow failed, or the run predates explanations)"]
    if not ex["moves"]:
        return ["  nothing switched, no SVC moved"]
    lines = []
    for m in ex["moves"]:
        what = (f"bank at bus {m['bus']}: step {m['from']} -> {m['to']}" if m["device"] == "bank"
                else f"SVC at bus {m['bus']}: {m['from']:+.1f} -> {m['to']:+.1f} MVAr")
        if "setpoint_pu" in m:
            what += f" (set point {m['setpoint_pu'][0]:.4f} -> {m['setpoint_pu'][1]:.4f} pu)"
        if m.get("saved") is None:
            lines.append(f"  {what}: {m.get('note', '')}")
            continue
        band = ", ".join(f"{b['bus']} ({b['without_kv']:.1f} kV without)" for b in m["band"])
        why = f"keeps buses {band} in the band" if band else "no bus leaves the band without it"
        terms = sorted(m.get("saved_by", {}).items(), key=lambda t: -abs(t[1]))
        by = ", ".join(f"{name} {v:+.3f}" for name, v in terms if abs(v) >= 5e-4)
        lines.append(f"  {what}: {why}; saves {m['saved']:.3f} against holding it" + (f" ({by})" if by else ""))
        if "next_best" in m:
            nb, label = m["next_best"], "step " if m["device"] == "bank" else ""
            more = nb["costs_more"]
            lines.append(f"      next best: {label}{nb['to']}, " + (f"costs {more:.3f} more" if more >= 0 else
                                                                 f"would have cost {-more:.3f} less"))
    done, total = ex["explained_moves"]
    if done < total:
        lines.append(f"  ({done} of {total} moves explained: the bank switchings first, then the largest SVC moves)")
    return lines


def _summary_steps(path: Path) -> list[dict]:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        steps = doc["steps"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(str(path), "steps", "?", f"not a voltzone summary ({exc})") from None
    if not isinstance(steps, list):
        raise InputError(str(path), "steps", type(steps).__name__, "expected a list of step records")
    return steps


def load_runs(path: str | Path) -> dict[str, list[dict]]:
    """The step records of a run folder, a compare folder (one run per method) or a decision log,
    by run name."""
    from voltzone.orchestrator.decision_log import DecisionLog
    from voltzone.outputs import output_kind

    p = Path(path)
    if p.is_file():
        return {p.name: [e["record"] for e in DecisionLog(p, repair=False).entries]}
    kind = output_kind(p) if p.is_dir() else None
    if kind == "run":
        return {p.name: _summary_steps(p / "summary.json")}
    if kind == "compare":
        runs = {d.name: _summary_steps(d / "summary.json") for d in sorted(p.iterdir())
                if (d / "summary.json").is_file()}
        if runs:
            return runs
    raise InputError("explain", "DIR", str(path), "not a voltzone run folder, compare folder or decision log")


def explain_text(path: str | Path, step: int, method: str | None = None) -> list[str]:
    """``voltzone explain``: the explanations of step ``step`` (1-based) of every run at ``path``
    (or of ``method``'s)."""
    runs = load_runs(path)
    if method is not None:
        if method not in runs:
            raise InputError("--method", "method", method, f"runs here: {', '.join(runs)}")
        runs = {method: runs[method]}
    lines = []
    for name, records in runs.items():
        if not 1 <= step <= len(records):
            raise InputError("--step", "step", step, f"{name} has steps 1 to {len(records)}")
        r = records[step - 1]
        lines.append(f"{name}, step {step}: {r.get('status')}, {r.get('switches')} switchings, objective at the "
                     f"plant {r.get('grid_objective') or float('nan'):.4f}, largest violation "
                     f"{r.get('max_violation_kv') or 0.0:.3f} kV")
        lines += describe(r)
    return lines


__all__ = ["explain_step", "describe", "explain_text", "load_runs", "MAX_MOVES"]
