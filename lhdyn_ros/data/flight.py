"""The on-disk dataset: one array file per flight plus one JSON manifest.

Layout of a dataset directory::

    DATASET/
      dataset.json          # format, rate, frames, units, and one entry per flight (split, sources, stats)
      flights/NAME.npy      # float64 (N, 18): t [s] followed by the 17-column row of lhdyn_ros.state

Flights are on a uniform grid (``rate_hz``, default 100 Hz), contiguous (recordings are split at gaps),
with ``v`` in the world frame, ``w`` in the body frame, ``q = (w, x, y, z)`` body -> world and ``u`` in
rad/s. Arrays are opened memory-mapped, so windows over them cost no copies (:mod:`.windows`).
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import state
from ..errors import DataError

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
    def from_arrays(cls, name, t, p, v, q, w, u, split="train", meta=None) -> "Flight":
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


def write_dataset(out_dir, flights, rate_hz: float, extra: dict | None = None) -> Path:
    """Write flights and the manifest to ``out_dir`` (created). Returns the manifest path."""
    out = Path(out_dir)
    (out / "flights").mkdir(parents=True, exist_ok=True)
    entries = []
    used = set()
    for f in flights:
        if f.split not in SPLITS:
            raise ValueError(f"flight {f.name}: split must be one of {SPLITS}, not {f.split!r}")
        base = _safe_name(f.name)
        name, k = base, 1
        while name in used:
            k += 1
            name = f"{base}_{k}"
        used.add(name)
        rel = f"flights/{name}.npy"
        np.save(out / rel, np.ascontiguousarray(f.data, dtype=np.float64))
        entry = {"name": name, "file": rel, "split": f.split, **f.summary()}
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
    path = out / MANIFEST
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(manifest, indent=2) + "\n")
    tmp.replace(path)
    return path


@dataclass
class Dataset:
    """A dataset directory opened for reading; flights are memory-mapped on demand."""

    root: Path
    manifest: dict

    @classmethod
    def open(cls, root) -> "Dataset":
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
        if manifest.get("format") != FORMAT:
            raise DataError(f"unknown dataset format {manifest.get('format')!r}, expected {FORMAT!r}", path,
                            hint="re-create the dataset with this version of lhdyn")
        return cls(root=root, manifest=manifest)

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
        except (OSError, ValueError) as exc:
            raise DataError(f"cannot read flight array: {exc}", path, hint="re-run `lhdyn bag2dataset`") from exc
        if data.ndim != 2 or data.shape[1] != len(FILE_COLUMNS):
            raise DataError(f"flight array has shape {data.shape}, expected (N, {len(FILE_COLUMNS)})", path)
        meta = {k: v for k, v in entry.items() if k not in ("file",)}
        return Flight(name=entry["name"], data=data, split=entry["split"], meta=meta)

    def flights(self, split: str | None = None, mmap: bool = True) -> list[Flight]:
        return [self.load(e, mmap=mmap) for e in self.entries(split)]

    def fingerprint(self) -> str:
        """Short hash of the manifest's flight list (names, files, splits, sample counts)."""
        key = [(e["name"], e["file"], e["split"], e.get("samples")) for e in self.manifest["flights"]]
        key.append(self.rate_hz)
        return hashlib.sha256(json.dumps(key).encode()).hexdigest()[:16]
