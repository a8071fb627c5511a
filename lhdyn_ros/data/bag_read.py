"""Reading bags through rosbags: ROS 2 (sqlite3 or mcap directories) and ROS 1 (``.bag`` files).

Reading gives the raw, timestamped streams a flight is made of (:class:`Streams`): odometry (pose in the
world frame, twist turned into world-frame linear and body-frame angular velocity, in the project's frames)
and motor inputs (:meth:`~lhdyn_ros.data.motors.MotorInput.linear`: rad/s, or a command scaled to 0…1000).
Nothing is resampled here (see :mod:`.resample`); a message that cannot be used is either a
:class:`~lhdyn_ros.errors.DataError` naming file, topic and reason, or dropped and counted in
``Streams.repairs``. Every checksum the bag carries is verified first (:mod:`.bag_checks`).

Message types (found by type when no topic is named; where a type is on several topics, the first
default topic present wins):

- odometry, ``nav_msgs/msg/Odometry`` (also mavros' ``/mavros/local_position/odom``): REP 105, pose in
  ``header.frame_id`` (an ENU-like world), twist in ``child_frame_id`` (FLU body; ``--twist-frame world``
  otherwise); header stamp;
- odometry, ``px4_msgs/msg/VehicleOdometry`` (``/fmu/out/vehicle_odometry``): ``position`` and ``q`` in
  ``pose_frame`` NED or FRD (``q`` FRD body -> that frame), ``velocity`` in ``velocity_frame`` (NED, FRD or
  body FRD), ``angular_velocity`` body FRD, converted by :mod:`.frames`; ``timestamp_sample``;
- motors, ``std_msgs/msg/Float32MultiArray`` / ``Float64MultiArray``: 4 values in ``--motor-units``;
  receive time. ``sensor_msgs/msg/JointState``: ``velocity``, likewise; header stamp;
- motors, ``px4_msgs/msg/EscStatus``: ``esc[i].esc_rpm`` (rpm), ordered by ``actuator_function``;
  ``px4_msgs/msg/ActuatorMotors``: ``control[0..3]`` normalised 0…1, NaN = disarmed (dropped, counted);
  both stamped by ``timestamp``;
- motors, ``mavros_msgs/msg/ESCStatus`` (``/mavros/esc_status``): ``esc_status[i].rpm`` (rpm); header stamp.

**Clocks.** ROS messages are stamped on the ROS clock (header stamps; the receive time for messages
without a header). PX4 messages carry PX4 boot time in µs (``timestamp_sample``: when the estimator's
inputs were sampled; ``timestamp``: when the command was published), one clock for all of them, so when
*both* streams are PX4 messages those stamps are used; when only one is, it is put on the ROS clock by
the bag's receive time, counted, since boot time and ROS time cannot be compared.

**Definitions.** Types come from the bag where it carries its definitions (mcap bags recorded by ROS 2
Iron and later, or written by rosbags), else from Jazzy's standard types plus the px4_msgs and
mavros_msgs definitions shipped in ``lhdyn_ros/data/msgs`` (:func:`shipped_typestore`).
"""
from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .. import quaternion as quat
from ..errors import DataError, UsageError
from ..state import MOTOR_UNITS, TWIST_FRAMES
from . import frames
from .bag_checks import check_integrity
from .motors import MotorInput, outside_range

if TYPE_CHECKING:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys.store import Typestore

ODOM_TYPE = "nav_msgs/msg/Odometry"
PX4_ODOM_TYPE = "px4_msgs/msg/VehicleOdometry"
ODOM_TYPES = (ODOM_TYPE, PX4_ODOM_TYPE)
JOINT_STATE = "sensor_msgs/msg/JointState"
PX4_ESC_TYPE = "px4_msgs/msg/EscStatus"
PX4_MOTORS_TYPE = "px4_msgs/msg/ActuatorMotors"
MAVROS_ESC_TYPE = "mavros_msgs/msg/ESCStatus"
MOTOR_TYPES = ("std_msgs/msg/Float32MultiArray", "std_msgs/msg/Float64MultiArray", JOINT_STATE, PX4_ESC_TYPE,
               PX4_MOTORS_TYPE, MAVROS_ESC_TYPE)
