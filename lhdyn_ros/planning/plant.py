"""The simulated vehicle a planner flies: RotorPy's multirotor with aerodynamic drag, rotor drag and motor lag,
wind, integrated with fixed-step RK4 at 400 Hz, measured like the simulator's recorded flights.

The pieces are :mod:`lhdyn_ros.data.simulate`'s (vehicle presets, wind kinds, the initial state on a
reference, the RK4 step, the divergence test, the noise model), so a closed-loop flight is the same physics
as the flights the models were trained on. Frames and units as :mod:`lhdyn_ros.state`: world z up, q =
(w, x, y, z) body → world, body rates rad/s, rotor speeds rad/s.
"""
from __future__ import annotations

import math

import numpy as np

from .. import quaternion as quat
from .. import state
from ..data import simulate

#: physics rate, Hz (the simulator's)
PHYSICS_HZ = simulate.PHYSICS_HZ


def command_index(since_plan_s: float, lead_s: float, tick: float = state.DT) -> int:
    """Index of a plan's control to command ``since_plan_s`` s after the plan's time base, for motors that lag
    their command by ``lead_s`` s: control j is the rotor speed over ``[j·tick, (j+1)·tick)``, so the command
    is the control ``lead_s`` ahead (the first-order lag's inverse to first order); never below 0."""
    return max(0, int(math.floor((since_plan_s + lead_s) / tick + 1e-9)))


class Plant:
    """One simulated quadrotor.

    ``vehicle``: a preset of :data:`lhdyn_ros.data.simulate.VEHICLES` (each factor randomised by ``±
    spread``); ``wind``: one of :data:`lhdyn_ros.data.simulate.WINDS`; ``noise_scale``: the measurement noise
    as a multiple of :data:`lhdyn_ros.data.simulate.NOISE`; ``reference``: a
    :class:`lhdyn_ros.planning.reference.Reference` to start on (its position, velocity and flatness attitude
    at t = 0), else hovering at the origin. The same ``seed`` gives the same wind and noise.
    """

    def __init__(self, vehicle: str = "hummingbird", wind: str = "none", noise_scale: float = 1.0, seed: int = 0,
                 reference=None, spread: float = 0.0):
        from rotorpy.vehicles.multirotor import Multirotor

        rng = np.random.default_rng([int(seed), 23])
        np.random.seed(int(rng.integers(2 ** 31)))  # Dryden gusts draw from numpy's global generator
        self.params = simulate.vehicle_params(vehicle, spread, rng)
        self.vehicle = Multirotor(self.params, aero=True)
        self.dt = 1.0 / PHYSICS_HZ
        self.wind = simulate.make_wind(wind, rng, self.dt)
        self.noise = simulate.scaled_noise(noise_scale)
        self._noise_rng = np.random.default_rng([int(seed), 29])
        if reference is not None:
            flat = reference.flat(0.0)
        else:
            flat = {"x": np.zeros(3), "x_dot": np.zeros(3), "x_ddot": np.zeros(3), "yaw": 0.0}
        self.s = self.vehicle._pack_state(simulate._initial_state(self.vehicle, flat))
        self.t = 0.0
        self._k = 0
        self.crashed = False
        self.u_min = float(self.vehicle.rotor_speed_min)
        self.u_max = float(self.vehicle.rotor_speed_max)
        self.u_hover = float(self.s[16])  # the initial state's rotor speeds: hover thrust (flatness)

    # -------------------------------------------------------------------------------------------- motion
    def step(self, cmd, seconds: float) -> None:
        """Hold the rotor speed command ``cmd`` (4,) rad/s (clipped to the vehicle's limits; a non-finite
        one is refused) for ``seconds`` (whole physics steps, at least one)."""
        cmd = np.asarray(cmd, dtype=np.float64).reshape(4)
        if not np.all(np.isfinite(cmd)):
            raise ValueError(f"non-finite rotor speed command {cmd}")
        cmd = np.clip(cmd, self.u_min, self.u_max)
        for _ in range(max(1, int(round(seconds / self.dt)))):
            if self.crashed:
                break
            st = self.vehicle._unpack_state(self.s)
            self.s[13:16] = self.wind.update(self.t, st["x"])
            self.s = simulate.rk4_step(self.vehicle, self.s, cmd, self.t, self.dt)
            self._k += 1
            self.t = self._k * self.dt
            if simulate.diverged(self.s):
                self.crashed = True

    # ----------------------------------------------------------------------------------------- measures
    def truth(self) -> np.ndarray:
        """(17,) row of the true state and rotor speeds (:mod:`lhdyn_ros.state` layout)."""
        s = self.s
        return np.concatenate([s[0:3], s[3:6], quat.from_xyzw(s[6:10]), s[10:13], s[16:20]])

    def measure(self) -> np.ndarray:
        """(17,) row as the odometry and motor topics would give it: position + noise, attitude rotated by a
        small random rotation, body twist + noise expressed in the world by the measured attitude, body rates
        + noise, rotor speeds + noise (never below 0)."""
        n, rng = self.noise, self._noise_rng
        row = self.truth()
        q_true = row[state.Q]
        q = quat.normalize(quat.multiply(q_true, quat.exp(rng.normal(0.0, n.theta, 3))))
        v_body = quat.rotate_inverse(q_true, row[state.V]) + rng.normal(0.0, n.v, 3)
        out = row.copy()
        out[state.P] += rng.normal(0.0, n.p, 3)
        out[state.Q] = q
        out[state.V] = quat.rotate(q, v_body)
        out[state.W] += rng.normal(0.0, n.w, 3)
        out[state.U] = np.maximum(row[state.U] + rng.normal(0.0, n.u, 4), 0.0)
        return out

    def wind_velocity(self) -> np.ndarray:
        """The wind now, m/s world."""
        return self.s[13:16].copy()

    def rotorpy_state(self, row=None) -> dict:
        """A RotorPy state dict (what its SE(3) controller reads) of ``row`` (default: the truth)."""
        row = self.truth() if row is None else row
        return {"x": row[state.P], "v": row[state.V], "q": quat.to_xyzw(row[state.Q]), "w": row[state.W],
                "wind": np.zeros(3), "rotor_speeds": row[state.U]}
