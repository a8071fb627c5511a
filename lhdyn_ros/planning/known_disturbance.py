"""A model told the current disturbance: a benchmark bound on what a better disturbance observer gives it.

The physics and learned models hold a disturbance over each forecast: the specific force their physics prior
leaves unexplained, estimated by the observer from the last 20 noisy rows (:meth:`lhdyn_ros.model.
DynamicsModel.observe`), so it lags the wind by about half the window and carries the measurement noise.
:class:`KnownDisturbance` flies the same model with that estimate replaced by the simulator's own value at
the plan's start: RotorPy's acceleration at the true state (its ``_s_dot_fn``, the current rotor speeds and
wind) minus the prior's, in the body frame, held over the horizon as the estimate is. Everything else is the
model's: its start (the observer's estimate of the last velocity and body rates from the noisy rows), its
network, its prior. Lockstep only: the loop hands it the plant (:meth:`KnownDisturbance.observe_plant`).

What it leaves between the forecast and the flight: how the disturbance changes over the horizon (gusts, and
the aerodynamic force's dependence on the airspeed and the rotor speeds, which the held term does not follow)
and the model's own error. The rollout runs eagerly (the streamed step of :func:`lhdyn_ros.rollout.
stream_step`, about 0.1 s per 10 x 50 candidates here), so a flight takes minutes.

Frames and units: rows in the :mod:`lhdyn_ros.state` layout (world z up, q = (w, x, y, z) body -> world, body
rates rad/s, rotor speeds rad/s); the disturbance is the model's ``dt d_a`` (m/s per step, body frame).
"""
from __future__ import annotations

import numpy as np
import torch

from .. import quaternion as quat
from .. import rollout, state


class KnownDisturbance:
    """``base`` (an :class:`lhdyn_ros.planning.dynamics.EngineDynamics` of a model with an observer) with its
    held disturbance replaced by the plant's current one (``source="plant"``), or by its own observer's
    estimate (``source="observer"``: the base model itself, rolled out eagerly; for checking)."""

    def __init__(self, base, source: str = "plant"):
        if not rollout.observes(base.model):
            raise ValueError(f"{base.name}: the model has no observer, so there is no disturbance to replace")
        if source not in ("plant", "observer"):
            raise ValueError(f"source must be plant or observer, not {source!r}")
        self.base, self.model, self.source = base, base.model, source
        self.name = f"{base.name}-known-disturbance"
        self.dt, self.history, self.path = base.dt, base.history, base.path
        self.u_hover, self.u_min, self.u_max = base.u_hover, base.u_min, base.u_max
        self.disturbance = torch.zeros(1, 3)  # dt d_a, body frame, of the last observe_plant

    def observe_plant(self, plant) -> None:
        """Called by the lockstep loop before each plan: the plant's residual specific force now."""
        m = self.model
        s = np.asarray(plant.s, dtype=np.float64)
        accel = plant.vehicle._s_dot_fn(plant.t, s.copy(), s[16:20].copy())[3:6]  # m/s², world
        row = torch.as_tensor(plant.truth(), dtype=torch.float32).reshape(1, -1)
        specific = quat.rotate_inverse(row[:, state.Q], torch.as_tensor(accel, dtype=torch.float32).reshape(1, 3)
                                       - m.prior_g)  # the plant's specific force, body frame
        self.disturbance = specific * m.cfg.dt - m.prior_increment(row)[:, 0:3]  # less the prior's (dt f)

    @torch.no_grad()
    def rollout(self, history_rows, controls) -> np.ndarray:
        """(K, T, 13) under the candidate convention of :meth:`lhdyn_ros.engine.ForecastEngine.
        forecast_candidates`, the held disturbance the plant's (or the observer's)."""
        from ..engine import candidate_inputs

        m = self.model
        hist, fut = candidate_inputs(history_rows, torch.as_tensor(np.asarray(controls), dtype=torch.float32))
        rows, extra = rollout.observe(m, hist)
        dist = extra["disturbance"] if self.source == "observer" else self.disturbance.expand(len(rows), 3)
        caches = m.stream_state(len(rows))
        for j in range(rows.shape[1] - m.cfg.receptive_field, rows.shape[1] - 1):  # the window before its last row
            caches = m.push(caches, m.features(rows[:, j]))[2]
        row, out = rows[:, -1], []
        for i in range(fut.shape[1]):
            row, caches = rollout.stream_step(m, row, fut[:, i], caches, dist)
            out.append(row[:, :state.STATE_DIM])
        return torch.stack(out, dim=1).double().numpy()

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.base!r}, source={self.source!r})"
