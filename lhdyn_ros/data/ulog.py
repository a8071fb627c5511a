"""PX4 ULog files (``.ulg``) as raw :class:`~lhdyn_ros.data.bagio.Streams`, read through ``pyulog``.

State, in this order of preference:

- ``vehicle_odometry`` (PX4 v1.14 and later layout: ``position``, ``q``, ``velocity``,
  ``angular_velocity``, ``pose_frame``, ``velocity_frame``) when it is logged at the needed rate;
- else ``vehicle_local_position`` (``x y z``, ``vx vy vz``, NED, with their ``*_valid`` flags) +
  ``vehicle_attitude`` (``q``, FRD -> NED) + ``vehicle_angular_velocity`` (``xyz``, FRD; in logs before it
  existed, ``vehicle_attitude``'s ``rollspeed pitchspeed yawspeed``), put onto the attitude's stamps by
  linear interpolation (a stamp inside a gap of another topic gets no sample, so the recording splits there).

Motors (``--motor-source``; ``auto`` takes the first one logged, in this order):

- ``esc_status``: ``esc[i].esc_rpm`` (ESC telemetry, rpm -> rad/s), ordered by ``actuator_function``;
- ``actuator_motors``: ``control[0..3]``, normalised thrust commands 0…1 (``normalized``); NaN is "disarmed";
- ``actuator_outputs``: ``output[0..3]``, PWM µs (``pwm_us``) of the instance whose first four outputs vary
  most, between the motors' PWM limits (the options', or the log's own PX4 parameters:
  :func:`log_pwm_range`); values below the minimum − 50 µs are the disarmed value.

Disarmed samples are dropped and counted (the recording is split there), and so are state samples while
``vehicle_land_detected`` says ``landed`` (armed on the ground before take-off and after landing: contact, not
flight). Frames are converted here, once
(:mod:`.frames`): NED -> ENU world, FRD -> FLU body, the attitude on both sides; nothing after this module
sees NED, FRD or PWM.

**Clock.** All uORB stamps are PX4 boot time in µs, one clock for every topic of the log. State topics are
stamped by ``timestamp_sample`` where the message has it (when the sensor data was sampled: the estimator
publishes later by a varying delay), else ``timestamp``; motor topics by ``timestamp`` (when the command
was sent to the ESCs, or the telemetry received). ``t0_ns`` is boot time, not wall time (a ULog's wall
clock comes only from GPS, which many indoor logs lack).

**Rates.** Every topic used must be logged at ``min_rate`` Hz or more (default half the grid's rate): the
default logging profile writes ``vehicle_local_position`` and ``actuator_outputs`` at about 10 Hz, too sparse
for a 100 Hz grid. Such a log is refused in one line naming the topic, its rate and the profile to log with.
A topic logged in several instances uses instance 0 (for ``actuator_outputs``: the varying one); counted.
``actuator_outputs`` far above ``pwm_max`` when armed (UAVCAN ESCs log raw commands up to 8191) are refused,
not clipped. A Git LFS pointer file in place of the log is named as such.
"""
from __future__ import annotations

import dataclasses
from collections import Counter
from pathlib import Path

import numpy as np

from .. import quaternion as quat
from ..errors import DataError, UsageError
from . import frames
from .bag_read import N_MOTORS, MotorStream, OdomStream, Streams
from .motors import MotorInput, outside_range

MOTOR_SOURCES = ("auto", "esc_status", "actuator_motors", "actuator_outputs")
#: the recorded units of each motor topic
SOURCE_UNITS = {"esc_status": "rpm", "actuator_motors": "normalized", "actuator_outputs": "pwm_us"}
STATE_TOPICS = ("vehicle_odometry", "vehicle_local_position", "vehicle_attitude", "vehicle_angular_velocity")
PROFILE_HINT = ("log with SDLOG_PROFILE bits 3 (system identification, 8) and 4 (high rate, 16) set, e.g. "
                "SDLOG_PROFILE=25, or lower --rate / --min-log-rate")
