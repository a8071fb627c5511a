"""Bad input into a live predictor_node over DDS: it stays up, never publishes a NaN forecast, names the cause
on /diagnostics, and forecasts again once good data returns. The whole bad-input table is unit-tested on the
Forecaster (test_node_forecaster.py); these are the cases that also exercise the node's wiring."""
import sys
import time

import numpy as np
import pytest
import rclpy
import rclpy.qos
from diagnostic_msgs.msg import DiagnosticStatus
from nav_msgs.srv import GetPlan
from std_msgs.msg import Float32MultiArray

from lhdyn_ros.node import convert
from lhdyn_ros.tools.replay import ReplayClient, launch, stop

pytestmark = pytest.mark.ros


@pytest.fixture(scope="module")
def live(tmp_path_factory, node_model, make_feeder):
    log = tmp_path_factory.mktemp("robust") / "node.log"
    proc = launch([sys.executable, "-m", "lhdyn_ros.node.predictor_node", "--ros-args",
                   "-p", f"model_path:={node_model}", "-p", "warn_throttle_s:=0.5"], log)
    try:
        rclpy.init()
        client = ReplayClient()
        assert client.wait_for({client.pub_odom: 1, client.pub_motor: 1}, 60), log.read_text()
        feeder = make_feeder(client)
        # forecasting before the faults start (the first second after start-up can be slow on a busy machine)
        assert any(feeder.forecasts_during(1.0) > 40 for _ in range(5)), log.read_text()[-3000:]
        yield proc, feeder, log
    finally:
        stop(proc)
        if rclpy.ok():
            rclpy.shutdown()


def _all_finite(paths):
    return all(np.all(np.isfinite(convert.path_positions(p))) and
               all(np.isfinite(ps.pose.orientation.w) for ps in p.poses) for p in paths)


def _set_position_nan(m):
    m.pose.pose.position.y = float("nan")


def _scaled_quaternion(m):
    o = m.pose.pose.orientation
    o.w, o.x, o.y, o.z = 1.3 * o.w, 1.3 * o.x, 1.3 * o.y, 1.3 * o.z


@pytest.mark.parametrize("fault, kwargs, cause, silent", [
    ("nan_position", dict(mutate=_set_position_nan), "odom_bad", True),
    ("stamps_backwards", dict(dstamp_ns=-3_000_000), "odom_backwards", True),
    ("no_motor_data", dict(motors=False), "motor_stale", True),
    ("motor_nan", dict(motor_data=[500.0, float("nan"), 500.0, 500.0]), "motor_bad", True),
    ("non_unit_quaternion", dict(mutate=_scaled_quaternion), "odom_repaired", False),
    ("burst_1khz", dict(rate=1000.0), "odometry", False),
])
def test_bad_input_leaves_node_alive_and_output_correct_or_silent(live, fault, kwargs, cause, silent):
    proc, feeder, log = live
    before = feeder.count(cause)
    n_paths = len(feeder.paths)
    for attempt in range(2):
        during = feeder.forecasts_during(0.6, **kwargs)
        assert proc.poll() is None, log.read_text()[-3000:]
        if silent:
            # at most the forecasts still in flight when the fault started
            assert during <= 6, fault
        else:
            assert during > 10, fault
        feeder.settle(1.1)  # one diagnostics period, no input meanwhile: the status still names the fault
        # a stall of this busy machine can lose a few odometry messages in DDS (an 'odometry gap' warning that
        # is not the fault's): then the fault once more
        if silent or not feeder.diag.get("message", "").startswith("no forecast: odometry gap"):
            break
    assert feeder.count(cause) > before, (fault, feeder.diag)
    if silent:
        assert feeder.diag["level"] == DiagnosticStatus.WARN, (fault, feeder.diag)
        assert feeder.diag["message"].split(":")[0] in ("/odom", "/motor_speeds", "no forecast"), feeder.diag
    else:
        assert feeder.diag["level"] == DiagnosticStatus.OK, (fault, feeder.diag)
    # good data again: forecasts resume within the 0.19 s history refill (measured once more when a machine
    # stall lost odometry in DDS meanwhile: a new 'odometry gap' in the node's log)
    for attempt in range(2):
        gaps = log.read_text().count("odometry gap")
        resumed = feeder.forecasts_during(0.8)
        if resumed > 10 or log.read_text().count("odometry gap") == gaps:
            break
    assert resumed > 10, (fault, log.read_text()[-2000:])
    assert _all_finite(feeder.paths[n_paths:]), fault
    assert all(len(p.poses) == 60 for p in feeder.paths[n_paths:])


