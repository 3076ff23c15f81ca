"""The message bus: codec, in-process and Zenoh transports, fault injection."""

from __future__ import annotations

import dataclasses
import time

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from voltzone.bus.codec import BODIES, REJECTED, VERSION, DecodeError, Message, decode, encode, seal
from voltzone.bus.faults import FaultSpec, FaultyTransport
from voltzone.bus.transport import (
    InProcessHub,
    InProcessTransport,
    ZenohSettings,
    ZenohTransport,
    free_loopback_port,
    key,
    wait_alive,
)

EXAMPLES = {
    "step": {"p_mw": [1.0, -2.5], "q_mvar": [0.0, 0.0], "prev_steps": [1, -2], "prev_svc_mvar": [0.0],
             "boundary_vm": {3: 1.01}, "boundary_va": {3: -0.1}, "deadline_s": 60.0,
             "out_branches": [], "solver_time_limit_s": {}, "settings": "{}"},
    "boundary": {"vm": {3: 1.0}, "va": {3: 0.0}, "steps": {3: 2}, "phase": "newton", "residual": 1e-3, "stable": 1},
    "decision": {"bank_steps": {3: 1}, "svc_mvar": {5: 10.0}, "svc_setpoint_pu": {5: 1.0}, "p_free_mw": {},
                 "vm": {3: 1.0}, "status": "optimal", "objective": 1.5, "rounds": 4, "mismatch": 1e-5,
                 "seconds": 0.3, "degraded": 0, "silent": {}, "settings": "0123456789abcdef", "stop": "converged"},
    "heartbeat": {},
    "stop": {},
    "record": {"record": '{"step": 3, "max_violation_kv": 0.0}'},
}


@pytest.mark.parametrize("kind", sorted(EXAMPLES))
def test_round_trip(kind: str) -> None:
    msg = Message(kind, "run1", 3, 2, 1, 17, EXAMPLES[kind])
    assert decode(encode(msg)) == msg


def test_round_trip_with_the_optional_curvature() -> None:
    msg = Message("boundary", "run1", 3, 2, 1, 17, {**EXAMPLES["boundary"], "curvature": [4.0, 1.0, 1.0, 3.0]})
    assert decode(encode(msg)) == msg


def _raw(**changes) -> bytes:
    base = {"v": VERSION, "kind": "boundary", "run": "r", "step": 0, "round": 1, "sender": 0, "seq": 1,
            "payload": EXAMPLES["boundary"]}
    base.update(changes)
    for k in [k for k, v in changes.items() if v is None]:
        del base[k]
    return seal(msgpack.packb(base))


@pytest.mark.parametrize(("data", "reason"), [
    (_raw(v=VERSION + 1), f"version {VERSION + 1}"),
    (_raw(kind="gossip"), "kind 'gossip'"),
    (_raw(seq=None), "missing seq"),
    (_raw(step="3"), "type of step"),
    (_raw(payload={"vm": {3: 1.0}}), "boundary: missing va"),
    (_raw(payload={**EXAMPLES["boundary"], "vm": {3: "high"}}), "boundary: vm must map bus ids to numbers"),
    (seal(encode(Message("step", "r", 0, 0, -1, 1, EXAMPLES["step"]))[:-11]), "unpack"),
    (encode(Message("step", "r", 0, 0, -1, 1, EXAMPLES["step"]))[:-7], "checksum"),
    (seal(b"\x92\x01\x02"), "not a map"),
    (_raw(payload={**EXAMPLES["boundary"], "va": {3: float("inf")}}), "boundary: va must map bus ids to numbers"),
    (_raw(payload={**EXAMPLES["boundary"], "curvature": [1.0, float("nan")]}),
     "boundary: curvature holds a non-number"),
    (_raw(payload={**EXAMPLES["boundary"], "curvature": {3: 1.0}}), "boundary: type of curvature"),
    (_raw(payload={**EXAMPLES["boundary"], "gradient": [1.0, True]}), "boundary: gradient holds a non-number"),
    (_raw(payload={**EXAMPLES["boundary"], "gradient": [1, "2"]}), "boundary: gradient holds a non-number"),
    (_raw(payload={**EXAMPLES["boundary"], "vm": {3: False}}), "boundary: vm must map bus ids to numbers"),
    (_raw(payload={**EXAMPLES["boundary"], "vm": {"3": 1.0}}), "boundary: vm must map bus ids to numbers"),
])
def test_malformed_messages_are_rejected_and_counted(data: bytes, reason: str) -> None:
    before = sum(REJECTED.values())
    with pytest.raises(DecodeError, match=reason):
        decode(data)
    assert sum(REJECTED.values()) == before + 1


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=400))
def test_random_bytes_never_crash_the_decoder(data: bytes) -> None:
    try:
        decode(data)
    except DecodeError:
        pass


