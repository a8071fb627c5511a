"""Fault injection: absurd values, corrupt and mis-indexed bags, torn or tampered datasets, damaged
checkpoints. Each fault ends in exactly the clean result or one error line with exit code 2."""
import json
import re
import shutil
import zlib

import numpy as np
import pytest
import synthetic_flights as sf
import torch
from data_bags import make_flight, write_bag
from fault_injection import FAILURES, dataset_key, fuzz, make_clean_bag, one_error_line, run_cli

from lhdyn_ros import checkpoint
from lhdyn_ros import quaternion as quat
from lhdyn_ros.data import bagio, limits, simulate
from lhdyn_ros.data.flight import MANIFEST, Dataset, write_dataset
from lhdyn_ros.evaluate import json_safe

torch.set_num_threads(1)
BUNDLED = "lhdyn_ros/pretrained/compact_tcn.pt"


def convert(*args):
    return run_cli("bag2dataset", *args, "--quiet")


def assert_one_line(result, *needles, command="bag2dataset"):
    code, err, exc = result
    assert exc is None, repr(exc)
    if command == "train":  # train logs progress lines on stderr before the error
        err = "\n".join(l for l in err.splitlines() if not l.startswith("lhdyn train: ") or " error: " in l)
    assert one_error_line(code, err, command), (code, err)
    for n in needles:
        assert str(n) in err, (n, err)


def repairs_of(ds):
    return {k: v for rep in Dataset.open(ds).manifest["repairs"].values() for k, v in rep.items()}


# ------------------------------------------------------------------------------ plausibility limits
ABSURD = {  # what, how to break sample(s) of make_flight
    "position 1e12 m": ("p", 1e12, "position beyond"),
    "speed 5000 m/s": ("v", 5000.0, "speed above"),
    "body rate 1e6 rad/s": ("w", 1e6, "body rate above"),
    "motors 1e30 rad/s": ("u", 1e30, "motors: speed outside"),
    "motors -5000 rad/s": ("u", -5000.0, "motors: speed outside"),
}


def _absurd_bag(tmp_path, key, rows):
    f = make_flight(seconds=3.0)
    field_, value, _ = ABSURD[key]
    f[field_] = f[field_].copy()
    f[field_][rows, 0] = value
    return write_bag(tmp_path / "absurd", f, "mcap")


@pytest.mark.parametrize("key", sorted(ABSURD))
def test_absurd_samples_are_dropped_and_counted(tmp_path, key):
    path = _absurd_bag(tmp_path, key, [100, 101, 350])
    code, err, exc = convert(path, "-o", tmp_path / "ds")
    assert code == 0 and exc is None, err
    label = ABSURD[key][2]
    counted = {k: v for k, v in repairs_of(tmp_path / "ds").items() if label in k}
    assert list(counted.values()) == [3], repairs_of(tmp_path / "ds")
    f = Dataset.open(tmp_path / "ds").flights()[0]
    limits.LIMITS.check_rows(f.rows, "ds")  # nothing absurd is left
    assert np.abs(f.p).max() < 10 and np.linalg.norm(f.v, axis=1).max() < 10
    assert np.linalg.norm(f.w, axis=1).max() < 10 and 500 < f.u.min() and f.u.max() < 1000


@pytest.mark.parametrize("key", sorted(ABSURD))
def test_a_whole_absurd_stream_is_refused(tmp_path, key):
    path = _absurd_bag(tmp_path, key, slice(None))
    topic = "/motor_speeds" if ABSURD[key][0] == "u" else "/odom"
    assert_one_line(convert(path, "-o", tmp_path / "ds"), f"{path} [{topic}]", "implausible stream")
    assert not (tmp_path / "ds").exists()


