"""PNG figures of a run, in the style of the study's result chapters (one quantity per figure)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

if TYPE_CHECKING:
    from voltzone.orchestrator.runs import Prepared
    from voltzone.orchestrator.simulate import StepRecord


def _save(fig, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _steps_axis(ax, n: int, ylabel: str, title: str) -> None:
    ax.set_xlabel("time step")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.set_xticks(range(1, n + 1))
    ax.grid(alpha=0.3)


def run_figures(out: Path, prep: Prepared, records: Sequence[StepRecord], title: str) -> list[Path]:
    net = prep.case.network
    n = len(records)
    x = np.arange(1, n + 1)
    paths = []

    fig, ax = plt.subplots(figsize=(8, 4.5))
    ref = net.ref_index
    for i, b in enumerate(net.buses):
        if i == ref:
            continue
        v = [r.plant_v_kv.get(b.id, np.nan) for r in records]
        ax.plot(x, v, marker=".", lw=1, label=str(b.id))
    for lim in (net.vmin_pu[0] * net.base_kv[0], net.vmax_pu[0] * net.base_kv[0]):
        ax.axhline(lim, color="k", ls="--", lw=1)
    _steps_axis(ax, n, "plant voltage (kV)", f"Voltage in all buses (except the reference) - {title}")
    ax.legend(ncol=8, fontsize=6, loc="best")
    paths.append(out / "voltages.png")
    _save(fig, paths[-1])

    banks = [b.bus for b in prep.devices.banks]
    steps = np.array([[r.bank_steps[b] for b in banks] for r in records]) if banks else np.zeros((n, 0))
    for name, sign, label in (("capacitors", 1, "capacitor steps coupled"), ("reactors", -1, "reactor steps coupled")):
        fig, ax = plt.subplots(figsize=(8, 4))
        ax.bar(x, np.clip(sign * steps, 0, None).sum(axis=1), color="tab:blue" if sign > 0 else "tab:red")
        _steps_axis(ax, n, label, f"Total {name} coupled - {title}")
        paths.append(out / f"{name}.png")
        _save(fig, paths[-1])

    series = [
        ("switchings", [r.switches for r in records], "bank steps switched", "Switchings per step", "bar"),
        ("svc", [sum(r.svc_mvar.values()) for r in records], "net SVC output (MVAr)", "SVC use", "bar"),
        ("cost", [r.objective if r.objective is not None else np.nan for r in records], "objective",
         "Objective per step", "line"),
        ("losses", [r.losses_mw if r.losses_mw is not None else np.nan for r in records], "MW",
         "Real-power loss", "line"),
        ("time", [r.seconds + r.overhead_seconds for r in records], "seconds", "Time per step", "bar"),
    ]
    for name, values, ylabel, head, kind in series:
        fig, ax = plt.subplots(figsize=(8, 4))
        if kind == "bar":
            ax.bar(x, values)
        else:
            ax.plot(x, values, marker="o")
        _steps_axis(ax, n, ylabel, f"{head} - {title}")
        paths.append(out / f"{name}.png")
        _save(fig, paths[-1])
    if prep.devices.svcs:
        fig, ax = plt.subplots(figsize=(8, 4))
        for s in prep.devices.svcs:
            ax.plot(x, [r.svc_mvar[s.bus] for r in records], lw=1, label=str(s.bus))
        _steps_axis(ax, n, "MVAr", f"SVC output per bus - {title}")
        ax.legend(ncol=8, fontsize=6)
        paths.append(out / "svc_per_bus.png")
        _save(fig, paths[-1])
    return paths
