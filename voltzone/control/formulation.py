"""The one MINLP formulation of optimal voltage control, built in Pyomo.

Every solver backend and every zone agent builds its model here.  A model
covers a *scope*: the power balance is written at the ``owned`` buses, and
voltages exist for the owned buses and their ``boundary`` neighbours (held at
given values, or left free for a coordination term added by an agent).  The
whole-grid model is the scope with every bus owned and no boundary.

Per owned bus i (polar form, network pu):

    P_i(V, theta) = P_sched_i + P_free_i           (P_free only on free-P / REF buses)
    Q_i(V, theta) = Q_sched_i + sum_banks n_k q_k + Q_svc_i + Q_gen_i   (Q_gen only on PV / REF)
    V_min_i - eps_i <= V_i <= V_max_i + eps_i,  eps_i >= 0

with P_i(V, theta) = V_i sum_j V_j (G_ij cos theta_ij + B_ij sin theta_ij) and
Q_i = V_i sum_j V_j (G_ij sin theta_ij - B_ij cos theta_ij).  Bank steps n_k are
integers; reactive powers in the objective are in pu of the device set's base.
"""

from __future__ import annotations

import weakref
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace

import numpy as np
import pyomo.environ as pyo

from voltzone.control.devices import DeviceSet
from voltzone.control.options import Weights
from voltzone.grid.network import BusType, Network, band_excess
from voltzone.grid.ybus import branch_admittances

V_BOUNDS_PU = (0.5, 1.5)
DEFAULT_STABILITY_LIMIT = 10.0
"""largest voltage rise (pu) allowed for 1 pu of extra reactive injection at every PQ bus, at least
(:func:`stability_margin` raises it to the grid's own response with a margin)"""


@dataclass(frozen=True)
class Scope:
    """Buses a model covers (ids).  ``boundary`` buses have voltages but no balance equation."""

    owned: tuple[int, ...]
    boundary: tuple[int, ...] = ()

    @classmethod
    def whole(cls, net: Network) -> Scope:
        return cls(owned=tuple(b.id for b in net.buses))


@dataclass(frozen=True)
class ModelSolution:
    """Values read back from a solved model, in physical units where it matters."""

    bank_steps: np.ndarray  # per bank of the model's device subset, integer
    svc_mvar: np.ndarray  # per SVC of the subset
    p_free_mw: dict[int, float]  # bus id -> real injection of free-P / REF buses
    vm_pu: dict[int, float]  # bus id -> voltage magnitude (owned and boundary)
    va_rad: dict[int, float]
    objective: float


def _subset(devices: DeviceSet, owned: set[int]) -> DeviceSet:
    return DeviceSet(
        name=devices.name,
        s_base_mva=devices.s_base_mva,
        banks=tuple(b for b in devices.banks if b.bus in owned),
        svcs=tuple(s for s in devices.svcs if s.bus in owned),
    )


def build_model(
    net: Network,
    devices: DeviceSet,
    weights: Weights,
    scope: Scope | None = None,
    stability_limit: float | None = DEFAULT_STABILITY_LIMIT,
    switch_envelope: bool = False,
) -> pyo.ConcreteModel:
    """Create the model; loads, previous steps, weights and boundary values are mutable parameters.

    One family of components after the other (:func:`declare_sets`, :func:`declare_step_data`,
    :func:`declare_variables`, :func:`declare_power_flow`, the stability block, and
    :func:`declare_objective`).  ``stability_limit`` (pu V per pu Q; None = off) adds the
    voltage-stability constraint of :func:`_declare_stability`.  ``switch_envelope`` writes the
    switching cost through :func:`_declare_switch_envelope`: the same value at integer steps, a
    tighter continuous relaxation.
    """
    scope = scope or Scope.whole(net)
    idx = net.bus_index
    owned = [idx[b] for b in scope.owned]
    boundary = [idx[b] for b in scope.boundary]
    devs = _subset(devices, set(scope.owned))
    m = pyo.ConcreteModel(name=f"voltzone:{net.name}")
    m.grid = net
    m.device_set = devs
    m._scope = scope
    m._whole = not boundary
    declare_sets(m, net, devs, owned, boundary)
    declare_step_data(m, devs, weights)
    declare_variables(m, net, devs, owned, boundary)
    nb = declare_power_flow(m, net, devs, owned, set(owned + boundary))
    if stability_limit is not None:
        regulated = {idx[sv.bus] for sv in devs.svcs}
        _declare_stability(m, net, owned, nb, stability_margin(net, devices, stability_limit), regulated)
    declare_objective(m, net, devs, owned, boundary, switch_envelope)
    return m


