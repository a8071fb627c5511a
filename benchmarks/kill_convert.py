"""Bar: `kill -9` at random moments of `lhdyn bag2dataset --overwrite` over an existing dataset; afterwards
the dataset is the complete old one or the complete new one, or is refused with one line.

    .venv/bin/python benchmarks/kill_convert.py [--n 200] [--bags 12] [--seed 0] [--cli-every 25]

Two conversions of the same small bags (mcap, sqlite3, ROS 1; 2 s each) alternate over one directory:
at 100 Hz and at ``--rate 50``. Each run is a real `python -m lhdyn_ros.cli bag2dataset` process, killed
with SIGKILL after a random delay between the end of its start-up (imports) and 110 % of an uninterrupted
run's wall time (so some finish first); one in three within the last 0.6 s, and one in three within
80 ms of the hidden build directory appearing (while flights are written and the result moved into
place). After each kill the directory is opened as every command opens it (Dataset.open, then every
flight read) and compared bit for bit with the two complete datasets; every ``--cli-every`` kills a
real `lhdyn evaluate` also runs on it (exit 0, or exit 2 with one line). Hidden build directories left by
kills must be gone after the next conversion. Exit code 1 on any mixed or unreadable state.
"""
from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "test")]

import fault_injection as fi  # noqa: E402
import numpy as np  # noqa: E402

from lhdyn_ros.errors import LhdynError  # noqa: E402

STORAGES = ("mcap", "sqlite3", "ros1")


def state_of(ds: Path, keys: dict) -> tuple:
    """``(name, detail)``: ``old`` / ``new`` (complete and identical), ``refused`` (one-line LhdynError),
    ``mixed`` or ``broken`` (failures)."""
    try:
        key = fi.dataset_key(ds)
    except LhdynError as exc:
        return "refused", exc.line()
    except Exception as exc:  # noqa: BLE001 - anything else is a finding
        return "broken", f"{type(exc).__name__}: {exc}"
    for name, k in keys.items():
        if key == k:
            return name, ""
    return "mixed", f"{len(key)} flights matching neither dataset"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200, help="conversions to kill (default 200)")
    ap.add_argument("--bags", type=int, default=12, help="input bags (default 12)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cli-every", type=int, default=25, help="run lhdyn evaluate after every Nth kill")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    work = Path(tempfile.mkdtemp(prefix="kill_convert_"))
    try:
        bags = [fi.make_clean_bag(work / "in", STORAGES[i % 3], name=f"b{i:02d}") for i in range(args.bags)]
        ds = work / "ds"
        targets = {"old": [], "new": ["--rate", "50"]}
        keys = {}
        for name, extra in targets.items():
            code, err, exc = fi.run_cli("bag2dataset", *bags, "-o", work / f"ref_{name}", "--quiet", *extra)
            assert code == 0 and exc is None, err
            keys[name] = fi.dataset_key(work / f"ref_{name}")

        def cmd(name):
            return [sys.executable, "-m", "lhdyn_ros.cli", "bag2dataset", *map(str, bags), "-o", str(ds),
                    "--overwrite", "--quiet", *targets[name]]

        subprocess.run(cmd("old"), env=env, check=True)
        t0 = time.perf_counter()
        subprocess.run(cmd("new"), env=env, check=True)
        full = time.perf_counter() - t0
        t0 = time.perf_counter()  # the imports before any work: `--help` of the same command
        subprocess.run(cmd("new")[:4] + ["--help"], env=env, check=True, stdout=subprocess.DEVNULL)
        start = min(time.perf_counter() - t0, 0.8 * full)
        write_s = 0.08  # s; writing 12 small flights, the exchange and removing the old dataset take less
        current = "new"
        print(f"{args.bags} bags, {len(keys['old'])} flights; an uninterrupted conversion takes {full:.2f} s, "
              f"{start:.2f} s of it starting up; kills between {0.9 * start:.2f} and {1.1 * full:.2f} s")
        tally, cli, failures, leftovers = Counter(), Counter(), [], 0
        t_start = time.perf_counter()
        for i in range(args.n):
            target = "old" if current == "new" else "new"
            mode = ("anywhere", "writing", "end")[i % 3]
            delay = float(rng.uniform(0.9 * start, 1.1 * full) if mode == "anywhere" else
                          rng.uniform(max(0.9 * start, full - 0.6), 1.05 * full))
            proc = subprocess.Popen(cmd(target), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
            if mode == "writing":  # kill while the dataset is being written or moved into place
                building = work / f".ds.tmp-{proc.pid}"
                t_end = time.perf_counter() + 3 * full
                while proc.poll() is None and not building.exists() and time.perf_counter() < t_end:
                    time.sleep(0.0005)
                delay = float(rng.uniform(0.0, write_s))
            try:
                proc.wait(timeout=delay)
                tally[f"finished before the kill ({mode})"] += 1
            except subprocess.TimeoutExpired:
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait()
                tally[f"killed ({mode})"] += 1
            if proc.returncode not in (0, -signal.SIGKILL):
                failures.append((i, "exit", proc.returncode, proc.stderr.read().decode()[-300:]))
            proc.stderr.close()
            state, detail = state_of(ds, keys)
            tally[f"then {'complete ' if state in keys else ''}{state}"
                  f"{' (the target)' if state == target else ' (as before)' if state == current else ''}"] += 1
            if state in ("mixed", "broken"):
                failures.append((i, state, detail))
            leftovers += sum(1 for p in work.iterdir() if p.name.startswith(".ds."))
            if args.cli_every and i % args.cli_every == 0:
                r = subprocess.run([sys.executable, "-m", "lhdyn_ros.cli", "evaluate", "--model",
                                    str(REPO / "lhdyn_ros/pretrained/compact_tcn.pt"), "--dataset", str(ds),
                                    "--baselines", "constant", "--horizon", "10", "--stride", "50", "--split", "train",
                                    "--quiet"],
                                   env=env, capture_output=True, text=True)
                ok = r.returncode == 0 or fi.one_error_line(r.returncode, r.stderr, "evaluate")
                cli[f"evaluate exit {r.returncode}" + ("" if ok else " NOT ONE LINE")] += 1
                if not ok:
                    failures.append((i, "evaluate", r.returncode, r.stderr[-300:]))
            current = state if state in keys else "old"
        seconds = time.perf_counter() - t_start
        # a complete conversion removes what killed ones left behind
        subprocess.run(cmd("old"), env=env, check=True)
        stale = [p.name for p in work.iterdir() if p.name.startswith(".ds.")]
        print(f"{args.n} conversions in {seconds:.0f} s")
        for k, v in sorted(tally.items()):
            print(f"  {v:>4}  {k}")
        for k, v in sorted(cli.items()):
            print(f"  {v:>4}  {k}")
        print(f"  hidden build directories seen after kills: {leftovers}; left after a complete conversion: "
              f"{len(stale)}")
        for f in failures[:10]:
            print("  FAIL", f)
        bad = len(failures) + len(stale)
        print("PASS" if not bad else f"FAIL: {bad}")
        return 1 if bad else 0
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
