"""What the training benchmarks share (``rates.py``, ``recipes.py``): ``lhdyn`` in a child process at low
priority on one thread, and a training run trained until it has its iterations, resumed after a kill."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def lhdyn(*args, idle: bool = False) -> str:
    """Run ``lhdyn ARGS`` at ``nice -n 15`` (``idle``: also SCHED_IDLE, for training) on one thread; its stdout.
    A failure exits with its stderr."""
    cmd = ["nice", "-n", "15"] + (["chrt", "-i", "0"] if idle and shutil.which("chrt") else [])
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    r = subprocess.run(cmd + [sys.executable, "-m", "lhdyn_ros.cli", *map(str, args)], capture_output=True,
                       text=True, env=env)
    if r.returncode:
        raise SystemExit(f"lhdyn {' '.join(map(str, args))} failed:\n{r.stderr}")
    return r.stdout


def train_until(run: Path, iterations: int, train_args, who: str, idle: bool = False) -> dict:
    """``lhdyn train --out RUN --iterations N TRAIN_ARGS`` unless ``run``'s history.json already has ``iterations``
    steps (``--resume`` when its last.pt exists); the run's history.json. ``who`` prefixes the progress line."""
    hist = run / "history.json"
    if not (hist.is_file() and json.loads(hist.read_text()).get("steps", 0) >= iterations):
        resume = ("--resume",) if (run / "last.pt").is_file() else ()
        print(f"{who}: training {run.name}" + (" (resumed)" if resume else ""), flush=True)
        lhdyn("train", "--out", run, "--iterations", iterations, "--threads", 1, "--quiet", *train_args, *resume,
              idle=idle)
    return json.loads(hist.read_text())
