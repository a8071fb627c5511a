"""Every bad input to `lhdyn bag2dataset`: one line naming file, topic and reason with exit code 2, or a
documented repair counted in the summary. Bad bags are real bags written with rosbags (or real files with
bytes cut off or overwritten)."""
import json
import subprocess
import sys

import numpy as np
import pytest
from data_bags import bag_path, make_flight, write_bag

from lhdyn_ros import cli
from lhdyn_ros import quaternion as quat
from lhdyn_ros.data import bagio
from lhdyn_ros.data.flight import Dataset


def convert(capsys, *args):
    code = cli.main(["bag2dataset", "--quiet", *map(str, args)])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def assert_error(code, err, *needles):
    assert code == 2, err
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("lhdyn bag2dataset: error: "), err
    assert "Traceback" not in err
    for n in needles:
        assert str(n) in lines[0], (n, lines[0])


def repairs_of(out_dir):
    m = json.loads((out_dir / "dataset.json").read_text())
    total = {}
    for rep in m["repairs"].values():
        for k, v in rep.items():
            total[k] = total.get(k, 0) + v
    return total


@pytest.fixture
def good():
    return make_flight(seconds=3.0)


# ------------------------------------------------------------------------------------------- errors
def test_missing_path(tmp_path, capsys):
    code, _, err = convert(capsys, tmp_path / "nope", "-o", tmp_path / "ds")
    assert_error(code, err, "nope", "no such file")


def test_bare_storage_file_and_plain_dir(tmp_path, capsys, good):
    bag = write_bag(tmp_path / "b", good, "mcap")
    mcap = next(bag.glob("*.mcap"))
    code, _, err = convert(capsys, mcap, "-o", tmp_path / "ds")
    assert_error(code, err, mcap.name, "without its bag directory")
    (tmp_path / "plain").mkdir()
    code, _, err = convert(capsys, tmp_path / "plain", "-o", tmp_path / "ds")
    assert_error(code, err, "plain", "no metadata.yaml")


@pytest.mark.parametrize("storage", ["mcap", "sqlite3", "ros1"])
def test_empty_bag(tmp_path, capsys, storage):
    path = bag_path(tmp_path, "empty", storage)
    with bagio.BagWriter(path, storage) as w:
        w.add_topic("/odom", bagio.ODOM_TYPE)
    code, _, err = convert(capsys, path, "-o", tmp_path / "ds")
    assert_error(code, err, path.name, "no messages")
    assert not (tmp_path / "ds").exists()  # nothing half-written


def test_bag_without_any_topic(tmp_path, capsys):
    path = tmp_path / "bare"
    with bagio.BagWriter(path, "mcap"):
        pass
    code, _, err = convert(capsys, path, "-o", tmp_path / "ds")
    assert_error(code, err, "bare", "no messages")


def _truncate(path, keep=0.5):
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


