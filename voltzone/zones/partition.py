"""Partition a grid into k voltage-control zones.

Weights are the dV/dQ similarity W of :mod:`voltzone.grid.sensitivity` between
*every* pair of buses; connectivity comes from the branch graph.  Methods:

* ``greedy`` (default): agglomerative clustering, average linkage on W, where
  only zones joined by a branch may merge (so zones stay connected), no zone
  grows beyond ``max_share`` of the buses, and zones without a device merge
  first; it stops at k zones.  A zone of fewer than ``min_buses`` buses left over
  (a lone bus with a device) merges into its most coupled neighbour, and the
  largest zone that can be split in two such zones is split.  Average linkage merges the most strongly coupled
  zone pair first, which is the greedy way of keeping the cross-zone share of
  W, the coupling index, low.
* ``spectral``: k-means (scipy) on the leading eigenvectors of the normalised
  Laplacian of W, repaired to the constraints.
* ``louvain``: networkx's Louvain communities of the branch graph weighted by W
  (seeded), for ``k="auto"``: modularity chooses the number of zones.
* ``metis``: METIS's k-way partition (pymetis) of the branch graph, its edges
  weighted by W: zones of about n/k buses with a low cut, repaired to the
  constraints.  The default from :data:`METIS_FROM_BUSES` buses on, where the
  greedy merge's size cap leaves one zone of ``max_share`` of the grid and many
  of a few buses.

Every method ends with a boundary refinement (single-bus moves in the spirit of
Kernighan-Lin / Fiduccia-Mattheyses) that lowers the cross-zone weight while
keeping every constraint.  Deterministic for a given seed.
"""

from __future__ import annotations

import heapq
from collections.abc import Sequence

import networkx as nx
import numpy as np

from voltzone.errors import InputError
from voltzone.grid.network import Network

PARTITIONERS = ("greedy", "spectral", "louvain", "metis")
METIS_FROM_BUSES = 1000
"""from this many buses on, ``partition``'s default method is ``metis``"""
MIN_BUSES = 2
"""fewest buses of a zone by default: a zone of one bus has its only voltage on its boundary, and
``exchange`` agrees it by coordination alone"""


def branch_graph(net: Network) -> nx.Graph:
    """:attr:`Network.graph` over bus positions (the partitioner works on matrix rows)."""
    return nx.relabel_nodes(net.graph, net.bus_index)


class _Problem:
    """Graph, similarity and constraints of one partitioning request."""

    def __init__(self, g: nx.Graph, w: np.ndarray, devices: np.ndarray, max_share: float,
                 min_buses: int = 1) -> None:
        self.g = g
        self.w = w
        self.devices = devices
        self.n = len(devices)
        self.max_size = max(1, int(np.floor(max_share * self.n + 1e-9)))
        self.min_buses = min_buses

    def fits(self, nodes: set[int]) -> bool:
        """A zone may be this: a device in it and at least ``min_buses`` buses."""
        return len(nodes) >= self.min_buses and self.has_device(nodes)

    def has_device(self, nodes: set[int]) -> bool:
        return bool(self.devices[list(nodes)].any())

    def connected(self, nodes: set[int]) -> bool:
        return bool(nodes) and nx.is_connected(self.g.subgraph(nodes))


