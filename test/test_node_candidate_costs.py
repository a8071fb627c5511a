"""candidate_node's costs answer (lhdyn_ros/node/candidate_costs.py): its costs are the planner's
``mpc.evaluate_action_sequences`` of the same history, reference and weights, its best candidate and states
those of the cheapest, its label the request's; every bad reference or request is refused with one line and
counted; a candidate_node started after the reference was published gets it (transient local)."""
from __future__ import annotations

import inspect
import re
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path as PathMsg
from rclpy.executors import SingleThreadedExecutor
from rclpy.serialization import deserialize_message, serialize_message
from ros_helpers import diverging, domain_of_module, feed, spinner
from std_msgs.msg import Float32MultiArray

from lhdyn_ros.node import candidate_costs, convert, parameters
from lhdyn_ros.tools.replay import launch, stop

BAG = Path(__file__).resolve().parents[1] / "bags" / "flight_000_lemniscate"  # conftest.SAMPLE_BAG


def path_msg(times_s, positions, yaws=None):
    msg = PathMsg()
    msg.header.frame_id = "world"
    for i, (t, p) in enumerate(zip(times_s, positions)):
        ps = PoseStamped()
        ps.header.stamp = convert.ns_to_stamp(int(round(t * 1e9)))
        ps.pose.position.x, ps.pose.position.y, ps.pose.position.z = (float(x) for x in p)
        yaw = 0.0 if yaws is None else float(yaws[i])
        ps.pose.orientation.w, ps.pose.orientation.z = np.cos(yaw / 2), np.sin(yaw / 2)
        msg.poses.append(ps)
    return msg


def _request(controls, label):
    return serialize_message(convert.multiarray_out(controls, [label, "step", "motor"]))


# ----------------------------------------------------------------------------------- without processes
def test_cost_fields_are_the_planner_config_fields_the_cost_reads():
    """The ``cost_`` parameters are exactly the PlannerConfig fields ``mpc.residuals`` reads, each a record
    made from its dataclass field (default, range)."""
    from lhdyn_ros.planning import mpc

    read = set(re.findall(r"cfg\.(\w+)", inspect.getsource(mpc.residuals)))
    assert read == set(parameters.COST_FIELDS)
    cfg = mpc.PlannerConfig()
    for f in parameters.COST_FIELDS:
        p = parameters.BY_NAME[parameters.COST_PREFIX + f]
        assert p.default == getattr(cfg, f) and parameters.CANDIDATE in p.nodes
    # predictor_node passes them on to the candidate_node it starts
    names = {parameters.COST_PREFIX + f for f in parameters.COST_FIELDS}
    assert names <= set(parameters.defaults(parameters.PREDICTOR))
    assert parameters.cost_config(dict(parameters.defaults(), cost_w_pos=7.0)).w_pos == 7.0


def test_answer_bytes_are_the_message_a_planner_reads_back():
    costs = np.float32([3.0, 1.0, 2.0])
    states = np.arange(5 * 13, dtype=np.float32).reshape(5, 13)
    raw = candidate_costs.answer_bytes(candidate_costs.CandidateCosts(costs, 1, states, "plan#3"))
    want = convert.multiarray_out(np.concatenate([costs, [1.0], states.ravel()]), ["plan#3"])
    back = deserialize_message(raw, Float32MultiArray)  # rclpy reads it as that message (its padding bytes
    dims = [(d.label, d.size, d.stride) for d in back.layout.dim]  # are unspecified: compared by content)
    assert dims == [(d.label, d.size, d.stride) for d in want.layout.dim] and back.layout.data_offset == 0
    assert np.asarray(back.data, np.float32).tobytes() == np.asarray(want.data, np.float32).tobytes()
    c, best, s, label = candidate_costs.answer_in(raw, 3, 5)
    assert best == 1 and label == "plan#3" and np.array_equal(c, costs) and np.array_equal(s, states)
    with pytest.raises(convert.BadInput, match="expected 1 dim of 82"):
        candidate_costs.answer_in(raw, 3, 6)


# ------------------------------------------------------------------------------ a node in this process
@pytest.fixture(scope="module", autouse=True)
def own_domain():
    """This module's nodes on a DDS domain of their own (as test_node_candidates.py's)."""
    yield from domain_of_module(5, 20)



