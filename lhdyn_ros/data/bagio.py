"""Bags in and out, through rosbags: ROS 2 (sqlite3 or mcap directories) and ROS 1 (``.bag`` files).

Reading gives the raw, timestamped streams a flight is made of (:class:`Streams`): odometry (pose in the
world frame, twist turned into world-frame linear and body-frame angular velocity) and motor speeds in
rad/s. Nothing is resampled here (see :mod:`.resample`); a message that cannot be used is either a
:class:`~lhdyn_ros.errors.DataError` naming file, topic and reason, or dropped and counted in
``Streams.repairs``.

Writing is for the simulator and the tests: :class:`BagWriter` takes typed messages made by
:func:`odometry`, :func:`motor_array` and :func:`joint_state` and stores them in any of the three formats.

Conventions (REP 105): ``nav_msgs/msg/Odometry`` with ``header.frame_id`` the world frame and
``child_frame_id`` the body frame, pose in the world frame, twist in the body (child) frame. Motor speeds
as ``std_msgs/msg/Float32MultiArray`` (no header: stamped by the bag's receive time) or
``sensor_msgs/msg/JointState`` (``velocity``, header stamp).
"""
from __future__ import annotations

import mmap
import os
import struct
import zlib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import quaternion as quat
from ..errors import DataError, UsageError
from ..state import MOTOR_UNITS, RPM_TO_RAD_S, TWIST_FRAMES
from ..files import file_sha256

ODOM_TYPE = "nav_msgs/msg/Odometry"
MOTOR_TYPES = ("std_msgs/msg/Float32MultiArray", "std_msgs/msg/Float64MultiArray", "sensor_msgs/msg/JointState")
JOINT_STATE = "sensor_msgs/msg/JointState"
DEFAULT_ODOM_TOPIC = "/odom"
DEFAULT_MOTOR_TOPIC = "/motor_speeds"
STORAGES = ("mcap", "sqlite3", "ros1")
N_MOTORS = 4


# --------------------------------------------------------------------------------------------- reading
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
    """Motor speed samples (``t``: receive time or header stamp): ``u`` (N, 4) rad/s."""

    u: np.ndarray


@dataclass
class Streams:
    """Everything :func:`read_streams` found in one bag."""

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
    t0_ns: int = 0  #: absolute time (bag clock, ns) of t = 0: the first odometry stamp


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


# ----------------------------------------------------------------------------------------- integrity
# mcap carries its own CRC-32s (chunks, data section, summary). sqlite3 and ROS 1 bags have no checksums, so
# BagWriter puts a SHA-256 of each storage file beside it (``FILE.sha256``, sha256sum format).
MCAP_MAGIC = b"\x89MCAP0\r\n"
_OP_FOOTER, _OP_CHUNK, _OP_DATA_END = 0x02, 0x06, 0x0F
DIGEST_SUFFIX = ".sha256"


def _storage_files(path: Path) -> list[Path]:
    """The files holding a bag's messages: the ``.bag`` itself, or the ``.mcap`` / ``.db3`` in a bag directory."""
    if path.is_file():
        return [path]
    return sorted(f for f in path.iterdir() if f.suffix in (".mcap", ".db3") and f.is_file())


def _mcap_records(buf, start: int, stop: int):
    """``(opcode, record offset, body offset, body length)`` of the records in ``buf[start:stop]``."""
    pos = start
    while pos < stop:
        if pos + 9 > stop:
            raise ValueError(f"record header at byte {pos} runs past the data")
        op = buf[pos]
        (n,) = struct.unpack_from("<Q", buf, pos + 1)
        if pos + 9 + n > stop:
            raise ValueError(f"record at byte {pos} runs past the data")
        yield op, pos, pos + 9, n
        pos += 9 + n


