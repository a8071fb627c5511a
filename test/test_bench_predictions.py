"""benchmarks/closed_loop_predictions.py's control response: a model's body-rate gain is its response's
projection on the oracle's, and the velocity response error is relative to the oracle's."""
import numpy as np
import pytest
from bench_scripts import load

from lhdyn_ros import state


class Linear:
    """A toy :class:`lhdyn_ros.planning.dynamics.Dynamics`: body rates integrate ``gain`` times a fixed torque
    map of the controls' deviation from the history's last speeds, velocity integrates the body rates."""

    history, dt = 20, 0.01

    def __init__(self, gain: float, velocity_gain: float = 1.0):
        self.gain, self.velocity_gain = gain, velocity_gain
        self.torque = np.array([[1.0, 1.0, -1.0, -1.0], [1.0, -1.0, -1.0, 1.0], [1.0, -1.0, 1.0, -1.0]])

    def rollout(self, history_rows, controls):
        du = controls - history_rows[-1, state.U]
        w = np.cumsum(self.gain * du @ self.torque.T * self.dt, axis=1)
        v = np.cumsum(self.velocity_gain * w * self.dt, axis=1)
        out = np.zeros(controls.shape[:2] + (state.STATE_DIM,))
        out[..., state.V], out[..., state.W] = v, w
        out[..., state.Q.start] = 1.0
        return out


def test_response_gain_and_error_are_measured_against_the_oracle():
    bench = load("closed_loop_predictions")
    rng = np.random.default_rng(0)
    rows = np.zeros((80, state.ROW_DIM))
    rows[:, state.U] = 400.0 + rng.normal(0.0, 5.0, (80, 4))
    models = {"oracle": Linear(1.0), "twice": Linear(2.0), "slower": Linear(1.0, velocity_gain=0.5)}
    r = bench.response(models, rows, rows, range(30, 60, 10))
    assert r["oracle"]["rate_gain"] == pytest.approx([1.0, 1.0, 1.0]) and r["oracle"]["velocity_error"] == 0.0
    assert r["twice"]["rate_gain"] == pytest.approx([2.0, 2.0, 2.0])
    assert r["twice"]["velocity_error"] == pytest.approx(1.0)  # twice the response: off by the response itself
    assert r["slower"]["rate_gain"] == pytest.approx([1.0, 1.0, 1.0])
    assert r["slower"]["velocity_error"] == pytest.approx(0.5)
    assert r["twice"]["n"] == 3
