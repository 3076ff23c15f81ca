"""A PNG of the network coloured by zone (fixed geography for south_norway16, spring layout otherwise)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import networkx as nx  # noqa: E402

from voltzone.grid.network import Network  # noqa: E402
from voltzone.zones.layout import LAYOUTS  # noqa: E402
from voltzone.zones.model import Zoning  # noqa: E402


def zones_figure(net: Network, zoning: Zoning, path: str | Path, seed: int = 0) -> None:
    g = net.graph
    pos = LAYOUTS.get(net.name) or nx.spring_layout(g, seed=seed)
    cmap = plt.get_cmap("tab10" if len(zoning.zones) <= 10 else "tab20")
    color = {b: cmap(z.id % cmap.N) for z in zoning.zones for b in z.buses}
    ties = {t for z in zoning.zones for t in z.tie_lines}
    big = net.n_bus <= 60
    fig, ax = plt.subplots(figsize=(8, 7) if big else (10, 9))
    normal = [(br.from_bus, br.to_bus) for br in net.in_service_branches if br.id not in ties]
    cut = [(br.from_bus, br.to_bus) for br in net.in_service_branches if br.id in ties]
    nx.draw_networkx_edges(g, pos, edgelist=normal, ax=ax, width=1.5 if big else 0.6, edge_color="0.5")
    nx.draw_networkx_edges(g, pos, edgelist=cut, ax=ax, width=1.5 if big else 0.6, style="dashed", edge_color="k")
    nodes = list(g.nodes)
    nx.draw_networkx_nodes(g, pos, nodelist=nodes, node_color=[color[b] for b in nodes], ax=ax,
                           node_size=420 if big else 40, edgecolors="k", linewidths=0.5)
    if big:
        nx.draw_networkx_labels(g, pos, ax=ax, font_size=8)
    for z in zoning.zones:
        ax.scatter([], [], color=cmap(z.id % cmap.N), label=f"zone {z.id} ({len(z.buses)} buses)")
    ax.legend(loc="best", fontsize=8)
    ax.set_title(f"{net.name}: {len(zoning.zones)} zones ({zoning.method}), coupling index "
                 f"{zoning.coupling_index:.3f}; dashed: tie lines")
    ax.set_axis_off()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
