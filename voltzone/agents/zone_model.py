"""A zone's side of the maths: its MINLP (the centralized formulation on its buses) and the solves
each kind of round needs; no messages, no clock, no step bookkeeping.

The coordination (:class:`~voltzone.agents.zone_agent.ZoneAgent`) decides which solve a round
runs and with what (targets, multipliers, held steps, a time limit); :class:`ZoneModel` runs it on
the Pyomo model and returns what the zone sends: its values of the shared buses, its steps, its
curvature or envelope, its decision.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pyomo.environ as pyo

from voltzone.agents.coordination import (
    ConsensusState,
    Walls,
    ZoneEnvelope,
    add_consensus_terms,
    coordination_variables,
    free_boundary,
    load_consensus,
    load_curvature,
    shared_variables,
    target_variables,
)
from voltzone.control import formulation as F
from voltzone.control.backends import prepare_solvers, solve
from voltzone.control.controllers import Decision, OptimalController, StepInput, deciding_with
from voltzone.control.descent import local_search
from voltzone.control.devices import DeviceSet
from voltzone.control.envelope import ACTIVE_TOL, Envelope, envelope, prepare_sensitivity, value_curvature
from voltzone.control.status import Status
from voltzone.grid.network import Network
from voltzone.settings import Settings
from voltzone.zones.model import Zone, Zoning

Values = dict[int, tuple[float, float]]
"""bus id -> (V pu, theta rad)"""


def region(zone: Zone, net: Network, overlap: int) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """The buses a zone models with their power balance (its own plus ``overlap`` rings of neighbours)
    and the ring beyond them, whose voltages it models without their balance (bus ids)."""
    adj = net.graph
    inside = set(zone.buses)
    for _ in range(overlap):
        inside |= {n for b in inside for n in adj[b]}
    ring = {n for b in inside for n in adj[b]} - inside
    return tuple(sorted(inside)), tuple(sorted(ring))


def shared_buses(zoning: Zoning, net: Network, overlap: int = 0) -> dict[int, list[int]]:
    """Per zone, the buses it models that another zone models too (its copies to agree on).

    Without overlap: its boundary buses and its ends of tie lines.
    """
    scopes = {z.id: set().union(*region(z, net, overlap)) for z in zoning.zones}
    return {z: sorted(sc & set().union(*(o for w, o in scopes.items() if w != z))) for z, sc in scopes.items()}


class ZoneModel:
    """The zonal MINLP of one zone on ``net`` (built again when a line trips), with the consensus
    terms of ``exchange``."""

    def __init__(self, net: Network, devices: DeviceSet, zoning: Zoning, zone: Zone, settings: Settings) -> None:
        agent = settings.agent
        self.net, self.devices, self.zone, self.settings = net, devices, zone, settings
        self.inside, self.ring = region(zone, net, agent.overlap)
        scope = F.Scope(owned=self.inside, boundary=self.ring)
        self.controller = OptimalController(net, devices, settings.weights, settings.solver, scope,
                                            name=f"zone{zone.id}", stability_limit=settings.stability_limit,
                                            switch_envelope=agent.switch_envelope, prepare=False)
        self.model = self.controller.model
        self.warm = False
        """the model has solved a step (its point is a warm start)"""
        self.shared_of = shared_buses(zoning, net, agent.overlap)
        self.owned = {z.id: set(z.buses) for z in zoning.zones}
        self.shared = self.shared_of[zone.id]
        exchange = agent.method == "exchange"
        if exchange:
            idx = net.bus_index
            add_consensus_terms(self.model, [idx[b] for b in self.shared],
                                curvature=agent.integer_coupling == "curvature", rho0=agent.coordination.rho0)
            free_boundary(self.model)
        prepare_solvers(self.model, settings.solver, warm=exchange)
        if exchange:
            prepare_sensitivity(self.model)

    # ------------------------------------------------------------------ a step
    def begin(self, inp: StepInput, vm: dict[int, float], va: dict[int, float]) -> bool:
        """Load a step: ``independent`` holds the ring at the measured voltages; ``exchange`` starts from
        them (the shared buses always, every bus while the model has not solved a step).  Returns
        whether the model was cold (nothing solved before)."""
        m, idx = self.model, self.net.bus_index
        cold = not self.warm
        if self.settings.agent.method == "independent":
            F.set_boundary(m, {b: vm[b] for b in self.ring}, {b: va[b] for b in self.ring})
        else:
            for b in self.shared if self.warm else (*self.inside, *self.ring):
                m.vm[idx[b]].set_value(vm[b], skip_validation=True)
                m.va[idx[b]].set_value(va[b], skip_validation=True)
            self.warm = True
        F.set_step_data(m, inp.p_mw, inp.q_mvar, self.controller.local_steps(inp.prev_steps),
                        self.controller.weights, first_step=inp.step == 0)
        return cold

    def consensus(self, vm: dict[int, float], va: dict[int, float]) -> ConsensusState:
        """The consensus of a new step: targets at the measured voltages, zero multipliers."""
        s = self.shared
        return ConsensusState(s, {b: vm[b] for b in s}, {b: va[b] for b in s}, dict.fromkeys(s, 0.0),
                              dict.fromkeys(s, 0.0), rho=self.settings.agent.coordination.rho0)

    # ------------------------------------------------------------------ what a round solves
    def load(self, cons: ConsensusState, q_integer: np.ndarray | None = None, integer_rho: float | None = None) -> None:
        """The consensus targets, multipliers and penalty; for an integer round the neighbours'
        curvature (``q_integer``) or a penalty of its own (``integer_rho``)."""
        load_consensus(self.model, cons)
        if q_integer is not None:
            load_curvature(self.model, q_integer)
        elif integer_rho is not None:
            F.hold(self.model.rho, integer_rho)

    def relaxed(self, limit: float) -> None:
        """The steps continuous (Ipopt from the last point; on failure the last point stays)."""
        solve(self.model, self.settings.solver, limit, "ipopt", warm=True)

    def curvature(self, cons: ConsensusState, limit: float) -> np.ndarray | None:
        """This zone's value function in its shared V and theta near the agreed point (its own
        objective, the steps held at the relaxed values): its Hessian, for the neighbours' integer round."""
        m, c = self.model, self.settings.agent.coordination
        load_consensus(m, dataclasses.replace(cons, rho=c.curvature_rho))
        held = [(v, float(v.value)) for v in coordination_variables(m)] + [(m.n[k], float(m.n[k].value)) for k in m.K]
        return value_curvature(m, self.settings.solver, limit, held, target_variables(m), shared_variables(m),
                               c.curvature_rho)

    def envelope(self, inp: StepInput, targets: Values, lam: tuple[dict, dict], frozen: np.ndarray | None,
                 limit: float, rho: float) -> tuple[ZoneEnvelope | None, Decision | None]:
        """The zone pulled to the common ``targets`` with penalty ``rho`` (the multipliers ``lam`` as
        the linear term, the steps ``frozen`` where given): its envelope in the targets, and the
        decision there; (None, None) where the solve failed."""
        m, c = self.model, self.settings.agent.coordination
        z_vm = {b: targets[b][0] for b in self.shared}
        z_va = {b: targets[b][1] for b in self.shared}
        lam_vm, lam_va = lam
        load_consensus(m, ConsensusState(self.shared, z_vm, z_va, lam_vm, lam_va, rho=rho))
        held = [] if frozen is None else [(m.n[k], float(frozen[k])) for k in m.K]
        own = list(m.OWN) if c.newton_walls else []
        limited = [m.pfree[i] for i in m.FREEP if m.pfree[i].lb is not None or m.pfree[i].ub is not None] \
            if own and c.limit_walls else []
        if own and c.reactive_walls != "none":
            gens = {g.bus for g in self.net.generators if g.in_service}
            limited += [m.qsvc[s] for s, sv in zip(m.S, self.svcs, strict=True)
                        if c.reactive_walls == "all" or sv.bus in gens]
        watched = [m.vm[i] for i in own] + [m.eps[i] for i in own] + limited
        env = envelope(m, self.settings.solver, limit, held, target_variables(m), shared_variables(m), rho, watched)
        if env is None:
            return None, None
        z = np.array([z_vm[b] for b in self.shared] + [z_va[b] for b in self.shared])
        lam_v = np.array([lam_vm[b] for b in self.shared] + [lam_va[b] for b in self.shared])
        # d/dz of lam'(s - z) + rho/2 |s - z|^2 at the solution (envelope theorem)
        slopes = None
        if frozen is not None and env.result.step_gradient is not None:
            slopes = {b.bus: (float(g), float(c)) for b, g, c in zip(self.banks, env.result.step_gradient,
                                                                    env.result.step_curvature, strict=True)
                      if np.isfinite(g) and np.isfinite(c)}
        out = ZoneEnvelope(env.hessian, rho * (z - env.copies) - lam_v, env.result.objective,
                           self._walls(env, own, limited, rho if frozen is not None else None) if own else None, slopes)
        return out, self.controller.decision_from_model(inp, env.result)

    def _walls(self, env: Envelope, own: list[int], limited: list, held: float | None = None) -> Walls:
        """The band limits of the buses inside their band (slack 0: not in the envelope's active set)
        that a step within the largest trust radius could reach.  A wall's weight is what holding
        the voltage past it costs the zone: the band's weight w_v in series with a spring of the
        zone's own compliance c at the bus (its devices push back), 1 / (2c + 1 / w_v).  Also the
        bounds of the ``limited`` variables off them (a free-P generator's least output, a free-Q
        generator's reactive limits, pu): past one the variable gives no more, and what it gave
        costs the zone's other means 1 / (2c).  With the steps ``held`` (a pass's or a candidate's
        Newton rounds) such a wall is as stiff as the consensus penalty: where the optimum lies on
        the limit (a generator at its reactive limit), a softer wall lets each step past it, the step
        is rejected, and the rounds settle short of the limit; a step that stops at the limit leaves
        the next round's envelope, at the limit's active set, to measure what lies beyond.  The
        relaxed rounds keep the soft wall, whose point seeds the integer round.  ``held``: the
        consensus penalty of those rounds (None: the relaxed rounds)."""
        m, k = self.model, len(own)
        v, eps = env.watched[:k], env.watched[k:2 * k]
        sens, comp = env.watched_sensitivity[:k], env.watched_compliance[:k]
        inside = (eps <= ACTIVE_TOL) & (comp > 0.0)  # as the envelope's active set: its slack held at 0
        vmin, vmax = self.net.vmin_pu[own], self.net.vmax_pu[own]
        band = 1.0 / (2.0 * comp[inside] + 1.0 / float(pyo.value(m.w_v)))
        margins = [(v - vmax)[inside], (vmin - v)[inside]]
        rows = [sens[inside], -sens[inside]]
        weights = [band, band]
        x, sx, cx = env.watched[2 * k:], env.watched_sensitivity[2 * k:], env.watched_compliance[2 * k:]
        for j, var in enumerate(limited):
            if not cx[j] > 0.0:
                continue
            for bound, sign in ((var.lb, -1.0), (var.ub, 1.0)):
                if bound is not None and sign * (bound - x[j]) > ACTIVE_TOL:  # off that bound
                    margins.append(np.array([sign * (x[j] - bound)]))
                    rows.append(sign * sx[j:j + 1])
                    weights.append(np.array([held if held is not None else 1.0 / (2.0 * cx[j])]))
        margins, rows, weights = np.concatenate(margins), np.vstack(rows), np.concatenate(weights)
        return Walls.near(margins, rows, weights, self.settings.agent.coordination.newton_max_radius)

    def integer(self, inp: StepInput, limit: float, start: np.ndarray | None, descend: bool,
                gap_test: bool) -> Decision | None:
        """The steps decided: with ``descend`` the pruned descent over one-step moves (and, with
        ``zone_swaps``, swaps within the zone) from ``start`` (the relaxed steps rounded where None),
        else (or where it finds no feasible start) the zonal MINLP within ``limit``.  None where
        nothing safe was found."""
        m, opts = self.model, self.settings.solver
        decision = None
        if descend and opts.solver == "bonmin":
            first = self.controller.rounded_steps() if start is None else start
            found = local_search(m, opts, limit, first, gap_test=gap_test, swaps=self.settings.agent.zone_swaps,
                                 circles=False)
            if found is not None:  # the model is at the descent's end
                decision = self.controller.decision_from_model(inp, found[1])
        if decision is None:
            run = opts
            if limit < opts.time_limit_s or limit < opts.first_step_time_limit_s:
                run = dataclasses.replace(opts, time_limit_s=limit, first_step_time_limit_s=limit)
            with deciding_with(self.controller, run):
                decision = self.controller.decide(inp)
        return None if decision.status in (Status.ERROR, Status.INFEASIBLE) else decision

    def fixed(self, inp: StepInput, frozen: np.ndarray | None, limit: float) -> Decision | None:
        """The continuous part with the steps ``frozen`` (the ADMM polish)."""
        r = solve(self.model, self.settings.solver, limit, fixed_steps=frozen)
        return self.controller.decision_from_model(inp, r) if r.has_solution else None

    # ------------------------------------------------------------------ what a zone sends
    def steps(self) -> np.ndarray:
        m = self.model
        return np.array([int(round(m.n[k].value)) for k in m.K], dtype=int)

    def shared_values(self) -> Values:
        m, idx = self.model, self.net.bus_index
        return {b: (float(m.vm[idx[b]].value), float(m.va[idx[b]].value)) for b in self.shared}

    @property
    def banks(self) -> tuple:
        """The banks this model holds (with overlap, also its neighbours')."""
        return self.model.device_set.banks

    @property
    def svcs(self) -> tuple:
        return self.model.device_set.svcs


__all__ = ["ZoneModel", "region", "shared_buses", "Values"]
