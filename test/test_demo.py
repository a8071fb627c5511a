"""The README's main job, ``lhdyn demo``, end to end on a short replay: a real predictor_node process on
the bundled model, a real-time replay of a sample bag, the accuracy summary, the PNG and demo.json."""
import json
import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.ros


def test_demo_replays_a_sample_bag_and_writes_its_results(tmp_path, repo_root):
    out = tmp_path / "demo"
    env = dict(os.environ, ROS_DOMAIN_ID="57")
    r = subprocess.run([sys.executable, "-m", "lhdyn_ros.cli", "demo", "--seconds", "4", "--out", str(out)],
                       cwd=repo_root, env=env, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr[-2000:] + (out / "predictor_node.log").read_text()[-2000:]
    assert "position error over" in r.stdout and "over the horizon" in r.stdout
    assert (out / "forecast_vs_real.png").stat().st_size > 10_000
    result = json.loads((out / "demo.json").read_text())
    lat, acc = result["latency"], result["accuracy"]
    assert lat["nonfinite_paths"] == 0
    # 4 s at 100 Hz: at least half the odometry messages got a forecast (the start of a run loses the
    # history fill, and the node's first forecasts are slow while TorchScript optimises, so some of the
    # messages that queue meanwhile are superseded)
    assert lat["odometry_sent"] > 300
    assert lat["forecast"]["n"] >= 0.5 * lat["odometry_sent"]
    # the forecast is worth having: better than holding the current position over the horizon
    assert acc["avg_mean_m"] < 0.7 * acc["hold_avg_mean_m"]
