"""The planner room: references, the three dynamics, the cost, the planner's safety, lockstep flights."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from lhdyn_ros import baselines, checkpoint, engine, resources, rollout, state
from lhdyn_ros.errors import DataError
from lhdyn_ros.planning import dynamics
from lhdyn_ros.planning.fly import as_flight, fly
from lhdyn_ros.planning.mpc import (
    Planner,
    PlannerConfig,
    evaluate_action_sequences,
    interpolation_matrix,
    reference_window,
    residuals,
)
from lhdyn_ros.planning.plant import Plant
from lhdyn_ros.planning.reference import Reference

ROOT = Path(__file__).resolve().parent.parent
torch.set_num_threads(1)


# ------------------------------------------------------------------------------------------- references
def test_reference_csv_positions_only(tmp_path):
    f = tmp_path / "line.csv"
    f.write_text("t,x,y,z\n0,0,0,1\n1,1,0,1\n2,2,0,1.5\n")
    ref = Reference.from_csv(f)
    p, v, yaw = ref.sample(np.array([0.5, 1.0, 5.0]))
    assert np.allclose(p[0], [0.5, 0, 1]) and np.allclose(p[2], [2, 0, 1.5])
    assert np.allclose(v[1], [1.0, 0.0, 0.25])  # central difference at the middle sample
    assert np.allclose(v[2], 0.0) and np.allclose(yaw, 0.0)  # after the end: held, at rest
    assert ref.duration == 2.0


def test_reference_csv_full_columns_any_order(tmp_path):
    f = tmp_path / "r.csv"
    f.write_text("yaw,t,z,y,x,vz,vy,vx,extra\n0.1,0,1,0,0,0,0,2,9\n0.2,1,1,0,2,0,0,2,9\n")
    ref = Reference.from_csv(f)
    p, v, yaw = ref.sample(np.array([0.5]))
    assert np.allclose(p, [[1, 0, 1]]) and np.allclose(v, [[2, 0, 0]]) and np.isclose(yaw[0], 0.15)


@pytest.mark.parametrize("text, needle", [
    ("", "empty"),
    ("t,x,y\n0,0,0\n", "lacks column(s) z"),
    ("t,x,y,z\n0,0,0,1\n0,1,0,1\n", "line 3: time 0 s does not increase"),
    ("t,x,y,z\n0,0,0,1\n1,a,0,1\n", "line 3: not a number"),
    ("t,x,y,z\n0,0,0,1\n1,nan,0,1\n", "line 3: non-finite"),
    ("t,x,y,z\n0,0,0,1\n1,0\n", "line 3: 2 columns"),
    ("t,x,y,z,vx\n0,0,0,1,0\n1,0,0,1,0\n", "all of vx,vy,vz or none"),
    ("t,x,y,z\n0,0,0,1\n", "1 sample(s)"),
])
def test_reference_csv_bad_files_name_file_line_reason(tmp_path, text, needle):
    f = tmp_path / "bad.csv"
    f.write_text(text)
    with pytest.raises(DataError) as exc:
        Reference.from_csv(f)
    assert needle in str(exc.value) and "bad.csv" in str(exc.value)


def test_reference_builtin_and_poses_agree():
    ref = Reference.builtin("circle", 2.0, seed=3, seconds=4.0)
    assert ref.duration == pytest.approx(4.0) and 1.0 < ref.mean_speed() < 3.5
    again = Reference.from_poses(ref.t, ref.p, ref.yaw)
    t = np.linspace(0.1, 3.9, 7)
    assert np.allclose(again.sample(t)[0], ref.sample(t)[0])
    assert np.allclose(again.sample(t)[1], ref.sample(t)[1], atol=0.02)  # differences vs the exact velocity
    with pytest.raises(ValueError, match="unknown reference family"):
        Reference.builtin("zigzag")


def test_reference_parse_family_speed_and_file(tmp_path):
    ref = Reference.parse("lemniscate:3", seed=2, seconds=3.0)
    assert ref.name == "lemniscate:3" and ref.duration == pytest.approx(3.0)
    assert np.allclose(ref.flat(1.0)["x"], ref.sample([1.0])[0][0], atol=1e-9)  # the family's own flat outputs
    with pytest.raises(ValueError, match="not a number"):
        Reference.parse("circle:fast")
    f = tmp_path / "r.csv"
    ref.write_csv(f)
    back = Reference.parse(str(f))
    assert np.allclose(back.sample([1.234])[0], ref.sample([1.234])[0], atol=1e-5)


# -------------------------------------------------------------------------------------------- dynamics
def _hover_history(u=470.0, z=1.5):
    rows = np.zeros((state.HISTORY, state.ROW_DIM))
    rows[:, 2] = z
    rows[:, state.Q.start] = 1.0
    rows[:, state.U] = u
    return rows


@pytest.fixture(scope="module")
def dyn():
    return {k: dynamics.make(k) for k in ("learned", "physics", "nominal")}


def test_learned_dynamics_is_the_engine(dyn):
    rng = np.random.default_rng(0)
    hist = _hover_history() + rng.normal(0, 0.01, (state.HISTORY, state.ROW_DIM))
    controls = 470.0 + rng.normal(0, 20.0, (3, 30, 4))
    eng, _ = engine.load_engine(dynamics._load(None)[1]["path"])
    assert np.allclose(dyn["learned"].rollout(hist, controls), eng.forecast_candidates(hist, controls), atol=1e-6)


def test_physics_dynamics_is_the_fitted_baseline_with_observer(dyn):
    """Zeroed decoder outputs leave exactly prior + observer + rate prior: NominalPhysics with the observer."""
    model = dyn["physics"].model
    params = {k: getattr(model, f"prior_{b}").double().numpy() for k, b in
              [("g", "g"), ("c_thrust", "thrust"), ("drag", "drag"), ("mixer", "mixer"), ("gyro", "gyro"),
               ("bias", "bias")]}
    params["c_thrust"] = float(params["c_thrust"][0])
    base = baselines.NominalPhysics(model.cfg.dt, params, observer_history=model.cfg.history)
    rng = np.random.default_rng(1)
    hist = _hover_history() + rng.normal(0, 0.01, (state.HISTORY, state.ROW_DIM))
    hist[:, state.V] = [1.0, -0.5, 0.2]
    controls = 480.0 + rng.normal(0, 15.0, (4, 30, 4))
    got = dyn["physics"].rollout(hist, controls)
    h, fut = engine.candidate_inputs(torch.tensor(hist, dtype=torch.float32),
                                     torch.tensor(controls, dtype=torch.float32))
    with torch.no_grad():
        ref = rollout.unroll(base, h, fut).double().numpy()
    assert np.abs(got[..., state.P] - ref[..., state.P]).max() < 2e-3
    assert np.abs(got[..., state.V] - ref[..., state.V]).max() < 5e-3
    # ... and the network matters: the learned model differs from it
    assert np.abs(dyn["learned"].rollout(hist, controls)[..., state.V] - got[..., state.V]).max() > 1e-3


def test_planner_names_the_bundled_model_fine_tuned_with_its_physics_kept():
    """``planner`` names the bundled planner checkpoint wherever a model is given (dynamics, the nodes'
    model_path, --init); it has the bundled model's structure and physics prior, so the physics dynamics of
    either is the same, and a network of its own."""
    assert resources.model_file("planner") == resources.bundled_planner_model()
    assert resources.model_file(None) == resources.model_file("") == resources.model_file("bundled") \
        == resources.bundled_model()
    assert resources.model_file("runs/x/model.pt") == Path("runs/x/model.pt")
    from lhdyn_ros.node.forecaster import model_path
    assert model_path({"model_path": "planner"}) == str(resources.bundled_planner_model())
    plan, base = dynamics._load("planner")[0], dynamics._load(None)[0]
    assert plan.cfg == base.cfg
    sp, sb = plan.state_dict(), base.state_dict()
    priors = [k for k in sb if k.startswith("prior_")]
    assert priors and all(torch.equal(sp[k], sb[k]) for k in priors)
    assert any(not torch.equal(sp[k], sb[k]) for k in sb if not k.startswith("prior_"))
    r = fly(Reference.builtin("lemniscate", 2.0, seed=1, seconds=1.0), "learned", model="planner", seconds=0.3)
    assert r["checkpoint"] == str(resources.bundled_planner_model()) and not r["crashed"]  # the file it flew


def test_an_ensemble_forecasts_its_members_mean_on_their_one_physics(dyn, tmp_path):
    """Comma-separated checkpoints are one learned model, their mean forecast (quaternion renormalised); its
    physics is the members' shared prior, and members whose priors differ are refused."""
    rng = np.random.default_rng(3)
    hist = _hover_history() + rng.normal(0, 0.01, (state.HISTORY, state.ROW_DIM))
    controls = 470.0 + rng.normal(0, 30.0, (3, 30, 4))
    ens = dynamics.make("learned", "bundled,planner")
    a, b = dyn["learned"].rollout(hist, controls), dynamics.make("learned", "planner").rollout(hist, controls)
    assert np.abs(a - b).max() > 1e-3  # two different networks
    mean = (a + b) / 2.0
    mean[..., state.Q] /= np.linalg.norm(mean[..., state.Q], axis=-1, keepdims=True)
    assert np.allclose(ens.rollout(hist, controls), mean, atol=1e-9)
    assert ens.path == f"{resources.bundled_model()},{resources.bundled_planner_model()}"
    assert np.array_equal(dynamics.make("physics", "bundled,planner").rollout(hist, controls),
                          dyn["physics"].rollout(hist, controls))
    model, info = dynamics._load(None)
    with torch.no_grad():
        model.prior_thrust.mul_(1.1)
    other = checkpoint.save_checkpoint(tmp_path / "other.pt", model, info["preprocessing"]["rate_hz"])
    with pytest.raises(ValueError, match="prior_thrust"):
        dynamics.make("physics", f"bundled,{other}")