def _mcap_layout(buf):
    """Offsets of the data section end (the DataEnd record), the footer and the summary start."""
    if len(buf) < 8 + 29 + 8 or bytes(buf[:8]) != MCAP_MAGIC or bytes(buf[-8:]) != MCAP_MAGIC:
        raise ValueError("no mcap magic at both ends")
    footer = len(buf) - 8 - 29
    if buf[footer] != _OP_FOOTER or struct.unpack_from("<Q", buf, footer + 1)[0] != 20:
        raise ValueError("no mcap footer")
    summary_start = struct.unpack_from("<Q", buf, footer + 9)[0]
    data_stop = summary_start or footer
    if not 8 <= data_stop <= footer:
        raise ValueError("summary offset outside the file")
    data_end = None
    for op, rec, body, n in _mcap_records(buf, 8, data_stop):
        if op == _OP_DATA_END:
            data_end = rec
    if data_end is None:
        raise ValueError("no DataEnd record")
    return data_end, footer, summary_start


def _chunk_crc_offset(buf, body: int, n: int):
    """Offset of a chunk's CRC field and its uncompressed records (``None`` when compressed)."""
    crc_at = body + 24
    (clen,) = struct.unpack_from("<I", buf, crc_at + 4)
    rec_len_at = crc_at + 8 + clen
    (rlen,) = struct.unpack_from("<Q", buf, rec_len_at)
    if rec_len_at + 8 + rlen > body + n:
        raise ValueError("chunk records run past the chunk")
    compressed = clen != 0
    return crc_at, (None if compressed else (rec_len_at + 8, rec_len_at + 8 + rlen))


def seal_mcap(path) -> None:
    """Fill in the CRC-32s of an mcap file written without them: every uncompressed chunk, the data
    section (DataEnd) and the summary (Footer), so any flipped byte is found when the file is read."""
    path = Path(path)
    buf = bytearray(path.read_bytes())
    data_end, footer, summary_start = _mcap_layout(buf)
    for op, rec, body, n in _mcap_records(buf, 8, data_end):
        if op == _OP_CHUNK:
            crc_at, records = _chunk_crc_offset(buf, body, n)
            if records is not None:
                struct.pack_into("<I", buf, crc_at, zlib.crc32(buf[records[0]:records[1]]))
    struct.pack_into("<I", buf, data_end + 9, zlib.crc32(buf[:data_end]))
    if summary_start:
        struct.pack_into("<I", buf, footer + 25, zlib.crc32(buf[summary_start:footer + 25]))
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(buf)
    os.replace(tmp, path)


def check_mcap(path) -> None:
    """Verify every CRC-32 an mcap file carries (a zero CRC means "not computed"); DataError naming the file."""
    path = Path(path)
    with open(path, "rb") as fh:
        if os.fstat(fh.fileno()).st_size == 0:
            raise DataError("empty mcap file", path, hint="the file is truncated; re-record or re-copy it")
        with mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as mm:
            buf = memoryview(mm)
            try:
                _check_mcap_buffer(buf, path)
            finally:
                buf.release()


def _check_mcap_buffer(buf, path):
    try:
        data_end, footer, summary_start = _mcap_layout(buf)
        checks = []  # (what, stored, computed), the most specific first
        for op, rec, body, n in _mcap_records(buf, 8, data_end):
            if op == _OP_CHUNK:
                crc_at, records = _chunk_crc_offset(buf, body, n)
                (crc,) = struct.unpack_from("<I", buf, crc_at)
                if crc and records is not None:
                    checks.append((f"chunk at byte {rec}", crc, zlib.crc32(buf[records[0]:records[1]])))
        (data_crc,) = struct.unpack_from("<I", buf, data_end + 9)
        if data_crc:
            checks.append(("data section", data_crc, zlib.crc32(buf[:data_end])))
        (summary_crc,) = struct.unpack_from("<I", buf, footer + 25)
        if summary_start and summary_crc:
            checks.append(("summary", summary_crc, zlib.crc32(buf[summary_start:footer + 25])))
    except (ValueError, struct.error) as exc:
        raise DataError(f"corrupt mcap structure ({exc})", path,
                        hint="the file is truncated or corrupt; re-record or re-copy it") from None
    for what, stored, actual in checks:
        if stored != actual:
            raise DataError(f"CRC mismatch in the {what} (stored {stored:08x}, data {actual:08x})", path,
                            hint="the file is truncated or corrupt; re-record or re-copy it")


def write_digest(path) -> Path:
    """Write ``PATH.sha256`` (sha256sum format) for a storage file; returns the digest file."""
    path = Path(path)
    out = path.with_name(path.name + DIGEST_SUFFIX)
    out.write_text(f"{file_sha256(path)}  {path.name}\n")
    return out


