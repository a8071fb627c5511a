"""A small writer of PX4 ULog files (format version 1), for tests: real files that pyulog parses.

pyulog writes ULog only back from a parsed file, so this writes the format directly, as PX4's docs describe
it: a 16-byte header (magic ``ULog\\x01\\x12\\x35``, version, start time µs), then messages of
``uint16 size, uint8 type, payload``: flag bits ``B``, formats ``F`` (``name:type field;...``), info ``I`` and
parameters ``P`` (``uint8 key length, "type name", value``), subscriptions ``A`` (``uint8 multi_id,
uint16 msg_id, name``) and data ``D`` (``uint16 msg_id``, the fields packed little-endian, the first one
``uint64 timestamp``), data in time order.

Also :func:`write_px4_flight`: a flight given in the project's frames (ENU world, FLU body) written as the
uORB topics PX4 logs, in NED / FRD, converted here with rotation matrices independently of
:mod:`lhdyn_ros.data.frames` (so a test of that module is not a test of itself).
"""
from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

_PACK = {"int8_t": "b", "uint8_t": "B", "int16_t": "h", "uint16_t": "H", "int32_t": "i", "uint32_t": "I",
         "int64_t": "q", "uint64_t": "Q", "float": "f", "double": "d", "bool": "?"}
MAGIC = b"ULog\x01\x12\x35"


class ULogWriter:
    """``w = ULogWriter(); w.topic("vehicle_attitude", [("uint64_t", "timestamp", 0), ("float", "q", 4)])``;
    ``w.add("vehicle_attitude", {"timestamp": t_us, "q": q})`` (arrays over samples); ``w.write(path)``."""

    def __init__(self, params: dict | None = None, info: dict | None = None):
        self.formats: dict[str, list] = {}
        self.subs: list[tuple[str, int]] = []
        self.data: list[tuple[int, int, list]] = []  # (msg_id, multi_id, columns)
        self.params = dict(params or {})
        self.info = {"sys_name": "PX4", "ver_hw": "LHDYN_TEST"} | dict(info or {})

    def topic(self, name: str, fields: list[tuple[str, str, int]]):
        """Declare a message format; fields ``(type, name, array length or 0)``, the first ``timestamp``; a
        type may be another declared format (nested, as PX4 logs ``esc_report[8] esc``)."""
        assert fields[0][:2] == ("uint64_t", "timestamp")
        self.formats[name] = fields

    def add(self, name: str, columns: dict, multi_id: int = 0):
        """Samples of one topic instance: ``columns[field]`` is (N,) or (N, length)."""
        self.subs.append((name, multi_id))
        self.data.append((len(self.subs) - 1, name, columns))

    @staticmethod
    def _msg(kind: str, payload: bytes) -> bytes:
        return struct.pack("<HB", len(payload), ord(kind)) + payload

    def _key_value(self, key: str, value) -> bytes:
        if isinstance(value, str):
            t, v = f"char[{len(value)}]", value.encode()
        elif isinstance(value, int):
            t, v = "int32_t", struct.pack("<i", value)
        else:
            t, v = "float", struct.pack("<f", value)
        k = f"{t} {key}".encode()
        return struct.pack("<B", len(k)) + k + v

    def _flat(self, name: str, prefix: str = "") -> list[tuple[str, str, int]]:
        """The fields of a format with nested types expanded: ``(type, column name, length)``; a nested array
        ``esc_report[4] esc`` gives columns ``esc[0].esc_rpm`` ... (as pyulog names them)."""
        out = []
        for t, f, n in self.formats[name]:
            if t in self.formats:
                for i in range(max(1, n)):
                    out += self._flat(t, f"{prefix}{f}[{i}]." if n else f"{prefix}{f}.")
            else:
                out.append((t, prefix + f, n))
        return out

    def write(self, path) -> Path:
        items = []
        for msg_id, name, cols in self.data:
            fields = self._flat(name)
            fmt = "<H" + "".join(_PACK[t] * max(1, n) for t, _, n in fields)
            n = len(cols["timestamp"])
            for i in range(n):
                vals = []
                for _t, f, k in fields:
                    x = cols[f][i]
                    vals.extend(np.atleast_1d(x).tolist() if k else [x.item() if hasattr(x, "item") else x])
                items.append((int(cols["timestamp"][i]), struct.pack(fmt, msg_id, *vals)))
        items.sort(key=lambda it: it[0])
        start = items[0][0] if items else 0
        out = bytearray(MAGIC + struct.pack("<BQ", 1, start))
        out += self._msg("B", bytes(8) + bytes(8) + bytes(24))
        for name, fields in self.formats.items():
            text = name + ":" + "".join(f"{t}[{n}] {f};" if n else f"{t} {f};" for t, f, n in fields)
            out += self._msg("F", text.encode())
        for k, v in self.info.items():
            out += self._msg("I", self._key_value(k, v))
        for k, v in self.params.items():
            out += self._msg("P", self._key_value(k, v))
        for msg_id, (name, multi_id) in enumerate(self.subs):
            out += self._msg("A", struct.pack("<BH", multi_id, msg_id) + name.encode())
        for _, payload in items:
            out += self._msg("D", payload)
        Path(path).write_bytes(bytes(out))
        return Path(path)


