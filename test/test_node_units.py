"""The node's pure helpers: the sample ring and its grid resampling, and the message checks."""
import math

import numpy as np
import pytest
from nav_msgs.msg import Odometry
from std_msgs.msg import Float32MultiArray, MultiArrayDimension

from lhdyn_ros import quaternion as quat
from lhdyn_ros import state
from lhdyn_ros.node import convert
from lhdyn_ros.node.history import NotReady, SampleRing


def _row(t):
    r = np.zeros(state.ROW_DIM)
    r[state.P] = [t, 2 * t, -t]
    r[state.V] = [1.0, 2.0, -1.0]
    r[state.Q] = quat.from_axis_angle([0, 0, 1], 0.5 * t)  # yaw rate 0.5 rad/s
    r[state.W] = [0, 0, 0.5]
    r[state.U] = 600 + 10 * t
    return r


def test_window_interpolates_onto_grid_ending_at_newest_stamp():
    ring = SampleRing(64)
    rng = np.random.default_rng(0)
    t = 0.0
    for _ in range(60):  # ~200 Hz with jitter
        t += 0.005 + rng.uniform(-0.001, 0.001)
        assert ring.push(t, _row(t)) is None
    w = ring.window(t, 20, 0.01, 0.05)
    grid = t - 0.01 * np.arange(19, -1, -1)
    expect = np.stack([_row(g) for g in grid])
    np.testing.assert_allclose(w[:, state.P], expect[:, state.P], atol=1e-9)
    np.testing.assert_allclose(w[:, state.U], expect[:, state.U], atol=1e-9)
    # slerp of a constant-rate yaw is exact
    assert np.max(quat.error_angle(w[:, state.Q], expect[:, state.Q])) < 1e-9


def test_window_refuses_short_history_gaps_and_future():
    ring = SampleRing(64)
    with pytest.raises(NotReady, match="waiting"):
        ring.window(0.0, 20, 0.01, 0.05)
    for k in range(10):
        ring.push(k * 0.01, _row(k * 0.01))
    with pytest.raises(NotReady, match="history"):
        ring.window(0.09, 20, 0.01, 0.05)
    for k in range(10, 30):
        ring.push(k * 0.01 + 0.2, _row(k * 0.01))  # 0.2 s dropout
    with pytest.raises(NotReady, match="gap"):
        ring.window(0.30, 20, 0.01, 0.05)
    with pytest.raises(NotReady, match="after the newest"):
        ring.window(10.0, 20, 0.01, 0.05)


def test_window_is_ready_at_the_twentieth_message_of_exact_100_hz_stamps_at_wall_clock_scale():
    # ROS stamps near 1.8e9 s: t_end - 19 * 0.01 in float64 lands 2.4e-7 s before the first stamp
    base_ns = 1797528412_020_000_000
    ts = [(base_ns + k * 10_000_000) * 1e-9 for k in range(20)]
    assert ts[-1] - 0.01 * 19 < ts[0]
    ring = SampleRing(64)
    for t in ts:
        assert ring.push(t, _row(t - ts[0])) is None
    w = ring.window(ts[-1], 20, 0.01, 0.05)
    np.testing.assert_allclose(w[:, state.U], [_row(t - ts[0])[state.U] for t in ts], atol=1e-6)
    ring = SampleRing(64)
    for t in ts[1:]:
        ring.push(t, _row(t - ts[0]))
    with pytest.raises(NotReady, match="history"):
        ring.window(ts[-1], 20, 0.01, 0.05)  # one period short: still refused


def test_ring_drops_backwards_resets_on_clock_jump_and_stays_bounded():
    ring = SampleRing(16, reset_backwards_s=1.0)
    for k in range(100):
        ring.push(k * 0.01, _row(0))
    assert ring.count == 16 and ring.newest_t == pytest.approx(0.99)
    assert "not after" in ring.push(0.95, _row(0))
    assert "not after" in ring.push(0.99, _row(0))  # duplicate
    assert ring.count == 16
    assert ring.push(-5.0, _row(0)) == "reset"
    assert ring.count == 1 and ring.newest_t == -5.0