def test_jumps_are_dropped_and_a_reset_splits_the_recording(tmp_path):
    f = make_flight(seconds=4.0)
    f["p"] = f["p"].copy()
    f["p"][150] += [3.0, 0.0, 0.0]  # one sample 3 m off
    f["v"] = f["v"].copy()
    f["v"][160] += [0.0, 8.0, 0.0]  # one velocity spike of 8 m/s
    f["p"][400:] += [100.0, 0.0, 0.0]  # the odometry frame jumps by 100 m and stays
    path = write_bag(tmp_path / "jumps", f, "sqlite3")
    code, err, _ = convert(path, "-o", tmp_path / "ds")
    assert code == 0, err
    rep = repairs_of(tmp_path / "ds")
    assert rep["odometry: discontinuities (recording split)"] == 1
    assert rep["odometry: position or velocity jumps dropped"] == 2  # the samples after the reset are kept
    flights = Dataset.open(tmp_path / "ds").flights()
    assert len(flights) == 2
    for fl in flights:  # no piece bridges the jump, no spike is left
        assert np.linalg.norm(np.diff(fl.p, axis=0), axis=1).max() < 0.1
        assert np.linalg.norm(np.diff(fl.v, axis=0), axis=1).max() < 0.5


def _aggressive_truth(seconds=10.0, rate=200.0, speed=25.0, accel=40.0, body_rate=35.0):
    """Noise-free 25 m/s circle at 40 m/s², tumbling at 35 rad/s, motors swept over 0..2000 rad/s."""
    t = np.arange(int(seconds * rate) + 1) / rate
    r = speed ** 2 / accel
    om = speed / r
    p = np.column_stack([r * np.cos(om * t), r * np.sin(om * t), 2 + np.sin(t)])
    v = np.column_stack([-speed * np.sin(om * t), speed * np.cos(om * t), np.cos(t)])
    w = np.array([0.9, 0.3, 0.3])
    w = w / np.linalg.norm(w) * body_rate
    u = np.column_stack([1000 + 1000 * np.sin(2 * np.pi * 3 * t + k) for k in range(4)])
    return {"t": t, "p": p, "v": v, "q": quat.exp(t[:, None] * w), "w": np.tile(w, (len(t), 1)), "u": u}


def test_aggressive_flights_with_three_times_the_noise_pass_untouched(tmp_path):
    gt = _aggressive_truth()
    noise = simulate.Noise(p=3 * simulate.NOISE.p, theta=3 * simulate.NOISE.theta, v=3 * simulate.NOISE.v,
                           w=3 * simulate.NOISE.w, u=3 * simulate.NOISE.u)
    path = tmp_path / "aggressive"
    simulate.write_flight_bag(path, "mcap", gt, 1_700_000_000 * 10 ** 9, np.random.default_rng(0), noise)
    code, err, _ = convert(path, "-o", tmp_path / "ds", "--split", "train")  # one flight, not cut into blocks
    assert code == 0, err
    assert repairs_of(tmp_path / "ds") == {}
    f = Dataset.open(tmp_path / "ds").flights()[0]
    assert f.summary()["duration_s"] > 9.9
    assert np.linalg.norm(f.v, axis=1).max() > 24.5 and np.linalg.norm(f.w, axis=1).max() > 34.5


def test_limit_options_come_from_the_dataclass(tmp_path):
    path = _absurd_bag(tmp_path, "speed 5000 m/s", [100])
    code, err, _ = convert(path, "-o", tmp_path / "ds", "--max-speed", "6000", "--max-accel", "1e9",
                           "--velocity-step", "1e4", "--position-step", "100")
    assert code == 0, err
    lim = Dataset.open(tmp_path / "ds").manifest["conversion"]["limits"]
    assert lim["max_speed"] == 6000 and set(lim) == {f for f in limits.Limits.__dataclass_fields__}
    assert repairs_of(tmp_path / "ds") == {}
    assert_one_line(convert(path, "-o", tmp_path / "ds2", "--max-speed", "-1"), "--max-speed")


# --------------------------------------------------------------------------------------- bag integrity
def _chunks(path):
    """``(chunk record, its start offset and length)`` of an mcap file, read with the mcap library."""
    from mcap.reader import make_reader
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    with open(path, "rb") as fh:
        index = make_reader(fh).get_summary().chunk_indexes
    with open(path, "rb") as fh:
        chunks = [r for r in StreamReader(fh, emit_chunks=True).records if isinstance(r, Chunk)]
    return list(zip(chunks, [(c.chunk_start_offset, c.chunk_length) for c in index]))