def test_nominal_dynamics_hovers_at_the_vehicle_hover_speed(dyn):
    nom = dyn["nominal"]
    hover = math.sqrt(9.81 * 0.5 / (4 * 5.57e-6))
    assert nom.u_hover == pytest.approx(hover, rel=1e-6)
    out = nom.rollout(_hover_history(hover), np.full((1, 60, 4), hover))
    assert np.abs(out[0, :, state.P] - [0, 0, 1.5]).max() < 1e-3  # no observer: nothing but the rigid body
    up = nom.rollout(_hover_history(hover), np.full((1, 60, 4), hover * 1.05))
    assert up[0, -1, 2] > 1.5 + 0.1


# -------------------------------------------------------------------------------------------- the cost
def test_evaluate_action_sequences_ranks_tracking_above_not(dyn):
    ref = Reference.from_poses(np.array([0.0, 5.0]), np.array([[0, 0, 1.5], [0, 0, 1.5]]))
    hover = dyn["nominal"].u_hover
    good = np.full((30, 4), hover)
    up = good * 1.08
    tilt = good.copy()
    tilt[:, [0, 3]] *= 1.03  # a roll torque
    costs = evaluate_action_sequences(dyn["nominal"], _hover_history(hover), np.stack([up, good, tilt]), ref, 0.0)
    assert np.argmin(costs) == 1 and costs.shape == (3,) and np.all(costs > 0)


