"""candidate_node (lhdyn_ros/node/candidate_node.py): its answer is the in-process
``ForecastEngine.forecast_candidates`` result for the same history, requests that arrive while a batch computes
wait (the newest) or are refused, bad requests are refused naming the cause, a hung batch is detected from
its thread's CPU time, and predictor_node starts it again when it dies (a bounded number of times)."""
from __future__ import annotations

import os
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from rclpy.executors import SingleThreadedExecutor
from rclpy.serialization import serialize_message
from ros_helpers import diverging, domain_of_module, feed, spinner
from std_msgs.msg import Float32MultiArray

from lhdyn_ros.node import convert, parameters
from lhdyn_ros.node.candidate_node import EXIT_HUNG, Spawner, Watchdog
from lhdyn_ros.tools.replay import launch, load_flights, motor_msg, odometry_msg, stop

BAG = Path(__file__).resolve().parents[1] / "bags" / "flight_000_lemniscate"  # conftest.SAMPLE_BAG


# ----------------------------------------------------------------------------------- without processes
class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_watchdog_takes_a_batch_without_cpu_progress_as_hung_and_a_slow_one_not():
    clock, cpu = FakeClock(), [5.0]
    w = Watchdog(120.0, lambda: cpu[0], clock)
    clock.t = 1000.0
    assert not w.hung()  # no batch: never hung
    w.begin()
    for _ in range(10):  # a slow batch: little CPU time, but some, every 100 s
        clock.t += 100.0
        cpu[0] += 0.01
        assert not w.hung()
    clock.t += 120.0  # no CPU time for 120 s: not yet over
    assert not w.hung()
    clock.t += 0.5
    assert w.hung()
    w.end()
    assert not w.hung()
    w.begin()  # a new batch starts its own count
    clock.t += 60.0
    assert not w.hung()


def test_watchdog_with_an_unreadable_cpu_time_counts_from_the_batch_start():
    clock = FakeClock()
    w = Watchdog(10.0, lambda: None, clock)
    w.begin()
    clock.t = 9.0
    assert not w.hung()
    clock.t = 10.5
    assert w.hung()


class FakeProcess:
    """What :class:`Spawner` uses of a Popen: ``pid``, ``poll()``, ``returncode``, ``send_signal``, ``wait``."""

    def __init__(self, pid: int):
        self.pid, self.returncode, self.signals = pid, None, []

    def poll(self):
        return self.returncode

    def send_signal(self, sig):
        self.signals.append(sig)
        self.returncode = 0

    def wait(self, timeout=None):
        return self.returncode


def test_spawner_starts_a_child_that_ended_again_at_most_max_restarts_times():
    started = []

    def popen(argv, **kw):
        started.append((argv, kw["env"]["PYTHONPATH"]))
        return FakeProcess(100 + len(started))
    s = Spawner(["candidate_node", "--ros-args"], max_restarts=2, popen=popen)
    assert s.status() == "running, pid 101" and s.check() is None
    repo = str(Path(__file__).resolve().parents[1])
    assert started[0][1].split(os.pathsep)[0] == repo  # the child imports this package
    s.proc.returncode = -signal.SIGKILL
    assert s.check() == "candidate_node (pid 101) was killed by SIGKILL; started again (1 of 2)"
    assert s.status() == "running, pid 102" and s.check() is None
    s.proc.returncode = EXIT_HUNG
    assert s.check() == ("candidate_node (pid 102) ended itself: a batch made no progress (exit code 3); "
                         "started again (2 of 2)")
    s.proc.returncode = 1
    assert s.check() == "candidate_node (pid 103) exited with code 1; not started again (2 restarts)"
    assert s.status().startswith("failed: candidate_node (pid 103) exited with code 1") and len(started) == 3
    assert s.check() is None  # nothing more to say
    s.close()


def test_spawner_stops_its_child_with_sigint():
    s = Spawner(["x"], popen=lambda argv, **kw: FakeProcess(7))
    proc = s.proc
    s.close()
    assert proc.signals == [signal.SIGINT] and s.proc is None


