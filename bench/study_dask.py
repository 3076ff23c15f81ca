"""The Monte Carlo study's throughput on 2 Dask workers against the local pool of 2 processes.

Run: .venv/bin/python bench/study_dask.py [--cases 6] [--steps 3] [--models centralized] [--rounds 2]

The same study (a fresh folder each time) alternately on the local process pool (``--jobs 2``) and
on a Dask ``LocalCluster`` of 2 single-threaded worker processes, ``--rounds`` times each; cases per
minute of each and their ratio.  Goal: Dask within 10 % of the local pool.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

from distributed import LocalCluster
from record import recorded

from voltzone.orchestrator.study import StudyConfig, run_study


def _rate(cfg: StudyConfig) -> float:
    t = time.perf_counter()
    done = run_study(cfg)
    assert done["failed"] == 0, done
    return done["ran"] / (time.perf_counter() - t) * 60.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=6)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--models", default="centralized")
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    base = {"cases": args.cases, "steps": args.steps, "models": tuple(args.models.split(",")), "progress": False}
    rates: dict[str, list[float]] = {"pool": [], "dask": []}
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        for _ in range(args.rounds):
            with tempfile.TemporaryDirectory() as tmp:
                rates["pool"].append(_rate(StudyConfig(**base, jobs=2, out=f"{tmp}/pool")))
                rates["dask"].append(_rate(StudyConfig(**base, scheduler=cluster.scheduler_address,
                                                       out=f"{tmp}/dask")))
    pool, dask = statistics.median(rates["pool"]), statistics.median(rates["dask"])
    print(f"{args.cases} cases x {args.steps} steps of {args.models}, median of {args.rounds}:")
    print(f"  local pool (2 processes): {pool:.1f} cases/min")
    print(f"  Dask (2 workers):         {dask:.1f} cases/min   ratio {dask / pool:.3f} (goal >= 0.90)")


if __name__ == "__main__":
    with recorded("study_dask"):
        main()
