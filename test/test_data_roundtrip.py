"""Simulated flight -> bag -> dataset reproduces the simulator's noise-free ground truth (v world, q, w body)
within the added noise, for mcap, sqlite3 and ROS 1 bags; and the other input options (JointState,
rpm, world-frame twist, topic names) give the same dataset."""
import json
from pathlib import Path

import numpy as np
import pytest
from data_bags import assert_matches_ground_truth, make_flight, write_bag

from lhdyn_ros import cli
from lhdyn_ros.data import bagio, resample
from lhdyn_ros.data.flight import Dataset
from lhdyn_ros.data.windows import WindowSet

REPO = Path(__file__).resolve().parents[1]
BAGS = REPO / "bags"


@pytest.fixture(scope="module")
def sample_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "sample"
    assert cli.main(["bag2dataset", str(BAGS), "-o", str(out), "--quiet"]) == 0
    return Dataset.open(out)


def test_sample_has_all_storages_and_splits():
    m = json.loads((BAGS / "manifest.json").read_text())
    assert {e["storage"] for e in m["flights"]} == {"mcap", "sqlite3", "ros1"}
    assert m["splits"]["test"] and m["splits"]["train"]
    for e in m["flights"]:
        assert (BAGS / e["bag"]).exists() and (BAGS / e["ground_truth"]).exists()


@pytest.mark.parametrize("storage", ["mcap", "sqlite3", "ros1"])
def test_dataset_reproduces_ground_truth(sample_dataset, storage):
    assert_matches_ground_truth(sample_dataset, BAGS, storage, min_duration=14.0)


def test_dataset_metadata(sample_dataset):
    m = sample_dataset.manifest
    assert m["rate_hz"] == 100.0
    assert m["frames"]["v"] == "world" and m["units"]["u"] == "rad/s"
    assert set(m["topics"]) == {"/odom", "/motor_speeds"}
    assert {s["child_frame_id"] for s in m["sources"]} == {"base_link"}
    for f in sample_dataset.flights():
        assert np.allclose(np.diff(f.t), 0.01)
        assert np.allclose(np.linalg.norm(f.q, axis=1), 1.0)


def test_windows_are_views_of_the_dataset(sample_dataset):
    ws = WindowSet.from_flights(sample_dataset.flights("train"), history=20, future=10)
    assert len(ws) > 0
    b = ws.batch(np.array([0, len(ws) - 1]))
    assert b.shape == (2, 30, 17)


def test_read_streams_api_on_sample():
    s = bagio.read_streams(BAGS / "flight_002_minsnap.bag")
    assert (s.odom_topic, s.motor_topic, s.storage) == ("/odom", "/motor_speeds", "ros1")
    assert s.odom.p.shape == (len(s.odom), 3) and s.motors.u.shape == (len(s.motors), 4)
    assert np.median(np.diff(s.odom.t)) == pytest.approx(0.005, abs=1e-6)
    flights, repairs = resample.to_flights(s, rate_hz=50.0, name="x")
    assert len(flights) == 1 and not repairs and np.allclose(np.diff(flights[0].t), 0.02)


def _dataset(tmp_path, path, *args):
    out = tmp_path / ("ds_" + path.name)
    assert cli.main(["bag2dataset", str(path), "-o", str(out), "--quiet", *args]) == 0
    return Dataset.open(out).flights()[0]


def test_input_variants_agree(tmp_path):
    """JointState motors in rpm, a world-frame twist and odd topic names convert to the same flight."""
    f = make_flight(seconds=2.0)
    ref = _dataset(tmp_path, write_bag(tmp_path / "ref", f, "mcap"))
    joint = _dataset(tmp_path, write_bag(tmp_path / "joint", f, "sqlite3", motor="joint", motor_units="rpm",
                                         motor_topic="/esc/rpm"), "--motor-units", "rpm")
    world = _dataset(tmp_path, write_bag(tmp_path / "world.bag", f, "ros1", twist_frame="world",
                                         odom_topic="/mocap/odom"), "--twist-frame", "world",
                     "--odom-topic", "/mocap/odom")
    i = np.round(ref.t * 200).astype(int)
    assert np.allclose(ref.t * 200, i, atol=1e-6)
    np.testing.assert_allclose(ref.v, f["v"][i], atol=1e-9)
    np.testing.assert_allclose(ref.w, f["w"][i], atol=1e-9)
    np.testing.assert_allclose(world.v, ref.v, atol=1e-9)
    np.testing.assert_allclose(world.w, ref.w, atol=1e-9)
    # JointState motors carry their header stamp (no receive lag); Float32 arrays are 1 ms late
    j = np.round(joint.t * 200).astype(int)
    np.testing.assert_allclose(joint.u, f["u"][j], atol=1e-6)
    np.testing.assert_allclose(joint.v, f["v"][j], atol=1e-9)
    np.testing.assert_allclose(ref.u, f["u"][i], atol=0.1)
    # without --twist-frame world the same bag gives different (wrong-frame) velocities
    wrong = _dataset(tmp_path, tmp_path / "world.bag", "--odom-topic", "/mocap/odom", "--overwrite")
    assert np.abs(wrong.v - ref.v).max() > 0.5
