"""The pieces of ``exchange``'s integer round: the switching-cost envelope, the value-function
curvature of a zone, and how a zone adds up its neighbours' curvature."""

from __future__ import annotations

import dataclasses

import numpy as np
import pyomo.environ as pyo
import pytest

from voltzone.agents.coordination import (
    ConsensusState,
    Coordination,
    add_consensus_terms,
    combined_curvature,
    coordination_variables,
    free_boundary,
    load_consensus,
    shared_variables,
    target_variables,
)
from voltzone.agents.zone_model import region, shared_buses
from voltzone.control import formulation as F
from voltzone.control.backends import solve
from voltzone.control.controllers import OptimalController
from voltzone.control.envelope import envelope, value_curvature
from voltzone.grid.powerflow import run_pf
from voltzone.orchestrator.runs import RunConfig, prepare
from voltzone.zones.model import make_zones


@pytest.fixture(scope="module")
def heavy():
    prep = prepare(RunConfig(profile="light", steps=2, progress=False))
    net = prep.case.network
    zoning = make_zones(net, prep.devices, 3, pf=run_pf(net, *prep.case.injections("light", 0)))
    return prep, zoning


def _whole(prep, envelope: bool):
    net = prep.case.network
    m = F.build_model(net, prep.devices, prep.weights, switch_envelope=envelope)
    p, q = prep.injections[1]
    F.set_step_data(m, p, q, prep.devices.initial_steps(), prep.weights, first_step=False)
    return m


def test_switch_envelope_costs_the_same_at_whole_steps_and_relaxes_tighter(heavy) -> None:
    prep, _ = heavy
    quad, env = _whole(prep, False), _whole(prep, True)
    start = prep.devices.initial_steps()
    rng = np.random.default_rng(3)
    lo = np.array([b.min_steps for b in prep.devices.banks])
    hi = np.array([b.max_steps for b in prep.devices.banks])
    for moves in (np.zeros_like(start), rng.integers(-2, 3, size=len(start))):
        steps = np.clip(start + moves, lo, hi)
        a = solve(quad, prep.options, 60.0, fixed_steps=steps)
        b = solve(env, prep.options, 60.0, fixed_steps=steps)
        assert a.has_solution and b.has_solution
        # equal up to Ipopt's accuracy: it relaxes every bound by 1e-8, and the ~400 segments, weighted
        # by up to 2j - 1 = 23, may sum to about -1e-4 where no bank moves
        assert b.objective == pytest.approx(a.objective, abs=2e-4)
        # the envelope's cost term at those steps is q^2 m^2, the quadratic form's
        assert float(env.cost_switch()) == pytest.approx(float(quad.cost_switch()), rel=1e-4, abs=2e-4)
    ra = solve(quad, prep.options, 60.0, "ipopt")
    rb = solve(env, prep.options, 60.0, "ipopt")
    assert ra.has_solution and rb.has_solution
    # both relax the same integer problem; the envelope never lies below the quadratic form
    assert rb.objective >= ra.objective - 1e-7


def _zone_model(prep, zoning, zone_id: int):
    net = prep.case.network
    zone = zoning.zones[zone_id]
    inside, ring = region(zone, net, 0)
    ctrl = OptimalController(net, prep.devices, prep.weights, prep.options, F.Scope(inside, ring),
                             name=f"zone{zone_id}")
    m = ctrl.model
    shared = shared_buses(zoning, net)[zone_id]
    idx = net.bus_index
    add_consensus_terms(m, [idx[b] for b in shared], curvature=True)
    free_boundary(m)
    p, q = prep.injections[1]
    F.set_step_data(m, p, q, ctrl.local_steps(prep.devices.initial_steps()), prep.weights, first_step=False)
    pf = run_pf(net, p, q)
    for b in (*inside, *ring):
        m.vm[idx[b]].set_value(float(pf.vm_pu[idx[b]]), skip_validation=True)
        m.va[idx[b]].set_value(float(pf.va_rad[idx[b]]), skip_validation=True)
    state = ConsensusState(shared, {b: float(pf.vm_pu[idx[b]]) for b in shared},
                           {b: float(pf.va_rad[idx[b]]) for b in shared},
                           dict.fromkeys(shared, 0.0), dict.fromkeys(shared, 0.0))
    return m, state


