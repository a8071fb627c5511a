"""The paper's CSV formats (NeuroBEM 400 Hz, PI-TCN) -> dataset, on fixture files written in those formats
(test/fixtures/*.csv: the analytic yawing circle of data_bags.make_flight)."""
from pathlib import Path

import numpy as np
import pytest
from data_bags import make_flight

from lhdyn_ros import cli
from lhdyn_ros import quaternion as quat
from lhdyn_ros.data import importers
from lhdyn_ros.data.flight import Dataset

FIX = Path(__file__).resolve().parent / "fixtures"


def _convert(tmp_path, *paths, extra=()):
    out = tmp_path / "ds"
    assert cli.main(["bag2dataset", *map(str, paths), "-o", str(out), "--quiet", *extra]) == 0
    return Dataset.open(out)


def test_neurobem_400hz_to_100hz(tmp_path):
    ds = _convert(tmp_path, FIX / "neurobem_sample.csv")
    f = ds.flights()[0]
    assert ds.manifest["sources"][0]["storage"] == "csv/neurobem"
    assert len(f) == 151 and np.allclose(np.diff(f.t), 0.01)
    ref = make_flight(seconds=1.5, rate=400.0)
    i = np.round(f.t * 400).astype(int)
    np.testing.assert_allclose(f.v, ref["v"][i], atol=1e-7)
    np.testing.assert_allclose(f.p, ref["p"][i], atol=1e-7)
    np.testing.assert_allclose(f.w, ref["w"][i], atol=1e-7)
    np.testing.assert_allclose(f.u, ref["u"][i], atol=1e-5)
    assert quat.error_angle(ref["q"][i], f.q).max() < 1e-7
    assert ds.manifest["repairs"][str(FIX / "neurobem_sample.csv")] == {}


def test_pitcn_without_positions(tmp_path):
    ds = _convert(tmp_path, FIX / "pitcn_sample.csv", extra=["--rate", "50"])
    f = ds.flights()[0]
    ref = make_flight(seconds=1.5, rate=100.0)
    i = np.round(f.t * 100).astype(int)
    assert len(f) == 76
    np.testing.assert_allclose(f.v, ref["v"][i], atol=1e-9)
    np.testing.assert_allclose(f.w, ref["w"][i], atol=1e-9)
    # position is the integral of v from 0 (trapezoid): close to p - p0 for this smooth motion
    np.testing.assert_allclose(f.p, ref["p"][i] - ref["p"][0], atol=2e-3)
    rep = ds.manifest["repairs"][str(FIX / "pitcn_sample.csv")]
    assert rep == {"position integrated from velocity (no position columns)": 1}


def test_csv_and_bags_mix_in_one_dataset(tmp_path):
    ds = _convert(tmp_path, FIX / "pitcn_sample.csv", FIX / "neurobem_sample.csv", extra=["--split", "test"])
    assert [e["split"] for e in ds.entries()] == ["test", "test"]


def test_round_trip_write_csv(tmp_path):
    f = make_flight(seconds=1.0, rate=400.0)
    path = tmp_path / "nb.csv"
    importers.write_csv(path, "neurobem", f["t"], f["p"], f["v"], f["q"], f["w"], f["u"] * 60 / (2 * np.pi))
    s = importers.read_csv(path, motor_units="rpm")
    np.testing.assert_allclose(s.motors.u, f["u"], rtol=1e-12)
    np.testing.assert_allclose(s.odom.v_world, f["v"], atol=1e-12)


@pytest.mark.parametrize("text, needle", [
    ("", "CSV file is empty"),
    ("a,b,c\n1,2,3\n", "unknown CSV columns, neither NeuroBEM nor PI-TCN"),
    ("t,v_x,v_y,v_z,q_w,q_x,q_y,q_z,w_x,w_y,w_z,u_0,u_1,u_2,u_3\n", "header but no samples"),
    ("t,v_x,v_y,v_z,q_w,q_x,q_y,q_z,w_x,w_y,w_z,u_0,u_1,u_2,u_3\n0,1,2,3,1,0,0,0,0,0,0,x,1,1,1\n", "non-numeric"),
])
def test_bad_csv(tmp_path, capsys, text, needle):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    assert cli.main(["bag2dataset", str(path), "-o", str(tmp_path / "ds"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.csv" in err[0] and needle in err[0], err


def test_missing_columns_for_named_format(tmp_path, capsys):
    path = tmp_path / "nb.csv"
    path.write_text("t,vel x,vel y\n0,1,2\n")
    assert cli.main(["bag2dataset", str(path), "-o", str(tmp_path / "ds"), "--csv-format", "neurobem"]) == 2
    err = capsys.readouterr().err
    assert "missing neurobem columns: vel z, quat w" in err
