"""A supervised decentralized run: agent processes over Zenoh, the fail-safe orchestrator, the
append-only decision log, and fault injection (docs/failsafe.md).

Per step: apply the faults due at this step, publish the step, collect every zone's decision
until the deadline (zones that are dead, hung or silent are taken over by the rule controller),
verify the decision in the plant, append it to the decision log and publish its record on the bus
(for observers: ``voltzone console --live ENDPOINT``), then restart dead agents (they
rejoin at the next step from the step message, which carries the logged state) and resume hung
ones.  A restarted orchestrator reads the log and resumes after the last complete step.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from voltzone.agents.process import AgentConfig, Deployment, launch, terminate
from voltzone.agents.settings import AgentSettings
from voltzone.bus.transport import ZenohTransport, wait_alive
from voltzone.control.controllers import Decision, OptimalController
from voltzone.errors import InputError
from voltzone.grid.network import Network
from voltzone.orchestrator.decentralized import DecentralizedController, FailSafe
from voltzone.orchestrator.decision_log import DecisionLog
from voltzone.orchestrator.runs import Prepared, RunConfig, centralized_on, prepare
from voltzone.orchestrator.simulate import PlantState, record_step
from voltzone.outputs import atomic_file
from voltzone.zones.model import zoning_for

NET_FAULTS = ("drop", "delay", "duplicate", "reorder", "corrupt")
ZONE_FAULTS = ("kill", "hang", "solver-timeout")
FAULT_KINDS = (*ZONE_FAULTS, *NET_FAULTS, "partition", "line-out", "kill-orchestrator")
SPEC_HELP = ("kill:ZONE@STEP, hang:ZONE@STEP, drop:RATE, delay:MS, duplicate:RATE, reorder:RATE, corrupt:RATE, "
             "partition:ZONE@STEP-STEP, solver-timeout:ZONE@STEP, line-out:LINE@STEP, kill-orchestrator@STEP")


@dataclass(frozen=True)
class Fault:
    """One injected fault; steps are 0-based here (1-based in the spec text)."""

    kind: str
    text: str
    zone: int | None = None
    step: int | None = None
    until: int | None = None
    value: float | None = None
    line: int | None = None

    def at(self, k: int) -> bool:
        return self.step is not None and (self.step <= k <= (self.until if self.until is not None else self.step))


def parse_fault(text: str, net: Network, zone_ids: list[int], steps: int) -> Fault:
    """Parse one SPEC; a one-line InputError names the spec and what is wrong."""
    t = text.strip()

    def bad(reason: str) -> InputError:
        return InputError("--inject", "SPEC", t, reason)

    def step_no(s: str) -> int:
        if not s.isdigit() or not 1 <= int(s) <= steps:
            raise bad(f"step must be between 1 and {steps}")
        return int(s) - 1

    def zone_no(s: str) -> int:
        if not s.lstrip("-").isdigit() or int(s) not in zone_ids:
            raise bad(f"zone must be one of {zone_ids}")
        return int(s)

    if m := re.fullmatch(r"kill-orchestrator@(\w+)", t):
        k = step_no(m[1])
        if k == 0:
            raise bad("the orchestrator can only be killed from step 2 on (step 1 has nothing to resume)")
        return Fault("kill-orchestrator", t, step=k)
    kind, _, arg = t.partition(":")
    if kind not in FAULT_KINDS or not arg:
        raise bad(f"known: {SPEC_HELP}")
    if kind in NET_FAULTS:
        return Fault(kind, t, value=_net_fault_value(kind, arg, bad))
    target, _, when = arg.partition("@")
    if not when:
        raise bad("needs @STEP")
    if kind == "partition":
        a, _, b = when.partition("-")
        s0, s1 = step_no(a), step_no(b or a)
        if s1 < s0:
            raise bad("the partition ends before it starts")
        return Fault(kind, t, zone=zone_no(target), step=s0, until=s1)
    if kind == "line-out":
        ids = [br.id for br in net.branches]
        if not target.isdigit() or int(target) not in ids:
            raise bad(f"no branch {target} (branches {ids[0]}..{ids[-1]})")
        return Fault(kind, t, line=int(target), step=step_no(when), until=steps - 1)
    return Fault(kind, t, zone=zone_no(target), step=step_no(when))


def _net_fault_value(kind: str, arg: str, bad) -> float:
    """The delay (ms, 0 .. 60000) or the rate (0 .. 1) of a network fault."""
    try:
        value = float(arg)
    except ValueError:
        raise bad("needs a number") from None
    if kind == "delay" and not 0 <= value <= 60_000:
        raise bad("delay must be between 0 and 60000 ms")
    if kind != "delay" and not 0 <= value <= 1:
        raise bad("rate must be between 0 and 1")
    return value


def parse_faults(spec: str, net: Network, zone_ids: list[int], steps: int) -> list[Fault]:
    parts = [p for p in spec.split(",") if p.strip()] if spec else []
    return [parse_fault(p, net, zone_ids, steps) for p in parts]


@dataclass(frozen=True)
class SuperviseConfig:
    case: str = "south_norway16"
    profile: str | None = "heavy"
    zones: str = "3"
    steps: int | None = None
    method: str = AgentSettings.method
    max_rounds: int = AgentSettings.max_rounds
    devices: str | None = None
    weights: str | None = None
    deadline_s: float = 60.0
    """every step ends by then (s)"""
    heartbeat_s: float = AgentSettings.heartbeat_s
    heartbeat_timeout_s: float = AgentSettings.heartbeat_timeout_s
    log: str = "out/decisions.jsonl"
    pids_file: str | None = None
    """where the agents' process ids are written (for whoever must clean up after a killed orchestrator)"""
    progress: bool = True
    deployment: Deployment = field(default_factory=Deployment)
    """run id, listen endpoints, and whether the agents are launched here or started elsewhere"""
    last_resort: bool = True
    """a step the zones stop before they agree, agree on steps whose flow has no solution, or agree only
    on fixed candidates (none of their integer passes), is decided by the centralized controller
    (rebuilt on the tripped grid while lines are out); off: the automatics' safety check only"""


