"""Zone agents on the in-process transport, driven deterministically in one thread."""

from __future__ import annotations

from dataclasses import replace

import pytest

from voltzone.agents.coordination import Coordination
from voltzone.agents.settings import AgentSettings
from voltzone.control.backends import sessions
from voltzone.grid.powerflow import run_pf
from voltzone.orchestrator.decentralized import in_process
from voltzone.orchestrator.runs import RunConfig, prepare
from voltzone.orchestrator.simulate import simulate, summarize
from voltzone.zones.model import make_zones


def decentralized(prep, zoning, failsafe=None, **agent):
    """Exchange (or ``method=...``) in process with these agent settings; a context manager."""
    return in_process(prep.case.network, prep.devices, zoning, prep.settings(AgentSettings(**agent)), failsafe)


def beside_centralized(prep, zones: int, **agent):
    """(centralized, exchange) records of every step, exchange in ``zones`` zones with these agent
    settings deciding from the state centralized's decisions lead to."""
    from voltzone.orchestrator.compare import make_controller, zoning_of
    from voltzone.orchestrator.simulate import side_by_side

    with decentralized(prep, zoning_of(prep, zones), **agent) as ctrl:
        cen, exc = side_by_side(prep.case.network, prep.devices, prep.weights, make_controller("centralized", prep),
                                [ctrl], prep.injections, progress=False)
    return cen, exc


def assert_within_1pct(cen, exc) -> None:
    """Every exchange step converged, holds the band and is within 1 % of centralized's."""
    for c, e in zip(cen, exc, strict=True):
        assert e.plant_ok and e.stop_reason == "converged" and e.max_violation_kv <= 0.1
        assert e.grid_objective <= 1.01 * c.grid_objective, (e.step, e.grid_objective, c.grid_objective)


@pytest.fixture(scope="module")
def setup():
    prep = prepare(RunConfig(profile="light", steps=2, progress=False))
    net = prep.case.network
    zoning = make_zones(net, prep.devices, 3, pf=run_pf(net, *prep.case.injections("light", 0)))
    return prep, zoning


@pytest.mark.parametrize("method", ["independent", "exchange"])
def test_every_zone_decides_and_the_plant_verifies(setup, method: str) -> None:
    prep, zoning = setup
    net = prep.case.network
    with decentralized(prep, zoning, method=method) as ctrl:
        records = simulate(net, prep.devices, prep.weights, ctrl, prep.injections, progress=False)
    summary = summarize(net, records)
    assert summary["plant_failures"] == 0
    for r in records:
        assert r.extra["missing_zones"] == []
        assert r.extra["rounds"] >= 1 and r.extra["messages"] >= len(zoning.zones) + 1
        assert set(r.bank_steps) == {b.bus for b in prep.devices.banks}
    if method == "exchange":
        for r in records:
            assert r.extra["mismatch"] <= 1e-4  # the zones agree on every shared voltage
            assert r.max_violation_kv <= 0.1
    else:
        assert all(r.extra["rounds"] == 1 for r in records)
    for a in ctrl.agents:
        assert a.rejected == 0 and a.decisions_sent == len(records)
    for r in records:  # each agent's health as the step ended: alive, just heard, its rounds and stop
        health = r.extra["zones_health"]
        assert sorted(health) == [str(z.id) for z in zoning.zones]
        assert all(h["alive"] and 0.0 <= h["heartbeat_age_s"] < 5.0 for h in health.values())
        assert max(h["round"] for h in health.values()) == r.extra["rounds"]
        assert {h["stop"] for h in health.values()} >= {r.extra["stop_reason"]}
        assert method == "independent" or all(h["phase"] is not None for h in health.values())
    for r in records:  # what the step cost: every round's messages counted, one core per zone
        assert r.extra["bytes_sent"] >= (r.extra["rounds"] - 1) * 100
        assert 0.0 < r.extra["critical_path_s"] <= r.seconds and r.extra["agent_peak_rss_mb"] > 50


def test_step_traffic_sums_the_slowest_zone_of_each_round() -> None:
    """Two zones' reports by hand: the critical path takes the slower zone per round plus the latency
    of each round, the bytes per round come from every zone's sum."""
    from voltzone.bus.codec import DecisionBody
    from voltzone.orchestrator.decentralized import step_traffic

    def body(compute, sent, latency, rss):
        return DecisionBody({}, {}, {}, {}, {}, "optimal", 1.0, 3, 0.0, 1.0, 0, {}, "d", "converged",
                            compute_s=compute, bytes_sent=sent, latency_s=latency, peak_rss_mb=rss)

    t = step_traffic([body([1.0, 0.5, 0.2], 900, 0.01, 300.0), body([0.4, 0.9], 600, 0.03, 200.0)])
    assert t["critical_path_s"] == pytest.approx(1.0 + 0.9 + 0.2 + 3 * 0.03)
    assert t["bytes_sent"] == 1500 and t["bytes_per_round"] == pytest.approx(500.0)
    assert t["agent_peak_rss_mb"] == 300.0
    assert step_traffic([body(None, None, None, None)]) == {}


def test_minlp_passes_decide_as_well_as_the_descent(setup) -> None:
    """The zonal MINLP in every integer pass (``warm_passes`` and ``cold_passes`` "minlp", BONMIN in
    each zone) instead of the descent: every zone decides, the copies agree, the plant keeps the band,
    and the day costs no more than the descent's by more than 1 %."""
    prep, zoning = setup
    net = prep.case.network
    totals = []
    for passes in ("minlp", "local"):
        with decentralized(prep, zoning, warm_passes=passes, cold_passes=passes) as ctrl:
            records = simulate(net, prep.devices, prep.weights, ctrl, prep.injections, progress=False)
        for r in records:
            assert r.plant_ok and r.extra["missing_zones"] == [] and r.extra["mismatch"] <= 1e-4 + 1e-9
            assert r.max_violation_kv <= 0.1
        totals.append(summarize(net, records)["grid_objective"])
    print("light day, minlp / local passes:", totals)
    assert totals[0] <= 1.01 * totals[1], totals


