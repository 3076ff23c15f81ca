"""Where one centralized step spends its time: model build, NL export and casadi build, solvers.

Run: .venv/bin/python bench/profile_step.py --case case300 [--hour 17] [--limit 60] [--steps 2]
Prints the build times, then per step its status, wall time, solver time and time outside the solver.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from voltzone.control import backends as B
from voltzone.control.controllers import OptimalController, StepInput
from voltzone.orchestrator.runs import RunConfig, prepare


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--case", default="case300")
    ap.add_argument("--hour", type=int, default=17, help="step of the case's default profile (0-based)")
    ap.add_argument("--limit", type=float, default=60.0, help="solver time limit of every step (s)")
    ap.add_argument("--steps", type=int, default=2)
    args = ap.parse_args()
    t0 = time.perf_counter()
    prep = prepare(RunConfig(case=args.case, progress=False, first_step_time_limit_s=args.limit,
                             time_limit_s=args.limit))
    print(f"prepare {time.perf_counter() - t0:.1f} s")
    c = OptimalController(prep.case.network, prep.devices, prep.weights, prep.options,
                          stability_limit=prep.stability_limit)
    print(f"model build {c.build_seconds:.1f} s ({prep.case.network.n_bus} buses, {len(prep.devices.banks)} banks, "
          f"{len(prep.devices.svcs)} SVCs)")
    original = B.NlSession.__init__

    def timed(self, model) -> None:
        t = time.perf_counter()
        original(self, model)
        print(f"NL export + casadi build {time.perf_counter() - t:.1f} s", flush=True)

    B.NlSession.__init__ = timed
    prev, prev_svc = prep.devices.initial_steps(), np.zeros(len(prep.devices.svcs))
    for k in range(args.steps):
        p, q = prep.injections[min(args.hour + k, len(prep.injections) - 1)]
        t = time.perf_counter()
        d = c.decide(StepInput(step=k, p_mw=p, q_mvar=q, prev_steps=prev, prev_svc_mvar=prev_svc))
        print(f"step {k + 1}: {d.status}, wall {time.perf_counter() - t:.1f} s, solver {d.seconds:.1f} s, "
              f"outside the solver {d.overhead_seconds:.1f} s, nodes {d.nodes}; {d.message[:90]}", flush=True)
        prev, prev_svc = d.bank_steps, d.svc_mvar


if __name__ == "__main__":
    main()
