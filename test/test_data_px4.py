"""PX4 sources: ULog files (written by test/ulog_writer.py), px4_msgs and mavros bags (rosbags with the shipped
definitions), each converting to the same dataset as the flight's nav_msgs bag; motor commands with a fitted
thrust curve; sparse, damaged and disarmed logs; a PX4 SITL log from pyulog's test folder."""
from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np
import pytest
from data_bags import make_flight, write_bag
from px4_bags import write_mavros_bag, write_px4_bag
from synthetic_flights import make_flight as physical_flight
from ulog_writer import q_to_px4, to_frd, to_ned, write_px4_flight

from lhdyn_ros import cli
from lhdyn_ros import quaternion as quat
from lhdyn_ros.data import bagio, frame_check, frames
from lhdyn_ros.data.flight import Dataset
from lhdyn_ros.data.motors import MotorInput

FIX = Path(__file__).resolve().parent / "fixtures" / "px4"
SECONDS = 4.0


@pytest.fixture(scope="module")
def flight():
    return make_flight(seconds=SECONDS, rate=200.0)


@pytest.fixture(scope="module")
def reference(tmp_path_factory, flight):
    """The flight's dataset from a nav_msgs bag (ENU, body twist, rad/s): what every PX4 source must give."""
    d = tmp_path_factory.mktemp("ref")
    bag = write_bag(d / "nav", flight)
    assert cli.main(["bag2dataset", str(bag), "-o", str(d / "ds"), "--quiet", "--split", "train"]) == 0
    return Dataset.open(d / "ds").flights()[0]


def _convert(tmp_path, src, *extra, code=0, capsys=None):
    rc = cli.main(["bag2dataset", str(src), "-o", str(tmp_path / "ds"), "--quiet", "--split", "train", *extra])
    assert rc == code
    return Dataset.open(tmp_path / "ds") if code == 0 else None


def _one_line(capsys, *needles):
    err = [ln for ln in capsys.readouterr().err.strip().splitlines() if ln.strip()]
    assert len(err) == 1, err
    for n in needles:
        assert n in err[0], err[0]
    return err[0]


def _common(f, ref):
    """Rows of both flights on their common grid times (the reference's motors are stamped by receive time,
    1 ms after the odometry, so its grid starts one step later)."""
    kf, kr = np.round(f.t * 1e6).astype(np.int64), np.round(ref.t * 1e6).astype(np.int64)
    common, i, j = np.intersect1d(kf, kr, return_indices=True)
    assert len(common) >= len(ref) - 2 and len(common) >= len(f) - 2, (len(f), len(ref), len(common))
    return np.asarray(f.data)[i], np.asarray(ref.data)[j]


def assert_same_state(f, ref, atol=2e-5):
    """The same grid and the same p, v, q, ω as the nav_msgs dataset, to float32 precision (PX4 stores float32)."""
    a, b = _common(f, ref)
    np.testing.assert_allclose(a[:, 1:4], b[:, 1:4], atol=atol)              # p
    np.testing.assert_allclose(a[:, 4:7], b[:, 4:7], atol=atol * 5)          # v
    np.testing.assert_allclose(a[:, 11:14], b[:, 11:14], atol=atol)          # ω
    assert quat.error_angle(b[:, 7:11], a[:, 7:11]).max() < 1e-6            # q


def assert_same_motors(f, ref, transform=None, atol=0.15):
    """Motors within the resampling's error: the reference's are stamped 1 ms late (receive time) on a signal
    changing by up to 50 rad/s², 0.05 rad/s, plus integer rpm (0.05 rad/s)."""
    a, b = _common(f, ref)
    expect = b[:, 14:] if transform is None else transform(b[:, 14:])
    np.testing.assert_allclose(a[:, 14:], expect, atol=atol)