def _greedy(p: _Problem, k: int, nodes: set[int] | None = None, cap: int | None = None) -> list[set[int]]:
    """Constrained average-linkage agglomeration of ``nodes`` (default: all) down to k zones."""
    nodes = set(range(p.n)) if nodes is None else set(nodes)
    cap = p.max_size if cap is None else cap
    order = sorted(nodes)
    members: dict[int, set[int]] = {v: {v} for v in order}
    has_dev = {v: bool(p.devices[v]) for v in order}
    link = {v: p.w[v].copy() for v in order}  # zone -> summed W to every bus
    adj = {v: {u for u in p.g[v] if u in nodes} for v in order}
    version = dict.fromkeys(order, 0)

    def score(a: int, b: int) -> float:
        linkage = float(link[a][list(members[b])].sum()) / (len(members[a]) * len(members[b]))
        return linkage + (1e9 if not (has_dev[a] and has_dev[b]) else 0.0)

    heap = [(-score(a, b), a, b, 0, 0) for a in order for b in adj[a] if a < b]
    heapq.heapify(heap)
    alive = set(order)

    def done() -> bool:
        return len(alive) <= k and all(has_dev[z] for z in alive)

    while heap and not done():
        _, a, b, va, vb = heapq.heappop(heap)
        if a not in alive or b not in alive or va != version[a] or vb != version[b]:
            continue
        if len(members[a]) + len(members[b]) > cap:
            continue
        if has_dev[a] and has_dev[b] and len(alive) <= k:
            continue
        members[a] |= members.pop(b)
        link[a] += link.pop(b)
        has_dev[a] = has_dev[a] or has_dev.pop(b)
        adj[a] = (adj[a] | adj.pop(b)) - {a, b}
        for c in adj[a]:
            adj[c] = (adj[c] - {b}) | {a}
        alive.discard(b)
        version[a] += 1
        for c in adj[a]:
            x, y = (a, c) if a < c else (c, a)
            heapq.heappush(heap, (-score(x, y), x, y, version[x], version[y]))
    zones = sorted((members[z] for z in alive), key=min)
    if not done():
        # the size cap blocked every merge left: merge anyway, then shed buses from oversized zones
        zones = _enforce_cap(p, _repair(p, zones, k, ignore_cap=True))
    return zones


def _cross(p: _Problem, a: set[int], b: set[int]) -> float:
    return float(p.w[np.ix_(list(a), list(b))].sum())


def _repair(p: _Problem, parts: Sequence[set[int]], k: int | None, ignore_cap: bool = False) -> list[set[int]]:
    """Split disconnected zones, merge device-less, too small and surplus zones into neighbours, split
    to reach k."""
    zones = [set(c) for part in parts for c in nx.connected_components(p.g.subgraph(part))]

    def neighbours(z: set[int]) -> list[int]:
        touch = {u for v in z for u in p.g[v]} - z
        return [i for i, other in enumerate(zones) if other is not z and other & touch]

    while True:
        bad = [z for z in zones if not p.fits(z)]
        if not bad and (k is None or len(zones) <= k):
            break
        target = bad[0] if bad else min(zones, key=len)
        options = neighbours(target)
        fitting = [i for i in options if ignore_cap or len(zones[i]) + len(target) <= p.max_size]
        best = max(fitting or options, key=lambda i: (_cross(p, target, zones[i]) / len(zones[i]), -i))
        zones[best] = zones[best] | target
        zones = [z for z in zones if z is not target]
    while k is not None and len(zones) < k:
        zones = _split_one(p, zones, k)
    return zones


def _split_one(p: _Problem, zones: list[set[int]], k: int) -> list[set[int]]:
    """``zones`` with its largest zone that splits in two zones that fit (:meth:`_Problem.fits`) so split."""
    for big in sorted((z for z in zones if p.devices[list(z)].sum() >= 2 and len(z) >= 2 * p.min_buses),
                      key=len, reverse=True):
        parts = _greedy(p, 2, big, cap=len(big))
        if len(parts) == 2:
            small, large = sorted(parts, key=len)
            parts = _grow(p, small, large)
        if parts is not None and len(parts) == 2 and all(p.fits(part) and p.connected(part) for part in parts):
            return [z for z in zones if z is not big] + list(parts)
    raise InputError("--k", "k", k, f"cannot reach k zones of at least {p.min_buses} buses with a device in each")


def _grow(p: _Problem, small: set[int], large: set[int]) -> tuple[set[int], set[int]] | None:
    """``small`` grown to ``min_buses`` by the buses of ``large`` most coupled to it whose move keeps
    ``large`` connected and with a device; None where no such bus is left."""
    while len(small) < p.min_buses:
        near = sorted({u for v in small for u in p.g[v]} & large, key=lambda u: (-float(p.w[u, list(small)].sum()), u))
        for u in near:
            rest = large - {u}
            if p.has_device(rest) and p.connected(rest):
                small, large = small | {u}, rest
                break
        else:
            return None
    return small, large


