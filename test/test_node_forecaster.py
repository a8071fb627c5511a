"""The node's bad-input contract (docs/node.md, "Bad input") on the ROS-free Forecaster: messages in,
forecasts or typed refusals out, with the bundled model and times passed in (no DDS, no clock)."""
import math

import numpy as np
import pytest
import torch
from nav_msgs.msg import Odometry
from std_msgs.msg import Float32MultiArray

from lhdyn_ros import checkpoint
from lhdyn_ros import model as M
from lhdyn_ros import quaternion as quat
from lhdyn_ros.errors import ModelError
from lhdyn_ros.node import convert, parameters
from lhdyn_ros.node.forecaster import (
    FUTURE_CONFIRM,
    MAX_FRAME_ID,
    Accepted,
    Forecast,
    Forecaster,
    Skip,
    candidate_budget,
    candidate_bytes,
    load_engines,
)

DT_NS = 10_000_000
T0_NS = 1_700_000_000 * 10**9  # a wall-clock-like stamp: the node clock below is the same clock
U = np.array([800.0, 810.0, 790.0, 805.0])


def odom(stamp_ns, k=0, frame="world"):
    """A vehicle flying +x at 2 m/s, level, slowly yawing; twist in the body frame."""
    m = Odometry()
    m.header.stamp = convert.ns_to_stamp(stamp_ns)
    m.header.frame_id = frame
    t = k * 0.01
    q = quat.from_axis_angle([0, 0, 1], 0.1 * t)
    m.pose.pose.position.x, m.pose.pose.position.z = 2.0 * t, 1.0
    o = m.pose.pose.orientation
    o.w, o.x, o.y, o.z = (float(x) for x in q)
    vb = quat.rotate_inverse(q, np.array([2.0, 0.0, 0.0]))
    m.twist.twist.linear.x, m.twist.twist.linear.y, m.twist.twist.linear.z = (float(x) for x in vb)
    m.twist.twist.angular.z = 0.1
    return m


def motors(u=U):
    return Float32MultiArray(data=[float(x) for x in u])


class Clock:
    """Feeds a forecaster a live-looking stream: arrival time and node clock advance with the stamps."""

    def __init__(self, fc):
        self.fc, self.k, self.now = fc, 0, 100.0

    @property
    def stamp(self):
        return T0_NS + self.k * DT_NS

    def clock_ns(self):
        return self.stamp + 2_000_000  # the node clock: 2 ms after the newest stamp

    def feed(self, n=30, motors_too=True, **kw):
        r = None
        for _ in range(n):
            self.k += 1
            self.now += 0.01
            if motors_too:
                assert self.fc.motors(motors(), self.now) is None
            r = self.fc.odometry(odom(self.stamp, self.k, **kw), self.now, self.clock_ns())
        return r

    def send(self, msg):
        """One odometry message ``msg`` arriving now (after one period)."""
        self.now += 0.01
        self.fc.motors(motors(), self.now)
        return self.fc.odometry(msg, self.now, self.clock_ns())

    def forecast(self):
        return self.fc.forecast(self.fc.ring.newest_t, self.now)


@pytest.fixture(scope="module")
def engines():
    torch.set_num_threads(1)
    return load_engines(parameters.defaults())


@pytest.fixture
def live(engines):
    c = Clock(Forecaster(parameters.defaults(), engines))
    assert isinstance(c.feed(30), Accepted)
    return c


def test_good_stream_forecasts_from_the_newest_stamp(live):
    f = live.forecast()
    assert isinstance(f, Forecast) and f.states.shape == (60, 13) and np.all(np.isfinite(f.states))
    assert f.stamp_ns == live.stamp and f.frame_id == "world" and not f.with_plan
    # step 1 is one 10 ms step from the current position at 2 m/s
    assert abs(f.states[0, 0] - 2.0 * live.k * 0.01 - 0.02) < 0.01


def _nan_position(m):
    m.pose.pose.position.y = float("nan")


def _inf_twist(m):
    m.twist.twist.angular.z = float("inf")


def _zero_quaternion(m):
    o = m.pose.pose.orientation
    o.w = o.x = o.y = o.z = 0.0