def test_mcap_bags_carry_crcs_and_a_mismatch_names_the_file(tmp_path):
    gt = _aggressive_truth(seconds=3.0)
    path = tmp_path / "sim"
    simulate.write_flight_bag(path, "mcap", gt, 1_700_000_000 * 10 ** 9, np.random.default_rng(0))
    mcap = next(path.glob("*.mcap"))
    chunks = _chunks(mcap)
    assert chunks
    for chunk, _ in chunks:
        assert chunk.compression == "" and chunk.uncompressed_crc == zlib.crc32(chunk.data) != 0
    bagio.check_mcap(mcap)
    data = bytearray(mcap.read_bytes())
    _, (start, length) = chunks[0]
    data[start + length // 2] ^= 0x10
    mcap.write_bytes(bytes(data))
    assert_one_line(convert(path, "-o", tmp_path / "ds"), str(mcap), "CRC mismatch in the chunk")


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_metadata_message_counts_are_not_trusted(tmp_path, storage):
    path = make_clean_bag(tmp_path, storage)
    assert convert(path, "-o", tmp_path / "ref")[0] == 0
    meta = path / "metadata.yaml"
    text = meta.read_text()
    assert "message_count:" in text
    zeroed = re.sub(r"(\bmessage_count:) \d+", r"\1 0", text)
    assert zeroed != text
    meta.write_text(zeroed)
    code, err, _ = convert(path, "-o", tmp_path / "ds")
    assert code == 0, err
    assert dataset_key(tmp_path / "ds") == dataset_key(tmp_path / "ref")


@pytest.mark.parametrize("storage", ["mcap", "sqlite3", "ros1"])
def test_byte_flips_give_the_clean_dataset_or_one_line(tmp_path, storage):
    result = fuzz(storage, 24, seed=11, workdir=tmp_path)
    assert not any(result["counts"][k] for k in FAILURES), result["failures"]
    assert sum(result["counts"].values()) == 24


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_metadata_byte_flips_give_the_clean_dataset_or_one_line(tmp_path, storage):
    result = fuzz(storage, 12, seed=5, workdir=tmp_path, part="metadata")
    assert not any(result["counts"][k] for k in FAILURES), result["failures"]


# ------------------------------------------------------------------------------------ atomic datasets
def _flight_files(ds):
    return sorted(p.name for p in (ds / "flights").iterdir())


def test_an_existing_dataset_is_refused_then_replaced_whole(tmp_path):
    a = make_clean_bag(tmp_path / "in", "mcap", name="a")
    b = make_clean_bag(tmp_path / "in", "sqlite3", name="b")
    ds = tmp_path / "ds"
    assert convert(a, b, "-o", ds)[0] == 0
    assert _flight_files(ds) == ["a.npy", "b.npy"]
    before = dataset_key(ds)
    assert_one_line(convert(a, "-o", ds), "already holds a dataset", "--overwrite")
    assert dataset_key(ds) == before
    assert convert(a, "-o", ds, "--rate", "50", "--overwrite")[0] == 0
    assert _flight_files(ds) == ["a.npy"]  # nothing of the old dataset is left
    assert Dataset.open(ds).rate_hz == 50.0
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".ds.")]


def test_bad_output_places_get_one_line(tmp_path):
    bag = make_clean_bag(tmp_path / "in", "mcap")
    afile = tmp_path / "afile"
    afile.write_text("x")
    assert_one_line(convert(bag, "-o", afile), "exists and is not a directory")
    assert_one_line(convert(bag, "-o", afile / "ds"), "cannot write in")
    assert_one_line(convert(bag, "-o", "/proc/lhdyn_ds"), "cannot write in")
    assert_one_line(convert(bag, "-o", bag), "is inside the input")
    assert_one_line(convert(bag, "-o", bag / "sub"), "is inside the input")
    assert_one_line(convert(bag, "-o", tmp_path / "in"), "holds the input")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "keep.txt").write_text("mine")
    assert_one_line(convert(bag, "-o", tmp_path / "other", "--overwrite"), "not an lhdyn dataset")
    assert (tmp_path / "other" / "keep.txt").read_text() == "mine"
    (tmp_path / "empty").mkdir()
    assert convert(bag, "-o", tmp_path / "empty")[0] == 0