def test_in_process_transport_patterns_and_liveliness() -> None:
    hub = InProcessHub()
    a, b = InProcessTransport(hub), InProcessTransport(hub)
    sub = b.subscribe(key("r", "zone", "*", "boundary"))
    a.publish(key("r", "zone", 2, "boundary"), b"x")
    a.publish(key("r", "zone", 2, "decision"), b"y")
    a.publish(key("other", "zone", 2, "boundary"), b"z")
    assert sub.queue.get_nowait() == ("voltzone/r/zone/2/boundary", b"x")
    assert sub.queue.empty()
    a.declare_alive("zone2", "r")
    assert b.alive("r") == {"zone2"} and b.alive("other") == set()
    a.close()
    assert b.alive("r") == set()


def _wake_time(waiter, publisher, k: str) -> float:
    """Seconds ``waiter.wait(5)`` blocks while ``publisher`` sends on ``k`` 0.1 s after it started."""
    import threading

    timer = threading.Timer(0.1, publisher.publish, (k, b"x"))
    t0 = time.monotonic()
    timer.start()
    waiter.wait(5.0)
    timer.join()
    return time.monotonic() - t0


def test_wait_returns_when_a_message_arrives_and_times_out_without_one() -> None:
    hub = InProcessHub()
    a, b = InProcessTransport(hub), InProcessTransport(hub)
    sub = b.subscribe(key("r", "zone", "*", "boundary"))
    f = FaultyTransport(b, FaultSpec())
    assert 0.09 <= _wake_time(f, a, key("r", "zone", 1, "boundary")) < 2.0  # woken by the message
    assert sub.queue.get_nowait()[1] == b"x"
    t0 = time.monotonic()
    b.wait(0.2)  # the event was cleared: nothing new, so the full timeout
    assert time.monotonic() - t0 >= 0.19
    a.publish(key("r", "zone", 1, "decision"), b"y")  # not one of b's subscriptions: still the timeout
    t0 = time.monotonic()
    b.wait(0.2)
    assert time.monotonic() - t0 >= 0.19


def test_fault_injection_rates_and_kinds() -> None:
    hub = InProcessHub()
    sink = InProcessTransport(hub).subscribe("t/**")
    f = FaultyTransport(InProcessTransport(hub), FaultSpec(drop=0.3, seed=1))
    for i in range(1000):
        f.publish("t/x", bytes([i % 256]))
    assert 250 <= f.counts["dropped"] <= 350 and sink.queue.qsize() == 1000 - f.counts["dropped"]

    sink2 = InProcessTransport(hub).subscribe("u/**")
    g = FaultyTransport(InProcessTransport(hub), FaultSpec(duplicate=1.0))
    g.publish("u/x", b"a")
    assert sink2.queue.qsize() == 2

    sink3 = InProcessTransport(hub).subscribe("w/**")
    h = FaultyTransport(InProcessTransport(hub), FaultSpec(reorder=1.0, seed=0))
    h.publish("w/x", b"1")
    h.publish("w/x", b"2")
    assert [sink3.queue.get_nowait()[1] for _ in range(2)] == [b"2", b"1"]

    sink4 = InProcessTransport(hub).subscribe("c/**")
    c = FaultyTransport(InProcessTransport(hub), FaultSpec(corrupt=1.0, seed=0))
    msg = encode(Message("boundary", "r", 0, 1, 0, 1, EXAMPLES["boundary"]))
    c.publish("c/x", msg)
    got = sink4.queue.get_nowait()[1]
    assert got != msg and len(got) == len(msg)


