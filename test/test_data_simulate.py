"""`lhdyn simulate`: real bags following the conventions, deterministic per seed, whole flights per split."""
import json

import numpy as np
import pytest

from lhdyn_ros import cli
from lhdyn_ros import quaternion as quat
from lhdyn_ros.data import bagio, simulate
from lhdyn_ros.errors import LhdynError


def _messages(path):
    from rosbags.highlevel import AnyReader

    with AnyReader([path]) as r:
        return [(c.topic, c.msgtype, t, bytes(d)) for c, t, d in r.messages()]


FLIGHT_S = 4  # three flights of 4 s, one per storage
SIM_ARGS = ["--minutes", str(3 * FLIGHT_S / 60), "--flight-seconds", str(FLIGHT_S), "--seed", "3",
            "--storage", "mcap,sqlite3,ros1", "--regime", "classic", "--quiet"]


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "a"
    assert cli.main(["simulate", "-o", str(out), *SIM_ARGS]) == 0
    return out


@pytest.fixture(scope="module")
def sim_dataset(sim_dir, tmp_path_factory):
    """``lhdyn bag2dataset`` of :func:`sim_dir` (all three storages), opened."""
    from lhdyn_ros.data.flight import Dataset

    out = tmp_path_factory.mktemp("simds") / "ds"
    assert cli.main(["bag2dataset", str(sim_dir), "-o", str(out), "--quiet"]) == 0
    return Dataset.open(out)


def test_plans_cover_families_speeds_and_splits():
    plans = simulate.plan_flights(minutes=24, seed=1, flight_seconds=60)
    assert len(plans) == 24
    mixture = simulate.REGIMES["mixture"]
    assert {p.family for p in plans} == set(mixture.families)
    assert {p.wind for p in plans} == set(simulate.WINDS)
    assert {p.vehicle for p in plans} == set(mixture.vehicles)
    assert min(p.noise_scale for p in plans) < 0.3 and max(p.noise_scale for p in plans) > 1.7
    speeds = [p.speed for p in plans]
    assert min(speeds) < 0.8 and max(speeds) >= 7.0
    splits = [p.split for p in plans]
    assert splits.count("test") >= 3 and splits.count("valid") >= 3 and splits.count("train") >= 14
    assert plans == simulate.plan_flights(minutes=24, seed=1, flight_seconds=60)
    assert plans != simulate.plan_flights(minutes=24, seed=2, flight_seconds=60)


@pytest.mark.integration
@pytest.mark.slow
def test_manifest_and_files(sim_dir):
    m = json.loads((sim_dir / "manifest.json").read_text())
    assert m["format"] == simulate.FORMAT and m["seed"] == 3 and len(m["flights"]) == 3
    assert [e["storage"] for e in m["flights"]] == ["mcap", "sqlite3", "ros1"]
    names = [e["name"] for e in m["flights"]]
    assert sorted(sum(m["splits"].values(), [])) == sorted(names)
    for e in m["flights"]:
        assert (sim_dir / e["bag"]).exists()
        gt = np.load(sim_dir / e["ground_truth"])
        assert gt["v"].shape == (FLIGHT_S * 200 + 1, 3)
        assert np.all(np.isfinite(gt["p"]))
    # every file was written whole beside its name and moved in: no hidden temporary sibling is left
    written = {p.name for p in sim_dir.iterdir()}
    assert written == {"manifest.json"} | {e["bag"] for e in m["flights"]} \
        | {e["ground_truth"] for e in m["flights"]} | {m["flights"][2]["bag"] + ".sha256"}, written


@pytest.mark.integration
@pytest.mark.slow
def test_bag_conventions(sim_dir):
    m = json.loads((sim_dir / "manifest.json").read_text())
    e = m["flights"][0]
    msgs = list(bagio.read_raw(sim_dir / e["bag"]))
    types = {t: mt for t, mt, _, _ in msgs}
    assert types == {"/odom": "nav_msgs/msg/Odometry", "/motor_speeds": "std_msgs/msg/Float32MultiArray"}
    odom = [(log, msg) for t, _, log, msg in msgs if t == "/odom"]
    assert all(msg.header.frame_id == "world" and msg.child_frame_id == "base_link" for _, msg in odom)
    stamps = np.array([msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec for _, msg in odom])
    assert np.all(np.diff(stamps) == 5_000_000)  # 200 Hz
    assert all(len(msg.data) == 4 for t, _, _, msg in msgs if t == "/motor_speeds")
    # twist is in the body frame: rotating it by the pose gives the world velocity of the ground truth
    gt = np.load(sim_dir / e["ground_truth"])
    o = odom[600][1]
    q = np.array([o.pose.pose.orientation.w, o.pose.pose.orientation.x, o.pose.pose.orientation.y,
                  o.pose.pose.orientation.z])
    lin = np.array([o.twist.twist.linear.x, o.twist.twist.linear.y, o.twist.twist.linear.z])
    assert np.linalg.norm(quat.rotate(q, lin) - gt["v"][600]) < 0.15
    assert np.linalg.norm(lin - gt["v"][600]) > 0.15 or np.linalg.norm(gt["v"][600]) < 0.5


