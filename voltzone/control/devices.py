"""Controllable reactive devices: switchable banks (integer steps) and SVCs (continuous).

A device set carries its own power base ``s_base_mva``: the objective measures
bank and SVC reactive power in per unit of that base (the study uses 100 MVA
for its centralized set and 50 MVA for the decentralized variant, so one bank
step is 1 pu in both).
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, replace
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from voltzone.errors import InputError
from voltzone.grid.network import Network


@dataclass(frozen=True)
class Bank:
    """Switchable shunt bank at ``bus``: ``steps`` x ``step_mvar``; negative steps are reactors."""

    bus: int
    step_mvar: float
    min_steps: int
    max_steps: int
    initial_steps: int = 0
    replaces_shunt: bool = False
    """the bank is the bus's fixed shunt made switchable: ``initial_steps`` x ``step_mvar`` of the
    shunt's B leave the network's fixed shunts (:func:`absorb_shunts`), so the grid starts as the case has it"""


@dataclass(frozen=True)
class Svc:
    """Static var compensator at ``bus``, output between ``min_mvar`` and ``max_mvar`` (generation positive)."""

    bus: int
    min_mvar: float
    max_mvar: float
    cost: float = 1.0
    """factor on ``w_svc`` for this device's use; 0 for a generator's reactive power (``--free-q``)"""
    initial_setpoint_pu: float | None = None
    """voltage it regulates to before the first decision (a generator's set point); None: idle"""


@dataclass(frozen=True)
class DeviceSet:
    name: str
    s_base_mva: float
    banks: tuple[Bank, ...]
    svcs: tuple[Svc, ...]

    def without_svcs(self) -> DeviceSet:
        return replace(self, name=f"{self.name}-nosvc", svcs=())

    @cached_property
    def bank_position(self) -> dict[int, int]:
        """bus id -> position of its bank in :attr:`banks` (and in every step vector)"""
        return {b.bus: k for k, b in enumerate(self.banks)}

    @cached_property
    def svc_position(self) -> dict[int, int]:
        """bus id -> position of its SVC in :attr:`svcs`"""
        return {s.bus: k for k, s in enumerate(self.svcs)}

    @property
    def bank_buses(self) -> list[int]:
        return [b.bus for b in self.banks]

    @property
    def svc_buses(self) -> list[int]:
        return [s.bus for s in self.svcs]

    def initial_steps(self) -> np.ndarray:
        return np.array([b.initial_steps for b in self.banks], dtype=int)

    def initial_setpoints(self) -> np.ndarray | None:
        """Set points (pu) before the first decision, or None if every SVC starts idle."""
        if all(s.initial_setpoint_pu is None for s in self.svcs):
            return None
        return np.array([1.0 if s.initial_setpoint_pu is None else s.initial_setpoint_pu for s in self.svcs])

    def bank_mvar(self, steps: np.ndarray, n_bus: int, index: Mapping[int, int]) -> np.ndarray:
        """Reactive injection (MVAr) of the banks at ``steps``, per bus position."""
        q = np.zeros(n_bus)
        for b, n in zip(self.banks, steps, strict=True):
            q[index[b.bus]] += n * b.step_mvar
        return q

    def svc_mvar_by_bus(self, svc_mvar: np.ndarray, n_bus: int, index: Mapping[int, int]) -> np.ndarray:
        q = np.zeros(n_bus)
        for s, v in zip(self.svcs, svc_mvar, strict=True):
            q[index[s.bus]] += v
        return q


Q_LIMIT_CAP_MVAR = 9999.0
"""generator reactive limits beyond this (or infinite) are taken as this (MVAr)"""


def with_free_q(net: Network, devs: DeviceSet) -> tuple[Network, DeviceSet]:
    """Generators become free-Q within their limits (issue 8's option).

    Every PV bus (not the reference) without an SVC of its own becomes a PQ bus whose generators'
    reactive output is a continuous control: a device with the generators' summed Q limits, no
    use cost, regulating to the generators' voltage set point until the optimiser moves it.  In
    the plant it acts like an SVC (PV at its set point inside the limits, PQ at a limit).
    """
    from dataclasses import replace as _replace

    from voltzone.grid.network import BusType

    has_svc = {s.bus for s in devs.svcs}
    gens_at: dict[int, list] = {}
    for g in net.generators:
        if g.in_service:
            gens_at.setdefault(g.bus, []).append(g)
    convert = {b.id for b in net.buses if b.type == BusType.PV and b.id not in has_svc and b.id in gens_at}
    buses = tuple(_replace(b, type=BusType.PQ) if b.id in convert else b for b in net.buses)
    generators = tuple(_replace(g, q_mvar=0.0) if g.bus in convert else g for g in net.generators)
    extra = []
    for bus in sorted(convert):
        gs = gens_at[bus]
        lo = max(-Q_LIMIT_CAP_MVAR, float(sum(g.qmin_mvar for g in gs)))
        hi = min(Q_LIMIT_CAP_MVAR, float(sum(g.qmax_mvar for g in gs)))
        vset = next(b.vm_pu for b in net.buses if b.id == bus)
        extra.append(Svc(bus=bus, min_mvar=min(lo, 0.0), max_mvar=max(hi, 0.0), cost=0.0, initial_setpoint_pu=vset))
    svcs = tuple(sorted((*devs.svcs, *extra), key=lambda s: s.bus))
    return _replace(net, buses=buses, generators=generators), _replace(devs, name=f"{devs.name}+free-q", svcs=svcs)


def absorb_shunts(net: Network, devs: DeviceSet, source: str = "devices") -> Network:
    """``net`` without the fixed shunt susceptance that banks marked ``replaces_shunt`` now switch.

    The bank's initial output (``initial_steps`` x ``step_mvar``, MVAr at 1 pu) leaves the bus's
    fixed shunt; a shunt left with neither G nor B is dropped.  Raises :class:`InputError` where
    a bus has no fixed shunt of that size and sign to replace."""
    from dataclasses import replace as _replace

    taken = {b.bus: b.initial_steps * b.step_mvar for b in devs.banks if b.replaces_shunt}
    if not taken:
        return net
    shunts = []
    for sh in net.shunts:
        q = taken.pop(sh.bus, 0.0)
        if q and (q * sh.b_mvar <= 0 or abs(q) > abs(sh.b_mvar) + 1e-6):
            raise InputError(source, f"banks[bus {sh.bus}].replaces_shunt", q,
                             f"the bus's fixed shunt has B = {sh.b_mvar:g} MVAr")
        left = _replace(sh, b_mvar=sh.b_mvar - q)
        if abs(left.b_mvar) > 1e-9 or left.g_mw != 0:
            shunts.append(left)
    if taken:
        bus, q = next(iter(taken.items()))
        raise InputError(source, f"banks[bus {bus}].replaces_shunt", q, "the bus has no fixed shunt")
    return _replace(net, shunts=tuple(shunts))


def validate_devices(devs: DeviceSet, net: Network, source: str) -> DeviceSet:
    """Raise :class:`InputError` on a device at an unknown bus, inverted limits, NaN or duplicates."""
    if not (math.isfinite(devs.s_base_mva) and devs.s_base_mva > 0):
        raise InputError(source, "s_base_mva", devs.s_base_mva, "must be a positive number")
    known = set(net.bus_index)
    for kind, items in (("banks", devs.banks), ("svcs", devs.svcs)):
        seen: set[int] = set()
        for k, d in enumerate(items):
            where = f"{kind}[{k}]"
            if d.bus not in known:
                raise InputError(source, f"{where}.bus", d.bus, f"unknown bus of {net.name}")
            if d.bus in seen:
                raise InputError(source, f"{where}.bus", d.bus, f"a second entry in {kind} for the same bus")
            seen.add(d.bus)
            for name, value in vars(d).items():
                if isinstance(value, float) and not math.isfinite(value):
                    raise InputError(source, f"{where}.{name}", value, "must be a finite number")
    for k, b in enumerate(devs.banks):
        if b.step_mvar <= 0:
            raise InputError(source, f"banks[{k}].step_mvar", b.step_mvar, "must be positive")
        if b.min_steps > b.max_steps:
            raise InputError(source, f"banks[{k}].min_steps", b.min_steps, f"larger than max_steps={b.max_steps}")
        if not b.min_steps <= b.initial_steps <= b.max_steps:
            raise InputError(source, f"banks[{k}].initial_steps", b.initial_steps, "outside [min_steps, max_steps]")
    for k, s in enumerate(devs.svcs):
        if s.cost < 0:
            raise InputError(source, f"svcs[{k}].cost", s.cost, "must be >= 0")
        if s.min_mvar > s.max_mvar:
            raise InputError(source, f"svcs[{k}].min_mvar", s.min_mvar, f"larger than max_mvar={s.max_mvar}")
    return devs


def _num(d: Mapping[str, Any], key: str, source: str, where: str, default: Any = None, integer: bool = False) -> Any:
    if key not in d:
        if default is not None:
            return default
        raise InputError(source, f"{where}{key}", None, "missing field")
    v = d[key]
    ok = isinstance(v, int) if integer else isinstance(v, int | float)
    if isinstance(v, bool) or not ok:
        raise InputError(source, f"{where}{key}", v, "expected an integer" if integer else "expected a number")
    return v


def _bus_list(spec: Any, net: Network, source: str, field: str) -> list[int]:
    if spec == "all":
        return [b.id for b in net.buses]
    if not isinstance(spec, list) or not all(isinstance(x, int) and not isinstance(x, bool) for x in spec):
        raise InputError(source, field, spec, 'expected "all" or a list of bus ids')
    return list(spec)


def device_set_from_case_spec(spec: Mapping[str, Any], net: Network, name: str, source: str) -> DeviceSet:
    """The case file's compact form: one bank range and one SVC range for a list of buses."""
    where = f"devices.{name}."
    s_base = float(_num(spec, "s_base_mva", source, where))
    step = float(_num(spec, "bank_step_mvar", source, where))
    banks_spec = spec.get("banks", {})
    svc_spec = spec.get("svc", {})
    for part, value in (("banks", banks_spec), ("svc", svc_spec)):
        if not isinstance(value, Mapping):
            raise InputError(source, f"{where}{part}", type(value).__name__, "expected an object")
    banks = tuple(
        Bank(
            bus=b,
            step_mvar=step,
            min_steps=_num(banks_spec, "min_steps", source, f"{where}banks.", integer=True),
            max_steps=_num(banks_spec, "max_steps", source, f"{where}banks.", integer=True),
        )
        for b in _bus_list(banks_spec.get("buses", []), net, source, f"{where}banks.buses")
    )
    svcs = tuple(
        Svc(
            bus=b,
            min_mvar=float(_num(svc_spec, "min_mvar", source, f"{where}svc.")),
            max_mvar=float(_num(svc_spec, "max_mvar", source, f"{where}svc.")),
        )
        for b in _bus_list(svc_spec.get("buses", []), net, source, f"{where}svc.buses")
    )
    return validate_devices(DeviceSet(name=name, s_base_mva=s_base, banks=banks, svcs=svcs), net, source)


def device_set_from_dict(raw: Any, net: Network, name: str, source: str) -> DeviceSet:
    """The device-file form: explicit ``banks`` and ``svcs`` lists (see README)."""
    if not isinstance(raw, Mapping):
        raise InputError(source, "<root>", type(raw).__name__, "expected a table/object")
    banks = []
    for k, b in enumerate(raw.get("banks", [])):
        w = f"banks[{k}]."
        if not isinstance(b, Mapping):
            raise InputError(source, f"banks[{k}]", b, "expected a table/object")
        banks.append(
            Bank(
                bus=_num(b, "bus", source, w, integer=True),
                step_mvar=float(_num(b, "step_mvar", source, w)),
                min_steps=_num(b, "min_steps", source, w, integer=True),
                max_steps=_num(b, "max_steps", source, w, integer=True),
                initial_steps=_num(b, "initial_steps", source, w, default=0, integer=True),
                replaces_shunt=bool(b.get("replaces_shunt", False)),
            )
        )
    svcs = []
    for k, s in enumerate(raw.get("svcs", [])):
        w = f"svcs[{k}]."
        if not isinstance(s, Mapping):
            raise InputError(source, f"svcs[{k}]", s, "expected a table/object")
        svcs.append(
            Svc(
                bus=_num(s, "bus", source, w, integer=True),
                min_mvar=float(_num(s, "min_mvar", source, w)),
                max_mvar=float(_num(s, "max_mvar", source, w)),
                cost=float(_num(s, "cost", source, w, default=1.0)),
            )
        )
    unknown = set(raw) - {"name", "s_base_mva", "banks", "svcs"}
    if unknown:
        raise InputError(source, sorted(unknown)[0], "…", "unknown field (expected name, s_base_mva, banks, svcs)")
    s_base = float(_num(raw, "s_base_mva", source, "", default=net.base_mva))
    devs = DeviceSet(name=str(raw.get("name", name)), s_base_mva=s_base, banks=tuple(banks), svcs=tuple(svcs))
    return validate_devices(devs, net, source)


def device_file_dict(devs: DeviceSet) -> dict:
    """The device-file form of ``devs`` (what :func:`device_set_from_dict` reads back)."""
    return {
        "name": devs.name,
        "s_base_mva": devs.s_base_mva,
        "banks": [{"bus": b.bus, "step_mvar": b.step_mvar, "min_steps": b.min_steps, "max_steps": b.max_steps,
                   "initial_steps": b.initial_steps} | ({"replaces_shunt": True} if b.replaces_shunt else {})
                  for b in devs.banks],
        "svcs": [{"bus": s.bus, "min_mvar": s.min_mvar, "max_mvar": s.max_mvar}
                 | ({"cost": s.cost} if s.cost != 1.0 else {}) for s in devs.svcs],
    }


def load_device_file(path: str | Path, net: Network) -> DeviceSet:
    """Read a ``.json`` or ``.toml`` device file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError(str(p), "file", str(p), exc.strerror or "cannot be read") from None
    try:
        raw = tomllib.loads(text) if p.suffix == ".toml" else json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise InputError(str(p), "syntax", str(exc).split("\n")[0][:60], "cannot be parsed") from None
    return device_set_from_dict(raw, net, p.stem, str(p))