def declare_sets(m: pyo.ConcreteModel, net: Network, devs: DeviceSet, owned: list[int], boundary: list[int]) -> None:
    """Buses (positions) modelled, owned and on the boundary; free-P and free-Q buses; banks; SVCs."""
    m.BUS = pyo.Set(initialize=owned + boundary, ordered=True)
    m.OWN = pyo.Set(initialize=owned, ordered=True)
    m.BND = pyo.Set(initialize=boundary, ordered=True)
    types = net.bus_types
    m.FREEP = pyo.Set(initialize=[i for i in owned if net.buses[i].free_p or types[i] == BusType.REF], ordered=True)
    m.FREEQ = pyo.Set(initialize=[i for i in owned if types[i] in (BusType.PV, BusType.REF)], ordered=True)
    m.K = pyo.RangeSet(0, len(devs.banks) - 1) if devs.banks else pyo.Set(initialize=[])
    m.S = pyo.RangeSet(0, len(devs.svcs) - 1) if devs.svcs else pyo.Set(initialize=[])


def declare_step_data(m: pyo.ConcreteModel, devs: DeviceSet, weights: Weights) -> None:
    """Scheduled injections (pu), previous bank outputs (device pu) and the weights.

    Step data are variables held by equal bounds (:func:`set_step_data`), not Params: the NL a
    solver receives then keeps its structure from step to step and its casadi functions are
    reused; only bounds change.  Weights are mutable Params (they change rarely)."""
    m.p_sched = pyo.Var(m.OWN, bounds=(0.0, 0.0), initialize=0.0)
    m.q_sched = pyo.Var(m.OWN, bounds=(0.0, 0.0), initialize=0.0)
    m.q_prev = pyo.Var(m.K, initialize=0.0)
    for k, b in enumerate(devs.banks):
        hold(m.q_prev[k], b.initial_steps * b.step_mvar / devs.s_base_mva)
    for name in Weights.MODEL_WEIGHTS:
        setattr(m, name, pyo.Param(initialize=getattr(weights, name), mutable=True))
    # w_switch changes between the first step and the others: held by bounds like the step data
    m.w_switch = pyo.Var(initialize=weights.switch_weight(True))
    hold(m.w_switch, weights.switch_weight(True))
    m.structure_version = 0


def declare_variables(m: pyo.ConcreteModel, net: Network, devs: DeviceSet, owned: list[int],
                      boundary: list[int]) -> None:
    """V (pu) and theta (rad) per bus, band slacks, integer bank steps, SVC outputs (pu), free P and Q."""
    base = net.base_mva
    types = net.bus_types
    m.vm = pyo.Var(m.BUS, bounds=V_BOUNDS_PU, initialize=lambda _, i: net.buses[i].vm_pu)
    m.va = pyo.Var(m.BUS, bounds=(-np.pi, np.pi), initialize=0.0)
    for i in owned:
        if types[i] in (BusType.PV, BusType.REF):
            m.vm[i].fix(net.buses[i].vm_pu)
        if types[i] == BusType.REF:
            m.va[i].fix(np.deg2rad(net.buses[i].va_deg))
    for i in boundary:
        hold(m.vm[i], 1.0)
        hold(m.va[i], 0.0)
    m.eps = pyo.Var(m.OWN, bounds=(0.0, None), initialize=0.0)
    m.n = pyo.Var(
        m.K, domain=pyo.Integers, bounds=lambda _, k: (devs.banks[k].min_steps, devs.banks[k].max_steps),
        initialize=lambda _, k: devs.banks[k].initial_steps,
    )
    m.qsvc = pyo.Var(m.S, bounds=lambda _, s: (devs.svcs[s].min_mvar / base, devs.svcs[s].max_mvar / base),
                     initialize=0.0)

    def pfree_bounds(_, i):
        b = net.buses[i]
        return (b.free_p_min_mw / base, None) if b.free_p else (None, None)

    m.pfree = pyo.Var(m.FREEP, bounds=pfree_bounds, initialize=0.0)
    m.qgen = pyo.Var(m.FREEQ, initialize=0.0)