# ------------------------------------------------------------------------------------------------ frames
def test_frame_maps_match_rotation_matrices():
    rng = np.random.default_rng(0)
    q = quat.normalize(rng.normal(size=(50, 4)))
    v = rng.normal(size=(50, 3))
    q_px4 = q_to_px4(q)  # the test's own matrices
    assert quat.error_angle(q, frames.q_frd_ned_to_flu_enu(q_px4)).max() < 1e-12
    np.testing.assert_allclose(frames.ned_to_enu(to_ned(v)), v, atol=1e-15)
    np.testing.assert_allclose(frames.frd_to_flu(to_frd(v)), v, atol=1e-15)
    # a body vector rotated into the world gives the same world vector in both conventions
    np.testing.assert_allclose(quat.rotate(q_px4, to_frd(v)), to_ned(quat.rotate(q, v)), atol=1e-12)


# ------------------------------------------------------------------------------------------------- ULog
@pytest.mark.parametrize("odometry, velocity_frame, source", [
    (False, "ned", "esc_status"),           # local_position + attitude + angular_velocity
    (True, "ned", "esc_status"),            # vehicle_odometry, NED velocity
    (True, "body", "actuator_motors"),      # vehicle_odometry, body FRD velocity
    (False, "ned", "actuator_outputs"),
])
def test_ulog_gives_the_nav_msgs_dataset(tmp_path, flight, reference, odometry, velocity_frame, source):
    motors = {"esc_status": flight["u"] * 60 / (2 * np.pi), "actuator_motors": flight["u"] / 1000.0,
              "actuator_outputs": 1000.0 + flight["u"]}[source]
    log = write_px4_flight(tmp_path / "f.ulg", flight["t"], flight["p"], flight["v"], flight["q"], flight["w"],
                           motors, motor_source=source, odometry=odometry, velocity_frame=velocity_frame,
                           extra_instances=1 if source == "actuator_outputs" else 0)
    ds = _convert(tmp_path, log)
    f = ds.flights()[0]
    assert_same_state(f, reference)
    m = ds.manifest["motors"]
    assert m["units"] == {"esc_status": "rpm", "actuator_motors": "normalized", "actuator_outputs": "pwm_us"}[source]
    if source == "esc_status":  # integer rpm: within 0.5 rpm
        assert_same_motors(f, reference)
    else:  # commands: the thrust-equivalent speed of the fitted curve
        assert_same_motors(f, reference, MotorInput.from_dict(m).curved)
    src = ds.manifest["sources"][0]
    assert src["storage"] == "ulog" and src["motor_topic"] == source
    assert ("vehicle_odometry" == src["odom_topic"]) == odometry


def test_thrust_curve_of_pwm_commands_is_fitted(tmp_path):
    """A vehicle whose thrust is (1 - m) c + m c² of its PWM command: the curve is found and the rows are
    the motor speeds that produce the same thrust (the physics of synthetic_flights: thrust ∝ speed²)."""
    m_true = 0.6
    fl = physical_flight("a", 12.0, 0)
    y = (fl.u * 1e-3) ** 2
    c = (-(1 - m_true) + np.sqrt((1 - m_true) ** 2 + 4 * m_true * y)) / (2 * m_true)
    log = write_px4_flight(tmp_path / "cmd.ulg", fl.t, fl.p, fl.v, fl.q, fl.w, 1000 + 1000 * c,
                           motor_source="actuator_outputs")
    ds = _convert(tmp_path, log)
    m = ds.manifest["motors"]
    assert m["units"] == "pwm_us" and m["curve"] == pytest.approx(m_true, abs=0.051) and m["thrust_curve_r2"] > 0.99
    np.testing.assert_allclose(ds.flights()[0].u, fl.u[:len(ds.flights()[0])], rtol=0.02)


