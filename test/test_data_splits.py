"""Splits without hand edits: whole recordings, time blocks of one recording, patterns, and `lhdyn split`
on real bags converted by `lhdyn bag2dataset`."""
from __future__ import annotations

import json

import numpy as np
import pytest
from data_bags import make_flight, write_bag

from lhdyn_ros import cli
from lhdyn_ros.data import splits
from lhdyn_ros.data.flight import Dataset


def _bags(tmp_path, names, seconds=3.0):
    d = tmp_path / "bags"
    d.mkdir(exist_ok=True)
    f = make_flight(seconds=seconds, rate=100.0)
    return [str(write_bag(d / n, f)) for n in names]


def _convert(tmp_path, bags, *extra, out="ds"):
    assert cli.main(["bag2dataset", *bags, "-o", str(tmp_path / out), "--quiet", *extra]) == 0
    return Dataset.open(tmp_path / out)


def _splits(ds):
    return {e["name"]: e["split"] for e in ds.entries()}


def test_whole_recordings_split_deterministically(tmp_path):
    bags = _bags(tmp_path, [f"flight_{i:02d}" for i in range(7)])
    a = _splits(_convert(tmp_path, bags))
    b = _splits(_convert(tmp_path, list(reversed(bags)), out="again"))
    assert a == b  # the order of the inputs does not matter
    counts = {s: list(a.values()).count(s) for s in ("train", "valid", "test")}
    assert counts == {"train": 5, "valid": 1, "test": 1}


def test_three_recordings_give_one_each_to_valid_and_test(tmp_path):
    ds = _convert(tmp_path, _bags(tmp_path, ["a", "b", "c"]))
    assert sorted(_splits(ds).values()) == ["test", "train", "valid"]
    assert ds.manifest["splits"]["rule"] == "whole recordings"


def test_one_long_recording_is_cut_into_blocks_with_gaps(tmp_path):
    ds = _convert(tmp_path, _bags(tmp_path, ["long"], seconds=20.0))
    fl = {f.split: f for f in ds.flights()}
    assert sorted(fl) == ["test", "train", "valid"]
    assert fl["train"].t[-1] + 1.0 <= fl["valid"].t[0] + 1e-9
    assert fl["valid"].t[-1] + 1.0 <= fl["test"].t[0] + 1e-9
    total = fl["test"].t[-1] - fl["train"].t[0] - 2.0
    assert fl["train"].t[-1] - fl["train"].t[0] == pytest.approx(0.7 * total, abs=0.02)
    assert ds.manifest["splits"] == {"rule": "time blocks", "recordings": 1, "gap_s": 1.0}


def test_short_single_recording_stays_train_and_says_how_to_split(tmp_path, capsys):
    bags = _bags(tmp_path, ["short"])
    assert cli.main(["bag2dataset", *bags, "-o", str(tmp_path / "ds")]) == 0
    out = capsys.readouterr().out
    assert "all train" in out and "lhdyn split" in out
    assert set(_splits(Dataset.open(tmp_path / "ds")).values()) == {"train"}


def test_patterns_substring_and_glob(tmp_path):
    bags = _bags(tmp_path, ["indoor_1", "indoor_2", "windy_1", "windy_2"])
    s = _splits(_convert(tmp_path, bags, "--valid", "indoor_2", "--test", "windy_*"))
    assert s == {"indoor_1": "train", "indoor_2": "valid", "windy_1": "test", "windy_2": "test"}


def test_pattern_matching_nothing_is_one_line(tmp_path, capsys):
    bags = _bags(tmp_path, ["a", "b"])
    assert cli.main(["bag2dataset", *bags, "-o", str(tmp_path / "ds"), "--quiet", "--test", "nope"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--test" in err[0] and "'nope' matches no recording" in err[0], err
    assert not (tmp_path / "ds").exists()


def test_lhdyn_split_changes_splits_in_place(tmp_path, capsys):
    ds = _convert(tmp_path, _bags(tmp_path, ["a", "b", "c", "d"]))
    before = ds.fingerprint()
    assert cli.main(["split", str(tmp_path / "ds"), "--valid", "a", "--test", "[cd]"]) == 0
    ds2 = Dataset.open(tmp_path / "ds")  # verifies sizes and hashes against the new manifest
    assert _splits(ds2) == {"a": "valid", "b": "train", "c": "test", "d": "test"}
    assert ds2.fingerprint() != before
    assert ds2.manifest["splits"] == {"rule": "patterns", "valid": "a", "test": "[cd]"}
    assert ds2.manifest["sources"] == ds.manifest["sources"]  # the conversion record is kept
    for e in ds2.entries():
        np.testing.assert_array_equal(ds2.load(e).data, ds.load(next(x for x in ds.entries()
                                                                      if x["name"] == e["name"])).data)
    assert not list(tmp_path.glob(".ds.*"))  # no temporary left
    # and back to the automatic rule
    assert cli.main(["split", str(tmp_path / "ds"), "--auto"]) == 0
    assert _splits(Dataset.open(tmp_path / "ds")) == _splits(ds)


def test_lhdyn_split_then_train_finds_valid(tmp_path, capsys):
    """The empty-valid message names a command that exists and fixes it."""
    ds = _convert(tmp_path, _bags(tmp_path, ["a", "b"]), "--split", "train")
    assert set(_splits(ds).values()) == {"train"}
    assert cli.main(["train", "--dataset", str(tmp_path / "ds"), "--out", str(tmp_path / "run"),
                     "--iterations", "1"]) == 2
    err = capsys.readouterr().err
    assert "'valid' split has no flights" in err and f"lhdyn split {tmp_path / 'ds'} --valid PATTERN" in err
    assert cli.main(["split", str(tmp_path / "ds"), "--valid", "b"]) == 0
    assert _splits(Dataset.open(tmp_path / "ds")) == {"a": "train", "b": "valid"}


def test_assign_spreads_valid_and_test():
    class F:
        def __init__(self, name):
            self.name, self.meta, self.split = name, {}, "train"
            self.t = np.arange(10.0)

        def __len__(self):
            return 10

    fl, rec = splits.assign([F(f"r{i:02d}") for i in range(20)])
    chosen = [f.name for f in fl if f.split != "train"]
    assert rec["rule"] == "whole recordings" and len(chosen) == 6
    assert chosen[0] != "r00" or chosen[-1] != "r19"  # spread, not the first or last block
    assert json.dumps(rec)