def declare_power_flow(m: pyo.ConcreteModel, net: Network, devs: DeviceSet, owned: list[int],
                       inside: set[int]) -> dict[int, list[tuple[int, float, float]]]:
    """The AC power balance of every owned bus (polar form) and the soft voltage band.  Returns each
    owned bus's admittance row as (neighbour, G, B) (pu)."""
    ybus = net.admittance.ybus.tocsr()
    base = net.base_mva
    g, bmat = ybus.real, ybus.imag
    idx = net.bus_index
    free_p, free_q = set(m.FREEP), set(m.FREEQ)
    bank_at: dict[int, list[int]] = {}
    for k, bk in enumerate(devs.banks):
        bank_at.setdefault(idx[bk.bus], []).append(k)
    svc_at: dict[int, list[int]] = {}
    for s, sv in enumerate(devs.svcs):
        svc_at.setdefault(idx[sv.bus], []).append(s)

    def neighbours(i: int) -> list[tuple[int, float, float]]:
        row = slice(ybus.indptr[i], ybus.indptr[i + 1])
        out = []
        for j, gij, bij in zip(ybus.indices[row], g.data[row], bmat.data[row], strict=True):
            if j not in inside:
                raise ValueError(f"bus {net.buses[j].id} neighbours owned bus {net.buses[i].id} but is not in scope")
            out.append((int(j), float(gij), float(bij)))
        return out

    nb = {i: neighbours(i) for i in owned}

    def flow(mm, i, reactive: bool):
        terms = []
        for j, gij, bij in nb[i]:
            if j == i:
                terms.append(-(mm.vm[i] ** 2) * bij if reactive else mm.vm[i] ** 2 * gij)
            else:
                th = mm.va[i] - mm.va[j]
                terms.append(mm.vm[i] * mm.vm[j] * (gij * pyo.sin(th) - bij * pyo.cos(th) if reactive
                                                    else gij * pyo.cos(th) + bij * pyo.sin(th)))
        return sum(terms)

    def q_devices(mm, i):
        q = sum(mm.n[k] * devs.banks[k].step_mvar / base for k in bank_at.get(i, []))
        return q + sum(mm.qsvc[s] for s in svc_at.get(i, []))

    def p_balance(mm, i):
        return flow(mm, i, False) == mm.p_sched[i] + (mm.pfree[i] if i in free_p else 0.0)

    def q_balance(mm, i):
        return flow(mm, i, True) == mm.q_sched[i] + q_devices(mm, i) + (mm.qgen[i] if i in free_q else 0.0)

    m.p_balance = pyo.Constraint(m.OWN, rule=p_balance)
    m.q_balance = pyo.Constraint(m.OWN, rule=q_balance)
    m.v_low = pyo.Constraint(m.OWN, rule=lambda mm, i: mm.vm[i] >= net.vmin_pu[i] - mm.eps[i])
    m.v_high = pyo.Constraint(m.OWN, rule=lambda mm, i: mm.vm[i] <= net.vmax_pu[i] + mm.eps[i])
    return nb


