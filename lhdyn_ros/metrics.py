"""The evaluation metrics of §V-C, written once (NumPy, vectorised over windows and steps).

For a forecast of ``T`` steps from one window (``pred`` and ``truth`` are ``[p, v, q, w]`` per step):

- ``dv = 1/T Σ_i ‖v_i - v̂_i‖²`` [m²/s²] and ``dw = 1/T Σ_i ‖ω_i - ω̂_i‖²`` [rad²/s²]: the squared error
  norm, averaged over the horizon (the paper's δ_z, split into its linear and angular parts).
- ``dq = 1/T Σ_i θ_i`` [rad] with ``θ_i = atan(‖vec(q_gt ⊗ q̂⁻¹)‖ / |w(q_gt ⊗ q̂⁻¹)|)``
  (:func:`lhdyn_ros.quaternion.error_angle`). θ is **half** the rotation angle between the attitudes:
  a forecast off by a rotation of α rad has θ = α/2.
- ``dp = 1/T Σ_i ‖p_i - p̂_i‖`` [m]: mean position error of the integrated velocity; ``dp_final`` the
  error at the last step.

Each is averaged over all windows of a flight (per-flight rows) and over all windows of all flights
(the overall row).
"""
from __future__ import annotations

import numpy as np

from . import quaternion as quat
from . import state

METRICS = ("dv", "dw", "dq", "dp", "dp_final")


def step_errors(pred, truth) -> dict:
    """Per-window, per-step errors: ``(B, T)`` arrays ``ev`` (‖Δv‖²), ``ew`` (‖Δω‖²), ``eq`` (θ, rad), ``ep``
    (‖Δp‖, m). ``pred``, ``truth``: (B, T, >= 13) ``[p, v, q, w, ...]``."""
    pred = np.asarray(pred, dtype=np.float64)
    truth = np.asarray(truth, dtype=np.float64)
    return {
        "ev": np.sum((truth[..., state.V] - pred[..., state.V]) ** 2, axis=-1),
        "ew": np.sum((truth[..., state.W] - pred[..., state.W]) ** 2, axis=-1),
        "eq": quat.error_angle(truth[..., state.Q], pred[..., state.Q]),
        "ep": np.linalg.norm(truth[..., state.P] - pred[..., state.P], axis=-1),
    }


def window_metrics(pred, truth) -> dict:
    """Per-window metrics (each (B,)): dv, dw, dq, dp (means over the horizon) and dp_final."""
    return _from_steps(step_errors(pred, truth))


def _from_steps(e: dict) -> dict:
    return {"dv": e["ev"].mean(-1), "dw": e["ew"].mean(-1), "dq": e["eq"].mean(-1), "dp": e["ep"].mean(-1),
            "dp_final": e["ep"][:, -1]}


def window_metrics_loop(pred, truth) -> dict:
    """The same as :func:`window_metrics`, one window and one step at a time (a reference for tests)."""
    pred = np.asarray(pred, dtype=np.float64)
    truth = np.asarray(truth, dtype=np.float64)
    out = {k: [] for k in METRICS}
    for b in range(pred.shape[0]):
        sv = sw = sq = sp = 0.0
        steps = pred.shape[1]
        for i in range(steps):
            x, y = truth[b, i], pred[b, i]
            sv += float(sum((x[3 + j] - y[3 + j]) ** 2 for j in range(3)))
            sw += float(sum((x[10 + j] - y[10 + j]) ** 2 for j in range(3)))
            d = quat.multiply(x[6:10], quat.conjugate(y[6:10]))
            sq += float(np.arctan(np.linalg.norm(d[1:]) / abs(d[0]))) if d[0] != 0 else np.pi / 2
            dp = float(np.sqrt(sum((x[j] - y[j]) ** 2 for j in range(3))))
            sp += dp
        for k, v in zip(METRICS, (sv / steps, sw / steps, sq / steps, sp / steps, dp)):
            out[k].append(v)
    return {k: np.array(v) for k, v in out.items()}


class Accumulator:
    """Running sums of per-window metrics and per-step error curves for one group (a flight, or all)."""

    def __init__(self):
        self.n = 0
        self.sums = {k: 0.0 for k in METRICS}
        self.maxes = {k: 0.0 for k in METRICS}
        self.curves = None  # dict of (T,) sums over windows of ev, ew, eq, ep

    def add(self, pred, truth) -> None:
        e = step_errors(pred, truth)
        w = _from_steps(e)
        self.n += len(w["dv"])
        for k in METRICS:
            self.sums[k] += float(w[k].sum())
            self.maxes[k] = max(self.maxes[k], float(w[k].max(initial=0.0)))
        sums = {k: v.sum(0) for k, v in e.items()}
        self.curves = sums if self.curves is None else {k: self.curves[k] + sums[k] for k in sums}

    def merge(self, other: Accumulator) -> None:
        if other.n == 0:
            return
        self.n += other.n
        for k in METRICS:
            self.sums[k] += other.sums[k]
            self.maxes[k] = max(self.maxes[k], other.maxes[k])
        if self.curves is None:
            self.curves = {k: v.copy() for k, v in other.curves.items()}
        else:
            self.curves = {k: self.curves[k] + other.curves[k] for k in self.curves}

    def result(self) -> dict:
        """Means over windows, plus ``windows`` and the mean per-step curves (lists)."""
        if self.n == 0:
            return {"windows": 0}
        out = {k: self.sums[k] / self.n for k in METRICS}
        out["windows"] = self.n
        out["per_step"] = {k: (v / self.n).tolist() for k, v in self.curves.items()}
        return out
