"""Controllers on one interface: ``decide(StepInput) -> Decision``.

* :class:`OptimalController` - the MINLP (``bonmin`` or ``scip``) over the whole grid or a zone.
* :class:`RelaxRoundController` - continuous relaxation, steps rounded, continuous part re-solved.
* :class:`RuleController` - the operator-style automatic switcher, acting on measured voltages.
* :class:`NoneController` - nothing switched, SVCs idle.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np

from voltzone.control import formulation as F
from voltzone.control.backends import SolveResult, prepare_solvers, solve
from voltzone.control.devices import DeviceSet
from voltzone.control.options import SolverOptions, Weights
from voltzone.control.status import Status
from voltzone.errors import PowerFlowError
from voltzone.grid.network import Network

Measure = Callable[[np.ndarray, np.ndarray | None], np.ndarray]
"""(bank steps, SVC voltage set points) -> measured bus voltages (pu) of the current step, from the plant"""


@dataclass(frozen=True)
class StepInput:
    step: int
    """0-based step number; step 0 uses the first-step switching weight and time limit"""
    p_mw: np.ndarray
    """scheduled net real injection per bus (free-P buses: 0)"""
    q_mvar: np.ndarray
    """scheduled net reactive injection per bus, without the controlled devices"""
    prev_steps: np.ndarray
    """bank steps in service before this step, per bank"""
    prev_svc_mvar: np.ndarray
    """SVC output before this step, per SVC"""
    prev_svc_setpoint_pu: np.ndarray | None = None
    """SVC voltage set points before this step, per SVC"""
    measure: Measure | None = None
    """the plant's voltmeter for this step's loads (used by local automatics)"""


@dataclass(frozen=True)
class Decision:
    bank_steps: np.ndarray
    svc_mvar: np.ndarray
    status: Status
    p_free_mw: dict[int, float] | None = None
    """dispatch of the free-P buses chosen by an optimiser; None lets the plant share the balance"""
    predicted_vm: dict[int, float] | None = None
    """the optimiser's voltages (pu), to compare with the plant"""
    objective: float | None = None
    bound: float | None = None
    seconds: float = 0.0
    overhead_seconds: float = 0.0
    nodes: int | None = None
    message: str = ""
    svc_setpoint_pu: np.ndarray | None = None
    """voltage set point per SVC: the SVCs regulate their bus to it in the plant, within their limits"""
    extra: dict | None = None
    """controller-specific figures for the step record (e.g. coordination rounds and messages)"""


class Controller(Protocol):
    name: str

    def decide(self, inp: StepInput) -> Decision: ...


HARD_SLACK = 1e-7
"""the relaxation's summed stability slack (pu/pu) below which the tree runs on the hard block"""


class Bounding(NamedTuple):
    """What the tree path knows before BONMIN starts (:meth:`CentralizedController._upper_bound`)."""

    upper: float | None
    """the best bounding point's objective"""
    incumbent: F.ModelSnapshot | None
    seconds: float
    relaxed: float | None
    """the continuous relaxation's objective"""
    hard: bool
    """the relaxation needs no stability slack: the tree runs on the hard block"""


@contextlib.contextmanager
def deciding_with(ctrl: OptimalController, options: SolverOptions) -> Iterator[OptimalController]:
    """``ctrl`` with ``options`` (e.g. its time limits cut for one step) for the block, its own after."""
    own, ctrl.options = ctrl.options, options
    try:
        yield ctrl
    finally:
        ctrl.options = own


def hold_decision(inp: StepInput, status: Status, message: str, result: SolveResult | None = None) -> Decision:
    """The safe fallback: keep the previous steps and SVC outputs."""
    return Decision(
        bank_steps=inp.prev_steps.copy(),
        svc_mvar=inp.prev_svc_mvar.copy(),
        svc_setpoint_pu=None if inp.prev_svc_setpoint_pu is None else inp.prev_svc_setpoint_pu.copy(),
        status=status,
        seconds=result.seconds if result else 0.0,
        overhead_seconds=result.overhead_seconds if result else 0.0,
        message=message,
    )