_FRAME_NED, _FRAME_FRD, _VEL_BODY_FRD = 1, 2, 3
LFS_POINTER = b"version https://git-lfs.github.com/spec/"
LAND_TOPIC = "vehicle_land_detected"
#: armed ``actuator_outputs`` above ``pwm_max`` + this share of the PWM span are not PWM µs (UAVCAN ESCs
#: log raw commands up to 8191): refused rather than clipped to full throttle
PWM_OVERSHOOT = 0.5


def _load(path: Path):
    from pyulog import ULog

    if not path.is_file():
        raise DataError("no such file", path, hint="check the path")
    with open(path, "rb") as fh:
        head = fh.read(len(LFS_POINTER))
    if head == LFS_POINTER:
        raise DataError("a Git LFS pointer, not the log (the repository keeps the file in LFS)", path,
                        hint="fetch the file itself: `git lfs pull` in that repository, or download it")
    try:
        return ULog(str(path), list(STATE_TOPICS) + [s for s in MOTOR_SOURCES if s != "auto"] + [LAND_TOPIC])
    except Exception as exc:  # pyulog raises bare exceptions (struct.error, IndexError, ...) on a damaged file
        text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise DataError(f"cannot read ULog: {text}", path, hint="the file is not a ULog, or is truncated") from exc


def _instances(ulog, name):
    return sorted((d for d in ulog.data_list if d.name == name), key=lambda d: d.multi_id)


def _rate(t_us) -> float:
    """Typical rate, Hz: 1 / the median spacing of the stamps."""
    if len(t_us) < 2:
        return 0.0
    dt = np.median(np.diff(np.asarray(t_us, dtype=np.float64)))
    return float(1e6 / dt) if dt > 0 else 0.0


def _stamps(d, motor: bool = False) -> np.ndarray:
    key = "timestamp" if motor or "timestamp_sample" not in d.data else "timestamp_sample"
    return np.asarray(d.data[key], dtype=np.int64)


def _cols(d, names) -> np.ndarray:
    return np.column_stack([np.asarray(d.data[n], dtype=np.float64) for n in names])


def _onto(t_src, x_src, t_base, max_gap_us):
    """Interpolate samples ``x_src`` (at ``t_src``) onto ``t_base``; NaN outside or inside a gap."""
    order = np.argsort(t_src, kind="stable")
    ts, xs = t_src[order].astype(np.float64), x_src[order]
    i = np.clip(np.searchsorted(ts, t_base, side="right") - 1, 0, len(ts) - 2)
    span = ts[i + 1] - ts[i]
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.clip((t_base - ts[i]) / span, 0.0, 1.0)
    out = xs[i] + (xs[i + 1] - xs[i]) * s[:, None]
    bad = (t_base < ts[0]) | (t_base > ts[-1]) | (span > max_gap_us) | (span <= 0)
    out[bad] = np.nan
    return out


class _Reader:
    def __init__(self, path: Path, min_rate: float, repairs: Counter):
        self.path, self.min_rate, self.repairs = path, min_rate, repairs
        self.ulog = _load(path)
        self.logged = {d.name for d in self.ulog.data_list}

    def profile(self) -> str:
        p = self.ulog.initial_parameters.get("SDLOG_PROFILE")
        return f"SDLOG_PROFILE={int(p)}" if p is not None else "SDLOG_PROFILE not in the log"

    def topic(self, name, pick=None):
        inst = _instances(self.ulog, name)
        if not inst:
            return None
        if len(inst) > 1:
            self.repairs[f"{name}: {len(inst)} instances, one used"] += 1
        return pick(inst) if pick else inst[0]

    def check_rate(self, d, t_us):
        rate = _rate(t_us)
        if rate < self.min_rate:
            raise DataError(f"logged at {rate:.1f} Hz, below the {self.min_rate:g} Hz this conversion needs "
                            f"({self.profile()})", self.path, d.name, hint=PROFILE_HINT)

    def missing(self, what: str, names) -> DataError:
        listing = ", ".join(sorted(self.logged & set(STATE_TOPICS + MOTOR_SOURCES))) or "none of them"
        return DataError(f"no {what} topic ({' or '.join(names)}); logged: {listing}", self.path,
                         hint="log it (it is in PX4's default logging profile) or use another log")


