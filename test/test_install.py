"""A colcon-style install: the ament index finds lhdyn_ros and lib/lhdyn_ros/predictor_node runs from it
(the `ros2 run lhdyn_ros predictor_node` lookup, done with ament_index_python: there is no ros2cli wheel)."""
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from lhdyn_ros.tools.replay import launch, stop

REPO = Path(__file__).resolve().parents[1]
COLCON = Path(sys.executable).with_name("colcon")


@pytest.mark.ros
@pytest.mark.skipif(not COLCON.exists(), reason="colcon is installed by requirements.txt (colcon-core, colcon-ros)")
def test_colcon_install_registers_package_and_runs_predictor_node(tmp_path):
    ws = tmp_path / "ws"
    (ws / "src").mkdir(parents=True)
    src = ws / "src" / "lhdyn_ros"
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(".venv", ".git", "build", "install", "log", "runs",
                                                             "out", "*.egg-info", "__pycache__", "bags",
                                                             ".pytest_cache"))
    res = subprocess.run([str(COLCON), "build", "--base-paths", "src"], cwd=ws, capture_output=True, text=True,
                         timeout=240)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    prefix = ws / "install" / "lhdyn_ros"
    site = next(prefix.glob("lib/python3*/site-packages"))
    env = dict(os.environ, AMENT_PREFIX_PATH=str(prefix), PYTHONPATH=str(site))
    probe = ("from ament_index_python.packages import get_package_prefix, get_package_share_directory;"
             "import lhdyn_ros, os;"
             "p = get_package_prefix('lhdyn_ros');"
             "print(p); print(os.path.join(p, 'lib', 'lhdyn_ros', 'predictor_node'));"
             "print(get_package_share_directory('lhdyn_ros')); print(lhdyn_ros.__file__)")
    # run from outside the source tree: `python -c` puts the working directory first on sys.path
    out = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, timeout=60,
                         cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    found_prefix, exe, share, module = out.stdout.split()
    assert Path(found_prefix) == prefix
    assert Path(module).is_relative_to(site)  # the installed copy, not the venv's editable one
    assert os.access(exe, os.X_OK)
    assert os.access(Path(exe).with_name("candidate_node"), os.X_OK)  # `ros2 run lhdyn_ros candidate_node`
    for other in ("planner_node", "sim_node"):  # the planner's nodes beside it
        assert os.access(Path(exe).with_name(other), os.X_OK)
    assert (Path(share) / "config" / "planner.yaml").is_file()
    assert (Path(share) / "config" / "predictor.yaml").is_file()
    # the installed executable starts; an untrained checkpoint stands in for the bundled model if absent
    from lhdyn_ros import checkpoint, model
    ckpt = tmp_path / "m.pt"
    checkpoint.save_checkpoint(ckpt, model.build_model(model.preset("compact")), 100.0)
    log = tmp_path / "node.log"
    proc = launch([exe, "--ros-args", "-p", f"model_path:={ckpt}"], log, env)
    try:
        end = time.monotonic() + 60
        while time.monotonic() < end and "forecasting 60 steps" not in log.read_text():
            assert proc.poll() is None, log.read_text()
            time.sleep(0.2)
        assert "forecasting 60 steps" in log.read_text(), log.read_text()
    finally:
        assert stop(proc) is not None
