"""The one definition of how a quadrotor sample is laid out in arrays.

A *row* is one time step: ``[p(3), v(3), q(4), w(3), u(4)]`` = 17 floats.

- ``p``: position, m, world frame (ENU/whatever the odometry's parent frame is).
- ``v``: linear velocity, m/s, world frame.
- ``q``: attitude, unit quaternion ``(w, x, y, z)`` rotating body vectors into the world frame.
- ``w``: angular velocity (body rates), rad/s, body frame.
- ``u``: the four motor speeds, rad/s (models see ``u * U_SCALE``); for a vehicle that logs motor commands
  instead, their thrust-equivalent speed (:mod:`lhdyn_ros.data.motors`).

The first 13 entries are the *state* ``x = [p, v, q, w]``. Flight files on disk add a leading time column
(``t`` in s), see :mod:`lhdyn_ros.data.flight`.
"""
from __future__ import annotations

import math

P = slice(0, 3)
V = slice(3, 6)
Q = slice(6, 10)
W = slice(10, 13)
U = slice(13, 17)
STATE_DIM = 13
ROW_DIM = 17

#: Rows the models read by default: the history length H (steps).
HISTORY = 20
#: Steps of a forecast by default (evaluated and served): the paper's 60, 0.6 s at 100 Hz.
HORIZON = 60
#: The default grid rate, Hz, and its step, s. Trained models carry their own (``ModelConfig.dt``).
RATE_HZ = 100.0
DT = 1.0 / RATE_HZ

#: Motor speeds are multiplied by this before entering a network (the paper's x1e-3 scaling).
U_SCALE = 1e-3
#: Gravitational acceleration in the world frame (z up), m/s².
GRAVITY = (0.0, 0.0, -9.81)

#: Names of the 17 row columns, in order.
ROW_COLUMNS = (
    "px", "py", "pz",
    "vx", "vy", "vz",
    "qw", "qx", "qy", "qz",
    "wx", "wy", "wz",
    "u0", "u1", "u2", "u3",
)

#: Slices of the row by component name, for input-subset selection (the paper's input ablation).
COMPONENTS = {"p": P, "v": V, "q": Q, "w": W, "u": U}

#: Frame, as stored, of each row component (datasets and checkpoints record these).
ROW_FRAMES = {
    "p": "world (odometry parent frame)",
    "v": "world",
    "q": "body -> world, (w, x, y, z)",
    "w": "body",
}
#: Unit of each row component and of the time column.
ROW_UNITS = {"t": "s", "p": "m", "v": "m/s", "q": "1", "w": "rad/s", "u": "rad/s"}

#: Frames a recorder may express the odometry twist in: ``body`` (the child frame, REP 105; the default)
#: or ``world``.
TWIST_FRAMES = ("body", "world")
#: Units motor inputs may arrive in: speeds (``rad_s``, the default, or ``rpm``; rows hold rad/s) or commands
#: (``normalized`` 0..1, ``normalized_signed`` -1..1, ``pwm_us``; rows hold their thrust-equivalent speed,
#: :mod:`lhdyn_ros.data.motors`).
MOTOR_UNITS = ("rad_s", "rpm", "normalized", "normalized_signed", "pwm_us")
#: rev/min -> rad/s.
RPM_TO_RAD_S = 2.0 * math.pi / 60.0
