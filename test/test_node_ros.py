"""predictor_node in its own process, fed by a real-time replay of a sample flight over loopback DDS.

Accuracy bound (stated): on the first 6 s of the lemniscate sample flight (2.1 m/s mean) the forecast
positions, averaged over the 60 steps, are within 0.35 m of the recorded future on average and at most
0.6x the error of assuming the vehicle stays where it is (the bundled model; without one the tests serve an
untrained model of its shape, which meets the bound too: it extrapolates the current velocity).
"""
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from nav_msgs.srv import GetPlan
from std_msgs.msg import Float32MultiArray

from lhdyn_ros.node import convert
from lhdyn_ros.tools.replay import accuracy, latency_summary, launch, load_flights, stop

pytestmark = pytest.mark.ros
REPO = Path(__file__).resolve().parents[1]
BAG = REPO / "bags" / "flight_000_lemniscate"  # conftest.SAMPLE_BAG


@pytest.fixture(scope="module")
def node(tmp_path_factory, ros_client, node_model):
    log = tmp_path_factory.mktemp("node") / "predictor_node.log"
    proc = launch([sys.executable, "-m", "lhdyn_ros.node.predictor_node", "--ros-args",
                   "-p", f"model_path:={node_model}"], log)
    try:
        assert ros_client.wait_for({ros_client.pub_odom: 1, ros_client.pub_motor: 1}, 60), log.read_text()
        yield proc, log
    finally:
        stop(proc)


def test_replayed_flight_gets_60_step_forecasts_that_follow_the_flight(node, ros_client):
    proc, log = node
    diags = []
    sub = ros_client.create_subscription(DiagnosticArray, "/diagnostics", diags.append, 10)
    flights = load_flights([BAG], seconds=6.0)
    ros_client.spin_for(0.5)
    ros_client.replay(flights, rate_hz=100.0)
    ros_client.spin_for(1.2)
    rx = ros_client.rx
    assert proc.poll() is None, log.read_text()
    lat = latency_summary(rx)
    assert rx.lengths == {60} and rx.frames == {"world"}
    assert rx.path_stamps_bad == 0 and rx.path_stamps_ok > 0 and rx.nonfinite == 0
    # how many of the messages get a forecast depends on the machine's speed (the node sheds what it cannot
    # keep up with): that is benchmarks/bench_latency.py's figure; here only that forecasts came and are right
    assert lat["odometry_without_forecast"] < lat["odometry_sent"], lat
    acc = accuracy(flights, rx)
    assert acc["compared"] >= 20, acc
    assert acc["avg_mean_m"] < 0.35, acc
    assert acc["avg_mean_m"] < 0.6 * acc["hold_avg_mean_m"], acc
    # forecasts start at the current position: step 1 is one 10 ms step away
    assert acc["per_step_mean_m"][0] < 0.05, acc
    ok = [s for d in diags for s in d.status if s.name == "lhdyn_ros: predictor_node"]
    assert any(s.level == DiagnosticStatus.OK for s in ok), [s.message for s in ok]
    ros_client.destroy_subscription(sub)

    # the service answers with the latest forecast
    cli = ros_client.create_client(GetPlan, "/predictor_node/get_forecast")
    assert cli.wait_for_service(timeout_sec=10.0)
    fut = cli.call_async(GetPlan.Request())
    rclpy.spin_until_future_complete(ros_client, fut, timeout_sec=10.0)
    plan = fut.result().plan
    assert len(plan.poses) == 60 and plan.header.frame_id == "world"
    assert convert.stamp_to_ns(plan.header.stamp) == max(rx.path_latency)
    ros_client.destroy_client(cli)


def test_candidate_batch_in_one_message_out(node, ros_client):
    proc, log = node
    got = []
    sub = ros_client.create_subscription(Float32MultiArray, "/predictor_node/candidate_forecasts",
                                         got.append, 10)
    pub = ros_client.create_publisher(Float32MultiArray, "/predictor_node/candidates", 10)
    flights = load_flights([BAG], seconds=1.0)
    # candidate_node subscribes once it has loaded the model (tens of seconds on a busy machine)
    assert ros_client.wait_for({pub: 1}, 120), log.read_text()[-2000:]
    ros_client.spin_for(1.0)  # its reader matches this writer a little after the reverse
    ros_client.replay(flights, rate_hz=100.0)
    k = 8
    cand = np.full((k, 60, 4), flights[0].u[-1], dtype=np.float32) * np.linspace(0.9, 1.1, k)[:, None, None]
    pub.publish(convert.multiarray_out(cand, ["candidate#42", "step", "motor"]))
    end = time.monotonic() + 10
    while not got and time.monotonic() < end:
        rclpy.spin_once(ros_client, timeout_sec=0.1)
    assert got, log.read_text()[-2000:]
    out = got[0]
    assert [d.label for d in out.layout.dim] == ["candidate#42", "step", "state"]
    arr = np.asarray(out.data, dtype=np.float32).reshape([d.size for d in out.layout.dim])
    assert arr.shape == (k, 60, 13) and np.all(np.isfinite(arr))
    # every candidate starts at the current position (within one 10 ms step at < 5 m/s)
    assert np.max(np.linalg.norm(arr[:, 0, 0:3] - flights[0].p[-1], axis=1)) < 0.06
    ros_client.destroy_subscription(sub)
    ros_client.destroy_publisher(pub)