@pytest.fixture(scope="module")
def costs(ros_client, node_model):
    """A CandidateNode in this process (its history filled by direct calls; references and requests over
    DDS), spun with the client by one executor."""
    from rclpy.parameter import Parameter

    from lhdyn_ros.node.candidate_node import CandidateNode, reference_qos

    node = CandidateNode(namespace="cost_test", parameter_overrides=[
        Parameter("model_path", value=node_model), Parameter("odom_topic", value="/odom_cost_test"),
        Parameter("motor_topic", value="/motor_cost_test"), Parameter("motor_stale_s", value=1e3),
        Parameter("candidates_topic", value="/cost_test/candidates"),
        Parameter("candidate_forecasts_topic", value="/cost_test/candidate_forecasts"),
        Parameter("candidate_cost_requests_topic", value="/cost_test/cost_requests"),
        Parameter("candidate_costs_topic", value="/cost_test/costs"),
        Parameter("candidate_reference_topic", value="/cost_test/reference"),
        Parameter("cost_w_vel", value=2.0), Parameter("max_candidates", value=64)])
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    executor.add_node(ros_client)
    got = []
    ros_client.create_subscription(Float32MultiArray, "/cost_test/costs", got.append, 10, raw=True)
    pub = ros_client.create_publisher(Float32MultiArray, "/cost_test/cost_requests", 10)
    pub_ref = ros_client.create_publisher(PathMsg, "/cost_test/reference", reference_qos())

    spin_until = spinner(executor)
    assert spin_until(lambda: pub.get_subscription_count() >= 1 and pub_ref.get_subscription_count() >= 1
                      and node.pub_costs.get_subscription_count() >= 1)
    spin_until(lambda: False, 1.0)  # the readers match the writers a little after the reverse
    yield node, pub, pub_ref, got, spin_until
    executor.remove_node(ros_client)
    executor.remove_node(node)
    node.destroy_node()


def _feed(node, n=30):
    return feed(node, BAG, n)


def _reference_around(node, flight, before=0.5, after=2.0):
    """A Path of the flight's positions around the newest odometry time, 10 poses a second."""
    t = node.fc.ring.newest_t
    times = np.round((t - before + np.arange(0.0, before + after, 0.1)) * 1e9) / 1e9
    p = flight.p[0] + np.outer(np.arange(len(times)), [0.05, 0.02, 0.0])
    return path_msg(times, p, np.linspace(0.0, 0.3, len(times)))


def _refused(node, spin_until, key, n_answers, got):
    before = node.health.counts.get(key, 0)
    return lambda: (spin_until(lambda: node.health.counts.get(key, 0) == before + 1)
                    and len(got) == n_answers)


@pytest.mark.ros
def test_costs_are_the_planners_evaluate_action_sequences_for_the_same_history(costs, node_model):
    from lhdyn_ros.engine import load_engine
    from lhdyn_ros.node.controller import path_reference
    from lhdyn_ros.planning import dynamics, mpc

    node, pub, pub_ref, got, spin_until = costs
    flight = _feed(node)
    node.cost_reference = None
    key, n = "costs_no_reference", len(got)
    done = _refused(node, spin_until, key, n, got)
    pub.publish(_request(np.full((2, 60, 4), 800.0, np.float32), "no_ref"))  # before any reference
    assert done(), node.health.counts
    assert "no reference received yet on /cost_test/reference" in node.health.message
    ref_msg = _reference_around(node, flight)
    refs = node.health.counts.get("cost_references", 0)
    pub_ref.publish(ref_msg)
    assert spin_until(lambda: node.health.counts.get("cost_references", 0) == refs + 1)
    rng = np.random.default_rng(5)
    controls = (flight.u[0] * rng.uniform(0.9, 1.1, size=(64, 60, 4))).astype(np.float32)
    pub.publish(_request(controls, "plan#7"))
    assert spin_until(lambda: len(got) == n + 1), node.health.counts
    rows = node.fc.history_rows(node.fc.ring.newest_t, time.monotonic())  # no odometry since: the same history
    engine, _ = load_engine(node_model)

    class Dyn:  # the planner's contract, served by an engine of its own
        dt, u_hover = engine.dt, np.full(4, dynamics.hover_speed(engine.model))

        def rollout(self, h, c):
            return engine.forecast_candidates(h, c)
    reference, t_first, _ = path_reference(ref_msg)
    cfg = mpc.PlannerConfig(w_vel=2.0)
    want, states = mpc.evaluate_action_sequences(Dyn(), rows, controls.astype(np.float64), reference,
                                                 node.fc.ring.newest_t - t_first, cfg, return_states=True)
    c, best, s, label = candidate_costs.answer_in(got[n], 64, 60)
    assert label == "plan#7" and len(got[n]) == len(convert.multiarray_header((64 + 1 + 780,), ["plan#7"])) + 4 * 845
    np.testing.assert_allclose(c, want, rtol=1e-4)
    assert best == int(np.argmin(want)) and np.ptp(want) > 1e-3 * want.min()  # the candidates differ
    np.testing.assert_allclose(s, states[best], rtol=1e-5, atol=1e-5)
    assert node.health.counts["cost_answers"] >= 1 and node.health.message == "answering candidates"


