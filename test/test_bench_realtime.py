"""benchmarks/bench_closed_loop_realtime.py's comparison of the predictor's latency with and without the
planner: every sample of a configuration's flights pooled, against the baseline flights pooled the same way."""
import numpy as np
import pytest
from bench_scripts import load


def _flight(samples, **extra):
    a = np.asarray(samples, dtype=float)
    lat = {"n": len(a), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
           "samples_ms": a.tolist()}
    return {"predictor_latency_ms": lat, "rmse_m": 0.01, "crashed": False, "plan_ms_p50": 3.0, "plan_ms_p99": 4.0,
            "plan_p99_within_period": True, "nonfinite_commands": 0, "fallback_commands": 0, "sim_paused_s": 0.0,
            **extra}


def test_a_burst_in_one_flight_moves_the_pooled_p99_less_than_that_flights_own():
    bench = load("bench_closed_loop_realtime")
    rng = np.random.default_rng(0)
    quiet = [rng.uniform(2.0, 4.0, 500) for _ in range(3)]
    burst = np.concatenate([rng.uniform(2.0, 4.0, 490), np.full(10, 30.0)])  # 2 % of one flight at 30 ms
    report = {"baselines": {f"seed {i}": _flight(q) for i, q in enumerate(quiet)},
              "budgets": {"30x2x1s seed 0": _flight(quiet[0]), "30x2x1s seed 1": _flight(burst)}}
    assert bench.baseline_p99(report) == pytest.approx(np.percentile(np.concatenate(quiet), 99))
    groups = bench.groups(report)
    assert list(groups) == ["30x2x1s compensated"] and len(groups["30x2x1s compensated"]) == 2
    pooled = bench.pooled_p99(groups["30x2x1s compensated"])
    assert pooled == pytest.approx(np.percentile(np.concatenate([quiet[0], burst]), 99))
    assert pooled < 0.5 * report["budgets"]["30x2x1s seed 1"]["predictor_latency_ms"]["p99"]
    assert bench.pooled_p99([]) is None


def test_flights_pool_under_their_configuration_and_old_runs_under_their_names():
    """A flight's ``configuration`` decides its group, whatever its name says; a run's JSON from before the
    field groups by the name less " seed N"."""
    bench = load("bench_closed_loop_realtime")
    report = {"budgets": {"30x2x1s seed 0": _flight([3.0], configuration="30x2x1s compensated"),
                          "30x2x1s seed 12": _flight([3.0], configuration="30x2x1s compensated"),
                          "oddly named": _flight([3.0], configuration="30x2x1s compensated")},
              "sources": {"MPPI 30x3x2 seed 0, candidates": _flight([5.0], configuration="MPPI 30x3x2, candidates"),
                          "MPPI 30x3x2 seed 0, in-process": _flight([4.0])}}
    groups = bench.groups(report)
    assert {k: len(v) for k, v in groups.items()} == {"30x2x1s compensated": 3, "MPPI 30x3x2, candidates": 1,
                                                      "MPPI 30x3x2, in-process": 1}
