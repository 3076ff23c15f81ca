"""A zone agent as its own process over Zenoh (``voltzone agent``), and the launcher of several.

The agent opens its Zenoh session in its own process (a session inherited through fork is
dead), declares its liveliness token, and loops: take in messages, advance, until the
orchestrator publishes ``stop`` or its parent process is gone.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

from voltzone.agents.settings import AgentSettings
from voltzone.agents.zone_agent import ZoneAgent
from voltzone.bus.faults import FaultyTransport, parse_fault_spec
from voltzone.bus.pki import Credentials
from voltzone.bus.transport import ZenohSettings, ZenohTransport, free_loopback_port
from voltzone.control.options import SolverOptions, Weights
from voltzone.control.placement import controlled_case
from voltzone.errors import InputError
from voltzone.grid.cases import Case, load_case
from voltzone.settings import Settings
from voltzone.zones.model import zoning_for


@dataclass(frozen=True)
class Deployment:
    """Where an orchestrator meets its zone agents over Zenoh, and with which identities."""

    run: str | None = None
    """the run id shared with the agents (a random one where None)"""
    listen: tuple[str, ...] = ()
    """the orchestrator's Zenoh endpoints (a free port on 127.0.0.1 where empty and ``connect`` is too)"""
    external: bool = False
    """the agents are started elsewhere (by hand, on other machines): wait for them, launch none"""
    wait_s: float = 120.0
    """how long to wait for every zone's agent (s)"""
    connect: tuple[str, ...] = ()
    """Zenoh routers to go through (``voltzone router``): the orchestrator and the agents it launches
    connect to them"""
    pki: str | None = None
    """a PKI folder (``voltzone pki``): mutual TLS on every link, every record signed and checked"""
    launch_prefix: str = ""
    """a command that each launched agent's command line follows, ``{zone}`` its zone id, e.g.
    ``ip netns exec site{zone}`` (a command that ends in exec, so the agent keeps the process id)"""

    def resolve(self) -> tuple[str, tuple[str, ...]]:
        """The run id and the endpoints the agents connect to, chosen where not given; bad endpoints
        (or a bad PKI folder) are refused."""
        if self.run is not None and not RUN_ID.match(self.run):
            raise InputError("--run", "run", self.run, "letters, digits, '-' and '_' only (it names Zenoh keys)")
        if self.wait_s <= 0:
            raise InputError("--wait", "wait", self.wait_s, "must be positive (s)")
        self.credentials()
        prefix_argv(self.launch_prefix, 0)
        scheme = "tls" if self.pki else "tcp"
        listen = self.listen or (() if self.connect else (f"{scheme}/127.0.0.1:{free_loopback_port()}",))
        self._session(listen).check()
        return self.run or uuid.uuid4().hex[:8], self.connect or listen

    def credentials(self, identity: str = "orchestrator") -> Credentials | None:
        return Credentials.load(self.pki, identity) if self.pki else None

    def check_agents(self, zone_ids: list[int]) -> None:
        """With a PKI and agents launched here: every zone's identity is there, before any starts."""
        if self.pki and not self.external:
            for z in zone_ids:
                self.credentials(f"zone{z}")

    def _session(self, listen: tuple[str, ...]) -> ZenohSettings:
        creds = self.credentials()
        return ZenohSettings(listen=listen, connect=self.connect, tls=creds.tls() if creds else None)

    def session(self, endpoints: tuple[str, ...]) -> ZenohSettings:
        """The orchestrator's Zenoh session, given the endpoints :meth:`resolve` chose."""
        return self._session(self.listen if self.connect else endpoints)

    def announce(self, run: str, endpoints: tuple[str, ...], zones: str) -> None:
        """Tell the operator how to start the agents this orchestrator waits for."""
        if self.external:
            ends = " ".join(f"--endpoint {e}" for e in endpoints)
            pki = f" --pki {self.pki}" if self.pki else ""
            print(f"waiting up to {self.wait_s:g} s for the agents of run {run}; start them with: "
                  f"voltzone agents --run {run} --zones {zones} {ends}{pki}", file=sys.stderr, flush=True)