def _odom(p=(1, 2, 3), q=(1, 0, 0, 0), v=(1, 0, 0), w=(0, 0, 1), sec=5):
    m = Odometry()
    m.header.stamp.sec = sec
    m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z = p
    o = m.pose.pose.orientation
    o.w, o.x, o.y, o.z = q
    m.twist.twist.linear.x, m.twist.twist.linear.y, m.twist.twist.linear.z = v
    m.twist.twist.angular.x, m.twist.twist.angular.y, m.twist.twist.angular.z = w
    return m


def test_odometry_frames_repairs_and_rejections():
    yaw90 = quat.from_axis_angle([0, 0, 1], math.pi / 2)
    t, x = convert.odometry_in(_odom(q=tuple(yaw90)), "body")
    assert t == 5.0
    np.testing.assert_allclose(x[state.V], [0, 1, 0], atol=1e-12)  # body x -> world y
    _, xw = convert.odometry_in(_odom(q=tuple(yaw90), v=(0, 1, 0), w=(0, 1, 0)), "world")
    np.testing.assert_allclose(xw[state.V], [0, 1, 0])
    np.testing.assert_allclose(xw[state.W], [1, 0, 0], atol=1e-12)  # world y -> body x
    notes = []
    _, xr = convert.odometry_in(_odom(q=(1.1, 0, 0, 0)), "body", notes)
    assert notes and "normalised" in notes[0]
    assert np.linalg.norm(xr[state.Q]) == pytest.approx(1.0)
    with pytest.raises(convert.BadInput, match="non-finite odometry field position.y"):
        convert.odometry_in(_odom(p=(0, float("nan"), 0)), "body")
    with pytest.raises(convert.BadInput, match="norm"):
        convert.odometry_in(_odom(q=(0, 0, 0, 0)), "body")


def test_motor_and_multiarray_checks():
    m = Float32MultiArray(data=[1.0, 2.0, 3.0, 4.0])
    np.testing.assert_allclose(convert.motors_in(m), [1, 2, 3, 4])
    np.testing.assert_allclose(convert.motors_in(m, "rpm"), np.array([1, 2, 3, 4]) * 2 * math.pi / 60)
    with pytest.raises(convert.BadInput, match="3 values, expected 4"):
        convert.motors_in(Float32MultiArray(data=[1.0, 2.0, 3.0]))
    with pytest.raises(convert.BadInput, match="non-finite"):
        convert.motors_in(Float32MultiArray(data=[1.0, float("inf"), 3.0, 4.0]))
    arr = np.arange(2 * 5 * 4, dtype=np.float32).reshape(2, 5, 4)
    msg = convert.multiarray_out(arr, ["candidate#7", "step", "motor"])
    assert [d.size for d in msg.layout.dim] == [2, 5, 4] and msg.layout.dim[0].label == "candidate#7"
    back = convert.multiarray_in(msg, (5, 4), "rad_s", "x")
    np.testing.assert_array_equal(back, arr)
    msg.layout.dim[1] = MultiArrayDimension(label="step", size=6, stride=24)
    with pytest.raises(convert.BadInput, match="layout"):
        convert.multiarray_in(msg, (5, 4), "rad_s", "x")
    with pytest.raises(convert.BadInput, match="multiple of 4"):
        convert.multiarray_in(Float32MultiArray(data=[1.0] * 7), (4,), "rad_s", "x")


def test_motor_commands_become_the_models_rows():
    """PWM and normalised commands through a model's thrust curve, the same map the dataset used."""
    from lhdyn_ros.data.motors import MotorInput

    mi = MotorInput("pwm_us", 1000.0, 2000.0, curve=0.5)
    m = Float32MultiArray(data=[1000.0, 1500.0, 2000.0, 2100.0])
    c = np.array([0.0, 0.5, 1.0, 1.0])  # 2100 µs is clipped to full command
    np.testing.assert_allclose(convert.motors_in(m, mi), 1000 * np.sqrt(0.5 * c + 0.5 * c * c))
    plan = Float32MultiArray(data=[0.0, -1.0, 1.0, 0.0] * 3)
    signed = convert.multiarray_in(plan, (4,), MotorInput("normalized_signed", curve=0.0), "x")
    np.testing.assert_allclose(signed[0], 1000 * np.sqrt([0.5, 0.0, 1.0, 0.5]))
    assert convert.motors_in(Float32MultiArray(data=[0.25] * 4), "normalized")[0] == pytest.approx(500.0)