def declare_objective(m: pyo.ConcreteModel, net: Network, devs: DeviceSet, owned: list[int], boundary: list[int],
                      switch_envelope: bool) -> None:
    """The weighted objective, each term a named expression (reports and agents read and extend them)."""
    dscale = net.base_mva / devs.s_base_mva  # network pu -> device pu

    def q_bank_dev(mm, k):
        return mm.n[k] * devs.banks[k].step_mvar / devs.s_base_mva

    m.cost_voltage = pyo.Expression(expr=sum(m.eps[i] ** 2 for i in owned))
    if switch_envelope:
        m.cost_switch = pyo.Expression(expr=_declare_switch_envelope(m, devs))
    else:
        m.cost_switch = pyo.Expression(expr=sum((q_bank_dev(m, k) - m.q_prev[k]) ** 2 for k in m.K))
    m.cost_comp = pyo.Expression(expr=sum(q_bank_dev(m, k) ** 2 for k in m.K))
    m.cost_svc = pyo.Expression(expr=sum(devs.svcs[s].cost * (m.qsvc[s] * dscale) ** 2 for s in m.S))
    m.cost_flat = pyo.Expression(expr=sum((m.vm[i] - 1.0) ** 2 for i in owned))
    m.loss_pu = pyo.Expression(expr=_loss_expression(m, net, owned, boundary))
    m.coordination = pyo.Expression(expr=0.0)  # zone agents set their consensus term here
    if not hasattr(m, "cost_stability"):
        m.cost_stability = pyo.Expression(expr=0.0)
    m.objective = pyo.Objective(
        expr=m.w_v * m.cost_voltage
        + m.w_switch * m.cost_switch
        + m.w_comp * m.cost_comp
        + m.w_svc * m.cost_svc
        + m.w_loss * m.loss_pu
        + m.w_flat * m.cost_flat
        + m.w_stability * m.cost_stability
        + m.coordination,
        sense=pyo.minimize,
    )


def _declare_switch_envelope(m: pyo.ConcreteModel, devs: DeviceSet):
    """The switching cost sum_k q_k^2 (n_k - n_prev_k)^2 as its convex envelope over the integers.

    The move n_k - n_prev_k is split into unit segments u_kj, d_kj in [0, 1] (up and down,
    j = 1 .. the bank's range) with cost q_k^2 (2j - 1) per segment: the cheap segments fill
    first, so at an integer move m the cost is q_k^2 (1 + 3 + ... + 2m - 1) = q_k^2 m^2, as in
    the quadratic form, while a fractional move pays its share of the next step linearly.  The
    continuous relaxation then no longer prefers many half-steps (half a step costs 1/2, not
    1/4, of a whole one).  Returns the cost expression (device pu^2).
    """
    seg = [(k, j) for k in m.K for j in range(1, devs.banks[k].max_steps - devs.banks[k].min_steps + 1)]
    m.SEG = pyo.Set(initialize=seg, dimen=2, ordered=True)
    m.sw_up = pyo.Var(m.SEG, bounds=(0.0, 1.0), initialize=0.0)
    m.sw_down = pyo.Var(m.SEG, bounds=(0.0, 1.0), initialize=0.0)
    step_pu = [b.step_mvar / devs.s_base_mva for b in devs.banks]

    def link(mm, k):
        moved = sum(mm.sw_up[k, j] - mm.sw_down[k, j] for kk, j in mm.SEG if kk == k)
        return mm.n[k] - mm.q_prev[k] / step_pu[k] == moved

    m.sw_link = pyo.Constraint(m.K, rule=link)
    return sum(step_pu[k] ** 2 * (2 * j - 1) * (m.sw_up[k, j] + m.sw_down[k, j]) for k, j in m.SEG)


@dataclass(frozen=True)
class StabilityMargin:
    """Where the stability block's sensitivities may lie: ``lower`` per bus position, ``upper`` one
    value (pu V per pu Q at every PQ bus)."""

    lower: np.ndarray
    upper: float


_MARGINS: dict[tuple, StabilityMargin] = {}


