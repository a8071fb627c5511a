"""Raw streams -> contiguous flights on one uniform time grid.

:func:`to_flights` cleans the odometry and motor streams of one recording, puts both on the grid
``t_k = t_start + k / rate_hz`` and cuts it where either stream has a gap. Vectors are interpolated
linearly, the attitude by slerp after :func:`~lhdyn_ros.quaternion.make_continuous` (so q and -q never
average to garbage). The grid is phase-locked to the first odometry stamp, so when the odometry rate is a
multiple of ``rate_hz`` the grid falls on recorded samples.

Repairs (each counted in the returned ``Counter``, documented in docs/data.md):

- samples with non-finite values: dropped;
- quaternions with ``|1 - |q|| > 1e-6``: renormalised; with ``|1 - |q|| > 0.1``: dropped;
- quaternion sign flips (q -> -q between samples): made continuous;
- stamps equal to or before the previous kept stamp: dropped (``duplicate`` / ``backwards``);
- gaps longer than ``max_gap`` s in either stream (default: 5 x the stream's median spacing, within
  0.05..0.2 s): the recording is split there;
- pieces shorter than ``min_seconds``: dropped;
- physically implausible samples (:class:`~lhdyn_ros.data.limits.Limits`: position, speed, body rate and
  motor speed outside their range; position or velocity jumps between samples no quadrotor makes): dropped;
  a run of ``Limits.jump_run`` or more rejected jumps in a row is a discontinuity (the recording is split
  there).

A recording with nothing usable left, or a stream mostly outside the limits, raises
:class:`~lhdyn_ros.errors.DataError` naming file and topic.
"""
from __future__ import annotations

from collections import Counter

import numpy as np

from .. import quaternion as quat
from .. import state
from ..errors import DataError
from .flight import Flight
from .limits import LIMITS, QUAT_DROP_TOL, Limits

QUAT_RENORM_TOL = 1e-6
MAX_AUTO_GAP = 0.2  # s; the automatic gap threshold never exceeds this
#: a stream with more than this fraction of its samples outside the absolute limits is refused whole
IMPLAUSIBLE_STREAM = 0.5


def _absolute(checks, n, repairs, path, topic):
    """Mask of samples inside every absolute limit; ``checks``: ``(label, outside mask, worst value, hint)``.
    Outside samples are counted per check; a stream mostly outside one limit is a DataError."""
    keep = np.ones(n, dtype=bool)
    for label, outside, worst, hint in checks:
        count = int(outside.sum())
        if not count:
            continue
        if count > IMPLAUSIBLE_STREAM * n:
            raise DataError(f"implausible stream: {label} in {count} of {n} samples (worst {worst:.6g})", path,
                            topic, hint=hint)
        repairs[f"{label}: samples dropped"] += count
        keep &= ~outside
    return keep


def _jumps(t, p, v, lim: Limits, repairs):
    """Indices of odometry samples kept by the jump test and the discontinuities between them.

    Each sample is compared with the last kept one; ``jump_run`` rejections in a row mean the motion
    really jumped (an odometry reset): the first rejected sample starts a new piece. Returns
    ``(kept indices, break_after)`` where ``break_after[j]`` marks a discontinuity after kept sample j.
    """
    n = len(t)

    def ok(a, b):
        dt = t[b] - t[a]
        return (np.linalg.norm(p[b] - p[a]) <= lim.max_speed * dt + lim.position_step
                and np.linalg.norm(v[b] - v[a]) <= lim.max_accel * dt + lim.velocity_step)

    dt = np.diff(t)
    fine = ((np.linalg.norm(np.diff(p, axis=0), axis=1) <= lim.max_speed * dt + lim.position_step)
            & (np.linalg.norm(np.diff(v, axis=0), axis=1) <= lim.max_accel * dt + lim.velocity_step))
    if fine.all():
        return np.arange(n), np.zeros(n, dtype=bool)
    first = int(np.flatnonzero(~fine)[0]) + 1  # samples before this one pass against their predecessor
    kept, breaks = list(range(first)), []
    last, rejected, k = first - 1, [], first
    while k < n:
        if ok(last, k):
            kept.append(k)
            last, rejected = k, []
        else:
            rejected.append(k)
            if len(rejected) >= lim.jump_run:
                breaks.append(len(kept) - 1)
                k = rejected[0]
                kept.append(k)
                last, rejected = k, []
        k += 1
    dropped = n - len(kept)
    if dropped:
        repairs["odometry: position or velocity jumps dropped"] += dropped
    if breaks:
        repairs["odometry: discontinuities (recording split)"] += len(breaks)
    brk = np.zeros(len(kept), dtype=bool)
    brk[breaks] = True
    return np.asarray(kept, dtype=np.int64), brk


def _monotone(t, repairs, label):
    """Index of samples kept so that stamps strictly increase (first of equal/backward stamps wins)."""
    if len(t) == 0:
        return np.zeros(0, dtype=np.int64)
    run_max = np.maximum.accumulate(t)
    prev_max = np.concatenate([[-np.inf], run_max[:-1]])
    dup = t == prev_max
    back = t < prev_max
    if dup.any():
        repairs[f"{label}: duplicate stamps dropped"] += int(dup.sum())
    if back.any():
        repairs[f"{label}: backwards stamps dropped"] += int(back.sum())
    return np.flatnonzero(~(dup | back))


