"""Candidate batches taken, computed and answered by the candidate process (lhdyn_ros/node/candidate_process.py):
the bytes it publishes are the in-process answer's, one batch at a time; its death or hang ends it and starts
another (a bounded number of times, then candidates are refused); the node's stop and the node's SIGKILL leave
no process and no shared memory behind, while odometry forecasts go on."""
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from rclpy.serialization import deserialize_message, serialize_message
from std_msgs.msg import Float32MultiArray

from lhdyn_ros.node import convert
from lhdyn_ros.tools.replay import ReplayClient, launch, load_flights, stop

pytestmark = pytest.mark.ros
BAG = Path(__file__).resolve().parents[1] / "bags" / "flight_000_lemniscate"  # conftest.SAMPLE_BAG


def _gone(pid: int) -> bool:
    """Whether process ``pid`` has ended (a zombie waiting for a parent that does not reap counts as ended)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (FileNotFoundError, ProcessLookupError):
        return True
    return fields[0] in ("Z", "X")


def _children(pid: int) -> list[int]:
    kids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int(d.joinpath("stat").read_text().rsplit(")", 1)[1].split()[1])
            except (FileNotFoundError, ProcessLookupError, IndexError):
                continue
            if ppid == pid:
                kids.append(int(d.name))
    return kids


def _wait(cond, timeout: float, spin=None) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        if spin is not None:
            spin(0.1)
        else:
            time.sleep(0.05)
    return cond()


@pytest.fixture(scope="module", autouse=True)
def own_domain():
    """This module's nodes on a DDS domain of their own: a SIGKILLed participant stays in the others'
    discovery until its lease ends (20 s), and its endpoints would match the next tests' clients."""
    before = os.environ["ROS_DOMAIN_ID"]
    os.environ["ROS_DOMAIN_ID"] = str(200 + os.getpid() % 30)
    yield
    os.environ["ROS_DOMAIN_ID"] = before


@pytest.fixture(scope="module")
def ros_client(own_domain):
    rclpy.init()
    client = ReplayClient()
    yield client
    client.destroy_node()
    rclpy.shutdown()


def test_published_answer_is_the_in_process_answer_byte_for_byte(ros_client, node_model):
    """A node in this process, its history filled by direct calls, requests published over DDS: the candidate
    process publishes exactly the bytes of the Forecaster's in-process answer; a batch arriving while one is
    in flight is refused as busy; the node's stop ends the process and unlinks the shared memory."""
    from rclpy.parameter import Parameter

    from lhdyn_ros.node.predictor_node import PredictorNode
    from lhdyn_ros.tools.replay import motor_msg, odometry_msg

    node = PredictorNode(namespace="cand_test", parameter_overrides=[
        Parameter("model_path", value=node_model), Parameter("odom_topic", value="/odom_cand_test"),
        Parameter("motor_topic", value="/motor_cand_test"), Parameter("motor_stale_s", value=1e3),
        Parameter("max_candidates", value=64)])
    answers = node._candidate_process
    segment = Path(f"/dev/shm/{answers.segment}")
    topic = node.resolve_topic_name("~/candidate_forecasts")
    assert topic == "/cand_test/predictor_node/candidate_forecasts"
    got = []
    sub = ros_client.create_subscription(Float32MultiArray, topic, got.append, 10, raw=True)
    pub = ros_client.create_publisher(Float32MultiArray, "/cand_test/predictor_node/candidates", 10)
    try:
        assert segment.exists() and answers.ready.wait(60), answers.failure
        assert _wait(lambda: sub.get_publisher_count() >= 1 and pub.get_subscription_count() >= 1, 20,
                     ros_client.spin_for)
        flight = load_flights([BAG], seconds=1.0)[0]
        node.on_motors(motor_msg(flight.u[0]))
        for i in range(30):
            node.on_odometry(odometry_msg(flight, i, 10**18 + i * 10_000_000))
        rng = np.random.default_rng(3)
        cand = (flight.u[0] * rng.uniform(0.9, 1.1, size=(64, 600, 4))).astype(np.float32)
        raw = serialize_message(convert.multiarray_out(cand, ["batch#5", "step", "motor"]))
        pub.publish(raw)
        pub.publish(raw)  # the first is still computing (or being published): refused at once
        assert _wait(lambda: got, 60, ros_client.spin_for), (answers.failure, node.health.counts)
        assert _wait(lambda: node.health.counts.get("candidate_batches") == 1, 10)
        assert node.health.counts.get("candidates_busy") == 1, node.health.counts
        # larger than the largest valid request (K 65 > max_candidates 64, and a label): refused by the process
        big = np.concatenate([cand, cand[:1]])
        pub.publish(serialize_message(convert.multiarray_out(big, ["x" * 4096, "step", "motor"])))
        assert _wait(lambda: node.health.counts.get("candidates_bad") == 1, 20, ros_client.spin_for)
        assert "larger than the largest valid request" in node.health.message
        want = node.fc.candidates(convert.RawMultiArray(raw), time.monotonic())
        assert want.states.shape == (64, 600, 13)
        labels = ["batch#5", "step", "state"]
        # the bytes the in-process path published (header written by the node, data straight from the engine)
        assert got[0] == convert.multiarray_header(want.states.shape, labels) + want.states.tobytes()
        assert deserialize_message(got[0], Float32MultiArray) == convert.multiarray_out(want.states, labels)
        pid = answers.pid
    finally:
        ros_client.destroy_subscription(sub)
        ros_client.destroy_publisher(pub)
        node.destroy_node()
    assert _gone(pid) and answers.proc.returncode == 0 and not segment.exists()