def check_digest(path) -> None:
    """Compare a storage file with its ``PATH.sha256`` when there is one; DataError naming the file."""
    path = Path(path)
    side = path.with_name(path.name + DIGEST_SUFFIX)
    if not side.is_file():
        return
    try:
        stored = side.read_text(errors="replace").split()[0].lower()
    except (OSError, IndexError):
        stored = ""
    if len(stored) != 64 or stored != file_sha256(path):
        raise DataError(f"content does not match its checksum file {side.name}", path,
                        hint=f"the file is truncated or corrupt; re-record or re-copy it, or delete {side.name} "
                             "if the change is intended")


def check_integrity(path) -> None:
    """Every checksum a bag carries, verified before it is read: mcap CRCs and ``.sha256`` files."""
    for f in _storage_files(Path(path)):
        check_digest(f)
        if f.suffix == ".mcap":
            check_mcap(f)


def _open_reader(path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    bag_kind(path)
    check_integrity(path)
    reader = AnyReader([Path(path)], default_typestore=get_typestore(Stores.ROS2_JAZZY))
    try:
        reader.open()
    except rosbags_errors() as exc:
        raise _damaged("cannot open bag", exc, path) from exc
    except Exception as exc:  # raised below rosbags (sqlite3, struct, zstd, ...) by a damaged file
        raise _damaged("cannot open bag, damaged file", exc, path) from exc
    return reader


def rosbags_errors() -> tuple:
    """The exception classes rosbags raises for unreadable bags and messages."""
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as Ros1ReaderError
    from rosbags.rosbag2 import ReaderError as Ros2ReaderError
    from rosbags.serde import SerdeError

    return AnyReaderError, Ros1ReaderError, Ros2ReaderError, SerdeError


def _damaged(what: str, exc: BaseException, path, topic: str | None = None) -> DataError:
    return DataError(f"{what}: {_reason(exc)}", path, topic,
                     hint="the bag is truncated or corrupt; re-record or re-copy it")


def _reason(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _pick_topic(path, connections, wanted, types, default, what, flag):
    """The topic to read for ``what``: ``wanted`` if given (checked), else found by message type."""
    by_topic = {}
    for c in connections:
        by_topic.setdefault(c.topic, c.msgtype)
    if wanted is not None:
        if wanted not in by_topic:
            listing = ", ".join(f"{t} ({m})" for t, m in sorted(by_topic.items())) or "none"
            raise DataError(f"no such topic in the bag; topics: {listing}", path, wanted,
                            hint=f"pick one with {flag}")
        if by_topic[wanted] not in types:
            raise DataError(f"wrong message type {by_topic[wanted]} for {what}, expected {' or '.join(types)}",
                            path, wanted, hint=f"pick the right topic with {flag}")
        return wanted, by_topic[wanted]
    found = sorted(t for t, m in by_topic.items() if m in types)
    if not found:
        listing = ", ".join(f"{t} ({m})" for t, m in sorted(by_topic.items())) or "none"
        raise DataError(f"no {what} topic ({' or '.join(types)}); topics: {listing}", path,
                        hint=f"record {what} or name the topic with {flag}")
    if len(found) > 1:
        if default in found:
            return default, by_topic[default]
        raise DataError(f"several {what} topics: {', '.join(found)}", path, hint=f"pick one with {flag}")
    return found[0], by_topic[found[0]]


def read_streams(path, odom_topic=None, motor_topic=None, twist_frame=TWIST_FRAMES[0], motor_units=MOTOR_UNITS[0],
                 progress=None) -> Streams:
    """Read odometry and motor speeds of one bag into raw arrays.

    ``twist_frame`` says how the recorder expressed the odometry twist: ``body`` (REP 105, child frame) or
    ``world``; either way the result has ``v_world`` and ``w_body``. ``motor_units``: ``rad_s`` or ``rpm``.
    ``progress`` is called with the number of messages read since the last call (for a progress bar).
    Motor messages with other than 4 values are dropped and counted in ``repairs``.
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
        otopic, otype = _pick_topic(path, conns, odom_topic, (ODOM_TYPE,), DEFAULT_ODOM_TOPIC,
                                    "odometry", "--odom-topic")
        mtopic, mtype = _pick_topic(path, conns, motor_topic, MOTOR_TYPES, DEFAULT_MOTOR_TOPIC,
                                    "motor speed", "--motor-topic")
        wanted = [c for c in conns if c.topic in (otopic, mtopic)]
        storage = _storage_of(path)
        odom_rows, motor_t, motor_u = [], [], []
        frames = ["", ""]
        repairs = Counter()
        deser = reader.deserialize
        pending = 0
        current = otopic
        try:
            for conn, log_ns, raw in reader.messages(connections=wanted):
                current = conn.topic
                msg = deser(raw, conn.msgtype)
                if conn.topic == otopic:
                    st = msg.header.stamp
                    po = msg.pose.pose
                    tw = msg.twist.twist
                    pp, oo, ll, aa = po.position, po.orientation, tw.linear, tw.angular
                    odom_rows.append((st.sec * 1_000_000_000 + st.nanosec, pp.x, pp.y, pp.z, oo.w, oo.x, oo.y, oo.z,
                                      ll.x, ll.y, ll.z, aa.x, aa.y, aa.z))
                    if not frames[0]:
                        frames[0], frames[1] = msg.header.frame_id, msg.child_frame_id
                else:
                    if mtype == JOINT_STATE:
                        st = msg.header.stamp
                        t = st.sec * 1_000_000_000 + st.nanosec
                        vals = msg.velocity
                    else:
                        t = log_ns
                        vals = msg.data
                    if len(vals) != N_MOTORS:
                        repairs["motor messages of wrong length dropped"] += 1
                    else:
                        motor_t.append(t)
                        motor_u.append(vals)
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
    if listed != len(odom_rows) + len(motor_t) + repairs["motor messages of wrong length dropped"]:
        repairs["bag index: message counts disagree with the data (data used)"] += 1

    if not odom_rows:
        raise DataError("topic holds no messages", path, otopic, hint="record odometry into the bag")
    if not motor_t:
        why = "all motor messages have the wrong length" if repairs else "topic holds no messages"
        raise DataError(f"{why} (need {N_MOTORS} motor speeds)", path, mtopic,
                        hint="record the four motor speeds into the bag")
    # stamps in integer ns, made relative before going to float (float64 s since 1970 is only ~0.2 us exact)
    stamps = np.array([r[0] for r in odom_rows], dtype=np.int64)
    t0_ns = int(stamps[0])
    t = (stamps - t0_ns) * 1e-9
    a = np.asarray([r[1:] for r in odom_rows], dtype=np.float64)
    p, q = a[:, 0:3], a[:, 3:7]
    lin, ang = a[:, 7:10], a[:, 10:13]
    with np.errstate(invalid="ignore", divide="ignore"):
        qn = q / np.linalg.norm(q, axis=1, keepdims=True)
    if twist_frame == "body":
        v_world, w_body = quat.rotate(qn, lin), ang
    else:
        v_world, w_body = lin, quat.rotate_inverse(qn, ang)
    u = np.asarray(motor_u, dtype=np.float64).reshape(-1, N_MOTORS)
    if motor_units == "rpm":
        u = u * RPM_TO_RAD_S
    return Streams(path=path, odom_topic=otopic, motor_topic=mtopic, odom_type=otype, motor_type=mtype,
                   odom=OdomStream(t=t, p=p, q=q, v_world=v_world, w_body=w_body),
                   motors=MotorStream(t=(np.asarray(motor_t, dtype=np.int64) - t0_ns) * 1e-9, u=u),
                   frame_id=frames[0], child_frame_id=frames[1], twist_frame=twist_frame,
                   motor_units=motor_units, storage=storage, repairs=repairs, t0_ns=t0_ns)


def _storage_of(path: Path) -> str:
    if path.is_file():
        return "ros1"
    files = [f.suffix for f in path.iterdir()]
    return "mcap" if ".mcap" in files else "sqlite3" if ".db3" in files else "ros2"


def read_raw(path, topics=None):
    """Yield ``(topic, msgtype, log_time_ns, message)`` of every message (for replay tools and tests)."""
    reader = _open_reader(path)
    try:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        for conn, log_ns, raw in reader.messages(connections=conns):
            yield conn.topic, conn.msgtype, log_ns, reader.deserialize(raw, conn.msgtype)
    finally:
        reader.close()


# --------------------------------------------------------------------------------------------- writing
def typestore_for(storage: str):
    """The rosbags type store a bag of this storage is written with."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if storage == "ros1" else Stores.ROS2_JAZZY)


def _header(ts, stamp_ns: int, frame_id: str):
    Time = ts.types["builtin_interfaces/msg/Time"]
    Header = ts.types["std_msgs/msg/Header"]
    stamp = Time(sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000))
    if any(name == "seq" for name, _ in ts.fielddefs["std_msgs/msg/Header"][1]):  # ROS 1
        return Header(seq=0, stamp=stamp, frame_id=frame_id)
    return Header(stamp=stamp, frame_id=frame_id)


_ZERO36 = np.zeros(36, dtype=np.float64)


def odometry(ts, stamp_ns: int, p, q_wxyz, v_body, w_body, frame_id="world", child_frame_id="base_link"):
    """A ``nav_msgs/msg/Odometry``: pose (p m, q (w,x,y,z)) in ``frame_id``, twist in the child frame."""
    T = ts.types
    pose = T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
        orientation=T["geometry_msgs/msg/Quaternion"](x=float(q_wxyz[1]), y=float(q_wxyz[2]),
                                                      z=float(q_wxyz[3]), w=float(q_wxyz[0])))
    V3 = T["geometry_msgs/msg/Vector3"]
    twist = T["geometry_msgs/msg/Twist"](linear=V3(x=float(v_body[0]), y=float(v_body[1]), z=float(v_body[2])),
                                         angular=V3(x=float(w_body[0]), y=float(w_body[1]), z=float(w_body[2])))
    return T[ODOM_TYPE](
        header=_header(ts, stamp_ns, frame_id), child_frame_id=child_frame_id,
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=_ZERO36),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=_ZERO36))


