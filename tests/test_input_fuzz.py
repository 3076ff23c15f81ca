"""Fuzzing the places where input enters: random bytes and random mutations of valid files must give
the project's one-line errors (or a valid case), never another exception."""

from __future__ import annotations

import copy
import json
from importlib.resources import files

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from voltzone.bus.codec import BoundaryBody, Message, encode
from voltzone.bus.guard import MessageGuard
from voltzone.errors import VoltzoneError
from voltzone.grid.cases import load_case
from voltzone.orchestrator.runs import RunConfig, prepare

VALID = json.loads(files("voltzone").joinpath("data/cases/south_norway16.json").read_text())
MATPOWER = """function mpc = t3
mpc.version = '2';
mpc.baseMVA = 100;
mpc.bus = [
1 3 0 0 0 0 1 1.0 0 400 1 1.1 0.9;
2 1 50 10 0 0 1 1.0 0 400 1 1.1 0.9;
3 1 40 5 0 0 1 1.0 0 400 1 1.1 0.9;
];
mpc.gen = [
1 0 0 300 -300 1.0 100 1 250 0;
];
mpc.branch = [
1 2 0.01 0.1 0.02 0 0 0 0 0 1 -360 360;
2 3 0.01 0.1 0.02 0 0 0 0 0 1 -360 360;
];
"""


def _load(tmp_path, name: str, data: bytes) -> None:
    path = tmp_path / name
    path.write_bytes(data)
    try:
        case = load_case(str(path))
    except VoltzoneError as exc:
        assert "\n" not in str(exc)
        return
    assert case.network.n_bus >= 1  # it loaded: then everything a run reads from it is checked too
    try:
        prepare(RunConfig(case=str(path), profile="heavy", steps=1, progress=False))
    except VoltzoneError as exc:
        assert "\n" not in str(exc)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.binary(max_size=300))
def test_random_bytes_as_a_case_file(tmp_path, data):
    _load(tmp_path, "random.json", data)
    _load(tmp_path, "random.m", data)


_LEAVES = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=True),
                    st.text(max_size=5), st.lists(st.integers(), max_size=3))


def _paths(obj, prefix=()):
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj[:4]):
            yield from _paths(v, (*prefix, i))


PATHS = [p for p in _paths(VALID) if p]


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.sampled_from(PATHS), _LEAVES, st.booleans())
def test_mutated_case_file(tmp_path, path, value, delete):
    doc = copy.deepcopy(VALID)
    node = doc
    for k in path[:-1]:
        node = node[k]
    if delete and isinstance(node, dict):
        node.pop(path[-1], None)
    else:
        node[path[-1]] = value
    _load(tmp_path, "mutated.json", json.dumps(doc, allow_nan=True).encode())


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.integers(0, len(MATPOWER) - 1), st.sampled_from(["", "x", "nan", "-1", ";", "]", "1e999", "\n"]))
def test_mutated_matpower_file(tmp_path, pos, insert):
    _load(tmp_path, "mutated.m", (MATPOWER[:pos] + insert + MATPOWER[pos + 1:]).encode())


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 200), st.integers(0, 255))
def test_guard_on_mutated_messages(pos, byte):
    body = BoundaryBody(vm={3: 1.0}, va={3: 0.1}, steps={}, phase="relax", residual=0.0, stable=1)
    good = bytearray(encode(Message.of("r", 1, 2, 0, 5, body)))
    good[pos % len(good)] = byte
    g = MessageGuard("r", {0, 1})
    msg = g.admit(bytes(good), 1)
    assert msg is not None or g.total + g.stale == 1
