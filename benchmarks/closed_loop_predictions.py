"""How well each model predicts a flight the planner flies: open-loop forecasts of the recorded rotor speeds
from the planner-flown history, against the simulator's truth.

    python benchmarks/closed_loop_predictions.py --reference minsnap:3 --seed 104 --flyer physics

One lockstep flight (:func:`lhdyn_ros.planning.fly.fly`, ``--flyer`` flies it); then from every 5th tick
after 0.4 s, each model forecasts ``--steps`` steps from the last 20 measured rows with the true rotor
speeds that followed (the candidate convention), and the mean position error at 5, 15 and ``--steps``
steps ahead and the mean body-rate error over the forecast are printed per model.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reference", default="minsnap:3", help="family[:speed] or a CSV file (default minsnap:3)")
    ap.add_argument("--seed", type=int, default=104, help="seed of the reference, wind and noise (default 104)")
    ap.add_argument("--wind", default="none", help="wind (default none)")
    ap.add_argument("--seconds", type=float, default=5.0, help="flight length, s (default 5)")
    ap.add_argument("--flyer", default="physics", help="the planner's model that flies (default physics)")
    ap.add_argument("--steps", type=int, default=30, help="forecast steps (default 30)")
    a = ap.parse_args(argv)

    import torch

    from lhdyn_ros import state
    from lhdyn_ros.planning import dynamics
    from lhdyn_ros.planning import fly as flymod

    torch.set_num_threads(1)
    ref = flymod.load_reference(a.reference, a.seed, a.seconds)
    models = {k: dynamics.make(k) for k in ("nominal", "physics", "learned")}
    planner = flymod.Planner(models[a.flyer], flymod.PlannerConfig())
    r = flymod.fly(ref, a.flyer, planner, wind=a.wind, seed=a.seed, seconds=a.seconds, keep_rows=True)
    print(flymod.line(r))
    measured, truth, T = r["rows_measured"], r["rows_true"], a.steps
    marks = (5, 15, T)
    for name, d in models.items():
        err = {m: [] for m in marks}
        rate = []
        for k in range(40, len(measured) - T - 1, 5):
            pred = d.rollout(measured[k - d.history + 1:k + 1], truth[k:k + T, state.U][None])[0]
            true = truth[k + 1:k + T + 1]
            e = np.linalg.norm(pred[:, state.P] - true[:, state.P], axis=1)
            for m in marks:
                err[m].append(e[m - 1])
            rate.append(np.linalg.norm(pred[:, state.W] - true[:, state.W], axis=1).mean())
        cells = ", ".join(f"@{m} {100 * np.mean(err[m]):.2f} cm" for m in marks)
        print(f"{name:>8}: position error {cells}; body-rate error {np.mean(rate):.3f} rad/s ({len(rate)} forecasts)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