def _clean_odom(odom, repairs, path, topic, lim: Limits = LIMITS):
    t, p, q, v, w = odom.t, odom.p, odom.q, odom.v_world, odom.w_body
    finite_q = np.isfinite(q).all(1)
    norm = np.linalg.norm(np.where(finite_q[:, None], q, 0.0), axis=1)
    off = np.abs(norm - 1.0)
    bad_q = finite_q & (off > QUAT_DROP_TOL)  # (v_world of such a sample is garbage too)
    finite = np.isfinite(t) & np.isfinite(p).all(1) & finite_q & np.isfinite(v).all(1) & np.isfinite(w).all(1)
    nonfinite = ~finite & ~bad_q
    if nonfinite.any():
        repairs["odometry: non-finite samples dropped"] += int(nonfinite.sum())
    if bad_q.any():
        repairs["odometry: non-unit quaternions dropped"] += int(bad_q.sum())
    keep = finite & ~bad_q
    renorm = keep & (off > QUAT_RENORM_TOL)
    if renorm.any():
        repairs["odometry: quaternions renormalised"] += int(renorm.sum())
    idx = np.flatnonzero(keep)
    pi, vi, wi = p[idx], v[idx], w[idx]
    speed, rate, reach = (np.linalg.norm(vi, axis=1), np.linalg.norm(wi, axis=1),
                          np.abs(pi).max(1) if len(idx) else np.zeros(0))
    checks = [
        (f"odometry: position beyond {lim.max_position:g} m", reach > lim.max_position,
         reach.max(initial=0.0), "is the odometry in a local frame? or raise --max-position"),
        (f"odometry: speed above {lim.max_speed:g} m/s", speed > lim.max_speed, speed.max(initial=0.0),
         "check --twist-frame, or raise --max-speed"),
        (f"odometry: body rate above {lim.max_body_rate:g} rad/s", rate > lim.max_body_rate,
         rate.max(initial=0.0), "check --twist-frame (body rates in rad/s), or raise --max-body-rate"),
    ]
    idx = idx[_absolute(checks, len(idx), repairs, path, topic)]
    idx = idx[_monotone(t[idx], repairs, "odometry")]
    if len(idx) < 2:
        raise DataError(f"fewer than 2 usable odometry samples ({len(odom)} recorded)", path, topic,
                        hint="the odometry is empty, non-finite, implausible or has no increasing stamps")
    kept, brk = _jumps(t[idx], p[idx], v[idx], lim, repairs)
    idx = idx[kept]
    if len(idx) < 2:
        raise DataError(f"fewer than 2 usable odometry samples ({len(odom)} recorded)", path, topic,
                        hint="the odometry jumps between every pair of samples")
    qk = quat.normalize(q[idx])
    dots = np.einsum("ij,ij->i", qk[1:], qk[:-1])
    if (dots < 0).any():
        repairs["odometry: quaternion sign flips made continuous"] += int((dots < 0).sum())
    qk = quat.make_continuous(qk)
    if qk[0, 0] < 0:
        qk = -qk
    return t[idx], p[idx], qk, v[idx], w[idx], brk


def _clean_motors(motors, repairs, path, topic, lim: Limits = LIMITS):
    t, u = motors.t, motors.u
    finite = np.isfinite(t) & np.isfinite(u).all(1)
    if (~finite).any():
        repairs["motors: non-finite samples dropped"] += int((~finite).sum())
    idx = np.flatnonzero(finite)
    ui = u[idx]
    outside = ((ui < lim.min_motor_speed) | (ui > lim.max_motor_speed)).any(1)
    worst = ui[np.unravel_index(np.argmax(np.abs(ui - np.clip(ui, lim.min_motor_speed, lim.max_motor_speed))),
                                ui.shape)] if outside.any() else 0.0
    checks = [(f"motors: speed outside {lim.min_motor_speed:g}..{lim.max_motor_speed:g} rad/s", outside,
               float(worst), "recorded in rpm? use --motor-units rpm, or set --min/--max-motor-speed")]
    idx = idx[_absolute(checks, len(idx), repairs, path, topic)]
    idx = idx[_monotone(t[idx], repairs, "motors")]
    if len(idx) < 2:
        raise DataError(f"fewer than 2 usable motor samples ({len(motors)} recorded)", path, topic,
                        hint="the motor speeds are empty, non-finite or have no increasing stamps")
    return t[idx], u[idx]


def bracket(ts, grid, max_gap=np.inf):
    """Left sample index, weight in [0, 1] and validity (inside, spacing <= max_gap) of each grid time.

    ``ts``: increasing sample times (>= 2), ``grid``: query times. Shared with the node's online resampling.
    """
    i = np.searchsorted(ts, grid, side="right") - 1
    inside = (i >= 0) & (i < len(ts) - 1) | ((i == len(ts) - 1) & (grid == ts[-1]))
    i = np.clip(i, 0, len(ts) - 2)
    span = ts[i + 1] - ts[i]
    s = np.clip((grid - ts[i]) / span, 0.0, 1.0)
    valid = inside & (span <= max_gap)
    return i, s, valid


