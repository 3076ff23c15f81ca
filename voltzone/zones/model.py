"""Zone descriptions for the agents, their JSON form, and their validation."""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import networkx as nx
import numpy as np

from voltzone.control.devices import DeviceSet
from voltzone.control.plant import plant_flow
from voltzone.errors import InputError, PowerFlowError
from voltzone.grid.cases import Case
from voltzone.grid.network import Network
from voltzone.grid.powerflow import PowerFlowResult
from voltzone.grid.sensitivity import Coupling, sensitivity
from voltzone.outputs import atomic_file
from voltzone.zones.coupling import POOR_CUT, coupling_index, neighbour_control
from voltzone.zones.partition import default_method, partition


@dataclass(frozen=True)
class Zone:
    """One zone: owned buses, the neighbours' buses adjacent to them, tie lines and devices (bus ids)."""

    id: int
    buses: tuple[int, ...]
    boundary_buses: tuple[int, ...]
    tie_lines: tuple[int, ...]
    banks: tuple[int, ...]
    svcs: tuple[int, ...]
    neighbour_control: float | None = None
    """its neighbour-control ratio (:mod:`voltzone.zones.coupling`; None: no own device at a PQ bus)"""

    @property
    def poor_cut(self) -> bool:
        """Some bus of the zone answers a neighbour's device more than any of its own."""
        return self.neighbour_control is None or self.neighbour_control > POOR_CUT

    def to_json(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "buses": list(self.buses),
            "boundary_buses": list(self.boundary_buses),
            "tie_lines": list(self.tie_lines),
            "devices": {"banks": list(self.banks), "svcs": list(self.svcs)},
            "cut": {"neighbour_control": self.neighbour_control, "poor": self.poor_cut},
        }


@dataclass(frozen=True)
class Zoning:
    zones: tuple[Zone, ...]
    coupling_index: float
    method: str
    seed: int
    case: str | None = None
    """the case the zoning was made for (recorded in zones.json and checked on loading)"""
    operating_point: str | None = None
    """where the sensitivities were taken, e.g. "profile light, step 1", "base case" or "B''" """

    def poor_cuts(self) -> list[str]:
        """One line per zone that is a poor cut for ``exchange`` (empty: none)."""
        return [f"zone {z.id}: " + ("no own device moves its voltages" if z.neighbour_control is None else
                                    f"a neighbour's device moves a bus of it {z.neighbour_control:.2f} times as much "
                                    "as its own best") + ": a poor cut for exchange"
                for z in self.zones if z.poor_cut]

    def zone_of(self, bus: int) -> int:
        for z in self.zones:
            if bus in z.buses:
                return z.id
        raise KeyError(bus)

    def to_json(self) -> dict[str, Any]:
        return {
            "zones": [z.to_json() for z in self.zones],
            "coupling_index": self.coupling_index,
            "method": self.method,
            "seed": self.seed,
            "case": self.case,
            "operating_point": self.operating_point,
        }


def describe(net: Network, devices: DeviceSet, groups: Sequence[set[int] | Sequence[int]], coupling: Coupling,
             method: str, seed: int) -> Zoning:
    """Turn groups of bus *ids* into zone descriptions with boundary, ties, devices and the coupling index."""
    zone_of_id = {b: z for z, grp in enumerate(groups) for b in grp}
    zones = []
    for z, grp in enumerate(groups):
        owned = set(grp)
        boundary: set[int] = set()
        ties = []
        for br in net.in_service_branches:
            a, b = br.from_bus in owned, br.to_bus in owned
            if a != b:
                ties.append(br.id)
                boundary.add(br.to_bus if a else br.from_bus)
        zones.append(Zone(
            id=z,
            buses=tuple(sorted(owned)),
            boundary_buses=tuple(sorted(boundary)),
            tie_lines=tuple(sorted(ties)),
            banks=tuple(sorted(b.bus for b in devices.banks if b.bus in owned)),
            svcs=tuple(sorted(s.bus for s in devices.svcs if s.bus in owned)),
        ))
    positions = np.array([zone_of_id[int(b)] for b in net.bus_ids])
    idx = net.bus_index
    device = np.zeros(net.n_bus, dtype=bool)
    device[[idx[b] for b in (*devices.bank_buses, *devices.svc_buses)]] = True
    ratios = neighbour_control(coupling, positions, device)
    zones = [replace(z, neighbour_control=r) for z, r in zip(zones, ratios, strict=True)]
    return Zoning(tuple(zones), coupling_index(coupling, positions), method, seed)


