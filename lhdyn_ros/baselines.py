"""Baselines evaluated as rows of the same table, through the same :func:`lhdyn_ros.rollout.unroll`.

Both are ``nn.Module`` s with the learned models' call signature (window rows -> next ``[v, q, w]``) and a
``cfg`` that says ``history = 1`` (they read the last row only).

- :class:`ConstantVelocity`: ``v`` and ``ω`` held, the attitude integrated with the held body rates.
- :class:`NominalPhysics`: a rigid-body quadrotor with linear drag, its lumped coefficients fitted by
  least squares on the training flights (:func:`fit_physics`)::

      a   = g + R(q) e3 * c_T * Σ u_i²  -  R(q) diag(d) R(q)ᵀ v          (world frame, m/s²)
      ω̇  = A u² + [k_x ω_y ω_z, k_y ω_z ω_x, k_z ω_x ω_y] + b               (body frame, rad/s²)

  ``g`` (gravity, fitted as a free world vector), ``c_T`` = thrust coefficient / mass, ``d`` = linear body
  drag / mass; ``A`` (3x4) = the torque mixer (arm length x thrust coefficient, yaw torque coefficient)
  divided by the inertia, ``k`` = the gyroscopic terms ``(J_y - J_z) / J_x`` etc. of a diagonal inertia,
  ``b`` a constant torque bias. Mass, thrust coefficient and inertia are not separately identifiable from
  motion alone; these combinations are. Integration per step (semi-implicit Euler):
  ``v' = v + a dt``, ``ω' = ω + ω̇ dt``, ``q' = q ⊗ exp((ω + ω')/2 dt)``.
- ``NominalPhysics(..., observer_history=H)`` ("physics + observer"): the same model started from the
  observer's estimate of the last state, plus its disturbance (:func:`window_estimate`, over the forecast's
  history window), held over the forecast.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from . import quaternion as quat
from . import state


@dataclass
class BaselineConfig:
    """Enough of a model config for the rollout and the evaluation (one row of history)."""

    name: str
    dt: float
    predictor: str = "baseline"
    history: int = 1
    #: holds a disturbance estimated from the forecast's history (see :func:`lhdyn_ros.rollout.unroll`)
    observer: bool = False


class ConstantVelocity(nn.Module):
    """Hold ``v`` (world) and ``ω`` (body); rotate the attitude at the held rates."""

    def __init__(self, dt: float):
        super().__init__()
        self.cfg = BaselineConfig("constant velocity", float(dt))
        self.dt = self.cfg.dt

    def forward(self, rows, att_rows=None):
        last = rows[:, -1]
        w = last[:, state.W]
        q = quat.integrate_body_rates(last[:, state.Q], w, self.dt)
        return torch.cat([last[:, state.V], q, w], dim=1)


def _gyro(w):
    """``[ω_y ω_z, ω_z ω_x, ω_x ω_y]`` of body rates ``(..., 3)`` (NumPy or torch)."""
    return w[..., [1, 2, 0]] * w[..., [2, 0, 1]]


def body_accelerations(last_rows, c_thrust, drag, mixer, gyro, bias):
    """The nominal model's ``(c_T Σu² e3 - d ⊙ Rᵀv [m/s², body], A u² + k ⊙ gyro(ω) + b [rad/s²])`` for rows
    (B, 17); u enters as ``(u · U_SCALE)²``, the scale the coefficients use. Torch tensors."""
    q, w = last_rows[:, state.Q], last_rows[:, state.W]
    u2 = (last_rows[:, state.U] * state.U_SCALE) ** 2
    thrust = nn.functional.pad(c_thrust * u2.sum(1, keepdim=True), (2, 0))  # (0, 0, c_T Σu²)
    f = thrust - drag * quat.rotate_inverse(q, last_rows[:, state.V])
    return f, u2 @ mixer.T + gyro * _gyro(w) + bias


#: the observer keeps its disturbance in proportion to how far it stands out of its own noise: scaled by
#: ``max(0, 1 - SHRINK² tr(Var d̂) / |d̂|²)`` (positive-part James-Stein; 0 below SHRINK standard errors)
OBSERVER_SHRINK = 2.0


def _line_fit(r, dt: float):
    """Least-squares line through ``r`` (B, H, 3) sampled every ``dt``: slope (B, 3), the variance of each
    slope component (B, 3), the mean (B, 3), the last sample's time from the window's middle (s) and the
    variance of the scatter about the line (B, 3)."""
    H = r.shape[1]
    k = (torch.arange(H, dtype=r.dtype, device=r.device) - (H - 1) / 2.0) * dt
    sxx = (k * k).sum()
    mean = r.mean(1)
    slope = (r * (k / sxx).view(1, H, 1)).sum(1)
    scatter = r - mean.unsqueeze(1) - slope.unsqueeze(1) * k.view(1, H, 1)
    s2 = (scatter * scatter).sum(1) / (H - 2)
    return slope, s2 / sxx, mean, k[-1], s2


def _white_variance(x):
    """Variance of white measurement noise on ``x`` (B, H, 3) from its second differences (6 σ² each)."""
    d2 = x[:, 2:] - 2.0 * x[:, 1:-1] + x[:, :-2]
    return (d2 * d2).mean(1) / 6.0


@functools.lru_cache(maxsize=16)
def _quadratic_end_weights_np(H: int) -> np.ndarray:
    t = np.arange(H, dtype=np.float64) - (H - 1)
    return np.linalg.pinv(np.stack([np.ones(H), t, t * t], axis=1))[0]


def _quadratic_end_weights(H: int, like) -> torch.Tensor:
    """Weights (H,) whose dot product with H samples is the least-squares parabola's value at the last one."""
    return torch.tensor(_quadratic_end_weights_np(H), dtype=like.dtype, device=like.device)


