"""A flight written as the bags PX4 users record: px4_msgs over uXRCE-DDS and mavros, through rosbags with
the message definitions the project ships. Frames are converted with the test's own matrices
(:mod:`ulog_writer`), not with :mod:`lhdyn_ros.data.frames`."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation
from ulog_writer import q_to_px4, to_frd, to_ned

from lhdyn_ros.data import bagio

T0_NS = 1_650_000_000 * 1_000_000_000
BOOT_US = 42_000_000  # PX4 boot time of the first sample, µs


def _f32(x, n=None):
    a = np.asarray(x, dtype=np.float32)
    return a if n is None else np.concatenate([a, np.full(n - len(a), np.nan, np.float32)])


def write_px4_bag(path, f, storage="mcap", motors="esc", velocity_frame="ned", disarmed=()):
    """``f`` (data_bags.make_flight: ENU/FLU, u rad/s) as ``/fmu/out/vehicle_odometry`` +
    ``/fmu/out/esc_status`` (rpm) or ``/fmu/out/actuator_motors`` (``u / 1000``, normalised). Receive times
    are the ROS clock; the messages carry PX4 boot time. ``disarmed``: sample indices with NaN controls."""
    n = len(f["t"])
    boot = BOOT_US + np.round(f["t"] * 1e6).astype(np.int64)
    q_n, p_n, v_n, w_f = q_to_px4(f["q"]), to_ned(f["p"]), to_ned(f["v"]), to_frd(f["w"])
    if velocity_frame == "body":
        r = Rotation.from_quat(q_n[:, [1, 2, 3, 0]]).as_matrix()
        vel, vf = np.einsum("nji,nj->ni", r, v_n), 3
    else:
        vel, vf = v_n, 1
    with bagio.BagWriter(path, storage) as w:
        T = w.ts.types
        w.add_topic("/fmu/out/vehicle_odometry", bagio.PX4_ODOM_TYPE)
        mtopic = "/fmu/out/esc_status" if motors == "esc" else "/fmu/out/actuator_motors"
        w.add_topic(mtopic, bagio.PX4_ESC_TYPE if motors == "esc" else bagio.PX4_MOTORS_TYPE)
        for i in range(n):
            log = T0_NS + int(round(f["t"][i] * 1e9)) + 3_000_000  # received 3 ms after sampling
            w.write("/fmu/out/vehicle_odometry", log, T[bagio.PX4_ODOM_TYPE](
                timestamp=int(boot[i]) + 1500, timestamp_sample=int(boot[i]), pose_frame=1,
                position=_f32(p_n[i]), q=_f32(q_n[i]), velocity_frame=vf, velocity=_f32(vel[i]),
                angular_velocity=_f32(w_f[i]), position_variance=_f32([0, 0, 0]),
                orientation_variance=_f32([0, 0, 0]), velocity_variance=_f32([0, 0, 0]), reset_counter=0,
                quality=0))
            if motors == "esc":
                rpm = f["u"][i] * 60.0 / (2 * np.pi)
                escs = [T["px4_msgs/msg/EscReport"](
                    timestamp=int(boot[i]), esc_errorcount=0, esc_rpm=int(round(rpm[k])) if k < 4 else 0,
                    esc_voltage=16.0, esc_current=1.0, esc_temperature=30.0, motor_temperature=30, esc_state=0,
                    actuator_function=101 + k if k < 4 else 0, failures=0, esc_power=0) for k in range(12)]
                order = [2, 0, 3, 1] + list(range(4, 12))  # ESCs reported out of motor order
                msg = T[bagio.PX4_ESC_TYPE](timestamp=int(boot[i]), counter=i % 65536, esc_count=4,
                                            esc_connectiontype=5, esc_online_flags=15, esc_armed_flags=15,
                                            esc=[escs[k] for k in order])
            else:
                ctl = f["u"][i] / 1000.0
                if i in disarmed:
                    ctl = np.full(4, np.nan)
                msg = T[bagio.PX4_MOTORS_TYPE](timestamp=int(boot[i]), timestamp_sample=int(boot[i]) - 500,
                                               reversible_flags=0, control=_f32(ctl, 12))
            w.write(mtopic, log, msg)
    return path


def write_mavros_bag(path, f, storage="mcap"):
    """``f`` as mavros records it: ``/mavros/local_position/odom`` (nav_msgs/Odometry, ENU ``map``, twist in
    ``base_link``) + ``/mavros/esc_status`` (mavros_msgs/ESCStatus, rpm), header stamps on the ROS clock."""
    from lhdyn_ros import quaternion as quat

    n = len(f["t"])
    with bagio.BagWriter(path, storage) as w:
        T = w.ts.types
        w.add_topic("/mavros/local_position/odom", bagio.ODOM_TYPE)
        w.add_topic("/mavros/esc_status", bagio.MAVROS_ESC_TYPE)
        v_body = quat.rotate_inverse(f["q"], f["v"])
        for i in range(n):
            stamp = T0_NS + int(round(f["t"][i] * 1e9))
            w.write("/mavros/local_position/odom", stamp + 2_000_000, bagio.odometry(
                w.ts, stamp, f["p"][i], f["q"][i], v_body[i], f["w"][i], frame_id="map", child_frame_id="base_link"))
            hdr = bagio.header(w.ts, stamp, "")
            items = [T["mavros_msgs/msg/ESCStatusItem"](header=hdr, rpm=int(round(x * 60.0 / (2 * np.pi))),
                                                        voltage=16.0, current=1.0) for x in f["u"][i]]
            w.write("/mavros/esc_status", stamp + 2_000_000, T[bagio.MAVROS_ESC_TYPE](header=hdr, esc_status=items))
    return path