@pytest.mark.ros
def test_costs_in_several_chunks_are_those_of_one_evaluation(costs):
    """64 x 600 is computed in chunks (COST_CHUNK_STEPS): the same costs and best candidate as one call."""
    from lhdyn_ros.node.controller import path_reference
    from lhdyn_ros.node.forecaster import CandidateRequest
    from lhdyn_ros.planning import mpc

    node = costs[0]
    flight = _feed(node)
    t = node.fc.ring.newest_t
    rows = node.fc.history_rows(t, time.monotonic())
    controls = flight.u[0] * np.random.default_rng(2).uniform(0.95, 1.05, size=(64, 600, 4))
    ref = candidate_costs.CostReference(*path_reference(_reference_around(node, flight, after=8.0)))
    req = candidate_costs.cost_request(CandidateRequest(controls, rows, "chunks", t), ref, "ref")
    assert 64 * 600 > 2 * candidate_costs.COST_CHUNK_STEPS
    r = candidate_costs.compute_costs(node.fc, req, node.cost_cfg, node.u_hover)
    dyn = candidate_costs._Rollout(node.fc.candidate_engine, node.u_hover)
    want, states = mpc.evaluate_action_sequences(dyn, rows, controls, ref.reference, t - ref.t_first, node.cost_cfg,
                                                 return_states=True)
    np.testing.assert_allclose(r.costs, want, rtol=1e-6)
    assert r.best == int(np.argmin(want)) and r.best >= candidate_costs.COST_CHUNK_STEPS // 600  # not in chunk 0
    assert np.array_equal(r.states, states[r.best])


@pytest.mark.ros
@pytest.mark.parametrize("what, text", [
    ("nan", "reference pose 2: non-finite position"),
    ("backwards", "reference pose 3: stamp"),
    ("empty", "reference Path has no poses"),
])
def test_bad_references_are_refused_and_the_current_one_kept(costs, what, text):
    node, pub, pub_ref, got, spin_until = costs
    flight = _feed(node)
    good = _reference_around(node, flight)
    refs = node.health.counts.get("cost_references", 0)
    pub_ref.publish(good)
    assert spin_until(lambda: node.health.counts.get("cost_references", 0) == refs + 1)
    kept = node.cost_reference
    bad = _reference_around(node, flight)
    if what == "nan":
        bad.poses[2].pose.position.y = float("nan")
    elif what == "backwards":
        bad.poses[3].header.stamp = bad.poses[1].header.stamp
    else:
        bad.poses = []
    before = node.health.counts.get("reference_bad", 0)
    pub_ref.publish(bad)
    assert spin_until(lambda: node.health.counts.get("reference_bad", 0) == before + 1)
    assert text in node.health.message and "/cost_test/reference: dropped reference" in node.health.message
    assert node.cost_reference is kept


@pytest.mark.ros
@pytest.mark.parametrize("case, key, text", [
    ("before", "costs_outside_reference", "is outside the reference's"),
    ("after", "costs_outside_reference", "is outside the reference's"),
    ("flat", "candidates_bad", "1 dims"),
    ("nan", "candidates_bad", "non-finite"),
    ("many", "candidates_bad", "max_candidates 64"),
    ("long", "candidates_bad", "601 steps"),
    ("big", "candidates_too_large", "over candidate_memory_mb 4 MiB"),
])
def test_bad_cost_requests_are_refused_naming_the_cause(costs, case, key, text):
    node, pub, pub_ref, got, spin_until = costs
    flight = _feed(node)
    shift = {"before": 5.0, "after": -5.0}.get(case, 0.0)  # the reference later / earlier than the odometry
    ref = _reference_around(node, flight, before=0.5 - shift, after=2.0 + shift)
    refs = node.health.counts.get("cost_references", 0)
    pub_ref.publish(ref)
    assert spin_until(lambda: node.health.counts.get("cost_references", 0) == refs + 1)
    shape = {"flat": (240,), "many": (65, 60, 4), "long": (2, 601, 4), "big": (64, 600, 4)}.get(case, (2, 60, 4))
    controls = np.full(shape, np.nan if case == "nan" else 800.0, np.float32)
    saved = node.p["candidate_memory_mb"]
    if case == "big":
        node.p["candidate_memory_mb"] = 4
    try:
        done = _refused(node, spin_until, key, len(got), got)
        pub.publish(serialize_message(convert.multiarray_out(controls, [case, "step", "motor"][:len(shape)])))
        assert done(), node.health.counts
    finally:
        node.p["candidate_memory_mb"] = saved
    assert text in node.health.message, node.health.message
    # and the same request within the reference, of a good shape, is answered
    if case in ("before", "after"):
        pub_ref.publish(_reference_around(node, flight))
        n = len(got)
        assert spin_until(lambda: node.cost_reference.t_first < node.fc.ring.newest_t < node.cost_reference.t_last)
        pub.publish(_request(controls, "good"))
        assert spin_until(lambda: len(got) == n + 1)


