"""ROS 2 messages <-> the arrays of :mod:`lhdyn_ros.state`, with the input checks of the node.

Every ``*_in`` function either returns plain arrays in the project's frames and units or raises
:class:`BadInput` whose text names the field and the reason; the node turns that into a throttled warning
and a diagnostics count, and drops the message. Repairs that keep a message (a slightly non-unit
quaternion is normalised) are reported through ``notes``.

Multi-array layouts (all ``std_msgs/msg/Float32MultiArray``, row-major, ``data_offset`` 0):

- forecast state, out: dims ``[("step", T), ("state", 13)]``; state = ``p(3) world m, v(3) world m/s,
  q(4) (w,x,y,z) body->world, w(3) body rad/s``; step k (0-based) is time ``t + (k+1)·dt``.
- planned controls, in: dims ``[("step", T), ("motor", 4)]``, motor speeds in the node's ``motor_units``;
  step k is held over ``[t + k·dt, t + (k+1)·dt)``. Shorter than the horizon: the last step is held.
- candidates, in: dims ``[(label, K), ("step", T), ("motor", 4)]``; candidate forecasts, out:
  ``[(label, K), ("step", T), ("state", 13)]`` with the request's first-dimension label echoed back so a
  planner can match answers to requests (e.g. ``"candidate#42"``).
"""
from __future__ import annotations

import array
import math

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
from std_msgs.msg import Float32MultiArray, MultiArrayDimension

from .. import quaternion as quat
from .. import state
from ..data.motors import MotorInput