@pytest.mark.parametrize("newest_only", [True, False])
def test_queued_odometry_all_enter_history_and_only_the_newest_is_forecast(ros_client, tmp_path_factory,
                                                                         node_model, newest_only):
    """A node that fell behind (5 odometry messages waiting): with forecast_newest_only every message still
    enters the history but one forecast is made, for the newest; without it, one forecast per message."""
    from nav_msgs.msg import Odometry
    from rclpy.parameter import Parameter

    from lhdyn_ros.node.predictor_node import PredictorNode
    from lhdyn_ros.tools.replay import QOS, motor_msg, odometry_msg

    topic = f"/odom_queue_test_{int(newest_only)}"
    trace = tmp_path_factory.mktemp("trace") / "trace.npz"
    node = PredictorNode(namespace="queue_test", parameter_overrides=[
        Parameter("model_path", value=node_model), Parameter("odom_topic", value=topic),
        Parameter("motor_topic", value="/motor_queue_test"), Parameter("motor_stale_s", value=1e3),
        Parameter("forecast_newest_only", value=newest_only), Parameter("trace_path", value=str(trace))])
    pub = ros_client.create_publisher(Odometry, topic, QOS)
    try:
        flight = load_flights([BAG], seconds=1.0)[0]
        base, dt_ns = 10**18, 10_000_000
        node.on_motors(motor_msg(flight.u[0]))
        for i in range(30):  # history filled by direct calls (nothing queued)
            node.on_odometry(odometry_msg(flight, i, base + i * dt_ns))
        before = dict(node.health.counts)
        assert before["forecasts"] >= 10 and before.get("odometry_superseded", 0) == 0
        plan_pub = ros_client.create_publisher(Float32MultiArray, "/queue_test/predictor_node/planned_controls", QOS)
        assert ros_client.wait_for({pub: 1, plan_pub: 1}, 20)
        time.sleep(0.5)  # the node's readers match the writers
        for value in (600.0, 700.0):  # two plans queue up too: the newest is used
            plan_pub.publish(convert.multiarray_out(np.full((60, 4), value), ["step", "motor"]))
        for i in range(30, 35):  # five messages queue up while the node is not spinning
            pub.publish(odometry_msg(flight, i, base + i * dt_ns))
        time.sleep(0.5)

        def delta(key):
            return node.health.counts.get(key, 0) - before.get(key, 0)
        end = time.monotonic() + 10
        while delta("odometry") == 0 and time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.2)
        if newest_only:  # one callback: all five in the ring, one forecast, for the newest stamp, with the newest plan
            assert delta("odometry") == 5 and delta("forecasts") == 1 and delta("odometry_superseded") == 4
            assert delta("forecasts_with_plan") == 1 and np.all(node.fc.plan == 700.0)
        else:
            assert delta("odometry") == 1 and delta("forecasts") == 1
            while delta("odometry") < 5 and time.monotonic() < end:
                rclpy.spin_once(node, timeout_sec=0.2)
            assert delta("forecasts") == 5 and delta("odometry_superseded") == 0
        newest = base + 34 * dt_ns
        assert node.ring.count == 35 and node.ring.newest_t == pytest.approx(newest * 1e-9)
        assert convert.stamp_to_ns(node.latest_path().header.stamp) == newest
        assert np.all(np.isfinite(convert.path_positions(node.latest_path())))
    finally:
        ros_client.destroy_publisher(pub)
        ros_client.destroy_publisher(plan_pub)
        forecasts = node.health.counts.get("forecasts", 0)
        node.destroy_node()
    # trace_path: one row per published forecast, times in order (callback <= compute <= published)
    tr = np.load(trace)
    assert len(tr["stamp_ns"]) == forecasts and tr["stamp_ns"][-1] == newest
    assert np.all(np.diff(tr["times"], axis=1) >= 0)