def _long_frame(m):
    m.header.frame_id = "f" * (MAX_FRAME_ID + 1)


def _bad_nanosec(m):
    m.header.stamp.nanosec = 1_000_000_000


@pytest.mark.parametrize("mutate, text", [(_nan_position, "position.y"), (_inf_twist, "twist.angular.z"),
                                          (_zero_quaternion, "norm"), (_long_frame, "frame_id"),
                                          (_bad_nanosec, "nanosec")])
def test_bad_odometry_is_dropped_and_good_data_forecasts_again(live, mutate, text):
    n = live.fc.ring.count
    msg = odom(live.stamp + DT_NS, live.k + 1)
    mutate(msg)
    r = live.send(msg)
    assert isinstance(r, Skip) and r.key == "odom_bad" and text in r.text, r
    assert live.fc.ring.count == n
    live.k += 1
    assert isinstance(live.feed(1), Accepted) and isinstance(live.forecast(), Forecast)


def test_non_unit_quaternion_is_repaired_and_said(live):
    live.k += 1
    msg = odom(live.stamp, live.k)
    o = msg.pose.pose.orientation
    o.w, o.x, o.y, o.z = 1.3 * o.w, 1.3 * o.x, 1.3 * o.y, 1.3 * o.z
    r = live.send(msg)
    assert isinstance(r, Accepted) and [n.key for n in r.notes] == ["odom_repaired"]
    assert not r.notes[0].status and isinstance(live.forecast(), Forecast)


def test_backwards_stamps_dropped_and_a_clock_reset_restarts_the_history(live):
    r = live.send(odom(live.stamp - 3 * DT_NS, live.k))
    assert isinstance(r, Skip) and r.key == "odom_backwards"
    r = live.send(odom(live.stamp - 30 * 10**9, live.k))
    assert isinstance(r, Accepted) and r.notes[0].key == "odom_clock_reset" and r.notes[0].status
    assert live.fc.ring.count == 1
    assert live.forecast().key == "not_ready"
    live.k -= 3000  # the stream goes on from the restarted clock
    live.feed(25)
    assert isinstance(live.forecast(), Forecast)


def test_gap_in_the_history_waits_for_gap_free_data(live):
    live.k += 20  # 0.2 s without odometry
    live.now += 0.2
    live.feed(1)
    r = live.forecast()
    assert r.key == "not_ready" and "gap" in r.text
    live.feed(20)
    assert isinstance(live.forecast(), Forecast)


def test_no_or_stale_or_bad_motor_speeds(engines):
    c = Clock(Forecaster(parameters.defaults(), engines))
    c.feed(30, motors_too=False)
    r = c.forecast()
    assert r.key == "motor_stale" and "no motor speeds" in r.text
    c.feed(30)
    assert isinstance(c.forecast(), Forecast)
    c.feed(15, motors_too=False)  # 0.15 s without motors: stale after motor_stale_s = 0.1 s
    r = c.forecast()
    assert r.key == "motor_stale" and "older than" in r.text
    for bad in ([500.0, 500.0, 500.0], [500.0, float("nan"), 500.0, 500.0]):
        r = c.fc.motors(Float32MultiArray(data=bad), c.now)
        assert isinstance(r, Skip) and r.key == "motor_bad"


def test_bad_plans_and_candidates_are_dropped(live):
    fc = live.fc
    assert fc.planned_controls(Float32MultiArray(data=[1.0] * 7), live.now).key == "plan_bad"
    nan = convert.multiarray_out(np.full((2, 60, 4), np.nan), ["c", "step", "motor"])
    assert fc.candidates(nan, live.now).key == "candidates_bad"
    assert fc.candidates(Float32MultiArray(data=[1.0] * 8), live.now).key == "candidates_bad"  # no layout
    long = convert.multiarray_out(np.full((1, 601, 4), 800.0), ["c", "step", "motor"])
    assert "601 steps" in fc.candidates(long, live.now).text
    many = convert.multiarray_out(np.full((1025, 2, 4), 800.0), ["c", "step", "motor"])
    assert "max_candidates 1024" in fc.candidates(many, live.now).text


