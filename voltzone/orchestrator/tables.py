"""Plain-text tables for the terminal."""

from __future__ import annotations

from collections.abc import Sequence

# one name per KPI in every table (run, compare, study); a sum is over the steps of a run
LOSSES = "losses (sum over steps, MW)"
SVC_USE = "SVC use (sum over steps of |Q|, MVAr)"
SWITCHINGS = "switchings"
PLANT_FAILURES = "plant failures (steps)"
GRID_OBJECTIVE = "objective at the plant (sum)"
VIOLATIONS = "violations > {t} kV (bus-steps)"


def format_table(headers: Sequence[str], rows: Sequence[Sequence[object]], floatfmt: str = ".4f") -> str:
    """Right-aligned columns; floats formatted with ``floatfmt``."""

    def cell(v: object) -> str:
        if isinstance(v, float):
            return format(v, floatfmt)
        return str(v)

    text = [[cell(v) for v in r] for r in rows]
    widths = [max(len(h), *(len(r[i]) for r in text)) if text else len(h) for i, h in enumerate(headers)]
    line = "  ".join(h.rjust(w) for h, w in zip(headers, widths, strict=True))
    out = [line, "-" * len(line)]
    out += ["  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) for r in text]
    return "\n".join(out)


def kpi_rows(spec: Sequence[tuple[str, str, str]], columns: Sequence[dict]) -> list[list[object]]:
    """One row per (label, key, format) of ``spec``, one column per summary dict ("-" where missing)."""
    rows = []
    for label, k, fmt in spec:
        row: list[object] = [label]
        for summary in columns:
            v = summary.get(k)
            row.append("-" if v is None else str(int(v)) if fmt == "d" else format(v, fmt))
        rows.append(row)
    return rows


def counts_row(label: str, key: str, columns: Sequence[dict]) -> list[object]:
    """A row of ``{name: count}`` maps ("converged 11, round-cap 1"; "-" where empty)."""
    return [label, *(", ".join(f"{k} {v}" for k, v in (s.get(key) or {}).items()) or "-" for s in columns)]


def bus_ranges(ids: Sequence[int]) -> str:
    """Bus ids as runs, every id shown: ``1-8 12 15-20``."""
    out: list[str] = []
    run: list[int] = []
    for b in sorted(ids):
        if run and b == run[-1] + 1:
            run.append(b)
            continue
        if run:
            out.append(str(run[0]) if len(run) == 1 else f"{run[0]}-{run[-1]}")
        run = [b]
    if run:
        out.append(str(run[0]) if len(run) == 1 else f"{run[0]}-{run[-1]}")
    return " ".join(out)


def failure_note(summaries) -> str:
    """A line under a KPI table where a run's plant flow failed: its sums are not given ("-")."""
    failed = [s.get("plant_failures", 0) for s in summaries]
    if not any(failed):
        return ""
    return ("\n- : not given where a step's plant flow failed (the grid collapsed): a sum without that "
            "step would look cheaper than it is")
