"""Identities of a deployment: the PKI, signed records, mutual TLS and access control through a router,
and a run under attack deciding as without it.  Zenoh traffic stays on 127.0.0.1."""

from __future__ import annotations

import shutil
import threading
import time
import zlib
from pathlib import Path

import msgpack
import pytest

from voltzone.bus import pki
from voltzone.bus.codec import (
    BoundaryBody,
    DecisionBody,
    HeartbeatBody,
    Message,
    RecordBody,
    StepBody,
    StopBody,
    encode,
)
from voltzone.bus.guard import MessageGuard
from voltzone.bus.pki import Credentials
from voltzone.bus.router import RouterConfig, serve
from voltzone.bus.transport import (
    InProcessHub,
    InProcessTransport,
    ZenohSettings,
    ZenohTransport,
    free_loopback_port,
    key,
)
from voltzone.errors import InputError
from voltzone.orchestrator.observer import BusObserver

NAMES = ["orchestrator", "zone0", "zone1", "zone2", "router", "observer"]


@pytest.fixture(scope="module")
def pki_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("pki")
    pki.init(d)
    pki.issue(d, NAMES)
    return d


def _other_ca(tmp_path: Path, name: str) -> Path:
    """A second CA's folder holding ``name``'s key and certificate."""
    other = tmp_path / "other"
    pki.init(other)
    pki.issue(other, [name])
    return other


def _boundary(sender: int, seq: int, run: str = "r1", step: int = 0) -> Message:
    return Message.of(run, step, 1, sender, seq, BoundaryBody(vm={3: 1.01}, va={3: 0.0}, steps={}, phase="relax",
                                                               residual=0.0, stable=0))


def _resealed(data: bytes, edit) -> bytes:
    """``data`` with its body changed by ``edit`` and a correct CRC again (only a signature can tell)."""
    body = edit(data[:-4])
    return body + zlib.crc32(body).to_bytes(4, "big")


def test_the_pki_issues_identities_that_chain_to_its_ca_and_refuses_any_other(pki_dir, tmp_path) -> None:
    creds = Credentials.load(pki_dir, "zone1")
    assert set(creds.keyring().keys) == {-1, 0, 1, 2}  # router and observer send no records
    assert oct((pki_dir / "zone1.key").stat().st_mode & 0o777) == "0o600"
    assert oct((pki_dir / pki.CA_KEY).stat().st_mode & 0o777) == "0o600"
    with pytest.raises(InputError, match="holds a CA already"):
        pki.init(pki_dir)
    # a certificate of another CA, dropped into the folder, is refused by name
    other = _other_ca(tmp_path, "zone5")
    bad = tmp_path / "bad"
    shutil.copytree(pki_dir, bad)
    shutil.copy(other / "zone5.pem", bad / "zone5.pem")
    shutil.copy(other / "zone5.key", bad / "zone5.key")
    with pytest.raises(InputError, match=r"zone5\.pem: issuer=.*not issued by the CA"):
        Credentials.load(bad, "zone5")
    with pytest.raises(InputError, match=r"zone5\.pem: issuer"):
        Credentials.load(bad, "zone1").keyring()
    # a key that is not the certificate's, a missing identity, a name that is no identity
    shutil.copy(pki_dir / "zone0.key", bad / "zone2.key")
    with pytest.raises(InputError, match=r"zone2\.key: key=.*does not match zone2\.pem"):
        Credentials.load(bad, "zone2")
    with pytest.raises(InputError, match=r"zone9\.pem: certificate=.*missing"):
        Credentials.load(pki_dir, "zone9")
    with pytest.raises(InputError, match="identity='mallory'"):
        Credentials.load(pki_dir, "mallory")


