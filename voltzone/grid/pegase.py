"""Large test grids from the optional ``pandapower`` package (extra ``pegase``): the PEGASE European
grids (e.g. case1354pegase) and the French RTE grids (e.g. case1888rte)."""

from __future__ import annotations

from voltzone.errors import InputError
from voltzone.grid.matpower import network_from_ppc
from voltzone.grid.network import Network

SIZES = {
    "case89pegase": (89, 210), "case1354pegase": (1354, 1991), "case1888rte": (1888, 2531),
    "case2848rte": (2848, 3776), "case2869pegase": (2869, 4582), "case6470rte": (6470, 9005),
    "case6495rte": (6495, 9019), "case6515rte": (6515, 9037), "case9241pegase": (9241, 16049),
}
"""buses and branches of each grid, for the case listing (loading the largest takes a while)"""
PANDAPOWER_CASES = tuple(SIZES)
EXTRA_HINT = "pip install 'voltzone[pegase]'"


def available() -> bool:
    try:
        import pandapower  # noqa: F401
    except ImportError:
        return False
    return True


def load_pandapower_network(name: str) -> Network:
    """Convert a pandapower network function's grid to a voltzone network (through its PYPOWER form)."""
    if not available():
        hint = f"needs the optional pandapower package: {EXTRA_HINT}"
        raise InputError("--case", "case", name, hint)
    import pandapower.networks as pn
    from pandapower.converter.pypower.to_ppc import to_ppc

    net = getattr(pn, name)()
    ppc = to_ppc(net, init="flat", calculate_voltage_angles=True)
    ppc = {k: ppc[k] for k in ("baseMVA", "bus", "gen", "branch")}
    ppc["bus"] = ppc["bus"][:, :13]
    ppc["gen"] = ppc["gen"][:, :21]
    ppc["branch"] = ppc["branch"][:, :13]
    return network_from_ppc(ppc, name=name, source=f"pandapower:{name}")
