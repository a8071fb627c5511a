"""planner_node's ``forecast_source: candidates``: its MPPI takes each iteration's costs from candidate_node's
costs answer (a real CandidateNode in this process, over loopback DDS) instead of its own rollout, and picks
the same controls as the in-process source for the same history, reference, seed and config, the latency
compensation on; a request that names its odometry stamp gets that window or is refused; no answer in time
is a plan timeout with the safe command. The closed loop of all the processes: test_planner_node.py's
``lhdyn fly --realtime`` test with ``--forecast-source candidates``."""
from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path as PathMsg
from rclpy.executors import SingleThreadedExecutor
from ros_helpers import domain_of_module, spinner
from std_msgs.msg import Float32MultiArray

from lhdyn_ros.errors import LhdynError
from lhdyn_ros.node import candidate_costs, convert, parameters, planner_parameters
from lhdyn_ros.node.controller import Controller
from lhdyn_ros.node.forecaster import Skip
from lhdyn_ros.planning.mpc import Planner

BAG = Path(__file__).resolve().parents[1] / "bags" / "flight_000_lemniscate"  # conftest.SAMPLE_BAG
#: the planner of these tests: MPPI, small, the latency compensation fixed at 3 steps
MPPI = {"mpc_method": "mppi", "mpc_horizon": 20, "mpc_knots": 3, "mpc_samples": 16, "mpc_iterations": 1,
        "mpc_first_iterations": 2, "plan_delay_s": 0.03, "plan_timeout_s": 10.0}
TOPICS = {"candidate_cost_requests_topic": "/plan_test/cost_requests", "candidate_costs_topic": "/plan_test/costs",
          "candidate_reference_topic": "/plan_test/reference"}
#: max |in-process - candidates| of the controls, rad/s. The costs answer is float32 (relative rounding 6e-8:
#: ~1e-5 of a cost of ~230 here) and so are the request's controls; that moves MPPI's weights and mean knot a
#: little, and each plan passes it on (warm start, the queued steps of the next request): measured 7e-5 rad/s on
#: the first plan and up to 4e-3 by the sixth alone, 0.015-0.044 beside other tests in two pytest-xdist
#: processes. 0.1 rad/s is 1e-4 of the rotor speeds (500-900 rad/s); one changed cost weight moves the controls
#: by 6-180 rad/s (asserted above 3 rad/s).
TOLERANCE = 0.1
#: the smallest difference a changed cost weight must make, rad/s
CHANGED = 3.0


def test_candidates_source_is_mppi_only_in_one_line():
    records = planner_parameters.planner_records()
    p = parameters.check(dict({r.name: r.default for r in records}, forecast_source="candidates"), records)
    with pytest.raises(LhdynError, match="forecast_source candidates needs mpc_method mppi, not gauss-newton") as e:
        planner_parameters.check_source(p)
    assert "\n" not in e.value.line()
    planner_parameters.check_source(dict(p, mpc_method="mppi"))
    planner_parameters.check_source(dict(p, forecast_source="in_process"))


def test_step_label_round_trips_and_bad_items_are_named():
    from lhdyn_ros.planning.mpc import PlannerConfig

    cfg = PlannerConfig(w_vel=2.5, huber=0.1)
    spec = candidate_costs.request_spec(candidate_costs.step_label(1700000000.29, 4, cfg))
    assert spec.t == 1700000000.29 and spec.queued == 4
    assert dict(zip(parameters.COST_FIELDS, spec.cost)) == {f: getattr(cfg, f) for f in parameters.COST_FIELDS}
    assert candidate_costs.request_spec("step") == candidate_costs.RequestSpec()
    for label, text in (("step;t=nan", "t=nan"), ("step;queued=-1", "queued=-1"), ("step;cost=1,2", "cost=1,2"),
                        ("step;speed=3", "not t=, queued= or cost="),
                        ("step;cost=" + ",".join(["-1"] * len(parameters.COST_FIELDS)), "below its minimum")):
        with pytest.raises(convert.BadInput, match=text):
            candidate_costs.request_spec(label)


# ------------------------------------------------------------------------------ a node in this process
@pytest.fixture(scope="module", autouse=True)
def own_domain():
    yield from domain_of_module(60, 30)  # below the others (100-229), domain ids stop at 232


@pytest.fixture(scope="module")
def server(ros_client, node_model):
    """A CandidateNode in this process, spun in a thread of its own (a planner's plan waits for its answers
    in this one); its history filled by direct calls."""
    from rclpy.parameter import Parameter

    from lhdyn_ros.node.candidate_node import CandidateNode

    node = CandidateNode(namespace="plan_test", parameter_overrides=[
        Parameter("model_path", value=node_model), Parameter("odom_topic", value="/odom_plan_test"),
        Parameter("motor_topic", value="/motor_plan_test"), Parameter("candidates_topic", value="/plan_test/cand"),
        Parameter("candidate_forecasts_topic", value="/plan_test/cand_forecasts"),
        *(Parameter(k, value=v) for k, v in TOPICS.items())])
    assert node.fc.candidate_engine.wait(300), node.fc.candidate_engine.status  # the native form, as in process
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    yield node
    executor.shutdown(5.0)
    node.destroy_node()


