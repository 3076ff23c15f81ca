"""The public API: a small, light facade whose names no subpackage shadows; the settings record."""

from __future__ import annotations

import json
import subprocess
import sys
import types

import pytest

import voltzone
from voltzone.errors import InputError
from voltzone.settings import Settings


def test_the_public_names_are_the_api_and_no_module_shadows_them():
    import voltzone.agents.zone_agent  # noqa: F401 - every subpackage loaded, as after any run
    import voltzone.orchestrator.cli  # noqa: F401

    assert 8 <= len(voltzone.__all__) <= 14
    for name in voltzone.__all__:
        assert not isinstance(getattr(voltzone, name), types.ModuleType), name
    with pytest.raises(AttributeError):
        voltzone.not_a_name  # noqa: B018


def test_import_voltzone_loads_no_solver_library():
    code = "import sys, voltzone; print(sorted(m for m in ('pyomo', 'casadi', 'zenoh') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_settings_round_trip_through_json_and_digest_every_field():
    s = voltzone.Settings(agent=voltzone.AgentSettings(max_rounds=50, candidates=("held",), integer_sweep="one"),
                          stability_limit=None)
    back = Settings.from_json(json.loads(json.dumps(s.to_json())))
    assert back == s and back.digest() == s.digest()
    assert Settings().digest() != s.digest()


@pytest.mark.parametrize(("doc", "field"), [
    ({"agent": {"max_rounds": 0}}, "agent.max_rounds"),
    ({"agent": {"coordination": {"rho0": -1.0}}}, "agent.coordination.rho0"),
    ({"agent": {"coordination": {"multiplier_stall": 1.5}}}, "agent.coordination.multiplier_stall"),
    ({"agent": {"coordination": {"newton_rho": 1e9}}}, "agent.coordination.newton_rho"),
    ({"agent": {"method": "gossip"}}, "agent.method"),
    ({"agent": {"integer_sweep": "two"}}, "agent.integer_sweep"),
    ({"agent": {"revert_candidates": -1}}, "agent.revert_candidates"),
    ({"agent": {"coordination": {"limit_walls": 1}}}, "agent.coordination.limit_walls"),
    ({"agent": {"coordination": {"reactive_walls": "svcs"}}}, "agent.coordination.reactive_walls"),
    ({"agent": {"heartbeat_s": 5.0, "heartbeat_timeout_s": 2.0}}, "agent.heartbeat_timeout_s"),
    ({"weights": {"w_v": "x"}}, "weights.w_v"),
    ({"solver": {"feas_tol": 0}}, "solver.feas_tol"),
    ({"solver": {"bogus": 1}}, "solver.bogus"),
    ({"stability_limit": -3}, "stability_limit"),
    ({"format": 9}, "format"),
])
def test_bad_settings_are_refused_naming_the_field(doc, field):
    with pytest.raises(InputError) as err:
        Settings.from_json(doc, "run.json")
    assert err.value.source == "run.json" and err.value.field == field, str(err.value)
