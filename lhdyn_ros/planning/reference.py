"""A reference trajectory for the planner: positions (m, world, z up), velocities (m/s, world) and yaw (rad)
as functions of time (s, from the start of the flight).

Three sources, one class:

- :meth:`Reference.from_csv`: a file with a header ``t,x,y,z`` and optionally ``vx,vy,vz`` and ``yaw``
  (any column order, extra columns ignored). Missing velocities are the central differences of the
  positions; missing yaw is 0.
- :meth:`Reference.builtin`: one of the simulator's trajectory families (:data:`FAMILIES`) at a mean speed,
  drawn with a seed (:func:`lhdyn_ros.data.simulate.make_trajectory`). Its exact RotorPy flat outputs stay
  available to the SE(3) controller (:meth:`Reference.flat`).
- :meth:`Reference.from_poses`: times, positions and yaws, e.g. from a ``nav_msgs/msg/Path``.

A tabular reference is interpolated linearly; before its first time it holds the first sample, after its
last it holds the last position with zero velocity. :meth:`sample` is what the planner reads;
:meth:`acceleration` (central differences of the velocity) gives the flatness attitude's thrust direction.
"""
from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from ..errors import DataError

#: built-in families: the simulator's (:data:`lhdyn_ros.data.simulate.ALL_FAMILIES`)
FAMILIES = ("circle", "lemniscate", "parabola", "minsnap", "racetrack", "oscillation", "hover", "spiral")
#: sample rate of a built-in family's table, Hz
TABLE_HZ = 200.0
#: seconds a built-in family's table runs on past its duration
MARGIN = 2.0
_REQUIRED = ("t", "x", "y", "z")
_VELOCITY = ("vx", "vy", "vz")


