"""Bar: seeded byte-flip fuzzing of real bags through `lhdyn bag2dataset`: every mutation gives exactly the
clean dataset or one error line (exit 2); zero silently different datasets, zero tracebacks.

    .venv/bin/python benchmarks/fuzz_bags.py [--n 300] [--storage mcap,sqlite3,ros1] [--seed 0]
                                             [--metadata] [--without-digest] [--json OUT]

Each case copies one clean 2 s bag (200 Hz odometry and motors, written by lhdyn's BagWriter: mcap with
CRCs, sqlite3 / ROS 1 with a .sha256 file), flips 1-4 random bytes of its storage file (``--metadata``:
also of a ROS 2 bag's metadata.yaml) and converts it in this process (test/fault_injection.py).
``--without-digest`` also runs sqlite3 / ROS 1 bags without their .sha256 file, as recorded by other tools:
for information only (those formats carry no checksum, so flipped float bytes can go unnoticed).
Exit code 1 if any counted case fails.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "test")]

import fault_injection as fi  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=300, help="mutations per storage format (default 300)")
    ap.add_argument("--storage", default="mcap,sqlite3,ros1")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--metadata", action="store_true", help="also mutate metadata.yaml of ROS 2 bags")
    ap.add_argument("--without-digest", action="store_true",
                    help="also (informational) sqlite3 / ROS 1 bags without their .sha256 file")
    ap.add_argument("--json", help="write all counts and failing cases here")
    args = ap.parse_args(argv)
    runs = [(s, "storage", True) for s in args.storage.split(",")]
    if args.metadata:
        runs += [(s, "metadata", True) for s in args.storage.split(",") if s != "ros1"]
    info = [(s, "storage", False) for s in args.storage.split(",") if s != "mcap"] if args.without_digest else []
    results, failed = [], 0
    print(f"{'storage':<8} {'file':<9} {'checksum':<8} {'n':>5} {'clean':>6} {'refused':>8} {'different':>9} "
          f"{'traceback':>9} {'s':>6}")
    for storage, part, digest in runs + info:
        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory(prefix="fuzz_bags_") as tmp:
            r = fi.fuzz(storage, args.n, args.seed, tmp, part=part, digest=digest)
        r["seconds"] = time.perf_counter() - t0
        c = r["counts"]
        counted = (storage, part, digest) in runs
        if counted:
            failed += c["different"] + c["traceback"]
        tag = "" if counted else "  (informational)"
        print(f"{storage:<8} {part:<9} {'yes' if digest else 'no':<8} {args.n:>5} {c['clean']:>6} {c['refused']:>8} "
              f"{c['different']:>9} {c['traceback']:>9} {r['seconds']:>6.1f}{tag}")
        for f in r["failures"][:5]:
            print(f"    case {f['case']}: {f['outcome']} {f['flips']} {f['detail'][:200]}")
        results.append(r)
    print("refusal reasons:")
    for r in results:
        for reason, k in sorted(r["reasons"].items(), key=lambda x: -x[1])[:4]:
            print(f"  {r['storage']:<8} {r['part']:<9} {k:>5}  {reason}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1) + "\n")
    print("PASS" if not failed else f"FAIL: {failed} silently different or traceback")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