def test_body_rates_beyond_max_rate_cost_steeply():
    ref = reference_window(Reference.from_poses(np.array([0.0, 5.0]), np.zeros((2, 3))), 0.0, 3, 0.01)
    states = np.zeros((3, 3, 13))
    states[..., 6] = 1.0
    states[1, :, 10] = 19.0   # below max_rate (20 rad/s): only the quadratic rate term
    states[2, :, 10] = 30.0   # 10 rad/s beyond it
    u = np.zeros((3, 3, 4))
    cost = {}
    for w in (0.0, 3.0):
        cfg = PlannerConfig(w_max_rate=w, max_rate=20.0)
        r = residuals(states, u, ref, np.zeros(4), np.zeros(4), cfg)
        cost[w] = np.sum(r * r, axis=1)
    assert np.allclose(cost[3.0][:2], cost[0.0][:2])
    assert np.isclose(cost[3.0][2] - cost[0.0][2], 3 * (3.0 * 10.0) ** 2)


def test_interpolation_matrix_is_linear_between_knots():
    B = interpolation_matrix(30, 6)
    assert np.allclose(B.sum(1), 1.0) and np.allclose(B[0], np.eye(6)[0]) and np.allclose(B[-1], np.eye(6)[-1])
    assert interpolation_matrix(5, 1).shape == (5, 1)


