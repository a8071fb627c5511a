"""Quaternion math, written once for NumPy arrays and torch tensors alike.

Convention everywhere in lhdyn_ros: ``q = (w, x, y, z)``, Hamilton product, unit norm, and ``q`` rotates
body-frame vectors into the world frame: ``v_world = q ⊗ (0, v_body) ⊗ q*``. All functions broadcast over
leading dimensions; the quaternion is the last axis.
"""
from __future__ import annotations

import math

import numpy as np

try:  # torch is optional for the data tools
    import torch
except ImportError:  # pragma: no cover - torch is a hard dependency of the package, not of this module
    torch = None


def _is_torch(x) -> bool:
    return torch is not None and isinstance(x, torch.Tensor)


def _stack(parts, like):
    if _is_torch(like):
        return torch.stack(parts, dim=-1)
    return np.stack(parts, axis=-1)


def _norm(x, keepdims=True):
    if _is_torch(x):
        return torch.linalg.vector_norm(x, dim=-1, keepdim=keepdims)
    return np.linalg.norm(x, axis=-1, keepdims=keepdims)


def multiply(a, b):
    """Hamilton product ``a ⊗ b`` (apply ``b`` first, then ``a``)."""
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return _stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], a)


def yaw(q):
    """Heading of the body x axis in the world frame (z up), rad in (-π, π]: the ZYX yaw of ``q``."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    a, b = 2 * (w * z + x * y), 1 - 2 * (y * y + z * z)
    return torch.atan2(a, b) if _is_torch(q) else np.arctan2(a, b)


def conjugate(q):
    """``q*``: the inverse of a unit quaternion."""
    return _stack([q[..., 0], -q[..., 1], -q[..., 2], -q[..., 3]], q)


def normalize(q, eps: float = 1e-12):
    """Scale ``q`` to unit norm."""
    n = _norm(q)
    if _is_torch(q):
        return q / n.clamp_min(eps)
    return q / np.maximum(n, eps)


def canonical(q):
    """The sign-representative with ``w >= 0`` (q and -q are the same rotation)."""
    sign = (q[..., :1] < 0) * -2.0 + 1.0
    return q * sign


def _rotate(q, v, inverse: bool):
    # with t = 2 u × v: R(q) v = v + w t + u × t, and R(q)ᵀ v = v - w t + u × t (q* = (w, -u))
    w = q[..., :1]
    u = q[..., 1:]
    if _is_torch(q):
        t = 2.0 * torch.linalg.cross(u, v, dim=-1)
        c = torch.linalg.cross(u, t, dim=-1)
    else:
        t = 2.0 * np.cross(u, v)
        c = np.cross(u, t)
    return (v - w * t if inverse else v + w * t) + c


def rotate(q, v):
    """Rotate 3-vectors ``v`` by ``q`` (body -> world for attitude quaternions)."""
    return _rotate(q, v, inverse=False)


def rotate_inverse(q, v):
    """Rotate 3-vectors ``v`` by ``q*`` (world -> body for attitude quaternions)."""
    return _rotate(q, v, inverse=True)


def error_angle(q_gt, q_pred):
    """The paper's attitude error θ = atan(‖vec(Δq)‖ / |w(Δq)|) with Δq = q_gt ⊗ q_pred⁻¹, in rad.

    This is **half** the rotation angle between the two attitudes (for unit quaternions ‖vec‖ = sin(α/2),
    |w| = cos(α/2)), in [0, π/2], and insensitive to the sign of either quaternion. A rotation of α rad
    about any axis gives θ = α/2. ``atan2`` is used so that |w| = 0 gives π/2 rather than a division error.
    """
    d = multiply(q_gt, conjugate(q_pred))
    vec = _norm(d[..., 1:], keepdims=False)
    if _is_torch(d):
        return torch.atan2(vec, d[..., 0].abs())
    return np.arctan2(vec, np.abs(d[..., 0]))


def exp(rotvec):
    """Unit quaternion of a rotation vector (axis * angle, rad): ``exp((0, rotvec) / 2)``."""
    angle = _norm(rotvec)
    half = 0.5 * angle
    if _is_torch(rotvec):
        # sin(x/2)/x with its series near 0, differentiable everywhere
        small = angle < 1e-6
        safe = torch.where(small, torch.ones_like(angle), angle)
        k = torch.where(small, 0.5 - angle * angle / 48.0, torch.sin(half) / safe)
        return torch.cat([torch.cos(half), rotvec * k], dim=-1)
    small = angle < 1e-6
    safe = np.where(small, 1.0, angle)
    k = np.where(small, 0.5 - angle * angle / 48.0, np.sin(half) / safe)
    return np.concatenate([np.cos(half), rotvec * k], axis=-1)


def log(q):
    """Rotation vector (axis * angle, rad) of a unit quaternion; the inverse of :func:`exp`."""
    q = canonical(q)
    vec = q[..., 1:]
    s = _norm(vec)
    if _is_torch(q):
        angle = 2.0 * torch.atan2(s, q[..., :1])
        small = s < 1e-9
        k = torch.where(small, 2.0 / q[..., :1].clamp_min(1e-12), angle / torch.where(small, torch.ones_like(s), s))
        return vec * k
    angle = 2.0 * np.arctan2(s, q[..., :1])
    small = s < 1e-9
    k = np.where(small, 2.0 / np.maximum(q[..., :1], 1e-12), angle / np.where(small, 1.0, s))
    return vec * k


def integrate_body_rates(q, w_body, dt: float):
    """Attitude after rotating at body rates ``w_body`` (rad/s) for ``dt`` s: ``q ⊗ exp(w dt)``."""
    return normalize(multiply(q, exp(w_body * dt)))


def make_continuous(q):
    """Flip signs along the time axis (-2) so consecutive quaternions are in the same hemisphere.

    NumPy only; used before interpolation so that slerp never takes the long way round.
    """
    q = np.array(q, dtype=np.float64, copy=True)
    if len(q) < 2:
        return q
    dots = np.einsum("...i,...i->...", q[1:], q[:-1])
    flips = np.cumprod(np.where(dots < 0, -1.0, 1.0), axis=0)
    q[1:] *= flips[..., None]
    return q


def slerp(q0, q1, s):
    """Spherical interpolation from ``q0`` (s = 0) to ``q1`` (s = 1), shortest path. NumPy only."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    s = np.asarray(s, dtype=np.float64)[..., None]
    dot = np.einsum("...i,...i->...", q0, q1)[..., None]
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_t = np.sin(theta)
    near = sin_t < 1e-6
    safe = np.where(near, 1.0, sin_t)
    a = np.where(near, 1.0 - s, np.sin((1.0 - s) * theta) / safe)
    b = np.where(near, s, np.sin(s * theta) / safe)
    return normalize(a * q0 + b * q1)


def from_xyzw(q_xyzw):
    """Reorder a SciPy/ROS-message style ``(x, y, z, w)`` quaternion to ``(w, x, y, z)``."""
    q_xyzw = np.asarray(q_xyzw)
    return q_xyzw[..., [3, 0, 1, 2]]


def to_xyzw(q_wxyz):
    """Reorder ``(w, x, y, z)`` to ``(x, y, z, w)`` (ROS messages, SciPy)."""
    q_wxyz = np.asarray(q_wxyz)
    return q_wxyz[..., [1, 2, 3, 0]]


def from_axis_angle(axis, angle: float):
    """Unit quaternion rotating by ``angle`` rad about ``axis`` (any length > 0). NumPy only."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])
