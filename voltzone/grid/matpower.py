"""MATPOWER ``.m`` case files and PYPOWER case dicts -> :class:`Network`.

There is no maintained PyPI reader for MATPOWER's ``.m`` text that does not pull
in pandas, so the small parser below reads the numeric matrices of a case
function (``mpc.baseMVA``, ``mpc.bus``, ``mpc.gen``, ``mpc.branch``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from voltzone.errors import InputError
from voltzone.grid.network import Branch, Bus, BusType, Generator, Load, Network, Shunt
from voltzone.grid.validate import validate_network

# MATPOWER column indices (0-based)
BUS_I, BUS_TYPE, PD, QD, GS, BS, VM, VA, BASE_KV, VMAX, VMIN = 0, 1, 2, 3, 4, 5, 7, 8, 9, 11, 12
GEN_BUS, PG, QG, QMAX, QMIN, VG, GEN_STATUS = 0, 1, 2, 3, 4, 5, 7
F_BUS, T_BUS, BR_R, BR_X, BR_B, TAP, SHIFT, BR_STATUS = 0, 1, 2, 3, 4, 8, 9, 10

UNKNOWN_BASE_KV = 400.0
"""base voltage taken for buses with baseKV = 0 (unknown; case14, case57): the transmission level voltzone's
kV thresholds (0.1/0.05/0.01 kV) and the rule controller's 5 kV dead band are made for.  kV figures of such
buses are pu x 400; the physics (all in pu) does not depend on it."""

_MIN_COLS = {"bus": 13, "gen": 8, "branch": 11}
_USED = {  # columns voltzone reads; the others (ratings, costs, areas) may hold anything
    "bus": [BUS_I, BUS_TYPE, PD, QD, GS, BS, VM, VA, BASE_KV, VMAX, VMIN],
    "gen": [GEN_BUS, PG, QG, QMAX, QMIN, VG, GEN_STATUS],
    "branch": [F_BUS, T_BUS, BR_R, BR_X, BR_B, TAP, SHIFT, BR_STATUS],
}


@dataclass(frozen=True)
class RowLocator:
    """Where a value of a MATPOWER case sits, as a MATPOWER user counts it: the file's line and
    ``mpc.bus(ROW,COL)`` with 1-based rows of the matrix and 1-based columns (``:`` for a whole row)."""

    source: str
    lines: dict[str, list[int]] = field(default_factory=dict)
    """per matrix, the file line of each row (empty for a PYPOWER dict)"""

    def at(self, matrix: str, row: int | None = None, col: int | None = None) -> tuple[str, str]:
        """(source, field) of 0-based ``row`` and 0-based column ``col`` of ``matrix``."""
        lines = self.lines.get(matrix, [])
        src = f"{self.source}:{lines[row]}" if row is not None and row < len(lines) else self.source
        if row is None:
            return src, f"mpc.{matrix}"
        return src, f"mpc.{matrix}({row + 1},{':' if col is None else col + 1})"

    def error(self, matrix: str, row: int | None, col: int | None, value: Any, reason: str) -> InputError:
        src, where = self.at(matrix, row, col)
        return InputError(src, where, value, reason)

    def for_network(self, net: Network):
        """A locator for :func:`validate_network`: (kind, position, attribute) -> (source, field)."""
        bus_row = {b.id: i for i, b in enumerate(net.buses)}
        derived = {"load": net.loads, "shunt": net.shunts}

        def locate(kind: str, pos: int, attr: str) -> tuple[str, str]:
            if kind in derived:  # loads and shunts are columns of their bus's row
                return self.at("bus", bus_row.get(derived[kind][pos].bus), _COLUMN[kind].get(attr))
            return self.at(kind, pos, _COLUMN[kind].get(attr))

        return locate


_COLUMN = {  # voltzone attribute -> MATPOWER column (0-based)
    "bus": {"id": BUS_I, "type": BUS_TYPE, "vm_pu": VM, "va_deg": VA, "base_kv": BASE_KV, "vmax_pu": VMAX,
            "vmin_pu": VMIN},
    "branch": {"from_bus": F_BUS, "to_bus": T_BUS, "r_pu": BR_R, "x_pu": BR_X, "b_pu": BR_B, "tap": TAP,
               "shift_deg": SHIFT},
    "gen": {"bus": GEN_BUS, "p_mw": PG, "q_mvar": QG, "qmax_mvar": QMAX, "qmin_mvar": QMIN, "vm_pu": VG},
    "load": {"bus": BUS_I, "p_mw": PD, "q_mvar": QD},
    "shunt": {"bus": BUS_I, "g_mw": GS, "b_mvar": BS},
}


def _matrix(ppc: dict[str, Any], key: str, loc: RowLocator) -> np.ndarray:
    if key not in ppc:
        raise loc.error(key, None, None, None, "missing matrix")
    try:
        arr = np.atleast_2d(np.asarray(ppc[key], dtype=float))
    except (TypeError, ValueError):
        raise loc.error(key, None, None, str(ppc[key])[:40], "not a numeric matrix") from None
    if arr.size == 0:
        if key == "gen":
            return np.zeros((0, _MIN_COLS[key]))
        raise loc.error(key, None, None, "[]", "empty matrix")
    if arr.shape[1] < _MIN_COLS[key]:
        raise loc.error(key, 0, None, arr.shape[1], f"{arr.shape[1]} columns, need at least {_MIN_COLS[key]}")
    used = arr[:, _USED[key]]
    limits = [k for k, col in enumerate(_USED[key]) if key == "gen" and col in (QMAX, QMIN)]
    finite = np.isfinite(used)
    finite[:, limits] = ~np.isnan(used[:, limits])  # reactive limits may be +-Inf (unlimited)
    bad = np.argwhere(~finite)
    if bad.size:
        r, c = bad[0]
        col = _USED[key][c]
        raise loc.error(key, int(r), col, float(arr[r, col]), "must be a finite number")
    return arr


def network_from_ppc(ppc: dict[str, Any], name: str, source: str,
                     lines: dict[str, list[int]] | None = None) -> Network:
    """Build and validate a network from a PYPOWER/MATPOWER case dict (version 2); ``lines`` (from
    :func:`parse_matpower`) give each matrix row's line in the file, for the error messages."""
    loc = RowLocator(source, lines or {})
    try:
        base_mva = float(ppc["baseMVA"])
    except (KeyError, TypeError, ValueError):
        raise InputError(source, "mpc.baseMVA", ppc.get("baseMVA"), "missing or not a number") from None
    bus = _matrix(ppc, "bus", loc)
    gen = _matrix(ppc, "gen", loc) if len(ppc.get("gen", [])) else np.zeros((0, 21))
    branch = _matrix(ppc, "branch", loc)

    gens = tuple(
        Generator(
            bus=int(g[GEN_BUS]),
            p_mw=float(g[PG]),
            q_mvar=float(g[QG]),
            vm_pu=float(g[VG]),
            qmin_mvar=float(g[QMIN]),
            qmax_mvar=float(g[QMAX]),
            in_service=g[GEN_STATUS] > 0,
        )
        for g in gen
    )
    gen_v: dict[int, float] = {}
    for g in gens:
        if g.in_service:
            gen_v.setdefault(g.bus, g.vm_pu)
    buses = []
    for r, row in enumerate(bus):
        bid = int(row[BUS_I])
        code = int(row[BUS_TYPE])
        if code not in (1, 2, 3):
            raise loc.error("bus", r, BUS_TYPE, code, "supported bus types are 1 (PQ), 2 (PV), 3 (REF)")
        btype = BusType(code)
        if btype == BusType.PV and bid not in gen_v:
            btype = BusType.PQ  # as MATPOWER: a PV bus without an in-service generator is PQ
        vm = gen_v.get(bid, float(row[VM])) if btype != BusType.PQ else float(row[VM])
        buses.append(
            Bus(
                id=bid,
                name=str(bid),
                base_kv=float(row[BASE_KV]) if row[BASE_KV] > 0 else UNKNOWN_BASE_KV,
                type=btype,
                vm_pu=vm if vm > 0 else 1.0,
                va_deg=float(row[VA]),
                vmin_pu=float(row[VMIN]),
                vmax_pu=float(row[VMAX]),
                participation=1.0 if btype == BusType.REF else 0.0,
            )
        )
    loads = tuple(
        Load(bus=int(r[BUS_I]), p_mw=float(r[PD]), q_mvar=float(r[QD])) for r in bus if r[PD] != 0 or r[QD] != 0
    )
    shunts = tuple(
        Shunt(bus=int(r[BUS_I]), g_mw=float(r[GS]), b_mvar=float(r[BS])) for r in bus if r[GS] != 0 or r[BS] != 0
    )
    branches = tuple(
        Branch(
            id=k + 1,
            from_bus=int(r[F_BUS]),
            to_bus=int(r[T_BUS]),
            r_pu=float(r[BR_R]),
            x_pu=float(r[BR_X]),
            b_pu=float(r[BR_B]),
            tap=float(r[TAP]) if r[TAP] != 0 else 1.0,
            shift_deg=float(r[SHIFT]),
            in_service=r[BR_STATUS] > 0,
        )
        for k, r in enumerate(branch)
    )
    net = Network(
        name=name,
        base_mva=base_mva,
        buses=tuple(buses),
        branches=branches,
        shunts=shunts,
        generators=gens,
        loads=loads,
        frequency_hz=float(ppc.get("frequency_hz", 50.0) or 50.0),
        source=source,
    )
    return validate_network(net, source, loc.for_network(net))