def test_candidate_process_killed_is_started_again_and_answers_forecasts_go_on(tmp_path, node_model, make_feeder,
                                                                              ros_client):
    """SIGKILL of the candidate process: the node logs and shows it (ERROR once, /diagnostics), starts another
    one, which answers the next batch, and its odometry forecasts go on meanwhile; at the node's stop nothing
    is left (no child process, no shared memory)."""
    log = tmp_path / "node.log"
    proc = launch([sys.executable, "-m", "lhdyn_ros.node.predictor_node", "--ros-args",
                   "-p", f"model_path:={node_model}", "-p", "diagnostics_period_s:=0.3"], log)
    client = ros_client
    got = []
    sub = client.create_subscription(Float32MultiArray, "/predictor_node/candidate_forecasts", got.append, 10)
    pub = client.create_publisher(Float32MultiArray, "/predictor_node/candidates", 10)
    try:
        assert client.wait_for({client.pub_odom: 1, client.pub_motor: 1}, 60), log.read_text()
        feeder = make_feeder(client)
        running = lambda: feeder.diag.get("candidate_process", "").startswith("running")  # noqa: E731
        assert _wait(running, 60, client.spin_for), (feeder.diag, log.read_text()[-2000:])
        child = int(feeder.diag["candidate_process"].rsplit(" ", 1)[1])
        segment = Path(feeder.diag["candidate_buffer"])
        assert segment.exists() and child in _children(proc.pid)
        os.kill(child, signal.SIGKILL)
        assert feeder.forecasts_during(1.0) > 40, log.read_text()[-2000:]
        assert _wait(lambda: feeder.diag.get("candidate_restarts") == "1 of 3", 10, client.spin_for), feeder.diag
        assert _wait(lambda: running() and not feeder.diag["candidate_process"].endswith(f" {child}"), 60,
                     client.spin_for), (feeder.diag, log.read_text()[-2000:])
        again = int(feeder.diag["candidate_process"].rsplit(" ", 1)[1])
        assert again in _children(proc.pid) and _gone(child)
        assert _wait(lambda: sub.get_publisher_count() >= 1 and pub.get_subscription_count() >= 1, 20,
                     client.spin_for)
        client.spin_for(1.0)  # the new reader matches this writer
        cand = np.tile(feeder.f.u[0], (4, 60, 1)).astype(np.float32)
        for _ in range(5):  # on a loaded machine the odometry may have a gap just when the batch arrives
            feeder.run(0.5)
            pub.publish(convert.multiarray_out(cand, ["after_kill", "step", "motor"]))
            feeder.run(1.0)
            if _wait(lambda: got, 5, client.spin_for):
                break
        assert _wait(lambda: got and feeder.count("candidate_batches") == 1, 10, client.spin_for), \
            (feeder.diag, log.read_text()[-2000:])
        assert got[0].layout.dim[0].label == "after_kill" and len(got[0].data) == 4 * 60 * 13
        assert proc.poll() is None
        assert feeder.count("candidate_process_failed") == 1
        assert log.read_text().count("was killed by SIGKILL; started again (1 of 3)") == 1
        kids = _children(proc.pid)
    finally:
        client.destroy_subscription(sub)
        client.destroy_publisher(pub)
        code = stop(proc)
    assert code == 0, log.read_text()[-2000:]
    assert not segment.exists()
    # the resource tracker ends when it sees the node's end of its pipe close
    assert _wait(lambda: all(_gone(k) for k in kids), 10), (kids, log.read_text()[-2000:])


