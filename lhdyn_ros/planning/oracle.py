"""The oracle dynamics: the closed loop's own plant physics as a :class:`lhdyn_ros.planning.dynamics.Dynamics`.

A benchmark tool for an upper bound, not a model to fly with: it is RotorPy's multirotor (frame drag, rotor
drag, translational lift, flapping moment, first-order motor lag; :class:`rotorpy.vehicles.multirotor.Multirotor`
``_s_dot_fn`` with ``aero=True``) for the vehicle's exact parameters, integrated like the plant
(:class:`lhdyn_ros.planning.plant.Plant`: fixed-step RK4 at 400 Hz, the quaternion renormalised after each
step), with the plan's controls commanded the way the lockstep loop commands them (each 2.5 ms step the
control ``tau_m`` ahead, :func:`lhdyn_ros.planning.plant.command_index`). Compiled by Numba (a loop over
the K candidates), so a plan on it takes about as long as one on the learned model.

What it does not know, so that it gets the same information as the learned and fitted models: the start is
the history's last row (the noisy measurement, rotor speeds as measured), and the wind is either zero over
the horizon (``wind_known=False``) or the true wind at the plan's start held constant (``wind_known=True``,
given by the loop through :meth:`OracleDynamics.observe_plant`). What is left between its forecast and the
flight: the measurement noise of that row, the wind's change over the horizon (gusts), and the planner.

Frames and units: world z up, q = (w, x, y, z) body → world in rows (the RotorPy state inside is (x, y, z, w)),
body rates rad/s, rotor speeds rad/s.
"""
from __future__ import annotations

import math

import numba
import numpy as np

from .. import state
from .plant import PHYSICS_HZ, command_index

TICK = state.DT  # s, one model step (the odometry period)


@numba.njit(cache=True)
def _s_dot(s, cmd, p, J, J_inv, rotors, dirs, wind, out, R, air, f, m):
    """RotorPy's ``Multirotor._s_dot_fn`` (aero on, no ground) for one packed state ``s`` (17,) ``[x, v world,
    q (x, y, z, w), ω body, rotor speeds]`` under commands ``cmd`` (4,) rad/s; the derivative into ``out``
    (``R`` (3, 3), ``air``, ``f``, ``m`` (3,): scratch)."""
    mass, g, k_eta, k_m, k_h, k_flap, tau_m = p[0], p[1], p[2], p[3], p[4], p[5], p[6]
    qx, qy, qz, qw = s[6], s[7], s[8], s[9]
    n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)  # the rotation uses the unit quaternion
    x, y, z, c = qx / n, qy / n, qz / n, qw / n
    R[0, 0] = 1 - 2 * (y * y + z * z)
    R[0, 1] = 2 * (x * y - z * c)
    R[0, 2] = 2 * (x * z + y * c)
    R[1, 0] = 2 * (x * y + z * c)
    R[1, 1] = 1 - 2 * (x * x + z * z)
    R[1, 2] = 2 * (y * z - x * c)
    R[2, 0] = 2 * (x * z - y * c)
    R[2, 1] = 2 * (y * z + x * c)
    R[2, 2] = 1 - 2 * (x * x + y * y)
    w0, w1, w2 = s[10], s[11], s[12]
    # body airspeed Rᵀ (v - wind)
    for i in range(3):
        air[i] = R[0, i] * (s[3] - wind[0]) + R[1, i] * (s[4] - wind[1]) + R[2, i] * (s[5] - wind[2])
    speed = math.sqrt(air[0] * air[0] + air[1] * air[1] + air[2] * air[2])
    for i in range(3):
        f[i] = -speed * p[7 + i] * air[i]  # frame drag at the centre of mass
        m[i] = 0.0
    for r in range(4):
        om = s[13 + r]
        rx, ry, rz = rotors[r, 0], rotors[r, 1], rotors[r, 2]
        lx = air[0] + w1 * rz - w2 * ry  # airspeed at the hub: air + ω × r
        ly = air[1] + w2 * rx - w0 * rz
        lz = air[2] + w0 * ry - w1 * rx
        fx = -om * p[10] * lx  # rotor drag (H force)
        fy = -om * p[11] * ly
        fz = -om * p[12] * lz + k_eta * om * om + k_h * (lx * lx + ly * ly)  # + thrust, translational lift
        f[0] += fx
        f[1] += fy
        f[2] += fz
        m[0] += ry * fz - rz * fy - k_flap * om * ly  # r × F + flapping moment -k_flap Ω (l × e_z)
        m[1] += rz * fx - rx * fz + k_flap * om * lx
        m[2] += rx * fy - ry * fx + dirs[r] * k_m * om * om
    for i in range(3):
        out[i] = s[3 + i]
        out[3 + i] = (R[i, 0] * f[0] + R[i, 1] * f[1] + R[i, 2] * f[2]) / mass
    out[5] -= g
    out[6] = 0.5 * (qw * w0 - qz * w1 + qy * w2)  # ½ G(q)ᵀ ω on the unnormalised q
    out[7] = 0.5 * (qz * w0 + qw * w1 - qx * w2)
    out[8] = 0.5 * (-qy * w0 + qx * w1 + qw * w2)
    out[9] = 0.5 * (-qx * w0 - qy * w1 - qz * w2)
    j0 = J[0, 0] * w0 + J[0, 1] * w1 + J[0, 2] * w2
    j1 = J[1, 0] * w0 + J[1, 1] * w1 + J[1, 2] * w2
    j2 = J[2, 0] * w0 + J[2, 1] * w1 + J[2, 2] * w2
    t0 = m[0] - (w1 * j2 - w2 * j1)
    t1 = m[1] - (w2 * j0 - w0 * j2)
    t2 = m[2] - (w0 * j1 - w1 * j0)
    for i in range(3):
        out[10 + i] = J_inv[i, 0] * t0 + J_inv[i, 1] * t1 + J_inv[i, 2] * t2
    for r in range(4):
        out[13 + r] = (cmd[r] - s[13 + r]) / tau_m


