"""Zoning: constraints, coupling index against random partitions, and invalid requests."""

from __future__ import annotations

import json
from pathlib import Path

import networkx as nx
import numpy as np
import pytest

from voltzone.control.devices import Bank, DeviceSet
from voltzone.control.placement import case_device_set
from voltzone.errors import InputError
from voltzone.grid.cases import load_case
from voltzone.grid.network import Branch, Bus, BusType, Load, Network
from voltzone.grid.powerflow import run_pf
from voltzone.grid.sensitivity import sensitivity
from voltzone.orchestrator.cli import main
from voltzone.zones.coupling import coupling_index
from voltzone.zones.model import load_zones, make_zones, operating_point
from voltzone.zones.partition import branch_graph, random_connected_partition


def two_clusters() -> Network:
    """Two meshed 4-bus clusters (strong lines) joined by one weak tie (branch 99)."""
    buses = [Bus(i, f"b{i}", 400.0, BusType.REF if i == 1 else BusType.PQ) for i in range(1, 9)]
    strong = []
    k = 1
    for group in ((1, 2, 3, 4), (5, 6, 7, 8)):
        for a in group:
            for b in group:
                if a < b:
                    strong.append(Branch(k, a, b, 0.001, 0.01))
                    k += 1
    tie = Branch(99, 4, 5, 0.02, 0.5)
    loads = tuple(Load(i, 10.0, 5.0) for i in range(2, 9))
    return Network("clusters", 100.0, tuple(buses), tuple(strong) + (tie,), loads=loads)


def test_two_clusters_cut_exactly_the_weak_tie() -> None:
    net = two_clusters()
    devs = DeviceSet("d", 100.0, (Bank(2, 10, -2, 2), Bank(7, 10, -2, 2)), ())
    for method in ("greedy", "spectral", "louvain"):
        z = make_zones(net, devs, 2, method=method, pf=run_pf(net))
        assert {frozenset(x.buses) for x in z.zones} == {frozenset({1, 2, 3, 4}), frozenset({5, 6, 7, 8})}
        assert all(x.tie_lines == (99,) for x in z.zones)
        assert z.zones[0].boundary_buses in ((5,), (4,))


def _check(net: Network, devs: DeviceSet, zoning, k: int) -> None:
    g = nx.Graph()
    g.add_nodes_from(b.id for b in net.buses)
    g.add_edges_from((br.from_bus, br.to_bus) for br in net.in_service_branches)
    assert len(zoning.zones) == k
    assert sorted(b for z in zoning.zones for b in z.buses) == sorted(b.id for b in net.buses)
    dev = set(devs.bank_buses) | set(devs.svc_buses)
    for z in zoning.zones:
        assert nx.is_connected(g.subgraph(z.buses))
        assert set(z.buses) & dev
        assert 2 <= len(z.buses) <= int(0.6 * net.n_bus)  # no single-bus zone (MIN_BUSES)


def _random_ci(net: Network, coupling, sizes: list[int], seeds=range(5)) -> float:
    g = branch_graph(net)
    values = []
    for seed in seeds:
        zone_of = np.zeros(net.n_bus, dtype=int)
        for z, part in enumerate(random_connected_partition(g, sizes, seed)):
            assert nx.is_connected(g.subgraph(part)) and len(part) == sizes[z]
            zone_of[list(part)] = z
        values.append(coupling_index(coupling, zone_of))
    return float(np.mean(values))


CASES = [("south_norway16", k) for k in (2, 3, 4)] + [(c, k) for c in ("case118", "case300") for k in range(2, 9)]


@pytest.mark.parametrize(("name", "k"), CASES)
def test_zones_respect_constraints_and_beat_random(name: str, k: int) -> None:
    case = load_case(name)
    net = case.network
    devs = case_device_set(case)
    pf = run_pf(net, *case.injections("light" if "light" in case.profiles else None, 0))
    zoning = make_zones(net, devs, k, pf=pf)
    _check(net, devs, zoning, k)
    assert 0.0 <= zoning.coupling_index <= 1.0
    rnd = _random_ci(net, sensitivity(net, pf), [len(z.buses) for z in zoning.zones])
    assert zoning.coupling_index < rnd


@pytest.mark.parametrize("k", [4, 8])
def test_metis_zones_respect_constraints_and_beat_random_and_are_the_large_grid_default(k: int, monkeypatch) -> None:
    """METIS's k-way cut, repaired to the constraints, beats random zones of its sizes; from
    METIS_FROM_BUSES buses on it is the default (the threshold lowered to case300's size)."""
    from voltzone.zones import partition as P

    case = load_case("case300")
    net, devs = case.network, case_device_set(case)
    pf = run_pf(net, *case.injections(None, 0))
    zoning = make_zones(net, devs, k, method="metis", pf=pf)
    _check(net, devs, zoning, k)
    assert zoning.coupling_index < _random_ci(net, sensitivity(net, pf), [len(z.buses) for z in zoning.zones])
    assert make_zones(net, devs, k, pf=pf).method == "greedy"
    monkeypatch.setattr(P, "METIS_FROM_BUSES", net.n_bus)
    default = make_zones(net, devs, k, pf=pf)
    assert default.method == "metis" and [z.buses for z in default.zones] == [z.buses for z in zoning.zones]


