"""The orchestrator and each zone agent on its own host: Linux network namespaces on one bridge
(tests/netns.py), TCP and mutual TLS over their real interfaces, links taken down and capped with
``ip link`` and ``tc tbf``.  Every namespace, and every process in one, is removed afterwards.

This kernel has no ``netem``: delay, loss, duplication and reordering between the hosts come from
the agents' own fault wrapper (``voltzone.bus.faults``), as in the loopback campaign.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
from netns import Lan, unavailable

from voltzone.bus import pki

WHY = unavailable()
pytestmark = pytest.mark.skipif(WHY is not None, reason=f"network namespaces: {WHY}")

HOSTS = ["orch", "z0", "z1", "z2"]
CLI = [sys.executable, "-m", "voltzone.orchestrator.cli"]
TIMING = ["--deadline", "30", "--heartbeat", "0.25", "--heartbeat-timeout", "2"]


def _pki(folder: Path, lan: Lan) -> str:
    pki.init(folder)
    pki.issue(folder, ["orchestrator", "zone0", "zone1", "zone2"], hosts=(lan.addr["orch"],))
    return str(folder)


def _deployment(lan: Lan, folder: str) -> list[str]:
    """Options of an orchestrator on host orch whose agents run on hosts z0, z1, z2."""
    prefix = " ".join(lan.exec_prefix("z0")).replace("vzz0", "vzz{zone}")
    return ["--listen", f"tls/{lan.addr['orch']}:7447", "--launch-prefix", prefix, "--pki", folder]


def _faults(lan: Lan, folder: str, out: Path, specs: list[str], steps: int, *extra: str) -> dict:
    argv = [*lan.exec_prefix("orch"), *CLI, "faults", "--steps", str(steps), *TIMING, "--quiet",
            "--inject", ",".join(specs), "--out", str(out), *_deployment(lan, folder), *extra]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=1500)
    assert done.returncode == 0, done.stderr[-3000:]
    print(done.stdout)
    return json.loads((out / "faults.json").read_text())


def _check(result: dict, specs: list[str], steps: int) -> None:
    rows = {r["fault"]: r for r in result["rows"]}
    assert set(rows) == {"none", *specs}
    for row in rows.values():
        assert row["steps_completed"] == steps, row
        assert row["new_violations_0.1kv"] == 0, row


def test_the_fault_campaign_runs_with_every_process_on_its_own_host(tmp_path) -> None:
    """A killed agent on 2 steps of the light day, over mutual TLS between hosts (every SPEC on the
    heavy day: the slow test below)."""
    specs = ["kill:1@2"]
    with Lan(HOSTS) as lan:
        result = _faults(lan, _pki(tmp_path / "pki", lan), tmp_path / "f", specs, 2, "--profile", "light")
    _check(result, specs, 2)
    kill = next(r for r in result["rows"] if r["fault"] == "kill:1@2")
    assert kill["fallbacks_used"] >= 1


@pytest.mark.slow
@pytest.mark.timeout(3000)
def test_every_fault_spec_passes_with_every_process_on_its_own_host(tmp_path) -> None:
    """The loopback campaign's every SPEC on 3 steps, with the centralized last resort (rebuilt on
    the tripped grid): no SPEC leaves a violation that the fault-free run (or, for a line out, the
    centralized controller facing it) does not have."""
    from test_failsafe import SPECS

    with Lan(HOSTS) as lan:
        result = _faults(lan, _pki(tmp_path / "pki", lan), tmp_path / "f", SPECS, 3, "--last-resort")
    _check(result, SPECS, 3)


def _wait_steps(log: Path, n: int, proc: subprocess.Popen, timeout_s: float = 300) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if log.exists() and log.read_bytes().count(b"\n") >= n + 1:  # the header, then a line a step
            return
        assert proc.poll() is None, proc.stderr.read()[-3000:]
        time.sleep(0.05)
    raise AssertionError(f"{n} steps not logged in {timeout_s} s")


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_a_link_taken_down_is_a_partition_and_a_capped_link_still_carries_the_run(tmp_path) -> None:
    """Zone 2's interface goes down after step 1 and up after step 3: it is taken over meanwhile and
    rejoins once Zenoh has its session back (TCP's backoff and Zenoh's lease can take some steps);
    zone 0's link is capped at 2 Mbit/s all along."""
    log = tmp_path / "d.jsonl"
    steps = 10
    with Lan(HOSTS) as lan:
        lan.cap("z0", "2mbit")
        argv = [*lan.exec_prefix("orch"), *CLI, "supervise", "--steps", str(steps), *TIMING, "--quiet",
                "--log", str(log), *_deployment(lan, _pki(tmp_path / "pki", lan))]
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            _wait_steps(log, 1, proc)
            lan.link("z2", up=False)
            _wait_steps(log, 3, proc)
            lan.link("z2", up=True)
            up_after = log.read_bytes().count(b"\n") - 1
            assert proc.wait(timeout=900) == 0, proc.stderr.read()[-3000:]
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        qdisc = lan.run("z0", "tc", "qdisc", "show", "dev", "eth0").stdout
    assert "tbf" in qdisc
    records = [json.loads(line)["record"] for line in log.read_text().splitlines()[1:]]
    assert len(records) == steps
    fallbacks = [r["extra"]["fallback_zones"] for r in records]
    assert fallbacks[0] == [] and any(2 in f for f in fallbacks[1:3]), fallbacks
    back = next((k for k in range(up_after, steps) if all(f == [] for f in fallbacks[k:])), None)
    assert back is not None, f"zone 2 never rejoined: {fallbacks}"
    assert all(r["max_violation_kv"] < 0.1 for r in records)


@pytest.mark.slow
def test_a_study_runs_on_dask_workers_on_other_hosts(tmp_path) -> None:
    """Client, scheduler and two workers each on its own host; the case files come back to the
    client (the workers write nothing)."""
    out = tmp_path / "s"
    with Lan(["client", "sched", "w0", "w1"]) as lan:
        address = f"tcp://{lan.addr['sched']}:8786"
        procs = [subprocess.Popen([*lan.exec_prefix("sched"), sys.executable, "-m", "distributed.cli.dask_scheduler",
                                   "--host", lan.addr["sched"], "--port", "8786", "--dashboard-address", ":0"],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
        try:
            procs += [subprocess.Popen([*lan.exec_prefix(w), sys.executable, "-m", "distributed.cli.dask_worker",
                                        address, "--nthreads", "1", "--no-nanny", "--host", lan.addr[w]],
                                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for w in ("w0", "w1")]
            done = lan.run("client", *CLI, "study", "--cases", "2", "--steps", "2", "--models", "rule,relax-round",
                           "--scheduler", address, "--quiet", "--out", str(out))
            assert done.returncode == 0, done.stderr[-3000:]
        finally:
            for p in procs:
                p.terminate()
            for p in procs:
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:  # a worker whose scheduler is gone may linger
                    p.kill()
                    p.wait(timeout=10)
    files = sorted((out / "cases").glob("*/case-*.json"))
    assert len(files) == 4
    pids = {json.loads(f.read_text())["ran_on"]["pid"] for f in files}
    assert pids <= {p.pid for p in procs[1:]}
