"""Latency compensation (lhdyn_ros.planning.delay and its use in the planner node's Controller): the queued
controls follow a plan's time base, the history is rolled forward with the dynamics under them, and with the
compensation on the planner starts from the state at the time its commands act (a constant-velocity case
with known dynamics, and RotorPy's plant against the nominal model), while off it starts from the stale one.
"""
import numpy as np
import pytest
from std_msgs.msg import Float32MultiArray

from lhdyn_ros import state
from lhdyn_ros.node import parameters, planner_parameters
from lhdyn_ros.node.controller import Controller
from lhdyn_ros.node.forecaster import Skip
from lhdyn_ros.node.sim_node import odometry_of_row
from lhdyn_ros.planning import delay
from lhdyn_ros.planning.mpc import Planner

DT = 0.01


def test_control_index_and_steps_ahead():
    assert delay.control_index(1.0, 1.0, DT) == 0
    assert delay.control_index(1.0, 1.0349, DT) == 3
    assert delay.control_index(1.0, 1.04, DT) == 4  # exactly on a step: that step's control
    assert delay.control_index(1.0, 0.9, DT) == 0  # before the time base: the first control
    assert delay.steps_ahead(0.0, DT, 10) == 0
    assert delay.steps_ahead(-1.0, DT, 10) == 0
    assert delay.steps_ahead(float("nan"), DT, 10) == 0
    assert delay.steps_ahead(0.021, DT, 10) == 3
    assert delay.steps_ahead(0.02, DT, 10) == 2
    assert delay.steps_ahead(0.5, DT, 10) == 10


def test_queued_controls_follow_the_plans_time_base():
    controls = np.arange(10, dtype=float)[:, None] * np.ones(4)  # control j = j on every rotor
    hover = np.full(4, -1.0)
    times = 2.0 + DT * np.arange(4) + 0.003
    got = delay.queued_controls((2.02, controls), times, DT, hold_s=1.0, fallback=hover)
    # before the plan's time base: its first control; then the control of each time
    assert got[:, 0].tolist() == [0.0, 0.0, 0.0, 1.0]
    assert delay.queued_controls(None, times, DT, 1.0, hover)[:, 0].tolist() == [-1.0] * 4
    # past the hold or the plan's end: the fallback
    late = delay.queued_controls((2.0, controls), [2.005, 2.05, 2.2], DT, hold_s=0.04, fallback=hover)
    assert late[:, 0].tolist() == [0.0, -1.0, -1.0]


class ConstantVelocity:
    """Known dynamics: the velocity is held, the position integrates it (the controls do nothing)."""

    dt = DT

    def rollout(self, rows, controls):
        rows = np.asarray(rows)
        k = controls.shape[1]
        out = np.repeat(rows[None, -1:, :state.STATE_DIM], k, axis=1).repeat(len(controls), axis=0)
        out[..., state.P] = rows[-1, state.P] + DT * np.arange(1, k + 1)[None, :, None] * rows[-1, state.V]
        return out


def moving_rows(t_end, n=20, v=(2.0, -1.0, 0.5)):
    """(n, 17) rows of a vehicle at constant velocity ``v`` (m/s world), the last at time ``t_end``."""
    t = t_end - DT * np.arange(n - 1, -1, -1)
    rows = np.zeros((n, state.ROW_DIM))
    rows[:, state.P] = t[:, None] * np.asarray(v)
    rows[:, state.V] = v
    rows[:, state.Q.start] = 1.0
    rows[:, state.U] = 500.0
    return rows


def test_predict_history_rolls_the_window_forward_with_the_dynamics():
    rows = moving_rows(1.0)
    queued = np.arange(5, dtype=float)[:, None] * np.ones(4) + 100.0  # speeds at t, t + dt, ... t + 4 dt
    out = delay.predict_history(ConstantVelocity().rollout, rows, queued)
    assert out.shape == rows.shape
    truth = moving_rows(1.04)  # the window the vehicle really has 4 steps later
    assert np.allclose(out[:, :state.STATE_DIM], truth[:, :state.STATE_DIM], atol=1e-12)
    assert np.array_equal(out[:-5, state.U], rows[4:-1, state.U])       # measured speeds kept
    assert np.array_equal(out[-5:, state.U], queued)                    # the queued ones from t on
    # compensation off (k = 0): the stale start, 4 steps (8 cm at 2 m/s) behind
    stale = delay.predict_history(ConstantVelocity().rollout, rows, queued[:1])
    assert np.linalg.norm(stale[-1, state.P] - truth[-1, state.P]) == pytest.approx(0.04 * np.linalg.norm(
        [2.0, -1.0, 0.5]))
    assert np.array_equal(stale[:, :state.STATE_DIM], rows[:, :state.STATE_DIM])