PLANT_START_FROM_BUSES = 1000
"""from this many buses on, a whole-grid model's first step starts from the plant's flow
(:meth:`OptimalController.load_step`); below, from the model's own start, as the golden results"""


class OptimalController:
    """MINLP voltage control over ``scope`` (default: the whole grid).

    Per step: load the step data into the one model, find an upper bound
    (previous steps held, and the relaxation rounded, each with the
    continuous part re-solved), give it to BONMIN as a cutoff, and solve from
    the best of those points.  ``num_resolve_at_root`` applies to the cold
    first step and to a retry after a failed warm step.
    """

    def __init__(self, net: Network, devices: DeviceSet, weights: Weights, options: SolverOptions,
                 scope: F.Scope | None = None, name: str = "centralized",
                 stability_limit: float | None = F.DEFAULT_STABILITY_LIMIT, switch_envelope: bool = False,
                 prepare: bool = True) -> None:
        """``prepare``: build the solvers now (:func:`~voltzone.control.backends.prepare_solvers`); off
        for a model whose structure is still to change (a zone agent adds its consensus terms)."""
        self.name = name
        self.net = net
        self.devices = devices
        self.weights = weights
        self.options = options
        t = time.perf_counter()
        self.model = F.build_model(net, devices, weights, scope, stability_limit=stability_limit,
                                   switch_envelope=switch_envelope)
        if prepare:
            prepare_solvers(self.model, options)
        self.build_seconds = time.perf_counter() - t
        self.started = scope is not None or net.n_bus < PLANT_START_FROM_BUSES
        """the model's point is a start (a solved step, or a small grid's or a zone's own start)"""

    def load_step(self, inp: StepInput) -> None:
        """The step's data into the model; the first step of a large grid also starts from the plant's
        flow of the step with the devices as they are (flat angles and idle generators, the model's
        own start, are far from any power flow there, and Ipopt does not find its way back)."""
        F.set_step_data(self.model, inp.p_mw, inp.q_mvar, self.local_steps(inp.prev_steps), self.weights,
                        first_step=inp.step == 0)
        if self.started:
            return
        self.started = True
        from voltzone.control.plant import plant_flow

        try:
            pf = plant_flow(self.net, inp.p_mw, inp.q_mvar, self.devices, inp.prev_steps, inp.prev_svc_mvar, None,
                            inp.prev_svc_setpoint_pu).pf
        except PowerFlowError:
            return  # the model's own start
        F.start_at(self.model, pf.vm_pu, pf.va_rad, pf.p_mw / self.net.base_mva, pf.q_mvar / self.net.base_mva)

    def _upper_bound(self, inp: StepInput) -> Bounding:
        """Best of: previous steps held, relaxation rounded (each with the continuous part re-solved);
        also the relaxation's objective (the bound BONMIN's root node starts from)."""
        m, opts = self.model, self.options
        best: tuple[float | None, F.ModelSnapshot | None] = (None, None)
        spent = 0.0
        candidates = []
        if inp.step > 0:
            candidates.append(self.candidate_steps("held", inp.prev_steps))
        r = solve(m, opts, opts.time_limit_s, "ipopt")
        spent += r.seconds + r.overhead_seconds
        relaxed = r.objective if r.has_solution else None
        hard = r.has_solution and F.stability_slack(m) <= HARD_SLACK
        if r.has_solution:
            candidates.append(self.candidate_steps("rounded", inp.prev_steps))
        for steps in candidates:
            r = solve(m, opts, opts.time_limit_s, fixed_steps=steps)
            spent += r.seconds + r.overhead_seconds
            if r.has_solution and (best[0] is None or r.objective < best[0]):
                best = (r.objective, F.ModelSnapshot(m))
        return Bounding(best[0], best[1], spent, relaxed, hard)

    def candidate_steps(self, name: str, prev_steps: np.ndarray) -> np.ndarray:
        """The model's bank steps of a fixed candidate: ``held`` (the previous steps, ``prev_steps`` of
        the full device set) or ``rounded`` (the model's current, relaxed steps rounded)."""
        return self.local_steps(prev_steps) if name == "held" else self.rounded_steps()

    def rounded_steps(self) -> np.ndarray:
        """The model's current (relaxed) steps rounded into their limits."""
        m = self.model
        lo = np.array([b.min_steps for b in m.device_set.banks])
        hi = np.array([b.max_steps for b in m.device_set.banks])
        return np.clip(np.round([m.n[k].value for k in m.K]), lo, hi).astype(int)

    def local_steps(self, full_steps: np.ndarray) -> np.ndarray:
        """The model's banks' entries of a full-device-set step vector."""
        pos = self.devices.bank_position
        return np.array([full_steps[pos[b.bus]] for b in self.model.device_set.banks], dtype=int)

    def decide(self, inp: StepInput) -> Decision:
        m, opts = self.model, self.options
        self.load_step(inp)
        limit = opts.first_step_time_limit_s if inp.step == 0 else opts.time_limit_s
        ub, incumbent, ub_seconds, relaxed, hard = Bounding(None, None, 0.0, None, False)
        if opts.solver == "bonmin" and self.model.device_set.banks:
            ub, incumbent, ub_seconds, relaxed, hard = self._upper_bound(inp)
            if incumbent is not None:
                incumbent.restore()
            if incumbent is not None and relaxed is not None and inp.step > 0 and opts.within_gap(ub, relaxed):
                # the bounding point is within the gap of the relaxation: BONMIN would prune its root
                # and return it (a warm step; the cold one re-solves its root from other starts)
                res = SolveResult(Status.OPTIMAL, ub, relaxed, 0.0, 0.0, 0, opts.solver,
                                  "incumbent within the gap of the relaxation")
                return self.decision_from_model(inp, res, extra_seconds=ub_seconds + self._polish())
        run = opts
        cutoff = None
        if opts.solver == "bonmin":
            resolve = opts.num_resolve_at_root if inp.step == 0 else 0
            extra = (("bonmin.warm_start", "optimum"), *opts.extra)
            run = dataclasses.replace(opts, num_resolve_at_root=resolve, extra=extra)
            cutoff = None if ub is None else ub + opts.absolute_gap
        with F.hard_stability(m, hard):
            res = solve(m, run, limit, opts.solver, cutoff=cutoff)
        if not res.has_solution and opts.solver == "bonmin" and incumbent is None and (inp.step > 0 or hard):
            # warm start failed (or the hard block held nothing) and nothing to fall back on: retry
            # cold on the soft block, with the root resolves
            run = dataclasses.replace(run, num_resolve_at_root=opts.num_resolve_at_root)
            res = solve(m, run, limit, opts.solver)
        status, message = res.status, res.message
        if not res.has_solution and incumbent is not None:
            # BONMIN found nothing below the cutoff: the bounding point is optimal within the gap
            incumbent.restore()
            status = Status.OPTIMAL if res.status == Status.INFEASIBLE else Status.INTERRUPTED
            message = f"{res.message}; incumbent from the cutoff point"
        elif not res.has_solution:
            return hold_decision(inp, res.status, f"no solution ({res.message}): previous steps held", res)
        polish = self._polish()
        return self.decision_from_model(inp, res, status=status, message=message, extra_seconds=ub_seconds + polish)

    def decision_from_model(self, inp: StepInput, res: SolveResult, status: Status | None = None,
                            message: str | None = None, extra_seconds: float = 0.0) -> Decision:
        """The decision held in the model's variables after a successful solve."""
        m = self.model
        sol = F.extract(m, res.objective)
        return Decision(
            bank_steps=self._full_steps(sol.bank_steps, inp.prev_steps),
            svc_mvar=self._full_svc(sol.svc_mvar, inp.prev_svc_mvar),
            status=res.status if status is None else status,
            p_free_mw=sol.p_free_mw,
            predicted_vm=sol.vm_pu,
            svc_setpoint_pu=self._setpoints(sol.vm_pu, inp),
            objective=sol.objective,
            bound=res.bound,
            seconds=res.seconds + extra_seconds,
            overhead_seconds=res.overhead_seconds,
            nodes=res.nodes,
            message=res.message if message is None else message,
        )

    def _polish(self) -> float:
        """Re-solve the continuous part with the (rounded) steps fixed, so the point is feasible to 1e-8."""
        m = self.model
        if not len(m.K):
            return 0.0
        keep = F.ModelSnapshot(m)
        r = solve(m, self.options, self.options.time_limit_s, fixed_steps=self.rounded_steps())
        if not r.has_solution:
            keep.restore()
        return r.seconds + r.overhead_seconds

    def _setpoints(self, vm_pu: dict[int, float], inp: StepInput) -> np.ndarray | None:
        """Each SVC regulates to the optimiser's voltage at its bus (previous set point where not modelled)."""
        if not self.devices.svcs:
            return None
        prev = inp.prev_svc_setpoint_pu
        return np.array([
            vm_pu.get(s.bus, prev[k] if prev is not None else 1.0) for k, s in enumerate(self.devices.svcs)
        ])

    # a zone model holds a subset of the devices: map back to the full device set
    def _full_steps(self, sub: np.ndarray, prev: np.ndarray) -> np.ndarray:
        return _scatter(self.devices.banks, self.model.device_set.banks, sub, prev)

    def _full_svc(self, sub: np.ndarray, prev: np.ndarray) -> np.ndarray:
        return _scatter(self.devices.svcs, self.model.device_set.svcs, sub, prev)


