"""The oracle dynamics (the simulator's own physics as a planner model) against the plant it stands for."""
from __future__ import annotations

import math

import numpy as np
import pytest

from lhdyn_ros import state
from lhdyn_ros.planning import dynamics
from lhdyn_ros.planning.fly import fly
from lhdyn_ros.planning.plant import Plant, command_index
from lhdyn_ros.planning.reference import Reference

TICK = 0.01


def _plant_flight(vehicle: str, wind: str, steps: int = 50, seed: int = 3):
    """A noise-free plant started on a moving reference, then ``steps`` ticks of random rotor speeds commanded
    the way the lockstep loop commands a plan; returns (oracle, start row, controls (T, 4), true states (T, 13))."""
    ref = Reference.builtin("lemniscate", speed=4.0, seed=1, seconds=3.0)
    plant = Plant(vehicle, wind, noise_scale=0.0, seed=seed, reference=ref)
    plant.step(np.full(4, plant.u_hover), 0.05)  # off the flatness start: rates and rotor lag in play
    oracle = dynamics.oracle(vehicle, wind_known=True)
    oracle.observe_plant(plant)
    start = plant.measure()
    controls = plant.u_hover + np.random.default_rng(seed).normal(0.0, 80.0, (steps, 4))
    lead = float(plant.params["tau_m"])
    true = []
    for j in range(steps):
        for i in range(4):
            plant.step(controls[min(j + command_index(i * plant.dt, lead, TICK), steps - 1)], plant.dt)
        true.append(plant.truth()[:state.STATE_DIM])
    return oracle, start, controls, np.array(true)


@pytest.mark.parametrize("vehicle, wind", [("hummingbird", "none"), ("large", "steady")])
def test_oracle_is_the_plant_step_for_step(vehicle, wind):
    """0.5 s of random controls from a moving, tilted start: the same states as the plant's RotorPy step (the
    large vehicle's 20 ms motor lag commands two steps ahead; the steady wind is known and constant)."""
    oracle, start, controls, true = _plant_flight(vehicle, wind)
    pred = oracle.rollout(np.tile(start, (state.HISTORY, 1)), controls[None])[0]
    assert pred.shape == (50, 13)
    assert np.max(np.abs(pred - true)) < 1e-9
    assert np.max(np.linalg.norm(true[:, state.P] - start[state.P], axis=1)) > 0.5  # it went somewhere


def test_oracle_without_the_wind_departs_from_the_plant():
    """In a steady wind, the oracle that does not know it forecasts the drag of still air (the aerodynamic
    terms are in play, so the match above is not a drag-free one)."""
    oracle, start, controls, true = _plant_flight("large", "steady")
    blind = dynamics.oracle("large", wind_known=False)
    pred = blind.rollout(np.tile(start, (state.HISTORY, 1)), controls[None])[0]
    assert np.linalg.norm(pred[-1, state.P] - true[-1, state.P]) > 1e-3
    assert np.linalg.norm(oracle.wind) > 0.4  # the known wind of the match above (steady: 0.5-4 m/s)


def test_oracle_candidates_are_independent_and_follow_the_contract():
    oracle = dynamics.oracle("hummingbird")
    row = np.zeros(state.ROW_DIM)
    row[state.P] = (0.0, 0.0, 1.5)
    row[state.Q] = (1.0, 0.0, 0.0, 0.0)
    row[state.U] = oracle.u_hover
    history = np.tile(row, (state.HISTORY, 1))
    controls = oracle.u_hover + np.random.default_rng(0).normal(0.0, 50.0, (5, 20, 4))
    batch = oracle.rollout(history, controls)
    for k in range(5):
        assert np.array_equal(batch[k], oracle.rollout(history, controls[k:k + 1])[0])
    hover = oracle.rollout(history, np.broadcast_to(oracle.u_hover, (1, 20, 4)))[0]
    assert np.max(np.abs(hover[:, state.P] - row[state.P])) < 1e-9  # hover speed balances gravity exactly
    assert np.allclose(np.linalg.norm(batch[..., state.Q], axis=-1), 1.0)
    assert oracle.dt == TICK and oracle.history == state.HISTORY
    assert np.all(oracle.u_min == 0.0) and np.all(oracle.u_max == 1500.0)  # RotorPy's Hummingbird limits
    m, k_eta = 0.5, 5.57e-06
    assert math.isclose(oracle.u_hover[0], math.sqrt(m * 9.81 / (4 * k_eta)))
    with pytest.raises(ValueError, match="must be"):
        oracle.rollout(history[:, :13], controls)