def test_clock_reset_restarts_history_and_bad_commands_are_dropped(live):
    proc, feeder, log = live
    before = feeder.count("odom_clock_reset")
    feeder.stamp -= 30_000_000_000  # 30 s back, e.g. a bag started again
    assert feeder.forecasts_during(0.8) > 10
    pub_c = feeder.c.create_publisher(Float32MultiArray, "/predictor_node/candidates", 10)
    pub_p = feeder.c.create_publisher(Float32MultiArray, "/predictor_node/planned_controls", 10)
    assert feeder.c.wait_for({pub_c: 1, pub_p: 1}, 60)  # the candidate process subscribes once it is loaded
    bad = convert.multiarray_out(np.full((2, 60, 4), np.nan, np.float32), ["candidate", "step", "motor"])
    bad_before = feeder.count("candidates_bad")
    n = len(feeder.paths)
    for attempt in range(2):
        pub_c.publish(Float32MultiArray(data=[1.0] * 10))                      # no layout
        pub_p.publish(Float32MultiArray(data=[1.0] * 7))                       # not a multiple of 4
        pub_c.publish(bad)                                                     # NaN
        assert feeder.forecasts_during(0.6) > 10
        feeder.settle(1.1)
        # the subscriber waited for can be the exiting candidate process of an earlier test's node (same
        # topic and domain), so a first message may miss this node's: then both once more
        if feeder.count("candidates_bad") >= bad_before + 2:
            break
    assert proc.poll() is None
    assert feeder.count("odom_clock_reset") > before
    assert feeder.count("candidates_bad") >= bad_before + 2 and feeder.count("plan_bad") >= 1, \
        {k: v for k, v in feeder.diag.items() if k.startswith("count.")}
    # a valid plan is used while fresh
    plan = convert.multiarray_out(np.full((60, 4), 600.0, np.float32), ["step", "motor"])
    before_plan = feeder.count("forecasts_with_plan")
    feeder.run(0.4)  # history refilled after the pause
    pub_p.publish(plan)
    feeder.forecasts_during(0.3)
    feeder.settle(1.1)
    assert feeder.count("forecasts_with_plan") > before_plan
    assert _all_finite(feeder.paths[n:])


def test_every_concurrent_service_call_is_answered(live):
    """200 ~/get_forecast calls at once from 10 clients: every one answered with the latest forecast."""
    proc, feeder, log = live
    feeder.run(0.3)
    qos = rclpy.qos.QoSProfile(depth=1000, reliability=rclpy.qos.ReliabilityPolicy.RELIABLE)
    clients = [feeder.c.create_client(GetPlan, "/predictor_node/get_forecast", qos_profile=qos) for _ in range(10)]
    try:
        assert all(c.wait_for_service(timeout_sec=10.0) for c in clients)
        futures = [c.call_async(GetPlan.Request()) for c in clients for _ in range(20)]
        end = time.monotonic() + 30
        while not all(f.done() for f in futures) and time.monotonic() < end:
            rclpy.spin_once(feeder.c, timeout_sec=0.05)
        answered = [f.result() for f in futures if f.done()]
        assert len(answered) == 200, (len(answered), log.read_text()[-2000:])
        assert all(len(a.plan.poses) == 60 for a in answered)
    finally:
        for c in clients:
            feeder.c.destroy_client(c)
