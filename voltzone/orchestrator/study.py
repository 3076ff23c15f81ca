"""Monte Carlo study: every model on many seeded random days, each finished case kept at once.

Layout of the study folder::

    DIR/study.json                   the configuration (a resumed study must match it)
    DIR/cases/<model>/case-0007.json one finished case: its step records, or its error
    DIR/report.md, kpis.json, *.png  written by :mod:`voltzone.orchestrator.report`

Cases run in worker processes (spawned, one model and case at a time), or on the workers of a
Dask distributed cluster (``--scheduler``).  Each result comes back to this process, which writes
its case file atomically, once: an interrupted study resumes with the missing cases only, a case
is never lost half-written or counted twice, and the workers need no shared filesystem (a case
given as a file travels with each task).  Dask re-runs the cases of a worker lost mid-study.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import tempfile
import time
import traceback
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, Executor, ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import asdict, dataclass, replace
from multiprocessing import active_children, get_context
from pathlib import Path

from voltzone import interrupts
from voltzone.agents.settings import COORDINATIONS, DEFAULT_MAX_ROUNDS
from voltzone.errors import InputError, VoltzoneError
from voltzone.grid.scenarios import MonteCarloRules, scenario
from voltzone.orchestrator.runs import CONTROLLERS, Prepared, RunConfig, prepare
from voltzone.outputs import atomic_file, claim_dir, mark_dir


@dataclass(frozen=True)
class ModelSpec:
    """What a study model runs: a controller or decentralized method, a device set, a scenario family."""

    method: str
    devices: str | None = None
    no_svc: bool = False
    family: str = "centralized"
    """``centralized``: the case's Monte Carlo bounds; ``variant``: lower / 2 and upper / 1.5 (section 5.5)"""


MODELS: dict[str, ModelSpec] = {
    "centralized": ModelSpec("centralized"),
    "centralized-nosvc": ModelSpec("centralized", no_svc=True),
    "variant": ModelSpec("centralized", devices="decentralized_variant", family="variant"),
    "exchange": ModelSpec("exchange"),
    "independent": ModelSpec("independent"),
    "relax-round": ModelSpec("relax-round"),
    "rule": ModelSpec("rule"),
    "none": ModelSpec("none"),
}
DEFAULT_MODELS = ("centralized", "centralized-nosvc", "variant", "exchange", "independent", "rule")


def parse_models(text: str) -> tuple[str, ...]:
    """``--models``: comma-separated model names, or ``all`` (every model of :data:`MODELS`)."""
    if text.strip() == "all":
        return tuple(MODELS)
    return tuple(m.strip() for m in text.split(",") if m.strip())


FAMILY_FACTORS = {"centralized": (1.0, 1.0), "variant": (2.0, 1.5)}


@dataclass(frozen=True)
class StudyConfig:
    case: str = "south_norway16"
    cases: int = 100
    steps: int = 12
    seed: int = 1
    models: tuple[str, ...] = DEFAULT_MODELS
    zones: int = 3
    jobs: int = 0
    """worker processes (0: one per core)"""
    out: str = "out/study"
    time_limit_s: float | None = None
    first_step_time_limit_s: float | None = None
    progress: bool = True
    scheduler: str | None = None
    """a Dask distributed scheduler (``tcp://HOST:PORT``) whose workers run the cases; None: a local
    process pool of ``jobs`` workers"""

    def identity(self) -> dict:
        """What must match for a study folder to be resumed."""
        return {"case": self.case, "steps": self.steps, "seed": self.seed, "zones": self.zones,
                "time_limit_s": self.time_limit_s, "first_step_time_limit_s": self.first_step_time_limit_s}


def check(cfg: StudyConfig) -> None:
    """Validate the configuration before anything runs or is written."""
    unknown = [m for m in cfg.models if m not in MODELS]
    if unknown or not cfg.models:
        raise InputError("--models", "models", ",".join(unknown) or "(none)", f"known: {', '.join(MODELS)}")
    if cfg.cases < 1:
        raise InputError("--cases", "cases", cfg.cases, "must be at least 1")
    if cfg.steps < 1:
        raise InputError("--steps", "steps", cfg.steps, "must be at least 1")
    if cfg.jobs < 0:
        raise InputError("--jobs", "jobs", cfg.jobs, "must be 0 (all cores) or more")
    if cfg.zones < 2:
        raise InputError("--zones", "zones", cfg.zones, "must be at least 2")
    claim_dir("--out", cfg.out, "study")


def prepare_model(cfg: StudyConfig, name: str) -> tuple[Prepared, MonteCarloRules]:
    spec = MODELS[name]
    controller = spec.method if spec.method in CONTROLLERS else "centralized"
    run = RunConfig(case=cfg.case, profile=None, controller=controller, devices=spec.devices, no_svc=spec.no_svc,
                    time_limit_s=cfg.time_limit_s, first_step_time_limit_s=cfg.first_step_time_limit_s,
                    progress=False)
    prep = prepare(run)
    if not prep.case.profiles:
        raise InputError(cfg.case, "profiles_mw", None, "a Monte Carlo study needs the case's load profiles")
    lo, hi = FAMILY_FACTORS[spec.family]
    rules = MonteCarloRules.from_profiles(prep.case.profiles, lo, hi, source=cfg.case)
    return prep, rules