def test_zenoh_peers_on_loopback() -> None:
    p = free_loopback_port()
    a = ZenohTransport(ZenohSettings(listen=(f"tcp/127.0.0.1:{p}",)))
    q = free_loopback_port()
    b = ZenohTransport(ZenohSettings(listen=(f"tcp/127.0.0.1:{q}",), connect=(f"tcp/127.0.0.1:{p}",)))
    try:
        sub = a.subscribe(key("zt", "zone", "*", "boundary"))
        b.declare_alive("zone1", "zt")
        assert wait_alive(a, "zt", {"zone1"}, 10.0) == set()
        deadline = time.monotonic() + 10
        while sub.queue.empty() and time.monotonic() < deadline:  # first messages may precede discovery
            b.publish(key("zt", "zone", 1, "boundary"), b"hello")
            time.sleep(0.1)
        k, data = sub.queue.get(timeout=5)
        assert k == "voltzone/zt/zone/1/boundary" and data == b"hello"
        time.sleep(0.3)
        while not sub.queue.empty():  # the discovery loop's extra copies
            sub.queue.get_nowait()
        a.wait(0.0)
        assert 0.09 <= _wake_time(a, b, key("zt", "zone", 1, "boundary")) < 2.0  # woken by the sample
        assert sub.queue.get(timeout=1)[1] == b"x"
    finally:
        b.close()
        a.close()


@pytest.mark.parametrize("kind", sorted(BODIES))
def test_each_kind_is_one_record_that_round_trips(kind):
    body = BODIES[kind](**EXAMPLES[kind])
    msg = Message.of("r", 2, 3, 0 if kind not in ("step", "stop", "record") else -1, 9, body)
    assert msg.kind == kind
    back = decode(encode(msg))
    assert back.body == body and type(back.body) is BODIES[kind]
    # a payload missing one of the record's required fields is refused by name
    for f in [f for f in dataclasses.fields(BODIES[kind]) if f.default is dataclasses.MISSING][:1]:
        short = {k: v for k, v in EXAMPLES[kind].items() if k != f.name}
        with pytest.raises(DecodeError, match=f"missing {f.name}"):
            decode(encode(Message(kind, "r", 2, 3, 0, 9, short)))


@pytest.mark.parametrize("lossy", [True, False])
def test_a_waiting_zone_repeats_its_boundary_message_at_growing_gaps_and_never_in_process(lossy) -> None:
    """resend_s 0.02 s, heartbeat 0.16 s, 1 s of waiting: copies after 0.02, 0.06, 0.14, 0.30, 0.46, ...
    (the gap doubling up to the heartbeat), about 8 where a copy every 20 ms made 50; over the
    in-process transport, which loses nothing, none."""
    from voltzone.agents.link import AgentLink
    from voltzone.bus.codec import BoundaryBody
    from voltzone.bus.transport import key

    hub = InProcessHub()
    sink = InProcessTransport(hub).subscribe(key("r", "zone", 0, "boundary"))
    sender = InProcessTransport(hub)
    transport = FaultyTransport(sender, FaultSpec()) if lossy else sender  # no fault: only not known lossless
    link = AgentLink(transport, "r", 0, [0, 1], time.monotonic, lambda: (0, 1))
    link.start(0.16, 0.02)
    try:
        link.offer_boundary(0, 1, BoundaryBody(**EXAMPLES["boundary"]))
        time.sleep(1.0)
        link.solving()
    finally:
        link.stop()
    copies = sink.queue.qsize() - 1
    if lossy:
        assert 5 <= copies <= 10, copies
    else:
        assert copies == 0
