"""The operator console (``voltzone console``): the grid, its zones and every decision with its reason,
in a browser.

A Starlette app served by uvicorn; every asset is in the package (``console_assets``), nothing
is fetched at run time.  The page asks for:

* ``/api/grid``: buses (a geographic layout where the case has one, a computed one elsewhere),
  branches, zones and bands;
* ``/api/steps``: the step records of the source, with their explanations;
* ``/api/health``: the agents' health heard on the bus (``--live ENDPOINT``; null otherwise: the
  step records hold it, per step);
* ``/api/events``: server-sent events, one per step appended to a live run, and with the bus the
  agents' health (event ``health``) twice a second;
* ``/steps.csv``: the step table.

Sources: ``--run DIR`` (a run or compare folder, or a decision log: a finished run replayed),
``--study DIR`` (a Monte Carlo study: one run per model and case), ``--live LOG`` (the decision log
of a running ``voltzone supervise``, followed as it grows; one that does not exist yet is waited for)
or ``--live ENDPOINT`` (the bus of a running ``voltzone supervise``, joined with a read-only
``observer`` identity: its step records and the agents' health as they are heard,
:mod:`voltzone.orchestrator.observer`).
"""

from __future__ import annotations

import asyncio
import csv
import io
import json
import re
import socket
import time
from dataclasses import dataclass
from importlib.resources import files
from pathlib import Path
from typing import TYPE_CHECKING

import networkx as nx
import numpy as np

from voltzone.bus.transport import ENDPOINT
from voltzone.errors import InputError

if TYPE_CHECKING:
    from voltzone.orchestrator.observer import BusObserver

ASSETS = {"console.js": "text/javascript", "console.css": "text/css"}
POLL_S = 0.2
"""how often a live decision log (or the bus observer's records) is looked at (s)"""
HOST_PORT = re.compile(r"^(tcp|tls|udp|quic)/(\[[0-9A-Fa-f:.]+\]|[^\s:/\[\]]+):\d{1,5}$")
"""an endpoint the console can join"""
HEALTH_S = 0.5
"""how often the agents' health heard on the bus is pushed to the page (s)"""


@dataclass
class Source:
    """Where the console's steps come from: named runs; for a live log the file followed, for the bus
    its observer."""

    runs: dict[str, list[dict]]
    case: str
    live: Path | None = None
    observer: BusObserver | None = None
    grid: dict | None = None
    """what the page draws (:func:`grid_view`), where opening the source needed it already"""

    @property
    def live_name(self) -> str | None:
        """The run that grows, if any."""
        if self.observer is not None:
            return next(iter(self.runs))
        return self.live.name if self.live is not None else None

    def refresh(self) -> list[dict]:
        """The growing run's steps, read again (a replayed run's are fixed)."""
        if self.observer is not None:
            with self.observer.lock:
                records = list(self.observer.records)
        elif self.live is None or not self.live.exists():
            return self.runs.get(self.live.name, []) if self.live is not None else []
        else:
            from voltzone.orchestrator.decision_log import DecisionLog

            records = [e["record"] for e in DecisionLog(self.live, repair=False).entries]
        self.runs[self.live_name] = records
        return records

    def health(self) -> dict | None:
        """The agents' health as heard on the bus now (None: the records' own, per step)."""
        return self.observer.health() if self.observer is not None else None

    def close(self) -> None:
        if self.observer is not None:
            self.observer.close()
            self.observer.transport.close()


def open_source(run: str | None, study: str | None, live: str | None, case: str | None,
                bus: BusOptions | None = None) -> Source:
    """The console's source from exactly one of ``--run``, ``--study``, ``--live``; refused in one line."""
    from voltzone.orchestrator.explain import load_runs

    given = [(k, v) for k, v in (("--run", run), ("--study", study), ("--live", live)) if v]
    if len(given) != 1:
        raise InputError("console", "source", ", ".join(k for k, _ in given) or "none",
                         "give exactly one of --run DIR, --study DIR, --live LOG|ENDPOINT")
    option, path = given[0]
    if option == "--study":
        return _study_source(Path(path), case)
    if option == "--live" and ENDPOINT.match(path):
        return _bus_source(path, case or "south_norway16", bus or BusOptions())
    if option == "--live":
        p = Path(path)
        from voltzone.orchestrator.decision_log import is_decision_log

        if p.exists() and not (p.is_file() and is_decision_log(p)):  # one still to come is waited for
            raise InputError("--live", "live", path, "not a voltzone decision log (voltzone supervise --log)")
        src = Source({p.name: []}, case or "south_norway16", live=p)
        src.refresh()
        return src
    runs = load_runs(path)
    return Source(runs, case or _case_of(Path(path)) or "south_norway16")


