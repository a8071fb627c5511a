"""Fault injection for the converter: seeded byte flips in real bags, kills of real conversions.

Shared by test/test_faults.py (a few dozen cases) and the long drivers benchmarks/fuzz_bags.py and
benchmarks/kill_convert.py. Every outcome is classified:

- ``clean``: exit 0 and exactly the clean dataset (same flights, splits and arrays, bit for bit);
- ``refused``: exit 2 and one ``lhdyn bag2dataset: error: ...`` line on stderr;
- ``different``: exit 0 with another dataset (a silent corruption: a failure);
- ``traceback``: anything else (an exception escaping, another exit code, several lines: a failure).
"""
from __future__ import annotations

import contextlib
import io
import shutil
from pathlib import Path

import numpy as np
from data_bags import bag_path, make_flight, write_bag

from lhdyn_ros import cli
from lhdyn_ros.data.flight import Dataset

OUTCOMES = ("clean", "refused", "different", "traceback")
FAILURES = ("different", "traceback")


def make_clean_bag(root, storage, seconds=2.0, name="clean"):
    """A small real bag (200 Hz odometry and motors) in ``storage``; returns its path."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    return write_bag(bag_path(root, name, storage), make_flight(seconds=seconds), storage)


def target_file(bag: Path, part: str = "storage") -> Path:
    """The file of a bag that mutations hit: its storage file (``.mcap`` / ``.db3`` / ``.bag``) or, for a
    ROS 2 bag, ``metadata.yaml``."""
    if bag.is_file():
        return bag
    if part == "metadata":
        return bag / "metadata.yaml"
    return next(f for f in sorted(bag.iterdir()) if f.suffix in (".mcap", ".db3"))


def mutate(path: Path, rng, max_bytes: int = 4) -> list:
    """Flip 1..``max_bytes`` bytes of ``path`` at random offsets (XOR with a non-zero value); returns
    ``[(offset, xor)]``."""
    data = bytearray(path.read_bytes())
    flips = []
    for _ in range(int(rng.integers(1, max_bytes + 1))):
        off = int(rng.integers(0, len(data)))
        x = int(rng.integers(1, 256))
        data[off] ^= x
        flips.append((off, x))
    path.write_bytes(bytes(data))
    return flips


def run_cli(*args) -> tuple:
    """``lhdyn ARGS`` in this process: ``(exit code, stderr, escaped exception or None)``."""
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            code = cli.main([str(a) for a in args])
    except SystemExit as exc:  # argparse
        return int(exc.code or 0), err.getvalue(), None
    except Exception as exc:  # noqa: BLE001 - any escape is a finding
        return None, err.getvalue(), exc
    return code, err.getvalue(), None


def one_error_line(code, err, command="bag2dataset") -> bool:
    lines = [l for l in err.splitlines() if l.strip()]
    return code == 2 and len(lines) == 1 and lines[0].startswith(f"lhdyn {command}: error: ")


def dataset_key(root) -> list:
    """What two datasets must share to be "the same": flight names, splits and array bytes."""
    ds = Dataset.open(root)
    return [(e["name"], e["split"], np.asarray(ds.load(e, mmap=False).data).tobytes()) for e in ds.entries()]


def classify_conversion(bag, out, clean_key) -> tuple:
    """Convert ``bag`` to ``out`` (replaced) and classify the outcome against ``clean_key``."""
    if Path(out).exists():
        shutil.rmtree(out)
    code, err, exc = run_cli("bag2dataset", bag, "-o", out, "--quiet")
    if exc is not None:
        return "traceback", f"{type(exc).__name__}: {exc}"
    if code == 0:
        try:
            same = dataset_key(out) == clean_key
        except Exception as e:  # noqa: BLE001
            return "traceback", f"written dataset does not open: {e}"
        return ("clean" if same else "different"), ""
    if one_error_line(code, err):
        return "refused", err.strip()
    return "traceback", err.strip()[-500:]


def fuzz(storage, n, seed, workdir, part="storage", digest=True, seconds=2.0) -> dict:
    """``n`` seeded mutations of one clean ``storage`` bag; counts per outcome and the failing cases.

    ``digest=False`` removes the ``.sha256`` files first (bags recorded by other tools have none)."""
    workdir = Path(workdir)
    pristine = make_clean_bag(workdir / "pristine", storage, seconds)
    if not digest:
        for f in list(pristine.parent.rglob("*.sha256")):
            f.unlink()
    out = workdir / "ds"
    assert run_cli("bag2dataset", pristine, "-o", out, "--quiet")[0] == 0
    clean = dataset_key(out)
    counts = dict.fromkeys(OUTCOMES, 0)
    failures, reasons = [], {}
    rng = np.random.default_rng(seed)
    for i in range(n):
        case = workdir / "case"
        if case.exists():
            shutil.rmtree(case)
        case.mkdir()
        bag = case / pristine.name
        if pristine.is_dir():
            shutil.copytree(pristine, bag)
        else:
            shutil.copy2(pristine, bag)
            side = pristine.with_name(pristine.name + ".sha256")
            if side.exists():
                shutil.copy2(side, case / side.name)
        flips = mutate(target_file(bag, part), rng)
        outcome, detail = classify_conversion(bag, out, clean)
        counts[outcome] += 1
        if outcome == "refused":
            reason = detail.split(": ", 3)[-1].split(" (")[0][:60]
            reasons[reason] = reasons.get(reason, 0) + 1
        if outcome in FAILURES:
            failures.append({"case": i, "flips": flips, "outcome": outcome, "detail": detail})
    return {"storage": storage, "part": part, "digest": digest, "n": n, "seed": seed, "counts": counts,
            "failures": failures, "reasons": reasons}
