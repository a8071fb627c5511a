"""predictor_node start-up: a missing or incompatible model keeps the node up, reporting the cause."""
import sys

import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticStatus
from nav_msgs.srv import GetPlan

from lhdyn_ros.node.replay import ReplayClient, launch, stop

from test_node_robust import Feeder

pytestmark = pytest.mark.ros


@pytest.mark.parametrize("kind", ["missing", "incompatible"])
def test_bad_model_keeps_node_up_and_reports_it(tmp_path, kind):
    log = tmp_path / "node.log"
    missing = tmp_path / "nope.pt"
    if kind == "incompatible":
        missing.write_bytes(b"not a torch checkpoint")
    reason = "does not exist" if kind == "missing" else "not a readable lhdyn checkpoint"
    proc = launch([sys.executable, "-m", "lhdyn_ros.node.predictor_node", "--ros-args",
                   "-p", f"model_path:={missing}", "-p", "diagnostics_period_s:=0.3"], log)
    try:
        rclpy.init()
        client = ReplayClient()
        assert client.wait_for({client.pub_odom: 1}, 60), log.read_text()
        feeder = Feeder(client)
        n = feeder.forecasts_during(0.6)
        feeder.settle(0.8)
        assert proc.poll() is None, log.read_text()
        assert n == 0
        assert feeder.diag.get("level") == DiagnosticStatus.ERROR, feeder.diag
        assert reason in feeder.diag["message"] and str(missing) in feeder.diag["message"]
        cli = client.create_client(GetPlan, "/predictor_node/get_forecast")
        assert cli.wait_for_service(timeout_sec=10.0)
        fut = cli.call_async(GetPlan.Request())
        rclpy.spin_until_future_complete(client, fut, timeout_sec=10.0)
        assert fut.result() is not None and len(fut.result().plan.poses) == 0
        assert reason in log.read_text()
    finally:
        stop(proc)
        if rclpy.ok():
            rclpy.shutdown()
