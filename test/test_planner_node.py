"""planner_node and sim_node: the parameter records, the ROS-free controller (inputs, plans, the safe
command), and the real nodes in their own processes over loopback DDS: the closed loop around the simulator
and the faults that must give the safe command, a /diagnostics count and never a non-finite command.

The planner flies the nominal dynamics with a small budget (GN, T = 30, 3 knots, 1 iteration) so that a plan is
cheap on a loaded 2-core machine; time limits are generous (a slow plan is held, not discarded), so these
tests check behaviour, not speed (speed: benchmarks/bench_closed_loop_realtime.py).
"""
import dataclasses
import json
import math
import os
import sys
import time

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry, Path
from std_msgs.msg import Float32MultiArray

from lhdyn_ros import resources, state
from lhdyn_ros.node import convert, parameters, planner_parameters
from lhdyn_ros.node.controller import Controller, path_reference_in
from lhdyn_ros.node.forecaster import Skip
from lhdyn_ros.planning.mpc import PlannerConfig

DT_NS = 10_000_000
T0_NS = 1_700_000_000 * 10**9
#: the light planner of these tests, as ROS parameters
LIGHT = {"mpc_horizon": 30, "mpc_knots": 3, "mpc_iterations": 1, "mpc_first_iterations": 2}


# ------------------------------------------------------------------------------------------ parameters
def test_planner_yaml_is_generated_from_the_records():
    assert resources.config_file("planner.yaml").read_text() == planner_parameters.yaml_text()


def test_every_planner_config_field_is_a_ros_parameter_with_its_default_and_limits():
    records = {p.name: p for p in planner_parameters.planner_records()}
    for f in dataclasses.fields(PlannerConfig):
        p = records[planner_parameters.MPC_PREFIX + f.name]
        assert p.default == f.default and type(p.default) is type(f.default)
        if f.metadata.get("minimum") is not None:
            assert p.range[0] == f.metadata["minimum"]
        if f.metadata.get("choices"):
            assert p.choices == tuple(f.metadata["choices"])
    values = parameters.check(dict({p: r.default for p, r in records.items()}, mpc_knots=4),
                              planner_parameters.planner_records())
    assert planner_parameters.planner_config(values) == PlannerConfig(knots=4)
    with pytest.raises(Exception, match="mpc_horizon"):
        parameters.check(dict({p: r.default for p, r in records.items()}, mpc_horizon=1),
                         planner_parameters.planner_records())
    # shared input records are the predictor's own, not copies
    assert records["max_gap_s"] is parameters.BY_NAME["max_gap_s"]


# ------------------------------------------------------------------------------------ the controller
def hover_odom(stamp_ns, z=1.0):
    m = Odometry()
    m.header.stamp = convert.ns_to_stamp(stamp_ns)
    m.header.frame_id = "world"
    m.pose.pose.position.z = z
    m.pose.pose.orientation.w = 1.0
    return m


def path_msg(times_s, positions):
    msg = Path()
    msg.header.frame_id = "world"
    for t, p in zip(times_s, positions):
        ps = PoseStamped()
        ps.header.stamp = convert.ns_to_stamp(int(round(t * 1e9)))
        ps.pose.position.x, ps.pose.position.y, ps.pose.position.z = (float(x) for x in p)
        ps.pose.orientation.w = 1.0
        msg.poses.append(ps)
    return msg


@pytest.fixture(scope="module")
def nominal():
    import torch

    from lhdyn_ros.planning import dynamics
    torch.set_num_threads(1)
    return dynamics.nominal()


def make_controller(dyn, **over):
    from lhdyn_ros.planning.mpc import Planner

    records = planner_parameters.planner_records()
    p = parameters.check(dict({r.name: r.default for r in records}, **{**LIGHT, **over}), records)
    cfg = planner_parameters.planner_config(p)
    return Controller(dict(p, command_lead_s=0.0), dyn, Planner(dyn, cfg), cfg)