def test_hung_candidate_process_is_ended_and_after_the_last_restart_candidates_are_refused(ros_client, node_model):
    """A candidate process that does not answer its batch is ended (its batch refused, counted), and started
    again within the restarts allowed; when none is left the node itself takes ``~/candidates`` and refuses
    each batch naming the cause (one ERROR per failure), and stops with nothing left behind."""
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from lhdyn_ros.node.predictor_node import PredictorNode
    from lhdyn_ros.tools.replay import motor_msg, odometry_msg

    node = PredictorNode(namespace="cand_hang", parameter_overrides=[
        Parameter("model_path", value=node_model), Parameter("odom_topic", value="/odom_cand_hang"),
        Parameter("motor_topic", value="/motor_cand_hang"), Parameter("motor_stale_s", value=1e3),
        Parameter("max_candidates", value=512)])
    cp = node._candidate_process
    cp.max_restarts = 1
    segment = Path(f"/dev/shm/{cp.segment}")
    pub = ros_client.create_publisher(Float32MultiArray, "/cand_hang/predictor_node/candidates", 10)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    pids = []
    try:
        assert cp.ready.wait(60), cp.failure
        assert _wait(lambda: pub.get_subscription_count() >= 1, 20, ros_client.spin_for)
        ros_client.spin_for(1.0)
        flight = load_flights([BAG], seconds=1.0)[0]
        node.on_motors(motor_msg(flight.u[0]))
        for i in range(30):
            node.on_odometry(odometry_msg(flight, i, 10**18 + i * 10_000_000))
        cand = np.tile(flight.u[0], (512, 600, 1)).astype(np.float32)  # seconds of compute
        pids.append(cp.pid)
        pub.publish(convert.multiarray_out(cand, ["hang", "step", "motor"]))
        assert _wait(lambda: cp.computing is not None, 20, ros_client.spin_for), node.health.counts
        time.sleep(0.5)
        cp.check(timeout=0.0)  # computing: its CPU time advances, so it is not hung
        assert cp.computing is not None and node.health.counts.get("candidate_process_failed") is None
        os.kill(cp.pid, signal.SIGSTOP)
        cp.check(timeout=0.0)  # the CPU time it used up to the stop
        time.sleep(0.3)
        cp.check(timeout=0.0)  # none since: hung
        assert _wait(lambda: node.health.counts.get("candidate_process_failed") == 1, 10)
        assert "made no progress on its batch for 0 s: ended; started again (1 of 1), the batch it computed " \
               "dropped" in node.health.message
        assert node.health.counts.get("candidates_unavailable") == 1 and "candidate_batches" not in node.health.counts
        assert _wait(lambda: cp.ready.is_set(), 60) and cp.pid != pids[0] and _gone(pids[0])
        pids.append(cp.pid)
        os.kill(cp.pid, signal.SIGKILL)  # the last restart is spent: candidates are over
        assert _wait(lambda: cp.failure is not None, 10)
        assert "was killed by SIGKILL" in cp.failure and node.health.counts.get("candidate_process_failed") == 2
        assert "candidates are refused until the node is restarted" in node.health.message
        node.publish_diagnostics()  # takes ~/candidates itself
        assert _wait(lambda: pub.get_subscription_count() >= 1, 20, lambda t: executor.spin_once(t))
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            executor.spin_once(0.05)
        pub.publish(convert.multiarray_out(cand[:4, :60], ["late", "step", "motor"]))
        assert _wait(lambda: node.health.counts.get("candidates_unavailable") == 2, 20,
                     lambda t: executor.spin_once(t)), node.health.counts
        assert "was killed by SIGKILL; candidates are refused" in node.health.message
        assert node.health.values["candidate_process"].startswith("failed: ")
    finally:
        ros_client.destroy_publisher(pub)
        executor.remove_node(node)
        node.destroy_node()
    assert all(_gone(k) for k in pids) and not segment.exists()


