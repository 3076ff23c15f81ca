"""Checks a network before use; each failure is an :class:`InputError` naming source, field and value."""

from __future__ import annotations

import math

from voltzone.errors import InputError
from voltzone.grid.network import BusType, Network
from voltzone.grid.powerflow import islands_without_reference


def _finite(source: str, field: str, value: float) -> None:
    if not math.isfinite(value):
        raise InputError(source, field, value, "must be a finite number")


def validate_network(net: Network, source: str) -> Network:
    """Raise on the first problem found; return the network unchanged when it is sound."""
    if net.base_mva <= 0 or not math.isfinite(net.base_mva):
        raise InputError(source, "baseMVA", net.base_mva, "must be a positive number")
    if not net.buses:
        raise InputError(source, "bus", 0, "the network has no buses")
    seen: set[int] = set()
    for i, b in enumerate(net.buses):
        if b.id in seen:
            raise InputError(source, f"bus[{i}].id", b.id, "duplicate bus id")
        seen.add(b.id)
        for name in ("base_kv", "vm_pu", "va_deg", "vmin_pu", "vmax_pu", "free_p_min_mw", "participation"):
            _finite(source, f"bus[{b.id}].{name}", getattr(b, name))
        if b.base_kv <= 0:
            raise InputError(source, f"bus[{b.id}].base_kv", b.base_kv, "must be positive")
        if b.vmin_pu > b.vmax_pu:
            raise InputError(source, f"bus[{b.id}].vmin_pu", b.vmin_pu, f"larger than vmax_pu={b.vmax_pu}")
    for br in net.branches:
        where = f"branch[{br.id}]"
        for end in ("from_bus", "to_bus"):
            bus = getattr(br, end)
            if bus not in seen:
                raise InputError(source, f"{where}.{end}", bus, "unknown bus")
        if br.from_bus == br.to_bus:
            raise InputError(source, f"{where}.to_bus", br.to_bus, "branch connects a bus to itself")
        for name in ("r_pu", "x_pu", "b_pu", "tap", "shift_deg"):
            _finite(source, f"{where}.{name}", getattr(br, name))
        if br.r_pu < 0:
            raise InputError(source, f"{where}.r_pu", br.r_pu, "negative resistance")
        if br.r_pu == 0 and br.x_pu == 0:
            raise InputError(source, f"{where}.x_pu", br.x_pu, "zero impedance (r = x = 0)")
        if br.tap < 0:
            raise InputError(source, f"{where}.tap", br.tap, "negative tap ratio")
    for kind, items in (("shunt", net.shunts), ("gen", net.generators), ("load", net.loads)):
        for k, item in enumerate(items):
            if item.bus not in seen:
                raise InputError(source, f"{kind}[{k}].bus", item.bus, "unknown bus")
            for name, value in vars(item).items():
                if isinstance(value, float) and name not in ("qmin_mvar", "qmax_mvar"):
                    _finite(source, f"{kind}[{k}].{name}", value)
    refs = [b.id for b in net.buses if b.type == BusType.REF]
    if not refs:
        raise InputError(source, "bus.type", "no REF", "no reference bus (type 3)")
    if len(refs) > 1:
        raise InputError(source, "bus.type", refs, "more than one reference bus")
    islands = islands_without_reference(net)
    if islands:
        raise InputError(source, f"bus[{islands[0][0]}]", islands[0], "no path to the reference bus")
    return net
