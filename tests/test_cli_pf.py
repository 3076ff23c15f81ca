"""``voltzone pf`` and ``voltzone cases``."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from voltzone.grid.cases import load_case
from voltzone.grid.powerflow import run_pf
from voltzone.orchestrator.cli import main


def test_pf_csv_columns_and_values(tmp_path: Path, capsys) -> None:
    out = tmp_path / "sub" / "buses.csv"
    assert main(["pf", "--case", "south_norway16", "--profile", "light", "--step", "3", "--csv", str(out)]) == 0
    text = capsys.readouterr().out
    assert "total losses" in text and "Vest Agder" in text
    rows = list(csv.DictReader(out.open()))
    assert list(rows[0]) == ["bus", "name", "vm_pu", "v_kv", "va_deg", "p_mw", "q_mvar"]
    case = load_case("south_norway16")
    ref = run_pf(case.network, *case.injections("light", 2))
    assert np.allclose([float(r["v_kv"]) for r in rows], ref.v_kv, rtol=1e-7)
    assert np.allclose([float(r["vm_pu"]) * 410 for r in rows], [float(r["v_kv"]) for r in rows], rtol=1e-7)


def test_failed_pf_leaves_no_csv(tmp_path: Path, capsys) -> None:
    """The heavy day without any compensation has no power-flow solution: no file is half written."""
    out = tmp_path / "buses.csv"
    code = main(["pf", "--case", "south_norway16", "--profile", "heavy", "--step", "5", "--csv", str(out)])
    assert code == 2 and not out.exists()
    assert "did not converge" in capsys.readouterr().err


def test_cases_lists_provenance(capsys) -> None:
    assert main(["cases"]) == 0
    out = capsys.readouterr().out
    for name in ("south_norway16", "case14", "case118", "case300"):
        assert name in out
    assert "RECONSTRUCTED" in out