def test_sigkill_of_the_node_leaves_no_process_or_shared_memory(tmp_path, node_model):
    """The node killed by SIGKILL: the candidate process sees its socket close and exits, and the resource
    tracker unlinks the shared memory."""
    log = tmp_path / "node.log"
    proc = launch([sys.executable, "-m", "lhdyn_ros.node.predictor_node", "--ros-args",
                   "-p", f"model_path:={node_model}"], log)
    try:
        segments = lambda: [p for p in Path("/dev/shm").glob(f"lhdyn_candidates_{proc.pid}_*")]  # noqa: E731
        kids = lambda: [k for k in _children(proc.pid) if not _gone(k)]  # noqa: E731
        # the candidate process and the resource tracker
        assert _wait(lambda: segments() and len(kids()) >= 2, 60), log.read_text()[-2000:]
        children, segment = kids(), segments()[0]
        time.sleep(1.0)
    finally:
        proc.kill()
        proc.wait(10)
    assert _wait(lambda: all(_gone(k) for k in children) and not segment.exists(), 15), \
        ([(k, _gone(k)) for k in children], segment.exists(), log.read_text()[-2000:])


def test_candidate_process_refuses_when_full_and_when_oversize():
    """The process's own refusals, before the node sees a request: larger than a slot (``oversize``), both
    slots taken (``busy``); a slot is free again once released."""
    import mmap
    import socket
    from multiprocessing.connection import Connection

    from lhdyn_ros.node.candidate_process import _Child

    a, b = socket.socketpair()
    node_end, child_end = Connection(a.detach()), Connection(b.detach())
    buf = mmap.mmap(-1, 100 + 2 * 64)
    child = _Child(child_end, buf, 100, 64)
    child.on_request(b"x" * 65)
    assert node_end.recv() == ("oversize", 65)
    child.on_request(b"a" * 10)
    child.on_request(b"b" * 20)
    assert node_end.recv() == ("request", 1, 0, 10) and node_end.recv() == ("request", 2, 1, 20)
    assert buf[100:110] == b"a" * 10 and buf[164:184] == b"b" * 20
    child.on_request(b"c" * 5)
    assert node_end.recv() == ("busy",)
    assert child._slot(1, free=True) == (100, 10)
    child.on_request(b"d" * 5)
    assert node_end.recv() == ("request", 3, 0, 5) and buf[100:105] == b"d" * 5
    node_end.close()
    child_end.close()


def test_a_checkpoint_replaced_under_the_node_is_not_served_by_a_restarted_candidate_process(tmp_path, node_model):
    """The candidate process loads the node's checkpoint itself: one started again after the file was replaced
    refuses to serve (it would forecast with another model than the node's), says so, and is not restarted."""
    import shutil

    from rclpy.parameter import Parameter

    from lhdyn_ros.node.predictor_node import PredictorNode

    model = tmp_path / "model.pt"
    shutil.copyfile(node_model, model)
    node = PredictorNode(namespace="cand_replaced", parameter_overrides=[
        Parameter("model_path", value=str(model)), Parameter("odom_topic", value="/odom_cand_replaced"),
        Parameter("motor_topic", value="/motor_cand_replaced")])
    cp = node._candidate_process
    segment = Path(f"/dev/shm/{cp.segment}")
    try:
        assert cp.ready.wait(60), cp.failure
        first = cp.pid
        model.write_bytes(model.read_bytes() + b"\0")  # another file at the same path
        os.kill(first, signal.SIGKILL)
        assert _wait(lambda: cp.failure is not None, 60), node.health.counts
        assert "the checkpoint was replaced since the node loaded it" in cp.failure and str(model) in cp.failure
        assert cp.restarts == 1 and node.health.counts.get("candidate_process_failed") == 2
        assert "candidates are refused until the node is restarted" in node.health.message
        second = cp.pid
        assert second != first and _wait(lambda: _gone(second), 10)
    finally:
        node.destroy_node()
    assert not segment.exists()