# -------------------------------------------------------------------------------------- planner safety
@pytest.mark.parametrize("kw", [{"method": "gauss-newton"}, {"method": "gauss-newton", "skip_line_search": True},
                                {"method": "mppi"}])
def test_planner_never_returns_non_finite_or_out_of_limit(dyn, kw):
    cfg = PlannerConfig(iterations=1, first_iterations=1, samples=16, horizon=30, knots=6, **kw)
    planner = Planner(dyn["learned"], cfg)
    ref = Reference.builtin("circle", 2.0, seed=0, seconds=3.0)
    hist = _hover_history()
    ok = planner.plan(hist, 0.0, ref)
    assert ok.ok and ok.controls.shape == (cfg.horizon, 4) and np.isfinite(ok.cost)
    bad = hist.copy()
    bad[5, 3] = np.nan
    res = planner.plan(bad, 0.02, ref)
    assert not res.ok and "non-finite history" in res.reason and "last good plan" in res.reason
    impossible = Reference.from_poses(np.array([0.0, 0.1]), np.array([[0, 0, 1.5], [500.0, 0, 1.5]]))
    far = planner.plan(hist, 0.0, impossible)
    inf_hist = hist.copy()
    inf_hist[:, state.U] = 1e9  # motor speeds far outside anything: forecasts blow up
    planner.reset()
    blown = planner.plan(inf_hist, 0.0, ref)
    for r in (ok, res, far, blown):
        assert np.all(np.isfinite(r.controls)) and r.controls.shape == (cfg.horizon, 4)
        assert np.all(r.controls >= dyn["learned"].u_min) and np.all(r.controls <= dyn["learned"].u_max)
    fresh = Planner(dyn["learned"], cfg)
    first_bad = fresh.plan(bad, 0.0, ref)
    assert not first_bad.ok and "hover" in first_bad.reason
    assert np.allclose(first_bad.controls, dyn["learned"].u_hover)


def test_restart_leaves_a_stuck_warm_start_for_the_cheaper_hover_plan(dyn):
    """A warm start of stopped rotors under a hovering reference moves at most max_step per iteration; with
    restart the plan starts from the hover plan instead, and is cheaper by orders of magnitude. Without the hover
    plan (restart_hover false) only the held rotor speeds are tried; restart_margin is how much cheaper a start
    must be."""
    hold = Reference.from_poses(np.array([0.0, 5.0]), np.array([[0, 0, 1.5], [0, 0, 1.5]]))
    out = {}
    for restart in (False, True):
        planner = Planner(dyn["nominal"], PlannerConfig(restart=restart))
        planner._knots, planner._t_plan = np.zeros((planner.cfg.knots, 4)), 0.0
        out[restart] = planner.plan(_hover_history(), 0.02, hold)
        assert out[restart].ok and planner.restarts == int(restart)
    assert out[True].cost < 1e-3 * out[False].cost
    assert np.allclose(out[True].controls, dyn["nominal"].u_hover, atol=5.0)
    assert np.all(out[False].controls <= 2 * PlannerConfig().max_step + 1e-6)
    # without the hover plan the held rotor speeds are the only other start: stopped rotors stay stuck
    stuck = {}
    for hover in (False, True):
        planner = Planner(dyn["nominal"], PlannerConfig(restart=True, restart_hover=hover))
        planner._knots, planner._t_plan = np.zeros((planner.cfg.knots, 4)), 0.0
        stuck[hover] = planner.plan(_hover_history(u=0.0), 0.02, hold)
        assert stuck[hover].ok and planner.restarts == int(hover)
    assert stuck[True].cost < 1e-2 * stuck[False].cost
    # a start replaces the last plan only when it is cheaper by the margin
    for margin, restarts in ((1e-9, 0), (0.5, 1)):
        planner = Planner(dyn["nominal"], PlannerConfig(restart=True, restart_margin=margin))
        planner._knots, planner._t_plan = np.zeros((planner.cfg.knots, 4)), 0.0
        assert planner.plan(_hover_history(), 0.02, hold).ok and planner.restarts == restarts