def test_parameters_passed_on_the_command_line_keep_their_type():
    """predictor_node passes candidate_node's parameters as ``-p name:=value``: YAML scalars of their type."""
    assert parameters.yaml_value(1e-05) == "1.0e-05" and parameters.yaml_value(0.05) == "0.05"
    assert parameters.yaml_value("") == '""' and parameters.yaml_value(True) == "true"
    args = parameters.ros_args(parameters.defaults(), parameters.CANDIDATE)
    names = [a.split(":=")[0] for a in args[1::2]]
    assert set(names) == {p.name for p in parameters.records(parameters.CANDIDATE)}
    assert "publish_mode" not in names and "candidates_topic" in names
    assert "candidates_topic" not in parameters.defaults(parameters.PREDICTOR)


# ------------------------------------------------------------------------------ a node in this process
@pytest.fixture(scope="module", autouse=True)
def own_domain():
    """This module's nodes on a DDS domain of their own: a SIGKILLed participant stays in the others'
    discovery until its lease ends (20 s), and its endpoints would match the next tests' clients."""
    yield from domain_of_module(90, 10)



@pytest.fixture(scope="module")
def cand(ros_client, node_model):
    """A CandidateNode in this process (its history filled by direct calls, requests over DDS), spun with the
    client by one executor."""
    from rclpy.parameter import Parameter

    from lhdyn_ros.node.candidate_node import CandidateNode

    node = CandidateNode(namespace="cand_test", parameter_overrides=[
        Parameter("model_path", value=node_model), Parameter("odom_topic", value="/odom_cand_test"),
        Parameter("motor_topic", value="/motor_cand_test"), Parameter("motor_stale_s", value=1e3),
        Parameter("candidates_topic", value="/cand_test/candidates"),
        Parameter("candidate_forecasts_topic", value="/cand_test/candidate_forecasts"),
        Parameter("max_candidates", value=64)])
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    executor.add_node(ros_client)
    got = []
    ros_client.create_subscription(Float32MultiArray, "/cand_test/candidate_forecasts", got.append, 10, raw=True)
    pub = ros_client.create_publisher(Float32MultiArray, "/cand_test/candidates", 10)

    spin_until = spinner(executor)
    assert spin_until(lambda: pub.get_subscription_count() >= 1 and node.pub.get_subscription_count() >= 1)
    spin_until(lambda: False, 1.0)  # the readers match the writers a little after the reverse
    yield node, pub, got, spin_until
    executor.remove_node(ros_client)
    executor.remove_node(node)
    node.destroy_node()


def _feed(node, n=30):
    return feed(node, BAG, n)


def _request(controls, label):
    return serialize_message(convert.multiarray_out(controls, [label, "step", "motor"]))


@pytest.mark.ros
def test_answer_is_the_in_process_forecast_candidates_result_for_the_same_history(cand, node_model):
    from lhdyn_ros.engine import load_engine

    node, pub, got, spin_until = cand
    before = node.health.counts.get("candidates_not_ready", 0)
    pub.publish(_request(np.full((2, 60, 4), 800.0, np.float32), "early"))  # no odometry yet
    assert spin_until(lambda: node.health.counts.get("candidates_not_ready", 0) == before + 1)
    assert not got
    flight = _feed(node)
    rng = np.random.default_rng(3)
    controls = (flight.u[0] * rng.uniform(0.9, 1.1, size=(64, 60, 4))).astype(np.float32)
    n = len(got)
    pub.publish(_request(controls, "batch#5"))
    assert spin_until(lambda: len(got) == n + 1), node.health.counts
    rows = node.fc.history_rows(node.fc.ring.newest_t, time.monotonic())  # no odometry since: the same history
    engine, _ = load_engine(node_model)
    want = engine.forecast_candidates(rows, controls.astype(np.float64))
    head = convert.multiarray_header((64, 60, 13), ["batch#5", "step", "state"])
    assert got[n][:len(head)] == head and len(got[n]) == len(head) + 64 * 60 * 13 * 4
    answer = np.frombuffer(got[n][len(head):], dtype="<f4").reshape(64, 60, 13)
    np.testing.assert_allclose(answer, want, rtol=1e-5, atol=1e-5)
    # and byte for byte what the node's own forecaster computes in process
    req = node.fc.candidate_request(_request(controls, "batch#5"), time.monotonic())
    assert answer.tobytes() == node.fc.compute_candidates(req).states.tobytes()
    assert node.health.counts["candidate_batches"] >= 1 and node.health.message == "answering candidates"