def test_a_candidate_is_forecast_as_the_same_plan_would_be(live):
    """One convention for control sequences: candidate k's forecast is the forecast with plan k."""
    rng = np.random.default_rng(0)
    cand = U + rng.uniform(-80, 80, size=(3, 60, 4))
    r = live.fc.candidates(convert.multiarray_out(cand, ["candidate#7", "step", "motor"]), live.now)
    assert r.label == "candidate#7" and r.states.shape == (3, 60, 13) and r.states.dtype == np.float32
    for k in range(3):
        assert live.fc.planned_controls(convert.multiarray_out(cand[k], ["step", "motor"]), live.now) is None
        f = live.forecast()
        assert f.with_plan
        np.testing.assert_allclose(r.states[k], f.states, atol=2e-4)
    assert np.abs(r.states[0, -1] - r.states[1, -1]).max() > 1e-3  # the candidates differ
    # the plan's step 0 acts over the first step: a plan equal to the held speeds changes nothing
    live.fc.planned_controls(convert.multiarray_out(np.tile(U, (60, 1)), ["step", "motor"]), live.now)
    with_plan = live.forecast().states
    live.fc.plan = None
    np.testing.assert_allclose(with_plan, live.forecast().states, atol=1e-9)


def test_serialized_candidates_in_forecasts_written_into_a_given_array(live):
    """candidate_node's path: the request read in place from its CDR bytes and checked with the history it
    starts from, then its forecasts written into a given float32 array."""
    from rclpy.serialization import serialize_message

    cand = np.tile(U, (5, 60, 1)).astype(np.float32)
    raw = serialize_message(convert.multiarray_out(cand, ["plan#3", "step", "motor"]))
    req = live.fc.candidate_request(raw, live.now)
    assert not isinstance(req, Skip) and req.controls.shape == (5, 60, 4) and req.rows.shape == (20, 17)
    out = np.full((5, 60, 13), np.nan, dtype="<f4")
    r = live.fc.compute_candidates(req, out=out)
    assert r.label == "plan#3" and r.states is out
    np.testing.assert_allclose(out[4], live.forecast().states, atol=2e-4)
    assert live.fc.candidate_request(raw[:30], live.now).key == "candidates_bad"
    two_dims = serialize_message(convert.multiarray_out(cand[0], ["step", "motor"]))
    assert "2 dims" in live.fc.candidate_request(two_dims, live.now).text


def test_candidate_batch_over_the_memory_bound_is_refused_naming_it(engines):
    p = dict(parameters.defaults(), candidate_memory_mb=4)
    c = Clock(Forecaster(p, engines))
    c.feed(30)
    big = convert.multiarray_out(np.full((1024, 600, 4), 800.0, np.float32), ["c", "step", "motor"])
    r = c.fc.candidates(big, c.now)
    assert r.key == "candidates_too_large" and "over candidate_memory_mb 4 MiB" in r.text
    # a batch that fits is computed in parts, the engine's buffers within what the batch leaves
    small = np.tile(U, (40, 60, 1))  # the held motor speeds: each equals the odometry forecast
    r = c.fc.candidates(convert.multiarray_out(small, ["c", "step", "motor"]), c.now)
    assert r.states.shape == (40, 60, 13)
    assert c.fc.candidate_engine.buffered_bytes() <= candidate_budget(p) - candidate_bytes(40, 60)
    f = c.forecast()
    np.testing.assert_allclose(r.states[17], f.states, atol=2e-4)


def test_one_future_stamp_is_dropped_not_adopted(live):
    r = live.send(odom(live.stamp + 90 * DT_NS, live.k + 90))
    assert isinstance(r, Skip) and r.key == "odom_future" and "future_stamp_s" in r.text
    live.feed(5)  # the stream goes on: nothing is backwards
    assert isinstance(live.forecast(), Forecast) and live.fc.ring.newest_t == pytest.approx(live.stamp * 1e-9)


def test_a_sustained_forward_clock_jump_is_adopted(live):
    live.k += 100_000  # 1000 s ahead, and the node clock stays behind
    behind = live.stamp - 1000 * 10**9
    for i in range(FUTURE_CONFIRM):
        live.k += 1
        live.now += 0.01
        live.fc.motors(motors(), live.now)
        r = live.fc.odometry(odom(live.stamp, live.k), live.now, behind + i * DT_NS)
        assert isinstance(r, Skip) == (i < FUTURE_CONFIRM - 1), (i, r)
    assert r.notes[0].key == "odom_clock_jump"