@dataclass(frozen=True)
class BusOptions:
    """How ``--live ENDPOINT`` joins the bus."""

    zones: str = "3"
    """the run's zones (its agents' ids)"""
    pki: str | None = None
    """the deployment's PKI folder: mutual TLS, and only signed records count"""
    identity: str = "observer"
    """the console's identity there: an ``observer...`` one, which may read and publish nothing"""
    run_id: str | None = None
    """the run to follow (default: the first one heard)"""


def _bus_source(endpoint: str, case_name: str, opts: BusOptions) -> Source:
    """Follow a run on the bus as an observer; a non-observer identity is refused."""
    from voltzone.bus.pki import Credentials
    from voltzone.bus.transport import ZenohSettings, ZenohTransport
    from voltzone.orchestrator.observer import BusObserver

    if not HOST_PORT.match(endpoint):
        raise InputError("--live", "live", endpoint, "not a Zenoh endpoint such as tls/HOST:PORT")
    if bool(opts.pki) != endpoint.startswith("tls/"):
        raise InputError("--live", "live", endpoint, "with --pki the endpoint is tls/HOST:PORT" if opts.pki
                         else "a tls/ endpoint needs --pki DIR (the deployment's identities)")
    if opts.pki and not opts.identity.startswith("observer"):
        raise InputError("--identity", "identity", opts.identity,
                         "the console reads the bus with a read-only identity: observer...")
    creds = Credentials.load(opts.pki, opts.identity) if opts.pki else None
    grid = grid_view(case_name, opts.zones, strict=True)
    zone_ids = {b["zone"] for b in grid["buses"]} - {-1}
    transport = ZenohTransport(ZenohSettings(connect=(endpoint,), tls=creds.tls() if creds else None))
    observer = BusObserver(transport, zone_ids, opts.run_id, creds.keyring() if creds else None).start()
    return Source({f"bus {endpoint}": []}, case_name, observer=observer, grid=grid)


def _case_of(path: Path) -> str | None:
    for summary in [path / "summary.json", *sorted(path.glob("*/summary.json"))] if path.is_dir() else []:
        try:
            return json.loads(summary.read_text(encoding="utf-8")).get("case")
        except (OSError, ValueError):
            continue
    return None


def _study_source(path: Path, case: str | None) -> Source:
    from voltzone.orchestrator.study import load_results, stored_config

    cfg = stored_config(str(path), progress=False)
    runs = {f"{m} case {c['case']}": c["records"] for m, cases in load_results(path).items() for c in cases
            if "records" in c}
    if not runs:
        raise InputError("--study", "study", str(path), "holds no finished case yet")
    return Source(runs, case or cfg.case)


def grid_view(case_name: str, zones: str = "3", strict: bool = False) -> dict:
    """What the page draws: buses with positions (0..1), their zone and band, and the branches.  A
    zoning that cannot be made leaves every bus in zone -1, or with ``strict`` is refused (the
    zones of a run followed on the bus are its agents')."""
    from voltzone.control.placement import controlled_case
    from voltzone.grid.cases import load_case
    from voltzone.zones.model import zoning_for

    case, devices = controlled_case(load_case(case_name), None)
    net = case.network
    try:
        zoning = zoning_for(case, devices, zones)
        zone_of = {b: z.id for z in zoning.zones for b in z.buses}
    except InputError:
        if strict:
            raise
        zone_of = {}
    xy = _layout(case, net)
    return {"case": case.name, "buses": [
        {"id": b.id, "name": b.name, "x": xy[b.id][0], "y": xy[b.id][1], "zone": zone_of.get(b.id, -1),
         "vmin_kv": float(net.vmin_pu[i] * b.base_kv), "vmax_kv": float(net.vmax_pu[i] * b.base_kv),
         "bank": any(d.bus == b.id for d in devices.banks), "svc": any(s.bus == b.id for s in devices.svcs)}
        for i, b in enumerate(net.buses)],
        "branches": [[br.from_bus, br.to_bus] for br in net.in_service_branches]}