def _odometry(r: _Reader):
    """``(t_us, p, q, v_world, w_body, topic)`` in PX4's frames (NED world / FRD body) or None."""
    d = r.topic("vehicle_odometry")
    if d is None or "position[0]" not in d.data:  # absent, or the layout before PX4 v1.14
        return None
    t = _stamps(d)
    if _rate(t) < r.min_rate:
        return None  # fall back to the separate topics, which the default profile logs faster
    p = _cols(d, [f"position[{i}]" for i in range(3)])
    q = _cols(d, [f"q[{i}]" for i in range(4)])
    v = _cols(d, [f"velocity[{i}]" for i in range(3)])
    w = _cols(d, [f"angular_velocity[{i}]" for i in range(3)])
    pose_frame = np.asarray(d.data["pose_frame"])
    vel_frame = np.asarray(d.data["velocity_frame"])
    unknown = ~np.isin(pose_frame, (_FRAME_NED, _FRAME_FRD)) | ~np.isin(vel_frame, (_FRAME_NED, _FRAME_FRD,
                                                                                   _VEL_BODY_FRD))
    if unknown.any():
        r.repairs["vehicle_odometry: samples of unknown pose or velocity frame dropped"] += int(unknown.sum())
        p[unknown] = np.nan
    body = vel_frame == _VEL_BODY_FRD
    if body.any():  # body FRD velocity -> NED world with the sample's attitude
        with np.errstate(invalid="ignore"):
            qn = q / np.linalg.norm(q, axis=1, keepdims=True)
        v[body] = quat.rotate(qn[body], v[body])
    return t, p, q, v, w, "vehicle_odometry"


def _separate(r: _Reader):
    att = r.topic("vehicle_attitude")
    lpos = r.topic("vehicle_local_position")
    if lpos is None:
        raise r.missing("position", ("vehicle_odometry", "vehicle_local_position"))
    if att is None:
        raise r.missing("attitude", ("vehicle_odometry", "vehicle_attitude"))
    angv = r.topic("vehicle_angular_velocity")
    ta, tl = _stamps(att), _stamps(lpos)
    r.check_rate(lpos, tl)
    r.check_rate(att, ta)
    q = _cols(att, [f"q[{i}]" for i in range(4)])
    if angv is not None:
        tw = _stamps(angv)
        r.check_rate(angv, tw)
        w_src, tw_src = _cols(angv, [f"xyz[{i}]" for i in range(3)]), tw
    elif "rollspeed" in att.data:
        r.repairs["body rates from vehicle_attitude (no vehicle_angular_velocity)"] += 1
        w_src, tw_src = _cols(att, ["rollspeed", "pitchspeed", "yawspeed"]), ta
    else:
        raise r.missing("body rate", ("vehicle_angular_velocity",))
    pv = _cols(lpos, ["x", "y", "z", "vx", "vy", "vz"])
    valid = np.ones(len(tl), dtype=bool)
    never = []
    for flag in ("xy_valid", "z_valid", "v_xy_valid", "v_z_valid"):
        if flag in lpos.data:
            ok = np.asarray(lpos.data[flag]).astype(bool)
            valid &= ok
            if not ok.any():
                never.append(flag)
    if (~valid).any():
        r.repairs["vehicle_local_position: samples flagged invalid dropped"] += int((~valid).sum())
    tl, pv = tl[valid], pv[valid]
    if len(tl) < 2:
        why = f"{', '.join(never)} false in all {len(valid)} samples" if never else \
            f"fewer than 2 of {len(valid)} samples valid"
        raise DataError(f"no usable position: {why}", r.path, "vehicle_local_position",
                        hint="the estimator had no position fix in this log (no GPS, vision or flow?)")

    def gap(t):  # a stamp farther than 3 typical spacings from its neighbours is in a gap
        return 3.0 * float(np.median(np.diff(t))) if len(t) > 1 else np.inf

    pv_a = _onto(tl, pv, ta.astype(np.float64), gap(tl))
    w_a = _onto(tw_src, w_src, ta.astype(np.float64), gap(tw_src))
    return ta, pv_a[:, :3], q, pv_a[:, 3:], w_a, "vehicle_local_position+vehicle_attitude+" + (
        "vehicle_angular_velocity" if angv is not None else "vehicle_attitude rates")