@pytest.mark.parametrize("storage", ["mcap", "sqlite3", "ros1"])
def test_truncated_bag(tmp_path, capsys, good, storage):
    path = write_bag(bag_path(tmp_path, "trunc", storage), good, storage)
    target = path if storage == "ros1" else next(f for f in path.iterdir() if f.suffix in (".mcap", ".db3"))
    _truncate(target)
    code, _, err = convert(capsys, path, "-o", tmp_path / "ds")
    assert_error(code, err, path.name, "truncated or corrupt")


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_corrupt_bytes(tmp_path, capsys, good, storage):
    path = write_bag(bag_path(tmp_path, "corrupt", storage), good, storage)
    target = next(f for f in path.iterdir() if f.suffix in (".mcap", ".db3"))
    data = bytearray(target.read_bytes())
    rng = np.random.default_rng(0)
    start = len(data) // 4
    data[start:start + len(data) // 2] = rng.integers(0, 256, len(data) // 2, dtype=np.uint8).tobytes()
    target.write_bytes(bytes(data))
    code, _, err = convert(capsys, path, "-o", tmp_path / "ds")
    assert_error(code, err, path.name, "corrupt")


def test_corrupt_ros1_header(tmp_path, capsys, good):
    path = write_bag(tmp_path / "c.bag", good, "ros1")
    data = bytearray(path.read_bytes())
    data[13:200] = b"\xff" * 187  # the bag header record
    path.write_bytes(bytes(data))
    code, _, err = convert(capsys, path, "-o", tmp_path / "ds")
    assert_error(code, err, "c.bag", "corrupt")


def test_no_odometry(tmp_path, capsys, good):
    path = write_bag(tmp_path / "noodom", good, "mcap", skip_odom=True)
    code, _, err = convert(capsys, path, "-o", tmp_path / "ds")
    assert_error(code, err, "noodom", "no odometry topic", "/motor_speeds", "--odom-topic")


def test_no_motor_topic(tmp_path, capsys, good):
    path = write_bag(tmp_path / "nomotor", good, "sqlite3", skip_motors=True)
    code, _, err = convert(capsys, path, "-o", tmp_path / "ds")
    assert_error(code, err, "nomotor", "no motor speed topic", "--motor-topic")


def test_named_topic_missing(tmp_path, capsys, good):
    path = write_bag(tmp_path / "b", good, "mcap")
    code, _, err = convert(capsys, path, "-o", tmp_path / "ds", "--odom-topic", "/vicon/odom")
    assert_error(code, err, "b [/vicon/odom]", "no such topic", "/odom (nav_msgs/msg/Odometry)")


def test_wrong_message_types(tmp_path, capsys, good):
    path = write_bag(tmp_path / "b", good, "mcap", extra_topics=[("/imu", "sensor_msgs/msg/Imu")])
    code, _, err = convert(capsys, path, "-o", tmp_path / "ds", "--odom-topic", "/motor_speeds")
    assert_error(code, err, "b [/motor_speeds]", "wrong message type std_msgs/msg/Float32MultiArray")
    code, _, err = convert(capsys, path, "-o", tmp_path / "ds", "--motor-topic", "/imu")
    assert_error(code, err, "b [/imu]", "wrong message type sensor_msgs/msg/Imu")


def test_motor_topic_with_odometry_only_type(tmp_path, capsys, good):
    """A motor topic recorded with the wrong type is not found by type: named in the error listing."""
    path = write_bag(tmp_path / "b", good, "mcap", motor_topic="/motors", skip_motors=True,
                     extra_topics=[("/motors", "std_msgs/msg/String")])
    code, _, err = convert(capsys, path, "-o", tmp_path / "ds")
    assert_error(code, err, "no motor speed topic", "/motors (std_msgs/msg/String)")


def test_ambiguous_odometry(tmp_path, capsys, good):
    path = write_bag(tmp_path / "b", good, "mcap", odom_topic="/a/odom",
                     extra_topics=[("/b/odom", bagio.ODOM_TYPE)])
    code, _, err = convert(capsys, path, "-o", tmp_path / "ds")
    assert_error(code, err, "several odometry topics", "/a/odom", "/b/odom")


def test_all_motor_arrays_wrong_length(tmp_path, capsys, good):
    path = write_bag(tmp_path / "b", good, "mcap", motor_values=[[1.0, 2.0, 3.0]] * len(good["t"]))
    code, _, err = convert(capsys, path, "-o", tmp_path / "ds")
    assert_error(code, err, "b [/motor_speeds]", "wrong length", "need 4")


def test_all_odometry_non_finite(tmp_path, capsys, good):
    good["v"][:] = np.nan
    path = write_bag(tmp_path / "b", good, "mcap")
    code, _, err = convert(capsys, path, "-o", tmp_path / "ds")
    assert_error(code, err, "b [/odom]", "usable odometry")


def test_only_gaps(tmp_path, capsys, good):
    stamps = good["t"] * 100  # 2 s between samples: every interval is a gap
    path = write_bag(tmp_path / "b", good, "mcap", odom_stamps=stamps)
    code, _, err = convert(capsys, path, "-o", tmp_path / "ds")
    assert_error(code, err, "b [/odom, /motor_speeds]")


def test_error_exit_code_in_a_real_process(tmp_path):
    path = tmp_path / "empty"
    with bagio.BagWriter(path, "mcap") as w:
        w.add_topic("/odom", bagio.ODOM_TYPE)
    proc = subprocess.run([sys.executable, "-m", "lhdyn_ros.cli", "bag2dataset", str(path), "-o",
                           str(tmp_path / "ds"), "--quiet"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"lhdyn bag2dataset: error: {path}: bag holds no messages (record odometry and motor speeds into it)"]


# ------------------------------------------------------------------------------------------ repairs
def test_some_motor_arrays_wrong_length_dropped(tmp_path, capsys, good):
    values = [list(r) for r in good["u"]]
    for i in (10, 11, 300):
        values[i] = values[i][:3]
    values[500] = values[500] + [1.0]
    path = write_bag(tmp_path / "b", good, "mcap", motor_values=values)
    code, _, err = convert(capsys, path, "-o", tmp_path / "ds")
    assert code == 0, err
    assert repairs_of(tmp_path / "ds") == {"motor messages of wrong length dropped": 4}


def test_non_finite_samples_dropped(tmp_path, capsys, good):
    good["p"][50] = np.nan
    good["w"][51, 2] = np.inf
    good["u"][70, 1] = np.nan
    path = write_bag(tmp_path / "b", good, "sqlite3")
    code, out, err = convert(capsys, path, "-o", tmp_path / "ds")
    assert code == 0, err
    assert repairs_of(tmp_path / "ds") == {"odometry: non-finite samples dropped": 2,
                                           "motors: non-finite samples dropped": 1}
    f = Dataset.open(tmp_path / "ds").flights()[0]
    assert np.isfinite(f.data).all()


def test_summary_prints_repairs(tmp_path, capsys, good):
    good["p"][50] = np.nan
    path = write_bag(tmp_path / "b", good, "mcap")
    code = cli.main(["bag2dataset", str(path), "-o", str(tmp_path / "ds")])
    out = capsys.readouterr().out
    assert code == 0
    assert "repairs: odometry: non-finite samples dropped: 1" in out
    assert "b " in out and "wrote 1 flights" in out


def test_non_unit_quaternions_renormalised_or_dropped(tmp_path, capsys, good):
    truth = make_flight(seconds=3.0)
    good["q"][100:110] *= 1.05   # slightly off: renormalised
    good["q"][200] *= 3.0        # far off: dropped
    good["q"][201] *= 0.0        # zero: dropped
    path = write_bag(tmp_path / "b", good, "mcap")
    code, _, err = convert(capsys, path, "-o", tmp_path / "ds")
    assert code == 0, err
    assert repairs_of(tmp_path / "ds") == {"odometry: quaternions renormalised": 10,
                                           "odometry: non-unit quaternions dropped": 2}
    f = Dataset.open(tmp_path / "ds").flights()[0]
    np.testing.assert_allclose(np.linalg.norm(f.q, axis=1), 1.0, atol=1e-12)
    i = np.round(f.t * 200).astype(int)
    assert np.degrees(quat.error_angle(truth["q"][i], f.q)).max() < 0.05


def test_sign_flipping_quaternions_made_continuous(tmp_path, capsys, good):
    truth = make_flight(seconds=3.0)
    good["q"][1::2] *= -1.0  # every other sample flipped: slerp between them must not go the long way
    path = write_bag(tmp_path / "b.bag", good, "ros1")
    code, _, err = convert(capsys, path, "-o", tmp_path / "ds", "--rate", "150")
    assert code == 0, err
    assert repairs_of(tmp_path / "ds")["odometry: quaternion sign flips made continuous"] == len(good["t"]) - 1
    f = Dataset.open(tmp_path / "ds").flights()[0]
    dots = np.einsum("ij,ij->i", f.q[1:], f.q[:-1])
    assert dots.min() > 0.99  # continuous
    t_abs = f.t  # grid starts at the first odometry stamp (t = 0)
    ref = quat.slerp(truth["q"][np.floor(t_abs * 200 + 1e-9).astype(int)],
                     truth["q"][np.minimum(np.floor(t_abs * 200 + 1e-9).astype(int) + 1, len(truth["t"]) - 1)],
                     (t_abs * 200) % 1.0)
    assert np.degrees(quat.error_angle(ref, f.q)).max() < 0.05


def test_backwards_and_duplicate_stamps_dropped(tmp_path, capsys, good):
    stamps = good["t"].copy()
    stamps[100] = stamps[99]          # duplicate
    stamps[200] = stamps[150]         # backwards
    stamps[201] = stamps[150] - 0.5   # backwards
    path = write_bag(tmp_path / "b", good, "mcap", odom_stamps=stamps)
    code, _, err = convert(capsys, path, "-o", tmp_path / "ds")
    assert code == 0, err
    assert repairs_of(tmp_path / "ds") == {"odometry: duplicate stamps dropped": 1,
                                           "odometry: backwards stamps dropped": 2}
    f = Dataset.open(tmp_path / "ds").flights()[0]
    assert np.all(np.diff(f.t) > 0)


def test_gap_splits_the_recording(tmp_path, capsys):
    f = make_flight(seconds=6.0)
    keep = (f["t"] < 2.5) | (f["t"] > 3.0)  # 0.5 s with no odometry
    g = {k: v[keep] for k, v in f.items()}
    path = write_bag(tmp_path / "gappy", g, "mcap")
    code, _, err = convert(capsys, path, "-o", tmp_path / "ds")
    assert code == 0, err
    ds = Dataset.open(tmp_path / "ds")
    names = [e["name"] for e in ds.entries()]
    assert names == ["gappy_part1", "gappy_part2"]
    assert repairs_of(tmp_path / "ds") == {"recordings split at gaps": 1}
    a, b = ds.flights()
    assert a.t[-1] <= 2.5 + 1e-9 and b.t[0] >= 3.0 - 1e-9
    assert abs(len(a) - 250) <= 1 and abs(len(b) - 300) <= 1


def test_short_piece_dropped(tmp_path, capsys):
    f = make_flight(seconds=4.0)
    keep = (f["t"] < 0.5) | (f["t"] > 1.0)  # a 0.5 s piece before the gap: shorter than --min-seconds 1
    g = {k: v[keep] for k, v in f.items()}
    path = write_bag(tmp_path / "b", g, "mcap")
    code, _, err = convert(capsys, path, "-o", tmp_path / "ds")
    assert code == 0, err
    assert repairs_of(tmp_path / "ds") == {"recordings split at gaps": 1,
                                           "pieces shorter than min_seconds dropped": 1}
    assert [e["name"] for e in Dataset.open(tmp_path / "ds").entries()] == ["b_part2"]