def test_zone_model_takes_its_own_banks_previous_steps(setup) -> None:
    """Regression: a zone's q_prev must be its own banks' entries of the full previous-steps vector."""
    import numpy as np

    from voltzone.control import formulation as F
    from voltzone.control.controllers import OptimalController, StepInput

    prep, zoning = setup
    zone = zoning.zones[-1]
    net = prep.case.network
    c = OptimalController(net, prep.devices, prep.weights, prep.options,
                          F.Scope(owned=zone.buses, boundary=zone.boundary_buses))
    prev = np.arange(len(prep.devices.banks)) % 5 - 2  # distinct, within every bank's range
    p, q = prep.injections[0]
    c.decide(StepInput(1, p, q, prev, np.zeros(len(prep.devices.svcs))))
    full = {b.bus: int(n) for b, n in zip(prep.devices.banks, prev, strict=True)}
    for k, bank in enumerate(c.model.device_set.banks):
        assert c.model.q_prev[k].value == full[bank.bus] * bank.step_mvar / prep.devices.s_base_mva


def test_overlapping_regions_decide_only_their_own_devices(setup) -> None:
    """With one ring of overlap a zone models its neighbours' devices, but decides only its own."""
    from voltzone.agents.zone_model import region, shared_buses

    prep, zoning = setup
    net = prep.case.network
    for z in zoning.zones:
        inside, ring = region(z, net, 1)
        assert set(z.buses) | set(z.boundary_buses) <= set(inside) and not set(inside) & set(ring)
    assert shared_buses(zoning, net, 0) == {z.id: sorted({b for br in net.in_service_branches if br.id in z.tie_lines
                                                          for b in (br.from_bus, br.to_bus)} | set(z.boundary_buses))
                                            for z in zoning.zones}
    with decentralized(prep, zoning, overlap=1) as ctrl:
        records = simulate(net, prep.devices, prep.weights, ctrl, prep.injections[:1], progress=False)
    assert records[0].plant_ok and records[0].extra["missing_zones"] == []
    assert records[0].extra["mismatch"] <= 1e-4


@pytest.mark.parametrize("steps", [4, pytest.param(12, marks=pytest.mark.slow)])
def test_exchange_on_the_heavy_day_agrees_every_step_and_keeps_the_band(steps: int) -> None:
    """south_norway16 heavy, 3 zones, 12 steps (the default suite: the first 4, the cold one and the
    load's rise): the issue's acceptance, measured against centralized.

    Both controllers decide every step from the same state (the one centralized's decisions lead
    to, :func:`side_by_side`), so each step compares one problem.  Every step ends with the
    boundary copies within 1e-4 and no plant violation above 0.1 kV, and the objective is within
    1 % of centralized on every step, the cold first step included (without the walls of the
    free-P generator's least output, the cold step ended at 1.08 %).  See docs/decentralized.md.
    """
    prep = prepare(RunConfig(profile="heavy", steps=steps, progress=False))
    cen, exc = beside_centralized(prep, 3)
    gaps = []
    for rc, re in zip(cen, exc, strict=True):
        assert re.plant_ok and re.extra["mismatch"] <= 1e-4 + 1e-9, (re.step, re.extra["mismatch"])
        assert re.max_violation_kv <= 0.1, (re.step, re.max_violation_kv)
        assert not re.extra["no_pass_agreed"], re.step  # the zones agreed on steps they decided
        gaps.append(100 * (re.grid_objective - rc.grid_objective) / rc.grid_objective)
    print("exchange gap to centralized per step (%):", [round(g, 2) for g in gaps])
    assert all(g <= 1.0 for g in gaps), gaps


def test_a_close_deadline_keeps_the_solvers_few(setup) -> None:
    """With the step deadline inside the solver time limit, every round's limit differs, yet each
    zone's session holds one Ipopt solver per kind (cold, warm), and its BONMIN limits are halvings
    of the configured one: before, each round's own time-to-deadline built a new Ipopt solver, on the
    16-bus cold step 179 of them."""
    from voltzone.orchestrator.decentralized import FailSafe

    prep, zoning = setup
    net = prep.case.network
    assert prep.options.time_limit_s > 0.8 * 200.0  # the deadline below cuts into the limit
    with decentralized(prep, zoning, failsafe=FailSafe(step_deadline_s=200.0)) as ctrl:
        records = simulate(net, prep.devices, prep.weights, ctrl, prep.injections, progress=False)
    assert all(r.extra["missing_zones"] == [] for r in records)
    halvings = {prep.options.time_limit_s / 2**j for j in range(12)} | {prep.options.first_step_time_limit_s}
    for a in ctrl.agents:
        keys = [k for sess in sessions(a.model).values() for k in sess.solvers]
        ipopt = [k for k in keys if k[0].startswith("ipopt")]
        assert sorted(ipopt) == sorted(set(ipopt)) and {k[0] for k in ipopt} <= {"ipopt", "ipopt-warm"}
        assert len(ipopt) <= 2 * len(sessions(a.model)), ipopt
        assert {k[1] for k in keys if k[0] == "bonmin"} <= halvings


def test_steps_agreed_before_take_no_newton_round(setup, monkeypatch) -> None:
    """Every zone's steps of an integer pass are in the integer round's messages, and those of a fixed
    candidate ("held", "rounded") are known at the end of the relaxed phase: one agreed already is
    skipped (the Newton rounds used to find it repeated in their first round). Against the same run
    without the skips: the same decisions in fewer rounds.  Without swaps: the cold step then keeps
    the reactor at bus 10, and the warm step's second pass repeats its first (with them, the warm
    step's first pass is within the gap and ends the search)."""
    import numpy as np

    from voltzone.agents.candidates import CandidateSearch

    prep, zoning = setup
    net = prep.case.network

    def run():
        with decentralized(prep, zoning, swap_candidates=0) as ctrl:
            return simulate(net, prep.devices, prep.weights, ctrl, prep.injections, progress=False)

    skipping = run()
    monkeypatch.setattr(CandidateSearch, "agreed_before", lambda self, config: False)
    running = run()
    for a, b in zip(skipping, running, strict=True):
        assert a.bank_steps == b.bank_steps
        assert np.allclose([a.svc_mvar[k] for k in sorted(a.svc_mvar)], [b.svc_mvar[k] for k in sorted(a.svc_mvar)],
                           atol=1e-3)
        assert abs(a.grid_objective - b.grid_objective) <= 1e-6 * abs(b.grid_objective)
        assert a.extra["rounds"] <= b.extra["rounds"]
    assert sum(r.extra["rounds"] for r in skipping) < sum(r.extra["rounds"] for r in running)