def test_pki_commands_write_the_folder_and_refuse_bad_input_in_one_line(tmp_path, capsys) -> None:
    from voltzone.orchestrator.cli import main

    d = tmp_path / "p"
    assert main(["pki", "init", str(d)]) == 0
    assert main(["pki", "issue", str(d), "orchestrator", "zone0", "--host", "10.0.0.1"]) == 0
    assert Credentials.load(d, "zone0").keyring().keys.keys() == {-1, 0}
    capsys.readouterr()
    for argv, said in ((["init", str(d)], "holds a CA already"),
                       (["issue", str(d), "zone0", "eve"], "name='eve'"),
                       (["issue", str(tmp_path / "none"), "zone0"], "ca.pem: certificate"),
                       (["issue", str(d), "zone0", "--host", "a b"], "host='a b'")):
        assert main(["pki", *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and said in err[0], err
    assert sorted(p.name for p in d.iterdir()) == ["ca.key", "ca.pem", "orchestrator.key", "orchestrator.pem",
                                                   "zone0.key", "zone0.pem"]  # nothing half-written


def test_only_records_signed_by_their_sender_are_admitted(pki_dir) -> None:
    zone1 = Credentials.load(pki_dir, "zone1").signer()
    guard = MessageGuard("r1", {0, 1, 2}, Credentials.load(pki_dir, "orchestrator").keyring())
    on1 = key("r1", "zone", 1, "boundary")
    signed = encode(_boundary(1, 10), zone1)
    assert guard.admit(signed, 0, on1) is not None
    assert guard.admit(signed, 0, on1) is None  # the same record again: a replay
    assert guard.admit(encode(_boundary(1, 11)), 0, on1) is None  # unsigned
    # one changed byte in the payload (the CRC made right again): only the signature sees it
    tampered = _resealed(encode(_boundary(1, 12), zone1), lambda b: b.replace(b"relax", b"relaz"))
    assert guard.admit(tampered, 0, on1) is None
    # zone 1's key signing a record of zone 2, with a huge sequence number, on either key
    forged = encode(_boundary(2, 2**62), zone1)
    assert guard.admit(forged, 0, key("r1", "zone", 2, "boundary")) is None
    assert guard.admit(forged, 0, on1) is None  # refused by its key before its signature is checked
    assert guard.rejected == {"replay": 1, "signature": 3, "key": 1}
    # the forgery did not lock the real zone 2 out
    zone2 = Credentials.load(pki_dir, "zone2").signer()
    assert guard.admit(encode(_boundary(2, 13), zone2), 0, key("r1", "zone", 2, "boundary")) is not None
    # a well-signed record on another zone's key
    assert guard.admit(encode(_boundary(2, 14), zone2), 0, on1) is None
    assert guard.rejected["key"] == 2
    # without a keyring a signed record does not decode (the two sides must agree)
    assert MessageGuard("r1", {0, 1, 2}).admit(encode(_boundary(1, 15), zone1), 0) is None


def _session(pki_dir: Path | None, identity: str, endpoint: str, mode: str = "client") -> ZenohTransport:
    tls = Credentials.load(pki_dir, identity).tls() if pki_dir else {"root_ca_certificate": None}
    return ZenohTransport(ZenohSettings(mode=mode, connect=(endpoint,), tls=tls))


@pytest.fixture
def router(pki_dir):
    endpoint = f"tls/127.0.0.1:{free_loopback_port()}"
    stop = threading.Event()
    thread = threading.Thread(target=serve, args=(RouterConfig((endpoint,), pki=str(pki_dir)), stop), daemon=True)
    thread.start()
    time.sleep(0.5)
    yield endpoint
    stop.set()
    thread.join(10)


def _drain(sub, wait_s: float = 1.0) -> list[tuple[str, bytes]]:
    time.sleep(wait_s)
    out = []
    while not sub.queue.empty():
        out.append(sub.queue.get_nowait())
    return out


def test_the_router_holds_links_to_mutual_tls_and_each_identity_to_its_keys(pki_dir, router, tmp_path) -> None:
    orch = _session(pki_dir, "orchestrator", router)
    zone1 = _session(pki_dir, "zone1", router)
    observer = _session(pki_dir, "observer", router)
    try:
        sub = orch.subscribe("voltzone/r1/zone/**")
        seen = observer.subscribe("voltzone/r1/**")
        time.sleep(0.5)
        zone1.publish(key("r1", "zone", 1, "boundary"), b"own")
        zone1.publish(key("r1", "zone", 2, "boundary"), b"as zone 2")
        zone1.publish(key("r1", "step"), b"a step")
        observer.publish(key("r1", "step"), b"observer step")
        zone1.publish(key("r1", "record"), b"a zone's record")
        orch.publish(key("r1", "record"), b"step record")
        assert [d for _, d in _drain(sub)] == [b"own"]
        # the observer reads (its own step is delivered only inside its own session)
        assert sorted(d for _, d in _drain(seen, 0.1)) == [b"observer step", b"own", b"step record"]
        # no certificate, or one of another CA: the router refuses the link (a client cannot open)
        for creds in (None, _other_ca(tmp_path, "zone1")):
            with pytest.raises(InputError, match="cannot open the session"):
                _session(creds, "zone1", router)
        with pytest.raises(InputError, match="every endpoint is tls"):
            _session(pki_dir, "zone1", router.replace("tls/", "tcp/"))
    finally:
        for s in (orch, zone1, observer):
            s.close()


class _Attacker(threading.Thread):
    """Holds zone 1's certificate and key: replays what it sees, and publishes as zone 2 and as the
    orchestrator (records signed with zone 1's key, sequence numbers huge), on zone 1's keys and
    on theirs."""

    def __init__(self, pki_dir: Path, endpoint: str, run: str) -> None:
        super().__init__(daemon=True)
        self.creds, self.endpoint, self.run_id = Credentials.load(pki_dir, "zone1"), endpoint, run
        self.stop, self.sent = threading.Event(), 0

    def run(self) -> None:
        t = _session(self.creds.folder, "zone1", self.endpoint)
        subs = [t.subscribe(key(self.run_id, "step")), t.subscribe(key(self.run_id, "zone", "*", "boundary")),
                t.subscribe(key(self.run_id, "zone", "*", "heartbeat"))]
        signer, seq, replayed = self.creds.signer(), 2**62, set()
        try:
            while not self.stop.wait(0.02):
                for k, data in (m for sub in subs for m in _drain(sub, 0.0)):
                    raw = msgpack.unpackb(data[:-68], raw=False, strict_map_key=False)
                    if data in replayed or raw["seq"] >= 2**62:  # its own publications come back to it
                        continue
                    replayed.add(data)
                    t.publish(k, data)  # replay, on the key it came on
                    seq += 1
                    forged = Message(raw["kind"], self.run_id, raw["step"], raw["round"], 2, seq, raw["payload"])
                    for zone in (1, 2):
                        t.publish(key(self.run_id, "zone", zone, raw["kind"]), encode(forged, signer))
                    self.sent += 3
                t.publish(key(self.run_id, "step"), encode(Message.of(self.run_id, 0, 0, -1, seq, StopBody()),
                                                           signer))
        finally:
            t.close()


def _signed_run(pki_dir: Path, deployment, attacked_on: str | None) -> tuple[list, _Attacker | None]:
    """The heavy day's first 2 steps, exchange over Zenoh, with an attacker on ``attacked_on``."""
    from voltzone.orchestrator.compare import controller_for, zoning_of
    from voltzone.orchestrator.runs import RunConfig, prepare
    from voltzone.orchestrator.simulate import simulate

    cfg = RunConfig(profile="heavy", steps=2, progress=False)
    prep = prepare(cfg)
    zoning = zoning_of(prep, 3)
    with controller_for("exchange", prep, zoning, "zenoh", cfg, 60, deployment) as ctrl:
        attacker = _Attacker(pki_dir, attacked_on, ctrl.run) if attacked_on else None
        if attacker:
            attacker.start()
        try:
            return simulate(prep.case.network, prep.devices, prep.weights, ctrl, prep.injections, False), attacker
        finally:
            if attacker:
                attacker.stop.set()
                attacker.join(10)


@pytest.mark.parametrize("mesh_too", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_a_run_under_attack_decides_every_step_as_without_it_and_counts_the_attempts(pki_dir, router,
                                                                                     mesh_too) -> None:
    """Orchestrator and agents (processes), every record signed: without an attacker through the
    router; with one through the router (access control: its records as zone 2 or as the
    orchestrator never arrive, those on zone 1's keys are refused by key, replays by number); and
    with one on a peer mesh without access control (as if a router were compromised: its records
    as zone 2 on zone 2's keys are refused by signature)."""
    from voltzone.agents.process import Deployment

    through_router = Deployment(connect=(router,), pki=str(pki_dir), wait_s=60)
    mesh_end = f"tls/127.0.0.1:{free_loopback_port()}"
    mesh = Deployment(listen=(mesh_end,), pki=str(pki_dir), wait_s=60)
    clean, _ = _signed_run(pki_dir, through_router, None)
    for a in clean:
        assert a.extra["fallback_zones"] == [] and a.extra["rejected"] == 0
        assert a.extra["zones_rejected"] == {"0": 0, "1": 0, "2": 0}
    cases = [(through_router, router, {"key", "replay"})]
    if mesh_too:
        cases.append((mesh, mesh_end, {"key", "replay", "signature"}))
    for deployment, endpoint, reasons in cases:
        attacked, attacker = _signed_run(pki_dir, deployment, endpoint)
        assert attacker.sent > 10
        for a, b in zip(clean, attacked, strict=True):
            assert a.bank_steps == b.bank_steps
            assert a.svc_mvar == pytest.approx(b.svc_mvar, abs=1e-9)
            assert b.extra["fallback_zones"] == []
        last = attacked[-1].extra
        assert set(last["rejected_by"]) == reasons, (endpoint, last["rejected_by"])
        assert all(n > 0 for n in last["zones_rejected"].values()), last["zones_rejected"]


def test_bad_deployment_configuration_is_one_line_naming_file_and_field(pki_dir, tmp_path, capsys) -> None:
    """Nothing starts: each is refused before any agent or session."""
    from voltzone.orchestrator.cli import main

    partial = tmp_path / "partial"
    shutil.copytree(pki_dir, partial)
    (partial / "zone2.pem").unlink()
    other = _other_ca(tmp_path, "zone1")
    wrong_ca = tmp_path / "wrong"
    shutil.copytree(pki_dir, wrong_ca)
    shutil.copy(other / "zone1.pem", wrong_ca / "zone1.pem")
    compare = ["compare", "--steps", "1", "--methods", "exchange", "--transport", "zenoh"]
    agent = ["agent", "--zone", "1", "--run", "r1", "--connect", "tls/127.0.0.1:7447"]
    cases = [
        ([*compare, "--pki", str(partial)], "zone2.pem: certificate='zone2.pem': missing"),
        ([*compare, "--pki", str(tmp_path / "none")], "--pki: pki="),
        ([*compare, "--pki", str(pki_dir), "--listen", "tcp/127.0.0.1:7447"], "every endpoint is tls"),
        ([*compare, "--listen", "127.0.0.1:7447"], "--listen: listen='127.0.0.1:7447': not a Zenoh endpoint"),
        ([*agent, "--pki", str(wrong_ca)], "zone1.pem: issuer="),
        ([*agent, "--pki", str(pki_dir), "--identity", "zone7"], "zone7.pem: certificate"),
        (["router", "--listen", "tls/127.0.0.1:7447", "--pki", str(partial), "--identity", "router9"],
         "router9.pem: certificate"),
        (["router", "--listen", "nowhere"], "--listen: listen='nowhere'"),
        ([*compare, "--launch-prefix", "ip netns exec site{zon}"], "--launch-prefix"),
    ]
    for argv, said in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and said in err[0], (argv, err)


def test_two_sites_each_with_its_router_run_the_day_through_both(pki_dir) -> None:
    """The orchestrator on site A's router, the agents on site B's, the routers linked (each
    enforcing the access control, a router's link passing everything)."""
    from voltzone.agents.process import AgentConfig, Deployment, launch, terminate
    from voltzone.orchestrator.compare import controller_for, zoning_of
    from voltzone.orchestrator.runs import RunConfig, prepare
    from voltzone.orchestrator.simulate import simulate

    a, b = (f"tls/127.0.0.1:{free_loopback_port()}" for _ in range(2))
    stop = threading.Event()
    routers = [threading.Thread(target=serve, args=(cfg, stop), daemon=True) for cfg in (
        RouterConfig((a,), pki=str(pki_dir)), RouterConfig((b,), connect=(a,), pki=str(pki_dir), identity="router"))]
    for r in routers:
        r.start()
    run = f"sites{free_loopback_port()}"
    agents = launch(AgentConfig(case="south_norway16", zones="3", zone=-1, run=run, connect=(b,), pki=str(pki_dir)),
                    [0, 1, 2])
    try:
        cfg = RunConfig(profile="heavy", steps=2, progress=False)
        prep = prepare(cfg)
        deployment = Deployment(run=run, connect=(a,), pki=str(pki_dir), external=True, wait_s=120)
        with controller_for("exchange", prep, zoning_of(prep, 3), "zenoh", cfg, 60, deployment) as ctrl:
            records = simulate(prep.case.network, prep.devices, prep.weights, ctrl, prep.injections, False)
        for p in agents:  # the orchestrator's stop reached them through both routers
            p.wait(timeout=60)
    finally:
        terminate(agents)
        stop.set()
        for r in routers:
            r.join(10)
    assert [r.extra["fallback_zones"] for r in records] == [[], []]
    assert all(r.extra["rejected"] == 0 for r in records)


def _decision(stop: str = "converged") -> DecisionBody:
    return DecisionBody(bank_steps={3: 1}, svc_mvar={}, svc_setpoint_pu={}, p_free_mw={}, vm={3: 1.0},
                        status="optimal", objective=1.0, rounds=4, mismatch=0.0, seconds=0.1, degraded=0, silent={},
                        settings="0" * 16, stop=stop, phase="polish")


def test_an_observer_hears_each_zones_health_and_only_signed_records(pki_dir) -> None:
    """On the in-process bus: the run followed is the first one a signed record names; a record
    signed with another zone's key, or of another run, changes nothing."""
    hub = InProcessHub()
    orch, zone0, zone1, watcher = (InProcessTransport(hub) for _ in range(4))
    sign = {n: Credentials.load(pki_dir, n).signer() for n in ("orchestrator", "zone0", "zone1")}
    obs = BusObserver(watcher, {0, 1, 2}, keyring=Credentials.load(pki_dir, "observer").keyring())
    try:
        zone0.declare_alive("zone0", "r1")
        zone1.publish(key("r1", "zone", 0, "boundary"), encode(_boundary(0, 5), sign["zone1"]))  # forged
        obs.poll()
        assert obs.run is None
        zone0.publish(key("r1", "zone", 0, "heartbeat"), encode(Message.of("r1", 0, 1, 0, 6, HeartbeatBody()),
                                                                 sign["zone0"]))
        zone0.publish(key("r1", "zone", 0, "boundary"), encode(_boundary(0, 7), sign["zone0"]))
        obs.poll()
        h = obs.health()
        assert h["run"] == "r1" and h["zones"]["0"]["alive"] and h["zones"]["0"]["phase"] == "relax"
        assert h["zones"]["0"]["round"] == 1 and h["zones"]["1"] == {
            "alive": False, "heartbeat_age_s": None, "step": None, "round": 0, "phase": None, "stop": None}
        zone0.publish(key("r1", "zone", 0, "decision"), encode(Message.of("r1", 0, 4, 0, 8, _decision()),
                                                                sign["zone0"]))
        zone1.publish(key("r1", "zone", 0, "decision"), encode(Message.of("r1", 0, 9, 0, 99, _decision("deadline")),
                                                                sign["zone1"]))  # forged
        zone0.publish(key("r2", "zone", 0, "decision"), encode(Message.of("r2", 0, 9, 0, 100, _decision("deadline")),
                                                                sign["zone0"]))  # another run
        orch.publish(key("r1", "step"), encode(Message.of("r1", 0, 0, -1, 1, StepBody(
            p_mw=[], q_mvar=[], prev_steps=[], prev_svc_mvar=[], boundary_vm={}, boundary_va={}, deadline_s=1.0,
            out_branches=[], solver_time_limit_s={}, settings="{}")), sign["orchestrator"]))
        orch.publish(key("r1", "record"), encode(Message.of("r1", 0, 0, -1, 2, RecordBody('{"step": 0}')),
                                                  sign["orchestrator"]))
        zone1.publish(key("r1", "record"), encode(Message.of("r1", 0, 0, -1, 3, RecordBody('{"step": 1}')),
                                                   sign["zone1"]))  # forged
        obs.poll()
        h = obs.health()
        assert h["step"] == 0 and obs.records == [{"step": 0}]
        assert (h["zones"]["0"]["stop"], h["zones"]["0"]["round"], h["zones"]["0"]["phase"]) == ("converged", 4,
                                                                                                  "polish")
        assert h["rejected"] == {"signature": 2, "run": 1}
        assert 0.0 <= h["zones"]["0"]["heartbeat_age_s"] < 1.0
    finally:
        obs.close()
