"""PNG figures of a run, in the style of the study's result chapters (one quantity per figure).

Every figure has its time axis in profile steps of one hour, marks the steps whose plant flow
failed (the grid collapsed: no value exists there), keeps its legend outside the plotted lines,
and counts on integer axes.  Grids of more than :data:`MAX_BUS_LINES` buses show the spread of
the voltages and the buses furthest outside the band instead of one line per bus.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

if TYPE_CHECKING:
    from voltzone.orchestrator.runs import Prepared
    from voltzone.orchestrator.simulate import StepRecord

MAX_BUS_LINES = 20
"""up to this many buses get a line each, in distinct colours (tab20); above, the spread and the worst buses"""
WORST_BUSES = 5


def _save(fig, path: Path) -> None:
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def _steps_axis(ax, n: int, ylabel: str, title: str, failed: Sequence[int] = (), integer: bool = False) -> None:
    ax.set_xlabel("time step (1 h each)")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.set_xticks(range(1, n + 1) if n <= 24 else np.linspace(1, n, 12, dtype=int))
    ax.set_xlim(0.4, n + 0.6)
    ax.grid(alpha=0.3)
    if integer:
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    for k, x in enumerate(failed):
        ax.axvspan(x - 0.45, x + 0.45, color="tab:red", alpha=0.15, lw=0,
                   label="plant flow failed (collapse)" if k == 0 else None)


def _legend(ax, ncol: int = 1) -> None:
    """The legend beside the axes, where it covers no line."""
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, ncol=ncol, frameon=False)


def _voltages(out: Path, prep: Prepared, records: Sequence[StepRecord], title: str, failed: list[int]) -> Path:
    """Every bus's plant voltage, or (above :data:`MAX_BUS_LINES` buses) their spread and the worst buses.
    In kV on a grid of one voltage level, in pu where levels differ (a kV spread over 380 and 220 kV
    buses would say nothing)."""
    net = prep.case.network
    n = len(records)
    x = np.arange(1, n + 1)
    others = [i for i in range(net.n_bus) if i != net.ref_index]
    v = np.array([[r.plant_v_kv.get(net.buses[i].id, np.nan) for i in others] for r in records])
    base = net.base_kv[others]
    band_lo, band_hi = net.vmin_pu[others] * base, net.vmax_pu[others] * base
    outside = np.nan_to_num(np.maximum(band_lo - v, v - band_hi), nan=0.0).max(axis=0)  # kV
    per_unit = len(set(base.tolist())) > 1
    scale = base if per_unit else np.ones(len(others))
    v, unit = v / scale, ("pu" if per_unit else "kV")
    fig, ax = plt.subplots(figsize=(9, 4.5))
    if len(others) <= MAX_BUS_LINES:
        colours = plt.get_cmap("tab20").colors
        for j, i in enumerate(others):
            ax.plot(x, v[:, j], marker=".", lw=1, color=colours[j % 20], label=f"bus {net.buses[i].id}")
        head = "Voltage in every bus but the reference"
    else:
        ok = ~np.isnan(v).all(axis=1)
        lo, med, hi = (np.full(n, np.nan) for _ in range(3))
        if ok.any():
            lo[ok], med[ok], hi[ok] = np.nanmin(v[ok], 1), np.nanmedian(v[ok], 1), np.nanmax(v[ok], 1)
        ax.fill_between(x, lo, hi, color="tab:blue", alpha=0.2, label=f"all {len(others)} buses: min-max")
        ax.plot(x, med, color="tab:blue", lw=1.5, label="median")
        for j in np.argsort(-outside)[:WORST_BUSES]:
            if outside[j] > 0:
                ax.plot(x, v[:, j], lw=1, marker=".", label=f"bus {net.buses[others[j]].id} "
                        f"(up to {outside[j]:.2f} kV outside)")
        head = "Voltage spread and the buses furthest outside the band"
    lo_b, hi_b = band_lo[0] / scale[0], band_hi[0] / scale[0]
    ax.axhline(lo_b, color="k", ls="--", lw=1, label=f"band {lo_b:.3g}-{hi_b:.3g} {unit}")
    ax.axhline(hi_b, color="k", ls="--", lw=1)
    _steps_axis(ax, n, f"plant voltage ({unit})", f"{head} - {title}", failed)
    _legend(ax, ncol=1 if len(others) <= 10 or len(others) > MAX_BUS_LINES else 2)
    path = out / "voltages.png"
    _save(fig, path)
    return path


def _bar(out: Path, name: str, x: np.ndarray, values, ylabel: str, title: str, failed: list[int],
         integer: bool = False, colour: str = "tab:blue", empty: str | None = None) -> Path:
    fig, ax = plt.subplots(figsize=(9, 4))
    values = np.asarray(values, dtype=float)
    ax.bar(x, np.nan_to_num(values), color=colour)
    _steps_axis(ax, len(x), ylabel, title, failed, integer)
    if empty and not np.nan_to_num(values).any():
        ax.set_ylim(0, 1)
        ax.text(0.5, 0.5, empty, transform=ax.transAxes, ha="center", va="center", fontsize=11, color="0.3")
    if failed:
        _legend(ax)
    path = out / f"{name}.png"
    _save(fig, path)
    return path


def _cost(out: Path, x: np.ndarray, records: Sequence[StepRecord], title: str, failed: list[int]) -> Path:
    fig, ax = plt.subplots(figsize=(9, 4))
    plant = [np.nan if r.grid_objective is None else r.grid_objective for r in records]
    ax.plot(x, plant, marker="o", label="at the plant (every controller)")
    decided = [np.nan if r.objective is None else r.objective for r in records]
    if not np.isnan(decided).all():
        ax.plot(x, decided, marker="x", ls=":", label="the controller's own value")
    _steps_axis(ax, len(x), "objective (pu cost)", f"Objective per step - {title}", failed)
    _legend(ax)
    path = out / "cost.png"
    _save(fig, path)
    return path


def run_figures(out: Path, prep: Prepared, records: Sequence[StepRecord], title: str) -> list[Path]:
    n = len(records)
    x = np.arange(1, n + 1)
    failed = [k + 1 for k, r in enumerate(records) if not r.plant_ok]
    paths = [_voltages(out, prep, records, title, failed)]
    banks = [b.bus for b in prep.devices.banks]
    steps = np.array([[r.bank_steps[b] for b in banks] for r in records]) if banks else np.zeros((n, 0))
    for name, sign, colour in (("capacitors", 1, "tab:blue"), ("reactors", -1, "tab:red")):
        paths.append(_bar(out, name, x, np.clip(sign * steps, 0, None).sum(axis=1), f"{name[:-1]} steps coupled",
                          f"Total {name} coupled - {title}", failed, integer=True, colour=colour,
                          empty=f"no {name} coupled at any step"))
    paths.append(_bar(out, "switchings", x, [r.switches for r in records], "bank steps switched",
                      f"Switchings per step - {title}", failed, integer=True, empty="nothing switched at any step"))
    svc_abs = [np.nan if not r.plant_ok else sum(abs(v) for v in r.svc_mvar.values()) for r in records]
    paths.append(_bar(out, "svc", x, svc_abs, "sum over SVCs of |Q| (MVAr)", f"SVC use - {title}", failed,
                      empty="no SVC output at any step"))
    paths.append(_cost(out, x, records, title, failed))
    losses = [np.nan if r.losses_mw is None else r.losses_mw for r in records]
    fig, ax = plt.subplots(figsize=(9, 4))
    ax.plot(x, losses, marker="o")
    _steps_axis(ax, n, "MW", f"Real-power loss - {title}", failed)
    if failed:
        _legend(ax)
    paths.append(out / "losses.png")
    _save(fig, paths[-1])
    paths.append(_bar(out, "time", x, [r.seconds + r.overhead_seconds for r in records], "seconds",
                      f"Time per step - {title}", failed))
    if prep.devices.svcs:
        paths.append(_svc_per_bus(out, prep, records, x, title, failed))
    return paths


def _svc_per_bus(out: Path, prep: Prepared, records: Sequence[StepRecord], x: np.ndarray, title: str,
                 failed: list[int]) -> Path:
    fig, ax = plt.subplots(figsize=(9, 4))
    svcs = prep.devices.svcs
    colours = plt.get_cmap("tab20").colors
    shown = svcs if len(svcs) <= MAX_BUS_LINES else sorted(
        svcs, key=lambda s: -max(abs(r.svc_mvar[s.bus]) for r in records))[:MAX_BUS_LINES]
    for k, s in enumerate(shown):
        ax.plot(x, [r.svc_mvar[s.bus] if r.plant_ok else np.nan for r in records], lw=1, marker=".",
                color=colours[k % 20], label=f"bus {s.bus}")
    ax.axhline(0.0, color="k", lw=0.8)
    more = f" ({len(shown)} of {len(svcs)}, the largest)" if len(shown) < len(svcs) else ""
    _steps_axis(ax, len(x), "MVAr (+ generation, - consumption)", f"SVC output per bus{more} - {title}", failed)
    _legend(ax, ncol=1 if len(shown) <= 10 else 2)
    path = out / "svc_per_bus.png"
    _save(fig, path)
    return path