def test_a_pass_within_the_gap_of_the_relaxation_ends_the_search(monkeypatch) -> None:
    """case30, 2 zones, 3 peak hours: the first pass agrees within the gap of the agreed relaxed value,
    so no further pass or candidate is tried.  Against the same run without the test: no step takes
    more rounds, the day fewer, and no candidate the longer search finds is cheaper by more than the gap."""
    from dataclasses import replace

    from voltzone.agents.candidates import CandidateSearch
    from voltzone.orchestrator.compare import zoning_of

    prep = prepare(RunConfig(case="case30", profile="heavy", free_q=False, progress=False))
    prep = replace(prep, injections=prep.injections[17:20])
    net = prep.case.network
    zoning = zoning_of(prep, 2, 0.6)
    fired = []
    within = CandidateSearch.within_gap

    def spy(self, options):
        out = within(self, options)
        fired.append(out)
        return out

    def run():
        with decentralized(prep, zoning) as ctrl:
            return simulate(net, prep.devices, prep.weights, ctrl, prep.injections, progress=False)

    monkeypatch.setattr(CandidateSearch, "within_gap", spy)
    short = run()
    assert any(fired)
    monkeypatch.setattr(CandidateSearch, "within_gap", lambda self, options: False)
    long = run()
    for a, b in zip(short, long, strict=True):
        assert a.plant_ok and a.extra["mismatch"] <= 1e-4 + 1e-9
        assert a.extra["rounds"] <= b.extra["rounds"]
        assert a.grid_objective <= b.grid_objective + prep.options.absolute_gap + 1e-6, (a.step, a.grid_objective,
                                                                                          b.grid_objective)
    assert sum(a.extra["rounds"] for a in short) < sum(b.extra["rounds"] for b in long)
    print("rounds with the gap test", [a.extra["rounds"] for a in short], "without", [b.extra["rounds"] for b in long])


@pytest.fixture(scope="module")
def case118_evening():
    """case118 in 3 zones, 4 evening hours, and a runner of exchange in process with given settings."""
    from dataclasses import replace

    from voltzone.orchestrator.compare import zoning_of

    prep = prepare(RunConfig(case="case118", profile="heavy", free_q=False, progress=False))
    prep = replace(prep, injections=prep.injections[18:22])
    net = prep.case.network
    zoning = zoning_of(prep, 3, 0.6)

    def run(**agent):
        with decentralized(prep, zoning, **agent) as ctrl:
            return simulate(net, prep.devices, prep.weights, ctrl, prep.injections, progress=False)

    return prep, run, run()


@pytest.mark.parametrize("off", [
    {"newton_decrease_tol": 0.0, "relaxed_decrease_tol": 0.0},  # only the step-size test settles
    {"integer_envelope": False},  # the pass's Newton rounds start after the integer round
])
def test_the_round_savers_cost_no_more_than_the_gap(case118_evening, off: dict) -> None:
    """The Newton rounds stop once their model expects less than the gap from going on (the relaxed
    ones: the centralized gap; a pass's: a tenth) or after two cut-backs still above, and an
    integer round sends the envelope at the agreed targets with its new steps (the pass's first
    Newton round).  Against the same run with one of them off: fewer rounds over the warm steps,
    none more on any, every step agreed, and no decision dearer by more than the gap."""
    prep, run, short = case118_evening
    long = run(**off)
    for a, b in zip(short[1:], long[1:], strict=True):
        assert a.plant_ok and a.extra["mismatch"] <= 1e-4 + 1e-9
        assert a.extra["rounds"] <= b.extra["rounds"]
        assert a.grid_objective <= b.grid_objective + prep.options.absolute_gap + 1e-6, (a.step, a.grid_objective,
                                                                                          b.grid_objective)
    assert sum(a.extra["rounds"] for a in short) < sum(b.extra["rounds"] for b in long)
    print("rounds with the gap test", [a.extra["rounds"] for a in short], "without", [b.extra["rounds"] for b in long])
    assert sum(a.extra["rounds"] for a in short[1:]) < sum(b.extra["rounds"] for b in long[1:])


def test_the_rounds_of_a_step_driven_by_hand_decide_as_the_agents_do(setup) -> None:
    """ZoneRounds without agents, threads, transport or clock: each zone's round solved, every zone's
    message handed to every zone, until all have decided; the same steps as the agents in process."""
    import numpy as np

    from voltzone.agents.rounds import ZoneRounds
    from voltzone.agents.zone_model import ZoneModel
    from voltzone.bus.codec import Message, StepBody
    from voltzone.control.plant import plant_flow

    prep, zoning = setup
    net, devices = prep.case.network, prep.devices
    settings = prep.settings(AgentSettings())
    p, q = prep.injections[0]
    prev, prev_svc = devices.initial_steps(), np.zeros(len(devices.svcs))
    pf = plant_flow(net, p, q, devices, prev, prev_svc, None, devices.initial_setpoints()).pf
    body = StepBody(p_mw=list(p), q_mvar=list(q), prev_steps=[int(x) for x in prev], prev_svc_mvar=list(prev_svc),
                    boundary_vm={b.id: float(v) for b, v in zip(net.buses, pf.vm_pu, strict=True)},
                    boundary_va={b.id: float(a) for b, a in zip(net.buses, pf.va_rad, strict=True)},
                    deadline_s=900.0, out_branches=[], solver_time_limit_s={}, settings="{}")
    ids = [z.id for z in zoning.zones]
    zones = {z.id: ZoneRounds.begin(ZoneModel(net, devices, zoning, z, settings), body, 0, settings.agent,
                                    settings.solver, z, ids, devices, t0=0.0) for z in zoning.zones}
    for _ in range(settings.agent.max_rounds):
        got = {z: Message.of("hand", 0, r.round, z, r.round, r.solve(60.0)) for z, r in zones.items()}
        for r in zones.values():
            r.end(got)
        if all(r.decided is not None for r in zones.values()):
            break
    decided = {z: r.decided for z, r in zones.items()}
    assert len({d.rounds for d in decided.values()}) == 1 and all(d.stop == "converged" for d in decided.values())
    by_hand = {b: n for r in zones.values() for b, n in r.decision_body(0.0, "-").bank_steps.items()}
    with decentralized(prep, zoning) as ctrl:
        agents = simulate(net, devices, prep.weights, ctrl, prep.injections[:1], progress=False)[0]
    assert by_hand == agents.bank_steps and agents.extra["rounds"] == decided[ids[0]].rounds


