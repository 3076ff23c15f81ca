"""Physics invariants of the power flow on random small connected networks."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from voltzone.errors import PowerFlowError
from voltzone.grid.network import Branch, Bus, BusType, Load, Network
from voltzone.grid.powerflow import run_pf


@st.composite
def networks(draw, shift: bool = False) -> Network:
    n = draw(st.integers(2, 9))
    buses = [
        Bus(id=i + 1, name=f"b{i + 1}", base_kv=400.0, type=BusType.REF if i == 0 else BusType.PQ) for i in range(n)
    ]
    branches = []
    # a random spanning tree keeps the network connected, extra chords add meshes
    for i in range(1, n):
        j = draw(st.integers(0, i - 1))
        branches.append((j, i))
    for _ in range(draw(st.integers(0, n))):
        a, b = draw(st.integers(0, n - 1)), draw(st.integers(0, n - 1))
        if a != b:
            branches.append((a, b))
    brs = []
    for k, (a, b) in enumerate(branches):
        brs.append(
            Branch(
                id=k + 1,
                from_bus=a + 1,
                to_bus=b + 1,
                r_pu=draw(st.floats(0.001, 0.02)),
                x_pu=draw(st.floats(0.01, 0.1)),
                b_pu=draw(st.floats(0.0, 0.1)),
                tap=draw(st.floats(0.95, 1.05)) if draw(st.booleans()) else 1.0,
                shift_deg=draw(st.sampled_from([0.0, 1.0, -1.0])) * draw(st.floats(1.0, 10.0)) if shift else 0.0,
            )
        )
    # light loading: at most 20 MW / 10 MVAr per bus on a 100 MVA base
    loads = [Load(bus=i + 1, p_mw=draw(st.floats(-20, 20)), q_mvar=draw(st.floats(-10, 10))) for i in range(1, n)]
    return Network(name="random", base_mva=100.0, buses=tuple(buses), branches=tuple(brs), loads=tuple(loads))


@settings(max_examples=60, deadline=None)
@given(networks())
def test_flat_start_converges_and_injections_sum_to_losses(net: Network) -> None:
    res = run_pf(net)
    assert res.iterations <= 10
    assert np.isclose(res.p_mw.sum(), res.losses_mw, atol=1e-6)
    assert res.losses_mw >= -1e-9  # passive branches never generate real power


@settings(max_examples=60, deadline=None)
@given(networks())
def test_ybus_symmetric_without_phase_shifters(net: Network) -> None:
    """Off-nominal taps keep Ybus symmetric too: Yft = Ytf when the shift is zero."""
    y = net.admittance.ybus
    assert abs(y - y.T).max() < 1e-12


@settings(max_examples=30, deadline=None)
@given(networks(shift=True))
def test_phase_shifters_break_symmetry_only_when_present(net: Network) -> None:
    y = net.admittance.ybus
    has_shift = any(br.shift_deg != 0.0 for br in net.branches)
    asym = abs(y - y.T).max()
    assert (asym > 1e-9) == has_shift


def test_nonconvergence_is_a_project_error() -> None:
    net = Network(
        name="overloaded",
        base_mva=100.0,
        buses=(Bus(1, "a", 400.0, BusType.REF), Bus(2, "b", 400.0)),
        branches=(Branch(1, 1, 2, 0.01, 0.1),),
        loads=(Load(2, 5000.0, 2000.0),),
    )
    with pytest.raises(PowerFlowError, match="did not converge|diverged|singular"):
        run_pf(net)


def test_island_without_reference_is_a_project_error() -> None:
    net = Network(
        name="islanded",
        base_mva=100.0,
        buses=(Bus(1, "a", 400.0, BusType.REF), Bus(2, "b", 400.0), Bus(3, "c", 400.0), Bus(4, "d", 400.0)),
        branches=(Branch(1, 1, 2, 0.01, 0.1), Branch(2, 3, 4, 0.01, 0.1)),
    )
    with pytest.raises(PowerFlowError, match=r"buses \[3, 4\] form an island"):
        run_pf(net)


def _case9_with_shift(deg: float) -> Network:
    from dataclasses import replace

    from voltzone.grid.cases import load_case

    net = load_case("case9").network  # branch 1 joins the reference bus 1 to bus 4, radially
    return replace(net, branches=tuple(replace(b, shift_deg=deg) if b.id == 1 else b for b in net.branches))


def test_dc_start_solves_a_grid_the_stored_start_cannot() -> None:
    """An 80 degree phase shifter on the reference bus's only branch: the stored (flat) start diverges,
    the DC start converges, and the result is the unshifted grid's rotated by -80 degrees (invariant)."""
    shifted = _case9_with_shift(80.0)
    with pytest.raises(PowerFlowError):
        run_pf(shifted, dc_fallback=False)
    res = run_pf(shifted)
    base = run_pf(_case9_with_shift(0.0))
    assert res.start == "dc" and base.start == "stored"
    assert np.allclose(res.vm_pu, base.vm_pu, atol=1e-8)
    rotated = base.va_deg - 80.0
    rotated[0] = base.va_deg[0]
    assert np.allclose((res.va_deg - rotated + 180) % 360 - 180, 0.0, atol=1e-6)
    assert abs(res.losses_mw - base.losses_mw) < 1e-6