def test_neighbour_control_by_hand() -> None:
    """Three PQ buses, zones {0, 1} and {2}, devices at buses 1 and 2: bus 0 answers its own device
    (bus 1) with 0.2 and the neighbour's (bus 2) with 0.5, bus 1 with 1.0 and 0.1, so zone 0's ratio
    is max(0.5 / 0.2, 0.1 / 1.0) = 2.5; zone 2 (bus 2) answers 1.0 against 0.3: 0.3."""
    from voltzone.grid.sensitivity import Coupling
    from voltzone.zones.coupling import neighbour_control

    s = np.array([[1.0, 0.2, 0.5], [0.3, 1.0, 0.1], [0.4, 0.3, 1.0]])
    ratios = neighbour_control(Coupling(np.arange(3), s), np.array([0, 0, 1]), np.array([False, True, True]))
    assert ratios == pytest.approx([2.5, 0.3])
    # a zone whose only device sits where no PQ row is (a generator bus) has no figure
    none = neighbour_control(Coupling(np.arange(2), s[:2, :2]), np.array([0, 0, 1]), np.array([False, True, True]))
    assert none[1] is None


def test_the_coupling_held_as_factors_is_the_matrix(monkeypatch) -> None:
    """Above ``DENSE_MAX_BUSES`` S is held as its LU factors and solved a block of columns at a time.
    On case300 (its 4 zones, blocks of 64 columns so the last one is partial) every figure read from
    it is the dense inverse's: the placement's diagonal and column sums, the similarity, the coupling
    index and each zone's neighbour-control ratio, and so the same zones."""
    import voltzone.grid.sensitivity as S

    case = load_case("case300")
    net = case.network
    devs = case_device_set(case)
    pf = run_pf(net, *case.injections(None, 0))
    dense, dense_bpp = sensitivity(net, pf), sensitivity(net, None, "bpp")
    monkeypatch.setattr(S, "DENSE_MAX_BUSES", 0)
    monkeypatch.setattr(S, "BLOCK", 64)
    held, held_bpp = sensitivity(net, pf), sensitivity(net, None, "bpp")
    assert held.s is None and held_bpp.s is None and len(held.index) % 64
    for a, b in ((dense_bpp, held_bpp), (dense, held)):
        assert np.allclose(b.diagonal(), np.diag(a.s), rtol=1e-10, atol=0)
        assert np.allclose(b.column_sums(), a.s.sum(axis=0), rtol=1e-10, atol=1e-14)
        assert np.allclose(b.similarity(net), a.similarity(net), rtol=1e-10, atol=1e-12)
    zoning = make_zones(net, devs, 4, pf=pf, coupling=dense)
    again = make_zones(net, devs, 4, pf=pf, coupling=held)
    assert [z.buses for z in again.zones] == [z.buses for z in zoning.zones]
    assert again.coupling_index == pytest.approx(zoning.coupling_index, rel=1e-10)
    ratios = [(z.neighbour_control, y.neighbour_control) for z, y in zip(zoning.zones, again.zones, strict=True)]
    assert all(a is b is None or a == pytest.approx(b, rel=1e-10) for a, b in ratios), ratios
    assert any(a is not None for a, _ in ratios)


def test_poor_cuts_are_recorded_and_warned(tmp_path: Path, capsys) -> None:
    """case300 in 4 zones holds zones that neighbours' devices move more than twice as much as their
    own (warned, recorded in zones.json); south_norway16's 3 zones hold none."""
    from voltzone.orchestrator.cli import main

    assert main(["zones", "--case", "case300", "--k", "4", "--out", str(tmp_path / "z")]) == 0
    err = capsys.readouterr().err
    doc = json.loads((tmp_path / "z" / "zones.json").read_text())
    poor = [z["id"] for z in doc["zones"] if z["cut"]["poor"]]
    assert poor and all(f"warning: zone {z}:" in err for z in poor)
    assert all(z["cut"]["neighbour_control"] > 2.0 for z in doc["zones"] if z["cut"]["poor"])
    assert main(["zones", "--case", "south_norway16", "--k", "3"]) == 0
    assert "warning" not in capsys.readouterr().err


def test_deterministic_for_a_seed() -> None:
    case = load_case("case118")
    devs = case_device_set(case)
    a = make_zones(case.network, devs, 5, method="louvain", seed=3)
    b = make_zones(case.network, devs, 5, method="louvain", seed=3)
    assert a.to_json() == b.to_json()


@pytest.mark.parametrize(("k", "fragment"), [(0, "k=0: must be an integer >= 1"),
                                             (17, "k=17: larger than the number of buses with devices (16)")])
def test_invalid_k(k: int, fragment: str) -> None:
    case = load_case("south_norway16")
    with pytest.raises(InputError, match=fragment.replace("(", r"\(").replace(")", r"\)")):
        make_zones(case.network, case_device_set(case), k)