@pytest.mark.parametrize("kkt", ["dense", "sparse"])
def test_zone_curvature_matches_the_solver_response_to_moved_targets(heavy, kkt) -> None:
    """value_curvature's KKT solution against finite differences of re-solved NLPs, with the KKT
    system solved dense (a small zone's default) and by sparse LU (a large zone's); the same for the
    watched voltages' and SVC outputs' sensitivities and the voltages' compliance (the Newton
    model's walls: the band, and the SVCs' reactive limits)."""
    prep, zoning = heavy
    prep = dataclasses.replace(prep, options=dataclasses.replace(
        prep.options, dense_kkt_max=10**9 if kkt == "dense" else 0))
    rho = 1e4
    m, state = _zone_model(prep, zoning, 0)
    for k in m.K:  # bank steps held where they are, as the agent holds its relaxed steps
        F.hold(m.n[k], float(m.n[k].value))
    load_consensus(m, dataclasses.replace(state, rho=rho))
    assert solve(m, prep.options, 60.0, "ipopt").has_solution
    held = [(v, float(v.value)) for v in coordination_variables(m)] + [(m.n[k], float(m.n[k].value)) for k in m.K]
    own = [m.vm[i] for i in m.OWN]
    svcs = [m.qsvc[s] for s in m.S]
    assert svcs
    full = envelope(m, prep.options, 60.0, held, target_variables(m), shared_variables(m), rho, watched=own + svcs)
    h = value_curvature(m, prep.options, 60.0, held, target_variables(m), shared_variables(m), rho)
    assert h is not None and full is not None
    n = len(h)
    assert np.allclose(h, h.T) and np.linalg.eigvalsh(h).min() >= -1e-6
    env = h @ np.linalg.inv(np.eye(n) + h / rho)  # back to the envelope's Hessian rho (I - ds/dz)

    targets, copies = target_variables(m), shared_variables(m)
    base_z = np.array([t.value for t in targets])

    def copies_at(z):
        for t, v in zip(targets, z, strict=True):
            F.hold(t, float(v))
        assert solve(m, prep.options, 60.0, "ipopt").has_solution
        return np.array([c.value for c in copies]), np.array([v.value for v in own + svcs])

    delta = 1e-4
    s0, v0 = copies_at(base_z)
    ds = np.empty((n, n))
    dv = np.empty((len(own) + len(svcs), n))
    for c in range(n):
        z = base_z.copy()
        z[c] += delta
        s1, v1 = copies_at(z)
        ds[:, c], dv[:, c] = (s1 - s0) / delta, (v1 - v0) / delta
    env_fd = rho * (np.eye(n) - ds)
    assert np.allclose(0.5 * (env_fd + env_fd.T), env, atol=1e-2 * rho)
    # the watched voltages of the zone's own buses (the Newton model's walls) move as the re-solves say
    assert np.allclose(full.watched, v0, atol=1e-6)
    assert np.allclose(full.watched_sensitivity, dv, atol=2e-2), np.abs(full.watched_sensitivity - dv).max()
    assert np.abs(dv[len(own):]).max() > 0.1  # the SVCs answer the targets: their rows are no zeros
    # ... and their compliance is their response to a force: the consensus multiplier of an owned
    # shared bus is a linear force -lambda on its voltage, so dV/dlambda = -compliance
    owned = set(m.OWN)
    i = next(i for i in m.SH if i in owned)
    k = list(m.OWN).index(i)
    lam0, dl = float(m.l_vm[i].value), 1e-2
    F.hold(m.l_vm[i], lam0 + dl)
    _, v1 = copies_at(base_z)
    F.hold(m.l_vm[i], lam0)
    assert full.watched_compliance[k] > 0.0
    assert (v1[k] - v0[k]) / dl == pytest.approx(-full.watched_compliance[k], rel=5e-2)