@dataclass
class _Agents:
    cfg: AgentConfig
    procs: dict[int, subprocess.Popen] = field(default_factory=dict)
    stopped: set[int] = field(default_factory=set)

    def start(self, zone: int) -> None:
        self.procs[zone] = launch(self.cfg, [zone])[0]

    def write_pids(self, path: str | None) -> None:
        if path:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            with atomic_file(path) as fh:
                fh.write(" ".join(str(p.pid) for p in self.procs.values()))


def prepare_supervised(cfg: SuperviseConfig) -> Prepared:
    return prepare(RunConfig(case=cfg.case, profile=cfg.profile, steps=cfg.steps, devices=cfg.devices,
                             weights=cfg.weights, progress=False))


def state_of(entry: dict) -> PlantState:
    """The plant's device state a decision-log entry records (after its step)."""
    setp = None if entry["svc_setpoint_pu"] is None else np.asarray(entry["svc_setpoint_pu"], dtype=float)
    return PlantState(np.asarray(entry["bank_steps"], dtype=int), np.asarray(entry["svc_mvar"], dtype=float), setp)


def _state(log: DecisionLog, prep: Prepared) -> tuple[PlantState, tuple[int, ...]]:
    """The plant's device state and the outages after the log's last complete step."""
    if not log.entries:
        return PlantState.initial(prep.devices), ()
    return state_of(log.entries[-1]), tuple(log.entries[-1]["outages"])


def supervised_run(cfg: SuperviseConfig, faults: list[Fault]) -> list[dict]:
    """Run (or resume) the supervised run; returns every logged step (JSON records)."""
    prep = prepare_supervised(cfg)
    case, devices, weights = prep.case, prep.devices, prep.weights
    zoning = zoning_for(case, devices, cfg.zones)
    zone_ids = [z.id for z in zoning.zones]
    n = len(prep.injections)
    log = DecisionLog(cfg.log)
    if log.next_step >= n:
        return [e["record"] for e in log.entries]
    net_spec = {f.kind: f.value for f in faults if f.kind in NET_FAULTS}
    external = cfg.deployment.external
    if external and (faults or cfg.pids_file):
        raise InputError("--agents", "agents", "external", "faults and --pids-file need the agents launched here")
    run, endpoints = cfg.deployment.resolve()
    cfg.deployment.check_agents(zone_ids)
    settings = prep.settings(AgentSettings(method=cfg.method, max_rounds=cfg.max_rounds, heartbeat_s=cfg.heartbeat_s,
                                           heartbeat_timeout_s=cfg.heartbeat_timeout_s))
    with tempfile.TemporaryDirectory(prefix="voltzone-cuts-") as cuts:
        settings.write(Path(cuts) / "settings.json")
        transport = ZenohTransport(cfg.deployment.session(endpoints))
        agents = _Agents(AgentConfig(
            case=cfg.case, zones=cfg.zones, zone=-1, run=run, settings=str(Path(cuts) / "settings.json"),
            connect=endpoints, devices=cfg.devices,
            net_faults=",".join(f"{k}={v}" for k, v in net_spec.items()), cut_dir=cuts, pki=cfg.deployment.pki,
            launch_prefix=cfg.deployment.launch_prefix))
        ctrl = None
        try:
            if external:
                cfg.deployment.announce(run, endpoints, cfg.zones)
            else:
                for z in zone_ids:
                    agents.start(z)
                agents.write_pids(cfg.pids_file)
            ctrl = DecentralizedController(case.network, devices, zoning, transport, run, settings,
                                           failsafe=FailSafe(cfg.deadline_s, cfg.heartbeat_timeout_s),
                                           credentials=cfg.deployment.credentials())
            ctrl.check_agreed_flows = True  # this run operates the grid: no agreed step may collapse it
            if cfg.last_resort:
                ctrl.use_last_resort(lambda net: centralized_on(prep, net))
            ctrl.wait_for_agents(cfg.deployment.wait_s, endpoints, None if external else dict(agents.procs))
            state, outages = _state(log, prep)
            ctrl.set_outages(outages)
            for k in range(log.next_step, n):
                _step_faults(k, faults, ctrl, agents, cuts)
                net = ctrl.net
                inp = state.step_input(k, net, devices, *prep.injections[k])
                t = time.monotonic()
                decision = ctrl.decide(inp)
                wall = time.monotonic() - t
                rec = record_step(net, devices, weights, inp, decision, state.voltage)
                rec.extra.update(wall_seconds=wall, faults=[f.text for f in faults if f.at(k)],
                                 rejected=ctrl.rejected)
                state = PlantState.after(decision, rec, devices)
                written = rec.to_json()
                log.append({"step": k, "bank_steps": [int(x) for x in state.steps],
                            "svc_mvar": [float(x) for x in state.svc_mvar],
                            "svc_setpoint_pu": None if state.setpoints is None else [float(x) for x in state.setpoints],
                            "outages": list(ctrl.outages), "record": written})
                ctrl.publish_record(k, written)
                if cfg.progress:
                    print(f"step {k + 1}/{n}: {rec.status}, {wall:.1f} s, fallback zones "
                          f"{decision.extra['fallback_zones']}, max violation {rec.max_violation_kv:.3f} kV",
                          flush=True)
                _after_step(k, faults, ctrl, agents, cuts, cfg)
        finally:
            if ctrl is not None:
                ctrl.close()
            for pr in agents.procs.values():  # a stopped process cannot handle SIGTERM
                if pr.poll() is None:
                    os.kill(pr.pid, signal.SIGCONT)
            terminate(list(agents.procs.values()))
            transport.close()
    return [e["record"] for e in log.entries]


