"""The rule controller's switching logic on constructed over- and under-voltages."""

from __future__ import annotations

import numpy as np

from voltzone.control.controllers import RuleController, RuleSettings, StepInput
from voltzone.control.devices import Bank, DeviceSet
from voltzone.grid.cases import load_case

KV = 410.0


def controller(deadband_kv: float = 5.0) -> tuple[RuleController, np.ndarray]:
    net = load_case("south_norway16").network
    devs = DeviceSet("t", 100.0, tuple(Bank(b, 100.0, -5, 7) for b in (1, 2, 3, 4)), ())
    return RuleController(net, devs, RuleSettings(deadband_kv=deadband_kv)), net.bus_index


def volts(kv: dict[int, float]) -> np.ndarray:
    v = np.full(16, 410.0 / KV)
    for bus, val in kv.items():
        v[bus - 1] = val / KV
    return v


def test_couples_capacitor_below_band_and_reactor_above() -> None:
    rule, _ = controller()
    steps = np.zeros(4, dtype=int)
    new = rule.react(steps, volts({1: 398.0, 2: 423.0, 3: 410.0, 4: 400.5}))
    assert new.tolist() == [1, -1, 0, 0]


def test_releases_banks_inside_the_deadband_of_the_far_limit() -> None:
    rule, _ = controller(deadband_kv=5.0)
    steps = np.array([2, 2, -2, -2])
    # bus 1: capacitor, 416 kV (within 5 kV of 420) -> release one; bus 2: capacitor at 410 -> keep
    # bus 3: reactor at 404 (within 5 kV of 400) -> release one; bus 4: reactor at 410 -> keep
    new = rule.react(steps, volts({1: 416.0, 2: 410.0, 3: 404.0, 4: 410.0}))
    assert new.tolist() == [1, 2, -1, -2]


def test_respects_limits_and_collapse_means_couple_capacitors() -> None:
    rule, _ = controller()
    at_max = np.array([7, 7, -5, 0])
    assert rule.react(at_max, volts({1: 390.0, 2: 390.0, 3: 430.0})).tolist() == [7, 7, -5, 0]
    assert rule.react(np.zeros(4, dtype=int), None).tolist() == [1, 1, 1, 1]


def test_decide_iterates_until_no_bus_acts() -> None:
    rule, _ = controller()
    calls = []

    def measure(steps: np.ndarray, setpoints) -> np.ndarray:
        calls.append(steps.copy())
        # bus 1 stays below the band until two capacitor steps are in
        return volts({1: 399.0 if steps[0] < 2 else 410.0})

    p = np.zeros(16)
    d = rule.decide(StepInput(0, p, p, np.zeros(4, dtype=int), np.zeros(0), measure=measure))
    assert d.bank_steps.tolist() == [2, 0, 0, 0]
    assert len(calls) == 3