def feed(ctl, dyn, k0, n, now0=100.0):
    """n hover samples (motor speeds first) from sample k0; returns the monotonic time after the last."""
    for k in range(k0, k0 + n):
        now = now0 + 0.01 * k
        assert ctl.motors(Float32MultiArray(data=[float(x) for x in dyn.u_hover]), now) is None
        r = ctl.odometry(hover_odom(T0_NS + k * DT_NS), now, T0_NS + k * DT_NS + 1_000_000)
        assert not isinstance(r, Skip), r
    return now


def test_controller_plans_from_the_history_and_commands_the_plan_for_the_time(nominal):
    ctl = make_controller(nominal, plan_timeout_s=10.0)  # no time limit here: the first plan builds buffers
    assert ctl.command(100.0).source == "hover"  # before any odometry
    now = feed(ctl, nominal, 0, 5)
    t_now = (T0_NS + 4 * DT_NS) * 1e-9
    assert ctl.replan(now, t_now).key == "no_reference"
    assert ctl.command(now).source == "hover"
    assert ctl.reference_msg(path_msg([0.0, 1.0], [[0, 0, 1.0], [0, 0, 1.0]])) is None
    assert ctl.replan(now, t_now).key == "not_ready"  # 5 samples, H = 20 rows needed
    now = feed(ctl, nominal, 5, 25)
    t = (T0_NS + 29 * DT_NS) * 1e-9
    res = ctl.replan(now, t)
    assert not isinstance(res, Skip), res
    assert res.ok and res.controls.shape == (30, 4)
    assert np.all(res.controls >= nominal.u_min - 1e-9) and np.all(res.controls <= nominal.u_max + 1e-9)
    # commands on the odometry's clock (newest stamp t + time since its arrival): control 2 of the plan
    c = ctl.command(now + 0.025)
    assert c.source == "plan" and np.array_equal(c.u, res.controls[2])
    assert np.all(np.abs(res.controls - nominal.u_hover) < 50.0)  # hovering on the reference: near hover speed
    # older than plan_hold_s (0.1 s): the hover speeds
    assert ctl.command(now + 0.2).source == "hover"
    assert np.array_equal(ctl.command(now + 0.2).u, nominal.u_hover)


def ticks(plan_s, seconds=1.0, period=0.01, due=None):
    """The command timer as rclpy runs it (measured: a 10 ms timer whose callback takes 23 ms runs once late,
    at once, and skips the tick after), each plan callback taking ``plan_s``: the start times of the plans,
    chosen by ``due(now, tick)``."""
    plans, sched, now, tick = [], 0.0, 0.0, 0
    while now < seconds:
        start = max(sched, now)
        busy = 0.0002
        if due(start, tick):
            plans.append(start)
            busy = plan_s
        tick += 1
        sched += period
        if sched < start:  # the schedule lags: the next boundary after this call
            sched = period * (math.floor(start / period + 1e-9) + 1)
        now = start + busy
    return np.array(plans)


@pytest.mark.parametrize("plan_ms", [17.0, 23.0, 30.0])
def test_plans_come_one_plan_period_apart_when_they_take_longer_than_a_command_period(nominal, plan_ms):
    """At 50 Hz on 100 Hz command ticks, plans taking 17-30 ms: the next starts on the first tick 20 ms after
    the last started, so the plan rate is 50 Hz while a plan fits its period and 1 / plan time past it; every
    second tick instead (the ticks a long plan covered run late or not at all) gives 25-33 Hz for plans of
    23-30 ms. Never two plans within one command period."""
    ctl = make_controller(nominal, control_rate_hz=50.0, command_rate_hz=100.0)
    got = ticks(plan_ms * 1e-3, due=lambda now, tick: ctl.plan_due(now))
    every_second = ticks(plan_ms * 1e-3, due=lambda now, tick: tick % 2 == 0)
    want = min(50.0, 1e3 / plan_ms)
    assert len(got) >= 0.93 * want, (len(got), want)
    assert np.diff(got).min() >= 0.015 - 1e-9
    if plan_ms > 20:  # the every-n-th-tick cadence loses plans (so this test can fail)
        assert len(every_second) <= 0.85 * want, (len(every_second), want)


