"""``voltzone compare``: the side-by-side table and compare.json."""

from __future__ import annotations

import json
from pathlib import Path

from voltzone.orchestrator.cli import main


def test_compare_writes_records_per_method(tmp_path: Path, capsys) -> None:
    out = tmp_path / "cmp"
    code = main(["compare", "--profile", "light", "--steps", "1", "--methods", "centralized,independent,rule",
                 "--quiet", "--out", str(out)])
    assert code == 0
    text = capsys.readouterr().out
    assert "objective at the plant (sum)" in text and "messages per step" in text
    doc = json.loads((out / "compare.json").read_text())
    assert set(doc["methods"]) == {"centralized", "independent", "rule"}
    step = doc["methods"]["independent"]["steps"][0]
    for field in ("objective", "study_objective", "status", "seconds", "switches", "bank_steps", "svc_mvar",
                  "plant_v_kv", "max_violation_kv", "losses_mw", "rounds", "messages"):
        assert field in step
    assert step["rounds"] == 1 and step["messages"] == 3 + 1 + 0  # 3 decisions and the step message
    assert (out / "centralized" / "voltages.png").exists()


def test_compare_rejects_unknown_methods(capsys) -> None:
    assert main(["compare", "--methods", "centralized,telepathy", "--steps", "1", "--quiet"]) == 2
    assert "methods='telepathy'" in capsys.readouterr().err


def test_no_figures_writes_the_records_and_no_png(tmp_path: Path, capsys) -> None:
    """``--no-figures``: the same records (compare.json, per method steps.csv and summary.json), no PNG;
    ``run`` the same."""
    out = tmp_path / "cmp"
    assert main(["compare", "--profile", "light", "--steps", "1", "--methods", "rule", "--quiet", "--no-figures",
                 "--out", str(out)]) == 0
    assert "and figures" not in capsys.readouterr().out
    assert (out / "compare.json").exists() and (out / "rule" / "steps.csv").exists()
    assert (out / "rule" / "summary.json").exists() and not list(out.rglob("*.png"))
    run, drawn = tmp_path / "run", tmp_path / "drawn"
    assert main(["run", "--controller", "rule", "--steps", "1", "--quiet", "--no-figures", "--out", str(run)]) == 0
    assert main(["run", "--controller", "rule", "--steps", "1", "--quiet", "--out", str(drawn)]) == 0
    assert (run / "steps.csv").exists() and not list(run.glob("*.png"))
    assert sorted(p.name for p in run.iterdir()) == sorted(p.name for p in drawn.iterdir() if p.suffix != ".png")
    assert list(drawn.glob("*.png"))