def qos(depth: int, reliable: bool = True):
    """The nodes' QoS: keep the last ``depth``, volatile, reliable or best effort."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=int(depth), durability=DurabilityPolicy.VOLATILE,
                      reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT)


class BadInput(ValueError):
    """A message that cannot be used; the text names the field and the reason."""


def stamp_to_s(stamp) -> float:
    return float(stamp.sec) + 1e-9 * float(stamp.nanosec)


def odometry_in(msg, twist_frame: str = "body", notes: list | None = None):
    """``nav_msgs/msg/Odometry`` -> ``(t, row13)`` with v in the world frame and ω in the body frame.

    ``twist_frame`` says how the twist is expressed: ``body`` (REP 105: the child frame) or ``world``.
    """
    t = stamp_to_s(msg.header.stamp)
    pp, oo = msg.pose.pose.position, msg.pose.pose.orientation
    lin, ang = msg.twist.twist.linear, msg.twist.twist.angular
    vals = np.array([pp.x, pp.y, pp.z, lin.x, lin.y, lin.z, oo.w, oo.x, oo.y, oo.z, ang.x, ang.y, ang.z],
                    dtype=np.float64)
    if not np.all(np.isfinite(vals)) or not math.isfinite(t):
        names = ["position.x", "position.y", "position.z", "twist.linear.x", "twist.linear.y",
                 "twist.linear.z", "orientation.w", "orientation.x", "orientation.y", "orientation.z",
                 "twist.angular.x", "twist.angular.y", "twist.angular.z"]
        bad = [n for n, v in zip(names, vals) if not math.isfinite(v)] or ["header.stamp"]
        raise BadInput(f"non-finite odometry field {', '.join(bad[:3])}")
    q = vals[6:10]
    norm = float(np.linalg.norm(q))
    if norm < 0.5 or norm > 1.5:
        raise BadInput(f"orientation quaternion norm {norm:.3g} is far from 1")
    if abs(norm - 1.0) > 1e-3 and notes is not None:
        notes.append(f"orientation quaternion norm {norm:.4f}, normalised")
    q = q / norm
    v, w = vals[3:6], vals[10:13]
    if twist_frame == "body":
        v = quat.rotate(q, v)
    elif twist_frame == "world":
        w = quat.rotate_inverse(q, w)
    else:  # checked at start-up; kept as a guard
        raise BadInput(f"unknown twist_frame {twist_frame!r}")
    row = np.empty(state.STATE_DIM, dtype=np.float64)
    row[state.P], row[state.V], row[state.Q], row[state.W] = vals[0:3], v, q, w
    return t, row


def _rows(u, units: str | MotorInput) -> np.ndarray:
    """Motor values in ``units`` (a name, or the model's :class:`MotorInput` with its thrust curve) -> the
    row's ``u`` (rad/s, or a command's thrust-equivalent speed)."""
    mi = units if isinstance(units, MotorInput) else MotorInput(units)
    return mi.to_rows(u)


def _motor_values(values, units: str | MotorInput, n: int, what: str) -> np.ndarray:
    u = np.asarray(values, dtype=np.float64)
    if u.shape != (n,):
        raise BadInput(f"{what} has {u.size} values, expected {n}")
    if not np.all(np.isfinite(u)):
        raise BadInput(f"non-finite value in {what}")
    return _rows(u, units)


def motors_in(msg, units: str | MotorInput = "rad_s", n: int = 4) -> np.ndarray:
    """Motor inputs as the row's ``u`` (shape (4,)) from ``Float32MultiArray`` (data) or ``JointState``
    (velocity); ``units``: the node's ``motor_units`` or the model's :class:`MotorInput`."""
    if hasattr(msg, "velocity"):
        return _motor_values(msg.velocity, units, n, "JointState.velocity")
    return _motor_values(msg.data, units, n, "Float32MultiArray.data")


def multiarray_in(msg, trailing: tuple, units: str | MotorInput, what: str, max_lead: int = 4096) -> np.ndarray:
    """A ``Float32MultiArray`` as an array of shape ``(lead..., *trailing)``, motor units -> the row's ``u``.

    The dims must multiply to ``len(data)`` when given; without dims the data length decides the leading
    size. Raises :class:`BadInput` on wrong lengths or non-finite values.
    """
    data = np.asarray(msg.data, dtype=np.float64)
    dims = [int(d.size) for d in msg.layout.dim]
    per = int(np.prod(trailing))
    if dims:
        shape_ok = len(dims) >= len(trailing) and tuple(dims[len(dims) - len(trailing):]) == tuple(trailing)
        if int(np.prod(dims)) != data.size or not shape_ok:
            raise BadInput(f"{what}: layout {dims} with {data.size} values, expected (..., "
                           f"{', '.join(map(str, trailing))})")
    if data.size == 0 or data.size % per:
        raise BadInput(f"{what}: {data.size} values is not a multiple of {per} "
                       f"({' x '.join(map(str, trailing))})")
    lead = data.size // per
    if lead > max_lead:
        raise BadInput(f"{what}: {lead} entries exceed the limit of {max_lead}")
    if not np.all(np.isfinite(data)):
        raise BadInput(f"{what}: non-finite value")
    return _rows(data, units).reshape((lead,) + tuple(trailing))


def multiarray_out(arr: np.ndarray, labels: list[str]) -> Float32MultiArray:
    """Row-major ``Float32MultiArray`` of ``arr`` with one labelled dim per axis."""
    arr = np.ascontiguousarray(arr, dtype=np.float32)
    msg = Float32MultiArray()
    stride = arr.size
    for label, size in zip(labels, arr.shape):
        msg.layout.dim.append(MultiArrayDimension(label=label, size=int(size), stride=int(stride)))
        stride //= max(int(size), 1)
    data = array.array("f")
    data.frombytes(memoryview(arr).cast("B"))  # one copy, straight from the array's buffer
    msg.data = data
    return msg


def multiarray_header(shape: tuple, labels: list[str]) -> bytes:
    """The serialized ``std_msgs/msg/Float32MultiArray`` (XCDR1 little endian, the layout
    :class:`RawMultiArray` reads) of an array of ``shape`` with one labelled dim per axis, up to its
    data: this header followed by the array's float32 bytes (row-major) is the message
    :func:`multiarray_out` gives, byte for byte (alignment padding zero)."""
    head = bytearray(b"\x00\x01\x00\x00")
    head += len(shape).to_bytes(4, "little")
    stride = count = math.prod(int(s) for s in shape)
    for label, size in zip(labels, shape):
        text = label.encode() + b"\x00"
        head += len(text).to_bytes(4, "little") + text
        head += b"\x00" * (-(len(head) - 4) % 4)
        head += int(size).to_bytes(4, "little") + int(stride).to_bytes(4, "little")
        stride //= max(int(size), 1)
    head += (0).to_bytes(4, "little") + count.to_bytes(4, "little")
    return bytes(head)


class RawMultiArray:
    """A serialized ``Float32MultiArray`` (XCDR1 little endian, as rmw_fastrtps delivers it) read in place:
    ``layout.dim`` (label, size, stride) and ``data``, a float32 view into the bytes (``bytes`` or any
    buffer). Taking a large array this way skips rclpy's conversion to a
    Python message, which holds the GIL (~10 ms for 2.4 M values)."""

    class _Layout:
        def __init__(self):
            self.dim = []

    def __init__(self, raw):
        self.layout = self._Layout()
        pos = 4

        def u32():
            nonlocal pos
            if pos + 4 > len(raw):
                raise BadInput(f"serialized Float32MultiArray of {len(raw)} bytes ends inside its header")
            pos += 4
            return int.from_bytes(raw[pos - 4:pos], "little")
        if raw[:2] != b"\x00\x01":
            raise BadInput("not a little-endian CDR Float32MultiArray")
        n = u32()
        if n > 32:
            raise BadInput(f"layout has {n} dims")
        for _ in range(n):
            length = u32()
            label = bytes(raw[pos:pos + max(length - 1, 0)]).decode("utf-8", "replace")
            pos += length + (-(pos + length - 4) % 4)
            size, stride = u32(), u32()
            self.layout.dim.append(MultiArrayDimension(label=label[:256], size=size, stride=stride))
        self.layout.data_offset = u32()
        count = u32()
        if pos + 4 * count > len(raw):
            raise BadInput(f"data of {count} values overruns the {len(raw)}-byte message")
        self.data = np.frombuffer(raw, dtype="<f4", count=count, offset=pos)


def stamp_to_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> Time:
    return Time(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def forecast_path(stamp_ns: int, dt: float, states: np.ndarray, frame_id: str) -> Path:
    """``nav_msgs/msg/Path`` of a (T, 13) forecast: header stamp ``stamp_ns`` (the odometry's, exactly),
    pose k (0-based) at ``stamp + (k+1)·dt``. A new message each call (see :class:`PathBuilder`)."""
    return PathBuilder().fill(stamp_ns, dt, states, frame_id)


class PathBuilder:
    """:func:`forecast_path` without building 60 new messages per forecast: one Path whose poses are
    reused (publish copies the message, so refilling it afterwards is safe)."""

    def __init__(self):
        self.path = Path()
        self._frame = None

    def fill(self, stamp_ns: int, dt: float, states: np.ndarray, frame_id: str) -> Path:
        path = self.path
        n = states.shape[0]
        if len(path.poses) != n or frame_id != self._frame:
            path.poses = [PoseStamped() for _ in range(n)]
            for ps in path.poses:
                ps.header.frame_id = frame_id
            path.header.frame_id = frame_id
            self._frame = frame_id
        path.header.stamp = ns_to_stamp(stamp_ns)
        q_xyzw = quat.to_xyzw(states[:, state.Q]).tolist()
        pos = states[:, state.P].tolist()
        dt_ns = int(round(dt * 1e9))
        for k, ps in enumerate(path.poses):
            st = ps.header.stamp
            ns = stamp_ns + (k + 1) * dt_ns
            st.sec, st.nanosec = ns // 1_000_000_000, ns % 1_000_000_000
            pp, oo = ps.pose.position, ps.pose.orientation
            pp.x, pp.y, pp.z = pos[k]
            oo.x, oo.y, oo.z, oo.w = q_xyzw[k]
        return path


class PathSerializer:
    """The CDR bytes of :func:`forecast_path`'s Path, written straight from the (T, 13) array.

    Publishing bytes skips building 60 ``PoseStamped`` Python objects and rclpy's per-field conversion of
    them (about 0.5 ms per forecast). The layout (XCDR1 little-endian, what rmw_fastrtps and rclpy's
    ``serialize_message`` produce) is computed once per frame and length: a template with the constant
    parts (frame strings, sequence length) and the byte offsets of every stamp and pose; each call writes
    only the stamps and the 7 doubles of each pose. The same bytes as ``serialize_message`` of the Path
    message except the alignment padding (zero here, unset there); deserialises to an equal message (tested).
    """

    _ENCAPSULATION = b"\x00\x01\x00\x00"  # CDR, little endian

    def __init__(self):
        self._key = None

    @staticmethod
    def _pad(buf: bytearray, align: int) -> None:
        body = len(buf) - 4  # alignment counts from after the encapsulation header
        buf.extend(b"\x00" * (-body % align))

    def _layout(self, n: int, frame_id: str) -> None:
        frame = frame_id.encode() + b"\x00"
        buf = bytearray(self._ENCAPSULATION)
        stamp_at, pose_at = [], []

        def header():
            self._pad(buf, 4)
            stamp_at.append(len(buf))
            buf.extend(b"\x00" * 8)
            buf.extend(len(frame).to_bytes(4, "little") + frame)
        header()
        self._pad(buf, 4)
        buf.extend(n.to_bytes(4, "little"))
        for _ in range(n):
            header()
            self._pad(buf, 8)
            pose_at.append(len(buf))
            buf.extend(b"\x00" * 56)
        self._template = buf
        self._stamp_idx = np.asarray(stamp_at)[:, None] + np.arange(8)
        self._pose_idx = np.asarray(pose_at)[:, None] + np.arange(56)
        self._stamps = np.empty((n + 1, 2), dtype="<u4")
        self._poses = np.empty((n, 7), dtype="<f8")
        self._key = (n, frame_id)

    def serialize(self, stamp_ns: int, dt: float, states: np.ndarray, frame_id: str) -> bytes:
        n = states.shape[0]
        if self._key != (n, frame_id):
            self._layout(n, frame_id)
        ns = stamp_ns + int(round(dt * 1e9)) * np.arange(n + 1, dtype=np.int64)
        self._stamps[:, 0] = ns // 1_000_000_000
        self._stamps[:, 1] = ns % 1_000_000_000
        self._poses[:, 0:3] = states[:, state.P]
        self._poses[:, 3:6] = states[:, state.Q.start + 1:state.Q.stop]  # x, y, z
        self._poses[:, 6] = states[:, state.Q.start]                     # w last (geometry_msgs order)
        buf = np.frombuffer(self._template, dtype=np.uint8).copy()
        buf[self._stamp_idx] = self._stamps.view(np.uint8).reshape(n + 1, 8)
        buf[self._pose_idx] = self._poses.view(np.uint8).reshape(n, 56)
        return buf.tobytes()


def path_positions(path: Path) -> np.ndarray:
    """(T, 3) positions of a Path (for clients and tests)."""
    return np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z] for p in path.poses])