def stability_margin(net: Network, devices: DeviceSet, limit: float) -> StabilityMargin:
    """The stability block's bounds, derived from the grid's own sensitivities.

    At the case's own operating point (its base injections, banks at their initial steps, SVCs
    holding their initial set points: the state the grid is run in) the response s of J s = e
    is measured.  The upper bound is the larger of ``limit`` and twice that point's largest s: a
    large grid's summed response is large because it has many buses, not because it is near
    collapse.  The lower bound is 0, or twice s at the few buses where the grid itself responds
    negatively (series capacitors, negative-reactance equivalents).  Where the case's own flow does
    not converge, the bounds are 0 and ``limit``.  Computed once per network and device set.
    """
    key = (id(net), tuple(devices.svc_buses), tuple(devices.initial_steps()), limit)
    if key in _MARGINS:
        return _MARGINS[key]
    from voltzone.control.plant import plant_flow  # the plant imports the controllers, which import this
    from voltzone.errors import PowerFlowError
    from voltzone.grid.powerflow import qv_sensitivity

    lower, upper = np.zeros(net.n_bus), float(limit)
    p, q = net.scheduled_mw_mvar()
    try:
        plant = plant_flow(net, p, q, devices, devices.initial_steps(), np.zeros(len(devices.svcs)), None,
                           devices.initial_setpoints())
        held = set(devices.svc_buses)
        flow_net = plant.pf.network
        buses = tuple(replace(b, type=BusType.PV) if b.id in held and b.type == BusType.PQ else b
                      for b in flow_net.buses)
        sens = qv_sensitivity(replace(plant.pf, network=replace(flow_net, buses=buses)))
        if np.all(np.isfinite(sens)):
            upper = max(upper, 2.0 * float(sens.max()))
            lower = np.minimum(0.0, 2.0 * sens)
    except PowerFlowError:
        pass
    margin = StabilityMargin(lower, upper)
    _MARGINS[key] = margin
    weakref.finalize(net, _MARGINS.pop, key, None)
    return margin


def _declare_stability(
    m: pyo.ConcreteModel, net: Network, owned: list[int], nb: dict, margin: StabilityMargin, regulated: set[int]
) -> None:
    """Keep the operating point on the stable branch of the power-flow solutions.

    Variables s solve J(V, theta) s = e, with J the power-flow Jacobian of the
    model's free voltages (angles of non-reference buses, magnitudes of PQ
    buses) and e = 1 on every PQ bus's Q row: s_V is the voltage response to
    1 pu of extra reactive injection at every PQ bus.  On the stable branch
    s_V > 0; it grows without bound at the voltage-collapse point and changes
    sign beyond it.  Requiring ``margin.lower`` <= s_V <= ``margin.upper`` excludes
    the unstable branch, which a soft voltage band would otherwise prefer on a
    stressed grid, and keeps a margin to collapse.  The bounds are soft: a slack
    sigma_i >= 0 widens both, at the linear cost ``w_stability`` sigma_i in the
    objective (an exact penalty: where the hard bounds can be met and their
    multipliers are below ``w_stability``, the solution is the hard one's), so a
    stressed step is decided rather than declared infeasible.  SVC buses
    (``regulated``) count as voltage-controlled: in the plant an SVC holds its bus voltage.
    """
    types = net.bus_types
    theta_free = [i for i in owned if types[i] != BusType.REF]
    v_free = [i for i in owned if types[i] == BusType.PQ and i not in regulated]
    if not v_free:
        return  # every voltage is held: J s = e has the trivial answer s = 0
    m.SA = pyo.Set(initialize=theta_free, ordered=True)
    m.SV = pyo.Set(initialize=v_free, ordered=True)
    m.s_va = pyo.Var(m.SA, initialize=0.0)
    m.s_vm = pyo.Var(m.SV, initialize=lambda _, i: max(0.2, float(margin.lower[i])))
    m.s_slack = pyo.Var(m.SV, bounds=(0.0, None), initialize=0.0)
    m.s_low = pyo.Constraint(m.SV, rule=lambda mm, i: mm.s_vm[i] >= float(margin.lower[i]) - mm.s_slack[i])
    m.s_high = pyo.Constraint(m.SV, rule=lambda mm, i: mm.s_vm[i] <= margin.upper + mm.s_slack[i])
    m.cost_stability = pyo.Expression(expr=sum(m.s_slack[i] for i in v_free))
    sa = set(theta_free)
    sv = set(v_free)

    def s_theta(i):
        return m.s_va[i] if i in sa else 0.0

    def s_v(i):
        return m.s_vm[i] if i in sv else 0.0

    def p_row(mm, i):
        terms = []
        for j, gij, bij in nb[i]:
            if j == i:
                terms.append(2 * mm.vm[i] * gij * s_v(i))
                continue
            th = mm.va[i] - mm.va[j]
            a = gij * pyo.cos(th) + bij * pyo.sin(th)
            c = gij * pyo.sin(th) - bij * pyo.cos(th)
            terms.append(mm.vm[i] * mm.vm[j] * c * (s_theta(j) - s_theta(i)))
            terms.append(a * (mm.vm[i] * s_v(j) + mm.vm[j] * s_v(i)))
        return sum(terms) == 0.0

    def q_row(mm, i):
        terms = []
        for j, gij, bij in nb[i]:
            if j == i:
                terms.append(-2 * mm.vm[i] * bij * s_v(i))
                continue
            th = mm.va[i] - mm.va[j]
            a = gij * pyo.cos(th) + bij * pyo.sin(th)
            c = gij * pyo.sin(th) - bij * pyo.cos(th)
            terms.append(mm.vm[i] * mm.vm[j] * a * (s_theta(i) - s_theta(j)))
            terms.append(c * (mm.vm[i] * s_v(j) + mm.vm[j] * s_v(i)))
        return sum(terms) == 1.0

    m.stab_p = pyo.Constraint(m.SA, rule=p_row)
    m.stab_q = pyo.Constraint(m.SV, rule=q_row)