def lerp(x, i, s):
    """Linear interpolation of samples ``x`` between ``x[i]`` and ``x[i + 1]`` with weights ``s``."""
    return x[i] + (x[i + 1] - x[i]) * s[:, None]


def _runs(mask):
    """(start, stop) of each run of True in ``mask``."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def _split_at_changes(label, a, b):
    """(start, stop) pieces of ``[a, b)`` where ``label`` is constant."""
    cuts = a + 1 + np.flatnonzero(label[a + 1:b] != label[a:b - 1])
    edges = [a, *cuts.tolist(), b]
    return list(zip(edges[:-1], edges[1:]))


def to_flights(streams, rate_hz: float = state.RATE_HZ, name: str | None = None, split: str = "train",
               max_gap: float | None = None, min_seconds: float = 1.0, meta: dict | None = None,
               limits: Limits = LIMITS):
    """Resample one recording's :class:`~lhdyn_ros.data.bagio.Streams` into contiguous :class:`Flight` s.

    Flight times ``t`` are seconds since ``streams.t0_ns`` (the first odometry stamp, saved as ``t0_ns`` in
    each flight's metadata), so pieces of one recording share one clock.
    Returns ``(flights, repairs)``; flights are named ``name`` (``name_partK`` when split at gaps).
    ``max_gap`` (s) defaults to ``max(0.05, 5 x the median sample spacing)`` of each stream, at most 0.2 s.
    ``limits``: the plausibility limits (:class:`Limits`).
    """
    path = getattr(streams, "path", None)
    repairs = Counter(getattr(streams, "repairs", {}) or {})
    name = name or (path.stem if path is not None else "flight")
    ot, op, oq, ov, ow, obreak = _clean_odom(streams.odom, repairs, path, streams.odom_topic, limits)
    mt, mu = _clean_motors(streams.motors, repairs, path, streams.motor_topic, limits)
    dt = 1.0 / rate_hz

    def gap_of(ts):
        if max_gap is not None:
            return max_gap
        return min(max(0.05, 5.0 * float(np.median(np.diff(ts)))), MAX_AUTO_GAP)

    start, stop = max(ot[0], mt[0]), min(ot[-1], mt[-1])
    if stop - start < dt:
        raise DataError(f"odometry ({ot[0]:.3f}..{ot[-1]:.3f} s) and motor speeds ({mt[0]:.3f}..{mt[-1]:.3f} s) "
                        "do not overlap in time", path, f"{streams.odom_topic}, {streams.motor_topic}",
                        hint="record both topics in the same session")
    k0 = np.ceil((start - ot[0]) * rate_hz - 1e-6)
    n = int(np.floor((stop - ot[0]) * rate_hz + 1e-6) - k0) + 1
    grid = ot[0] + (k0 + np.arange(n)) * dt
    oi, os_, ovalid = bracket(ot, grid, gap_of(ot))
    mi, ms, mvalid = bracket(mt, grid, gap_of(mt))
    # a grid time between two odometry samples with a discontinuity between them is invalid, and grid
    # times on either side of one belong to different pieces
    segment = np.concatenate([[0], np.cumsum(obreak[:-1])])[oi] + (obreak[oi] & (os_ >= 1.0))
    valid = ovalid & mvalid & ~(obreak[oi] & (os_ > 0.0) & (os_ < 1.0))
    gap_runs = _runs(valid)
    if len(gap_runs) > 1:
        repairs["recordings split at gaps"] += len(gap_runs) - 1
    runs = [r for a, b in gap_runs for r in _split_at_changes(segment, a, b)]
    min_len = max(2, int(round(min_seconds * rate_hz)))
    flights = []
    t0_ns = int(getattr(streams, "t0_ns", 0) or 0)
    for k, (a, b) in enumerate(runs):
        if b - a < min_len:
            repairs["pieces shorter than min_seconds dropped"] += 1
            continue
        sl = slice(a, b)
        i, s = oi[sl], os_[sl]
        q = quat.make_continuous(quat.slerp(oq[i], oq[i + 1], s))
        part = f"{name}_part{k + 1}" if len(runs) > 1 else name
        m = dict(meta or {})
        m.update({"t0_ns": t0_ns, "source": str(path) if path is not None else None,
                  "odom_topic": streams.odom_topic, "motor_topic": streams.motor_topic})
        flights.append(Flight.from_arrays(part, grid[sl], lerp(op, i, s), lerp(ov, i, s), q,
                                          lerp(ow, i, s), lerp(mu, mi[sl], ms[sl]), split=split, meta=m))
    if not flights:
        raise DataError(f"no piece of at least {min_seconds:g} s without gaps", path,
                        f"{streams.odom_topic}, {streams.motor_topic}",
                        hint="the recording is too short or too gappy; lower --min-seconds or --max-gap")
    return flights, repairs