def _scatter(full: tuple, subset: tuple, values: np.ndarray, default: np.ndarray) -> np.ndarray:
    """Values of the devices in ``subset`` placed at their positions in ``full`` (others from ``default``)."""
    out = default.copy()
    pos = {d.bus: k for k, d in enumerate(full)}
    for d, v in zip(subset, values, strict=True):
        out[pos[d.bus]] = v
    return out


class RelaxRoundController(OptimalController):
    """Solve the continuous relaxation, round the steps, re-solve the continuous part (Ipopt)."""

    def __init__(self, net: Network, devices: DeviceSet, weights: Weights, options: SolverOptions,
                 stability_limit: float | None = F.DEFAULT_STABILITY_LIMIT) -> None:
        super().__init__(net, devices, weights, options, name="relax-round", stability_limit=stability_limit)

    def decide(self, inp: StepInput) -> Decision:
        m, opts = self.model, self.options
        self.load_step(inp)
        limit = opts.first_step_time_limit_s if inp.step == 0 else opts.time_limit_s
        relaxed = solve(m, opts, limit, "ipopt")
        if not relaxed.has_solution:
            return hold_decision(inp, relaxed.status, f"relaxation failed ({relaxed.message}): previous steps held",
                                 relaxed)
        res = solve(m, opts, limit, "ipopt", fixed_steps=self.rounded_steps())
        if not res.has_solution:
            return hold_decision(inp, res.status, f"re-solve after rounding failed ({res.message})", res)
        sol = F.extract(m, res.objective)
        return Decision(
            bank_steps=sol.bank_steps,
            svc_mvar=sol.svc_mvar,
            status=res.status,
            p_free_mw=sol.p_free_mw,
            predicted_vm=sol.vm_pu,
            svc_setpoint_pu=self._setpoints(sol.vm_pu, inp),
            objective=sol.objective,
            seconds=relaxed.seconds + res.seconds,
            overhead_seconds=relaxed.overhead_seconds + res.overhead_seconds,
            bound=relaxed.objective,
            message=f"relaxed objective {relaxed.objective:.6g}",
            extra={"relaxation_s": relaxed.seconds},
        )