@pytest.mark.ros
def test_requests_while_a_batch_computes_wait_the_newest_or_are_refused(cand):
    """With ``candidate_pending`` the newest request waits (an older waiting one is replaced and counted);
    without, it is refused at once. A gate holds the batch thread so the order is the test's, not the
    scheduler's."""
    node, pub, got, spin_until = cand
    flight = _feed(node)
    controls = np.tile(flight.u[0], (4, 60, 1)).astype(np.float32)
    gate, compute = threading.Event(), node.fc.compute_candidates
    node.fc.compute_candidates = lambda req, out=None: (gate.wait(30), compute(req, out))[1]
    counts = node.health.counts
    n, superseded, busy = len(got), counts.get("candidates_superseded", 0), counts.get("candidates_busy", 0)
    try:
        pub.publish(_request(controls, "first"))
        assert spin_until(lambda: node._busy)
        requests = counts["candidate_requests"]
        pub.publish(_request(controls, "second"))
        pub.publish(_request(controls, "third"))
        assert spin_until(lambda: counts["candidate_requests"] == requests + 2)
        assert counts.get("candidates_superseded", 0) == superseded + 1
        assert "dropped candidates second: third arrived while it waited" in node.health.message
        node.p["candidate_pending"] = False
        pub.publish(_request(controls, "fourth"))  # "third" waits, "first" computes: refused
        assert spin_until(lambda: counts.get("candidates_busy", 0) == busy + 1)
        gate.set()
        assert spin_until(lambda: len(got) == n + 2 and not node._busy and node._next is None)
    finally:
        gate.set()
        node.fc.compute_candidates = compute
        node.p["candidate_pending"] = True
    labels = [convert.RawMultiArray(m).layout.dim[0].label for m in got[n:]]
    assert labels == ["first", "third"]


@pytest.mark.ros
@pytest.mark.parametrize("shape, label, key, text", [
    ((65, 60, 4), "many", "candidates_bad", "max_candidates 64"),    # the largest valid request is K 64
    ((2, 601, 4), "long", "candidates_bad", "601 steps"),
    ((2, 60, 4), "nan", "candidates_bad", "non-finite"),
    ((240,), "flat", "candidates_bad", "1 dims"),
])
def test_bad_requests_are_refused_naming_the_cause(cand, shape, label, key, text):
    node, pub, got, spin_until = cand
    _feed(node)
    controls = np.full(shape, np.nan if label == "nan" else 800.0, np.float32)
    labels = [label, "step", "motor"][:len(shape)]
    n, before = len(got), node.health.counts.get(key, 0)
    pub.publish(serialize_message(convert.multiarray_out(controls, labels)))
    assert spin_until(lambda: node.health.counts.get(key, 0) == before + 1), node.health.counts
    assert text in node.health.message, node.health.message
    assert len(got) == n


@pytest.mark.ros
def test_candidates_over_the_memory_bound_are_refused_naming_it(cand):
    node, pub, got, spin_until = cand
    _feed(node)
    p = node.p
    before = node.health.counts.get("candidates_too_large", 0)
    saved = p["candidate_memory_mb"]
    p["candidate_memory_mb"] = 4
    try:
        pub.publish(_request(np.full((64, 600, 4), 800.0, np.float32), "big"))
        assert spin_until(lambda: node.health.counts.get("candidates_too_large", 0) == before + 1)
    finally:
        p["candidate_memory_mb"] = saved
    assert "over candidate_memory_mb 4 MiB" in node.health.message


@pytest.mark.ros
def test_non_finite_results_are_refused_as_the_models_fault(cand):
    from diagnostic_msgs.msg import DiagnosticStatus

    node, pub, got, spin_until = cand
    flight = _feed(node)
    n = len(got)
    assert diverging(node, lambda: pub.publish(_request(np.tile(flight.u[0], (3, 60, 1)).astype(np.float32),
                                                        "diverges")), spin_until)
    assert node.health.level == DiagnosticStatus.ERROR and "not finite from finite inputs" in node.health.message
    assert len(got) == n