def motor_array(ts, u):
    """A ``std_msgs/msg/Float32MultiArray`` of motor speeds (rad/s)."""
    T = ts.types
    layout = T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
    return T["std_msgs/msg/Float32MultiArray"](layout=layout, data=np.asarray(u, dtype=np.float32))


def joint_state(ts, stamp_ns: int, u, names=("m0", "m1", "m2", "m3")):
    """A ``sensor_msgs/msg/JointState`` with the motor speeds in ``velocity``."""
    u = np.asarray(u, dtype=np.float64)
    return ts.types[JOINT_STATE](header=_header(ts, stamp_ns, ""), name=list(names)[:len(u)],
                                 position=np.zeros(0), velocity=u, effort=np.zeros(0))


class BagWriter:
    """Write typed messages to a new bag: ``storage`` ``mcap`` / ``sqlite3`` (ROS 2 directory) or ``ros1``.

    ``with BagWriter(path, "mcap") as w: w.add_topic("/odom", ODOM_TYPE); w.write("/odom", t_ns, msg)``.
    """

    def __init__(self, path, storage: str = "mcap"):
        if storage not in STORAGES:
            raise ValueError(f"storage must be one of {STORAGES}, not {storage!r}")
        self.path = Path(path)
        self.storage = storage
        self.ts = typestore_for(storage)
        if storage == "ros1":
            from rosbags.rosbag1 import Writer

            self._w = Writer(self.path)
            self._ser = self.ts.serialize_ros1
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer

            plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
            self._w = Writer(self.path, version=9, storage_plugin=plugin)
            self._ser = self.ts.serialize_cdr
        self._conns = {}

    def __enter__(self):
        self._w.open()
        return self

    def __exit__(self, *exc):
        self._w.close()
        if exc[0] is None:
            self.seal()

    def seal(self):
        """Checksums for every storage file: CRC-32s inside an mcap, a ``.sha256`` file beside the others."""
        for f in _storage_files(self.path):
            if f.suffix == ".mcap":
                seal_mcap(f)
            else:
                write_digest(f)

    def add_topic(self, topic: str, msgtype: str):
        self._conns[topic] = (self._w.add_connection(topic, msgtype, typestore=self.ts), msgtype)

    def write(self, topic: str, log_time_ns: int, msg):
        conn, msgtype = self._conns[topic]
        self._w.write(conn, int(log_time_ns), self._ser(msg, msgtype))