def _loss_expression(m: pyo.ConcreteModel, net: Network, owned: list[int], boundary: list[int]):
    """Real-power loss (pu).  Whole grid: the sum of all injections (linear in the free P).

    A zone: the branch losses of its branches, tie lines counted half.
    """
    if not boundary:
        return sum(m.p_sched[i] for i in owned) + sum(m.pfree[i] for i in m.FREEP)
    yff, yft, ytf, ytt = branch_admittances(net)
    f, t = net.branch_ends
    own = set(owned)
    terms = []
    for k in range(len(f)):
        i, j = int(f[k]), int(t[k])
        share = (i in own) * 0.5 + (j in own) * 0.5
        if share == 0:
            continue
        th = m.va[i] - m.va[j]
        pf = m.vm[i] ** 2 * yff[k].real + m.vm[i] * m.vm[j] * (yft[k].real * pyo.cos(th) + yft[k].imag * pyo.sin(th))
        pt = m.vm[j] ** 2 * ytt[k].real + m.vm[i] * m.vm[j] * (ytf[k].real * pyo.cos(th) - ytf[k].imag * pyo.sin(th))
        terms.append(share * (pf + pt))
    return sum(terms)


def set_step_data(
    m: pyo.ConcreteModel,
    p_mw: np.ndarray,
    q_mvar: np.ndarray,
    prev_steps: np.ndarray,
    weights: Weights,
    first_step: bool,
) -> None:
    """Load one step: scheduled injections (MW, MVAr per network bus), the previous steps of the
    model's own banks (a zone model's subset, in its order)."""
    net: Network = m.grid
    devs: DeviceSet = m.device_set
    for i in m.OWN:
        hold(m.p_sched[i], float(p_mw[i]) / net.base_mva)
        hold(m.q_sched[i], float(q_mvar[i]) / net.base_mva)
    for k in m.K:
        hold(m.q_prev[k], float(prev_steps[k]) * devs.banks[k].step_mvar / devs.s_base_mva)
    for name in Weights.MODEL_WEIGHTS:
        getattr(m, name).set_value(getattr(weights, name))
    hold(m.w_switch, weights.switch_weight(first_step))