def test_a_launched_agent_that_ends_before_it_shows_up_is_named_at_once(setup) -> None:
    """The orchestrator waits for the agents it launched as long as their processes run: one that
    ends first is an error naming its zone and exit code, long before the wait's timeout."""
    import subprocess
    import sys
    import time

    from voltzone.bus.transport import InProcessHub, InProcessTransport
    from voltzone.errors import VoltzoneError
    from voltzone.orchestrator.decentralized import DecentralizedController

    prep, zoning = setup
    ctrl = DecentralizedController(prep.case.network, prep.devices, zoning, InProcessTransport(InProcessHub()), "r1",
                                   prep.settings())
    quits = subprocess.Popen([sys.executable, "-c", "import sys; sys.exit(3)"])
    sleeps = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        t = time.monotonic()
        with pytest.raises(VoltzoneError, match=r"zone1 ended \(exit code 3\)"):
            ctrl.wait_for_agents(300.0, launched={0: sleeps, 1: quits})
        assert time.monotonic() - t < 30.0
    finally:
        sleeps.kill()
        sleeps.wait()
        quits.wait()
        ctrl.close()


def test_a_second_ctrl_c_while_agents_end_still_ends_every_one() -> None:
    """Two agent-like processes that ignore SIGTERM; a Ctrl-C arrives while the first is waited for:
    both are killed at once and the Ctrl-C is raised again, none left running."""
    import subprocess
    import sys
    import time

    from voltzone.agents.process import terminate

    code = "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); time.sleep(60)"
    procs = [subprocess.Popen([sys.executable, "-c", code]) for _ in range(2)]
    try:
        time.sleep(1.0)  # both have set their handler
        wait = procs[0].wait
        calls = []

        def interrupted(timeout=None):
            calls.append(timeout)
            if len(calls) == 1:
                raise KeyboardInterrupt
            return wait(timeout)

        procs[0].wait = interrupted
        t = time.monotonic()
        with pytest.raises(KeyboardInterrupt):
            terminate(procs, timeout_s=30.0)
        assert time.monotonic() - t < 10.0
        assert all(p.poll() is not None for p in procs)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()


def test_a_step_the_zones_do_not_agree_on_is_decided_by_the_centralized_last_resort() -> None:
    """south_norway16 heavy, the first step, exchange capped at 5 rounds: the copies are still apart
    when the cap ends the step.  Without the last resort the step is the zones' (round-cap, unconverged);
    with it the centralized controller's decision of the same step (the same bank steps as a
    centralized run), its stop reason ``last-resort`` and the record saying why."""
    from voltzone.orchestrator.runs import make_controller

    prep = prepare(RunConfig(profile="heavy", steps=1, progress=False))
    net = prep.case.network
    zoning = make_zones(net, prep.devices, 3, pf=run_pf(net, *prep.case.injections("light", 0)))
    central = simulate(net, prep.devices, prep.weights, make_controller("centralized", prep), prep.injections,
                       progress=False)
    with decentralized(prep, zoning, max_rounds=5) as ctrl:
        capped = simulate(net, prep.devices, prep.weights, ctrl, prep.injections, progress=False)
    assert all(r.stop_reason == "round-cap" and r.extra["unconverged"] for r in capped)
    with decentralized(prep, zoning, max_rounds=5) as ctrl:
        ctrl.last_resort = make_controller("centralized", prep)
        rescued = simulate(net, prep.devices, prep.weights, ctrl, prep.injections, progress=False)
    for r, c in zip(rescued, central, strict=True):
        assert r.stop_reason == "last-resort" and r.bank_steps == c.bank_steps
        assert r.grid_objective == pytest.approx(c.grid_objective, rel=1e-6)
        assert "round-cap" in r.extra["last_resort"] and set(r.extra["decided_by"].values()) == {"centralized"}
    assert summarize(net, rescued)["stop_reasons"] == {"last-resort": 1}


def test_the_last_resort_keeps_to_what_is_left_of_the_steps_deadline() -> None:
    """south_norway16 heavy, the first step, exchange capped at 5 rounds under a 40 s step deadline:
    the centralized last resort decides with its solver limits cut to the time left (its own limits
    are back after the step).  With less than ``LAST_RESORT_MIN_S`` left it is not
    started: the zones' decision stands and the record says why."""
    from voltzone.orchestrator.decentralized import LAST_RESORT_MIN_S, FailSafe
    from voltzone.orchestrator.runs import make_controller
    from voltzone.orchestrator.simulate import PlantState

    prep = prepare(RunConfig(profile="heavy", steps=1, progress=False))
    net = prep.case.network
    zoning = make_zones(net, prep.devices, 3, pf=run_pf(net, *prep.case.injections("light", 0)))
    central = make_controller("centralized", prep)
    own, decide, limits = central.options, central.decide, []

    def spy(inp):
        limits.append((central.options.time_limit_s, central.options.first_step_time_limit_s))
        return decide(inp)

    central.decide = spy
    with decentralized(prep, zoning, FailSafe(step_deadline_s=40.0), max_rounds=5) as ctrl:
        ctrl.last_resort = central
        (rec,) = simulate(net, prep.devices, prep.weights, ctrl, prep.injections, progress=False)
        assert rec.stop_reason == "last-resort" and len(limits) == 1
        assert all(0 < limit < 40.0 for limit in limits[0]) and central.options == own
        inp = PlantState.initial(prep.devices).step_input(0, net, prep.devices, *prep.injections[0])
        ctrl.last_resort = None  # the zones' decision of the step, as it came
        agreed = ctrl.decide(inp)
        ctrl.last_resort = central
        kept = ctrl._decided_centrally(inp, agreed, "the round cap ended the step", LAST_RESORT_MIN_S / 2)
    assert kept is agreed and len(limits) == 1
    assert kept.extra["last_resort"].startswith("not used: the round cap ended the step, but the step's deadline")


