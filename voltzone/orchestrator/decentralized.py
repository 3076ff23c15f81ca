"""Decentralized control seen from the orchestrator: one Controller that talks to the zone agents.

Per step it measures the plant's state with the previous settings (the boundary voltages an
``independent`` agent holds and an ``exchange`` agent starts from), publishes the step, waits for
every zone's decision (driving in-process agents itself, or listening to agent processes over
Zenoh) and assembles them into one decision for the plant.
"""

from __future__ import annotations

import time
import uuid

import numpy as np

from voltzone.agents.zone_agent import AgentSettings, ZoneAgent, drive
from voltzone.bus.codec import DecodeError, Message, decode, encode
from voltzone.bus.transport import InProcessHub, InProcessTransport, Transport, key, wait_alive
from voltzone.control.backends import Status
from voltzone.control.controllers import Decision, StepInput
from voltzone.control.devices import DeviceSet
from voltzone.control.options import SolverOptions, Weights
from voltzone.errors import PowerFlowError, VoltzoneError
from voltzone.grid.network import Network
from voltzone.orchestrator.plant import plant_flow
from voltzone.zones.model import Zoning

_STATUS_ORDER = ["error", "infeasible", "interrupted", "optimal"]


class DecentralizedController:
    """``independent`` or ``exchange`` over a transport; ``agents`` given: in-process, driven here."""

    def __init__(self, net: Network, devices: DeviceSet, zoning: Zoning, transport: Transport, run: str,
                 method: str, agents: list[ZoneAgent] | None = None, decision_timeout_s: float = 900.0) -> None:
        self.name = method
        self.net, self.devices, self.zoning = net, devices, zoning
        self.transport, self.run, self.agents = transport, run, agents
        self.timeout = decision_timeout_s
        self.sub_dec = transport.subscribe(key(run, "zone", "*", "decision"))
        self.sub_bnd = transport.subscribe(key(run, "zone", "*", "boundary"))
        self.seq = 0
        self.rejected = 0

    def _measure(self, inp: StepInput) -> tuple[dict[int, float], dict[int, float]]:
        try:
            pf = plant_flow(self.net, inp.p_mw, inp.q_mvar, self.devices, inp.prev_steps, inp.prev_svc_mvar, None,
                            inp.prev_svc_setpoint_pu).pf
            vm, va = pf.vm_pu, pf.va_rad
        except PowerFlowError:  # no measurable state: start from the flat profile
            vm, va = np.ones(self.net.n_bus), np.zeros(self.net.n_bus)
        ids = self.net.bus_ids
        return {int(b): float(v) for b, v in zip(ids, vm, strict=True)}, {
            int(b): float(a) for b, a in zip(ids, va, strict=True)}

    def decide(self, inp: StepInput) -> Decision:
        t0 = time.perf_counter()
        vm, va = self._measure(inp)
        self.seq += 1
        msg = Message("step", self.run, inp.step, 0, -1, self.seq, {
            "p_mw": [float(x) for x in inp.p_mw], "q_mvar": [float(x) for x in inp.q_mvar],
            "prev_steps": [int(x) for x in inp.prev_steps], "prev_svc_mvar": [float(x) for x in inp.prev_svc_mvar],
            "boundary_vm": vm, "boundary_va": va, "deadline_s": self.timeout,
        })
        self.transport.publish(key(self.run, "step"), encode(msg))
        got: dict[int, Message] = {}
        boundary_msgs = 0
        zones = {z.id for z in self.zoning.zones}
        deadline = time.monotonic() + self.timeout

        def collect() -> bool:
            nonlocal boundary_msgs
            while not self.sub_bnd.queue.empty():
                self.sub_bnd.queue.get_nowait()
                boundary_msgs += 1
            while not self.sub_dec.queue.empty():
                _, data = self.sub_dec.queue.get_nowait()
                try:
                    m = decode(data)
                except DecodeError:
                    self.rejected += 1
                    continue
                if m.kind == "decision" and m.run == self.run and m.step == inp.step and m.sender in zones:
                    got[m.sender] = m
            return set(got) == zones

        if self.agents is not None:
            drive(self.agents, collect, self.timeout)
        else:
            resend = time.monotonic() + 5.0
            while not collect():
                now = time.monotonic()
                if now > deadline:
                    break
                if boundary_msgs == 0 and not got and now > resend:  # the step may have been lost: send again
                    self.transport.publish(key(self.run, "step"), encode(msg))
                    resend = now + 5.0
                time.sleep(0.005)
        return self._assemble(inp, got, boundary_msgs, time.perf_counter() - t0)

    def _assemble(self, inp: StepInput, got: dict[int, Message], boundary_msgs: int, wall: float) -> Decision:
        steps = inp.prev_steps.copy()
        svc = inp.prev_svc_mvar.copy()
        setp = (inp.prev_svc_setpoint_pu.copy() if inp.prev_svc_setpoint_pu is not None
                else np.ones(len(self.devices.svcs)))
        bank_pos = {b.bus: k for k, b in enumerate(self.devices.banks)}
        svc_pos = {s.bus: k for k, s in enumerate(self.devices.svcs)}
        p_free: dict[int, float] = {}
        vm: dict[int, float] = {}
        statuses, rounds, mismatch = [], 0, 0.0
        for m in got.values():
            p = m.payload
            for b, n in p["bank_steps"].items():
                steps[bank_pos[b]] = n
            for b, q in p["svc_mvar"].items():
                svc[svc_pos[b]] = q
            for b, v in p["svc_setpoint_pu"].items():
                setp[svc_pos[b]] = v
            p_free.update(p["p_free_mw"])
            vm.update(p["vm"])
            statuses.append(p["status"])
            rounds = max(rounds, p["rounds"])
            mismatch = max(mismatch, p["mismatch"])
        missing = sorted({z.id for z in self.zoning.zones} - set(got))
        worst = min(statuses, key=lambda s: _STATUS_ORDER.index(s) if s in _STATUS_ORDER else 0, default="error")
        status = Status(worst) if not missing else Status.ERROR
        return Decision(
            bank_steps=steps, svc_mvar=svc, status=status, p_free_mw=p_free or None,
            predicted_vm=vm if len(vm) == self.net.n_bus else None,
            svc_setpoint_pu=setp if self.devices.svcs else None, seconds=wall,
            message=f"{len(got)} zones, {rounds} rounds, mismatch {mismatch:.2g}"
            + (f", no decision from zones {missing}: previous settings held" if missing else ""),
            extra={"rounds": rounds, "messages": boundary_msgs + len(got) + 1, "mismatch": mismatch,
                   "missing_zones": missing},
        )

    def wait_for_agents(self, timeout_s: float = 60.0) -> None:
        """Block until every zone agent's liveliness token is visible (publications before are lost)."""
        missing = wait_alive(self.transport, self.run, {f"zone{z.id}" for z in self.zoning.zones}, timeout_s)
        if missing:
            raise VoltzoneError(f"zone agents not reachable after {timeout_s:.0f} s: {sorted(missing)}")

    def close(self) -> None:
        """Tell the agents to stop, then release the subscriptions."""
        self.seq += 1
        self.transport.publish(key(self.run, "step"), encode(Message("stop", self.run, -1, 0, -1, self.seq, {})))
        self.sub_dec.close()
        self.sub_bnd.close()


def in_process(net: Network, devices: DeviceSet, weights: Weights, options: SolverOptions, zoning: Zoning,
               method: str, settings: AgentSettings | None = None) -> DecentralizedController:
    """Agents and orchestrator in this process on the in-process transport (tests, quick runs)."""
    if method not in ("independent", "exchange"):
        raise VoltzoneError(f"unknown decentralized method {method!r}")
    run = uuid.uuid4().hex[:8]
    hub = InProcessHub()
    settings = settings or AgentSettings(method=method)
    if settings.method != method:
        raise VoltzoneError("settings.method differs from method")
    agents = [ZoneAgent(net, devices, weights, options, zoning, z.id, InProcessTransport(hub), run, settings)
              for z in zoning.zones]
    for a in agents:
        a.start()
    return DecentralizedController(net, devices, zoning, InProcessTransport(hub), run, method, agents)