def test_warm_started_ipopt_reaches_the_cold_solution_on_moved_targets(heavy) -> None:
    """A warm start (the last solve's multipliers, a tiny barrier) must land on the same optimum as
    Ipopt's default start, solve after solve, as the targets move the way consensus rounds move them."""
    from voltzone.control.backends import session

    prep, zoning = heavy
    m, state = _zone_model(prep, zoning, 1)
    load_consensus(m, state)
    assert solve(m, prep.options, 60.0, "ipopt").has_solution
    sess, _ = session(m)
    assert sess.multipliers is not None
    targets, copies = target_variables(m), shared_variables(m)
    rng = np.random.default_rng(5)
    for _ in range(4):
        for t in targets:
            F.hold(t, float(t.value) + float(rng.uniform(-3e-3, 3e-3)))
        start = [(v, v.value) for v in m.component_data_objects(pyo.Var)]
        warm = solve(m, prep.options, 60.0, "ipopt", warm=True)
        warm_copies = np.array([c.value for c in copies])
        for v, x in start:
            v.set_value(x, skip_validation=True)
        cold = solve(m, prep.options, 60.0, "ipopt")
        assert warm.has_solution and cold.has_solution
        assert warm.objective == pytest.approx(cold.objective, rel=1e-6, abs=1e-8)
        assert np.allclose(warm_copies, [c.value for c in copies], atol=1e-6)
    assert sess.warm_fallbacks == 0


def test_combined_curvature_adds_the_neighbours_on_the_shared_copies() -> None:
    # this zone shares buses 1 and 2; zone 5 shares 2 and 3; zone 6 shares 1 and sent nothing
    shared = [1, 2]
    shared_of = {4: [1, 2], 5: [2, 3], 6: [1]}
    h5 = np.array([[40.0, 0.0, 5.0, 0.0],   # order: V2, V3, theta2, theta3
                   [0.0, 90.0, 0.0, 0.0],
                   [5.0, 0.0, 30.0, 0.0],
                   [0.0, 0.0, 0.0, 70.0]])
    q = combined_curvature(shared, shared_of, {5: h5, 6: None}, rho=1e3)
    # own order: V1, V2, theta1, theta2
    want = np.array([[1e3, 0.0, 0.0, 0.0],
                     [0.0, 40.0, 0.0, 5.0],
                     [0.0, 0.0, 1e3, 0.0],
                     [0.0, 5.0, 0.0, 30.0]])
    assert np.allclose(q, want)
    # an indefinite sum is clipped to [curvature_floor, rho_max]
    bad = np.diag([-5.0, 1e9, 0.0, 2.0])
    w = np.linalg.eigvalsh(combined_curvature(shared, {4: shared, 5: shared}, {5: bad}, rho=1.0))
    c = Coordination()
    assert w.min() == pytest.approx(c.curvature_floor) and w.max() == pytest.approx(c.rho_max)


@pytest.mark.parametrize("rank", [24, 3])
def test_the_penalty_held_as_directions_is_the_full_matrix_up_to_its_rank(heavy, monkeypatch, rank) -> None:
    """Above FULL_CURVATURE_MAX shared copies the integer round's penalty matrix is held as a floor
    and CURVATURE_RANK directions, none of them differentiated (solver parameters).  With at least as
    many directions as the matrix has eigenvalues above its least, the zone solves to the full
    matrix's point and objective; with fewer (3), the weaker directions are held at the next
    eigenvalue, which the penalty's value at that point shows."""
    import voltzone.agents.coordination as C
    from voltzone.control.backends import session

    prep, zoning = heavy
    full, state = _zone_model(prep, zoning, 0)
    monkeypatch.setattr(C, "FULL_CURVATURE_MAX", 0)
    monkeypatch.setattr(C, "CURVATURE_RANK", rank)
    low, _ = _zone_model(prep, zoning, 0)
    n = 2 * len(state.shared)
    assert 0 < n - 1 <= 24  # 24 directions hold every eigenvalue above the least
    u, _ = np.linalg.qr(np.random.default_rng(3).normal(size=(n, n)))
    w = np.geomspace(30.0, 3e4, n)
    q = (u * w) @ u.T
    for m in (full, low):
        load_consensus(m, state)
        C.load_curvature(m, q)
        assert solve(m, prep.options, 60.0, "ipopt").has_solution
    sess = session(low)[0]
    assert len(sess.parameters) == 1 + rank + n * rank and not {id(v) for v in sess.parameters} & sess.position.keys()
    d = np.array([v.value for v in shared_variables(low)]) - np.array([v.value for v in target_variables(low)])
    held = float(pyo.value(low.q_floor)) * d @ d + sum(
        float(pyo.value(low.q_w[k])) * float(pyo.value(low.q_r[k])) ** 2 for k in low.QR)
    assert float(pyo.value(low.q_floor)) == pytest.approx(w[-rank - 1] if rank < n - 1 else w[0])
    want = (u * np.maximum(w, w[-rank - 1] if rank < n - 1 else w[0])) @ u.T
    assert 0.5 * held == pytest.approx(0.5 * d @ want @ d, rel=1e-6)
    if rank >= n - 1:
        assert pyo.value(low.objective) == pytest.approx(pyo.value(full.objective), rel=1e-6)
        got = np.array([v.value for v in shared_variables(low)])
        assert np.allclose(got, [v.value for v in shared_variables(full)], atol=1e-6)