def test_bad_inputs_and_a_slow_plan_give_the_safe_command(nominal):
    ctl = make_controller(nominal, plan_timeout_s=1e-6)
    ctl.reference_msg(path_msg([0.0, 1.0], [[0, 0, 1.0], [0, 0, 1.0]]))
    now = feed(ctl, nominal, 0, 30)
    t = (T0_NS + 29 * DT_NS) * 1e-9
    r = ctl.replan(now, t)
    assert isinstance(r, Skip) and r.key == "plan_timeout"
    assert ctl.command(now).source == "hover"
    # a NaN odometry message is refused and leaves the history as it was
    bad = hover_odom(T0_NS + 30 * DT_NS)
    bad.pose.pose.position.x = math.nan
    assert ctl.odometry(bad, now + 0.01, T0_NS + 30 * DT_NS).key == "odom_bad"
    assert ctl.inputs.ring.count == 30
    # no odometry for longer than odom_stale_s
    assert ctl.replan(now + 0.5, t + 0.5).key == "odom_stale"
    # a reference with a NaN pose is refused, the one there is kept
    ref = ctl.reference
    assert ctl.reference_msg(path_msg([0.0, 1.0], [[0, 0, 1.0], [math.nan, 0, 1.0]])).key == "reference_bad"
    assert ctl.reference is ref


def test_path_reference_checks():
    times, pos, yaw = path_reference_in(path_msg([5.0, 5.5, 6.0], [[0, 0, 1], [1, 0, 1], [2, 0, 1]]))
    assert np.allclose(times, [5.0, 5.5, 6.0]) and np.allclose(pos[:, 0], [0, 1, 2]) and np.allclose(yaw, 0)
    with pytest.raises(convert.BadInput, match="pose 1: stamp"):
        path_reference_in(path_msg([5.0, 5.0], [[0, 0, 1], [1, 0, 1]]))
    with pytest.raises(convert.BadInput, match="pose 1: non-finite position"):
        path_reference_in(path_msg([5.0, 6.0], [[0, 0, 1], [math.inf, 0, 1]]))
    with pytest.raises(convert.BadInput, match="no poses"):
        path_reference_in(Path())
    msg = path_msg([5.0, 6.0], [[0, 0, 1], [1, 0, 1]])
    msg.poses[0].pose.orientation.w = 0.0
    with pytest.raises(convert.BadInput, match="pose 0: orientation"):
        path_reference_in(msg)


# ------------------------------------------------------------------------------------- ROS processes
ros = pytest.mark.ros