def test_dc_start_angles_are_the_dc_power_flow() -> None:
    """Two buses, x = 0.1 pu, 0.5 pu drawn at bus 2: theta_2 = -P x = -0.05 rad (by hand)."""
    from voltzone.grid.powerflow import dc_start

    net = Network(
        name="two", base_mva=100.0,
        buses=(Bus(1, "1", 400.0, BusType.REF, vm_pu=1.02), Bus(2, "2", 400.0)),
        branches=(Branch(1, 1, 2, 0.0, 0.1),), loads=(Load(2, 50.0),),
    )
    v = dc_start(net, net.injections_pu(*net.scheduled_mw_mvar()))
    assert np.allclose(np.angle(v), [0.0, -0.05]) and np.allclose(np.abs(v), [1.02, 1.0])


def test_a_given_start_keeps_the_generators_at_their_set_points() -> None:
    """A start from another state (PV magnitudes off their set points, angles rotated) converges
    to the same solution as the stored start, and the result says which start it was."""
    from voltzone.grid.cases import load_case

    net = load_case("case9").network
    base = run_pf(net)
    held = net.bus_types != BusType.PQ
    v0 = base.vm_pu * np.exp(1j * (base.va_rad + 0.3))
    v0[held] *= 0.95
    res = run_pf(net, v0=v0, dc_fallback=False)
    assert res.start == "given"
    np.testing.assert_allclose(res.vm_pu, base.vm_pu, atol=1e-9)
    np.testing.assert_allclose(res.va_rad, base.va_rad, atol=1e-9)


def test_every_plant_flow_starts_where_the_grid_is_now(monkeypatch) -> None:
    """Step 1's plant flow starts from the grid before the decision (the previous settings at its
    loads), every later one from the previous step's plant voltages."""
    from voltzone.control.controllers import RelaxRoundController
    from voltzone.orchestrator import simulate as S
    from voltzone.orchestrator.runs import RunConfig, prepare

    prep = prepare(RunConfig(case="case14", steps=3, progress=False))
    starts: list = []
    verify = S.verify

    def seen(net, p, q, devices, decision, v0=None):
        starts.append(v0)
        return verify(net, p, q, devices, decision, v0)

    monkeypatch.setattr(S, "verify", seen)
    net = prep.case.network
    ctrl = RelaxRoundController(net, prep.devices, prep.weights, prep.options, prep.stability_limit)
    records = S.simulate(net, prep.devices, prep.weights, ctrl, prep.injections, False)
    before = S.present_voltage(net, prep.devices, S.PlantState.initial(prep.devices).step_input(
        0, net, prep.devices, *prep.injections[0]))
    np.testing.assert_allclose(starts[0], before)
    for k in (1, 2):
        np.testing.assert_allclose(starts[k], records[k - 1].plant_voltage)
        assert np.allclose(np.abs(starts[k]), [records[k - 1].plant_v_kv[b.id] / b.base_kv for b in net.buses])