def test_newton_step_reaches_the_minimum_of_quadratic_zones() -> None:
    """Two zones share bus 7 with V_A = (V-1)^2 + 2 (th-0.1)^2 and V_B = 3 (V-2)^2 + th^2, from z = 0."""
    from voltzone.agents.coordination import model_decrease, newton_step

    shared_of = {0: [7], 1: [7]}
    data = {0: (np.diag([2.0, 4.0]), np.array([-2.0, -0.4])), 1: (np.diag([6.0, 2.0]), np.array([-12.0, 0.0]))}
    dv, da = newton_step(shared_of, data, damping=0.0, max_step=10.0)[7]
    assert dv == pytest.approx(14.0 / 8.0) and da == pytest.approx(0.4 / 6.0)
    # the model is exact on quadratics: 13.02 at z = 0, 0.756667 at the minimum (by hand)
    drop = model_decrease(shared_of, data, {7: (dv, da)})
    assert drop == pytest.approx(13.02 - (0.75**2 + 2 * (0.4 / 6 - 0.1) ** 2 + 3 * 0.25**2 + (0.4 / 6) ** 2))
    assert model_decrease(shared_of, data, {7: (0.0, 0.0)}) == 0.0
    damped = newton_step(shared_of, data, damping=8.0, max_step=10.0)[7]
    assert damped[0] == pytest.approx(14.0 / 16.0)  # (8 + 8) dV = 14
    capped = newton_step(shared_of, data, damping=0.0, max_step=0.5)[7]
    assert max(abs(capped[0]), abs(capped[1])) == pytest.approx(0.5)
    assert capped[1] / capped[0] == pytest.approx(da / dv)  # scaled, not clipped per component
    # a non-convex zone's negative curvature is not followed uphill
    bent = {0: (np.diag([-50.0, 4.0]), np.array([-2.0, -0.4])), 1: (np.diag([6.0, 2.0]), np.array([-12.0, 0.0]))}
    dv_bent, _ = newton_step(shared_of, bent, damping=0.0, max_step=10.0)[7]
    assert dv_bent > 0  # still downhill: the summed curvature -44 is taken as 0 (plus the floor)


def test_the_newton_model_stops_at_a_wall_its_curvature_does_not_see() -> None:
    """One zone, bus 7: V(z) = (dV - 1)^2 / 2 plus a band wall 1e6 max(0, dV - 0.1)^2 that the envelope's
    active set leaves out.  Without the wall the model steps to dV = 1; with it to the minimum of the
    piecewise quadratic, (1 + 2e5) / (1 + 2e6) (by hand), and predicts the decrease there."""
    from voltzone.agents.coordination import NewtonModel, Walls

    shared_of = {0: [7]}
    data = {0: (np.eye(2), np.array([-1.0, 0.0]))}
    wall = Walls(np.array([-0.1]), np.array([1e6]), np.array([[1.0, 0.0]]))
    assert NewtonModel(shared_of, data).step(0.0, 10.0)[7][0] == pytest.approx(1.0)
    model = NewtonModel(shared_of, data, {0: wall})
    dv, da = model.step(0.0, 10.0)[7]
    assert dv == pytest.approx((1 + 2e5) / (1 + 2e6), rel=1e-9) and da == pytest.approx(0.0)
    assert model.decrease({7: (dv, 0.0)}) == pytest.approx(dv - 0.5 * dv**2 - 1e6 * (dv - 0.1) ** 2)
    assert model.decrease({7: (0.05, 0.0)}) == pytest.approx(0.05 - 0.5 * 0.05**2)  # inside: no wall cost
    # a wall out of reach of the largest step is not sent; the message form round-trips
    near = Walls.near(np.array([-0.05, -0.1]), np.array([[1.0, 0.0], [0.5, 0.5]]), 1e6, 0.08)
    assert list(near.margin) == [-0.05]  # -0.05 + 0.08 > 0, -0.1 + 0.08 < 0
    back = Walls.of_flat(near.flat(), 2)
    assert np.array_equal(back.rows, near.rows) and np.array_equal(back.weight, near.weight)
    assert Walls.of_flat(near.flat()[:-1], 2) is None  # a torn row
    assert Walls.of_flat([-0.1, -1.0, 1.0, 0.0], 2) is None  # a negative weight


