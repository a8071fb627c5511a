"""The on-disk dataset: one array file per flight plus one JSON manifest.

Layout of a dataset directory::

    DATASET/
      dataset.json          # format, rate, frames, units, and one entry per flight (split, sources, stats)
      flights/NAME.npy      # float64 (N, 18): t [s] followed by the 17-column row of lhdyn_ros.state

``dataset.json`` records each flight file's size and SHA-256; :meth:`Dataset.open` checks them, so a
dataset whose files disagree with its manifest is refused, and the fingerprint covers the content.
:func:`write_dataset` builds the whole dataset in a hidden sibling directory and moves it into place
when complete, so a reader (or a kill at any moment) sees the complete old or the complete new dataset.

Flights are on a uniform grid (``rate_hz``, default 100 Hz), contiguous (recordings are split at gaps),
with ``v`` in the world frame, ``w`` in the body frame, ``q = (w, x, y, z)`` body -> world and ``u`` in
rad/s. Arrays are opened memory-mapped, so windows over them cost no copies (:mod:`.windows`).
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import files, state
from ..errors import DataError, UsageError
from .limits import Limits

FORMAT = "lhdyn-dataset/1"
MANIFEST = "dataset.json"
FILE_COLUMNS = ("t",) + state.ROW_COLUMNS
SPLITS = ("train", "valid", "test")


def _component(name: str, doc: str) -> property:
    """A read-only view of one row component (:data:`lhdyn_ros.state.COMPONENTS`) of a flight."""
    columns = state.COMPONENTS[name]
    return property(lambda self: self.rows[:, columns], doc=doc)


@dataclass
class Flight:
    """One contiguous flight on a uniform time grid.

    ``data`` is (N, 18): column 0 is t [s], columns 1: are the row of :mod:`lhdyn_ros.state`.
    ``meta`` carries the manifest entry (name, split, sources, topics, ...).
    """

    name: str
    data: np.ndarray
    split: str = "train"
    meta: dict = field(default_factory=dict)

    @property
    def t(self) -> np.ndarray:
        return self.data[:, 0]

    @property
    def rows(self) -> np.ndarray:
        """(N, 17) view without the time column."""
        return self.data[:, 1:]

    p = _component("p", "(N, 3) position, m, world frame")
    v = _component("v", "(N, 3) velocity, m/s, world frame")
    q = _component("q", "(N, 4) attitude (w, x, y, z), body -> world")
    w = _component("w", "(N, 3) body rates, rad/s, body frame")
    u = _component("u", "(N, 4) motor speeds, rad/s")

    def __len__(self) -> int:
        return len(self.data)

    @classmethod
    def from_arrays(cls, name, t, p, v, q, w, u, split="train", meta=None) -> Flight:
        """Stack per-quantity arrays (shapes (N,), (N,3), (N,3), (N,4), (N,3), (N,4)) into a Flight."""
        t = np.asarray(t, dtype=np.float64).reshape(-1, 1)
        data = np.hstack([t] + [np.asarray(a, dtype=np.float64) for a in (p, v, q, w, u)])
        if data.shape[1] != len(FILE_COLUMNS):
            raise ValueError(f"flight {name}: expected {len(FILE_COLUMNS)} columns, got {data.shape[1]}")
        return cls(name=name, data=data, split=split, meta=dict(meta or {}))

    def summary(self) -> dict:
        """Duration [s], samples, mean and max speed [m/s]."""
        speed = np.linalg.norm(self.v, axis=1) if len(self) else np.zeros(0)
        return {
            "duration_s": float(self.t[-1] - self.t[0]) if len(self) > 1 else 0.0,
            "samples": int(len(self)),
            "mean_speed": float(speed.mean()) if len(speed) else 0.0,
            "max_speed": float(speed.max()) if len(speed) else 0.0,
        }


def _safe_name(name: str) -> str:
    keep = "".join(c if (c.isalnum() or c in "-_.") else "_" for c in name)
    return keep.strip("._") or "flight"


def _inside(a: Path, b: Path) -> bool:
    """``a`` is ``b`` or lies under it (both resolved)."""
    return a == b or b in a.parents


def check_output(out_dir, overwrite: bool = False, inputs=()) -> Path:
    """Refuse an output directory that cannot take a new dataset (one line each): an existing file, a
    directory holding something other than a dataset, a dataset without ``overwrite``, a place inside an
    input or holding one, an unwritable parent. Returns the resolved path."""
    out = Path(out_dir)
    where = "-o " + str(out_dir)
    res = out.resolve()
    for raw in inputs:
        src = Path(raw).resolve()
        if _inside(res, src) or _inside(src, res):
            raise UsageError(f"the output {'is inside' if _inside(res, src) else 'holds'} the input {raw}", where,
                            hint="write the dataset to a directory of its own")
    if out.exists() or out.is_symlink():
        if not out.is_dir():
            raise UsageError("exists and is not a directory", where, hint="choose a new directory for the dataset")
        if (out / MANIFEST).exists():
            if not overwrite:
                raise UsageError("already holds a dataset", where,
                                hint="pass --overwrite to replace it whole, or choose a new directory")
        elif any(out.iterdir()):
            raise UsageError("exists and is not an lhdyn dataset (not empty, no dataset.json)", where,
                            hint="choose a new or empty directory")
    parent = res.parent
    probe = parent
    while not probe.exists():
        probe = probe.parent
    try:
        if not probe.is_dir():
            raise NotADirectoryError(f"{probe} is not a directory")
        os.rmdir(tempfile.mkdtemp(prefix=f".{res.name}.probe-", dir=probe))
    except OSError as exc:
        raise UsageError(f"cannot write in {probe} ({exc.strerror or exc})", where,
                        hint="choose a directory you can write to") from exc
    return res


def write_dataset(out_dir, flights, rate_hz: float, extra: dict | None = None, overwrite: bool = False,
                  inputs=()) -> Path:
    """Write flights and the manifest as a new dataset at ``out_dir``. Returns the manifest path.

    The dataset is built in a hidden sibling directory and moved into place when complete; an existing
    dataset is refused unless ``overwrite``, which replaces it whole (an atomic swap on Linux). A kill at
    any moment leaves the complete old or the complete new dataset (and a hidden directory that the next
    conversion to the same place removes). ``inputs``: paths the output must not be inside of.
    """
    out = check_output(out_dir, overwrite, inputs)
    for f in flights:
        if f.split not in SPLITS:
            raise ValueError(f"flight {f.name}: split must be one of {SPLITS}, not {f.split!r}")
    try:
        tmp = files.temp_dir(out)
        (tmp / "flights").mkdir()
    except OSError as exc:
        raise UsageError(f"cannot create the dataset directory: {exc.strerror or exc}", "-o " + str(out_dir),
                        hint="choose a directory you can write to") from exc
    try:
        _build(tmp, flights, rate_hz, extra)
        files.replace_dir(tmp, out)
    except OSError as exc:
        raise DataError(f"cannot write the dataset: {exc.strerror or exc}", "-o " + str(out_dir),
                        hint="check free space and permissions") from exc
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return out / MANIFEST


def _build(root: Path, flights, rate_hz, extra):
    entries = []
    used = set()
    for f in flights:
        base = _safe_name(f.name)
        name, k = base, 1
        while name in used:
            k += 1
            name = f"{base}_{k}"
        used.add(name)
        rel = f"flights/{name}.npy"
        np.save(root / rel, np.ascontiguousarray(f.data, dtype=np.float64))
        entry = {"name": name, "file": rel, "split": f.split, **f.summary(),
                 "bytes": (root / rel).stat().st_size, "sha256": files.file_sha256(root / rel)}
        entry.update({k: v for k, v in f.meta.items() if k not in entry})
        entries.append(entry)
    manifest = {
        "format": FORMAT,
        "rate_hz": float(rate_hz),
        "columns": list(FILE_COLUMNS),
        "frames": state.ROW_FRAMES,
        "units": state.ROW_UNITS,
        "flights": entries,
    }
    if extra:
        manifest.update(extra)
    (root / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")


@dataclass
class Dataset:
    """A dataset directory opened for reading; flights are memory-mapped on demand."""

    root: Path
    manifest: dict

    @classmethod
    def open(cls, root) -> Dataset:
        root = Path(root)
        path = root / MANIFEST
        if not root.exists():
            raise DataError("dataset directory does not exist", root,
                            hint="create one with `lhdyn bag2dataset BAG... -o DIR`")
        if not path.is_file():
            raise DataError(f"no {MANIFEST} here, not an lhdyn dataset", root,
                            hint="create one with `lhdyn bag2dataset BAG... -o DIR`")
        try:
            manifest = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise DataError(f"unreadable manifest: {exc}", path, hint="re-run `lhdyn bag2dataset`") from exc
        if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
            found = manifest.get("format") if isinstance(manifest, dict) else type(manifest).__name__
            raise DataError(f"unknown dataset format {found!r}, expected {FORMAT!r}", path,
                            hint="re-create the dataset with this version of lhdyn")
        ds = cls(root=root, manifest=manifest)
        ds.verify()
        return ds

    def verify(self):
        """Every flight file exists and, where the manifest records them, has its size and SHA-256."""
        path = self.root / MANIFEST
        try:
            entries = list(self.manifest["flights"])
            float(self.manifest["rate_hz"])
            for e in entries:
                str(e["name"]), str(e["file"]), str(e["split"])
        except (KeyError, TypeError, ValueError):
            raise DataError("manifest lacks rate_hz or a flight's name, file or split", path,
                            hint="re-create the dataset with `lhdyn bag2dataset`") from None
        for e in entries:
            f = self.root / str(e["file"])
            if not f.is_file():
                raise DataError("flight file listed in dataset.json is missing", f,
                                hint="the dataset is incomplete; re-create it with `lhdyn bag2dataset`")
            if "sha256" not in e:
                continue
            size = f.stat().st_size
            if size != e.get("bytes", size) or files.file_sha256(f) != e["sha256"]:
                raise DataError("flight file does not match dataset.json (changed since it was written)", f,
                                hint="the dataset is damaged; re-create it with `lhdyn bag2dataset`")

    @property
    def rate_hz(self) -> float:
        return float(self.manifest["rate_hz"])

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    def entries(self, split: str | None = None) -> list[dict]:
        return [e for e in self.manifest["flights"] if split is None or e["split"] == split]

    def load(self, entry: dict, mmap: bool = True) -> Flight:
        path = self.root / entry["file"]
        try:
            data = np.load(path, mmap_mode="r" if mmap else None)
        except (OSError, ValueError, EOFError) as exc:
            why = str(exc).strip().splitlines()[0] if str(exc).strip() else "the file is empty or truncated"
            raise DataError(f"cannot read flight array: {why}", path, hint="re-run `lhdyn bag2dataset`") from exc
        if data.ndim != 2 or data.shape[1] != len(FILE_COLUMNS):
            raise DataError(f"flight array has shape {data.shape}, expected (N, {len(FILE_COLUMNS)})", path)
        meta = dict(entry)
        return Flight(name=entry["name"], data=data, split=entry["split"], meta=meta)

    def flights(self, split: str | None = None, mmap: bool = True) -> list[Flight]:
        return [self.load(e, mmap=mmap) for e in self.entries(split)]

    def checked_flights(self, split: str, hint: str) -> list[Flight]:
        """The flights of ``split``, each checked against the dataset's plausibility limits; an empty split
        is a :class:`DataError` with ``hint``."""
        flights = self.flights(split)
        if not flights:
            raise DataError(f"the {split!r} split has no flights", self.root, hint=hint)
        limits = Limits.of_dataset(self.manifest)
        for f in flights:
            limits.check_rows(f.rows, self.root / f.meta.get("file", f.name))
        return flights

    def fingerprint(self) -> str:
        """Short hash of the manifest's flight list (names, files, splits, sample counts, and the content
        hash of each file where the manifest records it)."""
        key = [(e["name"], e["file"], e["split"], e.get("samples")) + ((e["sha256"],) if "sha256" in e else ())
               for e in self.manifest["flights"]]
        key.append(self.rate_hz)
        return hashlib.sha256(json.dumps(key).encode()).hexdigest()[:16]