@pytest.mark.ros
def test_a_hung_batch_is_seen_from_its_threads_cpu_time_and_ends_the_node(cand):
    """The node's timer asks its watchdog (here with a fake CPU-time reader and clock) and ends a hung node."""
    node, pub, got, spin_until = cand
    clock, cpu, ended = FakeClock(), [1.0], []
    saved = node.watchdog, node.on_hung
    node.watchdog, node.on_hung = Watchdog(120.0, lambda: cpu[0], clock), lambda: ended.append(clock.t)
    try:
        node.watchdog.begin()
        clock.t, cpu[0] = 100.0, 1.5
        node.on_timer()
        clock.t = 219.0
        node.on_timer()
        assert not ended
        clock.t = 221.0
        node.on_timer()
        assert ended == [221.0]
    finally:
        node.watchdog, node.on_hung = saved


@pytest.mark.ros
def test_the_real_cpu_time_reader_sees_the_batch_thread_work(cand):
    from lhdyn_ros.node.candidate_node import thread_cpu_s

    node = cand[0]
    assert thread_cpu_s(node._worker.ident) is not None
    t0 = thread_cpu_s(threading.get_ident())
    sum(i * i for i in range(300_000))
    assert thread_cpu_s(threading.get_ident()) > t0


@pytest.mark.ros
def test_a_checkpoint_other_than_the_predictors_is_not_served(tmp_path, node_model, ros_client):
    """candidate_node loads the checkpoint itself: with another file than the one predictor_node loaded
    (``model_sha256``) it serves nothing, says why (ERROR) and refuses every request naming it."""
    import shutil

    from rclpy.parameter import Parameter

    from lhdyn_ros.node.candidate_node import CandidateNode
    from lhdyn_ros.node.forecaster import model_digest

    model = tmp_path / "model.pt"
    shutil.copyfile(node_model, model)
    digest = model_digest({"model_path": str(model)})
    model.write_bytes(model.read_bytes() + b"\0")  # replaced after predictor_node loaded it
    node = CandidateNode(namespace="cand_replaced", parameter_overrides=[
        Parameter("model_path", value=str(model)), Parameter("model_sha256", value=digest)])
    try:
        assert "the checkpoint was replaced since predictor_node loaded it" in node.health.message
        assert str(model) in node.health.message and node.health.fatal
        r = node.fc.candidate_request(_request(np.full((2, 60, 4), 800.0, np.float32), "x"), time.monotonic())
        assert r.key == "no_model" and "was replaced" in r.text and r.error
    finally:
        node.destroy_node()


# ------------------------------------------------------------------------------------- real processes
def _children(pid: int) -> list[int]:
    kids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = d.joinpath("stat").read_text().rsplit(")", 1)[1].split()
            except (FileNotFoundError, ProcessLookupError, IndexError):
                continue
            if int(fields[1]) == pid and fields[0] not in ("Z", "X"):
                kids.append(int(d.name))
    return kids