def window_estimate(rows, g, c_thrust, drag, mixer, gyro, bias, dt: float):
    """The observer over a window ``(B, H, 17)``, ``H >= 3``: ``(d, v, w)`` = the disturbance (B, 3), m/s² in
    the body frame of the last row, and the last row's velocity (m/s world) and body rates (rad/s body) as
    estimated from the whole window.

    Velocity: the residual ``r_k = v_k - dt Σ_{j<k} a_j`` of the measured world velocity against the nominal
    model's accelerations ``a_j`` (rows ``j < k``; the last row's u is not used) is fitted with a straight
    line in time by least squares. Its slope is the disturbance, shrunk by its own standard error
    (:data:`OBSERVER_SHRINK`): a slope within the noise of 20 noisy rows is no evidence of a force. A
    forecast holds it constant: a thrust-to-mass ratio unlike the fitted one, and slowly varying wind. The
    line's value at the last row (its slope not shrunk: a shrunk one would bias the end point by the slope
    times half the window), plus the model's accelerations, estimates the last velocity (an end-point
    variance 0.19 of one sample's at H = 20); it replaces the measurement in proportion to how much of the
    scatter about the line is white measurement noise (from second differences), so a window the line does
    not fit keeps its measurement. Body rates: the same residual ``ω_k - dt Σ_{j<k} ω̇_j`` fitted with a
    parabola (the commanded torques curve it within 0.2 s), its value at the last row; no held term."""
    B, H, _ = rows.shape
    flat = rows.reshape(B * H, -1)
    f, w_dot = body_accelerations(flat, c_thrust, drag, mixer, gyro, bias)
    a = (g + quat.rotate(flat[:, state.Q], f)).reshape(B, H, 3)

    def before(x):  # Σ_{j<k} x_j for each k
        return nn.functional.pad(torch.cumsum(x[:, :-1], dim=1), (0, 0, 1, 0))

    sum_a = before(a)
    slope, var, mean, k_last, scatter = _line_fit(rows[..., state.V] - dt * sum_a, dt)
    v_fit = mean + slope * k_last + dt * sum_a[:, -1]  # the line's own slope: an unbiased end point
    keep = 1.0 - OBSERVER_SHRINK ** 2 * var.sum(1, keepdim=True) / (slope * slope).sum(1, keepdim=True).clamp_min(1e-12)
    slope = slope * keep.clamp_min(0.0)
    trust = (_white_variance(rows[..., state.V]) / scatter.clamp_min(1e-12)).clamp(0.0, 1.0)
    v_last = rows[:, -1, state.V]
    v = v_last + trust * (v_fit - v_last)
    sum_w = before(w_dot.reshape(B, H, 3))
    weights = _quadratic_end_weights(int(H), rows).view(1, H, 1)
    w = ((rows[..., state.W] - dt * sum_w) * weights).sum(1) + dt * sum_w[:, -1]
    return quat.rotate_inverse(rows[:, -1, state.Q], slope), v, w


def observed_start(rows, v, w):
    """``rows`` with the last row's velocity and body rates replaced by the observer's estimates."""
    last = rows[:, -1:].clone()
    last[..., state.V] = v.unsqueeze(1)
    last[..., state.W] = w.unsqueeze(1)
    return torch.cat([rows[:, :-1], last], dim=1)


