"""Typed network model: buses, branches, shunts, generators and loads.

Branch impedances are stored in per unit on the network's MVA base and the
from-bus base voltage (as MATPOWER does); powers are stored in MW / MVAr.
Per-unit conversion of powers happens in exactly one place,
:meth:`Network.injections_pu`; conversion of physical line data happens in
:mod:`voltzone.grid.units`.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from enum import IntEnum
from functools import cached_property

import numpy as np

from voltzone.grid.ybus import Admittance, make_ybus


class BusType(IntEnum):
    """Bus type, with MATPOWER's numeric codes."""

    PQ = 1
    PV = 2
    REF = 3


@dataclass(frozen=True)
class Bus:
    """A bus.  ``vm_pu``/``va_deg`` are the set point (PV/REF) or the initial guess (PQ)."""

    id: int
    name: str
    base_kv: float
    type: BusType = BusType.PQ
    vm_pu: float = 1.0
    va_deg: float = 0.0
    vmin_pu: float = 0.95
    vmax_pu: float = 1.05
    free_p: bool = False
    """Real power is not scheduled here: the bus shares the real-power balance."""
    free_p_min_mw: float = 0.0
    """Lower bound of a free-P bus's real injection (MW), used by the optimiser."""
    participation: float = 0.0
    """Share of the balance this bus takes in a distributed-slack power flow."""


@dataclass(frozen=True)
class Branch:
    """A line or transformer (pi model).  ``tap`` is the off-nominal ratio at the from end."""

    id: int
    from_bus: int
    to_bus: int
    r_pu: float
    x_pu: float
    b_pu: float = 0.0
    tap: float = 1.0
    shift_deg: float = 0.0
    in_service: bool = True
    length_km: float | None = None
    name: str = ""


@dataclass(frozen=True)
class Shunt:
    """A fixed shunt; ``g_mw``/``b_mvar`` are drawn/injected at 1 pu voltage (MATPOWER GS/BS)."""

    bus: int
    g_mw: float
    b_mvar: float


@dataclass(frozen=True)
class Generator:
    """A generator injecting ``p_mw``; on PV/REF buses its Q is whatever the flow needs."""

    bus: int
    p_mw: float
    q_mvar: float = 0.0
    vm_pu: float = 1.0
    qmin_mvar: float = -np.inf
    qmax_mvar: float = np.inf
    in_service: bool = True


@dataclass(frozen=True)
class Load:
    """A constant-power load drawing ``p_mw`` and ``q_mvar``."""

    bus: int
    p_mw: float
    q_mvar: float = 0.0



def band_excess(v: np.ndarray, vmin: np.ndarray, vmax: np.ndarray) -> np.ndarray:
    """How far each voltage is outside [vmin, vmax] (the same unit, 0 inside): the one definition of a
    band violation (the objective's eps, the plant's KPIs, the fail-safe's check)."""
    return np.maximum(0.0, np.maximum(vmin - v, v - vmax))

@dataclass(frozen=True)
class Network:
    """A whole grid.  Bus ids are external (any integers); arrays are in bus order."""

    name: str
    base_mva: float
    buses: tuple[Bus, ...]
    branches: tuple[Branch, ...]
    shunts: tuple[Shunt, ...] = ()
    generators: tuple[Generator, ...] = ()
    loads: tuple[Load, ...] = ()
    frequency_hz: float = 50.0
    source: str = field(default="", compare=False)

    @property
    def n_bus(self) -> int:
        return len(self.buses)

    @cached_property
    def bus_index(self) -> dict[int, int]:
        """External bus id -> position in bus arrays."""
        return {b.id: i for i, b in enumerate(self.buses)}

    @cached_property
    def bus_ids(self) -> np.ndarray:
        return np.array([b.id for b in self.buses], dtype=int)

    @cached_property
    def bus_types(self) -> np.ndarray:
        return np.array([int(b.type) for b in self.buses], dtype=int)

    @cached_property
    def ref_index(self) -> int:
        """Position of the (single) reference bus."""
        refs = np.flatnonzero(self.bus_types == BusType.REF)
        return int(refs[0])

    @cached_property
    def graph(self):  # -> networkx.Graph
        """The buses (ids) joined by the in-service branches: the one adjacency every layer uses."""
        import networkx as nx

        g = nx.Graph()
        g.add_nodes_from(b.id for b in self.buses)
        g.add_edges_from((br.from_bus, br.to_bus) for br in self.in_service_branches)
        return g

    def band_excess_kv(self, v_kv: np.ndarray) -> np.ndarray:
        """How far each bus voltage (kV, network bus order) is outside its band (kV, 0 inside)."""
        return band_excess(v_kv, self.vmin_pu * self.base_kv, self.vmax_pu * self.base_kv)

    @cached_property
    def vmin_pu(self) -> np.ndarray:
        return np.array([b.vmin_pu for b in self.buses])

    @cached_property
    def vmax_pu(self) -> np.ndarray:
        return np.array([b.vmax_pu for b in self.buses])

    @cached_property
    def base_kv(self) -> np.ndarray:
        return np.array([b.base_kv for b in self.buses])

    @cached_property
    def free_p_mask(self) -> np.ndarray:
        return np.array([b.free_p for b in self.buses], dtype=bool)

    @cached_property
    def in_service_branches(self) -> tuple[Branch, ...]:
        return tuple(br for br in self.branches if br.in_service)

    @cached_property
    def branch_ends(self) -> tuple[np.ndarray, np.ndarray]:
        """Positions (from, to) of the in-service branches' end buses."""
        idx = self.bus_index
        f = np.array([idx[br.from_bus] for br in self.in_service_branches], dtype=int)
        t = np.array([idx[br.to_bus] for br in self.in_service_branches], dtype=int)
        return f, t

    @cached_property
    def admittance(self) -> Admittance:
        """Ybus, Yf, Yt of this network, built once."""
        return make_ybus(self)

    def scheduled_mw_mvar(self) -> tuple[np.ndarray, np.ndarray]:
        """Net scheduled injection per bus (generation minus load), MW and MVAr."""
        p = np.zeros(self.n_bus)
        q = np.zeros(self.n_bus)
        idx = self.bus_index
        for g in self.generators:
            if g.in_service:
                p[idx[g.bus]] += g.p_mw
                q[idx[g.bus]] += g.q_mvar
        for ld in self.loads:
            p[idx[ld.bus]] -= ld.p_mw
            q[idx[ld.bus]] -= ld.q_mvar
        return p, q

    def injections_pu(self, p_mw: np.ndarray, q_mvar: np.ndarray) -> np.ndarray:
        """The one per-unit conversion point for powers: complex injection S (pu)."""
        return (np.asarray(p_mw, dtype=float) + 1j * np.asarray(q_mvar, dtype=float)) / self.base_mva

    def initial_voltage(self) -> np.ndarray:
        """Complex start voltage (pu): the buses' stored magnitude and angle."""
        vm = np.array([b.vm_pu for b in self.buses])
        va = np.deg2rad([b.va_deg for b in self.buses])
        return vm * np.exp(1j * va)

    def without_branch(self, branch_id: int) -> Network:
        """A copy with one branch out of service (a line trip)."""
        ids = [br.id for br in self.branches]
        if branch_id not in ids:
            raise KeyError(branch_id)
        branches = tuple(replace(br, in_service=False) if br.id == branch_id else br for br in self.branches)
        return replace(self, branches=branches)