# ------------------------------------------------------------------------------ a flight as PX4 logs it
#: ENU world -> NED world, FLU body -> FRD body (matrices; both their own inverses)
T_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
B_FLU_FRD = np.diag([1.0, -1.0, -1.0])


def to_ned(x):
    return np.asarray(x) @ T_ENU_NED.T


def to_frd(x):
    return np.asarray(x) @ B_FLU_FRD.T


def q_to_px4(q_wxyz_enu_flu):
    """(N, 4) FLU -> ENU attitudes as PX4's FRD -> NED quaternions (w, x, y, z), by rotation matrices."""
    q = np.asarray(q_wxyz_enu_flu)
    r = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()  # scipy: (x, y, z, w)
    r_ned_frd = T_ENU_NED @ r @ B_FLU_FRD
    out = Rotation.from_matrix(r_ned_frd).as_quat()[:, [3, 0, 1, 2]]
    return np.where(out[:, :1] < 0, -out, out)


def _f(n, k=0):
    return ("float", n, k)


def write_px4_flight(path, t, p, v, q, w, motors, motor_source="actuator_motors", odometry=False,
                     velocity_frame="ned", t0_us=5_000_000, state_rate_div=1, motor_stamps=None,
                     params=None, extra_instances=0, land_detected=None):
    """Write a flight (``t`` s, ``p v`` ENU, ``q`` FLU -> ENU (w,x,y,z), ``w`` FLU rad/s) as a ULog.

    ``motors``: the values to log on ``motor_source`` (``actuator_motors`` normalised, ``actuator_outputs``
    PWM µs, ``esc_status`` rpm). ``odometry``: log ``vehicle_odometry`` (velocity in ``velocity_frame``
    ``ned`` or ``body``) instead of the separate topics. ``extra_instances``: more instances of the motor
    topic with constant values (a second output group). ``land_detected``: ``(t s, landed)`` pairs logged as
    ``vehicle_land_detected`` (PX4 publishes it on change). Stamps: ``timestamp_sample`` = the sample time,
    ``timestamp`` 2 ms later (the estimator's delay).
    """
    t_us = t0_us + np.round(np.asarray(t) * 1e6).astype(np.int64)
    s = slice(None, None, state_rate_div)
    ts, tp = t_us[s], t_us[s] + 2000
    p_n, v_n, q_n, w_f = to_ned(p)[s], to_ned(v)[s], q_to_px4(q)[s], to_frd(w)[s]
    wr = ULogWriter(params={"SDLOG_PROFILE": 25} | dict(params or {}))
    if odometry:
        wr.topic("vehicle_odometry", [("uint64_t", "timestamp", 0), ("uint64_t", "timestamp_sample", 0),
                                      ("uint8_t", "pose_frame", 0), ("uint8_t", "velocity_frame", 0),
                                      _f("position", 3), _f("q", 4), _f("velocity", 3), _f("angular_velocity", 3)])
        if velocity_frame == "body":
            vel, vf = np.einsum("nji,nj->ni", Rotation.from_quat(q_n[:, [1, 2, 3, 0]]).as_matrix(), v_n), 3
        else:
            vel, vf = v_n, 1
        n = len(ts)
        wr.add("vehicle_odometry", {"timestamp": tp, "timestamp_sample": ts, "pose_frame": np.ones(n, np.uint8),
                                    "velocity_frame": np.full(n, vf, np.uint8), "position": p_n, "q": q_n,
                                    "velocity": vel, "angular_velocity": w_f})
    else:
        wr.topic("vehicle_local_position", [("uint64_t", "timestamp", 0), ("uint64_t", "timestamp_sample", 0),
                                            _f("x"), _f("y"), _f("z"), _f("vx"), _f("vy"), _f("vz"),
                                            ("bool", "xy_valid", 0), ("bool", "z_valid", 0),
                                            ("bool", "v_xy_valid", 0), ("bool", "v_z_valid", 0)])
        ones = np.ones(len(ts), bool)
        wr.add("vehicle_local_position", {"timestamp": tp, "timestamp_sample": ts, "x": p_n[:, 0], "y": p_n[:, 1],
                                          "z": p_n[:, 2], "vx": v_n[:, 0], "vy": v_n[:, 1], "vz": v_n[:, 2],
                                          "xy_valid": ones, "z_valid": ones, "v_xy_valid": ones,
                                          "v_z_valid": ones})
        wr.topic("vehicle_attitude", [("uint64_t", "timestamp", 0), ("uint64_t", "timestamp_sample", 0), _f("q", 4)])
        wr.add("vehicle_attitude", {"timestamp": tp, "timestamp_sample": ts, "q": q_n})
        wr.topic("vehicle_angular_velocity", [("uint64_t", "timestamp", 0), ("uint64_t", "timestamp_sample", 0),
                                              _f("xyz", 3)])
        wr.add("vehicle_angular_velocity", {"timestamp": tp, "timestamp_sample": ts, "xyz": w_f})
    mt = t_us if motor_stamps is None else t0_us + np.round(np.asarray(motor_stamps) * 1e6).astype(np.int64)
    m = np.asarray(motors, dtype=np.float64)
    if motor_source == "actuator_motors":
        wr.topic("actuator_motors", [("uint64_t", "timestamp", 0), ("uint64_t", "timestamp_sample", 0),
                                     _f("control", 12)])
        ctl = np.full((len(m), 12), np.nan)
        ctl[:, :4] = m
        wr.add("actuator_motors", {"timestamp": mt, "timestamp_sample": mt - 1000, "control": ctl})
    elif motor_source == "actuator_outputs":
        wr.topic("actuator_outputs", [("uint64_t", "timestamp", 0), ("uint32_t", "noutputs", 0), _f("output", 16)])
        for k in range(extra_instances):  # a constant output group first: the importer must pick the varying one
            wr.add("actuator_outputs", {"timestamp": mt, "noutputs": np.full(len(m), 8, np.uint32),
                                        "output": np.full((len(m), 16), 1500.0)}, multi_id=k)
        out = np.zeros((len(m), 16))
        out[:, :4] = m
        wr.add("actuator_outputs", {"timestamp": mt, "noutputs": np.full(len(m), 4, np.uint32), "output": out},
               multi_id=extra_instances)
    else:
        wr.topic("esc_report", [("uint64_t", "timestamp", 0), ("int32_t", "esc_rpm", 0),
                                ("uint8_t", "actuator_function", 0)])
        wr.topic("esc_status", [("uint64_t", "timestamp", 0), ("uint8_t", "esc_count", 0), ("esc_report", "esc", 4)])
        cols = {"timestamp": mt, "esc_count": np.full(len(m), 4, np.uint8)}
        for i in range(4):
            cols[f"esc[{i}].timestamp"] = mt
            cols[f"esc[{i}].esc_rpm"] = np.round(m[:, i]).astype(np.int32)
            cols[f"esc[{i}].actuator_function"] = np.full(len(m), 101 + i, np.uint8)
        wr.add("esc_status", cols)
    if land_detected is not None:
        tl = t0_us + np.round(np.array([t for t, _ in land_detected]) * 1e6).astype(np.int64)
        landed = np.array([bool(x) for _, x in land_detected])
        wr.topic("vehicle_land_detected", [("uint64_t", "timestamp", 0), ("bool", "landed", 0),
                                           ("bool", "maybe_landed", 0)])
        wr.add("vehicle_land_detected", {"timestamp": tl, "landed": landed, "maybe_landed": landed})
    return wr.write(path)