def _leaving(p: _Problem, zone: set[int], v: int, cut_vertex: bool) -> set[int] | None:
    """The buses that leave ``zone`` with its boundary bus ``v``: ``v`` alone, or for a cut vertex ``v``
    and every pocket but the largest part; None where what stays would hold no device."""
    if not cut_vertex:
        return None if p.devices[v] and not p.has_device(zone - {v}) else {v}
    parts = sorted(nx.connected_components(p.g.subgraph(zone - {v})), key=len)
    if not parts or not p.has_device(parts[-1]):
        return None
    return zone - parts[-1]


def _enforce_cap(p: _Problem, zones: list[set[int]]) -> list[set[int]]:
    """Move boundary buses out of zones above the size cap (with any pocket their move cuts off)."""
    for _ in range(4 * p.n):
        over = [z for z, nodes in enumerate(zones) if len(nodes) > p.max_size]
        if not over:
            return zones
        z = over[0]
        zone_of = {v: i for i, nodes in enumerate(zones) for v in nodes}
        sub = p.g.subgraph(zones[z])
        arts = set(nx.articulation_points(sub))
        boundary = sorted(v for v in zones[z] if any(zone_of[u] != z for u in p.g[v]))
        # buses whose departure leaves the zone connected first; cut vertices (with their pockets) after
        boundary.sort(key=lambda v: v in arts)
        best = None
        for v in boundary:
            if best is not None and v in arts:
                break
            moving = _leaving(p, zones[z], v, v in arts)
            if moving is None:
                continue
            for t in {zone_of[u] for u in p.g[v]} - {z}:
                if len(zones[t]) + len(moving) <= p.max_size:
                    gain = (-len(moving), float(p.w[v, list(zones[t])].sum()), -v)
                    if best is None or gain > best[0]:
                        best = (gain, t, moving)
        if best is None:
            break
        _, t, moving = best
        zones[z] = zones[z] - moving
        zones[t] = zones[t] | moving
    raise InputError("--max-share", "max_share", round(p.max_size / p.n, 3),
                     "no connected partition with a device in every zone fits this size cap")


def _refine(p: _Problem, zones: list[set[int]], rounds: int = 30) -> list[set[int]]:
    """Single-bus moves to the adjacent zone a bus is more coupled to (in W), keeping every constraint.

    A bus may leave its zone only if it is not an articulation point of the zone (the rest stays
    connected) and the zone keeps a device; articulation points are recomputed for changed zones only.
    """
    zone_of = np.empty(p.n, dtype=int)
    for z, nodes in enumerate(zones):
        zone_of[list(nodes)] = z

    def cut_vertices(z: int) -> set[int]:
        return set(nx.articulation_points(p.g.subgraph(zones[z])))

    arts = [cut_vertices(z) for z in range(len(zones))]
    devices = [int(p.devices[list(z)].sum()) for z in zones]
    for _ in range(rounds):
        moved = False
        for v in range(p.n):
            here = int(zone_of[v])
            candidates = {int(zone_of[u]) for u in p.g[v]} - {here}
            if not candidates or len(zones[here]) <= p.min_buses or v in arts[here]:
                continue
            if p.devices[v] and devices[here] == 1:
                continue
            pull = np.bincount(zone_of, weights=p.w[v], minlength=len(zones))
            target = max(candidates, key=lambda z: (pull[z], -z))
            if pull[target] <= pull[here] + 1e-12 or len(zones[target]) + 1 > p.max_size:
                continue
            zones[here] = zones[here] - {v}
            zones[target] = zones[target] | {v}
            zone_of[v] = target
            if p.devices[v]:
                devices[here] -= 1
                devices[target] += 1
            arts[here], arts[target] = cut_vertices(here), cut_vertices(target)
            moved = True
        if not moved:
            break
    return zones


def _labelled(labels: np.ndarray, k: int) -> list[set[int]]:
    """The non-empty zones of a label per bus position (0..k-1)."""
    return [set(np.flatnonzero(labels == c).tolist()) for c in range(k) if np.any(labels == c)]