@pytest.fixture(scope="module")
def nominal():
    import torch

    from lhdyn_ros.planning import dynamics
    torch.set_num_threads(1)
    return dynamics.nominal()


def test_predicted_start_matches_rotorpys_plant_far_better_than_the_stale_one(nominal):
    """RotorPy's plant (drag, motor lag) flown at known rotor speeds: the nominal model's prediction over
    40 ms from the measured history lands within a few mm of the plant's true position, the stale state
    some cm away."""
    from lhdyn_ros.planning.plant import Plant
    from lhdyn_ros.planning.reference import Reference

    plant = Plant("hummingbird", "none", 0.0, 0, Reference.parse("circle:2", seed=0, seconds=2.0))
    u = np.full(4, plant.u_hover) + np.array([8.0, -8.0, 8.0, -8.0])  # a small yaw torque on hover thrust
    rows = []
    for _ in range(20):
        rows.append(plant.truth())
        plant.step(u, DT)
    rows = np.array(rows)
    queued = np.repeat(u[None], 5, axis=0)
    for _ in range(3):
        plant.step(u, DT)
    truth = plant.truth()  # 4 steps after the last row
    out = delay.predict_history(nominal.rollout, rows, queued)
    err_on = np.linalg.norm(out[-1, state.P] - truth[state.P])
    err_off = np.linalg.norm(rows[-1, state.P] - truth[state.P])
    assert err_off > 0.05  # the vehicle moves at the line's speed
    assert err_on < 0.1 * err_off, (err_on, err_off)


class RecordingPlanner(Planner):
    """The planner, keeping the rows and the time each plan started from."""

    def plan(self, history_rows, t, reference):
        self.seen = getattr(self, "seen", []) + [(np.array(history_rows), t)]
        return super().plan(history_rows, t, reference)


def make_controller(dyn, **over):
    records = planner_parameters.planner_records()
    light = {"mpc_horizon": 30, "mpc_knots": 3, "mpc_iterations": 1, "mpc_first_iterations": 2,
             "plan_timeout_s": 10.0}
    p = parameters.check(dict({r.name: r.default for r in records}, **{**light, **over}), records)
    cfg = planner_parameters.planner_config(p)
    return Controller(dict(p, command_lead_s=0.0), dyn, RecordingPlanner(dyn, cfg), cfg)


def feed_moving(ctl, k0, n, v=(1.0, 0.0, 0.0), now0=100.0, u=None):
    """Odometry of a vehicle at constant velocity at 100 Hz (stamp = node time), motor speeds first."""
    for k in range(k0, k0 + n):
        now = now0 + DT * k
        row = moving_rows(now, 1, v)[0]
        row[state.P.start + 2] = 1.0
        speeds = ctl.u_hover if u is None else u
        assert ctl.motors(Float32MultiArray(data=[float(x) for x in speeds]), now) is None
        r = ctl.odometry(odometry_of_row(row, int(round(now * 1e9)), "world", "base_link"), now,
                         int(round(now * 1e9)))
        assert not isinstance(r, Skip), r
    return now