def make_zones(
    net: Network,
    devices: DeviceSet,
    k: int | str,
    method: str | None = None,
    max_share: float = 0.6,
    seed: int = 0,
    pf: PowerFlowResult | None = None,
    coupling: Coupling | None = None,
) -> Zoning:
    """Partition ``net`` into zones (see :mod:`voltzone.zones.partition`); the coupling is ``coupling``,
    else the Jacobian's at ``pf`` (flat start where None)."""
    if k == "auto":
        method = "louvain"  # the number of zones is Louvain's choice
    method = method or default_method(net.n_bus)
    coupling = coupling or sensitivity(net, pf)
    device_buses = set(devices.bank_buses) | set(devices.svc_buses)
    w = coupling.similarity(net)
    groups = partition(net, w, device_buses, k, method=method, max_share=max_share, seed=seed)
    ids = net.bus_ids
    zoning = describe(net, devices, [{int(ids[i]) for i in g} for g in groups], coupling, method, seed)
    return replace(zoning, case=net.name)


def operating_point(case: Case, devices: DeviceSet, profile: str | None = None) -> tuple[Coupling, str]:
    """The coupling every process derives the same way, and where it was taken.

    The first converging plant flow, the devices in their initial state (banks at their initial steps,
    SVCs holding their initial set points), of: step 1 of ``profile`` (default: ``light`` where the
    case has it, else its first profile), the case's own base injections; where neither converges,
    the fast-decoupled B'' matrix, which needs no operating point.
    """
    if profile is None and case.profiles:
        profile = "light" if "light" in case.profiles else next(iter(case.profiles))
    case.check_profile(profile)
    tries = ([(f"profile {profile}, step 1", profile)] if profile else []) + [("base case", None)]
    idle = np.zeros(len(devices.svcs))
    for label, prof in tries:
        try:
            plant = plant_flow(case.network, *case.injections(prof, 0), devices, devices.initial_steps(), idle,
                               None, devices.initial_setpoints())
        except PowerFlowError:
            continue
        return sensitivity(case.network, plant.pf), label
    return sensitivity(case.network, None, "bpp"), "B'' (no power flow of the case converged)"


def zoning_for(case: Case, devices: DeviceSet, zones: str | int, max_share: float = 0.6,
               option: str = "--zones") -> Zoning:
    """The same zoning in every process of a decentralized run: a zone file, or the deterministic
    partition into ``zones`` zones (at least 2, none above ``max_share`` of the buses).  Errors name
    ``option``, the one the user typed."""
    coupling, point = operating_point(case, devices)
    text = str(zones)
    if not text.isdigit():
        return load_zones(text, case.network, devices, coupling, point)
    k = int(text)
    if k < 2:
        raise InputError(option, "zones", k, "decentralized control needs at least 2 zones")
    try:
        zoning = make_zones(case.network, devices, k, max_share=max_share, coupling=coupling)
    except InputError as exc:
        if exc.source not in ("--k", "--max-share"):
            raise
        raise InputError(option, "zones", k, exc.reason) from None
    return replace(zoning, operating_point=point)


def write_zones(zoning: Zoning, path: str | Path) -> None:
    with atomic_file(path) as fh:
        json.dump(zoning.to_json(), fh, indent=1)