def _landed(r: _Reader, t_us: np.ndarray) -> np.ndarray:
    """Which state stamps the land detector calls ``landed`` (its last message at or before each stamp; PX4
    publishes it on change): armed on the ground is contact, not flight, and no model of flight fits it."""
    d = r.topic(LAND_TOPIC)
    if d is None or "landed" not in d.data:
        return np.zeros(len(t_us), dtype=bool)
    tl = np.asarray(d.data["timestamp"], dtype=np.int64)
    order = np.argsort(tl, kind="stable")
    tl, landed = tl[order], np.asarray(d.data["landed"]).astype(bool)[order]
    i = np.searchsorted(tl, t_us, side="right") - 1
    return np.where(i >= 0, landed[np.clip(i, 0, None)], False)


def _varying_outputs(inst):
    return max(inst, key=lambda d: float(np.nanstd(_cols(d, [f"output[{i}]" for i in range(N_MOTORS)]))))


def _check_pwm(r: _Reader, d, armed: np.ndarray, mi: MotorInput):
    """Refuse ``actuator_outputs`` whose armed values are far above ``pwm_max``: not PWM µs (a UAVCAN or
    other digital ESC group logs its raw command range), which clipping would turn into full throttle."""
    if not len(armed):
        return
    top = float(np.percentile(armed, 99))
    if top > mi.pwm_max + PWM_OVERSHOOT * (mi.pwm_max - mi.pwm_min):
        others = ", ".join(s for s in ("esc_status", "actuator_motors") if s in r.logged) or "none logged"
        raise DataError(f"instance {d.multi_id} reaches {top:.0f} (99th percentile), far above PWM "
                        f"{mi.pwm_min:g}-{mi.pwm_max:g} µs: not PWM (UAVCAN or digital ESC outputs?)", r.path,
                        d.name, hint=f"use another --motor-source ({others}), or give this output's range "
                                     f"as --pwm-min/--pwm-max")


#: PX4 parameter groups of PWM outputs, in the order a multicopter's motors are looked for, and the names
#: of each group's own minimum / maximum (the oldest layout named the main group's PWM_MIN / PWM_MAX)
PWM_GROUPS = {"PWM_MAIN": (("PWM_MAIN_MIN", "PWM_MIN"), ("PWM_MAIN_MAX", "PWM_MAX")),
              "PWM_AUX": (("PWM_AUX_MIN",), ("PWM_AUX_MAX",))}
#: a PWM limit outside this range (µs) is not one a motor output uses (-1: unset, the group's own applies)
PWM_PLAUSIBLE = (500.0, 2500.0)
#: PX4 actuator functions of motors 1..4 (``<group>_FUNC<n>``, control allocation)
MOTOR_FUNCTIONS = tuple(101 + i for i in range(N_MOTORS))