_ASSIGN = re.compile(r"mpc\.(\w+)\s*=\s*", re.MULTILINE)


def _strip_comments(text: str) -> str:
    return "\n".join(line.split("%", 1)[0] for line in text.splitlines())


def _rows(body: str, start: int, key: str, loc: RowLocator) -> tuple[list[list[float]], list[int]]:
    """The rows of the matrix whose ``[`` is at ``start`` in ``body``, and the file line of each.
    Rows end at ``;`` or at a line end, as in MATPOWER; empty pieces are no rows."""
    end = body.find("]", start)
    first_line = body.count("\n", 0, start) + 1
    if end < 0:
        raise InputError(f"{loc.source}:{first_line}", f"mpc.{key}", body[start:start + 20].strip(),
                         "matrix is not closed with ']'")
    rows: list[list[float]] = []
    lines: list[int] = []
    for offset, text in enumerate(body[start + 1:end].split("\n")):
        for raw in text.split(";"):
            raw = raw.strip().replace(",", " ")
            if not raw:
                continue
            lines.append(first_line + offset)
            try:
                rows.append([float(tok) for tok in raw.split()])
            except ValueError:
                raise InputError(f"{loc.source}:{lines[-1]}", f"mpc.{key}({len(lines)},:)", raw[:40],
                                 "not a row of numbers") from None
            if len(rows[-1]) != len(rows[0]):
                raise InputError(f"{loc.source}:{lines[-1]}", f"mpc.{key}({len(lines)},:)", len(rows[-1]),
                                 f"values in this row, {len(rows[0])} in the first")
    return rows, lines


