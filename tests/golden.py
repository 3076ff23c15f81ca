"""Golden per-step results: case folders under tests/data/golden/<name>/.

Each folder holds ``case.json`` (the ``voltzone compare`` arguments and the tolerances) and
``expected.json`` (per method and step: status, bank steps, SVC set points in MVAr, the plant's
objective and its largest band violation in kV).  ``python tests/golden.py [NAME ...]`` rewrites
``expected.json`` from a fresh run; do so only for a change that is meant to alter decisions, and
say so in the commit.
"""

from __future__ import annotations

import functools
import json
import math
import sys
import tempfile
from pathlib import Path
from types import SimpleNamespace

ROOT = Path(__file__).parent / "data" / "golden"
HEAVY = ROOT / "south_norway16_heavy"
SHARED = "south_norway16_heavy_golden"
"""the xdist group of the tests that read :data:`HEAVY`'s run: one worker runs it once"""


def folders() -> list[Path]:
    return sorted(p for p in ROOT.iterdir() if (p / "case.json").exists())


@functools.cache
def compare_doc(folder: Path) -> dict:
    """The folder's ``voltzone compare`` (records only, no figures): its compare.json, run once per
    process (tests/test_centralized_study_case.py reads the heavy day's centralized records too)."""
    from voltzone.orchestrator.cli import main

    spec = json.loads((folder / "case.json").read_text())
    with tempfile.TemporaryDirectory(prefix="voltzone-golden-") as tmp:
        out = Path(tmp) / "out"
        code = main(["compare", *spec["argv"], "--quiet", "--no-figures", "--out", str(out)])
        if code != 0:
            raise RuntimeError(f"{folder.name}: voltzone compare exited {code}")
        return json.loads((out / "compare.json").read_text())


def records(doc: dict, method: str) -> list[SimpleNamespace]:
    """A method's step records of a compare.json, their bus-keyed fields keyed by int as in a run."""
    out = []
    for step in doc["methods"][method]["steps"]:
        r = dict(step)
        for name in ("bank_steps", "svc_mvar", "plant_v_kv"):
            r[name] = {int(k): v for k, v in step[name].items()}
        out.append(SimpleNamespace(**r))
    return out


def run(folder: Path, reasons: dict | None = None) -> dict:
    """Run the folder's compare and return its per-method, per-step decisions (and, into ``reasons``,
    each step's stop reason, rounds and missing zones per method: a failure names them)."""
    doc = compare_doc(folder)
    if reasons is not None:
        reasons.update({m: [_health(s) for s in res["steps"]] for m, res in doc["methods"].items()})
    return {m: [_decision(s) for s in res["steps"]] for m, res in doc["methods"].items()}


def _health(step: dict) -> str:
    """A step's stop reason, rounds, and what of the exchange was not whole (silent, missing or
    fallback zones, rejected messages): what a departure over Zenoh points back to."""
    extra = step.get("extra") or {}
    text = f"{step['stop_reason']}/{step.get('rounds')}"
    for name in ("silent_zones", "missing_zones", "fallback_zones"):
        if extra.get(name):
            text += f" {name.split('_')[0]} {extra[name]}"
    if extra.get("rejected"):
        text += f" rejected {extra['rejected']}"
    return text


def _decision(step: dict) -> dict:
    return {"step": step["step"], "status": step["status"], "bank_steps": step["bank_steps"],
            "svc_mvar": {k: round(v, 4) for k, v in step["svc_mvar"].items()},
            "grid_objective": None if step["grid_objective"] is None else round(step["grid_objective"], 6),
            "max_violation_kv": round(step["max_violation_kv"], 4)}


def differences(expected: dict, got: dict, tol: dict) -> list[str]:
    """Every departure beyond the tolerances, one line each ('' lists mean equal)."""
    out: list[str] = []
    if sorted(expected) != sorted(got):
        return [f"methods {sorted(got)} != {sorted(expected)}"]
    for method, steps in expected.items():
        for e, g in zip(steps, got[method], strict=True):
            at = f"{method} step {e['step']}"
            for key in ("status", "bank_steps"):
                if e[key] != g[key]:
                    out.append(f"{at}: {key} {g[key]} != {e[key]}")
            for bus, q in e["svc_mvar"].items():
                if abs(g["svc_mvar"][bus] - q) > tol["svc_mvar"]:
                    out.append(f"{at}: SVC {bus} {g['svc_mvar'][bus]:.4f} != {q:.4f} MVAr")
            eo, go = e["grid_objective"], g["grid_objective"]
            if (eo is None) != (go is None) or (eo is not None and not math.isclose(
                    go, eo, rel_tol=tol["objective_rel"], abs_tol=tol["objective_abs"])):
                out.append(f"{at}: objective {go} != {eo}")
            if abs(g["max_violation_kv"] - e["max_violation_kv"]) > tol["violation_kv"]:
                out.append(f"{at}: violation {g['max_violation_kv']} != {e['max_violation_kv']} kV")
    return out


def tolerances(folder: Path) -> dict:
    return json.loads((folder / "case.json").read_text())["tolerances"]


if __name__ == "__main__":
    chosen = set(sys.argv[1:])
    for f in folders():
        if not chosen or f.name in chosen:
            (f / "expected.json").write_text(json.dumps(run(f), indent=1, sort_keys=True) + "\n")
            print(f"wrote {f / 'expected.json'}")