def _spectral(p: _Problem, k: int, seed: int) -> list[set[int]]:
    from scipy.cluster.vq import kmeans2

    deg = p.w.sum(axis=1)
    deg[deg <= 0] = 1.0
    dm = 1.0 / np.sqrt(deg)
    norm = dm[:, None] * p.w * dm[None, :]
    _, vecs = np.linalg.eigh(norm)
    emb = vecs[:, -k:]
    emb = emb / np.maximum(np.linalg.norm(emb, axis=1, keepdims=True), 1e-12)
    _, labels = kmeans2(emb, k, seed=seed, minit="++")
    return _labelled(labels, k)


def _metis(p: _Problem, k: int, seed: int) -> list[set[int]]:
    import pymetis

    # METIS takes integer weights: W's three decades below its largest on a branch mapped onto 1..1000
    # (on a linear scale most branches of a large grid weigh 1, and the cut follows the sizes alone)
    xadj, adjncy, weights = [0], [], []
    top = max((float(p.w[a, b]) for a, b in p.g.edges), default=1.0) or 1.0
    for v in range(p.n):
        for u in p.g[v]:
            adjncy.append(int(u))
            share = max(float(p.w[v, u]) / top, 1e-3)
            weights.append(max(1, round(1000.0 * (1.0 + np.log10(share) / 3.0))))
        xadj.append(len(adjncy))
    _, labels = pymetis.part_graph(k, pymetis.CSRAdjacency(xadj, adjncy), eweights=weights,
                                   options=pymetis.Options(seed=seed, contig=1))
    return _labelled(np.asarray(labels), k)


def _louvain(p: _Problem, seed: int) -> list[set[int]]:
    g = nx.Graph()
    g.add_nodes_from(p.g.nodes)
    g.add_weighted_edges_from((a, b, float(p.w[a, b])) for a, b in p.g.edges)
    return [set(c) for c in nx.community.louvain_communities(g, weight="weight", seed=seed)]


def default_method(n_bus: int) -> str:
    """The partitioner a grid of ``n_bus`` buses gets unless one is asked for."""
    return "metis" if n_bus >= METIS_FROM_BUSES else "greedy"


def _check_request(net: Network, device_buses: set[int], k: int | str, method: str, max_share: float,
                   min_buses: int) -> np.ndarray:
    """Refuse a request no partition can meet (InputError naming the option); the device mask."""
    if method not in PARTITIONERS:
        raise InputError("--method", "method", method, f"known: {', '.join(PARTITIONERS)}")
    if not 0 < max_share <= 1:
        raise InputError("--max-share", "max_share", max_share, "must be in (0, 1]")
    idx = net.bus_index
    mask = np.zeros(net.n_bus, dtype=bool)
    for b in device_buses:
        mask[idx[b]] = True
    n_dev = int(mask.sum())
    if n_dev == 0:
        raise InputError("--devices", "devices", 0, "the device set has no bank or SVC")
    if k != "auto":
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise InputError("--k", "k", k, "must be an integer >= 1 or 'auto'")
        if k > n_dev:
            raise InputError("--k", "k", k, f"larger than the number of buses with devices ({n_dev})")
        if k * int(np.floor(max_share * net.n_bus + 1e-9)) < net.n_bus:
            raise InputError("--max-share", "max_share", max_share,
                             f"{k} zones of at most this share cannot hold all {net.n_bus} buses")
    if k != "auto" and k * min_buses > net.n_bus:
        raise InputError("--k", "k", k, f"{k} zones of at least {min_buses} buses need more than {net.n_bus} buses")
    return mask