def test_controller_plans_from_the_predicted_state_and_times_the_plan_from_there(nominal):
    from lhdyn_ros.planning.reference import Reference

    results = {}
    for name, delay_s in (("off", 0.0), ("on", 0.03)):
        ctl = make_controller(nominal, plan_delay_s=delay_s)
        ctl.set_reference_file(Reference.from_poses(np.array([0.0, 10.0]), np.array([[0, 0, 1.0], [10, 0, 1.0]]),
                                                    np.zeros(2)))
        now = feed_moving(ctl, 0, 30)
        done = now + 0.025
        res = ctl.replan(now, now, clock=lambda: done)  # noqa: B023 - called here, in this iteration
        assert not isinstance(res, Skip), res
        rows, t_plan = ctl.planner.seen[0]
        results[name] = (rows, t_plan, ctl)
    t_odo = 100.0 + DT * 29
    rows_off, t_off, ctl_off = results["off"]
    rows_on, t_on, ctl_on = results["on"]
    assert t_off == pytest.approx(t_odo - ctl_off.ref_origin)
    assert t_on == pytest.approx(t_off + 0.03)                     # 3 steps ahead
    assert ctl_on.plan[0] == pytest.approx(t_odo + 0.03)          # the plan's time base
    # the start 3 steps ahead of the newest odometry along the motion (1 m/s: 3 cm), off: the odometry's own
    assert rows_off[-1, state.P.start] == pytest.approx(t_odo, abs=1e-6)
    assert rows_on[-1, state.P.start] - rows_off[-1, state.P.start] == pytest.approx(0.03, abs=0.005)
    # a command picks the plan's control for its time (stamps = arrival times here, so the odometry clock is
    # the node's): 10 ms after the time base, control 1; before it, control 0
    u = ctl_on.plan[1]
    assert np.array_equal(ctl_on.command(t_odo + 0.0401).u, u[1])
    assert np.array_equal(ctl_on.command(t_odo + 0.005).u, u[0])
    stats = ctl_on.delay_stats()
    assert stats["delay_steps_max"] == 3 and stats["latency_ms_p50"] == pytest.approx(25.0, abs=1e-6)
    assert ctl_off.delay_stats()["delay_steps_max"] == 0


def test_measured_delay_is_the_odometry_age_plus_the_recent_planning_time(nominal):
    from lhdyn_ros.planning.reference import Reference

    ctl = make_controller(nominal, plan_delay_s=-1.0)
    ctl.set_reference_file(Reference.from_poses(np.array([0.0, 10.0]), np.zeros((2, 3)) + [0, 0, 1.0], np.zeros(2)))
    now = feed_moving(ctl, 0, 30, v=(0.0, 0.0, 0.0))
    assert ctl.expected_delay(now + 0.004) == pytest.approx(0.004)  # no plan yet: the age only
    for _ in range(3):
        assert not isinstance(ctl.replan(now, now, clock=lambda: now + 0.012), Skip)
    assert ctl.expected_delay(now + 0.004) == pytest.approx(0.016)
    assert ctl.delay_steps[-1] == 2  # 12 ms planning: two steps ahead
    # the predicted start is checked against the odometry of its time once it arrives
    now = feed_moving(ctl, 30, 3, v=(0.0, 0.0, 0.0))
    ctl.replan(now, now, clock=lambda: now + 0.012)
    stats = ctl.delay_stats()
    assert stats["start_checks"] >= 1 and stats["start_error_m_p99"] < 0.01


def test_a_slow_odometry_clock_scales_the_command_time_and_the_delay(nominal):
    """A simulator starved of CPU runs at half the node's speed (stamps 5 ms apart every 10 ms): the time since
    the newest odometry and the expected delay count at that rate; odom_rate_window_s 0 takes it as 1."""
    from lhdyn_ros.planning.reference import Reference

    got = {}
    for window in (0.5, 0.0):
        ctl = make_controller(nominal, plan_delay_s=-1.0, odom_rate_window_s=window)
        ctl.set_reference_file(Reference.from_poses(np.array([0.0, 10.0]), np.zeros((2, 3)) + [0, 0, 1.0],
                                                    np.zeros(2)))
        for k in range(80):
            now, stamp = 100.0 + DT * k, 50.0 + 0.5 * DT * k
            ctl.motors(Float32MultiArray(data=[float(x) for x in ctl.u_hover]), now)
            row = moving_rows(stamp, 1, (0.0, 0.0, 0.0))[0]
            r = ctl.odometry(odometry_of_row(row, int(round(stamp * 1e9)), "world", "base_link"), now,
                             int(round(now * 1e9)))
            assert not isinstance(r, Skip), r
        got[window] = (ctl.clock_rate(), ctl.odometry_time(now + 0.02) - stamp, ctl.expected_delay(now + 0.02))
    assert got[0.5][0] == pytest.approx(0.5, abs=1e-6)
    assert got[0.5][1] == pytest.approx(0.01) and got[0.5][2] == pytest.approx(0.01)
    assert got[0.0] == pytest.approx((1.0, 0.02, 0.02))