def log_pwm_range(params: dict) -> tuple[float, float, str] | None:
    """``(pwm_min, pwm_max, which parameters)`` µs of the motors' outputs from a log's PX4 parameters, or None
    when the log does not say it unambiguously. The motors' group and channels: those whose ``<group>_FUNC<n>``
    are motors 1-4 (control allocation), else channels 1-4 of the main group, else of the aux group (older
    layouts: a multicopter's mixer drives the main outputs). A channel's limit is its ``<group>_MIN<n>`` /
    ``<group>_MAX<n>``, else (unset: -1) the group's own; the four must agree."""
    lo_ok, hi_ok = PWM_PLAUSIBLE

    def value(*keys):
        for k in keys:
            v = params.get(k)
            if v is not None and lo_ok <= float(v) <= hi_ok:
                return float(v), k
        return None

    def group_range(g, channels, why):
        (mins, maxs), used = PWM_GROUPS[g], []
        found = []
        for n in channels:
            lo, hi = value(f"{g}_MIN{n}", *mins), value(f"{g}_MAX{n}", *maxs)
            if lo is None or hi is None or not lo[0] < hi[0]:
                return None
            found.append((lo[0], hi[0]))
            used += [lo[1], hi[1]]
        if len(set(found)) != 1:
            return None
        own = list(dict.fromkeys(k for k in used if not k[-1].isdigit()))
        per = any(k[-1].isdigit() for k in used)
        named = [f"{g}_MIN<n>/{g}_MAX<n>, n = {','.join(map(str, channels))}"] if per else []
        return (*found[0], "; ".join(named + (["/".join(own)] if own else [])) + f" ({why})")

    for g in PWM_GROUPS:  # control allocation: the channels whose function is a motor
        funcs = {int(v): int(k[len(g) + 5:]) for k, v in params.items()
                 if k.startswith(f"{g}_FUNC") and k[len(g) + 5:].isdigit() and v is not None}
        if all(f in funcs for f in MOTOR_FUNCTIONS):
            return group_range(g, [funcs[f] for f in MOTOR_FUNCTIONS], "motor functions")
    for g in PWM_GROUPS:
        r = group_range(g, list(range(1, N_MOTORS + 1)), f"no motor functions in the log: the "
                        f"{g.split('_')[1].lower()} outputs")
        if r is not None:
            return r
    return None


def _motors(r: _Reader, source: str, mi: MotorInput):
    """``(t_us, u as recorded, topic, units)``."""
    order = [s for s in MOTOR_SOURCES[1:] if s in r.logged] if source == "auto" else [source]
    if source == "auto" and not order:
        raise r.missing("motor", MOTOR_SOURCES[1:])
    name = order[0]
    if name == "esc_status" and source == "auto":  # ESC telemetry without rpm (0 everywhere) is no use
        d = r.topic("esc_status")
        if not np.any(_cols(d, [f"esc[{i}].esc_rpm" for i in range(N_MOTORS)])) and len(order) > 1:
            r.repairs["esc_status holds no rpm: next motor source used"] += 1
            name = order[1]
    d = r.topic(name, _varying_outputs if name == "actuator_outputs" else None)
    if d is None:
        logged = ", ".join(s for s in MOTOR_SOURCES[1:] if s in r.logged) or "none logged"
        raise DataError("motor topic not in the log", r.path, name, hint=f"pick another --motor-source ({logged})")
    t = _stamps(d, motor=True)
    r.check_rate(d, t)
    if name == "esc_status":
        u = _cols(d, [f"esc[{i}].esc_rpm" for i in range(N_MOTORS)])
        fn = [f"esc[{i}].actuator_function" for i in range(N_MOTORS)]
        if all(f in d.data for f in fn):
            funcs = _cols(d, fn)[0]
            if sorted(funcs) == [101.0, 102.0, 103.0, 104.0]:
                u = u[:, np.argsort(funcs)]
        off = (u == 0).all(1)
    elif name == "actuator_motors":
        u = _cols(d, [f"control[{i}]" for i in range(N_MOTORS)])
        off = np.isnan(u).any(1)
        u[off] = np.nan
    else:
        u = _cols(d, [f"output[{i}]" for i in range(N_MOTORS)])
        off = (u < mi.pwm_min - 50.0).any(1)
        _check_pwm(r, d, u[~off], mi)
    if off.any():
        r.repairs[f"{name}: disarmed samples dropped"] += int(off.sum())
        u = u.copy()
        u[off] = np.nan
    return t, u, name, SOURCE_UNITS[name]