def test_a_rejected_newton_step_is_cut_back_to_the_minimum_along_it() -> None:
    """The same two quadratic zones; the value along the full step d is taken to curve four times as
    much as the model says: f(t) = f0 + s t + 2 t^2 d'Kd.  The cut-back fraction is that
    quadratic's minimiser -s / (4 d'Kd) (by hand 0.25), clipped to [0.1, 0.5]; no fraction for a
    step that is no descent of the model."""
    from voltzone.agents.coordination import NewtonModel

    BACKTRACK = Coordination.backtrack

    shared_of = {0: [7], 1: [7]}
    data = {0: (np.diag([2.0, 4.0]), np.array([-2.0, -0.4])), 1: (np.diag([6.0, 2.0]), np.array([-12.0, 0.0]))}
    model = NewtonModel(shared_of, data)
    d = model.step(0.0, 10.0)  # the Newton step: s = -d'Kd, so the minimiser is at t = 1/4
    dz = model.vector(d)
    s, curv = float(model.grad @ dz), float(dz @ model.k_mat @ dz)
    assert s == pytest.approx(-curv)
    f0 = 13.02
    assert model.backtrack(d, f0, f0 + s + 2.0 * curv) == pytest.approx(0.25)
    # a huge rise is cut to the lower bound, a small one to the upper
    assert model.backtrack(d, f0, f0 + 1e6) == pytest.approx(BACKTRACK[0])
    assert model.backtrack(d, f0, f0 + s + 0.6 * curv) == pytest.approx(BACKTRACK[1])
    # uphill along the model: no fraction
    assert model.backtrack({b: (-dv, -da) for b, (dv, da) in d.items()}, f0, f0 + 1.0) is None
    # one decomposition serves several steps; newton_step gives the same numbers
    from voltzone.agents.coordination import newton_step

    assert model.step(8.0, 10.0)[7] == pytest.approx(newton_step(shared_of, data, 8.0, 10.0)[7])


