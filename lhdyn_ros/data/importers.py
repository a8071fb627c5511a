"""The paper's CSV logs as raw :class:`~lhdyn_ros.data.bagio.Streams`, ready for :func:`.resample.to_flights`.

- **NeuroBEM** (400 Hz): columns ``t``, ``vel x/y/z`` (world, m/s), ``quat w/x/y/z`` (body -> world),
  ``ang vel x/y/z`` (body, rad/s), ``mot 1..4`` (motor speeds); optional ``pos x/y/z`` (m).
- **PI-TCN**: columns ``t``, ``v_x/v_y/v_z``, ``q_w/q_x/q_y/q_z``, ``w_x/w_y/w_z``, ``u_0..u_3``; optional
  ``p_x/p_y/p_z``.

``t`` is in seconds. Velocities are world-frame (as both datasets store them), motor speeds rad/s
(``motor_units="rpm"`` converts). Without position columns the position
is the integral of the velocity from 0 (trapezoidal), noted in ``repairs``. Extra columns are ignored.
"""
from __future__ import annotations

import csv
from collections import Counter
from pathlib import Path

import numpy as np

from .. import files
from ..errors import DataError
from ..state import MOTOR_UNITS, RPM_TO_RAD_S
from .bag_read import MotorStream, OdomStream, Streams

FORMATS = {
    "neurobem": {
        "t": ["t"], "p": ["pos x", "pos y", "pos z"], "v": ["vel x", "vel y", "vel z"],
        "q": ["quat w", "quat x", "quat y", "quat z"], "w": ["ang vel x", "ang vel y", "ang vel z"],
        "u": ["mot 1", "mot 2", "mot 3", "mot 4"],
    },
    "pitcn": {
        "t": ["t"], "p": ["p_x", "p_y", "p_z"], "v": ["v_x", "v_y", "v_z"],
        "q": ["q_w", "q_x", "q_y", "q_z"], "w": ["w_x", "w_y", "w_z"], "u": ["u_0", "u_1", "u_2", "u_3"],
    },
}
REQUIRED = ("t", "v", "q", "w", "u")


def detect_format(header) -> str | None:
    cols = {h.strip() for h in header}
    for name, spec in FORMATS.items():
        if all(c in cols for k in REQUIRED for c in spec[k]):
            return name
    return None


def read_csv(path, fmt: str = "auto", motor_units: str = MOTOR_UNITS[0]) -> Streams:
    """Read a NeuroBEM or PI-TCN CSV file into raw streams (``fmt``: ``auto``, ``neurobem``, ``pitcn``)."""
    path = Path(path)
    try:
        with path.open(newline="") as fh:
            rows = list(csv.reader(fh))
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"cannot read CSV: {exc}", path) from exc
    if not rows:
        raise DataError("CSV file is empty", path, hint="expected a header line and samples")
    header = [h.strip() for h in rows[0]]
    name = detect_format(header) if fmt == "auto" else fmt
    if name not in FORMATS:
        want = "; ".join(f"{k}: {', '.join(c for kk in REQUIRED for c in v[kk])}" for k, v in FORMATS.items())
        raise DataError("unknown CSV columns, neither NeuroBEM nor PI-TCN", path, hint=f"expected {want}")
    spec = FORMATS[name]
    missing = [c for k in REQUIRED for c in spec[k] if c not in header]
    if missing:
        raise DataError(f"missing {name} columns: {', '.join(missing)}", path)
    col = {h: i for i, h in enumerate(header)}
    body = [r for r in rows[1:] if r and any(x.strip() for x in r)]
    if not body:
        raise DataError("CSV file has a header but no samples", path)
    try:
        a = np.array([[float(r[col[c]]) if col[c] < len(r) and r[col[c]].strip() else np.nan
                       for c in header] for r in body], dtype=np.float64)
    except ValueError as exc:
        raise DataError(f"non-numeric value: {exc}", path) from exc

    def cols(key):
        return a[:, [col[c] for c in spec[key]]]

    repairs = Counter()
    t, v, q, w, u = a[:, col["t"]], cols("v"), cols("q"), cols("w"), cols("u")
    if all(c in col for c in spec["p"]):
        p = cols("p")
    else:
        dt = np.diff(t, prepend=t[0])[:, None]
        p = np.cumsum(0.5 * (v + np.vstack([v[:1], v[:-1]])) * dt, axis=0)
        repairs["position integrated from velocity (no position columns)"] += 1
    if motor_units == "rpm":
        u = u * RPM_TO_RAD_S
    t0 = float(t[np.isfinite(t)][0]) if np.isfinite(t).any() else 0.0
    t = t - t0  # like bags: t from the first sample, the offset kept in t0_ns
    return Streams(t0_ns=int(round(t0 * 1e9)), path=path, odom_topic=f"{name} csv", motor_topic=f"{name} csv",
                   odom_type=f"{name} csv",
                   motor_type=f"{name} csv", odom=OdomStream(t=t, p=p, q=q, v_world=v, w_body=w),
                   motors=MotorStream(t=t.copy(), u=u), twist_frame="world", motor_units=motor_units,
                   storage=f"csv/{name}", repairs=repairs)


def write_csv(path, fmt: str, t, p, v, q, w, u, with_position: bool = True):
    """Write a CSV file in ``fmt`` layout (for fixtures and round trips); v world, q (w,x,y,z), u rad/s."""
    spec = FORMATS[fmt]
    header = list(spec["t"]) + (list(spec["p"]) if with_position else []) + spec["v"] + spec["q"] + spec["w"] \
        + spec["u"]
    parts = [np.reshape(t, (-1, 1))] + ([p] if with_position else []) + [v, q, w, u]
    data = np.hstack([np.asarray(x, dtype=np.float64) for x in parts])

    def write(tmp: Path) -> None:
        with tmp.open("w", newline="") as fh:
            wr = csv.writer(fh)
            wr.writerow(header)
            for row in data:
                wr.writerow([repr(float(x)) for x in row])

    files.write_atomic(path, write)
