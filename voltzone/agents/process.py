"""A zone agent as its own process over Zenoh (``voltzone agent``), and the launcher of several.

The agent opens its Zenoh session in its own process (a session inherited through fork is
dead), declares its liveliness token, and loops: take in messages, advance, until the
orchestrator publishes ``stop`` or its parent process is gone.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from voltzone.agents.zone_agent import DEFAULT_MAX_ROUNDS, AgentSettings, ZoneAgent
from voltzone.bus.faults import FaultyTransport, parse_fault_spec
from voltzone.bus.transport import ZenohSettings, ZenohTransport
from voltzone.control.devices import case_device_set, with_free_q
from voltzone.control.options import SolverOptions, Weights
from voltzone.grid.cases import load_case
from voltzone.grid.powerflow import run_pf
from voltzone.zones.model import Zoning, load_zones, make_zones


@dataclass(frozen=True)
class AgentConfig:
    case: str
    zones: str
    """a number of zones (partitioned here, deterministically) or a zones.json"""
    zone: int
    run: str
    method: str = "exchange"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    zenoh_config: str | None = None
    max_rounds: int = DEFAULT_MAX_ROUNDS
    devices: str | None = None
    weights: str | None = None
    net_faults: str = ""
    """fault injection on this agent's publications, e.g. "drop=0.2,delay=50" (see voltzone.bus.faults)"""
    cut_dir: str | None = None
    """fault injection: while the file ``cut-<zone>`` exists in this folder the agent is cut off the bus"""
    heartbeat_s: float = 0.5
    heartbeat_timeout_s: float = 10.0
    free_q: bool = False


def zoning_for(case, devices, zones: str, max_share: float = 0.6) -> Zoning:
    """The same zoning in every process: a zone file, or the deterministic partition for k zones
    (no zone above ``max_share`` of the buses)."""
    profile = "light" if "light" in case.profiles else (next(iter(case.profiles), None))
    pf = run_pf(case.network, *case.injections(profile, 0)) if profile or not case.profiles else None
    if zones.isdigit():
        return make_zones(case.network, devices, int(zones), max_share=max_share, pf=pf)
    return load_zones(zones, case.network, devices, pf)


def run_agent(cfg: AgentConfig) -> int:
    case = load_case(cfg.case)
    devices = case_device_set(case, cfg.devices)
    net = case.network
    if cfg.free_q:  # the same transformation as the orchestrator's, before the zoning
        net, devices = with_free_q(net, devices)
        case = dataclasses.replace(case, network=net)
    weights = Weights.from_case(case.data, case.name).with_overrides(cfg.weights)
    options = SolverOptions.from_case(case.data)
    zoning = zoning_for(case, devices, cfg.zones)
    transport = ZenohTransport(ZenohSettings(listen=cfg.listen, connect=cfg.connect, config_file=cfg.zenoh_config))
    if cfg.net_faults:
        transport = FaultyTransport(transport, parse_fault_spec(cfg.net_faults, seed=cfg.zone))
    cut = None
    if cfg.cut_dir:
        flag = Path(cfg.cut_dir) / f"cut-{cfg.zone}"
        cut = flag.exists
    agent = ZoneAgent(net, devices, weights, options, zoning, cfg.zone, transport, cfg.run,
                      AgentSettings(method=cfg.method, max_rounds=cfg.max_rounds, heartbeat_s=cfg.heartbeat_s,
                                    heartbeat_timeout_s=cfg.heartbeat_timeout_s), cut=cut)
    agent.start()
    parent = os.getppid()
    try:
        while not agent.stopped and os.getppid() == parent:
            if not agent.poll():
                transport.wait(IDLE_WAIT_S)
    finally:
        agent.stop()
        transport.close()
    return 0


IDLE_WAIT_S = 0.02
"""longest an idle agent waits for a message before it looks at its deadlines again (s); a message
wakes it at once (a 2 ms sleep before: up to 2 ms of every round, and the polling took CPU)"""

SINGLE_THREADED = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
"""set to 1 in the agents :func:`launch` starts, unless already set: agents launched together share one
machine, and OpenBLAS threads (numpy's, and the one casadi's MUMPS uses) that wait by spinning took
the cores from the other agents (case118, 4 agents on 2 cores: a warm step 3.3 s -> 1.6 s)"""


def launch(cfg: AgentConfig, zone_ids: list[int]) -> list[subprocess.Popen]:
    """Start one ``voltzone agent`` process per zone (spawned fresh, never forked with a session),
    each with single-threaded linear algebra (:data:`SINGLE_THREADED`)."""
    env = dict(os.environ)
    for name in SINGLE_THREADED:
        env.setdefault(name, "1")
    procs = []
    for z in zone_ids:
        argv = [sys.executable, "-m", "voltzone.orchestrator.cli", "agent", "--case", cfg.case, "--zones", cfg.zones,
                "--zone", str(z), "--run", cfg.run, "--method", cfg.method, "--max-rounds", str(cfg.max_rounds)]
        for e in cfg.connect:
            argv += ["--connect", e]
        if cfg.zenoh_config:
            argv += ["--zenoh-config", cfg.zenoh_config]
        if cfg.devices:
            argv += ["--devices", cfg.devices]
        if cfg.weights:
            argv += ["--weights", cfg.weights]
        if cfg.net_faults:
            argv += ["--net-faults", cfg.net_faults]
        if cfg.cut_dir:
            argv += ["--cut-dir", cfg.cut_dir]
        argv += ["--heartbeat", str(cfg.heartbeat_s), "--heartbeat-timeout", str(cfg.heartbeat_timeout_s)]
        if cfg.free_q:
            argv.append("--free-q")
        procs.append(subprocess.Popen(argv, stdin=subprocess.DEVNULL, env=env))
    return procs


def terminate(procs: list[subprocess.Popen], timeout_s: float = 10.0) -> None:
    """End every process by its own id: SIGTERM, then SIGKILL after ``timeout_s``."""
    for p in procs:
        if p.poll() is None:
            p.terminate()
    deadline = time.monotonic() + timeout_s
    for p in procs:
        try:
            p.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)