RUN_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def prefix_argv(template: str, zone: int) -> list[str]:
    """The launch prefix of ``zone``'s agent (:attr:`Deployment.launch_prefix`) as argv."""
    if not template:
        return []
    try:
        return shlex.split(template.format(zone=zone))
    except (KeyError, IndexError, ValueError) as exc:
        raise InputError("--launch-prefix", "launch_prefix", template,
                         f"a command with {{zone}} for the zone id ({exc})") from None


@dataclass(frozen=True)
class AgentConfig:
    """Where an agent process finds its problem and its peers; how it solves comes with ``settings``."""

    case: str
    zones: str
    """a number of zones (partitioned here, deterministically) or a zones.json"""
    zone: int
    run: str
    settings: str | None = None
    """a settings JSON file (:class:`voltzone.settings.Settings`) as the orchestrator wrote it; without
    one: the case's weights and solver options and the agent settings below (the step message brings
    the orchestrator's settings either way, and the agent adopts them)"""
    method: str = AgentSettings.method
    max_rounds: int = AgentSettings.max_rounds
    heartbeat_s: float = AgentSettings.heartbeat_s
    heartbeat_timeout_s: float = AgentSettings.heartbeat_timeout_s
    weights: str | None = None
    """weight overrides (without ``settings`` only)"""
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    zenoh_config: str | None = None
    devices: str | None = None
    no_svc: bool = False
    free_q: bool | None = None
    """as RunConfig.free_q (None: the case's default)"""
    net_faults: str = ""
    """fault injection on this agent's publications, e.g. "drop=0.2,delay=50" (see voltzone.bus.faults)"""
    cut_dir: str | None = None
    """fault injection: while the file ``cut-<zone>`` exists in this folder the agent is cut off the bus"""
    connect_timeout_s: float = 30.0
    """after this long without reaching any ``connect`` endpoint the agent says so (and keeps trying)"""
    pki: str | None = None
    """a PKI folder (``voltzone pki``): mutual TLS, records signed with the identity's key"""
    identity: str | None = None
    """the agent's identity in ``pki`` (default ``zone<zone>``)"""
    launch_prefix: str = ""
    """:attr:`Deployment.launch_prefix` (for :func:`launch`)"""

    def credentials(self) -> Credentials | None:
        return Credentials.load(self.pki, self.identity or f"zone{self.zone}") if self.pki else None

    def solve_settings(self, case: Case) -> Settings:
        """The settings file's, or those built from the case and the fields above."""
        if self.settings:
            return Settings.load(self.settings)
        weights = Weights.from_case(case.data, case.name).with_overrides(self.weights)
        agent = AgentSettings(method=self.method, max_rounds=self.max_rounds, heartbeat_s=self.heartbeat_s,
                              heartbeat_timeout_s=self.heartbeat_timeout_s)
        return Settings(weights, SolverOptions.from_case(case.data), agent)


def run_agent(cfg: AgentConfig) -> int:
    # the same transformation as the orchestrator's, before the zoning
    case, devices = controlled_case(load_case(cfg.case), cfg.devices, no_svc=cfg.no_svc, free_q=cfg.free_q)
    net = case.network
    settings = cfg.solve_settings(case)
    zoning = zoning_for(case, devices, cfg.zones)
    creds = cfg.credentials()
    zenoh = ZenohTransport(ZenohSettings(listen=cfg.listen, connect=cfg.connect, config_file=cfg.zenoh_config,
                                         tls=creds.tls() if creds else None))
    transport = zenoh
    if cfg.net_faults:
        transport = FaultyTransport(zenoh, parse_fault_spec(cfg.net_faults, seed=cfg.zone))
    cut = None
    if cfg.cut_dir:
        flag = Path(cfg.cut_dir) / f"cut-{cfg.zone}"
        cut = flag.exists
    agent = ZoneAgent(net, devices, settings, zoning, cfg.zone, transport, cfg.run, cut=cut, credentials=creds)
    agent.start()
    parent = os.getppid()
    unreached = UnreachedWarning(cfg, zenoh)
    try:
        while not agent.stopped and os.getppid() == parent:
            if not agent.poll():
                transport.wait(IDLE_WAIT_S)
                unreached.check()
    finally:
        agent.stop()
        transport.close()
    return 0