def test_a_step_agreed_only_on_fixed_candidates_is_decided_by_the_last_resort() -> None:
    """south_norway16 heavy, the first step, each candidate given one Newton round
    (``candidate_rounds=1``): every integer pass is dropped before it agrees, and the step ends on a
    fixed candidate (the steps held or the relaxed ones rounded): the record flags it
    (``no_pass_agreed``), and the last resort, held, decides it and says why (with the defaults a
    pass agrees on every step: the heavy-day test checks that flag)."""
    from voltzone.orchestrator.runs import make_controller

    prep = prepare(RunConfig(profile="heavy", steps=1, progress=False))
    net = prep.case.network
    zoning = make_zones(net, prep.devices, 3, pf=run_pf(net, *prep.case.injections("light", 0)))
    with decentralized(prep, zoning, candidate_rounds=1) as ctrl:
        ctrl.last_resort = make_controller("centralized", prep)
        (rescued,) = simulate(net, prep.devices, prep.weights, ctrl, prep.injections, progress=False)
    assert rescued.extra["no_pass_agreed"] and rescued.stop_reason == "last-resort"
    assert "only on fixed ones" in rescued.extra["last_resort"]
    assert set(rescued.extra["decided_by"].values()) == {"centralized"}


def test_with_a_line_out_the_last_resort_decides_on_the_tripped_grid() -> None:
    """Line 5 (4-5, meshed) out from the first step, exchange capped at 5 rounds: the last resort is
    rebuilt without the line and decides as the centralized controller facing the same outage."""
    from voltzone.orchestrator.runs import centralized_on
    from voltzone.orchestrator.supervisor import centralized_with_outages

    prep = prepare(RunConfig(profile="heavy", steps=1, progress=False))
    net = prep.case.network
    zoning = make_zones(net, prep.devices, 3, pf=run_pf(net, *prep.case.injections("light", 0)))
    reference = centralized_with_outages(prep, {5: 0})
    with decentralized(prep, zoning, max_rounds=5) as ctrl:
        ctrl.use_last_resort(lambda n: centralized_on(prep, n))
        ctrl.set_outages((5,))
        assert 5 not in {b.id for b in ctrl.last_resort.net.in_service_branches}
        rescued = simulate(ctrl.net, prep.devices, prep.weights, ctrl, prep.injections, progress=False)
    for r, c in zip(rescued, reference, strict=True):
        assert r.stop_reason == "last-resort" and {str(b): s for b, s in r.bank_steps.items()} == c["bank_steps"]
        assert r.grid_objective == pytest.approx(c["grid_objective"], rel=1e-6)


def test_re_zoned_after_a_splitting_outage_every_zone_decides_its_new_devices() -> None:
    """Line 13 (10-11) out cuts bus 11 off the rest of zone 1; with ``rezone_after_outage`` the
    orchestrator and every agent move it (and its bank and SVC) to zone 2, the zone it borders, and
    that agent's decision for them is taken in: every zone decided by its agent, none refused."""
    from voltzone.orchestrator.compare import zoning_of

    prep = prepare(RunConfig(profile="light", steps=1, progress=False))
    zoning = zoning_of(prep, 3)
    assert 11 in zoning.zones[1].buses
    with decentralized(prep, zoning, rezone_after_outage=True) as ctrl:
        ctrl.set_outages((13,))
        assert ctrl.zoning.zones[2].buses == (11, 12, 13, 14, 15) and 11 in ctrl.zoning.zones[2].banks
        records = simulate(ctrl.net, prep.devices, prep.weights, ctrl, prep.injections, progress=False)
        assert [a.zone for a in ctrl.agents] == list(ctrl.zoning.zones)
    rec = records[0]
    assert rec.plant_ok and rec.stop_reason == "converged" and rec.max_violation_kv <= 0.1
    assert rec.extra["decided_by"] == {"0": "agent", "1": "agent", "2": "agent"} and rec.extra["rejected"] == 0


def test_an_agreed_decision_the_grid_cannot_hold_is_replaced_by_one_it_can() -> None:
    """The heavy day with line 1 (1-16) out: at step 8 the zones once agreed on steps (bank 2 one step
    down) whose flow has no solution, and the plant collapsed (stored in tests/data).  An agreed step
    is checked for that too where the run operates the grid (``voltzone supervise``; a comparison
    measures the method as it is): a candidate of the automatics that holds replaces it (with a last
    resort, the centralized controller decides such a step).  An agreed decision whose flow solves is left as
    it is, violations and all (that candidate's)."""
    import json
    from pathlib import Path

    import numpy as np

    from voltzone.control.plant import plant_flow
    from voltzone.errors import PowerFlowError
    from voltzone.orchestrator.compare import zoning_of
    from voltzone.orchestrator.supervisor import state_of

    doc = json.loads((Path(__file__).parent / "data" / "collapse_line1_step8.json").read_text())
    prep = prepare(RunConfig(profile="heavy", progress=False))
    with decentralized(prep, zoning_of(prep, 3)) as ctrl:
        ctrl.set_outages((doc["line_out"],))
        k = doc["step"]
        inp = state_of(doc["state"]).step_input(k, ctrl.net, prep.devices, *prep.injections[k])
        dec = doc["decision"]
        steps, svc, setp = (np.array(dec[f]) for f in ("bank_steps", "svc_mvar", "svc_setpoint_pu"))
        with pytest.raises(PowerFlowError):
            plant_flow(ctrl.net, *prep.injections[k], prep.devices, steps, svc, None, setp)
        vm, va = ctrl._measure(inp)
        ctrl.present = vm * np.exp(1j * va)  # the checks start where the plant is, as in a step
        assert ctrl._checked(inp, steps, svc, setp, {}, agreed=True)[3:] == (None, False)  # a comparison's
        ctrl.check_agreed_flows = True  # as voltzone supervise holds it
        safe, safe_setp, _, how, no_solution = ctrl._checked(inp, steps, svc, setp, {}, agreed=True)
        assert no_solution and how is not None and not np.array_equal(safe, steps)
        pf = plant_flow(ctrl.net, *prep.injections[k], prep.devices, safe, svc, None, safe_setp).pf
        assert np.all(np.isfinite(pf.vm_pu))
        assert ctrl._violation(inp, safe, svc, safe_setp, {})[0] > 0.0  # it holds, outside the band
        kept, _, _, none, no_solution = ctrl._checked(inp, safe, svc, safe_setp, {}, agreed=True)
        assert (none, no_solution) == (None, False) and np.array_equal(kept, safe)  # agreed: only a collapse counts


