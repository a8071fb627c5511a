"""Planning time per plan against one batched rollout of the same size, in one run (a ratio, so that the
machine's load cancels out).

    python benchmarks/bench_planner.py                      # the learned model, four settings

For each setting: the median wall time of 15 warm-started plans (``Planner.plan`` on a hover history
against a lemniscate), the rollouts a plan makes, the median time of one ``Dynamics.rollout`` call of the
Jacobian's size (4·knots + 1 candidates x horizon steps), and their ratio.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

SETTINGS = (
    {},  # the lockstep defaults
    {"horizon": 30, "knots": 6},
    {"horizon": 30, "knots": 6, "iterations": 1, "skip_line_search": True},
    {"horizon": 20, "knots": 4, "iterations": 1, "skip_line_search": True},
)


def main() -> int:
    import torch

    from lhdyn_ros.planning import dynamics
    from lhdyn_ros.planning.mpc import Planner, PlannerConfig
    from lhdyn_ros.planning.reference import Reference

    torch.set_num_threads(1)
    dyn = dynamics.learned()
    ref = Reference.builtin("lemniscate", 3.0, seed=1, seconds=5.0)
    hist = np.zeros((dyn.history, 17))
    hist[:, 0:3] = ref.sample([0.0])[0][0]
    hist[:, 6] = 1.0
    hist[:, 13:17] = dyn.u_hover

    def one_call(k, steps, n=15):
        controls = np.full((k, steps, 4), dyn.u_hover)
        dyn.rollout(hist, controls)
        times = []
        for _ in range(n):
            t0 = time.perf_counter()
            dyn.rollout(hist, controls)
            times.append(time.perf_counter() - t0)
        return 1e3 * float(np.median(times))

    for setting in SETTINGS:
        planner = Planner(dyn, PlannerConfig(**setting))
        planner.plan(hist, 0.0, ref)
        results = [planner.plan(hist, 0.02 * (k + 1), ref) for k in range(15)]
        ms = float(np.median([r.ms for r in results]))
        cfg = planner.cfg
        call = one_call(4 * cfg.knots + 1, cfg.horizon)
        print(f"{str(setting or 'defaults'):<72} plan {ms:6.1f} ms, {results[-1].rollouts} rollouts; one "
              f"{4 * cfg.knots + 1}x{cfg.horizon} call {call:5.1f} ms; ratio {ms / call:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
