"""One trial through ``lhdyn sweep`` against the same ``lhdyn train`` + ``lhdyn evaluate`` run directly.

Both sides are fresh processes with one torch thread on the same dataset and options (compact decoupled
TCN, H 20, U 10, 60-step evaluation under both protocols); the sweep side includes starting and stopping a
local Ray. Prints the wall times, the ratio (bar: <= 1.1x) and the sweep's fixed cost (Ray start, Tune,
stop), which a study of many trials pays once.

    python benchmarks/bench_sweep.py [--dataset DIR] [--iterations 300] [--batch 512] [--stride 10]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
STUDY = """
name: bench
table: history_unroll
fixed: {{encoder: tcn, predictor: decoupled, history: 20, unroll: 10, batch: {batch}, eval_every: {every},
         valid_windows: 1024}}
parametrisations: {{paper: {{}}}}
evaluation: {{horizon: 60, stride: {stride}, protocols: [paper, coupled]}}
budgets:
  cpu: {{preset: compact, iterations: {iterations}, seeds: [0]}}
"""


def _run(cmd, env):
    t = time.perf_counter()
    r = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"bench_sweep: {' '.join(map(str, cmd[:4]))} failed:\n{r.stderr[-3000:]}")
    return time.perf_counter() - t, r


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", help="dataset directory (default: small synthetic flights)")
    ap.add_argument("--iterations", type=int, default=300)
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("--stride", type=int, default=10, help="evaluation window stride")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench_sweep_"))
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1",
               PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    dataset = args.dataset
    if dataset is None:
        sys.path.insert(0, str(REPO / "test"))
        import synthetic_flights as sf
        dataset = str(sf.make_dataset(work / "ds", n_train=3, n_valid=1, n_test=1, seconds=30))
    every = max(1, args.iterations // 2)
    lhdyn = [sys.executable, "-m", "lhdyn_ros.cli"]

    run = work / "direct"
    t_train, _ = _run(lhdyn + ["train", "--dataset", dataset, "--out", str(run), "--encoder", "tcn", "--history", "20",
                               "--unroll", "10", "--iterations", str(args.iterations), "--batch", str(args.batch),
                               "--eval-every", str(every), "--threads", "1", "--quiet"], env)
    # lhdyn train validates on 4096 windows by default; the sweep's study sets the same through valid_windows
    t_eval, _ = _run(lhdyn + ["evaluate", "--model", str(run / "model.pt"), "--dataset", dataset, "--protocol", "both",
                              "--baselines", "none", "--stride", str(args.stride), "--threads", "1", "--quiet",
                              "--json", str(work / "direct.json")], env)
    direct = t_train + t_eval

    study = work / "bench.yaml"
    study.write_text(STUDY.format(batch=args.batch, every=every, stride=args.stride, iterations=args.iterations)
                     .replace("valid_windows: 1024", "valid_windows: 4096"))
    t_sweep, _ = _run(lhdyn + ["sweep", str(study), "--dataset", dataset, "--out", str(work / "sweep"),
                               "--cpus-per-trial", "1", "--num-cpus", "1"], env)
    rec = json.loads(next((work / "sweep" / "results").glob("*.json")).read_text())
    inside = rec["train_seconds"] + rec["eval_seconds"]
    a = json.loads((work / "direct.json").read_text())["overall"]
    same = abs(a[-1]["dv"] - rec["metrics"]["coupled"]["dv"]) <= 1e-6 * max(1.0, a[-1]["dv"])
    print(f"trial: compact decoupled TCN H20 U10, {args.iterations} iterations at batch {args.batch}, "
          f"evaluation 60 steps both protocols, stride {args.stride}, 1 thread")
    print(f"direct  lhdyn train + lhdyn evaluate : {direct:7.1f} s  (train {t_train:.1f} s, evaluate {t_eval:.1f} s)")
    print(f"through lhdyn sweep (local Ray)      : {t_sweep:7.1f} s  (inside the trial: {inside:.1f} s)")
    print(f"ratio sweep / direct                 : {t_sweep / direct:7.2f}x  (bar <= 1.1x)")
    print(f"fixed cost of the sweep (Ray, Tune)  : {t_sweep - inside:7.1f} s per sweep; per-trial ratio inside "
          f"the sweep {inside / direct:.2f}x")
    print(f"same coupled δv both ways            : {same} "
          f"({a[-1]['dv']:.6g} vs {rec['metrics']['coupled']['dv']:.6g})")


if __name__ == "__main__":
    main()