class Watcher:
    """The test's rclpy node: records every command (checked finite) and the planner's /diagnostics."""

    def __init__(self, name="lhdyn_planner_test"):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray

        from lhdyn_ros.tools.replay import QOS
        self.rclpy = rclpy
        rclpy.init()
        self.node = rclpy.create_node(name)
        self.commands, self.nonfinite, self.diag = [], 0, {}
        self.node.create_subscription(Float32MultiArray, "/motor_commands", self._on_cmd, QOS)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 10)
        self.pub_odom = self.node.create_publisher(Odometry, "/odom", QOS)
        self.pub_motor = self.node.create_publisher(Float32MultiArray, "/motor_speeds", QOS)
        self.pub_ref = self.node.create_publisher(Path, "/planner_node/reference", QOS)

    def _on_cmd(self, msg):
        u = np.asarray(msg.data, dtype=float)
        if u.shape != (4,) or not np.all(np.isfinite(u)):
            self.nonfinite += 1
        self.commands.append(u)

    def _on_diag(self, msg):
        for s in msg.status:
            if s.name == "lhdyn_ros: planner_node":
                self.diag = {"level": s.level, "message": s.message, **{kv.key: kv.value for kv in s.values}}

    def count(self, key):
        return int(self.diag.get(f"count.{key}", 0))

    def spin_for(self, seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.rclpy.spin_once(self.node, timeout_sec=min(0.01, max(0.0, end - time.monotonic())))

    def wait_until(self, cond, timeout):
        end = time.monotonic() + timeout
        while time.monotonic() < end and not cond():
            self.spin_for(0.05)
        return cond()

    def close(self):
        self.node.destroy_node()
        self.rclpy.shutdown()


@pytest.fixture
def watcher():
    w = Watcher()
    yield w
    w.close()


def planner_args(**params):
    params = {"controller": "nominal", **LIGHT, "diagnostics_period_s": 0.2, **params}
    args = [sys.executable, "-m", "lhdyn_ros.node.planner_node", "--ros-args"]
    for k, v in params.items():
        args += ["-p", f"{k}:={v}"]
    return args


@ros
def test_planner_node_flies_the_simulator_in_closed_loop(tmp_path, watcher):
    from lhdyn_ros.tools.replay import launch, stop

    ref = tmp_path / "ref.csv"
    ref.write_text("t,x,y,z\n0,0,0,1\n1.5,0.3,0,1.1\n3,0.3,0,1.1\n")
    # the plant in lockstep with the planner (its /clock, the planner on it): the flight does not depend on
    # the machine's load (real time: benchmarks/bench_closed_loop_realtime.py)
    planner = launch(planner_args(reference_file=ref, result_path=tmp_path / "planner.json", use_sim_time="true",
                                  plan_timeout_s=10.0, nice=1), tmp_path / "planner.log")
    sim = launch([sys.executable, "-m", "lhdyn_ros.node.sim_node", "--ros-args", "-p", f"reference:={ref}",
                  "-p", "seconds:=3.0", "-p", "warmup_s:=0.2", "-p", "wait_subscribers:=1", "-p", "max_error_m:=1.0",
                  "-p", "clock:=lockstep", "-p", "wait_command_s:=5.0",
                  "-p", f"result_path:={tmp_path / 'sim.json'}"], tmp_path / "sim.log")
    try:
        end = time.monotonic() + 180
        while sim.poll() is None and time.monotonic() < end:
            watcher.spin_for(0.1)
        assert sim.poll() == 0, (tmp_path / "sim.log").read_text()
    finally:
        stop(sim, 60)
        assert stop(planner, 60) == 0, (tmp_path / "planner.log").read_text()
    res = json.loads((tmp_path / "sim.json").read_text())
    plan = json.loads((tmp_path / "planner.json").read_text())
    log = (tmp_path / "planner.log").read_text()
    assert not res["crashed"], (res["crash_reason"], plan["fallbacks"], log[-2000:])
    assert res["flown_s"] >= 3.0 - 1e-6
    assert res["max_error_m"] < 0.5, (res["max_error_m"], plan["fallbacks"])
    assert plan["plans_good"] > 0 and plan["commands"].get("plan", 0) > 0, plan
    assert res["commands_bad"] == 0 and plan["nonfinite_commands"] == 0
    # every step after the warm-up waited for its command (lockstep): 280 of them
    assert res["counts"]["command_waits_timed_out"] == 0 and res["counts"]["commands"] >= 280, res["counts"]
    assert watcher.nonfinite == 0 and len(watcher.commands) > 0
    started = os.getpriority(os.PRIO_PROCESS, 0)
    assert f"priority SCHED_OTHER, nice {min(19, started + 1)}" in log, log[:2000]  # the nice parameter


class LockstepFeed:
    """A hovering vehicle's odometry and motor speeds, one 10 ms step at a time on a /clock of its own (the
    planner on ``use_sim_time``): each step waits for the planner's next command, so what the planner sees
    does not depend on the machine's load."""

    def __init__(self, w: Watcher, u_hover: float):
        from rosgraph_msgs.msg import Clock

        from lhdyn_ros.tools.replay import QOS
        self.w, self.u = w, u_hover
        self.t_ns = w.node.get_clock().now().nanoseconds
        self.pub_clock = w.node.create_publisher(Clock, "/clock", QOS)
        self.Clock = Clock

    def step(self, odom=True, mutate=None, wait=True):
        self.t_ns += DT_NS
        n0 = len(self.w.commands)
        if odom:
            self.w.pub_motor.publish(Float32MultiArray(data=[self.u] * 4))
            msg = hover_odom(self.t_ns)
            if mutate is not None:
                mutate(msg)
            self.w.pub_odom.publish(msg)
        self.pub_clock.publish(self.Clock(clock=convert.ns_to_stamp(self.t_ns)))
        if wait:  # the planner's command for this step (its timer runs on this clock)
            self.w.wait_until(lambda: len(self.w.commands) > n0, 10.0)

    def until(self, cond, steps=300, **kw):
        """Steps until ``cond()`` (the /diagnostics of the planner come every 0.2 s of this clock)."""
        for _ in range(steps):
            if cond():
                return True
            self.step(**kw)
        self.w.spin_for(0.2)
        return cond()


def start_planner(tmp_path, watcher, **params):
    from lhdyn_ros.tools.replay import launch
    proc = launch(planner_args(use_sim_time="true", **params), tmp_path / "p.log")
    ok = watcher.wait_until(lambda: watcher.pub_odom.get_subscription_count() >= 1
                            and watcher.pub_ref.get_subscription_count() >= 1, 300)
    assert ok, (tmp_path / "p.log").read_text()
    return proc


@ros
def test_planner_node_faults_give_the_safe_command_and_a_diagnostics_count(tmp_path, watcher, nominal):
    from lhdyn_ros.tools.replay import stop

    planner = start_planner(tmp_path, watcher, plan_timeout_s=10.0, result_path=tmp_path / "planner.json")
    feed = LockstepFeed(watcher, float(nominal.u_hover[0]))
    w = watcher
    try:
        feed.step(wait=False)  # the first odometry: commands from now on
        # no reference yet: hover commands, counted
        assert feed.until(lambda: w.count("no_reference") > 0 and w.count("command.hover") > 0), w.diag
        assert w.count("command.plan") == 0, w.diag
        # a reference with a NaN pose: refused and counted, still hover
        stamp = feed.t_ns * 1e-9
        w.pub_ref.publish(path_msg([stamp, stamp + 2], [[0, 0, 1], [math.nan, 0, 1]]))
        assert feed.until(lambda: w.count("reference_bad") == 1), w.diag
        assert w.count("command.plan") == 0, w.diag
        # a good reference: plans
        w.pub_ref.publish(path_msg([stamp, stamp + 20], [[0, 0, 1], [0, 0, 1]]))
        assert feed.until(lambda: w.count("command.plan") > 0), w.diag
        # NaN odometry: refused and counted; with no good odometry any more the held plan, then hover after
        # plan_hold_s, counted as odom_stale after odom_stale_s
        hover_before = w.count("command.hover")
        assert feed.until(lambda: w.count("odom_bad") >= 1,
                          mutate=lambda m: setattr(m.pose.pose.position, "y", math.nan)), w.diag
        assert feed.until(lambda: w.count("odom_stale") > 0 and w.count("command.hover") > hover_before,
                          odom=False), w.diag
    finally:
        assert stop(planner, 60) == 0, (tmp_path / "p.log").read_text()
    assert w.nonfinite == 0 and len(w.commands) > 0
    result = json.loads((tmp_path / "planner.json").read_text())
    assert result["nonfinite_commands"] == 0 and result["fallbacks"]["reference_bad"] == 1


@ros
def test_planner_node_forced_timeout_only_ever_sends_the_hover_command(tmp_path, watcher, nominal):
    from lhdyn_ros.tools.replay import stop

    planner = start_planner(tmp_path, watcher, plan_timeout_s=1e-6)
    feed = LockstepFeed(watcher, float(nominal.u_hover[0]))
    try:
        feed.step(wait=False)
        stamp = feed.t_ns * 1e-9
        watcher.pub_ref.publish(path_msg([stamp, stamp + 20], [[0, 0, 1], [0, 0, 1]]))
        assert feed.until(lambda: watcher.count("plan_timeout") >= 5), watcher.diag
    finally:
        assert stop(planner, 60) == 0, (tmp_path / "p.log").read_text()
    assert watcher.count("command.plan") == 0 and watcher.count("command.held_plan") == 0, watcher.diag
    assert watcher.nonfinite == 0 and len(watcher.commands) > 0
    assert np.allclose(np.array(watcher.commands), np.float32(nominal.u_hover[0]))


@ros
def test_lhdyn_fly_realtime_runs_predictor_planner_and_simulator_and_writes_the_result(tmp_path):
    import subprocess

    out = tmp_path / "out.json"
    proc = subprocess.run([sys.executable, "-m", "lhdyn_ros.cli", "fly", "--realtime", "--reference", "hover:0.2",
                           "--controller", "nominal", "--seconds", "2", "--horizon", "30", "--knots", "3",
                           "--iterations", "1", "--json", str(out)], capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    r = json.loads(out.read_text())
    for key in ("rmse_m", "max_error_m", "crashed", "plan_ms_p50", "plan_ms_p99", "nonfinite_commands", "fallbacks",
                "predictor_latency_ms", "effort_rad_s", "t", "p", "p_ref"):
        assert key in r, key
    assert r["mode"] == "realtime" and r["controller"] == "nominal" and r["planner"]["knots"] == 3
    assert r["checkpoint"] is None  # nominal: the vehicle's parameters
    assert r["nonfinite_commands"] == 0 and r["plans"] > 0
    assert r["predictor_latency_ms"]["n"] > 0  # the predictor forecast the flight's odometry, as received here
    from lhdyn_ros.planning.realtime import SIM_NICE
    assert r["sim_priority"] == f"SCHED_OTHER, nice {min(19, os.nice(0) + SIM_NICE)}"  # the plant yields its core
    if len(os.sched_getaffinity(0)) > 1:  # --cpus split (the default): the planner on a CPU of its own
        assert r["cpus"]["planner_node"] == [max(os.sched_getaffinity(0))]
        assert r["cpus"]["predictor_node"] == r["cpus"]["receiver"] == r["cpus"]["sim_node"]
        assert not set(r["cpus"]["planner_node"]) & set(r["cpus"]["predictor_node"])
    assert "nominal on hover:0.2" in proc.stdout


def test_the_flights_predictor_latency_counts_the_odometry_from_a_stamp_on():
    """``predictor_latency_ms`` of ``lhdyn fly --realtime``: receive - send time of each odometry message stamped
    at ``from_ns`` or later (the warm-up's end), and how many of those got no forecast."""
    from lhdyn_ros.planning.realtime import latency

    sent_ns, sent_s = [10, 20, 30, 40], [1.0, 1.01, 1.02, 1.03]
    got = {10: 1.5, 20: 1.012, 40: 1.034}  # 10: a first forecast, half a second late; 30: none
    whole = latency(sent_ns, sent_s, got)
    assert whole["n"] == 3 and whole["without_forecast"] == 1 and whole["max"] == pytest.approx(500.0)
    late = latency(sent_ns, sent_s, got, from_ns=20)
    assert late["n"] == 2 and late["without_forecast"] == 1
    assert late["max"] == pytest.approx(4.0) and late["p50"] == pytest.approx(3.0)
    assert late["samples_ms"] == pytest.approx([2.0, 4.0])
    assert latency(sent_ns, sent_s, {}, from_ns=50) == {"n": 0, "without_forecast": 0, "samples_ms": []}


@ros
def test_lhdyn_fly_realtime_flies_through_candidate_node(tmp_path):
    """``--forecast-source candidates``: a candidate_node beside predictor_node, and the planner's MPPI gets
    every cost from it (the only test of the three processes on the candidate path; ~15 s). The plan budget is
    generous (``plan_timeout_s`` 0.5 s, 10x the default): this checks the path, not its speed (on a loaded
    2-core machine a round trip can pass the default 50 ms); not more, because a request sent while
    candidate_node's subscription is still matching is lost and costs its plan that budget."""
    from lhdyn_ros.planning import fly, realtime

    opts = fly.FlyOptions(reference="hover:0.2", controller="learned", seconds=3.0, realtime=True,
                          forecast_source="candidates")
    cfg = PlannerConfig(method="mppi", horizon=20, knots=2, samples=16, iterations=1, first_iterations=1,
                        skip_mean_check=True)
    r = realtime.run_realtime(opts, cfg, fly.setup(opts), fly.load_reference(opts.reference, 0, 3.0),
                              run_dir=tmp_path, planner_params={"plan_timeout_s": 0.5})
    planner = json.loads((tmp_path / "planner.json").read_text())
    assert r["forecast_source"] == planner["forecast_source"] == "candidates"
    from lhdyn_ros import resources
    assert r["checkpoint"] == str(resources.bundled_model())  # no --model: the bundled one, as in lockstep
    assert planner["plans_good"] > 0 and r["commands_by_source"].get("plan", 0) > 0, (r["fallback_reasons"],
                                                                                      planner["fallbacks"])
    assert r["nonfinite_commands"] == 0 and planner["nonfinite_commands"] == 0
    log = (tmp_path / "candidate_node.log").read_text()  # started on its own, beside predictor_node
    assert "candidate_cost_requests" in log
    if len(os.sched_getaffinity(0)) > 1:  # --cpus split: the cost path on the planner's CPUs
        assert r["cpus"]["candidate_node"] == r["cpus"]["planner_node"] != r["cpus"]["predictor_node"]
    with pytest.raises(Exception, match="--method mppi"):  # Gauss-Newton needs residual vectors
        realtime.run_realtime(opts, PlannerConfig(), fly.setup(opts), fly.load_reference(opts.reference, 0, 3.0))


@ros
def test_a_planner_config_with_ints_for_floats_reaches_planner_node_as_its_config():
    """``lhdyn fly --realtime`` passes its PlannerConfig to planner_node as ``-p mpc_<field>:=value``; ROS
    parameters are typed, and planner_node refuses an integer for a floating-point one. A config written with
    ints (``sigma=20``) and one with a value printed in e-notation (``1e-05``) declare as the same config."""
    from pathlib import Path as FilePath

    import rclpy
    from rclpy.node import Node

    from lhdyn_ros.planning import fly, realtime

    cfg = PlannerConfig(method="mppi", sigma=20, temperature=1, w_effort=1e-5, horizon=30, knots=3)
    opts = fly.FlyOptions(reference="hover:0.2", controller="nominal", seconds=1.0)
    argv = realtime.node_commands(opts, cfg, fly.setup(opts), FilePath("run"), FilePath("ref.csv"), 1.0)
    args = argv["planner_node"][argv["planner_node"].index("--ros-args"):]
    context = rclpy.Context()
    rclpy.init(args=["planner_node", *args], context=context)
    try:
        node = Node("planner_node", context=context)
        values = parameters.declare(node, planner_parameters.planner_records(), "config/planner.yaml")
        assert planner_parameters.planner_config(values) == cfg
        assert type(values["mpc_sigma"]) is float and values["mpc_sigma"] == 20.0
        node.destroy_node()
    finally:
        rclpy.shutdown(context=context)


@pytest.mark.ros
def test_planner_node_times_its_inputs_from_their_arrival_not_from_when_it_takes_them(ros_client):
    """A planner_node that is busy (a plan, a timer, another process on the CPU) takes the odometry waiting
    for it late. Its arrival is when the middleware received it, so the time the commands are picked for (the
    newest stamp plus the time since it arrived) and the delay the plan is rolled forward over count from
    there: here the node takes each message 80 ms after it was sent, through the executor and through the
    drain before a plan, and holds it 80 ms old, not fresh."""
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from lhdyn_ros.node.planner_node import PlannerNode
    from lhdyn_ros.node.sim_node import odometry_of_row

    topics = {"odom_topic": "/arrival_test/odom", "motor_topic": "/arrival_test/motors",
              "command_topic": "/arrival_test/commands", "reference_topic": "/arrival_test/reference"}
    node = PlannerNode(parameter_overrides=[Parameter("controller", value="nominal"),
                                            *(Parameter(k, value=v) for k, v in {**LIGHT, **topics}.items())])
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    qos = convert.qos(5, node.p["input_reliability"] == "reliable")
    pub_odom = ros_client.create_publisher(Odometry, topics["odom_topic"], qos)
    pub_motor = ros_client.create_publisher(Float32MultiArray, topics["motor_topic"], qos)
    try:
        end = time.monotonic() + 30
        while (pub_odom.get_subscription_count() < 1 or pub_motor.get_subscription_count() < 1) and \
                time.monotonic() < end:
            executor.spin_once(0.05)
        row = np.zeros(state.ROW_DIM)
        row[state.Q.start], row[state.P.start + 2] = 1.0, 1.0
        ages = []
        for take in ("executor", "drain"):
            pub_motor.publish(Float32MultiArray(data=[float(x) for x in node.ctl.u_hover]))
            pub_odom.publish(odometry_of_row(row, time.time_ns() - 1_000_000, "world", "base_link"))
            sent = time.monotonic()
            before = node.ctl.inputs.odom_arrival
            time.sleep(0.08)  # the node is busy: the messages wait in DDS
            if take == "executor":
                while node.ctl.inputs.odom_arrival == before and time.monotonic() < end:
                    executor.spin_once(0.01)
            else:
                node._drain()
            assert node.ctl.inputs.odom_arrival != before, take
            ages.append((take, time.monotonic() - node.ctl.inputs.odom_arrival, node.ctl.inputs.odom_arrival - sent))
        for take, age, after_send in ages:
            assert age >= 0.075, (take, age)  # taken 80 ms late, still 80 ms old (the old arrival: ~0)
            assert -0.01 < after_send < 0.03, (take, after_send)  # received about when it was sent
    finally:
        executor.shutdown(1.0)
        node.destroy_node()


@pytest.mark.ros
def test_sim_node_integrates_only_at_its_ticks_each_command_from_its_arrival(ros_client):
    """sim_node in real time: a command between two ticks costs no integration when it arrives (the plant's
    work would take the CPU from the nodes answering the last odometry); at the next tick the plant runs with
    the held command up to the command's arrival (as the middleware received it), then with the command."""
    from rclpy.parameter import Parameter

    from lhdyn_ros.node.sim_node import PHYSICS_DT, SimNode

    node = SimNode(parameter_overrides=[Parameter("seconds", value=2.0), Parameter("warmup_s", value=0.0),
                                        Parameter("wait_subscribers", value=0),
                                        Parameter("command_topic", value="/sim_tick_test/commands")])
    try:
        steps, real = [], node.plant.step
        node.plant.step = lambda u, dt: (steps.append((float(u[0]), round(dt / PHYSICS_DT))), real(u, dt))[1]
        hover = float(node.hover[0])
        assert node._started()
        time.sleep(0.006)
        sent_ns = time.time_ns()
        node.on_command(Float32MultiArray(data=[hover + 50.0] * 4), {"received_timestamp": sent_ns})
        time.sleep(0.006)  # the command waits; nothing integrated yet
        assert steps == [] and node.steps == 0
        node.on_tick()
        assert [u for u, _ in steps] == pytest.approx([hover, hover + 50.0], abs=1e-3), steps
        assert 2 <= steps[0][1] <= 3 and sum(n for _, n in steps) == node.steps, steps  # arrival ~6 ms in
        assert node.counts["commands"] == 1 and node.command_late_s == [0.0]
    finally:
        node.destroy_node()