@pytest.mark.ros
def test_non_finite_costs_are_refused_as_the_models_fault(costs):
    node, pub, pub_ref, got, spin_until = costs
    flight = _feed(node)
    pub_ref.publish(_reference_around(node, flight))
    assert spin_until(lambda: node.cost_reference is not None
                      and node.cost_reference.t_first < node.fc.ring.newest_t)
    n = len(got)
    assert diverging(node, lambda: pub.publish(_request(np.tile(flight.u[0], (3, 60, 1)).astype(np.float32),
                                                        "diverges")), spin_until)
    assert "costs of diverges not finite from finite inputs" in node.health.message and len(got) == n


# ------------------------------------------------------------------------------------- real processes
@pytest.mark.ros
def test_a_candidate_node_started_after_the_reference_gets_it_and_answers_costs(tmp_path, node_model, make_feeder,
                                                                               ros_client):
    """The reference is published (transient local) before predictor_node starts its candidate_node; that
    process gets it, answers a cost request on predictor_node's topics from the odometry it takes, and counts a
    refused one on /diagnostics."""
    from diagnostic_msgs.msg import DiagnosticArray

    from lhdyn_ros.node.candidate_node import reference_qos

    client = ros_client
    now = client.get_clock().now().nanoseconds * 1e-9
    times = np.round((now + np.arange(-1.0, 120.0, 0.5)) * 1e3) / 1e3
    pub_ref = client.create_publisher(PathMsg, "/predictor_node/candidate_reference", reference_qos())
    pub_ref.publish(path_msg(times, np.tile([0.0, 0.0, 1.0], (len(times), 1))))
    got, status = [], {}
    sub = client.create_subscription(Float32MultiArray, "/predictor_node/candidate_costs", got.append, 10, raw=True)
    diag = client.create_subscription(DiagnosticArray, "/diagnostics", lambda m: status.update(
        {s.name: {kv.key: kv.value for kv in s.values} for s in m.status}), 10)
    pub = client.create_publisher(Float32MultiArray, "/predictor_node/candidate_cost_requests", 10)
    log = tmp_path / "nodes.log"
    proc = launch([sys.executable, "-m", "lhdyn_ros.node.predictor_node", "--ros-args", "-p",
                   f"model_path:={node_model}", "-p", "diagnostics_period_s:=0.3", "-p", "max_gap_s:=0.5"], log)
    try:
        assert client.wait_for({pub: 1, client.pub_odom: 2}, 300), log.read_text()
        feeder = make_feeder(client)
        mine = lambda: status.get("lhdyn_ros: candidate_node", {})  # noqa: E731
        assert _wait(lambda: int(mine().get("count.cost_references", 0)) == 1
                     and int(mine().get("count.odometry", 0)) > 50, 60, feeder.run), log.read_text()[-2000:]
        controls = np.tile(feeder.f.u[0], (8, 60, 1)).astype(np.float32)
        controls[:4] *= 1.05
        pub.publish(_request(np.full((2, 60, 4), np.nan, np.float32), "bad"))
        pub.publish(_request(controls, "proc#1"))
        assert _wait(lambda: got and int(mine().get("count.candidates_bad", 0)) == 1, 30, feeder.run), \
            (mine(), log.read_text()[-2000:])
        c, best, s, label = candidate_costs.answer_in(got[0], 8, 60)
        assert label == "proc#1" and len(got) == 1 and np.all(np.isfinite(c)) and np.all(np.isfinite(s))
        assert c[best] == c.min() and c[0] == c[3] and c[4] == c[7] and c[0] != c[4]
        assert "dropped candidates: " in log.read_text() and "non-finite" in log.read_text()
    finally:
        client.destroy_subscription(sub)
        client.destroy_subscription(diag)
        client.destroy_publisher(pub)
        client.destroy_publisher(pub_ref)
        code = stop(proc)
    assert code == 0, log.read_text()[-2000:]


def _wait(cond, timeout: float, spin) -> bool:
    end = time.monotonic() + timeout
    while not cond() and time.monotonic() < end:
        spin(0.1)
    return cond()
