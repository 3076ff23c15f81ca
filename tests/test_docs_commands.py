"""Every ``voltzone ...`` line in the shell blocks of README.md and docs/*.md runs as written.

The lines of one file run in order in one fresh folder (later examples read what earlier ones
wrote), in this process through the command line's ``main`` (a line ending in ``&`` as a child
process in the background, which must end by itself once the lines after it are done).  Long runs
are capped: 1 step (2 for a fault campaign, whose faults act at step 2, and as many as a later
``explain`` line reads of a run), a study 1 step of 1 case in this process, of two models unless
it names its own, and the first fault spec.
The single placeholder, ``path/to/case.m``, stands for a small MATPOWER file of the test data.
"""

from __future__ import annotations

import re
import shlex
import signal
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

from voltzone.orchestrator.cli import build_parser, main

ROOT = Path(__file__).resolve().parent.parent
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
PLACEHOLDERS = {"path/to/case.m": str(ROOT / "tests" / "data" / "matpower" / "case3.m")}
STEPPED = {"run", "compare", "supervise", "faults", "demo"}


def shell_lines(path: Path) -> list[str]:
    """The ``voltzone`` lines of the ```sh blocks, continuations joined, comments dropped."""
    out, block, pending = [], False, ""
    for raw in path.read_text(encoding="utf-8").splitlines():
        if raw.startswith("```"):
            block = raw.strip() == "```sh"
            continue
        if not block:
            continue
        line = pending + raw.strip()
        if line.endswith("\\"):
            pending = line[:-1] + " "
            continue
        pending = ""
        line = re.sub(r"\s+#.*$", "", line)
        if line.startswith("voltzone "):
            out.append(line)
    return out


def _set(argv: list[str], option: str, cap) -> None:
    if option in argv:
        i = argv.index(option) + 1
        argv[i] = cap(argv[i])
    else:
        argv += [option, cap(None)]


def read_steps(lines: list[str]) -> dict[str, int]:
    """Output folder -> the latest step a line of the file reads from it (``explain DIR --step N``)."""
    out: dict[str, int] = {}
    for line in lines:
        argv = shlex.split(line.rstrip("&"))[1:]
        if argv[:1] == ["explain"] and "--step" in argv:
            out[argv[1]] = max(out.get(argv[1], 1), int(argv[argv.index("--step") + 1]))
    return out


def capped(line: str, read: dict[str, int] | None = None) -> tuple[list[str], bool]:
    """The argv to run for a documented line, and whether it runs in the background; ``read``: what
    later lines read of each output folder (:func:`read_steps`)."""
    background = line.endswith("&")
    argv = shlex.split(line.rstrip("&"))[1:]
    argv = [PLACEHOLDERS.get(a, a) for a in argv]
    command = argv[0]
    if command in STEPPED:
        out = argv[argv.index("--out") + 1] if "--out" in argv else None
        cap = 2 if command == "faults" else (read or {}).get(out, 1)  # a fault acts at step 2
        _set(argv, "--steps", lambda v: str(min(int(v or cap), cap)))
    if command == "faults" and "--inject" in argv:
        _set(argv, "--inject", lambda v: v.split(",")[0])
    if command == "study" and "--report-only" not in argv:
        _set(argv, "--cases", lambda v: "1")
        _set(argv, "--jobs", lambda v: "1")  # no worker processes to start for one case
        _set(argv, "--steps", lambda v: "1")
        if "--models" not in argv:  # the six default models of a case run in test_study.py
            argv += ["--models", "centralized,rule"]
    if command in STEPPED | {"study", "demo"} and "--quiet" not in argv and command not in ("faults",):
        argv.append("--quiet")
    return argv, background


def test_every_documented_file_has_commands():
    assert all(shell_lines(p) for p in DOCS if p.name in ("README.md", "failsafe.md", "decentralized.md"))


def meaning(argv: list[str]) -> str:
    """A command line as the parser reads it: the same for the same options in another order or
    spelled out at their defaults."""
    args = vars(build_parser().parse_args(argv))
    return repr(sorted((k, repr(v)) for k, v in args.items()))


def _start(argv: list[str], cwd: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "voltzone.orchestrator.entry", *argv], cwd=cwd,
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


RAN: dict[str, str] = {}
"""the lines run so far in this process, by what they ask for (:func:`meaning`): the file that ran each"""
SHARED = {"README.md", "failsafe.md"}
"""files that repeat each other's lines (README shows the operation commands of docs/failsafe.md):
one worker runs them, and a line that ran as written for one is not run again for the other"""


@pytest.mark.timeout(900)
@pytest.mark.parametrize("doc", [pytest.param(d, marks=[pytest.mark.xdist_group("docs-shared")] if d.name in SHARED
                                              else []) for d in DOCS], ids=lambda p: p.name)
def test_documented_commands_run_as_written(doc: Path, tmp_path: Path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    background: list[tuple[str, subprocess.Popen]] = []
    try:
        lines = shell_lines(doc)
        read = read_steps(lines)
        for line in lines:
            argv, in_background = capped(line, read)
            if in_background:
                background.append((line, _start(argv, tmp_path)))
                continue
            asked = meaning(argv)
            if RAN.get(asked, doc.name) != doc.name:  # the same command, run for another file
                continue
            RAN[asked] = doc.name
            with warnings.catch_warnings():
                warnings.simplefilter("error")  # e.g. a figure-layout warning fails the line
                code = main(argv)
            err = capsys.readouterr().err
            assert code == 0, f"{doc.name}: `{line}` -> exit {code}\n{err[-3000:]}"
        for line, proc in background:
            out, err = proc.communicate(timeout=300)
            assert proc.returncode == 0, f"{doc.name}: `{line}` -> exit {proc.returncode}\n{err[-3000:]}"
    finally:
        for _, proc in background:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                proc.wait(30)


def python_blocks(path: Path) -> list[str]:
    """The ```python blocks of a Markdown file."""
    return re.findall(r"^```python\n(.*?)^```", path.read_text(encoding="utf-8"), flags=re.S | re.M)


@pytest.mark.timeout(300)
def test_the_readme_api_example_runs_as_written(tmp_path, monkeypatch, capsys):
    blocks = python_blocks(ROOT / "README.md")
    assert blocks, "README.md has no python example"
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    for code in blocks:
        exec(compile(code, "README.md", "exec"), scope)  # noqa: S102 - the project's own documentation
    out = capsys.readouterr().out
    assert "objective at the plant" in out and "exchange" in out
    records = scope["records"]
    assert len(records) == 2 and all(r.plant_ok and r.stop_reason == "converged" for r in records)
    result = scope["result"]
    assert set(result.results) == {"centralized", "exchange"}
    assert all(len(m.records) == 2 for m in result.results.values())
    # the agents of the with block were stopped when it ended
    assert all(a.link.closed for a in scope["ctrl"].agents)


@pytest.mark.timeout(300)
@pytest.mark.parametrize("doc", [d for d in DOCS if d.name != "README.md" and python_blocks(d)], ids=lambda p: p.name)
def test_the_python_examples_of_the_docs_run(doc, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    for code in python_blocks(doc):
        exec(compile(code, doc.name, "exec"), {})  # noqa: S102 - the project's own documentation
    assert "optimal" in capsys.readouterr().out