@pytest.fixture(scope="module")
def learned(node_model):
    import torch

    from lhdyn_ros.planning import dynamics
    torch.set_num_threads(1)
    dyn = dynamics.learned(node_model)
    assert dyn.engine.wait(300), dyn.engine.status
    return dyn


def wait_until(cond, timeout=30.0) -> bool:
    """Wait (the nodes spin in threads of their own) until ``cond()`` or the timeout (s); the last ``cond()``."""
    end = time.monotonic() + timeout
    while not cond() and time.monotonic() < end:
        time.sleep(0.05)
    return cond()


def controller(dyn, host=None, **over):
    """A planner_node Controller on ``dyn`` with :data:`MPPI`; ``host``: a node for the candidates source."""
    from lhdyn_ros.node.planner_node import RemoteCosts

    records = planner_parameters.planner_records()
    p = parameters.check(dict({r.name: r.default for r in records}, **{**MPPI, **TOPICS, **over}), records)
    cfg = planner_parameters.planner_config(p)
    remote = RemoteCosts(host, p, cfg) if host is not None else None
    planner = Planner(dyn, cfg, costs=remote)
    return Controller(dict(p, command_lead_s=0.0), dyn, planner, cfg, remote), remote


class Flight:
    """The sample flight's odometry and motor speeds, 100 Hz, stamped a few seconds before now (candidate_node
    refuses future stamps), fed by direct calls to the controllers and the CandidateNode alike."""

    def __init__(self, back_s=4.0):
        from lhdyn_ros.tools.replay import load_flights
        self.f = load_flights([BAG], seconds=2.0)[0]
        self.base_ns = time.time_ns() - int(back_s * 1e9)
        self.mono0 = time.monotonic() - back_s
        self.i = 0

    def feed(self, n, controllers, server):
        from lhdyn_ros.tools.replay import motor_msg, odometry_msg
        for _ in range(n):
            i, stamp = self.i, self.base_ns + self.i * 10_000_000
            now = self.mono0 + 0.01 * i
            motor, odom = motor_msg(self.f.u[2 * i]), odometry_msg(self.f, 2 * i, stamp)
            for ctl in controllers:
                assert ctl.motors(motor, now) is None
                assert not isinstance(ctl.odometry(odom, now, stamp + 1_000_000), Skip)
            if server is not None:
                server.on_motors(motor, now)
                server.on_odometry(odom, now)
            self.i += 1
        return now

    def reference(self, seconds=3.0):
        """The flight's positions from its start as a Path, 20 poses a second, on the odometry's stamps."""
        msg = PathMsg()
        for j in range(int(seconds * 20)):
            ps = PoseStamped()
            ps.header.stamp = convert.ns_to_stamp(self.base_ns + j * 50_000_000)
            p = self.f.p[min(10 * j, len(self.f.p) - 1)]
            ps.pose.position.x, ps.pose.position.y, ps.pose.position.z = (float(x) + 0.05 for x in p)
            ps.pose.orientation.w = 1.0
            msg.poses.append(ps)
        return msg


@pytest.mark.ros
def test_candidates_source_picks_the_controls_of_the_in_process_source(server, learned, ros_client):
    """Three planners fed the same odometry, motor speeds and reference: in process (A), through candidate_node
    (B), and through candidate_node with one cost weight changed (C). A and B plan the same controls within
    :data:`TOLERANCE` over six plans, three steps planned ahead under the queued controls of the previous plan
    (the request's first steps); C does not, so the comparison can fail."""
    a, _ = controller(learned)
    b, rb = controller(learned, ros_client)
    c, rc = controller(learned, ros_client, mpc_w_vel=3.0)
    try:
        flight = Flight()
        ref = flight.reference()
        for ctl in (a, b, c):
            assert ctl.reference_msg(ref) is None
        rb.set_reference(ref)
        assert wait_until(lambda: server.cost_reference is not None and rb.pub.get_subscription_count() >= 1
                          and rc.pub.get_subscription_count() >= 1
                          and server.pub_costs.get_subscription_count() >= 2), server.health.counts
        time.sleep(1.0)  # the readers match the writers a little after the reverse (as test_node_candidate_costs)
        answers = server.health.counts.get("cost_answers", 0)
        now = flight.feed(30, (a, b, c), server)
        diff_same, diff_changed, steps = [], [], []
        for _ in range(6):
            t = a.inputs.ring.newest_t
            res = [ctl.replan(now, t) for ctl in (a, b, c)]
            assert not any(isinstance(r, Skip) for r in res), (res, server.health.counts, server.health.message)
            diff_same.append(float(np.abs(res[0].controls - res[1].controls).max()))
            diff_changed.append(float(np.abs(res[0].controls - res[2].controls).max()))
            np.testing.assert_allclose(res[1].cost, res[0].cost, rtol=1e-5)
            steps.append(a.delay_steps[-1])
            now = flight.feed(2, (a, b, c), server)
    finally:
        for ctl in (b, c):
            ctl.remote.close()
    assert steps == [3] * 6 and b.delay_steps[-1] == 3, steps  # each plan from t + 3 dt, the queued steps first
    assert max(diff_same) < TOLERANCE, diff_same
    assert max(diff_changed) > CHANGED, diff_changed
    # every MPPI cost came from candidate_node: one answer per request
    assert server.health.counts.get("cost_answers", 0) - answers == rb.n + rc.n and rb.n >= 6 * 2


