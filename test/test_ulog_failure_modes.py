"""Failure modes met on real PX4 logs, reproduced on ULogs the tests write themselves (test/ulog_writer.py):
outputs of UAVCAN / digital ESCs in ``actuator_outputs`` (not PWM µs), and a Git LFS pointer in place of a
log (what a clone without ``git lfs`` holds)."""
from __future__ import annotations

import numpy as np
from data_bags import make_flight
from ulog_writer import write_px4_flight

from lhdyn_ros import cli
from lhdyn_ros.data.flight import Dataset


def _convert(tmp_path, src, *extra):
    return cli.main(["bag2dataset", str(src), "-o", str(tmp_path / "ds"), "--quiet", "--split", "train", *extra])


def _one_line(capsys, *needles):
    err = [ln for ln in capsys.readouterr().err.strip().splitlines() if ln.strip()]
    assert len(err) == 1, err
    for n in needles:
        assert n in err[0], err[0]


def _raw_esc_log(tmp_path):
    """A flight whose motor group logs raw ESC commands (0 disarmed, ~2000-6000 flying, as a UAVCAN ESC group
    does), after a constant output group (instance 0), as a real vehicle's log holds them."""
    fl = make_flight(seconds=4.0, rate=200.0)
    raw = 2000.0 + 4000.0 * (fl["u"] - fl["u"].min()) / np.ptp(fl["u"])
    return write_px4_flight(tmp_path / "uavcan.ulg", fl["t"], fl["p"], fl["v"], fl["q"], fl["w"], raw,
                            motor_source="actuator_outputs", extra_instances=1)


def test_outputs_far_above_pwm_are_refused_not_clipped(tmp_path, capsys):
    log = _raw_esc_log(tmp_path)
    assert _convert(tmp_path, log) == 2
    _one_line(capsys, "uavcan.ulg [actuator_outputs]", "instance 1 reaches", "not PWM", "--pwm-min/--pwm-max")
    assert not (tmp_path / "ds").exists()


def test_outputs_convert_with_their_range_given(tmp_path):
    """The refusal's hint works: with the group's own range the same log converts, its commands within 0..1."""
    log = _raw_esc_log(tmp_path)
    assert _convert(tmp_path, log, "--pwm-min", "0", "--pwm-max", "8191") == 0
    ds = Dataset.open(tmp_path / "ds")
    assert ds.manifest["motors"]["units"] == "pwm_us"
    rep = ds.manifest["repairs"][str(log)]
    assert not any("clipped" in k for k in rep), rep


def test_git_lfs_pointer_is_named(tmp_path, capsys):
    log = tmp_path / "flight.ulg"
    log.write_text("version https://git-lfs.github.com/spec/v1\n"
                   "oid sha256:7da5bdd2367d8058cbc3b1a73b996710a513aad982746f8c37930c654a70424d\nsize 33280531\n")
    assert _convert(tmp_path, log) == 2
    _one_line(capsys, "flight.ulg", "Git LFS pointer", "git lfs pull")



def test_time_on_the_ground_is_dropped_and_counted(tmp_path):
    """Real logs are armed on the ground before take-off and after landing; PX4's land detector says so
    (``vehicle_land_detected.landed``, published on change). Those samples are dropped and counted, and what
    stays is the flight between: the recording starts at take-off and ends at the landing."""
    fl = make_flight(seconds=8.0, rate=200.0)
    log = write_px4_flight(tmp_path / "ground.ulg", fl["t"], fl["p"], fl["v"], fl["q"], fl["w"], fl["u"] / 1000,
                           land_detected=[(-0.001, True), (1.5, False), (6.5, True)])
    assert _convert(tmp_path, log) == 0
    ds = Dataset.open(tmp_path / "ds")
    (f,) = ds.flights()
    assert 1.5 <= f.t[0] < 1.52 and 6.48 < f.t[-1] < 6.5, (f.t[0], f.t[-1])  # s since the log's first sample
    rep = ds.manifest["repairs"][str(log)]
    t = np.asarray(fl["t"])
    assert rep["vehicle_land_detected: samples on the ground (landed) dropped"] == ((t < 1.5) | (t >= 6.5)).sum()