def test_one_zone_a_pass_in_turn_does_not_overcorrect_a_cold_step() -> None:
    """The Monte Carlo study's scenario 0 (seed 1), its first step, in 3 zones: re-deciding one zone a
    pass, in turn, exchange ends within 1.5 % of the centralized objective of that state (1.1583,
    BONMIN, stored here), where every zone re-deciding at once adds capacitors in each zone that the
    SVCs then absorb.  Measured on the Newton model without the free-P limit walls, where this step
    shows the difference (with them, both sweeps end about 3 % above)."""
    from dataclasses import replace

    from voltzone.orchestrator.compare import zoning_of
    from voltzone.orchestrator.study import StudyConfig, prepare_model, scenario

    prep, rules = prepare_model(StudyConfig(cases=1, steps=12, seed=1, models=("exchange",), out="unused"),
                                "exchange")
    prep = replace(prep, injections=[prep.case.injections_of(row) for row in scenario(rules, 12, 1, 0)[:1]])
    with decentralized(prep, zoning_of(prep, 3), integer_sweep="one", integer_passes=4,
                       coordination=Coordination(limit_walls=False)) as ctrl:
        (record,) = simulate(prep.case.network, prep.devices, prep.weights, ctrl, prep.injections, progress=False)
    assert record.plant_ok and record.stop_reason == "converged"
    assert record.grid_objective <= 1.1583 * 1.015, record.grid_objective


def test_revert_candidates_take_back_a_cold_steps_needless_switching() -> None:
    """The same state: the passes alone switch banks that the centralized steps leave, and end 6.8 %
    above its objective (1.1583, stored); agreeing the cheapest steps with one switched bank back,
    bank by bank, exchange ends within 3 %.  Without the free-P limit walls, as the test above."""
    from dataclasses import replace

    from voltzone.orchestrator.compare import zoning_of
    from voltzone.orchestrator.study import StudyConfig, prepare_model, scenario

    prep, rules = prepare_model(StudyConfig(cases=1, steps=12, seed=1, models=("exchange",), out="unused"),
                                "exchange")
    prep = replace(prep, injections=[prep.case.injections_of(row) for row in scenario(rules, 12, 1, 0)[:1]])
    with decentralized(prep, zoning_of(prep, 3), revert_candidates=8,
                       coordination=Coordination(limit_walls=False)) as ctrl:
        (record,) = simulate(prep.case.network, prep.devices, prep.weights, ctrl, prep.injections, progress=False)
    assert record.plant_ok and record.stop_reason == "converged"
    assert record.grid_objective <= 1.1583 * 1.03, record.grid_objective


def test_a_swap_across_a_boundary_moves_the_cold_steps_reactor_where_centralized_puts_it() -> None:
    """south_norway16's light day, cold step: centralized couples one reactor step at bus 14 (zone 2);
    each zone's own descent put it at bus 10 (zone 1), 0.54 % dearer, and the later steps, which
    keep their banks, paid for that with SVC use (up to +21 %, +8.4 % over the day).  No zone can
    move a bank step into another zone; the swap candidates (one zone's bank up, another's down,
    ranked by the zones' slopes in their held steps) can.  Without them the step keeps bus 10."""
    prep = prepare(RunConfig(profile="light", steps=1, progress=False))
    records = {}
    for swaps in (0, AgentSettings().swap_candidates):
        (cen,), (records[swaps],) = beside_centralized(prep, 3, swap_candidates=swaps)
    reactors = {n: sorted(b for b, k in r.bank_steps.items() if k < 0) for n, r in records.items()}
    assert sorted(b for b, k in cen.bank_steps.items() if k < 0) == [14]
    assert reactors == {0: [10], AgentSettings().swap_candidates: [14]}, reactors
    assert records[0].grid_objective > 1.004 * cen.grid_objective
    assert records[AgentSettings().swap_candidates].grid_objective <= 1.001 * cen.grid_objective


def test_relaxed_newton_rounds_not_agreed_within_their_budget_go_on_to_the_integer_round(caplog) -> None:
    """case118 in 4 zones, hour 0 of the day, cold, with a budget of 20 relaxed rounds (the relaxed
    Newton rounds agree by round 30 here): the integer round starts from their last accepted targets
    at round 21, and exchange ends within 1 % of the centralized objective of that state (0.5150,
    BONMIN, stored here)."""
    import logging
    import re
    from dataclasses import replace

    from voltzone.orchestrator.compare import zoning_of

    prep = prepare(RunConfig(case="case118", profile="day", progress=False))
    prep = replace(prep, injections=prep.injections[:1])
    budget = 20
    with caplog.at_level(logging.DEBUG, logger="voltzone.agents.rounds"):
        with decentralized(prep, zoning_of(prep, 4), relax_newton_rounds=budget) as ctrl:
            (record,) = simulate(prep.case.network, prep.devices, prep.weights, ctrl, prep.injections,
                                 progress=False)
    integer = [int(m.group(1)) for m in (re.search(r"round (\d+) integer:", r.getMessage()) for r in caplog.records)
               if m]
    assert integer and integer[0] == budget + 1, integer
    assert record.plant_ok and record.stop_reason == "converged"
    assert record.grid_objective <= 0.5150 * 1.01, record.grid_objective