def case_path(out: Path, model: str, index: int) -> Path:
    return out / "cases" / model / f"case-{index:04d}.json"


def solve_case(cfg: StudyConfig, model: str, index: int, case_file: tuple[str, str] | None = None) -> dict:
    """Run one model on one scenario; the case file's content (its step records, or its error).
    ``case_file`` (name, text): the grid file itself, for a worker that cannot read the client's."""
    from voltzone.orchestrator.compare import run_method, zoning_of

    t0 = time.perf_counter()
    result: dict = {"model": model, "case": index, "seed": cfg.seed, "steps": cfg.steps}
    with tempfile.TemporaryDirectory(prefix="voltzone-case-") as tmp:
        if case_file is not None:
            path = Path(tmp) / case_file[0]
            path.write_text(case_file[1], encoding="utf-8")
            cfg = replace(cfg, case=str(path))
        try:
            prep, rules = prepare_model(cfg, model)
            mw = scenario(rules, cfg.steps, cfg.seed, index)
            prep = replace(prep, injections=[prep.case.injections_of(row) for row in mw])
            spec = MODELS[model]
            run = RunConfig(case=cfg.case, profile=None, devices=spec.devices, no_svc=spec.no_svc, progress=False)
            zoning = zoning_of(prep, cfg.zones) if spec.method in COORDINATIONS else None
            records = run_method(spec.method, prep, zoning, "inprocess", run, DEFAULT_MAX_ROUNDS)
            result["records"] = [r.to_json() for r in records]
            result["scenario_mw"] = [[None if v != v else float(v) for v in row] for row in mw]
        except VoltzoneError as exc:
            result["error"] = str(exc)
        except Exception as exc:  # a case that fails must not stop the study; keep the trace for the record
            result["error"] = f"{type(exc).__name__}: {exc}"
            result["trace"] = traceback.format_exc(limit=6)
    result["seconds"] = time.perf_counter() - t0
    result["ran_on"] = {"host": socket.gethostname(), "pid": os.getpid(), "finished_unix_s": time.time()}
    return result


def write_case(out: str | Path, result: dict) -> dict:
    """Write a case file atomically (by the client, wherever the case ran); its short status."""
    with atomic_file(case_path(Path(out), result["model"], result["case"])) as fh:
        json.dump(result, fh)
    return {"model": result["model"], "case": result["case"], "error": result.get("error"),
            "seconds": result["seconds"]}


def run_case(cfg: StudyConfig, model: str, index: int) -> dict:
    """Run one model on one scenario here and write its case file; its short status."""
    return write_case(cfg.out, solve_case(cfg, model, index))


def _worker_init() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    interrupts.install()  # a Ctrl-C stops the case unwritten, never recorded as finished


def pending(cfg: StudyConfig) -> list[tuple[str, int]]:
    out = Path(cfg.out)
    return [(m, i) for m in cfg.models for i in range(cfg.cases) if not case_path(out, m, i).exists()]