def parse_matpower(text: str, source: str) -> tuple[dict[str, Any], dict[str, list[int]]]:
    """Read ``mpc.baseMVA`` and the ``bus``/``gen``/``branch`` matrices of a MATPOWER case file;
    returns them with the file line of every matrix row."""
    body = _strip_comments(text)
    loc = RowLocator(source)
    ppc: dict[str, Any] = {}
    lines: dict[str, list[int]] = {}
    for m in _ASSIGN.finditer(body):
        key = m.group(1)
        rest = body[m.end() :]
        if rest.startswith("["):
            ppc[key], lines[key] = _rows(body, m.end(), key, loc)
        else:
            value = rest.split(";", 1)[0].strip()
            if key == "baseMVA":
                try:
                    ppc[key] = float(value)
                except ValueError:
                    where = f"{source}:{body.count(chr(10), 0, m.start()) + 1}"
                    raise InputError(where, "mpc.baseMVA", value, "not a number") from None
            else:
                ppc[key] = value.strip("'\"")
    for key in ("baseMVA", "bus", "branch"):
        if key not in ppc:
            raise InputError(source, f"mpc.{key}", None, "missing")
    return ppc, lines


def load_matpower(path: str | Path) -> Network:
    """Load a MATPOWER ``.m`` case file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise InputError(str(p), "file", str(p), exc.strerror or "cannot be read") from None
    ppc, lines = parse_matpower(text, str(p))
    return network_from_ppc(ppc, name=p.stem, source=str(p), lines=lines)


def pypower_case(name: str) -> dict[str, Any]:
    """The PYPOWER case dict of a bundled IEEE case, e.g. ``case118``."""
    import importlib

    module = importlib.import_module(f"pypower.{name}")
    ppc = getattr(module, name)()
    return ppc