#: the motor units a message type fixes (the others take ``--motor-units``)
TYPE_UNITS = {PX4_ESC_TYPE: "rpm", PX4_MOTORS_TYPE: "normalized", MAVROS_ESC_TYPE: "rpm"}
PX4_TYPES = (PX4_ODOM_TYPE, PX4_ESC_TYPE, PX4_MOTORS_TYPE)
DEFAULT_ODOM_TOPIC = "/odom"
DEFAULT_MOTOR_TOPIC = "/motor_speeds"
DEFAULT_ODOM_TOPICS = (DEFAULT_ODOM_TOPIC, "/fmu/out/vehicle_odometry", "/mavros/local_position/odom")
DEFAULT_MOTOR_TOPICS = (DEFAULT_MOTOR_TOPIC, "/fmu/out/esc_status", "/fmu/out/actuator_motors", "/mavros/esc_status")
N_MOTORS = 4
MSGS_DIR = Path(__file__).resolve().parent / "msgs"
_POSE_NED, _POSE_FRD, _VEL_NED, _VEL_FRD, _VEL_BODY_FRD = 1, 2, 1, 2, 3


@dataclass
class Samples:
    """Timestamped samples; ``t`` in s from ``Streams.t0_ns``. ``len()`` is the sample count."""

    t: np.ndarray

    def __len__(self) -> int:
        return len(self.t)


@dataclass
class OdomStream(Samples):
    """Odometry samples in stamp order as recorded (``t``: header stamps): ``p`` m world, ``q`` (w,x,y,z)
    body -> world as recorded (not yet renormalised), ``v_world`` m/s, ``w_body`` rad/s."""

    p: np.ndarray
    q: np.ndarray
    v_world: np.ndarray
    w_body: np.ndarray


@dataclass
class MotorStream(Samples):
    """Motor samples (``t``: receive time or stamp): ``u`` (N, 4) linear (rad/s, or 1000 × a 0…1 command)."""

    u: np.ndarray


@dataclass
class Streams:
    """Everything :func:`read_streams` (or another importer) found in one recording."""

    path: Path
    odom_topic: str
    motor_topic: str
    odom_type: str
    motor_type: str
    odom: OdomStream
    motors: MotorStream
    frame_id: str = ""
    child_frame_id: str = ""
    twist_frame: str = TWIST_FRAMES[0]
    motor_units: str = MOTOR_UNITS[0]
    storage: str = ""
    repairs: Counter = field(default_factory=Counter)
    t0_ns: int = 0  #: absolute time (ns, the odometry's clock) of t = 0: the first odometry stamp
    pwm_range: tuple | None = None  #: (pwm_min, pwm_max) µs the PWM commands were read with (pwm_us only)
    pwm_from: str = ""  #: where that range came from


def bag_kind(path) -> str:
    """``ros1`` for a ``.bag`` file, ``ros2`` for a directory with metadata.yaml; DataError otherwise."""
    path = Path(path)
    if not path.exists():
        raise DataError("no such file or directory", path, hint="check the path")
    if path.is_dir():
        if (path / "metadata.yaml").is_file():
            return "ros2"
        raise DataError("directory has no metadata.yaml, not a ROS 2 bag", path,
                        hint="pass the bag directory that `ros2 bag record` made")
    if path.suffix == ".bag":
        return "ros1"
    if path.suffix in (".mcap", ".db3"):
        raise DataError("a bare ROS 2 storage file without its bag directory", path,
                        hint="pass the directory holding this file and its metadata.yaml")
    raise DataError("not a bag (expected a ROS 2 bag directory or a ROS 1 .bag file)", path)


@lru_cache(maxsize=1)
def _shipped_types() -> dict:
    from rosbags.typesys import get_types_from_msg

    types: dict = {}
    for f in sorted(MSGS_DIR.glob("*/msg/*.msg")):
        types.update(get_types_from_msg(f.read_text(), f"{f.parent.parent.name}/msg/{f.stem}"))
    return types


def shipped_typestore() -> Typestore:
    """Jazzy's standard types plus the px4_msgs / mavros_msgs definitions in ``lhdyn_ros/data/msgs``."""
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    ts.register(_shipped_types())
    return ts


def rosbags_errors() -> tuple:
    """The exception classes rosbags raises for unreadable bags and messages."""
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as Ros1ReaderError
    from rosbags.rosbag2 import ReaderError as Ros2ReaderError
    from rosbags.serde import SerdeError

    return AnyReaderError, Ros1ReaderError, Ros2ReaderError, SerdeError