def load_zones(path: str | Path, net: Network, devices: DeviceSet, coupling: Coupling | None = None,
               point: str | None = None) -> Zoning:
    """Read a zones.json; the bus assignment is validated and everything else recomputed from the network."""
    src = str(path)
    try:
        raw = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise InputError(src, "file", src, exc.strerror or "cannot be read") from None
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise InputError(src, "json", "…", "not valid JSON") from None
    if not isinstance(raw, dict) or not isinstance(raw.get("zones"), list) or not raw["zones"]:
        raise InputError(src, "zones", None, "expected a non-empty list of zones")
    known = set(net.bus_index)
    seen: dict[int, int] = {}
    groups = []
    for z, entry in enumerate(raw["zones"]):
        buses = entry.get("buses") if isinstance(entry, dict) else None
        if not isinstance(buses, list) or not buses:
            raise InputError(src, f"zones[{z}].buses", buses, "expected a non-empty list of bus ids")
        for b in buses:
            if isinstance(b, bool) or not isinstance(b, int) or b not in known:
                raise InputError(src, f"zones[{z}].buses", b, f"unknown bus of {net.name}")
            if b in seen:
                raise InputError(src, f"zones[{z}].buses", b, f"bus already in zone {seen[b]}")
            seen[b] = z
        groups.append(set(buses))
    missing = sorted(known - set(seen))
    if missing:
        raise InputError(src, "zones", missing[:5], f"{len(missing)} bus(es) assigned to no zone")
    if raw.get("case") not in (None, net.name):
        raise InputError(src, "case", raw.get("case"), f"a zoning of another case, not of {net.name}")
    graph = net.graph
    dev = set(devices.bank_buses) | set(devices.svc_buses)
    for z, grp in enumerate(groups):
        if not nx.is_connected(graph.subgraph(grp)):
            raise InputError(src, f"zones[{z}].buses", sorted(grp)[:5], "zone is not connected")
        if not grp & dev:
            raise InputError(src, f"zones[{z}].buses", sorted(grp)[:5], "zone holds no controllable device")
    method = str(raw.get("method", "file"))
    seed = int(raw.get("seed", 0)) if isinstance(raw.get("seed", 0), int) else 0
    zoning = describe(net, devices, groups, coupling or sensitivity(net, None, "bpp"), method, seed)
    return replace(zoning, case=net.name, operating_point=point)


def with_outages(zoning: Zoning, net: Network, devices: DeviceSet, branch_ids: tuple[int, ...],
                 rezone: bool) -> tuple[Network, Zoning]:
    """(grid, zoning) once ``branch_ids`` are out of ``net``: the zoning re-derived by
    :func:`after_outage` with ``rezone`` (the agents' ``rezone_after_outage``), else ``zoning`` as it
    is.  The orchestrator and every agent call this, so all hold the same zones."""
    for b in sorted(branch_ids):
        net = net.without_branch(b)
    return net, (after_outage(zoning, net, devices) if rezone else zoning)


def after_outage(zoning: Zoning, net: Network, devices: DeviceSet) -> Zoning:
    """The zoning on ``net``, a grid that has lost branches: where the outage leaves a zone in pieces
    joined only through other zones, the zone keeps the piece with the most devices (then buses,
    then the lowest bus id) and every other piece joins the neighbouring zone that holds most of its
    neighbour buses (then the lowest zone id).  ``zoning`` itself where no zone is split; every process
    derives the same result from the same outage."""
    graph = net.graph
    groups = [set(z.buses) for z in zoning.zones]
    dev = set(devices.bank_buses) | set(devices.svc_buses)
    moves: list[tuple[set[int], int]] = []
    for z, grp in enumerate(groups):
        pieces = sorted(nx.connected_components(graph.subgraph(grp)),
                        key=lambda c: (-len(c & dev), -len(c), min(c)))
        moves += [(piece, z) for piece in pieces[1:]]
    if not moves:
        return zoning
    for piece, z in moves:
        groups[z] -= piece
    pending = list(moves)
    while pending:  # a piece joins a zone as it now stands, so one that borders only moved pieces waits
        zone_of = {b: i for i, grp in enumerate(groups) for b in grp}
        left = []
        for piece, z in pending:
            links = Counter(zone_of[nb] for b in piece for nb in graph.neighbors(b) if nb in zone_of)
            if links:
                groups[min(links, key=lambda i: (-links[i], i))] |= piece
            else:
                left.append((piece, z))
        if len(left) == len(pending):  # an islanded piece (the grid split): it stays where it was
            for piece, z in left:
                groups[z] |= piece
            break
        pending = left
    out = describe(net, devices, groups, sensitivity(net, None, "bpp"), zoning.method, zoning.seed)
    return replace(out, case=zoning.case, operating_point=zoning.operating_point)
