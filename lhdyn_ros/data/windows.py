"""Training and evaluation windows, served lazily from the flights.

A window is ``history + future`` consecutive rows of one flight (never across flights). The windows are
not stored: :class:`WindowSet` keeps the flights' rows once, in one contiguous array, plus the start index
of each window, and a batch is gathered on demand. This is the one windowing implementation: training,
evaluation and the benchmarks all use it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import DataError


@dataclass
class WindowSet:
    """All windows of ``history + future`` rows over a list of flights.

    ``rows``: (M, 17) concatenation of the flights' rows (one copy, in ``dtype``).
    ``starts``: (n_windows,) index into ``rows`` of each window's first row.
    ``flight_of``: (n_windows,) index of the flight each window comes from.
    """

    rows: np.ndarray
    starts: np.ndarray
    flight_of: np.ndarray
    history: int
    future: int
    names: tuple

    @classmethod
    def from_flights(cls, flights, history: int, future: int, stride: int = 1,
                     dtype=np.float32, where: str = "dataset") -> WindowSet:
        """Windows over ``flights`` (objects with ``.rows`` (N, 17) and ``.name``).

        Flights shorter than ``history + future`` contribute no windows; if none is long enough, a
        :class:`DataError` names ``where`` and the lengths.
        """
        length = history + future
        if history < 1 or future < 0 or stride < 1:
            raise ValueError(f"history >= 1, future >= 0 and stride >= 1 required, got {history}, {future}, {stride}")
        chunks, starts, owner, offset = [], [], [], 0
        for i, f in enumerate(flights):
            r = np.asarray(f.rows)
            n = len(r) - length + 1
            chunks.append(r.astype(dtype, copy=False))
            if n > 0:
                s = np.arange(0, n, stride, dtype=np.int64) + offset
                starts.append(s)
                owner.append(np.full(len(s), i, dtype=np.int64))
            offset += len(r)
        if not starts:
            longest = max((len(f.rows) for f in flights), default=0)
            raise DataError(
                f"no flight is long enough for windows of {history} history + {future} future steps "
                f"({len(flights)} flights, longest {longest} samples)", where,
                hint="use longer flights or a shorter --history/--horizon")
        rows = np.ascontiguousarray(np.concatenate(chunks, axis=0), dtype=dtype)
        return cls(rows=rows, starts=np.concatenate(starts), flight_of=np.concatenate(owner),
                   history=history, future=future, names=tuple(f.name for f in flights))

    @property
    def length(self) -> int:
        return self.history + self.future

    def __len__(self) -> int:
        return len(self.starts)

    def __getitem__(self, i: int) -> np.ndarray:
        """Window ``i`` as a read-only view (length, 17) into :attr:`rows` (no copy)."""
        s = int(self.starts[i])
        view = self.rows[s:s + self.length]
        view.flags.writeable = False
        return view

    def batch(self, index) -> np.ndarray:
        """Gather windows ``index`` (array of window numbers) into a new (B, length, 17) array."""
        idx = self.starts[np.asarray(index)][:, None] + np.arange(self.length)
        return self.rows[idx]

    def sample(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        """A batch of uniformly drawn windows (with replacement)."""
        return self.batch(rng.integers(0, len(self), size=batch_size))

    def iter_batches(self, batch_size: int, index=None):
        """Yield consecutive batches over ``index`` (default: every window, in order)."""
        index = np.arange(len(self)) if index is None else np.asarray(index)
        for k in range(0, len(index), batch_size):
            yield self.batch(index[k:k + batch_size])