def _layout(case, net) -> dict[int, tuple[float, float]]:
    """Geographic (the case's ``geo`` latitude, longitude) where every bus has one, else a spring
    layout of the branches; scaled into the unit square."""
    geo = (case.data or {}).get("geo", {})
    if len(geo) == net.n_bus:
        pos = {k: (lon * np.cos(np.radians(60.0)), -lat) for k, (lat, lon) in geo.items()}
    else:
        g = nx.Graph()
        g.add_nodes_from(b.id for b in net.buses)
        g.add_edges_from((br.from_bus, br.to_bus) for br in net.in_service_branches)
        pos = {k: tuple(v) for k, v in nx.spring_layout(g, seed=0, iterations=60).items()}
    xs, ys = np.array([p[0] for p in pos.values()]), np.array([p[1] for p in pos.values()])
    span = max(xs.max() - xs.min(), ys.max() - ys.min(), 1e-9)
    return {k: (float((x - xs.min()) / span), float((y - ys.min()) / span)) for k, (x, y) in pos.items()}


def finite(obj):
    """``obj`` with every NaN or infinity as None: JSON a browser can parse (a collapsed step's
    violation is infinite, a failed step's objective NaN)."""
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [finite(v) for v in obj]
    return obj


def steps_csv(runs: dict[str, list[dict]]) -> str:
    out = io.StringIO()
    w = csv.writer(out)
    w.writerow(["run", "step", "status", "switches", "max_violation_kv", "grid_objective", "losses_mw", "seconds"])
    for name, records in runs.items():
        for r in records:
            w.writerow([name, r["step"] + 1, r["status"], r["switches"], r["max_violation_kv"], r.get("grid_objective"),
                        r.get("losses_mw"), r.get("seconds")])
    return out.getvalue()


def build_app(source: Source, zones: str = "3"):
    """The Starlette app of ``source``."""
    from starlette.applications import Starlette
    from starlette.responses import HTMLResponse, JSONResponse, Response, StreamingResponse
    from starlette.routing import Route

    assets = files("voltzone.orchestrator").joinpath("console_assets")
    grid = source.grid if source.grid is not None else grid_view(source.case, zones)

    async def index(request):
        return HTMLResponse(assets.joinpath("index.html").read_text(encoding="utf-8"))

    async def asset(request):
        name = request.path_params["name"]
        if name not in ASSETS:
            return Response("not found", status_code=404)
        return Response(assets.joinpath(name).read_text(encoding="utf-8"), media_type=ASSETS[name])

    async def api_grid(request):
        return JSONResponse(grid)

    async def api_steps(request):
        source.refresh()
        return JSONResponse(finite({"runs": source.runs, "live": source.live_name is not None,
                                    "bus": source.observer is not None}))

    async def api_health(request):
        return JSONResponse(finite(source.health()))

    async def events(request):
        """The live log's steps from index ``after`` on (the page has the ones before), as they come."""
        try:
            sent = max(0, int(request.query_params.get("after", "0")))
        except ValueError:
            return Response("after: expected a step count", status_code=400)

        async def stream():
            nonlocal sent
            beat = 0.0
            while not await request.is_disconnected():
                records = source.refresh() if source.live_name is not None else []
                for rec in records[sent:]:
                    yield f"data: {json.dumps(finite({'run': source.live_name, 'record': rec}))}\n\n"
                sent = max(sent, len(records))
                if source.observer is not None and time.monotonic() - beat >= HEALTH_S:
                    beat = time.monotonic()
                    yield f"event: health\ndata: {json.dumps(finite(source.health()))}\n\n"
                await asyncio.sleep(POLL_S)
        return StreamingResponse(stream(), media_type="text/event-stream")

    async def download(request):
        return Response(steps_csv(source.runs), media_type="text/csv",
                        headers={"Content-Disposition": "attachment; filename=steps.csv"})

    return Starlette(routes=[Route("/", index), Route("/assets/{name}", asset), Route("/api/grid", api_grid),
                             Route("/api/steps", api_steps), Route("/api/health", api_health),
                             Route("/api/events", events),
                             Route("/steps.csv", download)])


def check_port(host: str, port: int) -> None:
    """A port in use is a one-line error before the server starts."""
    with socket.socket() as s:
        try:
            s.bind((host, port))
        except OSError as exc:
            raise InputError("--port", "port", port, f"cannot listen on {host}:{port} ({exc.strerror})") from None


def serve(source: Source, host: str, port: int, zones: str = "3") -> int:
    """Serve ``source`` until interrupted; the port was checked (:func:`check_port`) before the
    source was opened, so that a busy port is refused before the bus is joined."""
    import uvicorn

    app = build_app(source, zones)
    print(f"voltzone console on http://{host}:{port}/ ({', '.join(source.runs) or 'waiting for steps'})", flush=True)
    try:
        uvicorn.run(app, host=host, port=port, log_level="warning")
    finally:
        source.close()
    return 0


__all__ = ["Source", "BusOptions", "open_source", "grid_view", "build_app", "serve", "steps_csv"]
