"""PX4's frames -> the project's, the one place they are converted.

PX4 (and its uORB / px4_msgs messages) uses a **NED** world (x north, y east, z down; or FRD: the same
axes with an arbitrary heading) and an **FRD** body (x forward, y right, z down); its attitude quaternion
``q = (w, x, y, z)`` rotates FRD body vectors into NED. The project uses an ENU-like z-up world and an FLU
body (:mod:`lhdyn_ros.state`). Both changes are proper rotations by pi:

- world: ``x_enu = y_ned``, ``y_enu = x_ned``, ``z_enu = -z_ned`` (about the axis (1, 1, 0)/sqrt 2);
- body: ``x_flu = x_frd``, ``y_flu = -y_frd``, ``z_flu = -z_frd`` (about x);
- attitude: ``R_enu_flu = T R_ned_frd B`` with T and B the two maps above, so
  ``q_enu_flu = q_T * q_ned_frd * q_B`` (Hamilton products; q_B is its own inverse up to sign).

An FRD *world* frame (PX4's ``POSE_FRAME_FRD``, no compass) is converted the same way: the result is a
z-up world frame whose heading is the log's, which is all the dynamics need.
"""
from __future__ import annotations

import numpy as np

from .. import quaternion as quat

_S = np.sqrt(0.5)
#: NED -> ENU (rotation by pi about (1, 1, 0)/sqrt 2), (w, x, y, z)
Q_NED_TO_ENU = np.array([0.0, _S, _S, 0.0])
#: FLU -> FRD (rotation by pi about x), (w, x, y, z)
Q_FLU_TO_FRD = np.array([0.0, 1.0, 0.0, 0.0])


def ned_to_enu(x):
    """(N, 3) world vectors NED -> ENU."""
    x = np.asarray(x, dtype=np.float64)
    return np.stack([x[..., 1], x[..., 0], -x[..., 2]], axis=-1)


def frd_to_flu(x):
    """(N, 3) body vectors FRD -> FLU."""
    x = np.asarray(x, dtype=np.float64)
    return np.stack([x[..., 0], -x[..., 1], -x[..., 2]], axis=-1)


def q_frd_ned_to_flu_enu(q):
    """(N, 4) attitudes (w, x, y, z) FRD body -> NED world, as FLU body -> ENU world."""
    q = np.asarray(q, dtype=np.float64)
    left = np.broadcast_to(Q_NED_TO_ENU, q.shape)
    right = np.broadcast_to(Q_FLU_TO_FRD, q.shape)
    out = quat.multiply(quat.multiply(left, q), right)
    return np.where(out[..., :1] < 0, -out, out)