def test_mppi_takes_its_costs_from_its_cost_function_object(dyn):
    """MPPI reads only a cost per candidate: a cost function that shifts and scales every cost by the same
    amounts (its weights depend on (c - min) / (median - min)) plans the same controls; one that ranks the
    candidates differently does not. reset() restarts the noise: the same flight plans the same."""
    from lhdyn_ros.planning.mpc import RolloutCosts

    cfg = PlannerConfig(method="mppi", iterations=2, first_iterations=2, samples=16, horizon=20, knots=3)
    ref = Reference.builtin("circle", 2.0, seed=0, seconds=3.0)
    hist = _hover_history()
    own = RolloutCosts(dyn["learned"], cfg)
    calls = []

    def affine(h, controls, r, u_prev):
        calls.append(len(controls))
        c, i, states = own(h, controls, r, u_prev)
        return 3.0 * c + 1e3, i, states

    def reversed_rank(h, controls, r, u_prev):
        c, i, states = own(h, controls, r, u_prev)
        return 1.0 / c, int(np.argmax(c)), states

    plans = {}
    for name, costs in (("rollout", None), ("affine", affine), ("reversed", reversed_rank)):
        planner = Planner(dyn["learned"], cfg, costs=costs)
        plans[name] = [planner.plan(hist, 0.01 * j, ref).controls for j in range(3)]
        planner.reset()
        assert np.array_equal(planner.plan(hist, 0.0, ref).controls, plans[name][0])
    assert calls == [16, 16, 1] * 3 + [16, 16, 1]  # two iterations and the mean, per plan
    for a, b in zip(plans["rollout"], plans["affine"]):
        np.testing.assert_allclose(a, b, atol=1e-6)
    assert max(np.abs(a - b).max() for a, b in zip(plans["rollout"], plans["reversed"])) > 1.0
    skip = Planner(dyn["learned"], PlannerConfig(**{**cfg.__dict__, "skip_mean_check": True}), costs=affine)
    calls.clear()
    assert skip.plan(hist, 0.0, ref).ok and calls == [16, 16]  # no rollout of the mean