@numba.njit(cache=True)
def _rollout(s0, controls, offsets, h, p, J, J_inv, rotors, dirs, wind, out):
    """Each candidate k from ``s0`` (17,): per model step j, one RK4 step of ``h`` s per entry of ``offsets``
    with the command ``controls[k, min(j + offset, T - 1)]``, the quaternion renormalised after each; the
    state after step j into ``out[k, j]`` ((K, T, 13), quaternion (w, x, y, z))."""
    K, T = controls.shape[0], controls.shape[1]
    k1, k2, k3, k4 = np.empty(17), np.empty(17), np.empty(17), np.empty(17)
    s, tmp = np.empty(17), np.empty(17)
    R, air, f, m = np.empty((3, 3)), np.empty(3), np.empty(3), np.empty(3)
    for k in range(K):
        s[:] = s0
        for j in range(T):
            for off in offsets:
                cmd = controls[k, min(j + off, T - 1)]
                _s_dot(s, cmd, p, J, J_inv, rotors, dirs, wind, k1, R, air, f, m)
                for i in range(17):
                    tmp[i] = s[i] + 0.5 * h * k1[i]
                _s_dot(tmp, cmd, p, J, J_inv, rotors, dirs, wind, k2, R, air, f, m)
                for i in range(17):
                    tmp[i] = s[i] + 0.5 * h * k2[i]
                _s_dot(tmp, cmd, p, J, J_inv, rotors, dirs, wind, k3, R, air, f, m)
                for i in range(17):
                    tmp[i] = s[i] + h * k3[i]
                _s_dot(tmp, cmd, p, J, J_inv, rotors, dirs, wind, k4, R, air, f, m)
                for i in range(17):
                    s[i] = s[i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
                n = math.sqrt(s[6] * s[6] + s[7] * s[7] + s[8] * s[8] + s[9] * s[9])
                for i in range(6, 10):
                    s[i] /= n
            for i in range(6):
                out[k, j, i] = s[i]
            out[k, j, 6] = s[9]
            out[k, j, 7] = s[6]
            out[k, j, 8] = s[7]
            out[k, j, 9] = s[8]
            for i in range(3):
                out[k, j, 10 + i] = s[10 + i]


class OracleDynamics:
    """The plant's physics for the vehicle of ``params`` (a RotorPy parameter dict,
    :func:`lhdyn_ros.data.simulate.vehicle_params`); see the module doc. ``lead``: how far ahead (s) the loop
    commands the plan (default the motor time constant, as :func:`lhdyn_ros.planning.fly.fly` does)."""

    history = state.HISTORY

    def __init__(self, params: dict, wind_known: bool = False, lead: float | None = None,
                 name: str | None = None):
        p = params
        self.name = name or ("oracle-wind" if wind_known else "oracle")
        self.dt = TICK
        self.wind_known = bool(wind_known)
        self.wind = np.zeros(3)  # m/s world, held over a rollout
        self.mass = float(p["mass"])
        self.J = np.array([[p["Ixx"], p["Ixy"], p["Ixz"]], [p["Ixy"], p["Iyy"], p["Iyz"]],
                           [p["Ixz"], p["Iyz"], p["Izz"]]], dtype=np.float64)
        self.J_inv = np.linalg.inv(self.J)
        self.c_D = np.array([p.get("c_Dx", 0.0), p.get("c_Dy", 0.0), p.get("c_Dz", 0.0)])
        self.k_eta, self.k_m = float(p["k_eta"]), float(p["k_m"])
        self.k_rotor = np.array([p.get("k_d", 0.0), p.get("k_d", 0.0), p.get("k_z", 0.0)])
        self.k_h, self.k_flap = float(p.get("k_h", 0.0)), float(p.get("k_flap", 0.0))
        self.tau_m = float(p["tau_m"])
        self.dirs = np.asarray(p["rotor_directions"], dtype=np.float64)
        self.rotors = np.array([p["rotor_pos"][k] for k in p["rotor_pos"]], dtype=np.float64)  # (4, 3) body m
        if self.rotors.shape != (4, 3):
            raise ValueError(f"the oracle needs 4 rotors, the vehicle has {len(self.rotors)}")
        self.g = -state.GRAVITY[2]
        # the kernel's scalars: mass, g, k_eta, k_m, k_h, k_flap, tau_m, c_D (3), k_rotor (3)
        self._scalars = np.concatenate([[self.mass, self.g, self.k_eta, self.k_m, self.k_h, self.k_flap,
                                         self.tau_m], self.c_D, self.k_rotor]).astype(np.float64)
        self.u_min = np.full(4, float(p["rotor_speed_min"]))
        self.u_max = np.full(4, float(p["rotor_speed_max"]))
        self.u_hover = np.full(4, math.sqrt(self.mass * self.g / (4.0 * self.k_eta)))
        self.h = 1.0 / PHYSICS_HZ
        self.sub = int(round(TICK / self.h))
        lead = self.tau_m if lead is None else float(lead)
        # the control index offset each physics step of a model step commands (the loop's rule)
        self._offsets = np.array([command_index(i * self.h, lead, TICK) for i in range(self.sub)],
                                 dtype=np.int64)
        self.calls = 0
        self.rollouts = 0

    # ------------------------------------------------------------------------------------------ the loop
    def observe_plant(self, plant) -> None:
        """Called by the lockstep loop before each plan: with ``wind_known``, take the true wind now."""
        if self.wind_known:
            self.wind = np.asarray(plant.wind_velocity(), dtype=np.float64).reshape(3).copy()

    # ------------------------------------------------------------------------------------------ contract
    def rollout(self, history_rows, controls) -> np.ndarray:
        """(K, T, 13) states ``[p, v, q (w, x, y, z), ω]`` after each 10 ms step from the history's last row
        under ``controls`` (K, T, 4) rad/s, clipped to the motor limits like the plant's commands."""
        rows = np.asarray(history_rows, dtype=np.float64)
        controls = np.clip(np.asarray(controls, dtype=np.float64), self.u_min, self.u_max)
        if rows.ndim != 2 or rows.shape[1] != state.ROW_DIM or controls.ndim != 3 or controls.shape[2] != 4:
            raise ValueError(f"oracle rollout: history {rows.shape} must be (H, 17), controls {controls.shape} "
                             "(K, T, 4)")
        K, T, _ = controls.shape
        self.calls += 1
        self.rollouts += K
        last = rows[-1]
        s0 = np.concatenate([last[0:6], last[state.Q][[1, 2, 3, 0]], last[state.W], last[state.U]])
        out = np.empty((K, T, state.STATE_DIM))
        _rollout(s0, np.ascontiguousarray(controls), self._offsets, self.h, self._scalars, self.J, self.J_inv,
                 self.rotors, self.dirs, self.wind.astype(np.float64), out)
        return out

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r}, mass={self.mass:g} kg, tau_m={self.tau_m:g} s)"