def test_held_step_gradient_and_curvature_bound_every_single_step_move(heavy) -> None:
    """The gradient a held-step solve reports matches central differences of the continuous problem
    with the steps held at n +- h (bounds moved, solved from scratch); the curvature is the switching
    and compensation weights times the bank size squared, by hand; and g d + c d^2 stays below the
    re-solved change of every single-step move (the descent's pruning rule)."""
    prep, _ = heavy
    m = _whole(prep, False)
    start = prep.devices.initial_steps()
    at = solve(m, prep.options, 60.0, fixed_steps=start)
    assert at.has_solution and at.step_gradient is not None
    base = prep.devices.s_base_mva
    w = pyo.value(m.w_switch) + pyo.value(m.w_comp)
    want = np.array([w * (b.step_mvar / base) ** 2 for b in prep.devices.banks])
    np.testing.assert_allclose(at.step_curvature, want, rtol=1e-9)
    h = 1e-3
    for k in (0, len(start) // 2, len(start) - 1):
        values = []
        for d in (-h, h):
            for j in m.K:
                F.hold(m.n[j], float(start[j]) + (d if j == k else 0.0))
            r = solve(m, prep.options, 60.0, "ipopt")  # continuous: steps held by bounds only
            assert r.has_solution
            values.append(r.objective)
        fd = (values[1] - values[0]) / (2 * h)
        assert abs(at.step_gradient[k] - fd) <= 1e-6 + 1e-3 * abs(fd), (k, at.step_gradient[k], fd)
    F.set_step_data(m, *prep.injections[1], prep.devices.initial_steps(), prep.weights, first_step=False)
    lo = np.array([b.min_steps for b in prep.devices.banks])
    hi = np.array([b.max_steps for b in prep.devices.banks])
    for k in m.K:
        m.n[k].setlb(lo[k])
        m.n[k].setub(hi[k])
    for k in range(len(start)):
        for d in (-1, 1):
            if lo[k] <= start[k] + d <= hi[k]:
                trial = start.copy()
                trial[k] += d
                r = solve(m, prep.options, 60.0, fixed_steps=trial)
                bound = at.step_gradient[k] * d + at.step_curvature[k]
                assert r.has_solution and bound <= r.objective - at.objective + 1e-7, (k, d)


def test_local_search_ends_at_a_point_no_single_step_move_improves() -> None:
    """On the whole 16-bus grid, heavy hour, from one step on every bank: the descent moves (the
    start costs 29.8, far above), the result is no worse than the start, and every bank moved one
    step either way (re-solved from scratch) is no better."""
    from voltzone.control.descent import local_search

    prep = prepare(RunConfig(profile="heavy", steps=2, progress=False))
    m = _whole(prep, False)
    start = np.ones(len(prep.devices.banks), dtype=int)
    lo = np.array([b.min_steps for b in prep.devices.banks])
    hi = np.array([b.max_steps for b in prep.devices.banks])
    first = solve(m, prep.options, 60.0, fixed_steps=start)
    found = local_search(m, prep.options, 60.0, start)
    assert first.has_solution and found is not None
    steps, there = found
    best = solve(m, prep.options, 60.0, fixed_steps=steps)
    assert there.objective == pytest.approx(best.objective, abs=1e-7)  # the solve it returns is the one there
    assert not np.array_equal(steps, start) and best.objective < first.objective - 1.0
    relaxed = solve(m, prep.options, 60.0, "ipopt")  # far below: the descent ended by local minimality
    assert relaxed.objective + prep.options.absolute_gap < best.objective
    for k in range(len(steps)):
        for d in (-1, 1):
            trial = steps.copy()
            trial[k] += d
            if lo[k] <= trial[k] <= hi[k]:
                r = solve(m, prep.options, 60.0, fixed_steps=trial)
                assert not r.has_solution or r.objective >= best.objective - 1e-6, (k, d)


def test_newton_rounds_settle_at_the_minimum_of_quadratic_zones_within_the_trust_region() -> None:
    """The same two zones (V_A = (V-1)^2 + 2 (th-0.1)^2, V_B = 3 (V-2)^2 + th^2, minimum V = 1.75,
    th = 1/15), iterated as the agents do, with no messages and no clock: the trust radius starts at
    ``newton_max_step`` and doubles after each whole-radius step up to ``newton_max_radius``, so the
    targets walk to the minimum and settle there."""
    from voltzone.agents.coordination import Coordination, NewtonRounds

    shared_of = {0: [7], 1: [7]}
    h = {0: np.diag([2.0, 4.0]), 1: np.diag([6.0, 2.0])}
    centre = {0: np.array([1.0, 0.1]), 1: np.array([2.0, 0.0])}
    c = Coordination()
    rounds = NewtonRounds.start(c, {7: (0.0, 0.0)}, ({}, {}))
    radii = []
    for _ in range(200):
        z = np.array(rounds.targets[7])
        data = {j: (h[j], h[j] @ (z - centre[j])) for j in h}
        total = sum(0.5 * (z - centre[j]) @ h[j] @ (z - centre[j]) for j in h)
        radii.append(rounds.radius)
        if rounds.advance(shared_of, data, total, True, settle_tol=1e-9, kink_tol=1e-4, step_tol=1e-7):
            break
    else:
        pytest.fail("the Newton rounds did not settle")
    assert rounds.targets[7] == pytest.approx((1.75, 1.0 / 15.0), abs=1e-6)
    assert radii[0] == c.newton_max_step and max(radii) == c.newton_max_radius
    assert all(b <= 2 * a for a, b in zip(radii, radii[1:], strict=False))  # doubling at most


def test_the_candidate_search_skips_what_was_agreed_and_keeps_the_cheapest() -> None:
    """The bookkeeping every zone runs alike, with no messages: a fixed candidate whose steps were
    agreed already takes no round, the cheapest agreed candidate wins, and one within the gap of the
    relaxed value ends the search."""
    from voltzone.agents.candidates import Candidate, CandidateSearch
    from voltzone.control.options import SolverOptions

    held, rounded = ((0, ((3, 1),)), (1, ((7, 0),))), ((0, ((3, 2),)), (1, ((7, 0),)))
    search = CandidateSearch(integer_left=2, fixed=[np.array([1]), np.array([2])], configs=[held, rounded])
    search.agreed(5.0, "pass 1", 1e-5, rounded)  # an integer pass found the rounded steps
    assert search.next_fixed().tolist() == [1] and search.kind == Candidate.FIXED
    assert search.next_fixed() is None  # "rounded" was agreed already
    search.agreed(4.0, "held", 2e-5, held)
    assert search.best() == ("held", 2e-5) and search.cheapest() == 4.0
    opts = SolverOptions(absolute_gap=0.1)
    search.relaxed_value = 3.8
    assert not search.within_gap(opts)
    search.relaxed_value = 3.95
    assert search.within_gap(opts)
    search.end()
    assert search.integer_left == 0 and search.next_fixed() is None


def test_swap_candidates_pair_banks_of_different_zones_by_their_first_order_change() -> None:
    """From the cheapest agreed configuration and its banks' slopes: one bank a step up and a bank of
    another zone a step down, where g_up - g_down + c_up + c_down is below minus the threshold,
    lowest first, within the banks' limits, and never a capacitor step added at one and a reactor
    step at the other; never twice from one configuration, never more than allowed, none without
    every zone's slopes."""
    from voltzone.agents.candidates import CandidateSearch, swap_bound

    config = ((0, ((1, 0), (2, 2))), (1, ((5, -1), (6, 0))))
    # per step up: 5 (a reactor out) saves 0.25, 6 saves 0.2; per step down: 2 saves 0.3, 1 saves 0.1
    slopes = {1: (0.1, 0.01), 2: (0.3, 0.01), 5: (-0.25, 0.01), 6: (-0.2, 0.01)}
    assert swap_bound(slopes, 5, 2) == pytest.approx(-0.25 - 0.3 + 0.02)
    lo, hi = dict.fromkeys((1, 2, 5, 6), -5), dict.fromkeys((1, 2, 5, 6), 7)
    search = CandidateSearch(integer_left=0, swaps_left=3)
    search.agreed(2.0, "dear", 1e-5, ((0, ((1, 0), (2, 0))), (1, ((5, 0), (6, 0)))), None)
    assert search.swaps(lo, hi, 0.01) == []  # the cheapest is unknown without slopes
    search.agreed(1.0, "cheap", 1e-5, config, slopes)
    # up 5 / down 2: -0.53 (a reactor and a capacitor out); up 6 / down 2: -0.48 (a capacitor moved);
    # up 5 / down 1: -0.33 (a reactor moved); up 6 / down 1: -0.28 but a capacitor in at 6 and a
    # reactor in at 1: no swap; up 1 or 2 / down 5 or 6: positive, and circles too
    assert search.swaps(lo, hi, 0.4) == [((0, ((1, 0), (2, 1))), (1, ((5, 0), (6, 0)))),
                                         ((0, ((1, 0), (2, 1))), (1, ((5, -1), (6, 1))))]
    assert search.swaps_left == 1 and search.swaps(lo, hi, 0.01) == []  # that configuration is done
    search.agreed(0.5, "cheaper", 1e-5, ((0, ((1, 0), (2, 1))), (1, ((5, 0), (6, 0)))), slopes)
    assert search.swaps(lo, hi, 0.01) == [((0, ((1, 0), (2, 0))), (1, ((5, 1), (6, 0))))]  # capped at 1
    assert search.swaps_left == 0
    limited = CandidateSearch(integer_left=0, swaps_left=5)
    limited.agreed(1.0, "cheap", 1e-5, config, slopes)
    assert limited.swaps(lo, {**hi, 5: -1}, 0.01) == [((0, ((1, 0), (2, 1))), (1, ((5, -1), (6, 1))))]


def test_move_candidates_move_one_bank_a_step_by_its_first_order_change() -> None:
    """From the cheapest agreed configuration and its banks' slopes: one bank a step up or down, where
    g d + c d^2 is below minus the threshold, lowest first, within the bank's limits; never twice
    from one configuration, never more than allowed, none without every zone's slopes."""
    from voltzone.agents.candidates import CandidateSearch, move_bound

    config = ((0, ((1, 0), (2, 2))), (1, ((5, -1),)))
    slopes = {1: (0.1, 0.01), 2: (0.3, 0.02), 5: (-0.25, 0.01)}
    assert move_bound(slopes, 2, -1) == pytest.approx(-0.3 + 0.02)
    lo, hi = dict.fromkeys((1, 2, 5), -5), dict.fromkeys((1, 2, 5), 7)
    search = CandidateSearch(integer_left=0, moves_left=3)
    search.agreed(2.0, "dear", 1e-5, ((0, ((1, 0), (2, 0))), (1, ((5, 0),))), slopes)
    search.agreed(1.0, "cheap", 1e-5, config, None)
    assert search.moves(lo, hi, 0.01) == []  # the cheapest one's slopes are unknown
    search = CandidateSearch(integer_left=0, moves_left=3)
    search.agreed(1.0, "cheap", 1e-5, config, slopes)
    # 2 down: -0.28; 5 up: -0.24; 1 down: -0.09, not below -0.1; 1 or 2 up and 5 down rise
    assert search.moves(lo, hi, 0.1) == [((0, ((1, 0), (2, 1))), (1, ((5, -1),))),
                                         ((0, ((1, 0), (2, 2))), (1, ((5, 0),)))]
    assert search.moves_left == 1 and search.moves(lo, hi, 0.0) == []  # that configuration is done
    search.agreed(0.5, "cheaper", 1e-5, ((0, ((1, 0), (2, 1))), (1, ((5, -1),))), slopes)
    assert search.moves(lo, {**hi, 2: 1}, 0.0) == [((0, ((1, 0), (2, 0))), (1, ((5, -1),)))]  # capped at 1
    assert search.moves_left == 0
    limited = CandidateSearch(integer_left=0, moves_left=5)
    limited.agreed(1.0, "cheap", 1e-5, config, slopes)
    # 2 at its lowest, 5 at its highest: only 1 down (-0.09) is left
    assert limited.moves({**lo, 2: 2}, {**hi, 5: -1}, 0.05) == [((0, ((1, -1), (2, 2))), (1, ((5, -1),)))]


def test_revert_candidates_put_back_one_switched_bank_at_a_time() -> None:
    """From the cheapest agreed configuration, one candidate per bank it switched (in bus order), the
    others as they are; never twice from the same configuration, never more than allowed, none once
    the search ends."""
    from voltzone.agents.candidates import Candidate, CandidateSearch

    prev = {3: 1, 4: 0, 7: 0}
    dear, cheap = ((0, ((3, 1), (4, 1))), (1, ((7, 0),))), ((0, ((3, 2), (4, 1))), (1, ((7, -1),)))
    search = CandidateSearch(integer_left=0, reverts_left=5)
    assert search.reverts(prev) == []  # nothing agreed yet
    search.agreed(2.0, "dear", 1e-5, dear)
    search.agreed(1.0, "cheap", 1e-5, cheap)
    assert search.reverts(prev) == [((0, ((3, 1), (4, 1))), (1, ((7, -1),))),
                                    ((0, ((3, 2), (4, 0))), (1, ((7, -1),))),
                                    ((0, ((3, 2), (4, 1))), (1, ((7, 0),)))]
    assert search.reverts_left == 2 and search.reverts(prev) == []  # that configuration is done
    search.agreed(0.5, "cheaper", 1e-5, ((0, ((3, 2), (4, 0))), (1, ((7, -1),))))
    assert len(search.reverts(prev)) == 2 and search.reverts_left == 0  # capped: 3 and 7 of 3 switched
    search.fixed, search.configs, search.queued = [np.array([2, 1])], [dear], Candidate.REVERT
    assert search.next_fixed() is None  # agreed already: no round
    search.agreed(0.4, "best", 1e-5, ((0, ((3, 1), (4, 1))), (1, ((7, 0),))))
    search.reverts_left = 3
    search.end()
    assert search.reverts(prev) == []