def _reason(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _damaged(what: str, exc: BaseException, path, topic: str | None = None) -> DataError:
    return DataError(f"{what}: {_reason(exc)}", path, topic,
                     hint="the bag is truncated or corrupt; re-record or re-copy it")


def _open_reader(path) -> AnyReader:
    from rosbags.highlevel import AnyReader

    bag_kind(path)
    check_integrity(path)
    reader = AnyReader([Path(path)], default_typestore=shipped_typestore())
    try:
        reader.open()
    except rosbags_errors() as exc:
        raise _damaged("cannot open bag", exc, path) from exc
    except Exception as exc:  # raised below rosbags (sqlite3, struct, zstd, ...) by a damaged file
        raise _damaged("cannot open bag, damaged file", exc, path) from exc
    return reader


def _pick_topic(path, connections, wanted, types, defaults, what, flag) -> tuple[str, str]:
    """The topic to read for ``what``: ``wanted`` if given (checked), else found by message type."""
    by_topic: dict[str, str] = {}
    for c in connections:
        by_topic.setdefault(c.topic, c.msgtype)
    listing = ", ".join(f"{t} ({m})" for t, m in sorted(by_topic.items())) or "none"
    if wanted is not None:
        if wanted not in by_topic:
            raise DataError(f"no such topic in the bag; topics: {listing}", path, wanted, hint=f"pick one with {flag}")
        if by_topic[wanted] not in types:
            raise DataError(f"wrong message type {by_topic[wanted]} for {what}, expected {' or '.join(types)}",
                            path, wanted, hint=f"pick the right topic with {flag}")
        return wanted, by_topic[wanted]
    found = sorted(t for t, m in by_topic.items() if m in types)
    if not found:
        raise DataError(f"no {what} topic ({' or '.join(types)}); topics: {listing}", path,
                        hint=f"record {what} or name the topic with {flag}")
    if len(found) > 1:
        for default in defaults:
            if default in found:
                return default, by_topic[default]
        raise DataError(f"several {what} topics: {', '.join(found)}", path, hint=f"pick one with {flag}")
    return found[0], by_topic[found[0]]


def _ns(stamp: object) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def _nav_row(msg: object) -> tuple:
    po, tw = msg.pose.pose, msg.twist.twist
    pp, oo, ll, aa = po.position, po.orientation, tw.linear, tw.angular
    return (pp.x, pp.y, pp.z, oo.w, oo.x, oo.y, oo.z, ll.x, ll.y, ll.z, aa.x, aa.y, aa.z, 0, 0)


def _px4_row(msg: object) -> tuple:
    return (*msg.position, *msg.q, *msg.velocity, *msg.angular_velocity, msg.pose_frame, msg.velocity_frame)


def _motor_values(msg: object, mtype: str) -> tuple[int | None, list]:
    """``(own stamp in ns or None, values)`` of one motor message."""
    if mtype == JOINT_STATE:
        return _ns(msg.header.stamp), list(msg.velocity)
    if mtype == PX4_ESC_TYPE:
        escs = list(msg.esc)[:max(int(msg.esc_count), 0)]
        funcs = [int(e.actuator_function) for e in escs]
        if sorted(funcs)[:N_MOTORS] == list(range(101, 101 + N_MOTORS)):
            escs = sorted(escs, key=lambda e: int(e.actuator_function))
        return int(msg.timestamp) * 1000, [float(e.esc_rpm) for e in escs]
    if mtype == PX4_MOTORS_TYPE:
        return int(msg.timestamp) * 1000, list(np.asarray(msg.control, dtype=np.float64)[:N_MOTORS])
    if mtype == MAVROS_ESC_TYPE:
        return _ns(msg.header.stamp), [float(e.rpm) for e in msg.esc_status]
    return None, list(msg.data)


def _px4_to_project(a: np.ndarray, repairs: Counter) -> tuple[np.ndarray, ...]:
    """PX4 odometry columns ``[position, q, velocity, angular_velocity, pose_frame, velocity_frame]`` ->
    ``p, q, v_world, w_body`` in the project's frames; samples of unknown frames become NaN (dropped)."""
    p, q, vel, w = a[:, 0:3], a[:, 3:7], a[:, 7:10].copy(), a[:, 10:13]
    pose_frame, vel_frame = a[:, 13], a[:, 14]
    with np.errstate(invalid="ignore", divide="ignore"):
        qn = q / np.linalg.norm(q, axis=1, keepdims=True)
    body = vel_frame == _VEL_BODY_FRD
    vel[body] = quat.rotate(qn[body], vel[body])  # body FRD -> the pose frame (NED or FRD world)
    unknown = ~np.isin(pose_frame, (_POSE_NED, _POSE_FRD)) | ~np.isin(vel_frame, (_VEL_NED, _VEL_FRD, _VEL_BODY_FRD))
    if unknown.any():
        repairs["VehicleOdometry: samples of unknown pose or velocity frame dropped"] += int(unknown.sum())
    p = frames.ned_to_enu(p)
    p[unknown] = np.nan
    return p, frames.q_frd_ned_to_flu_enu(q), frames.ned_to_enu(vel), frames.frd_to_flu(w)


def read_streams(path, odom_topic=None, motor_topic=None, twist_frame=TWIST_FRAMES[0], motor_units=MOTOR_UNITS[0],
                 progress=None, pwm_range=(1000.0, 2000.0)) -> Streams:
    """Read odometry and motor inputs of one bag into raw arrays (see the module doc for the types).

    ``twist_frame`` says how the recorder expressed a ``nav_msgs/msg/Odometry`` twist: ``body`` (REP 105,
    child frame) or ``world``; either way the result has ``v_world`` and ``w_body``. ``motor_units``: the
    units of array / JointState motors (PX4 and mavros types say their own); ``pwm_range`` (µs) maps PWM to
    0…1. ``progress`` is called with the number of messages read since the last call (for a progress bar).
    Motor messages with fewer than 4 values (or, for arrays, other than 4) are dropped and counted.
    """
    if twist_frame not in TWIST_FRAMES:
        raise UsageError(f"unknown twist frame {twist_frame!r}", "--twist-frame",
                         hint=f"use one of {', '.join(TWIST_FRAMES)}")
    if motor_units not in MOTOR_UNITS:
        raise UsageError(f"unknown motor units {motor_units!r}", "--motor-units",
                         hint=f"use one of {', '.join(MOTOR_UNITS)}")
    path = Path(path)
    reader = _open_reader(path)
    try:
        conns = list(reader.connections)
        if sum(c.msgcount for c in conns) == 0 and next(reader.messages(), None) is None:
            raise DataError("bag holds no messages", path, hint="record odometry and motor speeds into it")
        otopic, otype = _pick_topic(path, conns, odom_topic, ODOM_TYPES, DEFAULT_ODOM_TOPICS, "odometry",
                                    "--odom-topic")
        mtopic, mtype = _pick_topic(path, conns, motor_topic, MOTOR_TYPES, DEFAULT_MOTOR_TOPICS, "motor speed",
                                    "--motor-topic")
        units = TYPE_UNITS.get(mtype, motor_units)
        if motor_units not in ("rad_s", units):
            raise UsageError(f"{mtopic} ({mtype}) holds {units}, not {motor_units}", "--motor-units",
                             hint="drop --motor-units: this message type says its units")
        px4_clock = otype in PX4_TYPES and mtype in PX4_TYPES
        wanted = [c for c in conns if c.topic in (otopic, mtopic)]
        storage = _storage_of(path)
        odom_t, odom_rows, motor_t, motor_u = [], [], [], []
        frames_seen = ["", ""]
        repairs = Counter()
        deser = reader.deserialize
        pending = 0
        current = otopic
        short = "motor messages of wrong length dropped"
        try:
            for conn, log_ns, raw in reader.messages(connections=wanted):
                current = conn.topic
                msg = deser(raw, conn.msgtype)
                if conn.topic == otopic:
                    if otype == PX4_ODOM_TYPE:
                        odom_t.append(int(msg.timestamp_sample) * 1000 if px4_clock else log_ns)
                        odom_rows.append(_px4_row(msg))
                    else:
                        odom_t.append(_ns(msg.header.stamp))
                        odom_rows.append(_nav_row(msg))
                        if not frames_seen[0]:
                            frames_seen[0], frames_seen[1] = msg.header.frame_id, msg.child_frame_id
                else:
                    own, vals = _motor_values(msg, mtype)
                    exact = mtype not in TYPE_UNITS
                    if len(vals) < N_MOTORS or (exact and len(vals) != N_MOTORS):
                        repairs[short] += 1
                    else:
                        use_own = own is not None and (px4_clock or mtype not in PX4_TYPES)
                        motor_t.append(own if use_own else log_ns)
                        motor_u.append(vals[:N_MOTORS])
                if progress is not None:
                    pending += 1
                    if pending >= 2000:
                        progress(pending)
                        pending = 0
        except rosbags_errors() as exc:
            raise _damaged("cannot read message", exc, path, current) from exc
        except Exception as exc:  # raised below rosbags by a damaged file
            raise _damaged("cannot read message, damaged file", exc, path, current) from exc
        if progress is not None and pending:
            progress(pending)
        if not odom_rows and not motor_t and not repairs and next(reader.messages(), None) is None:
            raise DataError("bag holds no messages", path, hint="record odometry and motor speeds into it")
    finally:
        reader.close()
    # the index's message counts (metadata.yaml, mcap statistics) are not trusted: the data read decides
    listed = sum(c.msgcount for c in wanted)
    if listed != len(odom_rows) + len(motor_t) + repairs[short]:
        repairs["bag index: message counts disagree with the data (data used)"] += 1
    if (otype in PX4_TYPES) != (mtype in PX4_TYPES):
        repairs["PX4 messages stamped by receive time (the other stream is on the ROS clock)"] += 1

    if not odom_rows:
        raise DataError("topic holds no messages", path, otopic, hint="record odometry into the bag")
    if not motor_t:
        why = "all motor messages have the wrong length" if repairs[short] else "topic holds no messages"
        raise DataError(f"{why} (need {N_MOTORS} motor speeds)", path, mtopic,
                        hint="record the four motor speeds into the bag")
    # stamps in integer ns, made relative before going to float (float64 s since 1970 is only ~0.2 us exact)
    stamps = np.array(odom_t, dtype=np.int64)
    t0_ns = int(stamps[0])
    t = (stamps - t0_ns) * 1e-9
    a = np.asarray(odom_rows, dtype=np.float64)
    if otype == PX4_ODOM_TYPE:
        p, q, v_world, w_body = _px4_to_project(a, repairs)
        frames_seen = ["px4 NED -> ENU", "px4 FRD -> FLU"]
    else:
        p, q = a[:, 0:3], a[:, 3:7]
        lin, ang = a[:, 7:10], a[:, 10:13]
        with np.errstate(invalid="ignore", divide="ignore"):
            qn = q / np.linalg.norm(q, axis=1, keepdims=True)
        if twist_frame == "body":
            v_world, w_body = quat.rotate(qn, lin), ang
        else:
            v_world, w_body = lin, quat.rotate_inverse(qn, ang)
    u = np.asarray(motor_u, dtype=np.float64).reshape(-1, N_MOTORS)
    if mtype == PX4_MOTORS_TYPE and np.isnan(u).any():
        repairs["ActuatorMotors: disarmed (NaN) samples dropped"] += int(np.isnan(u).any(1).sum())
    mi = MotorInput(units, *pwm_range)
    clipped = outside_range(mi, u[np.isfinite(u).all(1)])
    if clipped:
        repairs["motor commands outside 0..1 clipped"] += clipped
    return Streams(path=path, odom_topic=otopic, motor_topic=mtopic, odom_type=otype, motor_type=mtype,
                   odom=OdomStream(t=t, p=p, q=q, v_world=v_world, w_body=w_body),
                   motors=MotorStream(t=(np.asarray(motor_t, dtype=np.int64) - t0_ns) * 1e-9, u=mi.linear(u)),
                   frame_id=frames_seen[0], child_frame_id=frames_seen[1],
                   twist_frame=twist_frame if otype == ODOM_TYPE else "px4 velocity_frame",
                   motor_units=units, storage=storage, repairs=repairs, t0_ns=t0_ns)


def _storage_of(path: Path) -> str:
    if path.is_file():
        return "ros1"
    files = [f.suffix for f in path.iterdir()]
    return "mcap" if ".mcap" in files else "sqlite3" if ".db3" in files else "ros2"


def read_raw(path, topics: Iterable[str] | None = None) -> Iterator[tuple[str, str, int, object]]:
    """Yield ``(topic, msgtype, log_time_ns, message)`` of every message (for replay tools and tests)."""
    reader = _open_reader(path)
    try:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        for conn, log_ns, raw in reader.messages(connections=conns):
            yield conn.topic, conn.msgtype, log_ns, reader.deserialize(raw, conn.msgtype)
    finally:
        reader.close()
