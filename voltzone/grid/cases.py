"""Cases: a network plus what a study needs around it (profiles, device sets, weights).

Built in: ``south_norway16`` (package data, the study's network).  Bundled: the
IEEE cases that ship with PYPOWER.  Files: MATPOWER ``.m`` and voltzone's own
JSON case format (the layout of ``south_norway16.json``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from voltzone.errors import InputError
from voltzone.grid import pegase
from voltzone.grid.matpower import load_matpower, network_from_ppc, pypower_case
from voltzone.grid.network import Branch, Bus, BusType, Network
from voltzone.grid.units import line_pu_from_km
from voltzone.grid.validate import validate_network

BUILTIN = ("south_norway16",)
BUNDLED_PYPOWER = ("case9", "case14", "case30", "case39", "case57", "case118", "case300")


@dataclass(frozen=True)
class Case:
    """A network with its load profiles (MW net injection per step and bus) and study data."""

    name: str
    network: Network
    description: str = ""
    provenance: Mapping[str, str] = field(default_factory=dict)
    profiles: Mapping[str, np.ndarray] = field(default_factory=dict)
    """profile name -> array (steps x buses) of net real injection, MW; NaN on free-P buses."""
    data: Mapping[str, Any] = field(default_factory=dict)
    """Raw study sections read by the control layer: devices, objective_weights, termination, monte_carlo."""
    q_profiles: Mapping[str, np.ndarray] = field(default_factory=dict)
    """profile name -> reactive net injection (steps x buses, MVAr); without one, the network's own"""
    study_model: bool = False
    """the study's device model (a voltzone JSON case): generators hold fixed voltage set points and
    the first step settles the banks freely.  Other cases (IEEE, PEGASE, RTE) get the reactive-
    dispatch model: generator set points are decisions, and every step pays for switching."""

    @property
    def default_profile(self) -> str | None:
        """``heavy`` where the case has it (the study's stress day), else its first profile."""
        if "heavy" in self.profiles:
            return "heavy"
        return next(iter(self.profiles), None)

    def n_steps(self, profile: str | None) -> int:
        return 1 if profile is None else int(self.profiles[profile].shape[0])

    def check_profile(self, profile: str | None, step: int | None = None, source: str = "--profile") -> None:
        if profile is not None and profile not in self.profiles:
            known = ", ".join(self.profiles) or "none"
            raise InputError(source, "profile", profile, f"unknown profile of {self.name} (known: {known})")
        if step is not None and not 0 <= step < self.n_steps(profile):
            raise InputError("--step", "step", step + 1, f"must be between 1 and {self.n_steps(profile)}")

    def injections(self, profile: str | None = None, step: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Scheduled net injection (MW, MVAr) per bus at ``step`` (0-based) of ``profile``.

        Without a profile: the network's own generators minus loads.  Free-P
        buses are scheduled at 0 MW; the power flow or the optimiser sets them.
        """
        if profile is None:
            return self.network.scheduled_mw_mvar()
        self.check_profile(profile, step)
        p, q = self.injections_of(self.profiles[profile][step])
        if profile in self.q_profiles:
            q = np.asarray(self.q_profiles[profile][step], dtype=float).copy()
        return p, q

    def injections_of(self, p_mw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Injections (MW, MVAr) for a profile-like row of real power (NaN at free-P buses: 0 MW
        scheduled); reactive injections are the network's own."""
        p = np.nan_to_num(np.asarray(p_mw, dtype=float), nan=0.0)
        _, q = self.network.scheduled_mw_mvar()
        return p, q


def _get(d: Mapping[str, Any], key: str, source: str, where: str, kind: type | tuple[type, ...]) -> Any:
    if not isinstance(d, Mapping) or key not in d:
        raise InputError(source, f"{where}{key}", None, "missing field")
    value = d[key]
    if isinstance(value, bool) and kind is not bool:
        raise InputError(source, f"{where}{key}", value, "wrong type")
    if not isinstance(value, kind):
        raise InputError(source, f"{where}{key}", value, "wrong type")
    if isinstance(value, float) and not math.isfinite(value):
        raise InputError(source, f"{where}{key}", value, "must be a finite number")
    return value


_NUM = (int, float)


@dataclass(frozen=True)
class _Header:
    """The scalar fields of a JSON case: bases, band, line type and slack."""

    name: str
    base_kv: float
    base_mva: float
    freq: float
    vmin_kv: float
    vmax_kv: float
    line_km: tuple[float, float, float]
    """r (ohm/km), x (ohm/km), c (nF/km)"""
    ref_id: int
    ref_v: float
    ref_a: float
    free: frozenset[int]
    free_min: float


def _header(raw: Mapping[str, Any], source: str) -> _Header:
    name = _get(raw, "name", source, "", str)
    base = _get(raw, "base", source, "", Mapping)
    base_kv = float(_get(base, "v_kv", source, "base.", _NUM))
    base_mva = float(_get(base, "s_mva", source, "base.", _NUM))
    if not 0.1 <= base_kv <= 2000:
        raise InputError(source, "base.v_kv", base_kv, "must be between 0.1 and 2000 kV (is it in V?)")
    if not 0.1 <= base_mva <= 1e6:
        raise InputError(source, "base.s_mva", base_mva, "must be between 0.1 and 1e6 MVA")
    freq = float(_get(raw, "frequency_hz", source, "", _NUM))
    limits = _get(raw, "voltage_limits_kv", source, "", Mapping)
    vmin_kv = float(_get(limits, "min", source, "voltage_limits_kv.", _NUM))
    vmax_kv = float(_get(limits, "max", source, "voltage_limits_kv.", _NUM))
    if vmin_kv >= vmax_kv:
        raise InputError(source, "voltage_limits_kv.min", vmin_kv, f"not below max={vmax_kv}")
    lt = _get(raw, "line_type", source, "", Mapping)
    names = ("r_ohm_per_km", "x_ohm_per_km", "c_nf_per_km")
    line = tuple(float(_get(lt, f, source, "line_type.", _NUM)) for f in names)
    for fld, v, hi in zip(names, line, (10.0, 10.0, 1000.0), strict=True):
        if not 0 <= v <= hi:
            raise InputError(source, f"line_type.{fld}", v, f"must be between 0 and {hi:g} (check the units)")
    slack = _get(raw, "slack", source, "", Mapping)
    ref_id = _get(slack, "reference_bus", source, "slack.", int)
    ref_v = float(_get(slack, "reference_v_pu", source, "slack.", _NUM))
    ref_a = float(_get(slack, "reference_angle_rad", source, "slack.", _NUM))
    free_list = _get(slack, "free_p_buses", source, "slack.", list)
    for k, f in enumerate(free_list):
        if isinstance(f, bool) or not isinstance(f, int):
            raise InputError(source, f"slack.free_p_buses[{k}]", f, "must be a bus id (integer)")
    free_min = float(_get(slack, "free_p_min_mw", source, "slack.", _NUM)) if "free_p_min_mw" in slack else 0.0
    if freq <= 0:
        raise InputError(source, "frequency_hz", freq, "must be positive")
    return _Header(name, base_kv, base_mva, freq, vmin_kv, vmax_kv, line, ref_id, ref_v, ref_a,
                   frozenset(free_list), free_min)


def _buses(raw: Mapping[str, Any], source: str, h: _Header) -> list[Bus]:
    buses = []
    for i, b in enumerate(_get(raw, "buses", source, "", list)):
        if not isinstance(b, Mapping):
            raise InputError(source, f"buses[{i}]", type(b).__name__, "expected an object")
        bid = _get(b, "id", source, f"buses[{i}].", int)
        is_ref = bid == h.ref_id
        free = bid in h.free or is_ref
        buses.append(Bus(
            id=bid, name=str(b.get("name", bid)), base_kv=h.base_kv, type=BusType.REF if is_ref else BusType.PQ,
            vm_pu=h.ref_v if is_ref else 1.0, va_deg=math.degrees(h.ref_a) if is_ref else 0.0,
            vmin_pu=h.vmin_kv / h.base_kv, vmax_pu=h.vmax_kv / h.base_kv, free_p=free, free_p_min_mw=h.free_min,
            participation=1.0 if free else 0.0))
    ids = [b.id for b in buses]
    for f in h.free:
        if f not in ids:
            raise InputError(source, "slack.free_p_buses", f, "unknown bus")
    if h.ref_id not in ids:
        raise InputError(source, "slack.reference_bus", h.ref_id, "unknown bus")
    return buses


def _lines(raw: Mapping[str, Any], source: str, h: _Header) -> list[Branch]:
    branches = []
    for i, ln in enumerate(_get(raw, "lines", source, "", list)):
        where = f"lines[{i}]."
        length = float(_get(ln, "length_km", source, where, _NUM))
        if not 0 < length <= 5000:
            raise InputError(source, f"{where}length_km", length, "must be between 0 and 5000 km (is it in m?)")
        r, x, bc = line_pu_from_km(length, *h.line_km, base_kv=h.base_kv, base_mva=h.base_mva, frequency_hz=h.freq)
        branches.append(Branch(
            id=_get(ln, "id", source, where, int), from_bus=_get(ln, "from", source, where, int),
            to_bus=_get(ln, "to", source, where, int), r_pu=r, x_pu=x, b_pu=bc, length_km=length,
            name=f"l{ln['id']}"))
    return branches


def _profiles(raw: Mapping[str, Any], source: str, buses: list[Bus]) -> dict[str, np.ndarray]:
    """MW per bus and step (NaN where a free-P bus is left to the flow)."""
    profiles: dict[str, np.ndarray] = {}
    tables = raw.get("profiles_mw", {})
    if not isinstance(tables, Mapping):
        raise InputError(source, "profiles_mw", type(tables).__name__, "expected an object of profiles")
    for pname, table in tables.items():
        if pname == "note":
            continue
        if not isinstance(table, list) or not table:
            raise InputError(source, f"profiles_mw.{pname}", type(table).__name__, "expected a list of steps")
        arr = np.full((len(table), len(buses)), np.nan)
        for k, row in enumerate(table):
            if not isinstance(row, list) or len(row) != len(buses):
                got = len(row) if isinstance(row, list) else type(row).__name__
                raise InputError(source, f"profiles_mw.{pname}[{k}]", got, f"expected {len(buses)} values, one per bus")
            for j, val in enumerate(row):
                fld = f"profiles_mw.{pname}[{k}][{j}]"
                if val is None:
                    if not buses[j].free_p:
                        raise InputError(source, fld, None, f"null only allowed on free-P buses (bus {buses[j].id})")
                    continue
                if isinstance(val, bool) or not isinstance(val, _NUM) or not math.isfinite(val):
                    raise InputError(source, fld, val, "must be a finite number in MW")
                arr[k, j] = float(val)
        profiles[pname] = arr
    return profiles


def _case_data(raw: Mapping[str, Any], source: str) -> dict:
    """The sections other modules read: devices, objective weights, termination, Monte Carlo, and the
    buses' ``geo`` (latitude, longitude: the console's one-line diagram)."""
    data = {k: raw[k] for k in ("devices", "objective_weights", "termination", "monte_carlo") if k in raw}
    for k, v in data.items():
        if not isinstance(v, Mapping):
            raise InputError(source, k, type(v).__name__, "expected an object")
    for k, v in data.get("devices", {}).items():
        if not isinstance(v, Mapping):
            raise InputError(source, f"devices.{k}", type(v).__name__, "expected an object (a device set)")
    geo = {b["id"]: b["geo"] for b in raw.get("buses", []) if isinstance(b, Mapping) and "geo" in b}
    for bus, ll in geo.items():
        if not (isinstance(ll, list) and len(ll) == 2 and all(isinstance(x, int | float) for x in ll)
                and -90 <= ll[0] <= 90 and -180 <= ll[1] <= 180):
            raise InputError(source, f"buses[{bus}].geo", ll, "expected [latitude, longitude] in degrees")
    if geo:
        data["geo"] = geo
    return data


def case_from_study_json(raw: Any, source: str) -> Case:
    """Build a case from voltzone's JSON case format (buses, lines with lengths, one line type)."""
    if not isinstance(raw, Mapping):
        raise InputError(source, "<root>", type(raw).__name__, "expected a JSON object")
    h = _header(raw, source)
    provenance = raw.get("provenance", {})
    if not isinstance(provenance, Mapping):
        raise InputError(source, "provenance", type(provenance).__name__, "expected an object")
    buses = _buses(raw, source, h)
    net = Network(name=h.name, base_mva=h.base_mva, buses=tuple(buses), branches=tuple(_lines(raw, source, h)),
                  frequency_hz=h.freq, source=source)
    validate_network(net, source)
    return Case(name=h.name, network=net, description=str(raw.get("description", "")),
                provenance=dict(provenance), profiles=_profiles(raw, source, buses), data=_case_data(raw, source),
                study_model=True)


def load_study_json(path: str | Path) -> Case:
    p = Path(path)
    try:
        raw = json.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise InputError(str(p), "file", str(p), exc.strerror or "cannot be read") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        pos = getattr(exc, "pos", "?")
        raise InputError(str(p), "json", pos, f"not valid JSON ({exc.__class__.__name__})") from None
    return case_from_study_json(raw, str(p))


def builtin_path(name: str) -> Path:
    return Path(str(resources.files("voltzone") / "data" / "cases" / f"{name}.json"))


def load_case(name: str) -> Case:
    """A built-in or bundled case by name, or a case file by path (``.m`` or ``.json``)."""
    if name in BUILTIN:
        return load_study_json(builtin_path(name))
    if name in BUNDLED_PYPOWER:
        net = network_from_ppc(pypower_case(name), name=name, source=f"pypower:{name}")
        return with_day(Case(name=name, network=net, description=f"IEEE {name} from the PYPOWER package"))
    if name in pegase.PANDAPOWER_CASES:
        net = pegase.load_pandapower_network(name)
        return with_day(Case(name=name, network=net, description=f"{name} from the pandapower package"))
    path = Path(name)
    if path.suffix == ".m":
        net = load_matpower(path)
        return with_day(Case(name=net.name, network=net, description=f"MATPOWER case file {path}"))
    if path.suffix == ".json":
        return load_study_json(path)
    known = ", ".join(BUILTIN + BUNDLED_PYPOWER + pegase.PANDAPOWER_CASES)
    raise InputError("--case", "case", name, f"unknown case (known: {known}; or a path to a .m or .json file)")


def with_day(case: Case, seed: int = 0) -> Case:
    """``case`` with a generated 24-hour profile ``day`` (see :mod:`voltzone.grid.profiles`)."""
    from dataclasses import replace

    from voltzone.grid.profiles import daily_profile

    p, q = daily_profile(case.network, seed=seed)
    return replace(case, profiles={**case.profiles, "day": p}, q_profiles={**case.q_profiles, "day": q})


def case_listing() -> list[tuple[str, str, int, int, str]]:
    """(name, kind, buses, branches, description) for every built-in, bundled and optional case."""
    rows = []
    for name in BUILTIN + BUNDLED_PYPOWER:
        c = load_case(name)
        kind = "built-in" if name in BUILTIN else "bundled (pypower)"
        rows.append((name, kind, c.network.n_bus, len(c.network.branches), c.description))
    there = pegase.available()
    for name in pegase.PANDAPOWER_CASES:
        buses, branches = pegase.SIZES[name]
        kind = "pandapower" if there else "pandapower, not installed"
        note = "" if there else f" (needs the pegase extra: {pegase.EXTRA_HINT})"
        rows.append((name, kind, buses, branches, f"PEGASE European grid from the pandapower package{note}"))
    return rows


__all__ = ["Case", "load_case", "case_listing", "case_from_study_json", "validate_network"]
