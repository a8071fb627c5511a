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
        assert _wait_feeding(feeder, lambda: feeder.paths, 60), log.read_text()[-3000:]  # forecasting
        yield proc, feeder, log
    finally:
        stop(proc)
        if rclpy.ok():
            rclpy.shutdown()


def _wait_feeding(feeder, cond, timeout: float) -> bool:
    """Feed the flight until ``cond()`` or ``timeout`` s."""
    end = time.monotonic() + timeout
    while not cond() and time.monotonic() < end:
        feeder.run(0.2)
    return bool(cond())


def _fed(feeder, seconds, **kwargs) -> set:
    """The odometry stamps (ns) published during ``seconds`` of :meth:`Feeder.run`."""
    first, i0 = feeder.stamp, feeder.i
    feeder.run(seconds, **kwargs)
    step = kwargs.get("dstamp_ns") or int(round(1e9 / kwargs.get("rate", 100.0)))
    return {first + k * step for k in range(1, feeder.i - i0 + 1)}


def _forecast_stamps(paths) -> set:
    return {convert.stamp_to_ns(p.header.stamp) for p in paths}


def _all_finite(paths):
    return all(np.all(np.isfinite(convert.path_positions(p))) and
               all(np.isfinite(ps.pose.orientation.w) for ps in p.poses) for p in paths)


def _set_position_nan(m):
    m.pose.pose.position.y = float("nan")


def _scaled_quaternion(m):
    o = m.pose.pose.orientation
    o.w, o.x, o.y, o.z = 1.3 * o.w, 1.3 * o.x, 1.3 * o.y, 1.3 * o.z


#: fault, Feeder.run arguments, count key, whether its messages get no forecast: none at all ("all"), none
#: after the motor speeds went stale ("late": the last 0.3 s of 0.6 s), or some do (None)
@pytest.mark.parametrize("fault, kwargs, cause, silent", [
    ("nan_position", dict(mutate=_set_position_nan), "odom_bad", "all"),
    ("stamps_backwards", dict(dstamp_ns=-3_000_000), "odom_backwards", "all"),
    ("no_motor_data", dict(motors=False), "motor_stale", "late"),
    ("motor_nan", dict(motor_data=[500.0, float("nan"), 500.0, 500.0]), "motor_bad", "late"),
    ("non_unit_quaternion", dict(mutate=_scaled_quaternion), "odom_repaired", None),
    ("burst_1khz", dict(rate=1000.0), "odometry", None),
])
def test_bad_input_leaves_node_alive_and_output_correct_or_silent(live, fault, kwargs, cause, silent):
    """Judged by the stamps of the forecasts (each Path carries its odometry stamp), not by how many came
    back in some time."""
    proc, feeder, log = live
    before = feeder.count(cause)
    n_paths = len(feeder.paths)
    early = _fed(feeder, 0.3, **kwargs)
    late = _fed(feeder, 0.3, **kwargs)
    feeder.settle(1.1)  # one diagnostics period, no input meanwhile: the status still names the fault
    assert proc.poll() is None, log.read_text()[-3000:]
    got = _forecast_stamps(feeder.paths[n_paths:])
    if silent == "all":
        assert not got & (early | late), fault
    elif silent == "late":
        assert not got & late, fault
    else:
        assert got & (early | late), (fault, feeder.diag, sorted(got))  # the repaired / bursting ones are forecast
    assert feeder.count(cause) > before, (fault, feeder.diag)
    message = feeder.diag["message"]
    if silent:
        assert feeder.diag["level"] == DiagnosticStatus.WARN, (fault, feeder.diag)
        assert message.split(":")[0] in ("/odom", "/motor_speeds", "no forecast"), feeder.diag
    else:  # a repair is no problem; a stall of this shared machine can lose odometry in DDS (a gap)
        assert feeder.diag["level"] == DiagnosticStatus.OK or message.startswith("no forecast: odometry gap"), \
            (fault, feeder.diag)
    # good data again: forecasts resume after the 0.19 s history refill
    n_good = len(feeder.paths)
    good = _fed(feeder, 0.8)
    feeder.settle(0.3)
    assert _forecast_stamps(feeder.paths[n_good:]) & good, (fault, log.read_text()[-2000:])
    assert _all_finite(feeder.paths[n_paths:]), fault
    assert all(len(p.poses) == 60 for p in feeder.paths[n_paths:])


def test_clock_reset_restarts_history_and_bad_commands_are_dropped(live):
    from diagnostic_msgs.msg import DiagnosticArray

    proc, feeder, log = live
    before = feeder.count("odom_clock_reset")
    feeder.stamp -= 30_000_000_000  # 30 s back, e.g. a bag started again
    n = len(feeder.paths)
    after_reset = _fed(feeder, 0.8)
    feeder.settle(0.2)
    assert _forecast_stamps(feeder.paths[n:]) & after_reset
    # candidate requests go to this node's candidate_node (the pid it names), which counts them itself
    status = {}
    sub = feeder.c.create_subscription(DiagnosticArray, "/diagnostics", lambda m: status.update(
        {s.name: {kv.key: kv.value for kv in s.values} for s in m.status}), 10)
    pub_c = feeder.c.create_publisher(Float32MultiArray, "/predictor_node/candidates", 10)
    pub_p = feeder.c.create_publisher(Float32MultiArray, "/predictor_node/planned_controls", 10)
    try:
        ours = lambda: status.get("lhdyn_ros: candidate_node", {}).get("pid") == \
            feeder.diag.get("candidate_node", "").rsplit(" ", 1)[-1]  # noqa: E731
        assert _wait_feeding(feeder, lambda: ours() and pub_c.get_subscription_count() >= 1, 60), status
        feeder.run(0.5)  # the candidate_node's reader matches this writer a little after the reverse
        bad_before = int(status["lhdyn_ros: candidate_node"].get("count.candidates_bad", 0))
        bad = convert.multiarray_out(np.full((2, 60, 4), np.nan, np.float32), ["candidate", "step", "motor"])
        pub_c.publish(Float32MultiArray(data=[1.0] * 10))                      # no layout
        pub_p.publish(Float32MultiArray(data=[1.0] * 7))                       # not a multiple of 4
        pub_c.publish(bad)                                                     # NaN
        bad_now = lambda: int(status["lhdyn_ros: candidate_node"].get("count.candidates_bad", 0))  # noqa: E731
        assert _wait_feeding(feeder, lambda: bad_now() >= bad_before + 2 and feeder.count("plan_bad") >= 1, 10), \
            (status, feeder.diag)
    finally:
        feeder.c.destroy_subscription(sub)
    assert proc.poll() is None
    assert feeder.count("odom_clock_reset") > before
    # a valid plan is used while fresh
    plan = convert.multiarray_out(np.full((60, 4), 600.0, np.float32), ["step", "motor"])
    before_plan = feeder.count("forecasts_with_plan")
    feeder.run(0.4)  # history refilled after the pause
    pub_p.publish(plan)
    feeder.run(0.3)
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
