"""The README's main job, ``lhdyn demo``, end to end on a short replay: a real predictor_node process on
the bundled model, a real-time replay of a sample bag with its recorded future motor speeds as the plan,
the accuracy summary beside constant velocity and hold position, the flight's path flown in closed loop by
SE(3) and by the planner, the PNG and demo.json; and the replay's
plan and accuracy arithmetic on a made-up flight."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from ros_helpers import domain_of_module

from lhdyn_ros.tools.replay import Received, RecordedFlight, accuracy


@pytest.fixture(scope="module")
def own_domain():
    """The demo's predictor_node on a domain of this module's (per worker and run): no node left from another
    module's test answers its client."""
    yield from domain_of_module(30, 25)


def _straight_flight(seconds=2.0, v=(2.0, -1.0, 0.5)):
    t = np.arange(0.0, seconds + 1e-9, 0.01)
    p = t[:, None] * np.array(v)
    q = np.tile([1.0, 0.0, 0.0, 0.0], (len(t), 1))
    tu = np.arange(0.0, seconds + 1e-9, 0.005)
    u = 500.0 + np.stack([tu, 2 * tu, 3 * tu, 4 * tu], axis=1)
    return RecordedFlight("straight", t, p, q, np.tile(v, (len(t), 1)), np.zeros((len(t), 3)), tu, u)


def test_recorded_motor_speeds_are_the_plan_and_interpolated_between_samples():
    f = _straight_flight()
    np.testing.assert_allclose(f.motors_at(np.array([0.0, 0.0125, 1.0])),
                               500.0 + np.outer([0.0, 0.0125, 1.0], [1, 2, 3, 4]))
    np.testing.assert_allclose(f.motors_at(np.array([-1.0, 5.0])), f.u[[0, -1]])  # held outside


def test_accuracy_compares_forecast_constant_velocity_and_hold_on_one_time_axis():
    f = _straight_flight()
    rx = Received()
    for i in (10, 50, 100):  # forecasts 0.1 m too far in x at every step
        rx.flight_time[i] = (0, float(f.t[i]))
        rx.paths[i] = f.p[i] + 0.01 * np.arange(1, 61)[:, None] * np.array([2.0, -1.0, 0.5]) + [0.1, 0.0, 0.0]
    acc = accuracy([f], rx)
    assert acc["compared"] == 3 and acc["horizon_steps"] == 60
    np.testing.assert_allclose(acc["per_step_mean_m"], 0.1, atol=1e-9)
    np.testing.assert_allclose(acc["cv_per_step_mean_m"], 0.0, atol=1e-9)  # the flight is constant velocity
    speed = np.linalg.norm([2.0, -1.0, 0.5])
    np.testing.assert_allclose(acc["hold_per_step_mean_m"], speed * 0.01 * np.arange(1, 61), atol=1e-9)
    assert acc["hold_final_mean_m"] == pytest.approx(0.6 * speed)


def test_the_closed_loop_reference_is_the_ground_truth_else_the_odometry_averaged(tmp_path, repo_root):
    """A sample bag flies its ground truth (<name>.gt.npz beside it) up to the replayed length; a bag without
    one flies its odometry averaged over 0.1 s: a straight line stays that line, its noise averaged down."""
    from lhdyn_ros.demo import recorded_path

    f = _straight_flight()
    t, p, v, yaw = recorded_path(repo_root / "bags" / "flight_001_parabola", f)
    with np.load(repo_root / "bags" / "flight_001_parabola.gt.npz") as gt:
        n = int(np.sum(gt["t"] <= f.t[-1] + 1e-9))
        np.testing.assert_array_equal(p, gt["p"][:n])
    assert t[-1] == pytest.approx(2.0) and len(v) == len(yaw) == n
    noisy = RecordedFlight("noisy", f.t, f.p + np.random.default_rng(0).normal(0, 0.002, f.p.shape), f.q,
                           f.v_world + np.random.default_rng(1).normal(0, 0.02, f.v_world.shape), f.w_body, f.tu, f.u)
    t, p, v, yaw = recorded_path(tmp_path / "mine", noisy)
    inner = slice(5, -5)
    assert np.abs(p[inner] - f.p[inner]).max() < 0.003 and np.abs(v - f.v_world).std() < 0.01
    np.testing.assert_allclose(yaw, 0.0, atol=1e-12)


@pytest.mark.ros
def test_demo_replays_a_sample_bag_with_its_plan_and_writes_its_results(tmp_path, repo_root, own_domain):
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, "-m", "lhdyn_ros.cli", "demo", "--seconds", "4", "--out", str(out)],
                       cwd=repo_root, env=dict(os.environ), capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr[-2000:] + (out / "predictor_node.log").read_text()[-2000:]
    assert "recorded future motor speeds as ~/planned_controls" in r.stdout
    assert "const. vel." in r.stdout and "hold pos." in r.stdout and "(over the horizon)" in r.stdout
    assert (out / "forecast_vs_real.png").stat().st_size > 10_000
    result = json.loads((out / "demo.json").read_text())
    lat, acc = result["latency"], result["accuracy"]
    assert result["controls"] == "planned" and lat["nonfinite_paths"] == 0
    assert lat["odometry_sent"] == 401  # 4 s of the flight at 100 Hz, every message sent
    assert acc["compared"] > 0 and len(acc["cv_per_step_mean_m"]) == len(acc["per_step_mean_m"]) == 60
    # the forecast is worth having: better than either guess over the horizon
    assert acc["avg_mean_m"] < acc["cv_avg_mean_m"] and acc["avg_mean_m"] < acc["hold_avg_mean_m"]
    # then the same path in closed loop: SE(3), the planner on the fitted physics and on the planner model
    assert "flying flight_001_parabola's path in closed loop" in r.stdout
    loop = result["closed_loop"]
    assert set(loop) == {"se3", "physics", "planner"}
    assert loop["planner"]["checkpoint"] == loop["physics"]["checkpoint"]
    assert loop["planner"]["checkpoint"].endswith("compact_tcn_planner.pt")
    for key in ("physics", "planner"):
        assert not loop[key]["crashed"] and loop[key]["rmse_m"] < loop["se3"]["rmse_m"]
