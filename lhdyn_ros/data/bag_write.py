"""Writing bags through rosbags: ROS 2 (mcap or sqlite3 directories) and ROS 1 (``.bag`` files).

For the simulator and the tests: :class:`BagWriter` takes typed messages made by :func:`odometry`,
:func:`motor_array` and :func:`joint_state` (or any message of its type store, ``BagWriter.ts``) and stores
them in any of the three formats, then seals them (:mod:`.bag_checks`: CRC-32s inside an mcap file, a
``.sha256`` file beside the others). Conventions are the reader's (:mod:`.bag_read`, REP 105).
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .bag_checks import seal_mcap, storage_files, write_digest
from .bag_read import JOINT_STATE, ODOM_TYPE, shipped_typestore

if TYPE_CHECKING:
    from rosbags.typesys.store import Typestore

STORAGES = ("mcap", "sqlite3", "ros1")


def typestore_for(storage: str) -> Typestore:
    """The rosbags type store a bag of this storage is written with (ROS 2: Jazzy's types plus the
    px4_msgs / mavros_msgs definitions the project ships)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC) if storage == "ros1" else shipped_typestore()


def header(ts: Typestore, stamp_ns: int, frame_id: str) -> object:
    """A ``std_msgs/msg/Header`` of this type store (ROS 1's has a ``seq``)."""
    Time = ts.types["builtin_interfaces/msg/Time"]
    Header = ts.types["std_msgs/msg/Header"]
    stamp = Time(sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000))
    if any(name == "seq" for name, _ in ts.fielddefs["std_msgs/msg/Header"][1]):  # ROS 1
        return Header(seq=0, stamp=stamp, frame_id=frame_id)
    return Header(stamp=stamp, frame_id=frame_id)


_ZERO36 = np.zeros(36, dtype=np.float64)


def odometry(ts: Typestore, stamp_ns: int, p, q_wxyz, v_body, w_body, frame_id: str = "world",
             child_frame_id: str = "base_link") -> object:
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
        header=header(ts, stamp_ns, frame_id), child_frame_id=child_frame_id,
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=_ZERO36),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=_ZERO36))


def motor_array(ts: Typestore, u) -> object:
    """A ``std_msgs/msg/Float32MultiArray`` of motor speeds (rad/s)."""
    T = ts.types
    layout = T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
    return T["std_msgs/msg/Float32MultiArray"](layout=layout, data=np.asarray(u, dtype=np.float32))


def joint_state(ts: Typestore, stamp_ns: int, u, names: tuple[str, ...] = ("m0", "m1", "m2", "m3")) -> object:
    """A ``sensor_msgs/msg/JointState`` with the motor speeds in ``velocity``."""
    u = np.asarray(u, dtype=np.float64)
    return ts.types[JOINT_STATE](header=header(ts, stamp_ns, ""), name=list(names)[:len(u)],
                                 position=np.zeros(0), velocity=u, effort=np.zeros(0))


class BagWriter:
    """Write typed messages to a new bag: ``storage`` ``mcap`` / ``sqlite3`` (ROS 2 directory) or ``ros1``.

    ``with BagWriter(path, "mcap") as w: w.add_topic("/odom", ODOM_TYPE); w.write("/odom", t_ns, msg)``.
    """

    def __init__(self, path, storage: str = "mcap") -> None:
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

    def __enter__(self) -> BagWriter:
        self._w.open()
        return self

    def __exit__(self, *exc) -> None:
        self._w.close()
        if exc[0] is None:
            self.seal()

    def seal(self) -> None:
        """Checksums for every storage file: CRC-32s inside an mcap, a ``.sha256`` file beside the others."""
        for f in storage_files(self.path):
            if f.suffix == ".mcap":
                seal_mcap(f)
            else:
                write_digest(f)

    def add_topic(self, topic: str, msgtype: str) -> None:
        self._conns[topic] = (self._w.add_connection(topic, msgtype, typestore=self.ts), msgtype)

    def write(self, topic: str, log_time_ns: int, msg: object) -> None:
        conn, msgtype = self._conns[topic]
        self._w.write(conn, int(log_time_ns), self._ser(msg, msgtype))