def open_study(cfg: StudyConfig) -> None:
    """Create the study folder or check that an existing one holds the same study."""
    out = Path(cfg.out)  # claimed by check(), which run_study calls first
    meta = out / "study.json"
    if meta.exists():
        try:
            old = json.loads(meta.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise InputError(str(meta), "study.json", None, f"unreadable ({exc})") from exc
        for k, v in cfg.identity().items():
            if old.get(k) != v:
                raise InputError(str(meta), k, old.get(k), f"this folder holds another study (requested {k}={v}); "
                                 "use another --out")
    mark_dir(out, "study")
    with atomic_file(meta) as fh:
        json.dump({**cfg.identity(), "cases": cfg.cases, "models": list(cfg.models)}, fh, indent=1)


def stored_config(out: str, progress: bool = True) -> StudyConfig:
    """The configuration of the study in folder ``out``, as its ``study.json`` records it."""
    meta = Path(out) / "study.json"
    try:
        doc = json.loads(meta.read_text(encoding="utf-8"))
        return StudyConfig(case=doc["case"], cases=int(doc["cases"]), steps=int(doc["steps"]), seed=int(doc["seed"]),
                           models=tuple(doc["models"]), zones=int(doc["zones"]), out=str(out),
                           time_limit_s=doc.get("time_limit_s"),
                           first_step_time_limit_s=doc.get("first_step_time_limit_s"), progress=progress)
    except FileNotFoundError:
        raise InputError("--out", "out", str(out), "holds no study (no study.json) to report on") from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(str(meta), "study.json", None, f"unreadable ({exc})") from None


class StudyProgress:
    """Cases done / total, failures, elapsed and ETA on stderr."""

    def __init__(self, total: int, enabled: bool) -> None:
        self.total, self.enabled, self.done, self.failed = total, enabled, 0, 0
        self.t0 = time.perf_counter()
        self.tty = sys.stderr.isatty()

    def update(self, last: dict) -> None:
        self.done += 1
        self.failed += last["error"] is not None
        if not self.enabled:
            return
        el = time.perf_counter() - self.t0
        eta = el / self.done * (self.total - self.done)
        width = 24
        bar = "#" * int(width * self.done / self.total)
        line = (f"study [{bar:<{width}}] {self.done}/{self.total} cases  failed {self.failed}  "
                f"last {last['model']}#{last['case']} {last['seconds']:.1f} s  elapsed {el:.0f} s  ETA {eta:.0f} s")
        sys.stderr.write(("\r" + line.ljust(110) + ("\n" if self.done == self.total else "")) if self.tty
                         else line + "\n")
        sys.stderr.flush()


def run_study(cfg: StudyConfig) -> dict:
    """Run every missing (model, case); returns counts.  Cases already on disk are kept."""
    check(cfg)
    for m in dict.fromkeys(cfg.models):  # fail fast on bad input, before any worker starts
        prepare_model(cfg, m)
    t0 = time.perf_counter()
    failed, jobs = 0, cfg.jobs or os.cpu_count() or 1
    if cfg.scheduler is None and jobs == 1:
        open_study(cfg)
        todo = pending(cfg)
        bar = StudyProgress(len(todo), cfg.progress)
        for m, i in todo:
            last = run_case(cfg, m, i)
            failed += last["error"] is not None
            bar.update(last)
    else:
        with _executor(cfg, jobs) as (pool, jobs):  # a scheduler is reached before the folder is written
            open_study(cfg)
            todo = pending(cfg)
            failed = _run_pool(cfg, todo, pool) if todo else 0
    return {"ran": len(todo), "failed": failed, "seconds": time.perf_counter() - t0, "jobs": jobs,
            "config": asdict(cfg)}


@contextmanager
def _executor(cfg: StudyConfig, jobs: int) -> Iterator[tuple[Executor, int]]:
    """The local process pool, or (``cfg.scheduler``) a Dask cluster's executor; and its workers."""
    if cfg.scheduler is None:
        pool = ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn"), initializer=_worker_init)
        try:
            yield pool, jobs
        except BaseException:  # Ctrl-C: cases under way are dropped unwritten, resume re-runs them
            pool.shutdown(wait=False, cancel_futures=True)
            for child in active_children():
                child.terminate()
            raise
        pool.shutdown()
        return
    from voltzone.orchestrator.cluster import dask_executor

    with dask_executor(cfg.scheduler) as (pool, workers):
        yield pool, workers


def _run_pool(cfg: StudyConfig, todo: list[tuple[str, int]], pool: Executor) -> int:
    """Submit every case, write each result as it comes back (once: a case re-run after a lost
    worker is not counted twice); the failed cases."""
    case_file = _case_file(cfg) if cfg.scheduler else None
    bar = StudyProgress(len(todo), cfg.progress)
    futures = {pool.submit(solve_case, cfg, m, i, case_file): (m, i) for m, i in todo}
    written: set[tuple[str, int]] = set()
    failed = 0
    pending_ = set(futures)
    while pending_:
        done, pending_ = wait(pending_, return_when=FIRST_COMPLETED)
        for f in done:
            if futures[f] in written:
                continue
            written.add(futures[f])
            last = write_case(cfg.out, f.result())
            failed += last["error"] is not None
            bar.update(last)
    return failed


def _case_file(cfg: StudyConfig) -> tuple[str, str] | None:
    """A case given as a file travels with each task (the workers need not share the client's files)."""
    path = Path(cfg.case)
    if not path.is_file():
        return None
    return path.name, path.read_text(encoding="utf-8")


def load_results(out: str | Path, models: tuple[str, ...] | None = None,
                 limit: int | None = None) -> dict[str, list[dict]]:
    """The case files of a study folder, per model, in case order (the first ``limit`` of each)."""
    root = Path(out) / "cases"
    found: dict[str, list[dict]] = {}
    if not root.is_dir():
        return found
    names = list(models) if models is not None else sorted(p.name for p in root.iterdir() if p.is_dir())
    for name in names:
        d = root / name
        if not d.is_dir():
            continue
        cases = []
        for f in sorted(d.glob("case-*.json")):
            if limit is not None and int(f.stem.split("-")[1]) >= limit:
                continue
            try:
                cases.append(json.loads(f.read_text()))
            except (OSError, json.JSONDecodeError) as exc:
                raise InputError(str(f), "case file", None, f"unreadable ({exc})") from exc
        found[d.name] = cases
    return found


__all__ = ["parse_models", "stored_config", "StudyConfig", "ModelSpec", "MODELS", "run_study", "run_case",
           "solve_case", "write_case", "load_results", "pending"]