class UnreachedWarning:
    """Says once, on stderr, which endpoints an agent could not reach within ``connect_timeout_s``
    (it keeps trying: Zenoh connects as soon as the orchestrator or router is up)."""

    def __init__(self, cfg: AgentConfig, transport: ZenohTransport) -> None:
        self.cfg, self.transport = cfg, transport
        self.since = time.monotonic()
        self.said = not cfg.connect

    def check(self) -> None:
        if self.said or time.monotonic() - self.since < self.cfg.connect_timeout_s:
            return
        self.said = True
        if self.transport.connected() == 0:
            print(f"voltzone agent zone {self.cfg.zone}: cannot reach {', '.join(self.cfg.connect)} after "
                  f"{self.cfg.connect_timeout_s:g} s (no Zenoh peer or router); still trying",
                  file=sys.stderr, flush=True)


IDLE_WAIT_S = 0.02
"""longest an idle agent waits for a message before it looks at its deadlines again (s); a message
wakes it at once (polling with short sleeps cost part of every round and CPU)"""

SINGLE_THREADED = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
"""set to 1 in the agents :func:`launch` starts, unless already set: agents launched together share one
machine, and OpenBLAS threads (numpy's, and the one casadi's MUMPS uses) that wait by spinning take
the cores from the other agents"""


def launch(cfg: AgentConfig, zone_ids: list[int]) -> list[subprocess.Popen]:
    """Start one ``voltzone agent`` process per zone (spawned fresh, never forked with a session),
    each with single-threaded linear algebra (:data:`SINGLE_THREADED`)."""
    env = dict(os.environ)
    for name in SINGLE_THREADED:
        env.setdefault(name, "1")
    procs = []
    for z in zone_ids:
        argv = [*prefix_argv(cfg.launch_prefix, z), sys.executable, "-m", "voltzone.orchestrator.cli", "agent",
                "--case", cfg.case, "--zones", cfg.zones, "--zone", str(z), "--run", cfg.run]
        if cfg.settings:
            argv += ["--settings", cfg.settings]
        else:
            argv += ["--method", cfg.method, "--max-rounds", str(cfg.max_rounds), "--heartbeat", str(cfg.heartbeat_s),
                     "--heartbeat-timeout", str(cfg.heartbeat_timeout_s)]
            if cfg.weights:
                argv += ["--weights", cfg.weights]
        for e in cfg.connect:
            argv += ["--connect", e]
        if cfg.zenoh_config:
            argv += ["--zenoh-config", cfg.zenoh_config]
        if cfg.devices:
            argv += ["--devices", cfg.devices]
        if cfg.net_faults:
            argv += ["--net-faults", cfg.net_faults]
        if cfg.cut_dir:
            argv += ["--cut-dir", cfg.cut_dir]
        if cfg.pki:
            argv += ["--pki", cfg.pki]
        argv += ["--no-svc"] * cfg.no_svc
        if cfg.free_q is not None:
            argv += ["--free-q" if cfg.free_q else "--no-free-q"]
        procs.append(subprocess.Popen(argv, stdin=subprocess.DEVNULL, env=env))
    return procs


def terminate(procs: list[subprocess.Popen], timeout_s: float = 10.0) -> None:
    """End every process by its own id: SIGTERM, then SIGKILL after ``timeout_s``.  A Ctrl-C during
    the wait (a second one, the first having led here) kills the rest at once and is raised again
    once every process has ended, so none is left running."""
    for p in procs:
        if p.poll() is None:
            p.terminate()
    deadline = time.monotonic() + timeout_s
    try:
        for p in procs:
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
    except KeyboardInterrupt:
        for p in procs:
            if p.poll() is None:
                p.kill()
        for p in procs:
            _wait_through_interrupts(p)
        raise


def _wait_through_interrupts(p: subprocess.Popen) -> None:
    """Wait for a killed process to end, whatever Ctrl-C comes meanwhile."""
    while True:
        try:
            p.wait(5)
            return
        except KeyboardInterrupt:
            continue
        except subprocess.TimeoutExpired:
            return