def test_stamps_near_the_int32_seconds_limit_are_refused(live):
    r = live.fc.odometry(odom((2**31 - 1) * 10**9 - 30 * DT_NS, 0), live.now, (2**31 - 1) * 10**9)
    assert isinstance(r, Skip) and r.key == "odom_bad" and "int32" in r.text


def test_rate_limit_on_kilohertz_bursts(live):
    t = live.fc.ring.newest_t
    assert not live.fc.rate_limited(t)
    live.forecast()
    assert live.fc.rate_limited(t + 0.001) and not live.fc.rate_limited(t + 0.005)


def test_without_a_model_every_forecast_is_an_error_naming_why():
    fc = Forecaster(parameters.defaults(), None, "model: /x.pt: does not exist")
    r = fc.forecast(1.0, 0.0)
    assert r.key == "no_model" and r.error and "/x.pt" in r.text
    assert fc.candidates(Float32MultiArray(), 0.0).key == "no_model"


def test_a_model_that_diverges_later_is_reported_as_the_models_fault(live, engines):
    engine = engines[0]
    # a weight the forecast reads: a constant of the native form's step, or the exact mode's module
    w = engine._native.fns["1"][2][-1][-1] if engine.mode == "fast" else \
        engine.model.velocity_net.decoder.out.weight.detach().numpy()
    saved = w.copy()
    try:
        w[...] = float("nan")
        r = live.forecast()
    finally:
        w[...] = saved
    assert r.key == "forecast_nonfinite" and r.error and "model" in r.text and "finite inputs" in r.text


def _checkpoint(path, cfg=None, spoil=None):
    torch.manual_seed(0)
    m = M.build_model(cfg or M.preset("compact"))
    if spoil:
        with torch.no_grad():
            spoil(m)
    checkpoint.save_checkpoint(path, m, 100.0)
    return str(path)


@pytest.mark.parametrize("case, field", [
    ("history", "history 2000 is longer than ring_capacity 1024"),
    ("nan_weight", "weights not finite in velocity_net.decoder.out.weight"),
    ("negative_var", "running_var < 0"),
])
def test_checkpoints_the_node_cannot_serve_are_refused_at_load(tmp_path, case, field):
    spoil = {"nan_weight": lambda m: m.velocity_net.decoder.out.weight.fill_(float("nan")),
             "negative_var": lambda m: next(b for n, b in m.named_buffers() if n.endswith("running_var")).fill_(-1.0),
             "history": None}[case]
    cfg = M.preset("compact", history=2000) if case == "history" else None
    path = _checkpoint(tmp_path / f"{case}.pt", cfg, spoil)
    with pytest.raises(ModelError) as exc:
        load_engines(dict(parameters.defaults(), model_path=path))
    line = exc.value.line()
    assert field in line and path in line and "\n" not in line


def test_parameter_records_checks_and_config_file():
    from lhdyn_ros import resources
    from lhdyn_ros.errors import LhdynError

    assert resources.config_file("predictor.yaml").read_text() == parameters.yaml_text()
    d = parameters.descriptor(parameters.BY_NAME["horizon"])
    assert d.read_only and d.integer_range[0].to_value == 1000 and "from 1 to 1000" in d.additional_constraints
    d = parameters.descriptor(parameters.BY_NAME["twist_frame"])
    assert d.read_only and d.additional_constraints == "one of: body, world"
    assert parameters.descriptor(parameters.BY_NAME["max_gap_s"]).floating_point_range[0].from_value == 0.001
    for name, bad in (("twist_frame", "up"), ("horizon", 0), ("max_gap_s", 11.0), ("horizon", 6.0)):
        with pytest.raises(LhdynError, match=f"parameter {name}"):
            parameters.check(dict(parameters.defaults(), **{name: bad}))
    assert math.isclose(parameters.check(parameters.defaults())["max_gap_s"], 0.05)
