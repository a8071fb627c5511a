"""Bar: peak memory of iterating all training windows (H 20, U 10) of a 60-minute dataset, lazily through
WindowSet, against the same windows materialised in float64 (the paper's code stores every window in
float64 HDF5): <= 1/10 passes.

    .venv/bin/python benchmarks/bench_window_memory.py [--minutes 60] [--batch 512]

Each side runs in its own fresh subprocess and reports its peak traced allocation (tracemalloc, numpy
allocations included) and its peak RSS growth (VmHWM); the ratio is lazy / materialised for both. The dataset (60
one-minute flights at 100 Hz, smooth random motion) is written with write_dataset into a temp directory.
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from lhdyn_ros import state

H, U = state.HISTORY, 10

CHILD = r"""
import json, sys, tracemalloc


def hwm():  # peak resident set of this process image, bytes (VmHWM restarts at exec, ru_maxrss does not)
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024

import numpy as np
from lhdyn_ros.data.flight import Dataset
from lhdyn_ros.data.windows import WindowSet
mode, root, batch, H, U = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
rss0 = hwm()
tracemalloc.start()
flights = Dataset.open(root).flights("train")
checksum, n = 0.0, 0
if mode == "lazy":
    ws = WindowSet.from_flights(flights, history=H, future=U)
    for b in ws.iter_batches(batch):
        checksum += float(b[:, H:, 3:6].sum(dtype=np.float64))  # touch every window
        n += len(b)
else:  # every window as its own float64 copy, like an HDF5 file of (N, H+U, 17) windows
    counts = [max(0, len(f.rows) - (H + U) + 1) for f in flights]
    allw = np.empty((sum(counts), H + U, 17), dtype=np.float64)  # filled in place: no transient copy
    k = 0
    for f, m in zip(flights, counts):
        if m > 0:
            allw[k:k + m] = np.lib.stride_tricks.sliding_window_view(np.asarray(f.rows), (H + U, 17))[:m, 0]
            k += m
    for k in range(0, len(allw), batch):
        b = allw[k:k + batch]
        checksum += float(b[:, H:, 3:6].sum(dtype=np.float64))
        n += len(b)
peak = tracemalloc.get_traced_memory()[1]
rss = hwm()
print(json.dumps({"mode": mode, "windows": n, "peak_traced": peak, "rss_growth": rss - rss0,
                  "checksum": checksum}))
"""


def make_dataset(root: Path, minutes: int, seed: int = 0):
    import numpy as np

    from lhdyn_ros import quaternion as quat
    from lhdyn_ros.data.flight import Flight, write_dataset

    rng = np.random.default_rng(seed)
    flights = []
    for i in range(minutes):  # one-minute flights of smooth random motion
        n = 6000
        t = np.arange(n) * state.DT
        freqs = rng.uniform(0.1, 1.0, (3, 3))
        p = sum(np.sin(np.outer(t, freqs[k]) + k) for k in range(3))
        v = np.gradient(p, t, axis=0)
        w = 0.5 * np.sin(np.outer(t, rng.uniform(0.2, 2.0, 3)))
        q = np.empty((n, 4))
        q[0] = (1, 0, 0, 0)
        for k in range(1, n):
            q[k] = quat.integrate_body_rates(q[k - 1], w[k - 1], state.DT)
        u = 700 + 100 * np.sin(np.outer(t, rng.uniform(0.5, 3.0, 4)))
        flights.append(Flight.from_arrays(f"f{i:02d}", t, p, v, q, w, u, split="train"))
    write_dataset(root, flights, state.RATE_HZ)


def run_child(mode, root, batch):
    repo = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", CHILD, mode, str(root), str(batch), str(H), str(U)],
                         capture_output=True, text=True, check=True, cwd=repo)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=int, default=60)
    ap.add_argument("--batch", type=int, default=512)
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="bench_win_"))
    try:
        make_dataset(tmp / "ds", args.minutes)
        lazy = run_child("lazy", tmp / "ds", args.batch)
        mat = run_child("materialised", tmp / "ds", args.batch)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    assert lazy["windows"] == mat["windows"]
    assert abs(lazy["checksum"] - mat["checksum"]) < 1e-3 * abs(mat["checksum"]) + 1
    mb = 1e6
    print(f"{args.minutes}-minute dataset, {lazy['windows']:,} windows of H {H} + U {U} rows (batch {args.batch})")
    print(f"lazy WindowSet (float32 rows, gathered batches): peak traced {lazy['peak_traced'] / mb:8.1f} MB, "
          f"RSS growth {lazy['rss_growth'] / mb:8.1f} MB")
    print(f"materialised float64 windows:                    peak traced {mat['peak_traced'] / mb:8.1f} MB, "
          f"RSS growth {mat['rss_growth'] / mb:8.1f} MB")
    r_traced = lazy["peak_traced"] / mat["peak_traced"]
    r_rss = lazy["rss_growth"] / mat["rss_growth"]
    ok = r_traced <= 0.1 and r_rss <= 0.1
    print(f"ratio lazy / materialised: traced {r_traced:.4f}, RSS {r_rss:.4f}  "
          f"(bar <= 0.1: {'PASS' if ok else 'FAIL'})")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
