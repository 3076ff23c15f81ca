"""Bad options and bad device files: one-line errors, exit code 2, nothing written."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from voltzone.control.options import Weights
from voltzone.errors import InputError
from voltzone.orchestrator.cli import main


def _cli(capsys, *argv: str) -> tuple[int, str]:
    code = main(list(argv))
    return code, capsys.readouterr().err


def _device_file(tmp_path: Path, banks: list, svcs: list, suffix: str = ".json") -> Path:
    p = tmp_path / f"devices{suffix}"
    p.write_text(json.dumps({"s_base_mva": 100, "banks": banks, "svcs": svcs}))
    return p


BANK = {"bus": 3, "step_mvar": 100, "min_steps": -2, "max_steps": 3}


@pytest.mark.parametrize(
    ("bank", "svc", "fragment"),
    [
        ({**BANK, "min_steps": 4}, [], "banks[0].min_steps=4: larger than max_steps=3"),
        ({**BANK, "bus": 99}, [], "banks[0].bus=99: unknown bus"),
        ({**BANK, "step_mvar": -10}, [], "banks[0].step_mvar=-10.0: must be positive"),
        ({**BANK, "max_steps": "many"}, [], "banks[0].max_steps='many': expected an integer"),
        (BANK, [{"bus": 5, "min_mvar": 50, "max_mvar": -50}], "svcs[0].min_mvar=50.0: larger than max_mvar=-50.0"),
        (BANK, [{"bus": 5, "min_mvar": -50}], "svcs[0].max_mvar=None: missing field"),
    ],
)
def test_bad_device_file(tmp_path: Path, capsys, bank: dict, svc: list, fragment: str) -> None:
    path = _device_file(tmp_path, [bank], svc)
    out = tmp_path / "out"
    code, err = _cli(capsys, "run", "--devices", str(path), "--steps", "1", "--out", str(out), "--quiet")
    assert code == 2 and err.count("\n") == 1, err
    assert str(path) in err and fragment in err
    assert not out.exists()


def test_toml_device_file_is_accepted(tmp_path: Path, capsys) -> None:
    p = tmp_path / "devices.toml"
    p.write_text('s_base_mva = 100\n[[banks]]\nbus = 3\nstep_mvar = 100\nmin_steps = -2\nmax_steps = 3\n'
                 '[[svcs]]\nbus = 5\nmin_mvar = -100\nmax_mvar = 100\n')
    code = main(["run", "--profile", "light", "--devices", str(p), "--steps", "1", "--quiet"])
    assert code == 0


@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        (["--weights", "w_loss=-1"], "--weights: w_loss=-1.0: must be a finite number >= 0"),
        (["--weights", "w_bogus=1"], "--weights: w_bogus=1.0: unknown weight"),
        (["--weights", "w_loss"], "--weights: weights='w_loss': expected name=value"),
        (["--devices", "nonsense"], "--devices: devices='nonsense': unknown device set"),
        (["--profile", "winter"], "profile='winter': unknown profile"),
        (["--steps", "13"], "--steps: steps=13: must be between 1 and 12"),
    ],
)
def test_bad_run_options(capsys, argv: list[str], fragment: str) -> None:
    code, err = _cli(capsys, "run", *argv, "--quiet")
    assert code == 2 and err.count("\n") == 1 and fragment in err, err


@pytest.mark.parametrize("argv", [["--time-limit", "-5"], ["--steps", "0"], ["--solver", "cplex"]])
def test_argparse_level_errors_exit_2(capsys, argv: list[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["run", *argv])
    assert exc.value.code == 2
    assert capsys.readouterr().err.count("\n") == 1


def test_study_weights_reproduced_exactly() -> None:
    w = Weights.from_case({"objective_weights": {"w_v": 1e6, "w_switch": 0.1, "w_comp": 1e-3, "w_svc": 1.0}})
    study = w.with_overrides("w_loss=0,w_flat=0")
    assert (study.w_v, study.w_switch, study.w_comp, study.w_svc, study.w_loss, study.w_flat) == (
        1e6, 0.1, 1e-3, 1.0, 0.0, 0.0)
    with pytest.raises(InputError):
        w.with_overrides({"w_v": float("nan")})
