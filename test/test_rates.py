"""benchmarks/rates.py's pieces on small real bags: a 200 Hz bag decimated to a 50 Hz recording converts to a
0.02 s grid whose rows are the kept samples, the 100 Hz conversion of it holds them on its even rows, the
aligned windows pair the same instants, and the bundled recipe trains at 50 Hz (model dt 0.02 s)."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from bench_scripts import load
from data_bags import make_flight, write_bag

from lhdyn_ros import cli
from lhdyn_ros.data import bagio
from lhdyn_ros.data.flight import Dataset


def _rates():
    return load("rates")


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    """Two 3 s flights recorded at 200 Hz, decimated to 50 Hz, converted at 50 and at 100 Hz."""
    rates = _rates()
    tmp = tmp_path_factory.mktemp("rates")
    f = make_flight(seconds=3.0, rate=200.0)
    bags = []
    for name in ("a_train", "b_valid"):
        src = write_bag(tmp / "raw" / name, f)
        counts = rates.decimate_bag(src, tmp / "b50" / name)
        assert counts == {"/odom": (151, 601), "/motor_speeds": (151, 601)}
        bags.append(str(tmp / "b50" / name))
    for rate in (50, 100):
        assert cli.main(["bag2dataset", *bags, "-o", str(tmp / f"ds{rate}"), "--rate", str(rate),
                         "--valid", "b_valid", "--quiet"]) == 0
    return rates, tmp, f


def test_decimated_bag_is_a_50hz_recording(converted):
    rates, tmp, f = converted
    s = bagio.read_streams(tmp / "b50" / "a_train")
    assert np.allclose(np.diff(s.odom.t), 0.02, atol=1e-9)
    assert np.allclose(s.odom.p, f["p"][::4], atol=1e-9)  # the kept samples, as recorded
    ds50, ds100 = Dataset.open(tmp / "ds50"), Dataset.open(tmp / "ds100")
    assert ds50.dt == pytest.approx(0.02) and ds100.dt == pytest.approx(0.01)
    f50, f100 = ds50.flights("train")[0], ds100.flights("train")[0]
    # motor messages arrive 1 ms after the first odometry stamp: both grids start at the second sample, 0.02 s
    assert len(f50) == 150 and len(f100) == 300 and f100.t[0] == pytest.approx(0.01)
    assert np.allclose(np.asarray(f50.rows)[:, 3:6], f["v"][4::4], atol=1e-5)
    # the evaluation's pairing: the 100 Hz forecast's odd steps (0-based) are the recorded instants
    w50, w100 = rates.aligned_windows(f50, f100, horizon50=30)
    h = rates.HISTORY
    assert len(w50) == 150 - 30 - (h - 1) and w50.shape[1:] == (h + 30, 17) and w100.shape[1:] == (h + 60, 17)
    assert np.allclose(w100[:, h - 1::2], w50[:, h - 1:], atol=1e-5)
    assert np.allclose(w100[:, h + 1::2, :13], w50[:, h:, :13], atol=1e-5)
    # a 100 Hz flight whose rows are not the 50 Hz rows at their times is refused
    shifted = type("F", (), {"rows": np.asarray(f100.rows)[1:], "t": np.asarray(f100.t)[:-1], "name": "x"})()
    with pytest.raises(ValueError, match="not rows of the 100 Hz flight"):
        rates.aligned_windows(f50, shifted, horizon50=30)


def test_bundled_recipe_trains_at_the_logs_rate(converted, tmp_path):
    rates, tmp, _ = converted
    run = tmp_path / "run"
    assert cli.main(["train", "--dataset", str(tmp / "ds50"), "--out", str(run), "--iterations", "1",
                     "--batch", "8", "--valid-windows", "16", "--threads", "1", "--quiet", *rates.RECIPE]) == 0
    ck = torch.load(run / "model.pt", weights_only=True)
    assert ck["config"]["dt"] == pytest.approx(0.02) and ck["preprocessing"]["rate_hz"] == pytest.approx(50.0)
    assert ck["config"]["observer"] and ck["config"]["prior"] == "physics"
