"""Every validation failure: a one-line message naming file, field and value, exit code 2."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from voltzone.grid.cases import builtin_path
from voltzone.orchestrator.cli import main

GOOD_M = (Path(__file__).parent / "data" / "matpower" / "case3.m").read_text()


def _run_cli(capsys, *argv: str) -> tuple[int, str]:
    code = main(list(argv))
    err = capsys.readouterr().err
    return code, err


def _mutate_m(tmp_path: Path, old: str, new: str) -> Path:
    assert old in GOOD_M
    p = tmp_path / "bad.m"
    p.write_text(GOOD_M.replace(old, new))
    return p


M_CASES = [
    # (old text, new text, expected fragment of the message: the file's line, the row as MATPOWER counts it)
    ("\t2\t3\t0.02\t0.10", "\t2\t9\t0.02\t0.10", ":22: mpc.branch(2,2)=9: unknown bus"),
    ("\t2\t1\t150\t40", "\t1\t1\t150\t40", ":9: mpc.bus(2,1)=1: duplicate bus id"),
    ("0.02\t0.10\t0.05", "0\t0\t0.05", ":22: mpc.branch(2,4)=0.0: zero impedance"),
    ("0.98\t0\t1\t-360", "-0.98\t0\t1\t-360", ":23: mpc.branch(3,9)=-0.98: negative tap ratio"),
    ("0.02\t0.10\t0.05", "NaN\t0.10\t0.05", ":22: mpc.branch(2,3)=nan: must be a finite number"),
    ("0.02\t0.10\t0.05", "Inf\t0.10\t0.05", ":22: mpc.branch(2,3)=inf: must be a finite number"),
    ("\t1\t3\t0\t0\t0\t0\t1\t1.02", "\t1\t1\t0\t0\t0\t0\t1\t1.02", "no reference bus"),
    ("\t2\t1\t150\t40", "\t2\t1\t1x50\t40", ":9: mpc.bus(2,:)="),  # a typo in bus row 2
    ("\t1\t2\t0.01\t0.08", "\t1\t9\t0.01\t0.08", ":21: mpc.branch(1,2)=9: unknown bus"),
    ("\t3\t80\t0\t100", "\t3\t80\tNaN\t100", ":16: mpc.gen(2,3)=nan"),  # gen rows count from 1
    ("\t3\t2\t50\t10", "\t3\t7\t50\t10", ":10: mpc.bus(3,2)=7: supported bus types"),
    ("\t50\t10\t0\t20", "\t50\t-inf\t0\t20", ":10: mpc.bus(3,4)=-inf"),  # a load: its bus's row
]


def test_rows_split_over_lines_and_semicolons_count_as_matpower_does(tmp_path: Path, capsys) -> None:
    """Two rows on one line, and a row whose ';' is on its own line: rows are counted, not pieces."""
    text = GOOD_M.replace("0.95;\n\t2\t1\t150\t40", "0.95; 2\t1\t150\t40").replace(
        "\t1\t3\t0.01\t0.09\t0.08\t0\t0\t0\t0.98\t0\t1\t-360\t360;",
        "\t1\t3\t0.01\t-0.09\t0.08\t0\t0\t0\t0.98\t0\t-1\t-360\t360\n;")
    path = tmp_path / "odd.m"
    path.write_text(text.replace("\t3\t2\t50\t10", "\t3\t7\t50\t10"))
    code, err = _run_cli(capsys, "pf", "--case", str(path))
    assert code == 2 and ":9: mpc.bus(3,2)=7" in err, err


@pytest.mark.parametrize(("old", "new", "fragment"), M_CASES)
def test_bad_matpower_file(tmp_path: Path, capsys, old: str, new: str, fragment: str) -> None:
    path = _mutate_m(tmp_path, old, new)
    code, err = _run_cli(capsys, "pf", "--case", str(path))
    assert code == 2
    assert err.count("\n") == 1, err
    assert str(path) in err and fragment in err


def test_bus_without_path_to_reference(tmp_path: Path, capsys) -> None:
    # take out both branches that reach bus 3 ... by pointing them elsewhere: 2-3 becomes 1-2, 1-3 out of service
    text = GOOD_M.replace("\t2\t3\t0.02\t0.10", "\t1\t2\t0.02\t0.10").replace("0.98\t0\t1\t-360", "0.98\t0\t0\t-360")
    path = tmp_path / "island.m"
    path.write_text(text)
    code, err = _run_cli(capsys, "pf", "--case", str(path))
    assert code == 2 and ":10: mpc.bus(3,1)=[3]" in err and "no path to the reference bus" in err


def _study_json(tmp_path: Path, mutate) -> Path:
    raw = json.loads(builtin_path("south_norway16").read_text())
    mutate(raw)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(raw))
    return path


JSON_CASES = [
    (lambda r: r["lines"][3].update(length_km=-5), "lines[3].length_km=-5.0: must be between 0 and 5000 km"),
    (lambda r: r["base"].update(v_kv=410000), "base.v_kv=410000.0: must be between 0.1 and 2000 kV"),
    (lambda r: r["lines"][0].update(to=99), "branch[1].to_bus=99: unknown bus"),
    (lambda r: r["buses"][1].update(id=1), "bus[1].id=1: duplicate bus id"),
    (lambda r: r["profiles_mw"]["light"][2].pop(), "profiles_mw.light[2]=15: expected 16 values"),
    (lambda r: r["profiles_mw"]["heavy"][0].__setitem__(0, "x"), "profiles_mw.heavy[0][0]='x'"),
    (lambda r: r["base"].pop("s_mva"), "base.s_mva=None: missing field"),
    (lambda r: r["slack"].update(reference_bus=42), "slack.reference_bus=42: unknown bus"),
]


@pytest.mark.parametrize(("mutate", "fragment"), JSON_CASES)
def test_bad_study_json(tmp_path: Path, capsys, mutate, fragment: str) -> None:
    path = _study_json(tmp_path, mutate)
    code, err = _run_cli(capsys, "pf", "--case", str(path))
    assert code == 2 and err.count("\n") == 1, err
    assert str(path) in err and fragment in err


def test_nan_in_json_profile(tmp_path: Path, capsys) -> None:
    path = tmp_path / "nan.json"
    raw = json.loads(builtin_path("south_norway16").read_text())
    raw["profiles_mw"]["light"][0][0] = float("nan")
    path.write_text(json.dumps(raw))  # json.dumps writes NaN, which Python's reader accepts
    code, err = _run_cli(capsys, "pf", "--case", str(path), "--profile", "light")
    assert code == 2 and "profiles_mw.light[0][0]=nan" in err


def test_not_json_and_missing_file(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "x.json"
    bad.write_text("{not json")
    code, err = _run_cli(capsys, "pf", "--case", str(bad))
    assert code == 2 and "not valid JSON" in err
    code, err = _run_cli(capsys, "pf", "--case", str(tmp_path / "missing.m"))
    assert code == 2 and "missing.m" in err


def test_bad_profile_and_step(capsys) -> None:
    code, err = _run_cli(capsys, "pf", "--case", "south_norway16", "--profile", "medium")
    assert code == 2 and "profile='medium': unknown profile" in err
    code, err = _run_cli(capsys, "pf", "--case", "south_norway16", "--profile", "light", "--step", "13")
    assert code == 2 and "step=13: must be between 1 and 12" in err


def test_console_script_exit_code_and_no_traceback(tmp_path: Path) -> None:
    path = _mutate_m(tmp_path, "0.02\t0.10\t0.05", "0\t0\t0.05")
    proc = subprocess.run(
        [sys.executable, "-m", "voltzone.orchestrator.cli", "pf", "--case", str(path)], capture_output=True, text=True
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and proc.stderr.count("\n") == 1