def partition(
    net: Network,
    w: np.ndarray,
    device_buses: set[int],
    k: int | str,
    method: str | None = None,
    max_share: float = 0.6,
    seed: int = 0,
    restarts: int = 8,
    min_buses: int = MIN_BUSES,
) -> list[set[int]]:
    """Zones as sets of bus positions.  ``k``: an integer >= 1, or ``"auto"`` (Louvain's choice); every
    zone holds a device and at least ``min_buses`` buses.  ``method``: None for the default (``greedy``,
    ``metis`` from :data:`METIS_FROM_BUSES` buses on)."""
    method = method or default_method(net.n_bus)
    mask = _check_request(net, device_buses, k, method, max_share, min_buses)
    p = _Problem(branch_graph(net), w, mask, max_share, min_buses)
    if k == 1:
        return [set(range(net.n_bus))]
    if method == "louvain" or k == "auto":
        zones = _repair(p, _louvain(p, seed), None if k == "auto" else int(k))
        zones = _enforce_cap(p, zones)
    elif method == "spectral":
        zones = _enforce_cap(p, _repair(p, _spectral(p, int(k), seed), int(k)))
    elif method == "metis":
        zones = _enforce_cap(p, _repair(p, _metis(p, int(k), seed), int(k)))
    else:
        zones = _greedy(p, int(k))
    best = _refine(p, zones)
    if not all(p.fits(z) for z in best):  # a lone bus with a device left over: merged, another zone split
        best = _refine(p, _enforce_cap(p, _repair(p, best, len(best))))
    # a few seeded restarts from random connected partitions of the same sizes, refined the same way:
    # local search from one start can stall in a poor local optimum of the cross-zone weight
    rng_sizes = [len(z) for z in best]
    for r in range(restarts if net.n_bus <= 400 else 0):
        try:
            start = random_connected_partition(p.g, rng_sizes, seed * 1000 + r + 1)
            start = _enforce_cap(p, _repair(p, start, len(best)))
        except (RuntimeError, InputError):
            continue
        cand = _refine(p, start)
        if len(cand) == len(best) and _cut(p, cand) < _cut(p, best) - 1e-12:
            best = cand
    return sorted(best, key=min)


def _cut(p: _Problem, zones: list[set[int]]) -> float:
    """Cross-zone weight (half the sum of W over pairs in different zones)."""
    zone_of = np.empty(p.n, dtype=int)
    for z, nodes in enumerate(zones):
        zone_of[list(nodes)] = z
    return float(p.w[zone_of[:, None] != zone_of[None, :]].sum() / 2)


def random_connected_partition(g: nx.Graph, sizes: Sequence[int], seed: int) -> list[set[int]]:
    """Connected regions of exactly the given sizes, grown at random: the baseline a zoning must beat.

    Region after region (largest first) grows from a random seed by random frontier buses; a bus
    whose removal cuts pockets off the unassigned buses takes those pockets along; a region that
    gets stuck starts again elsewhere; the last region is what remains.
    """
    rng = np.random.default_rng(seed)
    order = sorted(range(len(sizes)), key=lambda z: -sizes[z])

    def grow(left: set[int], size: int) -> set[int] | None:
        start = int(rng.choice(sorted(left)))
        zone = {start}
        parts = sorted(nx.connected_components(g.subgraph(left - zone)), key=len)
        zone |= set().union(*parts[:-1]) if len(parts) > 1 else set()
        frontier = {u for v in zone for u in g[v]} & left
        while len(zone) < size:
            options = sorted(frontier - zone)
            rng.shuffle(options)
            for v in options:
                rest = left - zone - {v}
                parts = sorted(nx.connected_components(g.subgraph(rest)), key=len) if rest else []
                cut_off = set().union(*parts[:-1]) if len(parts) > 1 else set()
                if len(zone) + 1 + len(cut_off) <= size:  # pockets cut off join the region
                    zone |= {v} | cut_off
                    frontier |= {u for w in {v} | cut_off for u in g[w]} & left
                    break
            else:
                return None
        return zone if len(zone) == size else None

    for _ in range(50):
        left = set(g.nodes)
        grown: dict[int, set[int]] = {}
        for z_id in order[:-1]:
            for _ in range(30):
                zone = grow(left, sizes[z_id])
                if zone is not None:
                    break
            else:
                break
            grown[z_id] = zone
            left -= zone
        if len(grown) == len(sizes) - 1 and len(left) == sizes[order[-1]]:
            grown[order[-1]] = left
            return [grown[z] for z in range(len(sizes))]
    raise RuntimeError("could not grow a random connected partition of these sizes")
