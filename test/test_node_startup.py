"""predictor_node start-up: a missing or incompatible model keeps the node up, reporting the cause."""
import sys
import time

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticStatus
from nav_msgs.srv import GetPlan

from lhdyn_ros.tools.replay import ReplayClient, launch, stop

pytestmark = pytest.mark.ros


@pytest.mark.parametrize("kind", ["missing", "incompatible"])
def test_bad_model_keeps_node_up_and_reports_it(tmp_path, kind, make_feeder):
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
        feeder = make_feeder(client)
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
        # candidates: candidate_node runs without a model too, and refuses each batch naming the cause
        from std_msgs.msg import Float32MultiArray

        from lhdyn_ros.node import convert
        pub = client.create_publisher(Float32MultiArray, "/predictor_node/candidates", 10)
        assert client.wait_for({pub: 1}, 60), log.read_text()
        client.spin_for(0.5)
        pub.publish(convert.multiarray_out(np.full((2, 60, 4), 800.0, np.float32), ["c", "step", "motor"]))
        feeder.settle(0.8)
        assert feeder.diag["candidate_node"].startswith("running, pid ")
        refusals = [line for line in log.read_text().splitlines() if "candidates ignored: model:" in line]
        assert len(refusals) == 1 and "[candidate_node]" in refusals[0] and reason in refusals[0], log.read_text()
    finally:
        stop(proc)
        if rclpy.ok():
            rclpy.shutdown()


def test_parameters_are_described_and_read_only(tmp_path, node_model):
    """A real rclpy parameter client against the node: descriptors carry the ranges and choices, and a
    runtime set of any parameter is refused (the node reads them once at start-up)."""
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient

    log = tmp_path / "node.log"
    proc = launch([sys.executable, "-m", "lhdyn_ros.node.predictor_node", "--ros-args",
                   "-p", f"model_path:={node_model}"], log)
    rclpy.init()
    node = Node("param_test_client")
    try:
        cli = AsyncParameterClient(node, "predictor_node")
        assert cli.wait_for_services(timeout_sec=60.0), log.read_text()
        end = time.monotonic() + 2.0  # the services' response writers match this client's readers a little later
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.05)

        def call(fut):  # answered once the node spins, after loading its model
            rclpy.spin_until_future_complete(node, fut, timeout_sec=60.0)
            assert fut.done(), log.read_text()
            return fut.result()
        desc = {d.name: d for d in call(cli.describe_parameters(["horizon", "twist_frame", "max_gap_s"])).descriptors}
        assert desc["horizon"].read_only and desc["horizon"].integer_range[0].to_value == 1000
        assert desc["twist_frame"].additional_constraints == "one of: body, world"
        assert desc["max_gap_s"].floating_point_range[0].from_value == 0.001
        results = call(cli.set_parameters([Parameter("horizon", value=30), Parameter("twist_frame", value="world")]))
        assert [r.successful for r in results.results] == [False, False]
        assert all("read-only" in r.reason for r in results.results), results
        values = call(cli.get_parameters(["horizon", "twist_frame"])).values
        assert (values[0].integer_value, values[1].string_value) == (60, "body")
        assert proc.poll() is None
    finally:
        node.destroy_node()
        stop(proc)
        rclpy.shutdown()


@pytest.mark.parametrize("arg, text", [("horizon:=0", "parameter horizon"), ("twist_frame:=up", "one of: body, world"),
                                       ("max_gap_s:=1", "parameter max_gap_s")])
def test_bad_parameter_value_exits_with_one_line(tmp_path, arg, text):
    import subprocess

    from lhdyn_ros import resources
    r = subprocess.run([sys.executable, "-m", "lhdyn_ros.node.predictor_node", "--ros-args", "-p", arg],
                       env=resources.loopback_env(), capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    errors = [line for line in r.stderr.splitlines() if line.startswith("predictor_node: error:")]
    assert len(errors) == 1 and text in errors[0], r.stderr
    assert "Traceback" not in r.stderr


_SPIN_SCRIPT = """
import os, signal, sys, time
from rclpy.node import Node
from lhdyn_ros.node import spin

def interrupted_take(node):
    if sys.argv[1] == "ctrl-c":
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(5)
        except KeyboardInterrupt:
            pass  # what a take in flight does with it: swallowed, and a conversion error raised instead
    raise RuntimeError("Unable to convert call argument '0' to Python object")

sys.exit(spin.run("probe", sys.argv, lambda: Node("probe"), interrupted_take))
"""


@pytest.mark.parametrize("how, code", [("ctrl-c", 0), ("fault", 1)])
def test_a_take_broken_by_ctrl_c_is_a_clean_stop_and_without_one_a_fault(how, code):
    """rclpy's take can raise instead of KeyboardInterrupt when Ctrl-C lands inside it: after a Ctrl-C the
    node's exit code is 0; the same exception with no Ctrl-C is a fault with its traceback."""
    import subprocess

    from lhdyn_ros import resources
    r = subprocess.run([sys.executable, "-c", _SPIN_SCRIPT, how], env=resources.loopback_env(),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == code, r.stderr
    assert ("Traceback" in r.stderr) == (code != 0), r.stderr
