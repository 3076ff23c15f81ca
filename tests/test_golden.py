"""The decisions of whole runs, step for step, against stored golden results (tests/data/golden)."""

from __future__ import annotations

import json

import golden
import pytest


@pytest.mark.timeout(300)
@pytest.mark.parametrize("folder", [pytest.param(f, marks=[pytest.mark.xdist_group(golden.SHARED)] if f == golden.HEAVY
                                                 else []) for f in golden.folders()], ids=lambda f: f.name)
def test_decisions_match_the_golden_results(folder):
    expected = json.loads((folder / "expected.json").read_text())
    reasons: dict = {}
    got = golden.run(folder, reasons)
    diffs = golden.differences(expected, got, golden.tolerances(folder))
    assert not diffs, f"{len(diffs)} departures, first: " + "; ".join(diffs[:8]) + f"; stop reasons: {reasons}"


def test_the_comparison_sees_a_changed_bank_and_a_moved_svc():
    folder = golden.folders()[0]
    expected = json.loads((folder / "expected.json").read_text())
    got = json.loads(json.dumps(expected))
    method = next(iter(got))
    step = got[method][0]
    bus = next(iter(step["bank_steps"]))
    step["bank_steps"][bus] += 1
    svc = next(iter(step["svc_mvar"]))
    step["svc_mvar"][svc] += 1.0
    diffs = golden.differences(expected, got, golden.tolerances(folder))
    assert len(diffs) == 2 and "bank_steps" in diffs[0] and "SVC" in diffs[1]