def set_boundary(m: pyo.ConcreteModel, vm: dict[int, float], va: dict[int, float]) -> None:
    """Hold the boundary buses (ids) at the given voltage magnitude (pu) and angle (rad)."""
    idx = m.grid.bus_index
    for bus, v in vm.items():
        hold(m.vm[idx[bus]], v)
    for bus, a in va.items():
        hold(m.va[idx[bus]], a)


def extract(m: pyo.ConcreteModel, objective: float | None = None) -> ModelSolution:
    """The solution held in the model's variables; ``objective`` if the solver reported it."""
    net: Network = m.grid
    base = net.base_mva
    steps = np.array([int(round(pyo.value(m.n[k]))) for k in m.K], dtype=int)
    svc = np.array([pyo.value(m.qsvc[s]) * base for s in m.S], dtype=float)
    ids = net.bus_ids
    p_free = {int(ids[i]): (m.p_sched[i].value + m.pfree[i].value) * base for i in m.FREEP}
    return ModelSolution(
        bank_steps=steps,
        svc_mvar=svc,
        p_free_mw=p_free,
        vm_pu={int(ids[i]): float(pyo.value(m.vm[i])) for i in m.BUS},
        va_rad={int(ids[i]): float(pyo.value(m.va[i])) for i in m.BUS},
        objective=float(pyo.value(m.objective)) if objective is None else objective,
    )


class ModelSnapshot:
    """Values of every variable of a model, to restore a known good point."""

    def __init__(self, m: pyo.ConcreteModel) -> None:
        self.values = [(v, v.value) for v in m.component_data_objects(pyo.Var, descend_into=True)]

    def restore(self) -> None:
        for v, x in self.values:
            v.set_value(x, skip_validation=True)


_PARAMETERS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
"""model -> the names of its variable components that the solvers take as parameters"""


def declare_parameters(m: pyo.ConcreteModel, *names: str) -> None:
    """Mark held variable components of ``m`` as data: the NL session passes them to the solvers as
    parameters, so nothing is differentiated in them (a penalty matrix held entry by entry would
    otherwise put a variable per entry into every Hessian).  Never read by a solve's result."""
    _PARAMETERS.setdefault(m, set()).update(names)


def parameters(m: pyo.ConcreteModel) -> list[pyo.Var]:
    """The variables :func:`declare_parameters` marked, entry by entry."""
    return [v for name in sorted(_PARAMETERS.get(m, ())) for v in getattr(m, name).values()]


def start_at(m: pyo.ConcreteModel, vm: np.ndarray, va: np.ndarray, p_pu: np.ndarray, q_pu: np.ndarray) -> None:
    """Put the model's voltages (pu, rad) and generator outputs at a power flow's point: ``p_pu`` and
    ``q_pu`` are its net injections per bus position (pu); the free generators' share is what the
    step's schedule leaves (call after :func:`set_step_data`; the devices' Q is left to the solver)."""
    for i in m.BUS:
        m.vm[i].set_value(float(vm[i]), skip_validation=True)
        m.va[i].set_value(float(va[i]), skip_validation=True)
    for i in m.FREEP:
        m.pfree[i].set_value(float(p_pu[i] - m.p_sched[i].value), skip_validation=True)
    for i in m.FREEQ:
        m.qgen[i].set_value(float(q_pu[i] - m.q_sched[i].value), skip_validation=True)


def hold(var: pyo.Var, value: float) -> None:
    """Hold a step-data variable at ``value`` through equal bounds (it stays in the NL structure)."""
    var.setlb(value)
    var.setub(value)
    var.set_value(value, skip_validation=True)


def stability_slack(m: pyo.ConcreteModel) -> float:
    """The stability block's summed slack at the model's current point (pu V per pu Q; 0 without it)."""
    return float(sum(v.value or 0.0 for v in m.s_slack.values())) if hasattr(m, "s_slack") else 0.0