def _cut_file(cuts: str, zone: int) -> Path:
    return Path(cuts) / f"cut-{zone}"


def _step_faults(k: int, faults: list[Fault], ctrl: DecentralizedController, agents: _Agents, cuts: str) -> None:
    ctrl.time_limit_overrides = {}
    for f in faults:
        if not f.at(k):
            continue
        if f.kind == "kill":
            agents.procs[f.zone].send_signal(signal.SIGKILL)
            agents.procs[f.zone].wait(10)
        elif f.kind == "hang":
            os.kill(agents.procs[f.zone].pid, signal.SIGSTOP)
            agents.stopped.add(f.zone)
        elif f.kind == "partition":
            _cut_file(cuts, f.zone).touch()
        elif f.kind == "solver-timeout":
            ctrl.time_limit_overrides[f.zone] = 1e-3
        elif f.kind == "line-out" and f.line not in ctrl.outages:
            ctrl.set_outages((*ctrl.outages, f.line))


def _after_step(k: int, faults: list[Fault], ctrl: DecentralizedController, agents: _Agents, cuts: str,
                cfg: SuperviseConfig) -> None:
    for z in list(agents.stopped):
        os.kill(agents.procs[z].pid, signal.SIGCONT)
        agents.stopped.discard(z)
    for f in faults:
        if f.kind == "partition" and f.until == k:
            _cut_file(cuts, f.zone).unlink(missing_ok=True)
    restarted = [z for z, p in agents.procs.items() if p.poll() is not None]
    for z in restarted:  # a dead agent is restarted and rejoins at the next step
        agents.start(z)
    if restarted:
        agents.write_pids(cfg.pids_file)
        wait_alive(ctrl.transport, ctrl.run, {f"zone{z}" for z in restarted}, cfg.deadline_s)


def centralized_with_outages(prep: Prepared, outages: dict[int, int], entries: list[dict] | None = None,
                             same_state: bool = False) -> list[dict]:
    """The centralized yardstick of a line-out: branch ``id`` trips at step ``outages[id]`` (0-based).

    With ``entries``, the decision log of the run under test: its steps before the first outage are
    copied, and centralized control faces the outage from the state that run was in when the line
    tripped; with ``same_state`` as well, every later step starts from the state the run's own
    previous step left (the per-step yardstick: one problem per step, as in ``side_by_side``)."""
    net0 = prep.case.network
    devices, weights = prep.devices, prep.weights
    first = min(outages.values(), default=0) if entries is not None else 0
    records = [e["record"] for e in (entries or [])[:first]]
    state = state_of(entries[first - 1]) if entries is not None and first > 0 else PlantState.initial(devices)
    key, ctrl = None, None
    for k in range(first, len(prep.injections)):
        p, q = prep.injections[k]
        out = tuple(sorted(b for b, s in outages.items() if s <= k))
        if out != key:
            net = net0
            for b in out:
                net = net.without_branch(b)
            ctrl = OptimalController(net, devices, weights, prep.options, stability_limit=prep.stability_limit)
            key = out
        if same_state and entries is not None and k > 0:
            state = state_of(entries[k - 1])
        inp = state.step_input(k, ctrl.net, devices, p, q)
        d: Decision = ctrl.decide(inp)
        rec = record_step(ctrl.net, devices, weights, inp, d, state.voltage)
        records.append(rec.to_json())
        state = PlantState.after(d, rec, devices)
    return records


__all__ = ["Fault", "parse_fault", "parse_faults", "SuperviseConfig", "supervised_run", "centralized_with_outages",
           "state_of", "FAULT_KINDS", "SPEC_HELP"]