class NominalPhysics(nn.Module):
    """Rigid-body quadrotor with linear drag (coefficients from :func:`fit_physics`); with
    ``observer_history`` H, started from the observer's state estimate and with its disturbance
    (:func:`window_estimate` over the last H rows of the forecast's history; :func:`lhdyn_ros.rollout.unroll`
    applies :meth:`observe`)."""

    def __init__(self, dt: float, params: dict, observer_history: int = 0):
        super().__init__()
        observer = observer_history > 0
        self.cfg = BaselineConfig("physics + observer" if observer else "nominal physics", float(dt),
                                  history=observer_history if observer else 1, observer=observer)
        self.dt = self.cfg.dt
        self.params = {k: np.asarray(v, dtype=np.float64).tolist() for k, v in params.items()}
        for k in ("g", "c_thrust", "drag", "mixer", "gyro", "bias"):
            self.register_buffer(k, torch.tensor(params[k], dtype=torch.float32))

    def observe(self, rows):
        """``(rows with the estimated last state, dt d (B, 3))`` of :func:`window_estimate` over ``rows``."""
        d, v, w = window_estimate(rows, self.g, self.c_thrust, self.drag, self.mixer, self.gyro, self.bias,
                                  self.dt)
        return observed_start(rows, v, w), d * self.dt

    def forward(self, rows, att_rows=None, disturbance=None):
        last = rows[:, -1]
        v, q, w = last[:, state.V], last[:, state.Q], last[:, state.W]
        f_body, w_dot = body_accelerations(last, self.c_thrust, self.drag, self.mixer, self.gyro, self.bias)
        if self.cfg.observer:
            d = self.observe(rows)[1] if disturbance is None else disturbance
            f_body = f_body + d / self.dt
        a = self.g + quat.rotate(q, f_body)
        v_next = v + a * self.dt
        w_next = w + w_dot * self.dt
        q_next = quat.integrate_body_rates(q, 0.5 * (w + w_next), self.dt)
        return torch.cat([v_next, q_next, w_next], dim=1)


def fit_physics(flights, dt: float, max_samples: int = 200_000, seed: int = 0) -> dict:
    """Least-squares fit of :class:`NominalPhysics`' coefficients on ``flights`` (finite differences)."""
    xs, ys = [], []
    for f in flights:
        r = np.asarray(f.rows, dtype=np.float64)
        if len(r) < 2:
            continue
        xs.append(r[:-1])
        ys.append(r[1:])
    if not xs:
        raise ValueError("no flight with two or more samples to fit the physics baseline on")
    x, y = np.concatenate(xs), np.concatenate(ys)
    if len(x) > max_samples:
        pick = np.random.default_rng(seed).choice(len(x), max_samples, replace=False)
        x, y = x[pick], y[pick]
    v, q, w = x[:, state.V], x[:, state.Q], x[:, state.W]
    u2 = (x[:, state.U] * state.U_SCALE) ** 2
    a = (y[:, state.V] - v) / dt
    w_dot = (y[:, state.W] - w) / dt
    # linear part: a = g + c * R e3 s - sum_j d_j R e_j (R^T v)_j
    n = len(x)
    eye = np.eye(3)
    cols_r = [quat.rotate(q, np.broadcast_to(eye[j], (n, 3))) for j in range(3)]  # R e_j, (n, 3)
    v_body = quat.rotate_inverse(q, v)
    design = np.zeros((n, 3, 7))
    design[:, :, 0:3] = eye
    design[:, :, 3] = cols_r[2] * u2.sum(1, keepdims=True)
    for j in range(3):
        design[:, :, 4 + j] = -cols_r[j] * v_body[:, j:j + 1]
    sol, *_ = np.linalg.lstsq(design.reshape(-1, 7), a.reshape(-1), rcond=None)
    # angular part, one regression per axis: w_dot_i = A_i . u2 + k_i gyro_i + b_i
    g = _gyro(w)
    mixer, gyro, bias = np.zeros((3, 4)), np.zeros(3), np.zeros(3)
    for i in range(3):
        d = np.column_stack([u2, g[:, i], np.ones(n)])
        s, *_ = np.linalg.lstsq(d, w_dot[:, i], rcond=None)
        mixer[i], gyro[i], bias[i] = s[:4], s[4], s[5]
    return {"g": sol[0:3], "c_thrust": float(sol[3]), "drag": sol[4:7], "mixer": mixer, "gyro": gyro,
            "bias": bias}
