"""PNG figures of a Monte Carlo study: one quantity per figure, one panel per model."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from voltzone.grid.network import Network  # noqa: E402


def _panels(n: int, title: str):
    cols = min(n, 3)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False)
    fig.suptitle(title)
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    return fig, list(axes.flat[:n])


def _save(fig, path: Path) -> str:
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path.name


def _per_sim(out: Path, kpis: dict[str, dict], key: str, ylabel: str, title: str, name: str) -> str:
    fig, axes = _panels(len(kpis), title)
    for ax, (m, k) in zip(axes, kpis.items(), strict=True):
        series = k["per_simulation"][key]
        ax.bar(range(1, len(series) + 1), series, color="tab:blue", width=0.9)
        ax.set_title(m)
        ax.set_xlabel("simulation")
        ax.set_ylabel(ylabel)
    return _save(fig, out / name)


def _up_down(out: Path, kpis: dict[str, dict], up: tuple[str, str, str], down: tuple[str, str, str], ylabel: str,
             title: str, name: str) -> str:
    """Two per-simulation series as bars above and below zero: (key, label, colour) each."""
    fig, axes = _panels(len(kpis), title)
    for ax, (m, k) in zip(axes, kpis.items(), strict=True):
        a, b = k["per_simulation"][up[0]], k["per_simulation"][down[0]]
        x = np.arange(1, len(a) + 1)
        ax.bar(x, a, color=up[2], label=up[1])
        ax.bar(x, [-v for v in b], color=down[2], label=down[1])
        ax.set_title(m)
        ax.set_xlabel("simulation")
        ax.set_ylabel(ylabel)
        ax.legend(fontsize=7)
    return _save(fig, out / name)


def study_figures(out: Path, net: Network, kpis: dict[str, dict]) -> list[str]:
    """Write the study's figures into ``out``; returns their file names."""
    out.mkdir(parents=True, exist_ok=True)
    names = []
    vmin, vmax = float((net.vmin_pu * net.base_kv).min()), float((net.vmax_pu * net.base_kv).max())

    fig, axes = _panels(len(kpis), "Plant voltage of every bus and step")
    for ax, (m, k) in zip(axes, kpis.items(), strict=True):
        h = k["voltage_histogram"]
        if h["counts"]:
            e = np.asarray(h["edges"])
            ax.bar(e[:-1], h["counts"], width=np.diff(e), align="edge", color="tab:blue")
        ax.axvline(vmin, color="tab:red", ls="--")
        ax.axvline(vmax, color="tab:red", ls="--")
        ax.set_title(m)
        ax.set_xlabel("kV")
        ax.set_ylabel("bus-steps")
    names.append(_save(fig, out / "voltage_histogram.png"))

    fig, axes = _panels(len(kpis), "Average voltage per simulation")
    for ax, (m, k) in zip(axes, kpis.items(), strict=True):
        s = k["per_simulation"]["mean_voltage_kv"]
        ax.plot(range(1, len(s) + 1), s, "o", ms=3)
        ax.axhline(vmin, color="tab:red", ls="--")
        ax.axhline(vmax, color="tab:red", ls="--")
        ax.set_title(m)
        ax.set_xlabel("simulation")
        ax.set_ylabel("kV")
    names.append(_save(fig, out / "average_voltage.png"))

    names.append(_up_down(out, kpis, ("capacitors", "capacitors", "tab:orange"), ("reactors", "reactors", "tab:green"),
                          "steps", "Capacitor and reactor steps coupled per simulation (sum over steps)",
                          "banks_coupled.png"))

    fig, axes = _panels(len(kpis), "Largest number coupled per bus")
    for ax, (m, k) in zip(axes, kpis.items(), strict=True):
        buses = list(k["largest_capacitors_per_bus"])
        x = np.arange(len(buses))
        ax.bar(x - 0.2, list(k["largest_capacitors_per_bus"].values()), 0.4, color="tab:orange", label="capacitors")
        ax.bar(x + 0.2, list(k["largest_reactors_per_bus"].values()), 0.4, color="tab:green", label="reactors")
        ax.set_xticks(x, buses, fontsize=7)
        ax.set_title(m)
        ax.set_xlabel("bus")
        ax.legend(fontsize=7)
    names.append(_save(fig, out / "largest_per_bus.png"))

    names.append(_per_sim(out, kpis, "switchings", "switchings", "Switchings per simulation", "switchings.png"))

    names.append(_up_down(out, kpis, ("svc_generation_mvar", "generation", "tab:purple"),
                          ("svc_consumption_mvar", "consumption", "tab:gray"), "MVAr",
                          "SVC generation and consumption per simulation (sum over steps)", "svc_use.png"))

    names.append(_per_sim(out, kpis, "losses_mw", "MW", "Real-power loss per simulation (sum over steps)",
                          "losses.png"))
    names.append(_per_sim(out, kpis, "seconds", "s", "Time per simulation", "time.png"))

    for key, title, fname in (("statuses", "Status of the optimizations", "statuses.png"),
                              ("cost_levels", "Cost level of the optimizations", "cost_levels.png")):
        fig, axes = _panels(len(kpis), title)
        for ax, (m, k) in zip(axes, kpis.items(), strict=True):
            ax.bar(list(k[key]), list(k[key].values()), color="tab:blue")
            ax.set_title(m)
            ax.tick_params(axis="x", labelsize=7)
        names.append(_save(fig, out / fname))
    return names


__all__ = ["study_figures"]