def test_path_builder_stamps_and_reuse():
    states = np.zeros((60, 13))
    states[:, state.P.start] = np.arange(60)
    states[:, state.Q.start] = 1.0
    b = convert.PathBuilder()
    p1 = b.fill(10_000_000_000, 0.01, states, "world")
    assert len(p1.poses) == 60 and p1.header.frame_id == "world"
    assert convert.stamp_to_ns(p1.poses[0].header.stamp) == 10_010_000_000
    assert convert.stamp_to_ns(p1.poses[59].header.stamp) == 10_600_000_000
    assert p1.poses[59].pose.position.x == 59.0 and p1.poses[0].pose.orientation.w == 1.0


def test_path_serializer_bytes_deserialise_to_the_path_message():
    from nav_msgs.msg import Path
    from rclpy.serialization import deserialize_message, serialize_message

    rng = np.random.default_rng(3)
    ser = convert.PathSerializer()
    # frame lengths 0..9 move every alignment boundary; reusing one serializer across them re-lays it out
    for frame in ["", "w", "wo", "wor", "worl", "world", "world_", "world_f", "world_fr", "world_fra"]:
        for n in (1, 2, 60):
            states = rng.normal(size=(n, 13)) * 100
            states[:, state.Q] = quat.normalize(states[:, state.Q])
            stamp = 1_797_270_345_999_999_999 - n  # nanoseconds carry into seconds along the horizon
            want = convert.forecast_path(stamp, 0.01, states, frame)
            got = ser.serialize(stamp, 0.01, states, frame)
            assert len(got) == len(serialize_message(want))
            assert deserialize_message(got, Path) == want, (frame, n)


def test_multiarray_read_in_place_and_its_header_written_by_hand():
    """RawMultiArray reads what rclpy serializes; multiarray_header + the data is what rclpy serializes, byte
    for byte but for the alignment padding, which rclpy leaves unset (label lengths 0..5 move every alignment
    boundary; labels of 3 characters need none: the whole message is equal)."""
    from rclpy.serialization import deserialize_message, serialize_message

    rng = np.random.default_rng(1)
    for labels in [[x, "step", "motor"] for x in ["", "a", "ab", "abc", "abcd", "abcde"]] + [["abc", "stp", "mot"]]:
        label = labels[0]
        a = rng.normal(size=(3, 2, 4)).astype(np.float32)
        m = convert.multiarray_out(a, labels)
        ser = serialize_message(m)
        r = convert.RawMultiArray(ser)
        assert [(d.label, d.size, d.stride) for d in r.layout.dim] == [(d.label, d.size, d.stride)
                                                                       for d in m.layout.dim]
        np.testing.assert_array_equal(r.data, a.reshape(-1))
        mine = convert.multiarray_header(a.shape, labels) + a.tobytes()
        assert len(mine) == len(ser) and deserialize_message(mine, Float32MultiArray) == m, label
        # padding: after each label string up to the next 4-byte boundary (counted after the 4-byte header)
        pad, pos = set(), 8
        for text in labels:
            pos += 4 + len(text) + 1
            pad.update(range(pos, pos + (-(pos - 4) % 4)))
            pos += (-(pos - 4) % 4) + 8
        assert [i for i in range(len(ser)) if mine[i] != ser[i] and i not in pad] == [], label
    assert not pad and mine == ser  # the last: no padding, the very bytes
    with pytest.raises(convert.BadInput, match="overruns"):
        convert.RawMultiArray(serialize_message(m)[:-4])


def test_health_logs_warnings_and_errors_through_rclpy():
    """One cause at WARN, another at ERROR, through a real rclpy logger (which refuses a call site that logs
    at two severities): both logged, counted, the last made the status."""
    import rclpy.logging
    from diagnostic_msgs.msg import DiagnosticStatus

    from lhdyn_ros.node.health import ERROR, WARN, Health

    h = Health(rclpy.logging.get_logger("lhdyn_health_test"), "test", throttle_s=0.0)
    h.problem("odom_bad", "a warning", WARN)
    h.problem("candidates_unavailable", "an error", ERROR)
    h.problem("odom_bad", "a warning again", WARN)
    assert h.counts == {"odom_bad": 2, "candidates_unavailable": 1}
    assert (h.level, h.message) == (DiagnosticStatus.WARN, "a warning again")