def test_stale_temporary_directories_are_removed(tmp_path):
    bag = make_clean_bag(tmp_path / "in", "mcap")
    stale = tmp_path / ".ds.tmp-999999999"
    (stale / "flights").mkdir(parents=True)
    assert convert(bag, "-o", tmp_path / "ds")[0] == 0
    assert not stale.exists()


@pytest.fixture
def synth(tmp_path):
    return sf.make_dataset(tmp_path / "synth", n_train=2, n_valid=1, n_test=1, seconds=3)


def _evaluate(ds, *extra, model=BUNDLED):
    return run_cli("evaluate", "--model", model, "--dataset", ds, "--baselines", "constant", "--horizon", 10,
                   "--stride", 20, "--quiet", *extra)


def _train(ds, out, *extra):
    return run_cli("train", "--dataset", ds, "--out", out, "--iterations", 2, "--batch", 8, "--eval-every", 1,
                   "--unroll", 3, "--threads", 1, "--quiet", *extra)


def _every_command_refuses(ds, tmp_path, *needles):
    with pytest.raises(Exception) as exc:
        Dataset.open(ds)
    assert all(n in str(exc.value) for n in needles), exc.value
    assert_one_line(_evaluate(ds), *needles, command="evaluate")
    assert_one_line(_train(ds, tmp_path / "run_refused"), *needles, command="train")


def test_a_flight_file_that_disagrees_with_the_manifest_is_refused(synth, tmp_path):
    fp = Dataset.open(synth).fingerprint()
    target = synth / Dataset.open(synth).entries("test")[0]["file"]
    data = np.load(target)
    data[5, 4] += 1e-9  # one value, slightly
    np.save(target, data)
    _every_command_refuses(synth, tmp_path, str(target), "does not match dataset.json")
    data[5, 4] -= 1e-9
    np.save(target, data)
    assert Dataset.open(synth).fingerprint() == fp


@pytest.mark.parametrize("legacy", [False, True])
def test_a_zero_byte_flight_file_is_one_line(synth, tmp_path, legacy):
    if legacy:  # a manifest from before per-file hashes: the array itself is unreadable
        m = json.loads((synth / MANIFEST).read_text())
        for e in m["flights"]:
            e.pop("sha256"), e.pop("bytes")
        (synth / MANIFEST).write_text(json.dumps(m))
    target = synth / Dataset.open(synth).entries("test")[0]["file"]
    target.write_bytes(b"")
    if legacy:
        ds = Dataset.open(synth)
        with pytest.raises(Exception, match="cannot read flight array"):
            ds.flights("test")
        assert_one_line(_evaluate(synth), "cannot read flight array", command="evaluate")
    else:
        _every_command_refuses(synth, tmp_path, "does not match dataset.json")


def test_the_fingerprint_covers_the_content(tmp_path):
    a = sf.make_flight("f", 2.0, 0)
    b = sf.make_flight("f", 2.0, 0)
    b.data[3, 2] += 1e-6
    write_dataset(tmp_path / "a", [a], 100.0)
    write_dataset(tmp_path / "b", [b], 100.0)
    assert Dataset.open(tmp_path / "a").fingerprint() != Dataset.open(tmp_path / "b").fingerprint()


def test_the_bundled_checkpoint_still_loads():
    model, info = checkpoint.load_model(BUNDLED)
    assert info["dataset"]["fingerprint"]