@pytest.mark.parametrize("given", [False, True])
def test_pwm_range_comes_from_the_logs_px4_parameters(tmp_path, given, capsys):
    """A vehicle whose motor outputs span 1100-1900 µs (PWM_MAIN_MIN1..4 / PWM_MAIN_MAX1..4 in its log):
    without --pwm-min/--pwm-max its commands are read with that range (the rows are the motor speeds, the
    dataset's motor record and source say the range and where it came from); the options given win. A
    second log with another range cannot join the same dataset."""
    fl = physical_flight("a", 12.0, 0)
    c = (fl.u * 1e-3) ** 2  # thrust ∝ speed², so a linear curve (m = 0) in the command
    params = {f"PWM_MAIN_{k}{i}": v for i in range(1, 5) for k, v in (("MIN", 1100), ("MAX", 1900))}
    log = write_px4_flight(tmp_path / "cmd.ulg", fl.t, fl.p, fl.v, fl.q, fl.w, 1100 + 800 * c,
                           motor_source="actuator_outputs", params=params)
    extra = ("--pwm-min", "1000", "--pwm-max", "2000") if given else ()
    ds = _convert(tmp_path, log, *extra)
    m, src = ds.manifest["motors"], ds.manifest["sources"][0]
    if given:
        assert (m["pwm_min"], m["pwm_max"]) == (1000.0, 2000.0) and src["pwm_from"] == "options"
        return
    assert (m["pwm_min"], m["pwm_max"]) == (1100.0, 1900.0) and src["pwm_range_us"] == [1100.0, 1900.0]
    assert src["pwm_from"] == ("log parameters PWM_MAIN_MIN<n>/PWM_MAIN_MAX<n>, n = 1,2,3,4 (no motor functions "
                               "in the log: the main outputs)")
    assert m["curve"] == pytest.approx(0.0, abs=0.05)
    np.testing.assert_allclose(ds.flights()[0].u, fl.u[:len(ds.flights()[0])], rtol=0.02)
    other = write_px4_flight(tmp_path / "other.ulg", fl.t, fl.p, fl.v, fl.q, fl.w, 1000 + 1000 * c,
                             motor_source="actuator_outputs", params={"PWM_MAIN_MIN": 1000, "PWM_MAIN_MAX": 2000})
    rc = cli.main(["bag2dataset", str(log), str(other), "-o", str(tmp_path / "both"), "--quiet"])
    assert rc == 2
    _one_line(capsys, "other.ulg", "PWM range 1000-2000", "one dataset has one command range", "--pwm-min")


def test_log_pwm_range_reads_each_px4_layout_and_refuses_to_guess():
    """The layouts of public PX4 logs: the channels whose functions are motors 1-4 (in any order), else
    channels 1-4 of the main group (per channel, -1: the group's own; the oldest names PWM_MIN / PWM_MAX),
    else of the aux group; None where the motors' four channels disagree or no limit is set."""
    from lhdyn_ros.data.ulog import log_pwm_range

    alloc = {"PWM_MAIN_FUNC1": 102, "PWM_MAIN_FUNC2": 104, "PWM_MAIN_FUNC3": 101, "PWM_MAIN_FUNC4": 103,
             **{f"PWM_MAIN_MIN{n}": 1100 for n in range(1, 9)}, **{f"PWM_MAIN_MAX{n}": 2000 for n in range(1, 9)},
             "PWM_AUX_MIN": 1000, "PWM_AUX_MAX": 1900}
    lo, hi, why = log_pwm_range(alloc)
    assert (lo, hi) == (1100.0, 2000.0) and "n = 3,1,4,2 (motor functions)" in why
    assert log_pwm_range({**alloc, "PWM_MAIN_MIN1": 1200}) is None  # motor 2's channel differs
    unset = {**{f"PWM_MAIN_{k}{n}": -1 for n in range(1, 9) for k in ("MIN", "MAX")},
             "PWM_MAIN_MIN": 1230, "PWM_MAIN_MAX": 1950, "PWM_AUX_MIN": 1000, "PWM_AUX_MAX": 2000}
    lo, hi, why = log_pwm_range(unset)
    assert (lo, hi) == (1230.0, 1950.0) and why.startswith("PWM_MAIN_MIN/PWM_MAIN_MAX (no motor functions")
    assert log_pwm_range({"PWM_MIN": 1075, "PWM_MAX": 1950, "PWM_AUX_MIN": 1000, "PWM_AUX_MAX": 2000})[:2] == \
        (1075.0, 1950.0)
    assert log_pwm_range({"PWM_AUX_MIN": 1000, "PWM_AUX_MAX": 2000})[:2] == (1000.0, 2000.0)
    assert log_pwm_range({"PWM_AUX_MIN": 1000, "PWM_AUX_MAX": 2000, "PWM_AUX_MIN1": 1450}) is None
    assert log_pwm_range({"PWM_MAIN_FUNC1": 101, "PWM_MAIN_FUNC2": 102, "PWM_MAIN_FUNC3": 103,
                          "PWM_MAIN_FUNC4": 104}) is None and log_pwm_range({}) is None