def test_scoring_the_queued_steps_would_not_shift_every_cost_equally(dyn):
    """planner_node's latency compensation starts a plan k steps ahead, the history rolled forward under the
    k + 1 rotor speeds already queued; candidate_node does the same and scores only the candidate steps. Scoring
    the queued steps with each candidate instead would add the same cost to every candidate (MPPI's weights
    then unchanged) only without the smoothness term and with a model whose forecast continued over the
    queued steps is the one restarted from the rolled-forward window: the smoothness term at the junction
    compares a candidate's first control with the last queued speed instead of the speed at t', and the
    learned model's observer is estimated from the window a forecast starts from. (The terminal term is the
    last step's either way.)"""
    from lhdyn_ros.planning import delay

    rng = np.random.default_rng(3)
    hist = _hover_history(u=dyn["nominal"].u_hover[0])
    hist[:, state.V.start] = np.linspace(0.0, 0.5, len(hist))
    queued = hist[-1, state.U] + rng.normal(0.0, 15.0, (4, 4))  # at t .. t + 3 dt: k = 3
    ref = Reference.builtin("circle", 2.0, seed=0, seconds=3.0)
    shifts = {}
    for name, w_smooth in (("nominal", 0.0), ("nominal", 0.05), ("learned", 0.0)):
        d = dyn[name]
        cand = d.u_hover + rng.normal(0.0, 20.0, (8, 20, 4))
        cfg = PlannerConfig(w_smooth=w_smooth)
        start = delay.predict_history(d.rollout, hist, queued)
        own = evaluate_action_sequences(d, start, cand, ref, 0.5 + 3 * d.dt, cfg)
        full = evaluate_action_sequences(d, hist, np.concatenate([np.broadcast_to(queued[:3], (8, 3, 4)), cand], 1),
                                         ref, 0.5, cfg)
        shift = full - own
        shifts[name, w_smooth] = float(np.ptp(shift) / np.ptp(own))  # against the spread MPPI weighs
    # measured: 6e-13; 0.19 of the costs' spread at w_smooth 0.05; 1.2e-3 for the learned model's observer
    assert shifts["nominal", 0.0] < 1e-9 and shifts["nominal", 0.05] > 0.01 and shifts["learned", 0.0] > 1e-4, shifts


# --------------------------------------------------------------------------------------------- flights
def test_plant_measures_like_the_recorded_flights():
    ref = Reference.builtin("circle", 1.0, seed=0, seconds=2.0)
    plant = Plant("hummingbird", "none", 1.0, seed=0, reference=ref)
    truth = plant.truth()
    assert np.allclose(truth[state.P], ref.sample([0.0])[0][0]) and np.isclose(np.linalg.norm(truth[state.Q]), 1.0)
    m = np.array([plant.measure() for _ in range(400)])
    assert np.std(m[:, 0]) == pytest.approx(0.002, rel=0.2) and np.std(m[:, 13]) == pytest.approx(2.0, rel=0.2)
    plant.step(np.full(4, plant.u_hover), 0.1)
    assert plant.t == pytest.approx(0.1) and not plant.crashed
    with pytest.raises(ValueError, match="non-finite"):
        plant.step(np.array([np.nan, 0, 0, 0]), 0.01)


def test_short_lockstep_flights_track(dyn):
    ref = Reference.builtin("circle", 1.0, seed=1, seconds=2.0)
    se3 = fly(ref, "se3", seconds=2.0)
    cfg = PlannerConfig(horizon=20, knots=4, iterations=1, first_iterations=3)
    planned = fly(ref, "nominal", Planner(dyn["nominal"], cfg), seconds=2.0)
    for r in (se3, planned):
        assert not r["crashed"] and r["rmse_m"] < 0.15 and r["max_error_m"] < 0.3
    assert planned["plans"] == 90 and planned["fallbacks"] == 0


def test_dither_offsets_the_commands_of_each_plan_drawn_from_the_seed(dyn):
    # the same flight with the planner's commands dithered: the rotor speeds flown differ from the plans' by
    # by about the dither (and by what the planner answers to it), and the flight still tracks
    ref = Reference.builtin("circle", 1.0, seed=1, seconds=1.0)
    cfg = PlannerConfig(horizon=20, knots=4, iterations=1, first_iterations=3)
    runs = {s: fly(ref, "nominal", Planner(dyn["nominal"], cfg), seconds=1.0, keep_rows=True, dither=s)
            for s in (0.0, 30.0)}
    assert runs[30.0]["dither_rad_s"] == 30.0 and runs[0.0]["dither_rad_s"] == 0.0
    u = {s: r["rows_measured"][30:, state.U] for s, r in runs.items()}
    assert np.all(np.isfinite(u[30.0])) and not runs[30.0]["crashed"] and runs[30.0]["rmse_m"] < 0.15
    assert 10.0 < np.std(u[30.0] - u[0.0]) < 90.0
    again = fly(ref, "nominal", Planner(dyn["nominal"], cfg), seconds=1.0, keep_rows=True, dither=30.0)
    assert np.array_equal(again["rows_measured"], runs[30.0]["rows_measured"])  # drawn from the seed