def read_ulog(path, motor_source: str = "auto", motor_input: MotorInput | None = None,
              min_rate: float = 50.0, pwm_from_log: bool = False) -> Streams:
    """Read one ULog into raw streams in the project's frames (see the module doc).

    ``motor_input`` gives ``pwm_min`` / ``pwm_max``; with ``pwm_from_log`` the log's own PX4 PWM limits
    (:func:`log_pwm_range`) replace them where the log has them (``Streams.pwm_range`` and ``pwm_from`` say
    what was used). Its ``units`` must be the source's (or ``rad_s``, the default, which means "the
    source's"). Motors come back linear (:meth:`MotorInput.linear`: rad/s, or ``COMMAND_SCALE`` × the command
    in 0…1) with ``motor_units`` set to the source's units.
    """
    if motor_source not in MOTOR_SOURCES:
        raise UsageError(f"unknown motor source {motor_source!r}", "--motor-source",
                         hint=f"use one of {', '.join(MOTOR_SOURCES)}")
    path = Path(path)
    repairs = Counter()
    r = _Reader(path, float(min_rate), repairs)
    mi = motor_input or MotorInput()
    pwm_from = "options"
    if pwm_from_log:
        logged = log_pwm_range(r.ulog.initial_parameters)
        if logged is not None:
            mi = dataclasses.replace(mi, pwm_min=logged[0], pwm_max=logged[1])
            pwm_from = f"log parameters {logged[2]}"
        else:
            pwm_from = "default (no PX4 PWM limits in the log, or groups that disagree)"
    odo = _odometry(r) or _separate(r)
    t_us, p, q, v, w, otopic = odo
    landed = _landed(r, t_us)
    if landed.any():
        repairs[f"{LAND_TOPIC}: samples on the ground (landed) dropped"] += int(landed.sum())
        p = p.copy()
        p[landed] = np.nan
    mt_us, u, mtopic, units = _motors(r, motor_source, mi)
    if mi.units not in ("rad_s", units):
        raise UsageError(f"{mtopic} holds {units}, not {mi.units}", "--motor-units",
                         hint="drop --motor-units (the ULog says its units) or pick another --motor-source")
    mi = MotorInput(units=units, pwm_min=mi.pwm_min, pwm_max=mi.pwm_max)
    clipped = outside_range(mi, u[np.isfinite(u).all(1)])
    if clipped:
        repairs[f"{mtopic}: commands outside 0..1 clipped"] += clipped
    u = mi.linear(u)
    t0_us = int(t_us[0])
    return Streams(path=path, odom_topic=otopic, motor_topic=mtopic, odom_type="px4 ulog", motor_type="px4 ulog",
                   odom=OdomStream(t=(t_us - t0_us) * 1e-6, p=frames.ned_to_enu(p),
                                   q=frames.q_frd_ned_to_flu_enu(q), v_world=frames.ned_to_enu(v),
                                   w_body=frames.frd_to_flu(w)),
                   motors=MotorStream(t=(mt_us - t0_us) * 1e-6, u=u), frame_id="px4 NED -> ENU",
                   child_frame_id="px4 FRD -> FLU", twist_frame="world", motor_units=units, storage="ulog",
                   repairs=repairs, t0_ns=t0_us * 1000,
                   pwm_range=(mi.pwm_min, mi.pwm_max) if units == "pwm_us" else None,
                   pwm_from=pwm_from if units == "pwm_us" else "")
