"""README "Train on your own drone": its command block run verbatim on generated PX4 ULogs (three flights of
a vehicle whose thrust follows a curve of its normalised commands): convert, fine-tune from the bundled model
(a few iterations: ``--iterations 3`` appended, argparse takes the last), evaluate, start the node on the
result. Also: the node refuses that model under other motor units."""
from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from synthetic_flights import make_flight as physical_flight
from ulog_writer import write_px4_flight

from lhdyn_ros.data.flight import Dataset

pytestmark = [pytest.mark.slow, pytest.mark.ros]
REPO = Path(__file__).resolve().parents[1]
MARK = "<!-- commands: test/test_readme_own_drone.py"


def readme_commands() -> list[str]:
    text = (REPO / "README.md").read_text()
    block = text[text.index(MARK):]
    body = re.search(r"```bash\n(.*?)```", block, re.S).group(1)
    return [ln.strip() for ln in body.splitlines() if ln.strip() and not ln.strip().startswith("#")]


def _write_logs(logs: Path, m_true=0.5):
    logs.mkdir()
    for k in range(3):
        fl = physical_flight(f"f{k}", 12.0, seed=10 + k)
        y = (fl.u * 1e-3) ** 2
        c = (-(1 - m_true) + np.sqrt((1 - m_true) ** 2 + 4 * m_true * y)) / (2 * m_true)
        write_px4_flight(logs / f"flight_{k + 1:02d}.ulg", fl.t, fl.p, fl.v, fl.q, fl.w, c,
                         motor_source="actuator_motors")


def test_readme_commands_on_generated_ulogs(tmp_path):
    cmds = readme_commands()
    assert [c.split()[0] for c in cmds] == [".venv/bin/lhdyn"] * 3 + [".venv/bin/predictor_node"], cmds
    _write_logs(tmp_path / "logs")
    (tmp_path / ".venv").symlink_to(Path(sys.prefix))
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))

    def run(cmd):
        r = subprocess.run(cmd, shell=True, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
        assert r.returncode == 0, f"{cmd}\n{r.stdout}\n{r.stderr}"
        return r.stdout

    out = run(cmds[0])
    assert "splits (whole recordings): train 1, valid 1, test 1" in out, out
    ds = Dataset.open(tmp_path / "data" / "mine")
    assert ds.manifest["motors"]["units"] == "normalized"
    assert abs(ds.manifest["motors"]["curve"] - 0.5) <= 0.051
    run(cmds[1] + " --iterations 3 --eval-every 3 --valid-windows 64")
    assert (tmp_path / "runs" / "mine" / "model.pt").is_file()
    out = run(cmds[2])
    assert "physics" in out, out

    from lhdyn_ros import checkpoint
    from lhdyn_ros.errors import ModelError
    from lhdyn_ros.node import forecaster, parameters

    model = tmp_path / "runs" / "mine" / "model.pt"
    _, info = checkpoint.load_model(model)
    assert info["preprocessing"]["motors"]["units"] == "normalized"
    p = dict(parameters.defaults(), model_path=str(model))  # motor_units rad_s
    with pytest.raises(ModelError, match="the model takes motor inputs in normalized, the node's motor_units is"
                                         " rad_s"):
        forecaster.load_engines(p)
    engine, _ = forecaster.load_engines(dict(p, motor_units="normalized"))
    assert engine.motor_input.curve == ds.manifest["motors"]["curve"]

    log = tmp_path / "node.log"
    with open(log, "wb") as fh:
        proc = subprocess.Popen(shlex.split(cmds[3]), cwd=tmp_path, env=env, stdout=fh, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and "forecasting" not in log.read_text() and proc.poll() is None:
            time.sleep(0.5)
        text = log.read_text()
        assert "forecasting 60 steps" in text and "normalized" in text and "engine ForecastEngine(" in text, text
        assert "model runs/mine/model.pt;" in text, text  # the start line names the checkpoint it serves
        assert "no forecasts" not in text, text
    finally:
        proc.terminate()
        proc.wait(20)
