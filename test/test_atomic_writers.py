"""The writers of simulate, the CSV importers and the node's trace go through lhdyn_ros.files: a writer that
fails half way leaves the old file (or bag) whole and no hidden temporary sibling behind."""
import numpy as np
import pytest

from lhdyn_ros.data import importers, simulate
from lhdyn_ros.node.forecaster import Trace


def _hidden(directory):
    return sorted(p.name for p in directory.iterdir() if p.name.startswith("."))


def _ground_truth(seconds=0.5, v=(1.0, 0.0, 0.0)):
    """A made-up noise-free record of the shape simulate_flight returns (no RotorPy: this is about files)."""
    t = np.arange(int(seconds * simulate.RECORD_HZ) + 1) / simulate.RECORD_HZ
    n = len(t)
    return {"t": t, "p": t[:, None] * np.array(v), "v": np.tile(v, (n, 1)), "q": np.tile([1.0, 0, 0, 0], (n, 1)),
            "w": np.zeros((n, 3)), "u": np.full((n, 4), 500.0), "wind": np.zeros((n, 3)), "speed_flown": 1.0,
            "vehicle_params": {"mass": 0.5}, "tracking_m": 0.0, "retries": []}


@pytest.mark.parametrize("storage", ["mcap", "ros1"])
def test_simulate_replaces_a_bag_whole_or_not_at_all(tmp_path, monkeypatch, storage):
    from lhdyn_ros.data import bag_read, bag_write

    plan = simulate.Plan(0, "flight_000_x", "circle", 1.0, 0.5, 1, "train", storage)
    monkeypatch.setattr(simulate, "simulate_flight", lambda plan: _ground_truth())
    entry = simulate.run_plan(plan, str(tmp_path))
    bag = tmp_path / entry["bag"]
    before = sorted(p.name for p in tmp_path.iterdir())
    assert before == sorted([entry["bag"], entry["ground_truth"]] + ([entry["bag"] + ".sha256"] if storage == "ros1"
                                                                       else []))
    n_before = sum(1 for _ in bag_read.read_raw(bag))

    # the second write fails half way: the first bag stays whole and readable, nothing hidden is left
    monkeypatch.setattr(simulate, "simulate_flight", lambda plan: _ground_truth(seconds=1.0))
    real_write, calls = bag_write.BagWriter.write, []

    def failing_write(self, *a):
        calls.append(1)
        if len(calls) == 50:
            raise OSError("disk full")
        real_write(self, *a)

    monkeypatch.setattr(bag_write.BagWriter, "write", failing_write)
    with pytest.raises(OSError, match="disk full"):
        simulate.run_plan(plan, str(tmp_path))
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    assert sum(1 for _ in bag_read.read_raw(bag)) == n_before

    monkeypatch.setattr(bag_write.BagWriter, "write", real_write)  # and a good second write replaces it
    simulate.run_plan(plan, str(tmp_path))
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    assert sum(1 for _ in bag_read.read_raw(bag)) == 2 * (simulate.RECORD_HZ + 1)
    assert len(np.load(tmp_path / entry["ground_truth"])["t"]) == simulate.RECORD_HZ + 1


def test_write_csv_keeps_the_old_file_when_writing_fails(tmp_path, monkeypatch):
    path = tmp_path / "log.csv"
    t = np.arange(3) * 0.01
    z = np.zeros((3, 3))
    importers.write_csv(path, "neurobem", t, z, z, np.tile([1.0, 0, 0, 0], (3, 1)), z, np.ones((3, 4)))
    old = path.read_text()
    assert old.count("\n") == 4

    class Broken:
        def __init__(self, fh):
            self.fh, self.rows = fh, 0

        def writerow(self, row):
            self.rows += 1
            if self.rows == 3:
                raise OSError("disk full")
            self.fh.write(",".join(map(str, row)) + "\n")

    monkeypatch.setattr(importers.csv, "writer", Broken)
    with pytest.raises(OSError, match="disk full"):
        importers.write_csv(path, "neurobem", t, z + 1, z, np.tile([1.0, 0, 0, 0], (3, 1)), z, np.ones((3, 4)))
    assert path.read_text() == old and _hidden(tmp_path) == []


def test_trace_is_written_atomically_with_npz_appended_like_numpy(tmp_path):
    tr = Trace(str(tmp_path / "trace"))
    tr.add(5, 1.0, (1.1, 1.2), 1.3)
    tr.add(6, 2.0, (2.1, 2.2), 2.3)
    tr.write()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["trace.npz"]
    saved = np.load(tmp_path / "trace.npz")
    assert saved["stamp_ns"].tolist() == [5, 6] and saved["times"].shape == (2, 4)
    Trace(str(tmp_path / "t.npz")).write()  # nothing traced: nothing written
    tr.path = str(tmp_path / "t.npz")
    tr.write()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.npz", "trace.npz"]
