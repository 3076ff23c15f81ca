"""Checks a network before use; each failure is an :class:`InputError` naming source, field and value.

Where a value sits is told by a *locator*, ``(kind, position, attribute) -> (source, field)``: a
MATPOWER file's gives its line and ``mpc.bus(ROW,COL)`` (:class:`voltzone.grid.matpower.RowLocator`);
the default names buses and branches by id and other items by 1-based position.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from voltzone.errors import InputError
from voltzone.grid.network import BusType, Network
from voltzone.grid.powerflow import islands_without_reference

Locator = Callable[[str, int, str], tuple[str, str]]


def default_locator(net: Network, source: str) -> Locator:
    def locate(kind: str, pos: int, attr: str) -> tuple[str, str]:
        if kind == "bus":
            return source, f"bus[{net.buses[pos].id}].{attr}"
        if kind == "branch":
            return source, f"branch[{net.branches[pos].id}].{attr}"
        return source, f"{kind}[{pos + 1}].{attr}"

    return locate


def validate_network(net: Network, source: str, locate: Locator | None = None) -> Network:
    """Raise on the first problem found; return the network unchanged when it is sound."""
    where = locate or default_locator(net, source)

    def bad(kind: str, pos: int, attr: str, value: object, reason: str) -> InputError:
        src, field = where(kind, pos, attr)
        return InputError(src, field, value, reason)

    if net.base_mva <= 0 or not math.isfinite(net.base_mva):
        raise InputError(source, "baseMVA", net.base_mva, "must be a positive number")
    if not net.buses:
        raise InputError(source, "bus", 0, "the network has no buses")
    seen = _check_buses(net, bad)
    for k, br in enumerate(net.branches):
        _check_branch(br, k, seen, bad)
    for kind, items in (("shunt", net.shunts), ("gen", net.generators), ("load", net.loads)):
        for k, item in enumerate(items):
            _check_attached(kind, k, item, seen, bad)
    refs = [i for i, b in enumerate(net.buses) if b.type == BusType.REF]
    if not refs:
        raise InputError(source, "bus.type", "no REF", "no reference bus (type 3)")
    if len(refs) > 1:
        raise bad("bus", refs[1], "type", 3, f"more than one reference bus (buses {[net.buses[i].id for i in refs]})")
    islands = islands_without_reference(net)
    if islands:
        raise bad("bus", seen[islands[0][0]], "id", islands[0], "no path to the reference bus")
    return net


def _check_buses(net: Network, bad) -> dict[int, int]:
    """Unique ids, finite values, positive base voltages, vmin <= vmax; returns id -> row."""
    seen: dict[int, int] = {}
    for i, b in enumerate(net.buses):
        if b.id in seen:
            raise bad("bus", i, "id", b.id, f"duplicate bus id (also in row {seen[b.id] + 1})")
        seen[b.id] = i
        for name in ("base_kv", "vm_pu", "va_deg", "vmin_pu", "vmax_pu", "free_p_min_mw", "participation"):
            if not math.isfinite(getattr(b, name)):
                raise bad("bus", i, name, getattr(b, name), "must be a finite number")
        if b.base_kv <= 0:
            raise bad("bus", i, "base_kv", b.base_kv, "must be positive")
        if b.vmin_pu > b.vmax_pu:
            raise bad("bus", i, "vmin_pu", b.vmin_pu, f"larger than vmax_pu={b.vmax_pu}")
    return seen


def _check_attached(kind: str, k: int, item, buses: dict[int, int], bad) -> None:
    """A shunt, generator or load: at a known bus, with finite values (Q limits may be infinite)."""
    if item.bus not in buses:
        raise bad(kind, k, "bus", item.bus, "unknown bus")
    for name, value in vars(item).items():
        if isinstance(value, float) and name not in ("qmin_mvar", "qmax_mvar") and not math.isfinite(value):
            raise bad(kind, k, name, value, "must be a finite number")


def _check_branch(br, k: int, buses: dict[int, int], bad) -> None:
    for end in ("from_bus", "to_bus"):
        if getattr(br, end) not in buses:
            raise bad("branch", k, end, getattr(br, end), "unknown bus")
    if br.from_bus == br.to_bus:
        raise bad("branch", k, "to_bus", br.to_bus, "branch connects a bus to itself")
    for name in ("r_pu", "x_pu", "b_pu", "tap", "shift_deg"):
        if not math.isfinite(getattr(br, name)):
            raise bad("branch", k, name, getattr(br, name), "must be a finite number")
    # negative r (and x) are accepted: network-equivalent branches of reduced grids carry them
    # (case9241pegase has 8), and the power flow and the formulation use Ybus as it is
    if br.r_pu == 0 and br.x_pu == 0:
        raise bad("branch", k, "x_pu", br.x_pu, "zero impedance (r = x = 0)")
    if br.tap < 0:
        raise bad("branch", k, "tap", br.tap, "negative tap ratio")