@pytest.mark.integration
@pytest.mark.slow
def test_same_seed_same_bags(sim_dir, tmp_path):
    out = tmp_path / "b"
    assert cli.main(["simulate", "-o", str(out), *SIM_ARGS, "--jobs", "2"]) == 0
    m = json.loads((sim_dir / "manifest.json").read_text())
    assert json.loads((out / "manifest.json").read_text())["flights"] == m["flights"]
    for e in m["flights"]:
        assert _messages(out / e["bag"]) == _messages(sim_dir / e["bag"])
        np.testing.assert_array_equal(np.load(out / e["ground_truth"])["v"], np.load(sim_dir / e["ground_truth"])["v"])


def test_regimes_reach_the_manifest_and_unseen_ones_stay_out_of_the_mixture():
    mixture = simulate.REGIMES["mixture"]
    assert "spiral" not in mixture.families and "large" not in mixture.vehicles
    slow = simulate.plan_flights(minutes=2, seed=0, flight_seconds=20, regime="slow")
    assert all(p.speed <= 1.0 and p.regime == "slow" for p in slow)
    with pytest.raises(LhdynError, match="unknown regime"):
        simulate.plan_flights(minutes=1, seed=0, regime="storm")


def test_vehicle_presets_scale_the_hummingbird():
    rng = np.random.default_rng(0)
    base = simulate.vehicle_params("hummingbird", 0.0, rng)
    large = simulate.vehicle_params("large", 0.0, rng)
    assert large["mass"] == pytest.approx(2.4 * base["mass"])
    assert large["tau_m"] == pytest.approx(0.020)
    jittered = simulate.vehicle_params("hummingbird", 0.1, rng)
    assert 0.9 * base["mass"] <= jittered["mass"] <= 1.1 * base["mass"] and jittered["mass"] != base["mass"]


@pytest.mark.parametrize("family,speed", [("minsnap", 2.5), ("minsnap", 6.0), ("racetrack", 7.0)])
def test_minsnap_references_stay_below_v_max(family, speed):
    for seed in range(3):
        traj = simulate.make_trajectory(family, speed, np.random.default_rng(seed), 20.0)
        assert simulate.reference_peak_speed(traj, 20.0) <= simulate.v_max(speed)


@pytest.mark.integration
def test_calm_hover_flight_has_no_wind_and_crawls():
    plan = simulate.Plan(0, "x", "hover", 0.2, 4.0, 5, "test", "mcap", wind="none", vehicle="light")
    gt = simulate.simulate_flight(plan)
    assert np.abs(gt["wind"]).max() == 0.0
    assert np.linalg.norm(gt["v"], axis=1)[200:].max() < 0.6
    assert gt["vehicle_params"]["mass"] == pytest.approx(0.35)


@pytest.mark.integration
def test_flight_tracks_its_trajectory_with_drag_and_wind():
    plan = simulate.Plan(0, "x", "circle", 5.0, 4.0, 11, "train", "mcap")
    gt = simulate.simulate_flight(plan)
    speed = np.linalg.norm(gt["v"], axis=1)
    assert 3.5 < speed[200:].mean() < 6.5
    assert np.abs(gt["wind"]).max() > 0.05  # Dryden wind is on
    assert np.all(np.abs(np.linalg.norm(gt["q"], axis=1) - 1) < 1e-9)
    assert 200 < gt["u"].mean() < 1500
    assert gt["retries"] == [] and gt["speed_flown"] == 5.0 and gt["tracking_m"] < 0.5


@pytest.mark.integration
def test_a_flight_not_flown_as_planned_is_flown_again_slower(monkeypatch):
    # the large vehicle in strong gusts lags its 8 m/s lemniscate by a median 1.5 m, at 6 m/s by 0.3 m: with
    # the tolerance at 0.8 m the first attempt is not kept, the slower second one is
    monkeypatch.setattr(simulate, "FOLLOW_DISTANCE", 0.8)
    plan = simulate.Plan(0, "x", "lemniscate", 8.0, 3.0, 5, "train", "mcap", wind="strong", vehicle="large")
    gt = simulate.simulate_flight(plan)
    assert len(gt["retries"]) == 1 and gt["retries"][0].startswith("not followed at 8.00 m/s"), gt["retries"]
    assert gt["speed_flown"] == pytest.approx(0.75 * 8.0)
    assert gt["tracking_m"] < simulate.FOLLOW_DISTANCE
    assert np.linalg.norm(gt["v"], axis=1).mean() < simulate.FOLLOW_SPEED * gt["speed_flown"]
    monkeypatch.setattr(simulate, "FOLLOW_DISTANCE", 0.0)  # nothing is followed that closely
    with pytest.raises(LhdynError, match="not flown as planned at any speed tried") as err:
        simulate.simulate_flight(simulate.Plan(0, "x", "circle", 2.0, 1.0, 1, "train", "mcap"))
    assert str(err.value).count("not followed at") == 4


def test_bad_arguments(capsys, tmp_path):
    assert cli.main(["simulate", "-o", str(tmp_path), "--storage", "zip"]) == 2
    assert "unknown storage" in capsys.readouterr().err


@pytest.mark.integration
@pytest.mark.slow
@pytest.mark.parametrize("storage", ["mcap", "sqlite3", "ros1"])
def test_fresh_simulation_to_dataset_matches_ground_truth(sim_dir, sim_dataset, storage):
    from data_bags import assert_matches_ground_truth

    assert_matches_ground_truth(sim_dataset, sim_dir, storage, min_duration=FLIGHT_S - 0.5)