def test_invalid_k_on_the_cli(capsys) -> None:
    assert main(["zones", "--k", "17"]) == 2
    assert "larger than the number of buses with devices" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["zones", "--k", "three"])
    assert exc.value.code == 2


def _zone_file(tmp_path: Path, zones: list[list[int]]) -> Path:
    p = tmp_path / "zones.json"
    p.write_text(json.dumps({"zones": [{"id": i, "buses": b} for i, b in enumerate(zones)]}))
    return p


@pytest.mark.parametrize(("zones", "fragment"), [
    ([[1, 2, 3, 99], list(range(4, 17))], "zones[0].buses=99: unknown bus"),
    ([[1, 2, 3], list(range(4, 16))], "zones=[16]: 1 bus(es) assigned to no zone"),
    ([[1, 2, 3, 4], list(range(4, 17))], "zones[1].buses=4: bus already in zone 0"),
    ([[1, 12], [2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 13, 14, 15, 16]], "zones[0].buses=[1, 12]: zone is not connected"),
])
def test_bad_zone_files(tmp_path: Path, capsys, zones, fragment: str) -> None:
    path = _zone_file(tmp_path, zones)
    assert main(["zones", "--zones", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(path) in err and fragment in err, err


def test_zone_file_round_trip(tmp_path: Path, capsys) -> None:
    out = tmp_path / "z"
    assert main(["zones", "--k", "3", "--out", str(out)]) == 0
    assert (out / "zones.png").stat().st_size > 10_000
    raw = json.loads((out / "zones.json").read_text())
    assert set(raw) == {"zones", "coupling_index", "method", "seed", "case", "operating_point"}
    assert set(raw["zones"][0]) == {"id", "buses", "boundary_buses", "tie_lines", "devices", "cut"}
    case = load_case("south_norway16")
    again = load_zones(out / "zones.json", case.network, case_device_set(case),
                       operating_point(case, case_device_set(case))[0])
    assert again.to_json()["zones"] == raw["zones"]
    assert again.coupling_index == pytest.approx(raw["coupling_index"])


def test_a_zone_an_outage_splits_keeps_its_device_rich_piece_and_the_rest_joins_a_neighbour() -> None:
    """Two 3-bus zones on a ring with a chord: tripping 2-3 leaves zone 0 as {1, 2} and {3}, joined
    only through zone 1.  {1, 2} holds as many devices as {3} and more buses, so it stays; bus 3 and
    its bank join zone 1, the only zone it borders.  Ties, boundaries and devices are those of the
    new zones; an outage that splits nothing leaves the zoning as it was."""
    from voltzone.zones.model import after_outage, describe

    buses = [Bus(i, f"b{i}", 400.0, BusType.REF if i == 1 else BusType.PQ) for i in range(1, 7)]
    pairs = [(1, 2), (2, 3), (3, 4), (4, 5), (5, 6), (6, 1), (2, 5)]
    net = Network("ring", 100.0, tuple(buses), tuple(Branch(k, a, b, 0.001, 0.01) for k, (a, b) in enumerate(pairs, 1)),
                  loads=tuple(Load(i, 10.0, 5.0) for i in range(2, 7)))
    devs = DeviceSet("d", 100.0, (Bank(1, 10, -2, 2), Bank(3, 10, -2, 2), Bank(5, 10, -2, 2)), ())
    zoning = describe(net, devs, [{1, 2, 3}, {4, 5, 6}], sensitivity(net, None, "bpp"), "file", 0)
    assert after_outage(zoning, net.without_branch(7), devs) is zoning  # the chord 2-5 splits no zone
    split = after_outage(zoning, net.without_branch(2), devs)
    assert [z.buses for z in split.zones] == [(1, 2), (3, 4, 5, 6)]
    assert [z.banks for z in split.zones] == [(1,), (3, 5)]
    assert split.zones[0].tie_lines == (6, 7) and split.zones[0].boundary_buses == (5, 6)


def test_south_norway16_outages_that_split_a_zone_rezone_it_whole() -> None:
    """Every single line outage of south_norway16 in its 3 zones: afterwards every zone is connected
    on the tripped grid and holds a device, every bus is in one zone; line 17 (13-14) leaves zone 2
    as {12, 13} and {14, 15}, equal in devices and buses, so the piece with the lowest bus stays."""
    from voltzone.orchestrator.fault_campaign import contingencies
    from voltzone.zones.model import after_outage, zoning_for

    case = load_case("south_norway16")
    devs = case_device_set(case)
    zoning = zoning_for(case, devs, 3)
    _, islanding = contingencies(["n-1"], case.network, 1)
    for line in (br.id for br in case.network.in_service_branches if br.id not in islanding):
        tripped = case.network.without_branch(line)
        zones = after_outage(zoning, tripped, devs).zones
        assert sorted(b for z in zones for b in z.buses) == sorted(b.id for b in tripped.buses)
        assert all(nx.is_connected(tripped.graph.subgraph(z.buses)) and z.banks for z in zones), line
    assert [z.buses for z in after_outage(zoning, case.network.without_branch(17), devs).zones][2] == (12, 13)