def _gone(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except (FileNotFoundError, ProcessLookupError):
        return True


def _wait(cond, timeout: float, spin=None) -> bool:
    end = time.monotonic() + timeout
    while not cond() and time.monotonic() < end:
        spin(0.1) if spin is not None else time.sleep(0.05)
    return cond()


@pytest.mark.ros
def test_killed_candidate_node_is_started_again_and_answers_while_forecasts_go_on(tmp_path, node_model,
                                                                                 make_feeder, ros_client):
    """SIGKILL of predictor_node's candidate_node: one ERROR line, /diagnostics shows it, another one starts
    and answers the next batch from its own history; odometry forecasts go on meanwhile; predictor_node's stop
    leaves no process behind."""
    log = tmp_path / "node.log"
    # max_gap_s: a stall of this shared machine must not leave the one batch without a history
    proc = launch([sys.executable, "-m", "lhdyn_ros.node.predictor_node", "--ros-args", "-p",
                   f"model_path:={node_model}", "-p", "diagnostics_period_s:=0.3", "-p", "max_gap_s:=0.5"], log)
    from diagnostic_msgs.msg import DiagnosticArray

    client = ros_client
    got, status = [], {}
    sub = client.create_subscription(Float32MultiArray, "/predictor_node/candidate_forecasts", got.append, 10)
    diag = client.create_subscription(DiagnosticArray, "/diagnostics", lambda m: status.update(
        {s.name: {kv.key: kv.value for kv in s.values} for s in m.status}), 10)
    pub = client.create_publisher(Float32MultiArray, "/predictor_node/candidates", 10)
    try:
        # both nodes up (candidate_node loads its model: minutes on a machine at load average 15)
        assert client.wait_for({client.pub_odom: 2, client.pub_motor: 2, pub: 1}, 300), log.read_text()
        feeder = make_feeder(client)
        assert _wait(lambda: feeder.diag.get("candidate_node", "").startswith("running"), 30, client.spin_for)
        child = int(feeder.diag["candidate_node"].rsplit(" ", 1)[1])
        assert child in _children(proc.pid)
        os.kill(child, signal.SIGKILL)
        n = len(feeder.paths)
        feeder.run(1.0)
        assert _wait(lambda: feeder.diag.get("candidate_restarts") == "1 of 3", 10, client.spin_for), feeder.diag
        assert len(feeder.paths) > n  # forecasts while no candidate_node ran
        again = int(feeder.diag["candidate_node"].rsplit(" ", 1)[1])
        assert again != child and again in _children(proc.pid) and _gone(child)
        # the new one reports once its model is loaded and it subscribed; its history fills from the odometry
        status.clear()
        fed = lambda: int(status.get("lhdyn_ros: candidate_node", {}).get("count.odometry", 0)) > 50  # noqa: E731
        assert _wait(fed, 60, feeder.run), log.read_text()[-2000:]
        pub.publish(convert.multiarray_out(np.tile(feeder.f.u[0], (4, 60, 1)).astype(np.float32),
                                           ["after_kill", "step", "motor"]))
        assert _wait(lambda: got, 30, feeder.run), log.read_text()[-2000:]
        assert got[0].layout.dim[0].label == "after_kill" and len(got[0].data) == 4 * 60 * 13
        assert np.all(np.isfinite(got[0].data))
        assert feeder.count("candidate_node_failed") == 1 and proc.poll() is None
        assert log.read_text().count(f"candidate_node (pid {child}) was killed by SIGKILL; started again (1 of 3)") == 1
    finally:
        client.destroy_subscription(sub)
        client.destroy_subscription(diag)
        client.destroy_publisher(pub)
        code = stop(proc)
    assert code == 0, log.read_text()[-2000:]
    assert _gone(again), log.read_text()[-2000:]


@pytest.mark.ros
def test_sigkill_of_predictor_node_ends_its_candidate_node(tmp_path, node_model):
    log = tmp_path / "node.log"
    proc = launch([sys.executable, "-m", "lhdyn_ros.node.predictor_node", "--ros-args",
                   "-p", f"model_path:={node_model}"], log)
    try:
        assert _wait(lambda: _children(proc.pid), 60), log.read_text()
        children = _children(proc.pid)
    finally:
        proc.kill()
        proc.wait(10)
    assert _wait(lambda: all(_gone(k) for k in children), 15), log.read_text()[-2000:]


@pytest.mark.ros
def test_inputs_taken_from_dds_give_each_odometry_row_the_motor_speeds_received_before_it(cand, ros_client):
    """Odometry and motor speeds published over DDS reach the history in the order they were received:
    odometry row i carries the motor message sent just before it (each one different), not the newest."""
    from nav_msgs.msg import Odometry

    node, _, _, spin_until = cand
    odom = ros_client.create_publisher(Odometry, "/odom_cand_test", 10)
    motors = ros_client.create_publisher(Float32MultiArray, "/motor_cand_test", 10)
    assert spin_until(lambda: odom.get_subscription_count() >= 1 and motors.get_subscription_count() >= 1)
    spin_until(lambda: False, 1.0)
    flight = load_flights([BAG], seconds=1.0)[0]
    newest = node.fc.ring.newest_t
    base = 2 * 10**18 if newest is None else int(round(newest * 1e9)) + 1_000_000_000
    n = 30
    for i in range(n):
        motors.publish(motor_msg(flight.u[0] + i))
        time.sleep(0.003)
        odom.publish(odometry_msg(flight, i, base + i * 10_000_000))
        time.sleep(0.003)
    last_t = (base + (n - 1) * 10_000_000) * 1e-9
    assert spin_until(lambda: node.fc.ring.newest_t is not None and abs(node.fc.ring.newest_t - last_t) < 1e-6)
    rows = node.fc.history_rows(node.fc.ring.newest_t, time.monotonic())
    h = rows.shape[0]
    want = flight.u[0] + np.arange(n - h, n)[:, None]
    np.testing.assert_allclose(rows[:, -4:], want, atol=1e-3)
    ros_client.destroy_publisher(odom)
    ros_client.destroy_publisher(motors)
