"""The bag layer in one import: reading (:mod:`.bag_read`), writing (:mod:`.bag_write`) and checksums
(:mod:`.bag_checks`). Each name below is defined in one of those modules; this module only gathers them
for the code that uses several (``from lhdyn_ros.data import bagio``)."""
from __future__ import annotations

from .bag_checks import check_digest, check_integrity, check_mcap, seal_mcap, storage_files, write_digest
from .bag_read import (
    DEFAULT_MOTOR_TOPIC,
    DEFAULT_ODOM_TOPIC,
    JOINT_STATE,
    MAVROS_ESC_TYPE,
    MOTOR_TYPES,
    N_MOTORS,
    ODOM_TYPE,
    ODOM_TYPES,
    PX4_ESC_TYPE,
    PX4_MOTORS_TYPE,
    PX4_ODOM_TYPE,
    MotorStream,
    OdomStream,
    Samples,
    Streams,
    bag_kind,
    read_raw,
    read_streams,
    rosbags_errors,
    shipped_typestore,
)
from .bag_write import STORAGES, BagWriter, header, joint_state, motor_array, odometry, typestore_for

__all__ = [
    "DEFAULT_MOTOR_TOPIC", "DEFAULT_ODOM_TOPIC", "JOINT_STATE", "MAVROS_ESC_TYPE", "MOTOR_TYPES", "N_MOTORS",
    "ODOM_TYPE", "ODOM_TYPES", "PX4_ESC_TYPE", "PX4_MOTORS_TYPE", "PX4_ODOM_TYPE", "STORAGES", "BagWriter",
    "MotorStream", "OdomStream", "Samples", "Streams", "bag_kind", "check_digest", "check_integrity", "check_mcap",
    "header", "joint_state", "motor_array", "odometry", "read_raw", "read_streams", "rosbags_errors", "seal_mcap",
    "shipped_typestore", "storage_files", "typestore_for", "write_digest",
]