def test_sparse_ulog_is_refused_naming_topic_rate_and_profile(tmp_path, flight, capsys):
    log = write_px4_flight(tmp_path / "slow.ulg", flight["t"], flight["p"], flight["v"], flight["q"], flight["w"],
                           flight["u"] / 1000, state_rate_div=20, params={"SDLOG_PROFILE": 1})  # 10 Hz
    _convert(tmp_path, log, code=2)
    _one_line(capsys, "slow.ulg [vehicle_local_position]", "logged at 10.0 Hz", "below the 50 Hz",
              "SDLOG_PROFILE=1", "system identification", "high rate")
    assert not (tmp_path / "ds").exists()


def test_disarmed_commands_are_dropped_and_counted(tmp_path, capsys):
    fl = make_flight(seconds=8.0, rate=200.0)
    u = fl["u"] / 1000.0
    u[700:900] = np.nan  # disarmed for 1 s in the middle
    log = write_px4_flight(tmp_path / "d.ulg", fl["t"], fl["p"], fl["v"], fl["q"], fl["w"], u)
    ds = _convert(tmp_path, log)
    assert len(ds.flights()) == 2  # split where the motors were off
    rep = ds.manifest["repairs"][str(log)]
    assert rep["actuator_motors: disarmed samples dropped"] == 200 and rep["recordings split at gaps"] == 1


def test_named_motor_source_missing_is_one_line(tmp_path, flight, capsys):
    log = write_px4_flight(tmp_path / "f.ulg", flight["t"], flight["p"], flight["v"], flight["q"], flight["w"],
                           flight["u"] / 1000)
    _convert(tmp_path, log, "--motor-source", "esc_status", code=2)
    _one_line(capsys, "f.ulg [esc_status]", "motor topic not in the log", "actuator_motors")


def test_units_disagreeing_with_the_log_are_one_line(tmp_path, flight, capsys):
    log = write_px4_flight(tmp_path / "f.ulg", flight["t"], flight["p"], flight["v"], flight["q"], flight["w"],
                           flight["u"] / 1000)
    _convert(tmp_path, log, "--motor-units", "pwm_us", code=2)
    _one_line(capsys, "--motor-units", "actuator_motors holds normalized, not pwm_us")


@pytest.mark.parametrize("damage", ["garbage", "truncated"])
def test_damaged_ulog_is_one_line(tmp_path, flight, capsys, damage):
    log = write_px4_flight(tmp_path / "f.ulg", flight["t"], flight["p"], flight["v"], flight["q"], flight["w"],
                           flight["u"] / 1000)
    data = log.read_bytes()
    log.write_bytes(b"not a ulog at all" * 10 if damage == "garbage" else data[:200])
    _convert(tmp_path, log, code=2)
    _one_line(capsys, "f.ulg")
    assert not (tmp_path / "ds").exists()


def test_frames_agree_on_a_converted_ulog(tmp_path):
    """v against dp/dt, the specific force against the body z axis, ω against dq/dt, on a physical flight;
    the same checks flag the flight when its body frame is left FRD (the figures can fail)."""
    fl = physical_flight("a", 10.0, 1)
    log = write_px4_flight(tmp_path / "p.ulg", fl.t, fl.p, fl.v, fl.q, fl.w, fl.u * 60 / (2 * np.pi),
                           motor_source="esc_status")
    ds = _convert(tmp_path, log)
    c = frame_check.check(ds.flights()[0], ds.dt)
    assert c["v_vs_dp_dt"] < 0.02 and min(c["v_vs_dp_dt_corr"]) > 0.99
    assert c["w_vs_dq_dt"] < 0.05 and min(c["w_vs_dq_dt_corr"]) > 0.99
    assert c["thrust_axis_deg_median"] < 3.0
    bad = ds.flights()[0]
    bad.data = np.array(bad.data)
    bad.data[:, 1 + 6:1 + 10] = quat.multiply(bad.q, np.broadcast_to(frames.Q_FLU_TO_FRD, bad.q.shape))
    wrong = frame_check.check(bad, ds.dt)
    assert wrong["thrust_axis_deg_median"] > 170 and min(wrong["w_vs_dq_dt_corr"]) < 0