def test_a_pass_whose_copies_do_not_meet_is_dropped_for_the_queued_candidates() -> None:
    """case14 in 2 zones, hour 0 of the day, cold, with every SVC's reactive limits as walls and the
    relaxed rounds cut short (9 rounds, as their budget ends them on a large grid): the first integer
    pass freezes steps whose copies meet only at multipliers that grow with every update.  With
    nothing agreed, that pass had no budget: it ran 369 rounds and agreed at 1259 times
    centralized's objective, with 3.56 kV of violation.  Now it is dropped after
    ``candidate_rounds`` while ``held`` and ``rounded`` are queued, and exchange ends within 5 % of
    centralized's objective of that state (0.0645, BONMIN, stored here), with no violation above
    0.1 kV."""
    from dataclasses import replace

    from voltzone.orchestrator.compare import zoning_of

    prep = prepare(RunConfig(case="case14", profile="day", progress=False))
    prep = replace(prep, injections=prep.injections[:1])
    agent = AgentSettings(relax_newton_rounds=9, coordination=Coordination(reactive_walls="all"))
    with decentralized(prep, zoning_of(prep, 2), relax_newton_rounds=agent.relax_newton_rounds,
                       coordination=agent.coordination) as ctrl:
        (record,) = simulate(prep.case.network, prep.devices, prep.weights, ctrl, prep.injections, progress=False)
    assert record.plant_ok and record.stop_reason == "converged"
    assert record.extra["rounds"] <= agent.relax_newton_rounds + 4 * agent.candidate_rounds
    assert record.max_violation_kv <= 0.1
    assert record.grid_objective <= 0.0645 * 1.05, record.grid_objective


def test_a_candidate_whose_optimum_lies_on_a_reactive_limit_reaches_it() -> None:
    """case14 in 2 zones, hours 0-2 of the day, side by side with centralized: at hour 2 centralized
    holds the generator of bus 2 at its reactive limit (-40 MVAr).  With a soft wall there every
    Newton step of the held candidate went past the limit and was rejected; its rounds settled at
    -32 MVAr, 1.99 % above centralized.  The held steps' stiff walls stop each step at the limit."""
    prep = prepare(RunConfig(case="case14", profile="day", steps=3, progress=False))
    cen, exc = beside_centralized(prep, 2)
    assert_within_1pct(cen, exc)
    assert cen[2].svc_mvar[2] == pytest.approx(-40.0, abs=0.1) and exc[2].svc_mvar[2] == pytest.approx(-40.0, abs=1.0)


def test_a_small_objective_is_agreed_to_a_fraction_of_itself() -> None:
    """case30 in 8 zones, hours 0-3 of the day: its whole step objective is about 0.007, so the
    absolute settle test alone (the model expecting less than 1e-4 from going on) stopped hour 3's
    candidate after 2 rounds, 1.24 % above centralized.  The test relative to the summed value
    takes its rounds on to within 1 % on every step."""
    prep = prepare(RunConfig(case="case30", profile="day", steps=4, progress=False))
    cen, exc = beside_centralized(prep, 8)
    assert_within_1pct(cen, exc)
    assert all(e.extra["rounds"] <= 6 for e in exc[1:]), [e.extra["rounds"] for e in exc]


def test_steps_are_compared_at_values_the_plant_reproduces() -> None:
    """Monte Carlo scenario 64 of the study (seed 1; an SVC at every bus), steps 0-2 beside
    centralized.  Every SVC regulates its bus to its zone's own voltage there, so copies agreed only
    to 1e-4 pu leave the SVCs on either side of a tie line driving MVAr between them: the plant's
    SVC outputs then lay 4.9-8.0 MVAr from the decided ones, and the summed values that ranked the
    candidates 1.2-2.5 % below what the plant made of the chosen one (step 1: 5.1 % above
    centralized).  Agreed to the default spread, the plant reproduces the decision."""
    from voltzone.orchestrator.study import StudyConfig, prepare_model, scenario

    prep, rules = prepare_model(StudyConfig(steps=3, progress=False), "exchange")
    rows = scenario(rules, 12, 1, 64)[:3]
    prep = replace(prep, injections=[prep.case.injections_of(r) for r in rows])
    cen, exc = beside_centralized(prep, 3)
    for e in exc[1:]:
        assert e.stop_reason == "converged" and e.max_svc_dev_mvar <= 2.0, (e.step, e.max_svc_dev_mvar)
        assert abs(e.grid_objective - e.objective) <= 2e-3 * e.grid_objective, (e.step, e.objective,
                                                                                 e.grid_objective)
    assert exc[1].grid_objective <= 1.02 * cen[1].grid_objective


def test_a_stressed_step_agrees_in_few_rounds() -> None:
    """Monte Carlo scenario 47 of the study (seed 1; an SVC at every bus), step 10 from the state that
    centralized's step 9 leaves: every capacitor bank near its top step, band limits binding on both
    sides of the boundaries.  The zones' curvature in their copies lies far above the Newton
    penalty there, and each multiplier update closed only a few percent of the spread: 323 rounds,
    and the candidates ranked on copies still apart chose one 1.6 % above centralized.  With the
    penalty raised where the updates stall, the step agrees in a few dozen rounds."""
    import numpy as np

    from voltzone.orchestrator.compare import controller_for, make_controller, zoning_of
    from voltzone.orchestrator.simulate import PlantState, record_step
    from voltzone.orchestrator.study import StudyConfig, prepare_model, scenario

    prep, rules = prepare_model(StudyConfig(steps=12, progress=False), "exchange")
    net, dev = prep.case.network, prep.devices
    p, q = prep.case.injections_of(scenario(rules, 12, 1, 47)[10])
    below_top = {4: 4, 5: 6, 8: 3, 10: 4, 11: 0, 12: 0, 13: 0, 14: 0, 15: 0, 16: 0}  # the others at 7
    svc_mvar = {1: 59.96, 2: 34.76, 3: 27.4, 4: 6.5, 5: 11.42, 6: 31.16, 7: 10.3, 8: 2.45, 9: 27.14, 10: 10.79,
                11: 8.83, 12: 5.78, 13: 5.12, 14: 3.45, 15: 1.92, 16: 0.0}
    kv = {1: 399.978, 2: 414.999, 3: 417.61, 4: 420.022, 5: 417.53, 6: 399.995, 7: 419.052, 8: 420.012,
          9: 404.253, 10: 417.984, 11: 417.493, 12: 413.679, 13: 413.272, 14: 412.443, 15: 410.103, 16: 410.0}
    base_kv = {b.id: b.base_kv for b in net.buses}
    state = PlantState(np.array([below_top.get(b.bus, 7) for b in dev.banks]),
                       np.array([svc_mvar[s.bus] for s in dev.svcs]),
                       np.array([kv[s.bus] / base_kv[s.bus] for s in dev.svcs]))
    inp = state.step_input(10, net, dev, p, q)
    cen = record_step(net, dev, prep.weights, inp, make_controller("centralized", prep).decide(inp), None)
    with controller_for("exchange", prep, zoning_of(prep, 3), "inprocess", RunConfig(profile=None), 600) as ctrl:
        exc = record_step(net, dev, prep.weights, inp, ctrl.decide(inp), None)
    assert exc.stop_reason == "converged" and exc.extra["rounds"] <= 60, (exc.stop_reason, exc.extra["rounds"])
    assert exc.grid_objective <= 1.01 * cen.grid_objective, (exc.grid_objective, cen.grid_objective)


