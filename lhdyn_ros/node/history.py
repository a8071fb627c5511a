"""Recent odometry + motor samples, resampled on demand onto the model's uniform grid.

The node receives odometry at any rate (100 Hz, 200 Hz, 1 kHz bursts) with jittery stamps. The model wants
``H`` rows spaced exactly ``dt`` apart (100 Hz), the last one *at the current time*. :class:`SampleRing`
keeps the last ``capacity`` accepted samples in preallocated arrays (bounded memory whatever the input rate)
and :meth:`SampleRing.window` interpolates them at ``t_end - (H-1-i)·dt``: linear for p, v, ω and u, slerp
(:func:`lhdyn_ros.quaternion.slerp`, after sign continuity) for q. It refuses, with a reason, when the
samples do not cover the window or have a gap in it.

A sample is one odometry message already converted to the row layout of :mod:`lhdyn_ros.state`
(p world m, v world m/s, q (w,x,y,z) body->world, ω body rad/s, u rad/s: the motor speeds held at the
odometry's arrival).
"""
from __future__ import annotations

import numpy as np

from .. import quaternion as quat
from .. import state
from ..data import resample

STAMP_TOL_S = 1e-6  # s: stamps are ns, grid times are float sums of dt


class NotReady(Exception):
    """The samples cannot make a window now; ``str(exc)`` says why (shown in warnings and diagnostics)."""


class SampleRing:
    """Fixed-capacity ring of ``(t, row)`` samples with strictly increasing ``t``.

    ``push`` enforces the ordering: a stamp at or before the newest one is refused (returns a reason);
    a stamp more than ``reset_backwards_s`` before the newest one is taken as a restarted clock (a replayed
    bag, a simulator reset): the ring is cleared and the sample starts a new history.
    """

    def __init__(self, capacity: int = 1024, reset_backwards_s: float = 1.0):
        self.capacity = int(capacity)
        self.reset_backwards_s = float(reset_backwards_s)
        self.t = np.zeros(self.capacity, dtype=np.float64)
        self.rows = np.zeros((self.capacity, state.ROW_DIM), dtype=np.float64)
        self.head = 0  # index of the next write
        self.count = 0

    def clear(self) -> None:
        self.head = 0
        self.count = 0

    @property
    def newest_t(self) -> float | None:
        return float(self.t[(self.head - 1) % self.capacity]) if self.count else None

    @property
    def oldest_t(self) -> float | None:
        return float(self.t[(self.head - self.count) % self.capacity]) if self.count else None

    def push(self, t: float, row: np.ndarray) -> str | None:
        """Add one sample. Returns ``None`` when accepted, else why it was not (the ring is unchanged),
        or ``"reset"`` when a large backwards jump restarted the history with this sample."""
        last = self.newest_t
        result = None
        if last is not None and t <= last:
            if last - t > self.reset_backwards_s:
                self.clear()
                result = "reset"
            else:
                return f"stamp {t:.6f} s is not after the previous {last:.6f} s"
        self.t[self.head] = t
        self.rows[self.head] = row
        self.head = (self.head + 1) % self.capacity
        self.count = min(self.count + 1, self.capacity)
        return result

    def window(self, t_end: float, history: int, dt: float, max_gap_s: float) -> np.ndarray:
        """(H, 17) rows at ``t_end - (H-1-i)·dt``, i = 0..H-1, interpolated from the ring.

        Raises :class:`NotReady` if the ring does not reach back to the first grid time, if ``t_end`` is
        after the newest sample, or if two consecutive samples inside the window are more than ``max_gap_s``
        apart (no interpolation across dropouts).
        """
        if self.count < 2:
            raise NotReady("waiting for odometry" if self.count == 0 else "one odometry sample so far")
        grid = t_end - dt * np.arange(history - 1, -1, -1, dtype=np.float64)
        t_first = grid[0]
        # Oldest sample needed: the last one at or before t_first. Only the stamps are gathered to find it;
        # the rows are gathered for the samples from there on.
        order = (self.head - self.count + np.arange(self.count)) % self.capacity  # oldest first
        ts_all = self.t[order]
        # a stamp within STAMP_TOL_S of the first grid time counts as reaching it (t_end - 19·dt in floating
        # point lands a hair before a sample exactly 19 periods back); the interpolation clamps to that sample
        start = int(np.searchsorted(ts_all, t_first + STAMP_TOL_S, side="right")) - 1
        if start < 0:
            span = ts_all[-1] - ts_all[0]
            raise NotReady(f"history {span:.3f} s of odometry, need {(history - 1) * dt:.3f} s")
        if t_end > ts_all[-1] + STAMP_TOL_S:
            raise NotReady("forecast time is after the newest odometry")
        ts, rows = ts_all[start:], self.rows[order[start:]]
        gaps = np.diff(ts)
        if len(gaps) and gaps.max() > max_gap_s:
            raise NotReady(f"odometry gap of {gaps.max():.3f} s (limit {max_gap_s:.3f} s) in the last "
                           f"{(history - 1) * dt:.3f} s")
        k, s, _ = resample.bracket(ts, grid)  # bounds and gaps were checked above
        res = resample.lerp(rows, k, s)  # a new (H, 17) array: p, v, w, u (q overwritten below)
        q = quat.make_continuous(rows[:, state.Q])
        res[:, state.Q] = quat.slerp(q[k], q[k + 1], s)
        if res[-1, state.Q.start] < 0:  # one sign for the whole window, current attitude with w >= 0
            res[:, state.Q] *= -1.0
        return res