# ----------------------------------------------------------------------------------------- px4_msgs bags
def _strip_definitions(bag: Path):
    """A sqlite3 bag as recorded before ROS 2 stored message definitions (the reader must use the shipped
    ones)."""
    db = next(bag.glob("*.db3"))
    with sqlite3.connect(db) as con:
        con.execute("DELETE FROM message_definitions")
    bagio.write_digest(db)


@pytest.mark.parametrize("storage, velocity_frame, motors, definitions", [
    ("mcap", "ned", "esc", "bag"),
    ("mcap", "body", "actuator_motors", "bag"),
    ("sqlite3", "ned", "esc", "shipped"),
])
def test_px4_msgs_bag_gives_the_nav_msgs_dataset(tmp_path, flight, reference, storage, velocity_frame, motors,
                                                 definitions):
    bag = write_px4_bag(tmp_path / "px4", flight, storage, motors, velocity_frame)
    if definitions == "shipped":
        _strip_definitions(bag)
    ds = _convert(tmp_path, bag)
    f = ds.flights()[0]
    assert_same_state(f, reference)
    src = ds.manifest["sources"][0]
    assert src["odom_topic"] == "/fmu/out/vehicle_odometry"
    if motors == "esc":  # reordered by actuator_function, integer rpm
        assert_same_motors(f, reference)
        assert ds.manifest["motors"]["units"] == "rpm"
    else:
        assert ds.manifest["motors"]["units"] == "normalized"
    # PX4 boot-time stamps (timestamp_sample), not the receive time 3 ms later: the grid starts at the sample
    assert f.meta["t0_ns"] == 42_000_000 * 1000


def test_px4_disarmed_actuator_motors_dropped(tmp_path, capsys):
    fl = make_flight(seconds=8.0, rate=200.0)
    bag = write_px4_bag(tmp_path / "px4", fl, "mcap", "actuator_motors", disarmed=set(range(700, 900)))
    ds = _convert(tmp_path, bag)
    assert len(ds.flights()) == 2
    assert ds.manifest["repairs"][str(bag)]["ActuatorMotors: disarmed (NaN) samples dropped"] == 200


# ------------------------------------------------------------------------------------------- mavros bags
@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_mavros_bag_gives_the_nav_msgs_dataset(tmp_path, flight, reference, storage):
    bag = write_mavros_bag(tmp_path / "mavros", flight, storage)
    ds = _convert(tmp_path, bag)
    f = ds.flights()[0]
    assert_same_state(f, reference, atol=1e-9)
    assert_same_motors(f, reference)
    src = ds.manifest["sources"][0]
    assert src["odom_topic"] == "/mavros/local_position/odom" and src["motor_topic"] == "/mavros/esc_status"
    assert src["frame_id"] == "map" and src["child_frame_id"] == "base_link"


# -------------------------------------------------------- a PX4 log from pyulog (SITL: ver_hw PX4_SITL)
@pytest.mark.skipif(not (FIX / "sample_px4_events.ulg").exists(), reason="fixture missing")
def test_pyulog_px4_log_is_refused_in_one_line_then_converts_at_its_rates(tmp_path, capsys):
    """pyulog's sample log (default profile: local position at 10 Hz): refused by default with the topic, its
    rate and the profile; accepted at its own rates, and its frames agree."""
    log = FIX / "sample_px4_events.ulg"
    _convert(tmp_path, log, code=2)
    _one_line(capsys, "[vehicle_local_position]", "logged at 10.4 Hz", "SDLOG_PROFILE=131")
    ds = _convert(tmp_path, log, "--min-log-rate", "4", "--motor-source", "actuator_motors", "--max-gap", "0.3")
    f = ds.flights()[0]
    assert f.summary()["duration_s"] > 20
    c = frame_check.check(f, ds.dt)
    assert c["thrust_axis_deg_median"] < 2.0  # a flipped body or world axis gives ~180°
    assert min(c["v_vs_dp_dt_corr"]) > 0.4 and min(c["w_vs_dq_dt_corr"]) > 0.1  # signs agree on every axis