@pytest.mark.slow  # about 25 s in the parallel suite; the budget itself: the case118 test above
def test_a_cold_step_after_a_line_outage_has_relaxed_rounds_to_agree() -> None:
    """The heavy day's first step with line 12 out (the zoning of the intact grid, as the agents keep
    it): the relaxed rounds need about 60 rounds to move the boundary targets to the tripped grid's
    optimum.  Cut off after 30 (the budget before), the integer round started near the measured
    state and the step ended 5.5 % above centralized."""
    from voltzone.orchestrator.compare import make_controller, zoning_of
    from voltzone.orchestrator.simulate import side_by_side

    prep = prepare(RunConfig(profile="heavy", steps=1, progress=False))
    zoning = zoning_of(prep, 3)
    prep = replace(prep, case=replace(prep.case, network=prep.case.network.without_branch(12)))
    with decentralized(prep, zoning) as ctrl:
        cen, exc = side_by_side(prep.case.network, prep.devices, prep.weights, make_controller("centralized", prep),
                                [ctrl], prep.injections, progress=False)
    assert_within_1pct(cen, exc)


class _Lossy:
    """An in-process transport that is not known to lose nothing (so its agent repeats what it sends);
    ``drop`` decides which received messages its subscriptions lose, once each."""

    lossless = False

    def __init__(self, inner, drop=None) -> None:
        self.inner, self.drop, self.lost = inner, drop, []

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def subscribe(self, pattern: str):
        import queue

        from voltzone.bus.codec import decode

        sub, owner = self.inner.subscribe(pattern), self

        class LosingQueue(queue.Queue):
            def put(self, item, *args, **kwargs) -> None:
                msg = decode(item[1])
                if owner.drop is not None and owner.drop(msg) and (msg.kind, msg.step, msg.round) not in owner.lost:
                    owner.lost.append((msg.kind, msg.step, msg.round))
                    return
                super().put(item, *args, **kwargs)

        sub.queue = LosingQueue()
        return sub


def _lossy_run(prep, zoning, drop, steps: int = 1, apart: bool = False):
    """``steps`` light steps, exchange in process over :class:`_Lossy` transports; zone 0's loses what
    ``drop`` picks.  ``apart``: the agents run in a thread of their own, as agent processes do (the
    orchestrator then repeats what the agents may have lost), else the orchestrator drives them.
    The last step's record and zone 0's transport."""
    import threading
    import uuid

    from voltzone.agents.zone_agent import ZoneAgent, drive
    from voltzone.bus.transport import InProcessHub, InProcessTransport
    from voltzone.orchestrator.decentralized import DecentralizedController

    net, hub, run = prep.case.network, InProcessHub(), uuid.uuid4().hex[:8]
    settings = prep.settings(AgentSettings(round_timeout_s=20.0))
    transports = [_Lossy(InProcessTransport(hub), drop if z.id == 0 else None) for z in zoning.zones]
    agents = [ZoneAgent(net, prep.devices, settings, zoning, z.id, t, run)
              for z, t in zip(zoning.zones, transports, strict=True)]
    for a in agents:
        a.start()
    done = threading.Event()
    driver = threading.Thread(target=drive, args=(agents, done.is_set), daemon=True) if apart else None
    try:
        if driver is not None:
            driver.start()
        with DecentralizedController(net, prep.devices, zoning, InProcessTransport(hub), run, settings,
                                     None if apart else agents) as ctrl:
            records = simulate(net, prep.devices, prep.weights, ctrl, prep.injections[:steps], progress=False)
    finally:
        done.set()
        if driver is not None:
            driver.join(30.0)
        for a in agents:
            a.stop()
    return records[-1], transports[0]


def test_a_round_message_one_zone_lost_is_sent_again_after_its_sender_moved_on(setup) -> None:
    """Zone 0 loses zone 1's message of round 3 (and of the step's last round, in a second run).
    Zone 1 has every message of those rounds and moves on (or decides): its copies of the round
    before (and of the last round, with its repeated decision) let zone 0 end them.  Before, zone 0
    waited for the round's timeout and went on with zone 1 silent for the rest of the step."""
    prep, zoning = setup
    clean, _ = _lossy_run(prep, zoning, None)
    last = clean.extra["rounds"]
    for lost in (3, last):
        record, seen = _lossy_run(prep, zoning, lambda m, r=lost: m.kind == "boundary" and m.sender == 1
                                  and m.round == r)
        assert seen.lost == [("boundary", 0, lost)]
        assert record.extra["silent_zones"] == [] and record.seconds < clean.seconds + 10.0
        assert record.bank_steps == clean.bank_steps and record.extra["rounds"] == last
        assert record.grid_objective == pytest.approx(clean.grid_objective, rel=1e-9)


def test_a_step_message_one_zone_lost_is_sent_again(setup) -> None:
    """Zone 0 loses the second step's message; the others begin the step and send their rounds.
    The orchestrator sends the step again to a zone it has not heard of at that step, and zone 0
    decides it with the others.  Before, it sent again only where no zone had answered: zone 0
    stayed at the first step, was taken for hung and was taken over by the rule controller."""
    prep, zoning = setup
    record, seen = _lossy_run(prep, zoning, lambda m: m.kind == "step" and m.step == 1, steps=2, apart=True)
    assert seen.lost == [("step", 1, 0)]
    assert record.extra["fallback_zones"] == [] and record.extra["missing_zones"] == []
    assert record.extra["silent_zones"] == [] and record.extra["stop_reason"] == "converged"
