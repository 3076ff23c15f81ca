"""The Monte Carlo study on a Dask distributed cluster: the same case files as the local pool,
written by the client; a worker killed mid-study loses no case and counts none twice; bad
scheduler addresses in one line.  Scheduler and workers stay on 127.0.0.1."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from voltzone.bus.transport import free_loopback_port
from voltzone.orchestrator.cli import main
from voltzone.orchestrator.study import StudyConfig, load_results, run_study

distributed = pytest.importorskip("distributed", reason="the Dask distributed package is not installed")


def _decisions(out: Path) -> dict:
    return {(m, c["case"]): [r["bank_steps"] for r in c["records"]] for m, cs in load_results(out).items() for c in cs}


def test_a_study_on_a_local_dask_cluster_writes_the_local_pools_case_files(tmp_path) -> None:
    small = {"cases": 2, "steps": 2, "models": ("rule", "relax-round"), "progress": False}
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cl:
        done = run_study(StudyConfig(**small, out=str(tmp_path / "dask"), scheduler=cl.scheduler_address))
    assert done["ran"] == 4 and done["failed"] == 0 and done["jobs"] == 2
    run_study(StudyConfig(**small, out=str(tmp_path / "pool"), jobs=2))
    dask_runs, pool_runs = _decisions(tmp_path / "dask"), _decisions(tmp_path / "pool")
    assert dask_runs == pool_runs and len(dask_runs) == 4
    pids = {c["ran_on"]["pid"] for cs in load_results(tmp_path / "dask").values() for c in cs}
    assert os.getpid() not in pids  # the cases ran on the workers, the client wrote them


def _spawn(*argv: str) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-m", *argv], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env=env)


def test_a_worker_killed_mid_study_has_its_case_run_again_and_none_counted_twice(tmp_path) -> None:
    port = free_loopback_port()
    address = f"tcp://127.0.0.1:{port}"
    procs = [_spawn("distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", str(port),
                    "--dashboard-address", ":0")]
    try:
        procs += [_spawn("distributed.cli.dask_worker", address, "--nthreads", "1", "--nworkers", "1",
                         "--no-nanny", "--host", "127.0.0.1") for _ in range(2)]
        out = tmp_path / "s"
        study = subprocess.Popen([sys.executable, "-m", "voltzone.orchestrator.cli", "study", "--cases", "4",
                                  "--steps", "12", "--models", "rule", "--scheduler", address, "--quiet",
                                  "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        procs.append(study)
        cases = out / "cases" / "rule"
        deadline = time.monotonic() + 300
        while not (cases.is_dir() and any(cases.glob("case-*.json"))) and time.monotonic() < deadline:
            assert study.poll() is None, study.stderr.read()
            time.sleep(0.1)
        first = json.loads(next(cases.glob("case-*.json")).read_text())
        killed = next(p for p in procs[1:3] if p.pid != first["ran_on"]["pid"])
        time.sleep(0.3 * first["seconds"])  # the other worker is into a case now (the cases take alike)
        killed_at = time.time()
        os.kill(killed.pid, signal.SIGKILL)
        assert study.wait(timeout=600) == 0, study.stderr.read()
        assert "ran 4 cases (0 failed)" in study.stdout.read()
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    files = sorted(cases.glob("case-*.json"))
    assert [f.name for f in files] == [f"case-{i:04d}.json" for i in range(4)]
    ran_on = [json.loads(f.read_text())["ran_on"] for f in files]
    # what the killed worker is credited with, it finished before it died; its case under way ran again
    assert all(r["finished_unix_s"] < killed_at for r in ran_on if r["pid"] == killed.pid)
    assert any(r["finished_unix_s"] > killed_at for r in ran_on if r["pid"] != killed.pid)
    assert all("records" in json.loads(f.read_text()) for f in files)


@pytest.mark.parametrize("address, said", [("localhost:8786", "a Dask scheduler address"),
                                            ("tcp://127.0.0.1:1", "cannot reach the Dask scheduler")])
def test_a_bad_scheduler_is_one_line_and_exit_code_2(tmp_path, capsys, monkeypatch, address, said) -> None:
    from voltzone.orchestrator import cluster

    monkeypatch.setattr(cluster, "CONNECT_TIMEOUT_S", 1.0)
    out = tmp_path / "s"
    assert main(["study", "--cases", "1", "--steps", "1", "--models", "rule", "--scheduler", address,
                 "--quiet", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and said in err[0], err
    assert not (out / "cases").exists()
