import numpy as np
import pytest

from lhdyn_ros.data.flight import Dataset, Flight, write_dataset
from lhdyn_ros.data.windows import WindowSet
from lhdyn_ros.errors import DataError


def make_flight(name, n, split="train", seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.01
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return Flight.from_arrays(name, t, rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), q,
                              rng.normal(size=(n, 3)), rng.uniform(500, 900, size=(n, 4)), split=split)


def test_dataset_roundtrip(tmp_path):
    flights = [make_flight("a", 100), make_flight("b", 50, "test", 1)]
    write_dataset(tmp_path, flights, rate_hz=100.0)
    ds = Dataset.open(tmp_path)
    assert [e["name"] for e in ds.entries("test")] == ["b"]
    back = ds.flights()
    np.testing.assert_array_equal(back[0].data, flights[0].data)
    assert ds.fingerprint() == Dataset.open(tmp_path).fingerprint()


def test_windows_never_cross_flights_and_are_views():
    flights = [make_flight("a", 40), make_flight("b", 35, seed=1)]
    ws = WindowSet.from_flights(flights, history=20, future=10)
    assert len(ws) == (40 - 30 + 1) + (35 - 30 + 1)
    for i in range(len(ws)):
        w = ws[i]
        f = flights[ws.flight_of[i]]
        start = ws.starts[i] - (0 if ws.flight_of[i] == 0 else 40)
        np.testing.assert_allclose(w, f.rows[start:start + 30], rtol=1e-6)
        assert w.base is not None  # a view, not a copy
    b = ws.batch([0, len(ws) - 1])
    assert b.shape == (2, 30, 17)


def test_too_short_flights_give_clear_error():
    with pytest.raises(DataError, match="long enough"):
        WindowSet.from_flights([make_flight("a", 10)], history=20, future=10, where="ds")


def test_open_missing_dataset(tmp_path):
    with pytest.raises(DataError, match="does not exist"):
        Dataset.open(tmp_path / "nope")
