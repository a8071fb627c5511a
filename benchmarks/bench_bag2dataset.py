"""Bar: throughput of `lhdyn bag2dataset` on a >= 10-minute simulated flight, as a ratio to rosbags alone
reading and deserialising every message of the same bag, measured in the same process (>= 0.5 passes).

    .venv/bin/python benchmarks/bench_bag2dataset.py [--minutes 10] [--storage mcap] [--repeats 3]

The flight is simulated once with `lhdyn simulate` (seed 0, mcap) into runs/bench_bag2dataset/ and reused;
``--storage sqlite3|ros1`` writes the same flight and noise into that storage.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def rosbags_alone(bag: Path) -> int:
    """The baseline: open the bag, read and deserialise every message; returns the message count."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    n = 0
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for conn, _, raw in reader.messages():
            reader.deserialize(raw, conn.msgtype)
            n += 1
    return n


def ours(bag: Path, out: Path) -> int:
    """The whole `lhdyn bag2dataset` pipeline: read, clean, resample, write the dataset."""
    from lhdyn_ros.data.bag2dataset import convert

    flights, _ = convert([str(bag)], str(out), progress=False)
    return sum(len(f) for f in flights)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--storage", default="mcap", choices=("mcap", "sqlite3", "ros1"))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cache", default=str(REPO / "runs" / "bench_bag2dataset"))
    args = ap.parse_args(argv)

    from lhdyn_ros.data import simulate

    cache = Path(args.cache) / f"mcap_{args.minutes:g}min"
    manifest = cache / "manifest.json"
    if not manifest.is_file():
        print(f"simulating one {args.minutes:g}-minute flight into {cache} (once) ...", flush=True)
        t = time.perf_counter()
        simulate.simulate(cache, args.minutes, seed=0, storages=("mcap",),
                          flight_seconds=args.minutes * 60, jobs=1, progress=False, regime="classic")
        print(f"  simulated in {time.perf_counter() - t:.0f} s", flush=True)
    entry = json.loads(manifest.read_text())["flights"][0]
    bag = cache / entry["bag"]
    if args.storage != "mcap":  # the same simulated flight and noise, written in the other storage
        bag = cache / (f"{entry['name']}_{args.storage}" + (".bag" if args.storage == "ros1" else ""))
        if not bag.exists():
            import numpy as np

            gt = dict(np.load(cache / entry["ground_truth"]))
            simulate.write_flight_bag(bag, args.storage, gt, int(gt["t0_ns"]),
                                      np.random.default_rng([entry["seed"], 99]))
    size = sum(f.stat().st_size for f in bag.rglob("*")) if bag.is_dir() else bag.stat().st_size
    print(f"bag: {bag} ({args.storage}, {entry['duration_s'] / 60:.1f} min flight, {size / 1e6:.1f} MB)")

    tmp = Path(tempfile.mkdtemp(prefix="bench_b2d_"))
    base, mine = [], []
    try:
        for r in range(args.repeats):  # alternate, so both see the same machine state
            t = time.perf_counter()
            n_msgs = rosbags_alone(bag)
            base.append(time.perf_counter() - t)
            t = time.perf_counter()
            n_rows = ours(bag, tmp / f"ds{r}")
            mine.append(time.perf_counter() - t)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    tb, tm = min(base), min(mine)
    ratio = tb / tm
    print(f"rosbags read+deserialise: {tb:.3f} s  ({n_msgs / tb:,.0f} msg/s, {n_msgs} messages)")
    print(f"lhdyn bag2dataset:        {tm:.3f} s  ({n_msgs / tm:,.0f} msg/s -> {n_rows} rows at 100 Hz)")
    print(f"throughput ratio bag2dataset / rosbags = {ratio:.2f}  (bar >= 0.5: {'PASS' if ratio >= 0.5 else 'FAIL'})")
    return 0 if ratio >= 0.5 else 1


if __name__ == "__main__":
    sys.exit(main())