class Reference:
    """Positions, velocities and yaw sampled at increasing times ``t`` (N,), s; see the module doc."""

    def __init__(self, t, p, v=None, yaw=None, name: str = "reference", flat_source=None,
                 duration: float | None = None):
        t = np.asarray(t, dtype=np.float64).reshape(-1)
        p = np.asarray(p, dtype=np.float64).reshape(len(t), 3)
        if len(t) < 2:
            raise ValueError(f"{name}: a reference needs at least 2 samples, got {len(t)}")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p))):
            raise ValueError(f"{name}: reference times and positions must be finite")
        if np.any(np.diff(t) <= 0):
            raise ValueError(f"{name}: reference times must increase strictly")
        self.t, self.p, self.name = t, p, name
        self.v = _differentiate(t, p) if v is None else np.asarray(v, dtype=np.float64).reshape(len(t), 3)
        self.yaw = np.zeros(len(t)) if yaw is None else np.unwrap(np.asarray(yaw, dtype=np.float64).reshape(-1))
        self.a = _differentiate(t, self.v)
        self._flat_source = flat_source  # a RotorPy trajectory (``update(t) -> flat outputs``) or None
        self._duration = duration  # the flight's length when the table runs on past it

    # ----------------------------------------------------------------------------------------- queries
    @property
    def duration(self) -> float:
        """Seconds to fly: from the first to the last sample (a built-in family's table runs on
        :data:`MARGIN` s past it, so that a planner's horizon never sees the reference stop)."""
        return float(self.t[-1] - self.t[0]) if self._duration is None else float(self._duration)

    def sample(self, t):
        """``(p (N, 3) m world, v (N, 3) m/s world, yaw (N,) rad)`` at times ``t`` (N,) s."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        p = _interp(t, self.t, self.p)
        v = _interp(t, self.t, self.v)
        v[t > self.t[-1]] = 0.0
        return p, v, np.interp(t, self.t, self.yaw)

    def acceleration(self, t):
        """Reference acceleration (N, 3), m/s² world, at ``t`` (0 outside the table)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        a = _interp(t, self.t, self.a)
        a[(t > self.t[-1]) | (t < self.t[0])] = 0.0
        return a

    def flat(self, t: float) -> dict:
        """RotorPy flat outputs at ``t`` (what its SE(3) controller and initial state read): the built-in
        family's own, else from the table (higher derivatives 0)."""
        if self._flat_source is not None:
            return self._flat_source.update(float(t))
        p, v, yaw = self.sample([t])
        z = np.zeros(3)
        return {"x": p[0], "x_dot": v[0], "x_ddot": self.acceleration([t])[0], "x_dddot": z, "x_ddddot": z,
                "yaw": float(yaw[0]), "yaw_dot": 0.0}

    def mean_speed(self) -> float:
        return float(np.linalg.norm(self.v, axis=1).mean())

    # -------------------------------------------------------------------------------------- factories
    @classmethod
    def from_poses(cls, times, positions, yaws=None, name: str = "path") -> Reference:
        """From times (N,) s, positions (N, 3) m world and yaws (N,) rad (None: 0); velocities by
        differences. Times are shifted so the first is 0."""
        t = np.asarray(times, dtype=np.float64).reshape(-1)
        return cls(t - t[0] if len(t) else t, positions, None, yaws, name=name)

    @classmethod
    def builtin(cls, family: str, speed: float = 2.0, seed: int = 0, seconds: float = 12.0) -> Reference:
        """The simulator's family ``family`` at mean speed ``speed`` m/s, drawn with ``seed``, ``seconds`` long."""
        from ..data.simulate import make_trajectory

        if family not in FAMILIES:
            raise ValueError(f"unknown reference family {family!r} (use one of {', '.join(FAMILIES)} or a CSV file)")
        if not (speed > 0 and seconds > 0):
            raise ValueError(f"reference speed and seconds must be > 0, got {speed} and {seconds}")
        rng = np.random.default_rng([int(seed), 17])
        traj = make_trajectory(family, float(speed), rng, float(seconds))
        t = np.arange(0.0, seconds + MARGIN + 1.0 / TABLE_HZ, 1.0 / TABLE_HZ)
        flats = [traj.update(float(x)) for x in t]
        p = np.array([f["x"] for f in flats])
        v = np.array([f["x_dot"] for f in flats])
        yaw = np.array([float(f["yaw"]) for f in flats])
        return cls(t, p, v, yaw, name=f"{family}:{speed:g}", flat_source=traj, duration=float(seconds))

    @classmethod
    def from_csv(cls, path) -> Reference:
        """Read a CSV reference (module doc); :class:`~lhdyn_ros.errors.DataError` naming the file, line and
        reason for a bad one."""
        path = Path(path)
        try:
            text = path.read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise DataError(f"cannot read the reference: {exc.__class__.__name__}: {exc}", path,
                            hint="give a CSV file with a header t,x,y,z") from exc
        rows = list(csv.reader(line for line in text.splitlines() if line.strip() and not line.startswith("#")))
        if not rows:
            raise DataError("empty reference file", path, hint="write a header t,x,y,z and one row per sample")
        header = [h.strip().lower() for h in rows[0]]
        missing = [c for c in _REQUIRED if c not in header]
        if missing:
            raise DataError(f"line 1: header lacks column(s) {','.join(missing)}", path,
                            hint="the header must name t,x,y,z (optionally vx,vy,vz,yaw)")
        has_v = all(c in header for c in _VELOCITY)
        if any(c in header for c in _VELOCITY) and not has_v:
            raise DataError("line 1: give all of vx,vy,vz or none", path)
        cols = list(_REQUIRED) + (list(_VELOCITY) if has_v else []) + (["yaw"] if "yaw" in header else [])
        idx = [header.index(c) for c in cols]
        data = []
        lines = [i + 1 for i, line in enumerate(text.splitlines()) if line.strip() and not line.startswith("#")]
        for n, row in zip(lines[1:], rows[1:]):
            try:
                vals = [float(row[i]) for i in idx]
            except IndexError:
                raise DataError(f"line {n}: {len(row)} columns, the header has {len(header)}", path) from None
            except ValueError:
                raise DataError(f"line {n}: not a number in {row!r}", path) from None
            if not all(math.isfinite(x) for x in vals):
                raise DataError(f"line {n}: non-finite value", path)
            if data and vals[0] <= data[-1][0]:
                raise DataError(f"line {n}: time {vals[0]:g} s does not increase (previous {data[-1][0]:g} s)", path)
            data.append(vals)
        if len(data) < 2:
            raise DataError(f"{len(data)} sample(s); a reference needs at least 2", path)
        a = np.array(data)
        v = a[:, 4:7] if has_v else None
        yaw = a[:, cols.index("yaw")] if "yaw" in cols else None
        return cls(a[:, 0] - a[0, 0], a[:, 1:4], v, yaw, name=path.stem)

    @classmethod
    def parse(cls, spec: str, seed: int = 0, seconds: float = 12.0) -> Reference:
        """``FILE.csv`` or ``family[:speed]`` (speed in m/s, default 2) as the command line gives it."""
        if spec.endswith(".csv") or Path(spec).is_file():
            return cls.from_csv(spec)
        family, _, speed = spec.partition(":")
        try:
            value = float(speed) if speed else 2.0
        except ValueError:
            raise ValueError(f"reference {spec!r}: speed {speed!r} is not a number (family[:speed])") from None
        return cls.builtin(family, value, seed, seconds)

    def write_csv(self, path) -> None:
        """The table as a CSV file that :meth:`from_csv` reads back (t,x,y,z,vx,vy,vz,yaw)."""
        a = np.column_stack([self.t, self.p, self.v, self.yaw])
        np.savetxt(path, a, delimiter=",", header="t,x,y,z,vx,vy,vz,yaw", comments="", fmt="%.6f")


def _interp(t, ts, values):
    return np.stack([np.interp(t, ts, values[:, j]) for j in range(values.shape[1])], axis=-1)


def _differentiate(t, x):
    """Central differences of ``x`` (N, 3) over times ``t`` (one-sided at the ends)."""
    return np.gradient(x, t, axis=0)