@dataclass(frozen=True)
class RuleSettings:
    deadband_kv: float = 5.0
    """a coupled bank is released once its bus is within this distance of the far limit (kV)"""
    max_rounds: int = 10
    """switching rounds within one step (each round: measure, then at most one step per bus)"""
    svc_setpoint_pu: float = 1.0
    """voltage each SVC regulates its bus to, within its limits"""


class RuleController:
    """Operator-style local automatics.

    Per bus with a bank, on the measured voltage: below Vmin couple one
    capacitor step (or release a reactor), above Vmax couple one reactor step
    (or release a capacitor); a coupled capacitor is released when the voltage
    is within the deadband of Vmax, a coupled reactor when within the
    deadband of Vmin.  SVCs regulate their bus to a set point within limits
    (modelled in the plant flow).  If the plant flow has no solution the
    voltages are taken as collapsed (below Vmin everywhere).
    """

    name = "rule"

    def __init__(self, net: Network, devices: DeviceSet, settings: RuleSettings | None = None) -> None:
        self.net = net
        self.devices = devices
        self.settings = settings or RuleSettings()
        idx = net.bus_index
        self.pos = np.array([idx[b.bus] for b in devices.banks], dtype=int)
        self.lo = np.array([b.min_steps for b in devices.banks], dtype=int)
        self.hi = np.array([b.max_steps for b in devices.banks], dtype=int)

    def react(self, steps: np.ndarray, vm: np.ndarray | None, release: bool = True) -> np.ndarray:
        """One round of switching on measured voltages ``vm`` (pu, per bus); None = collapsed.

        ``release=False``: act only on voltages outside the band (no releases inside the dead band).
        """
        net = self.net
        vmin, vmax = net.vmin_pu[self.pos], net.vmax_pu[self.pos]
        v = vmin - 1.0 if vm is None else vm[self.pos]
        db = self.settings.deadband_kv / net.base_kv[self.pos]
        new = steps.copy()
        new[v < vmin] += 1
        new[v > vmax] -= 1
        if release:
            inside = (v >= vmin) & (v <= vmax)
            new[inside & (steps > 0) & (v > vmax - db)] -= 1
            new[inside & (steps < 0) & (v < vmin + db)] += 1
        return np.clip(new, self.lo, self.hi)

    def decide(self, inp: StepInput) -> Decision:
        if inp.measure is None:
            raise RuntimeError("RuleController needs the plant's measurements (StepInput.measure)")
        t0 = time.perf_counter()
        steps = inp.prev_steps.copy()
        svc = np.zeros(len(self.devices.svcs))
        setpoints = np.array([self.settings.svc_setpoint_pu if s.initial_setpoint_pu is None else s.initial_setpoint_pu
                              for s in self.devices.svcs]) if self.devices.svcs else None
        steps, rounds, note = self._switch(inp, steps, setpoints)
        return Decision(
            bank_steps=steps,
            svc_mvar=svc,
            status=Status.NOT_OPTIMISED,
            seconds=time.perf_counter() - t0,
            message=f"{rounds} switching rounds" + (f"; {note}" if note else ""),
            svc_setpoint_pu=setpoints,
            extra={"rule_note": note} if note else None,
        )

    def _switch(self, inp: StepInput, steps: np.ndarray, setpoints: np.ndarray | None
                ) -> tuple[np.ndarray, int, str]:
        """Switching rounds on the plant's measurements until nothing changes.  A round never leads
        into steps whose plant flow has no solution: it goes back to the last measured ones; where no
        steps tried have a solution, the previous steps are held (more capacitors on a grid without a
        solution is no decision).  Returns the steps, the rounds and a note where either happened."""
        rounds, last_ok = 0, None
        while rounds < self.settings.max_rounds:
            rounds += 1
            try:
                vm = inp.measure(steps, setpoints)
            except PowerFlowError:
                if last_ok is not None:
                    return last_ok, rounds, "the next switching round left the plant without a solution: undone"
                vm = None
            else:
                last_ok = steps
            new = self.react(steps, vm)
            if np.array_equal(new, steps):
                break
            steps = new
        if last_ok is None:
            return inp.prev_steps.copy(), rounds, "no plant solution at any steps tried: previous steps held"
        return steps, rounds, ""


class NoneController:
    """No control: banks stay where they are, SVCs idle."""

    name = "none"

    def __init__(self, devices: DeviceSet) -> None:
        self.devices = devices

    def decide(self, inp: StepInput) -> Decision:
        return Decision(
            bank_steps=inp.prev_steps.copy(), svc_mvar=np.zeros(len(self.devices.svcs)), status=Status.NOT_OPTIMISED
        )