def test_the_oracle_warm_up_hands_over_on_the_reference(dyn):
    # an aggressive start: SE(3) leaves the vehicle a decimetre off the reference after its 0.2 s warm-up;
    # the oracle-wind planner (with the flight's planner settings) leaves it a few cm off. The flight ends at
    # the handover, so the nominal planner never plans: the warm-up's plans are not counted as its
    ref = Reference.builtin("lemniscate", 7.0, seed=204, seconds=0.2)
    cfg = PlannerConfig(horizon=20, knots=4, iterations=1, first_iterations=3)
    runs = {by: fly(ref, "nominal", Planner(dyn["nominal"], cfg), wind="strong", seed=204, seconds=0.2,
                    warmup_by=by) for by in ("se3", "oracle-wind")}
    end = {by: float(np.linalg.norm(np.subtract(r["p"][-1], r["p_ref"][-1]))) for by, r in runs.items()}
    assert end["se3"] > 0.08 and end["oracle-wind"] < 0.5 * end["se3"], end
    assert runs["oracle-wind"]["warmup_by"] == "oracle-wind" and runs["oracle-wind"]["plans"] == 0
    with pytest.raises(ValueError, match="warmup_by"):
        fly(ref, "se3", seconds=0.1, warmup_by="physics")


def test_a_flown_flight_is_a_dataset_flight(tmp_path):
    from lhdyn_ros.data.flight import Dataset, write_dataset

    ref = Reference.builtin("hover", 1.0, seed=2, seconds=1.0)
    r = fly(ref, "se3", seconds=0.5, keep_rows=True)
    f = as_flight(r, "hover-se3")
    assert f.data.shape == (51, 18) and np.allclose(np.diff(f.t), 0.01) and f.t[0] == 0.0
    assert np.array_equal(f.rows, r["rows_measured"]) and not np.array_equal(f.rows, r["rows_true"])
    crashed = as_flight(dict(r, crashed=True), "cut", crash_cut=0.2)
    assert len(crashed) == 31 and np.array_equal(crashed.rows, f.rows[:31])
    with pytest.raises(ValueError, match="keep_rows"):
        as_flight(fly(ref, "se3", seconds=0.1), "no rows")
    write_dataset(tmp_path / "ds", [f, as_flight(r, "valid", split="valid")], 100.0)
    ds = Dataset.open(tmp_path / "ds")
    (back,) = ds.flights("train")
    assert np.array_equal(back.data, f.data) and back.meta["controller"] == "se3"


def test_lhdyn_fly_end_to_end_on_a_csv(tmp_path):
    f = tmp_path / "mine.csv"
    Reference.builtin("lemniscate", 1.0, seed=4, seconds=1.5).write_csv(f)
    out = tmp_path / "out.json"
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, "-m", "lhdyn_ros.cli", "fly", "--reference", str(f), "--controller",
                           "nominal", "--iterations", "1", "--horizon", "20", "--knots", "4", "--json", str(out)],
                          capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr
    r = json.loads(out.read_text())
    for key in ("rmse_m", "max_error_m", "crashed", "plan_ms_p50", "plan_ms_p99", "effort_rad_s", "p", "p_ref"):
        assert key in r
    assert r["reference"] == "mine" and not r["crashed"] and r["rmse_m"] < 0.2
    assert r["checkpoint"] is None  # nominal: the vehicle's parameters, no checkpoint's
    bad = tmp_path / "bad.csv"
    bad.write_text("t,x,y\n0,0,0\n")
    proc = subprocess.run([sys.executable, "-m", "lhdyn_ros.cli", "fly", "--reference", str(bad)],
                          capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 2 and "bad.csv" in proc.stderr and "lacks column" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