@contextmanager
def hard_stability(m: pyo.ConcreteModel, on: bool = True) -> Iterator[None]:
    """Within: (``on``) the stability block's slacks held at 0, its bounds hard; released after.

    Branch and bound over the soft block explores the regions the hard block would prune as
    infeasible; where the step's relaxation needs no slack, the tree runs on the hard block."""
    slacks = list(m.s_slack.values()) if on and hasattr(m, "s_slack") else []
    for v in slacks:
        hold(v, 0.0)
    try:
        yield
    finally:
        for v in slacks:
            v.setub(None)


def relax_integers(m: pyo.ConcreteModel, relax: bool = True) -> None:
    """Make the bank steps continuous (``relax``) or integer again (Pyomo-side, for SCIP)."""
    for k in m.K:
        m.n[k].domain = pyo.Reals if relax else pyo.Integers
    m.structure_version += 1


def fix_steps(m: pyo.ConcreteModel, steps: np.ndarray | None) -> None:
    """Fix the bank steps to ``steps``, or free them (``None``) (Pyomo-side, for SCIP)."""
    for k in m.K:
        if steps is None:
            m.n[k].unfix()
        else:
            m.n[k].fix(int(steps[k]))
    m.structure_version += 1


def weight_key(m: pyo.ConcreteModel) -> tuple:
    """What, besides bounds, the NL of ``m`` depends on: the weights and the fixed-variable pattern."""
    return tuple(pyo.value(getattr(m, w)) for w in Weights.MODEL_WEIGHTS) + (
        m.structure_version,
    )


def objective_terms(
    weights: Weights,
    devices: DeviceSet,
    vm_pu: np.ndarray,
    vmin_pu: np.ndarray,
    vmax_pu: np.ndarray,
    steps: np.ndarray,
    prev_steps: np.ndarray,
    svc_mvar: np.ndarray,
    first_step: bool,
    injection_sum_pu: float | None = None,
) -> dict[str, float]:
    """The objective's terms at a decision and voltages (numpy): ``band``, ``switching``,
    ``compensation``, ``svc``, and with ``injection_sum_pu`` (the plant's sum of injections, pu:
    its losses) ``losses`` and ``flatness``."""
    eps = band_excess(vm_pu, vmin_pu, vmax_pu)
    step_pu = np.array([b.step_mvar for b in devices.banks]) / devices.s_base_mva
    q = steps * step_pu if len(steps) else np.zeros(0)
    qp = prev_steps * step_pu if len(steps) else np.zeros(0)
    qs = np.asarray(svc_mvar) / devices.s_base_mva
    terms = {"band": weights.w_v * np.sum(eps**2),
             "switching": weights.switch_weight(first_step) * np.sum((q - qp) ** 2),
             "compensation": weights.w_comp * np.sum(q**2),
             "svc": weights.w_svc * np.sum(np.array([s.cost for s in devices.svcs]) * qs**2 if len(qs) else 0.0)}
    if injection_sum_pu is not None:
        terms.update(losses=weights.w_loss * injection_sum_pu, flatness=weights.w_flat * np.sum((vm_pu - 1.0) ** 2))
    return {k: float(v) for k, v in terms.items()}


def study_objective(
    weights: Weights,
    devices: DeviceSet,
    vm_pu: np.ndarray,
    vmin_pu: np.ndarray,
    vmax_pu: np.ndarray,
    steps: np.ndarray,
    prev_steps: np.ndarray,
    svc_mvar: np.ndarray,
    first_step: bool,
    injection_sum_pu: float | None = None,
) -> float:
    """The objective evaluated at a decision and voltages (numpy).

    Without ``injection_sum_pu``: the study's objective (no loss, no flatness term).  With it
    (the plant's sum of injections, pu = its losses): the whole objective, comparable across
    controllers.
    """
    return float(sum(objective_terms(weights, devices, vm_pu, vmin_pu, vmax_pu, steps, prev_steps, svc_mvar,
                                     first_step, injection_sum_pu).values()))