@pytest.mark.ros
def test_no_answer_in_time_is_a_plan_timeout_with_the_safe_command(server, learned, ros_client):
    """No candidate_node on the topic: refused at once; one that refuses the request (here: its history does
    not hold the stamp named): the plan waits plan_timeout_s and is a plan_timeout; hover commands, finite."""
    lonely, _ = controller(learned, ros_client, plan_timeout_s=0.5, candidate_cost_requests_topic="/plan_test/nobody")
    late, _ = controller(learned, ros_client, plan_timeout_s=0.5)
    try:
        flight = Flight(back_s=2.0)
        ref = flight.reference()
        for ctl in (lonely, late):
            assert ctl.reference_msg(ref) is None
        late.remote.set_reference(ref)
        now = flight.feed(30, (lonely, late), None)  # candidate_node gets none of this odometry
        t = lonely.inputs.ring.newest_t
        r = lonely.replan(now, t)
        assert isinstance(r, Skip) and r.key == "plan_timeout" and "no candidate_node subscribes" in r.text, r
        refused = server.health.counts.get("costs_not_in_history", 0)
        r = late.replan(now, t)
        assert isinstance(r, Skip) and r.key == "plan_timeout" and "no costs answer on /plan_test/costs" in r.text, r
        assert server.health.counts.get("costs_not_in_history", 0) >= refused + 1
        assert "not in this node's history" in server.health.message
        for ctl in (lonely, late):
            cmd = ctl.command(now)
            assert cmd.source == "hover" and np.all(np.isfinite(cmd.u))
    finally:
        for ctl in (lonely, late):
            ctl.remote.close()


@pytest.mark.ros
def test_requests_naming_their_start_are_checked(server, ros_client, learned):
    """Queued steps that differ between candidates, or that leave no candidate step, and a bad step label are
    refused naming the cause; a request naming an older stamp of the history is answered from that window."""
    pub = ros_client.create_publisher(Float32MultiArray, TOPICS["candidate_cost_requests_topic"], 4)
    got = []
    sub = ros_client.create_subscription(Float32MultiArray, TOPICS["candidate_costs_topic"], got.append, 1, raw=True)
    executor = SingleThreadedExecutor()
    executor.add_node(ros_client)
    spin_until = spinner(executor)
    try:
        flight = Flight(back_s=1.5)
        now = flight.feed(40, (), server)
        server.on_cost_reference(flight.reference())
        assert spin_until(lambda: pub.get_subscription_count() >= 1 and server.pub_costs.get_subscription_count() >= 1)
        spin_until(lambda: False, 1.0)  # the readers match the writers a little after the reverse
        t_old = server.fc.ring.newest_t - 0.05
        u = np.tile(flight.f.u[0], (4, 25, 1)).astype(np.float32)

        def send(controls, label, step):
            pub.publish(convert.multiarray_out(controls, [label, step, "motor"]))

        for case, key, text in (("differ", "candidates_bad", "queued steps differ"),
                                ("all", "candidates_bad", "leave none"),
                                ("label", "candidates_bad", "step label item")):
            before = server.health.counts.get(key, 0)
            v = u.copy()
            if case == "differ":
                v[1, 0] += 1.0
            step = {"all": candidate_costs.step_label(t_old, 25), "label": "step;when=now"}.get(
                case, candidate_costs.step_label(t_old, 4))
            send(v, case, step)
            assert spin_until(lambda: server.health.counts.get(key, 0) == before + 1), server.health.counts  # noqa: B023
            assert text in server.health.message, server.health.message
        v = u.copy()
        v[2:, 4:] *= 1.05
        n = len(got)
        send(v, "older", candidate_costs.step_label(t_old, 4))
        assert spin_until(lambda: len(got) == n + 1), server.health.counts
        c, best, states, label = candidate_costs.answer_in(got[n], 4, 21)
        assert label == "older" and c[0] == c[1] and c[2] == c[3] and c[0] != c[2]
        # the same costs as the planner's own evaluation from that window rolled forward 3 steps
        from lhdyn_ros.node.controller import path_reference
        from lhdyn_ros.planning import delay, mpc
        rows = server.fc.history_rows(t_old, now)
        start = delay.predict_history(learned.rollout, rows, v[0, :4].astype(np.float64))
        reference, t_first, _ = path_reference(flight.reference())
        want = mpc.evaluate_action_sequences(learned, start, v[:, 4:].astype(np.float64), reference,
                                             t_old + 3 * learned.dt - t_first, server.cost_cfg)
        np.testing.assert_allclose(c, want, rtol=1e-5)
    finally:
        ros_client.destroy_subscription(sub)
        ros_client.destroy_publisher(pub)
        executor.remove_node(ros_client)
