"""Small synthetic quadrotor flights for the learning-core tests (no simulator needed).

A rigid body with linear drag driven by motor speeds around hover plus a few random sinusoids, integrated
with :class:`lhdyn_ros.baselines.NominalPhysics` itself at 100 Hz (so the physics baseline can recover the
exact coefficients), with optional measurement noise.
"""
import numpy as np
import torch

from lhdyn_ros import state
from lhdyn_ros.baselines import NominalPhysics
from lhdyn_ros.data.flight import Flight, write_dataset

DT = state.DT
HOVER = 0.55  # krad/s: motor speed that balances gravity below
PARAMS = {
    "g": [0.0, 0.0, -9.81],
    "c_thrust": 9.81 / (4 * HOVER ** 2),
    "drag": [0.3, 0.3, 0.15],
    "mixer": [[0.0, 40.0, 0.0, -40.0], [-40.0, 0.0, 40.0, 0.0], [8.0, -8.0, 8.0, -8.0]],
    "gyro": [0.1, -0.1, 0.0],
    "bias": [0.0, 0.0, 0.0],
}


def make_flight(name, seconds, seed, split="train", noise=0.0, params=None):
    """One flight of :class:`NominalPhysics` with ``params`` (default :data:`PARAMS`; the controller always
    uses PARAMS' allocation)."""
    rng = np.random.default_rng(seed)
    n = int(seconds / DT)
    t = np.arange(n) * DT
    model = NominalPhysics(DT, PARAMS if params is None else params)
    # excitation: smooth angular-acceleration commands and collective thrust changes, zero mean
    excite = np.zeros((n, 4))
    for _ in range(3):
        amp = rng.uniform(0.5, 3.0, size=4) * np.array([1, 1, 0.5, 0.0])
        amp[3] = rng.uniform(0.5, 2.0)
        f = rng.uniform(0.3, 2.0)
        excite += amp * np.sin(2 * np.pi * f * t[:, None] + rng.uniform(0, 2 * np.pi, size=4))
    mixer = np.asarray(PARAMS["mixer"])
    alloc = np.linalg.pinv(np.vstack([mixer, np.full(4, PARAMS["c_thrust"])]))  # [w_dot; a_z] -> u^2
    rows = np.zeros((n, 17))
    rows[0, state.Q] = [1, 0, 0, 0]
    rows[0, state.V] = rng.normal(0, 0.3, 3)
    with torch.no_grad():
        for k in range(n):
            if k > 0:  # state k from row k-1 (state and control at k-1)
                prev = torch.tensor(rows[k - 1:k], dtype=torch.float32)[:, None]
                vqw = model(prev)[0].double().numpy()
                rows[k, state.P] = rows[k - 1, state.P] + 0.5 * DT * (rows[k - 1, state.V] + vqw[0:3])
                rows[k, 3:13] = vqw
            q, w = rows[k, state.Q], rows[k, state.W]
            w_dot = -30.0 * np.sign(q[0]) * q[1:] - 6.0 * w + excite[k, :3]  # attitude PD + excitation
            a_z = 9.81 + excite[k, 3] - 1.0 * rows[k, 5]
            u2 = alloc @ np.concatenate([w_dot, [a_z]])
            rows[k, state.U] = np.sqrt(np.clip(u2, 0.05, None)) / state.U_SCALE
    if noise:
        rows[:, state.V] += rng.normal(0, noise, (n, 3))
        rows[:, state.W] += rng.normal(0, noise, (n, 3))
    return Flight.from_arrays(name, t, rows[:, state.P], rows[:, state.V], rows[:, state.Q], rows[:, state.W],
                              rows[:, state.U], split=split)


def make_dataset(out_dir, n_train=3, n_valid=1, n_test=1, seconds=6.0, seed=0, noise=0.0):
    flights = []
    k = 0
    for split, count in (("train", n_train), ("valid", n_valid), ("test", n_test)):
        for _ in range(count):
            flights.append(make_flight(f"{split}_{k}", seconds, seed * 100 + k, split, noise))
            k += 1
    write_dataset(out_dir, flights, rate_hz=1.0 / DT)
    return out_dir
