"""The one definition of how a quadrotor sample is laid out in arrays.

A *row* is one time step: ``[p(3), v(3), q(4), w(3), u(4)]`` = 17 floats.

- ``p``: position, m, world frame (ENU/whatever the odometry's parent frame is).
- ``v``: linear velocity, m/s, world frame.
- ``q``: attitude, unit quaternion ``(w, x, y, z)`` rotating body vectors into the world frame.
- ``w``: angular velocity (body rates), rad/s, body frame.
- ``u``: the four motor speeds, rad/s (models see ``u * U_SCALE``).

The first 13 entries are the *state* ``x = [p, v, q, w]``. Flight files on disk add a leading time column
(``t`` in s), see :mod:`lhdyn_ros.data.flight`.
"""
from __future__ import annotations

P = slice(0, 3)
V = slice(3, 6)
Q = slice(6, 10)
W = slice(10, 13)
U = slice(13, 17)
STATE_DIM = 13
ROW_DIM = 17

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
