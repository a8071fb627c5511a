"""benchmarks/closed_loop.py's controller list: lhdyn fly's, the slow known-disturbance bounds flown only when
named, an unknown name refused before anything flies."""
import pytest
from bench_scripts import load

from lhdyn_ros.planning import dynamics
from lhdyn_ros.planning.fly import CONTROLLERS


def test_the_default_run_leaves_out_the_known_disturbance_bounds_and_an_unknown_name_is_refused(tmp_path, capsys):
    bench = load("closed_loop")
    assert set(bench.CONTROLLERS) == set(CONTROLLERS) and set(bench.LABELS) == set(CONTROLLERS)
    assert set(bench.DEFAULT_CONTROLLERS) == set(CONTROLLERS) - set(dynamics.KNOWN_DISTURBANCE)
    with pytest.raises(SystemExit) as exit_:
        bench.main(["--set", "validation", "--controllers", "physics,oracel", "--out", str(tmp_path / "out")])
    assert exit_.value.code == 2 and "unknown oracel" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()  # refused before the run started
