"""Output paths and Ctrl-C: voltzone never deletes what it did not write, checks every output path
before any work, and never records an interrupted run as a result."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from voltzone.orchestrator import cli
from voltzone.orchestrator.cli import main
from voltzone.outputs import MARKER

OUT_COMMANDS = [
    ["run", "--steps", "1", "--controller", "none"],
    ["compare", "--steps", "1", "--methods", "none"],
    ["zones"],
    ["faults", "--steps", "1"],
    ["study", "--cases", "1", "--steps", "1", "--models", "none", "--jobs", "1"],
    ["demo"],
]


@pytest.fixture
def no_work(monkeypatch):
    """Any computing fails the test: refusals must come before it."""

    def forbidden(*args, **kwargs):
        raise AssertionError("work started before the output path was checked")

    for name in ("prepare", "load_case", "run_pf"):
        monkeypatch.setattr(cli, name, forbidden)
    monkeypatch.setattr("voltzone.orchestrator.study.prepare_model", forbidden)


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("voltzone: error: ")
    return err[0]


@pytest.mark.parametrize("argv", OUT_COMMANDS, ids=lambda a: a[0])
def test_a_folder_voltzone_did_not_write_is_refused_untouched(argv, tmp_path, monkeypatch, capsys, no_work):
    monkeypatch.chdir(tmp_path)
    mine = tmp_path / "mydir"
    mine.mkdir()
    (mine / "thesis.tex").write_text("\\chapter{mine}")
    notes = tmp_path / "notes.txt"
    notes.write_text("notes")
    for target in ("mydir", "notes.txt", ".", "/dev/null"):
        assert main([*argv, "--out", target]) == 2
        line = _one_line_error(capsys)
        assert target in line
    assert (mine / "thesis.tex").read_text() == "\\chapter{mine}" and notes.read_text() == "notes"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mydir", "notes.txt"]
    assert Path("/dev/null").is_char_device()


@pytest.mark.parametrize("argv", OUT_COMMANDS, ids=lambda a: a[0])
def test_an_unwritable_output_is_refused_before_any_work(argv, capsys, no_work):
    assert main([*argv, "--out", "/proc/voltzone-x"]) == 2
    assert "/proc/voltzone-x" in _one_line_error(capsys)


@pytest.mark.parametrize("argv, bad", [
    (["pf", "--csv", "/proc/x/b.csv"], "/proc/x/b.csv"),
    (["devices", "--out", "/proc/x.json"], "/proc/x.json"),
    (["supervise", "--log", "/proc/x.jsonl"], "/proc/x.jsonl"),
])
def test_unwritable_files_are_refused_before_any_work(argv, bad, capsys, no_work, monkeypatch):
    monkeypatch.setattr("voltzone.orchestrator.supervisor.supervised_run", lambda *a: pytest.fail("ran"))
    assert main(argv) == 2
    assert bad in _one_line_error(capsys)


@pytest.mark.parametrize("option", [["pf", "--csv"], ["devices", "--out"], ["supervise", "--log"]],
                         ids=lambda a: a[0])
def test_a_file_voltzone_did_not_write_is_refused_untouched(option, tmp_path, capsys, no_work):
    theirs = tmp_path / ("notes.json" if option[0] == "devices" else "notes.csv")
    theirs.write_text('{"my": "data"}')
    assert main([*option, str(theirs)]) == 2
    assert "is not a voltzone" in _one_line_error(capsys)
    assert main([*option, str(tmp_path)]) == 2  # a folder
    _one_line_error(capsys)
    assert theirs.read_text() == '{"my": "data"}'


def test_an_earlier_output_of_the_same_kind_is_replaced_and_its_files_keep_normal_modes(tmp_path, capsys):
    out = tmp_path / "r"
    assert main(["run", "--steps", "1", "--controller", "none", "--quiet", "--out", str(out)]) == 0
    assert json.loads((out / MARKER).read_text())["kind"] == "run"
    first = json.loads((out / "summary.json").read_text())["controller"]
    assert main(["run", "--steps", "1", "--controller", "rule", "--quiet", "--out", str(out)]) == 0
    assert first == "none" and json.loads((out / "summary.json").read_text())["controller"] == "rule"
    assert [p.name for p in tmp_path.iterdir()] == ["r"]  # no leftovers beside it
    mask = os.umask(0)
    os.umask(mask)
    assert (out.stat().st_mode & 0o777) == 0o777 & ~mask
    assert ((out / "steps.csv").stat().st_mode & 0o777) == 0o666 & ~mask
    capsys.readouterr()
    assert main(["zones", "--out", str(out)]) == 2  # a run folder is not a zones folder
    assert "run output, not a zones one" in _one_line_error(capsys)


def _voltzone(argv: list[str], cwd: Path) -> subprocess.Popen:
    """The console entry point in a child process that handles SIGINT (even under a shell that ignores it)."""
    return subprocess.Popen([sys.executable, "-m", "voltzone.orchestrator.entry", *argv], cwd=cwd,
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def _interrupt_after(proc: subprocess.Popen, marker: str, delay_s: float = 0.3) -> tuple[str, str]:
    """SIGINT ``delay_s`` after ``marker`` appears on stderr ('' : after start); returns stdout, stderr."""
    seen = ""
    try:
        while marker not in seen and proc.poll() is None:
            seen += proc.stderr.read(1)
        assert proc.poll() is None, f"finished before {marker!r}: {seen}"
        time.sleep(delay_s)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return out, seen + err


@pytest.mark.timeout(300)
@pytest.mark.parametrize("argv", [["run", "--profile", "heavy"], ["compare", "--methods", "exchange,rule"]],
                         ids=lambda a: a[0])
def test_ctrl_c_during_a_solve_exits_130_and_writes_nothing(argv, tmp_path):
    proc = _voltzone([*argv, "--out", "D"], tmp_path)
    _, err = _interrupt_after(proc, "step 1/")
    assert proc.returncode == 130, err
    assert "voltzone: interrupted" in err and "Traceback" not in err
    assert not (tmp_path / "D").exists()


def test_an_error_after_ctrl_c_is_the_interrupt_not_a_traceback(tmp_path, monkeypatch, capsys):
    """A Ctrl-C raised inside a native callback surfaces as another error (casadi: SystemError)."""
    import threading

    from voltzone import interrupts

    monkeypatch.setattr(interrupts, "_requested", threading.Event())

    def ctrl_c_inside_casadi(*args, **kwargs):
        interrupts._requested.set()
        raise SystemError("<function DM.__array__> returned a result with an exception set")

    monkeypatch.setattr(cli, "prepare", ctrl_c_inside_casadi)
    assert main(["run", "--steps", "1", "--out", str(tmp_path / "D")]) == 130
    assert capsys.readouterr().err.strip() == "voltzone: interrupted"
    assert not (tmp_path / "D").exists()


def test_an_error_without_ctrl_c_still_raises(tmp_path, monkeypatch):
    import threading

    from voltzone import interrupts

    monkeypatch.setattr(interrupts, "_requested", threading.Event())
    monkeypatch.setattr(cli, "prepare", lambda *a, **k: (_ for _ in ()).throw(SystemError("a real defect")))
    with pytest.raises(SystemError, match="a real defect"):
        main(["run", "--steps", "1", "--out", str(tmp_path / "D")])


@pytest.mark.timeout(120)
def test_ctrl_c_while_starting_up_prints_no_traceback(tmp_path):
    proc = _voltzone(["run", "--out", "D"], tmp_path)
    _, err = _interrupt_after(proc, "", delay_s=0.4)  # the heavy imports take seconds
    assert proc.returncode == 130, err
    assert err.strip() == "voltzone: interrupted"


@pytest.mark.timeout(300)
def test_an_interrupted_study_case_is_not_saved_and_resume_runs_it(tmp_path):
    argv = ["study", "--cases", "3", "--steps", "2", "--models", "centralized", "--jobs", "1", "--out", "S"]
    proc = _voltzone(argv, tmp_path)
    _, err = _interrupt_after(proc, "1/3 cases", delay_s=0.5)
    assert proc.returncode == 130, err
    saved = sorted(p.name for p in (tmp_path / "S" / "cases" / "centralized").iterdir())
    assert saved == ["case-0000.json"]  # the case under way when Ctrl-C came is not there
    assert all(r["status"] != "interrupted" for r in
               json.loads((tmp_path / "S/cases/centralized/case-0000.json").read_text())["records"])
    again = subprocess.run([sys.executable, "-m", "voltzone.orchestrator.entry", *argv, "--quiet"], cwd=tmp_path,
                           capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    assert again.stdout.startswith("ran 2 cases (0 failed)")


def test_a_large_grid_says_that_it_builds_its_model_before_step_one(tmp_path, monkeypatch, capsys):
    """From LARGE_GRID_BUSES on, the progress display opens with the build (minutes on case9241pegase,
    silent before); below it and with --quiet nothing is added.  The threshold lowered to case14's size."""
    from voltzone.orchestrator import runs

    argv = ["run", "--case", "case14", "--controller", "relax-round", "--steps", "1"]
    assert main([*argv, "--out", str(tmp_path / "small")]) == 0
    assert "building the model" not in capsys.readouterr().err
    monkeypatch.setattr(runs, "LARGE_GRID_BUSES", 14)
    assert main([*argv, "--out", str(tmp_path / "large")]) == 0
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith("relax-round: building the model of case14 (14 buses, ") and err[0].endswith(" ...")
    assert err[1].startswith("relax-round: model built in ") and "step 1/1" in err[2]
    assert main([*argv, "--quiet", "--out", str(tmp_path / "quiet")]) == 0
    assert "building the model" not in capsys.readouterr().err


def test_a_ctrl_c_inside_a_finaliser_is_remembered_and_not_reported():
    """Python cannot raise out of a finaliser or weak-reference callback (the import system's module
    locks use one): the interrupt is kept for the next check, with no "Exception ignored" report."""
    code = ("import signal, sys\nfrom voltzone import interrupts\ninterrupts.install()\n"
            "class Finalised:\n    def __del__(self):\n        signal.raise_signal(signal.SIGINT)\n"
            "Finalised()\nprint(interrupts.requested())\n"
            "try:\n    interrupts.check()\nexcept KeyboardInterrupt:\n    print('raised')\n"
            "class Broken:\n    def __del__(self):\n        raise ValueError('a real defect')\nBroken()\n")
    # Ctrl-C as a terminal delivers it: a test worker may run with SIGINT ignored, which children inherit
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                          preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    assert done.stdout.split() == ["True", "raised"], done.stderr
    assert "KeyboardInterrupt" not in done.stderr and "a real defect" in done.stderr  # others still reported