def test_make_names_the_oracles_and_a_short_flight_tracks():
    assert dynamics.make("oracle", vehicle="large").wind_known is False
    wind = dynamics.make("oracle-wind", vehicle="large")
    assert wind.wind_known is True and wind.mass > 1.0
    ref = Reference.builtin("circle", speed=2.0, seed=5, seconds=1.0)
    result = fly(ref, "oracle-wind", wind="steady", noise=1.0, seed=2, seconds=1.0)
    assert not result["crashed"] and result["fallbacks"] == 0 and result["rmse_m"] < 0.05
    assert result["model"] == "oracle-wind"


@pytest.mark.parametrize("bound", dynamics.BOUNDS)
def test_lhdyn_fly_refuses_a_bound_in_real_time(capsys, bound):
    """A bound reads the simulator (its wind, its state): lockstep only, refused with one line in ROS 2 mode."""
    from lhdyn_ros import cli

    assert cli.main(["fly", "--reference", "hover", "--controller", bound, "--realtime"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--controller" in err[0] and "without --realtime" in err[0]


# ------------------------------------------------------------------------------ the known-disturbance bound
def test_known_disturbance_rollout_is_the_model_and_the_plants_disturbance_points_downwind():
    """With its own observer's estimate the bound's eager rollout is the engine's forecast of the same model;
    the plant's disturbance at hover in a steady wind points downwind (the drag the prior's still-air term
    misses), and in still air it is a fraction of that."""
    from lhdyn_ros import quaternion as quat
    from lhdyn_ros.planning.known_disturbance import KnownDisturbance

    base = dynamics.make("physics")
    rng = np.random.default_rng(4)
    history = np.zeros((state.HISTORY, state.ROW_DIM))
    history[:, 2], history[:, state.Q.start], history[:, state.U] = 1.0, 1.0, base.u_hover
    history[:, state.V] = rng.normal(0.0, 0.02, (state.HISTORY, 3)) + [0.5, 0.0, 0.0]
    controls = base.u_hover + rng.normal(0.0, 20.0, (6, 30, 4))
    mine = KnownDisturbance(base, source="observer")
    assert np.abs(mine.rollout(history, controls) - base.rollout(history, controls)).max() < 1e-5

    def downwind(wind):
        plant = Plant("hummingbird", wind, 0.0, seed=6)
        plant.step(np.full(4, plant.u_hover), 0.01)
        told = dynamics.make("physics-known-disturbance")
        told.observe_plant(plant)
        d = quat.rotate(plant.truth()[state.Q], told.disturbance[0].double().numpy()) / told.dt  # m/s², world
        w = plant.wind_velocity()
        return d, w

    d, w = downwind("steady")
    assert np.linalg.norm(w) > 0.4 and np.dot(d[:2], w[:2]) / (np.linalg.norm(d[:2]) * np.linalg.norm(w[:2])) > 0.9
    still, _ = downwind("none")
    assert np.linalg.norm(still[:2]) < 0.2 * np.linalg.norm(d[:2])
    with pytest.raises(ValueError, match="no observer"):
        KnownDisturbance(dynamics.make("nominal"))
    r = fly(Reference.builtin("lemniscate", speed=2.0, seed=5, seconds=1.0), "learned-known-disturbance",
            wind="steady", seed=2, seconds=0.3)  # the loop hands it the plant before each plan
    assert not r["crashed"] and r["plans"] > 0 and r["fallbacks"] == 0
    assert r["model"] == "learned-known-disturbance" and r["checkpoint"].endswith("compact_tcn.pt")
