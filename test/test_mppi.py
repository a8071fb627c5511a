"""MPPI in closed loop: lockstep flights in RotorPy on the learned model (load-independent: the plant waits for
each plan), at the real-time horizon (T = 30, 3 knots) and half the planning rate (25 Hz), which is what a plan
slower than its 20 ms period leaves in real time."""
from __future__ import annotations

import dataclasses

import pytest
import torch

from lhdyn_ros.planning import dynamics
from lhdyn_ros.planning.fly import fly
from lhdyn_ros.planning.mpc import Planner, PlannerConfig
from lhdyn_ros.planning.reference import Reference

torch.set_num_threads(1)

#: the real-time benchmark's MPPI settings besides the budget (its cost weights, no first-plan extra work)
REALTIME = dict(method="mppi", horizon=30, knots=3, first_iterations=1, skip_mean_check=True, w_smooth=0.1,
                w_rate=0.5)


@pytest.fixture(scope="module")
def learned():
    return dynamics.make("learned")


def _fly(dyn, cfg):
    ref = Reference.builtin("lemniscate", 1.0, seed=0)
    return fly(ref, "learned", Planner(dyn, cfg), seconds=3.0, rate=25.0, warmup=0.5)


@pytest.mark.integration  # RotorPy in the loop
def test_mppi_default_budget_tracks_at_25_hz_where_one_iteration_of_twice_the_samples_falls_behind(learned):
    """The default budget (2 iterations of 32 samples, sigma 30 rad/s) tracks the gentle lemniscate within
    0.1 m RMSE (measured 0.051 m; Gauss-Newton 30x2x1s 0.034 m); the same 64 rollouts as one iteration at
    sigma 20 (the budget that crashed in real time) move the plan too little per plan and fall behind
    (measured 0.54 m, crashing later in the flight)."""
    cfg = PlannerConfig(**REALTIME)
    good = _fly(learned, cfg)
    assert not good["crashed"] and good["rmse_m"] < 0.1 and good["max_error_m"] < 0.2, good["rmse_m"]
    one = _fly(learned, dataclasses.replace(cfg, iterations=1, samples=2 * cfg.samples, sigma=20.0))
    assert one["crashed"] or one["rmse_m"] > 0.2, one["rmse_m"]