# ------------------------------------------------------------------------------- evaluation, training
@pytest.mark.parametrize("value", [np.nan, np.inf, 1e30])
def test_evaluate_refuses_flights_it_cannot_score(tmp_path, value):
    flights = [sf.make_flight("train_0", 3.0, 0), sf.make_flight("test_0", 3.0, 1, "test")]
    flights[1].data[40, 5] = value
    write_dataset(tmp_path / "ds", flights, 100.0)
    assert_one_line(_evaluate(tmp_path / "ds"), "flights/test_0.npy", command="evaluate")


def test_evaluate_refuses_non_finite_weights(synth, tmp_path):
    blob = torch.load(BUNDLED, weights_only=True)
    name = next(iter(blob["state_dict"]))
    blob["state_dict"][name] = blob["state_dict"][name].clone().fill_(float("nan"))
    torch.save(blob, tmp_path / "nan.pt")
    assert_one_line(_evaluate(synth, model=tmp_path / "nan.pt"), "weights not finite", name,
                    command="evaluate")


def test_evaluate_json_is_strict_json(synth, tmp_path):
    code, err, _ = _evaluate(synth, "--json", tmp_path / "e.json")
    assert code == 0, err

    def no_constants(c):
        raise ValueError(c)

    json.loads((tmp_path / "e.json").read_text(), parse_constant=no_constants)
    assert json.dumps(json_safe({"a": [float("nan"), np.float32("inf"), 1.5]}), allow_nan=False) == \
        '{"a": [null, null, 1.5]}'


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("faults_train")
    ds = sf.make_dataset(root / "ds", n_train=2, n_valid=1, n_test=0, seconds=3)
    code, err, exc = _train(ds, root / "run")
    assert code == 0 and exc is None, err
    return ds, root / "run"


def _damage(blob, how):
    t = blob["train"]
    if how == "no optimizer":
        del t["optimizer"]
    elif how == "wrong-shape weight":
        k = next(iter(blob["state_dict"]))
        blob["state_dict"][k] = torch.zeros(3, 3, 3)
    elif how == "wrong-shape optimizer state":
        st = t["optimizer"]["state"]
        st[next(iter(st))]["exp_avg"] = torch.zeros(7)
    elif how == "bad rng":
        t["torch_rng"] = torch.zeros(5)
    elif how == "step ten":
        t["step"] = "ten"
    elif how == "nan weight":
        k = next(iter(blob["state_dict"]))
        blob["state_dict"][k] = blob["state_dict"][k].clone().fill_(float("nan"))


@pytest.mark.parametrize("how", ["no optimizer", "wrong-shape weight", "wrong-shape optimizer state", "bad rng",
                                 "step ten", "nan weight"])
def test_a_damaged_last_pt_is_one_line(trained, tmp_path, how):
    ds, run = trained
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    blob = torch.load(copy / "last.pt", weights_only=True)
    _damage(blob, how)
    torch.save(blob, copy / "last.pt")
    assert_one_line(_train(ds, copy, "--resume", "--iterations", 4), "last.pt", command="train")


def test_resume_refuses_another_dataset_and_cleans_stale_temp_files(trained, tmp_path):
    ds, run = trained
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    other = sf.make_dataset(tmp_path / "other", n_train=2, n_valid=1, n_test=0, seconds=3, seed=9)
    stale = copy / ".last.pt.tmp-999999999"
    stale.write_bytes(b"torn")
    assert_one_line(_train(other, copy, "--resume", "--iterations", 4), "not the dataset this run was trained on",
                    command="train")
    assert not stale.exists()
    code, err, _ = _train(ds, copy, "--resume", "--iterations", 3)
    assert code == 0, err


def test_a_non_finite_step_never_replaces_the_last_finite_checkpoint(trained, tmp_path):
    ds, _ = trained
    run = tmp_path / "run"
    result = _train(ds, run, "--lr", "1e30", "--warmup", "0", "--iterations", 5)
    assert_one_line(result, "non-finite", command="train")
    for name in ("last.pt", "model.pt"):
        blob = torch.load(run / name, weights_only=True)
        assert all(torch.isfinite(t).all() for t in blob["state_dict"].values() if t.is_floating_point())
    assert torch.load(run / "last.pt", weights_only=True)["train"]["step"] == 0
