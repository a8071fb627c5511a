"""How well each model predicts a flight the planner flies: open-loop forecasts of the recorded rotor speeds
from the flown history, against the simulator's truth, in the start and in steady flight.

    python benchmarks/closed_loop_predictions.py --reference minsnap:3 --seed 104 --flyer physics
    python benchmarks/closed_loop_predictions.py --reference racetrack:6 --seed 201 --noise 0 --flyer learned \\
        --markdown docs/results/closed_loop_predictions.md

One lockstep flight (:func:`lhdyn_ros.planning.fly.fly`; ``--flyer`` flies it: a planner's model, or ``se3``,
the controller the training flights were flown with). Then, from every 5th tick of each window (``--split``
s parts the start from steady flight), each model forecasts ``--steps`` steps from the last H measured rows
with the true rotor speeds that followed (the candidate convention). Printed per model and window: the mean
position error at 5, 15 and ``--steps`` steps ahead (cm), the mean velocity error at steps 1, 2, 5, 10 and
15 (m/s; step 1's is the start estimate plus one step of the model's acceleration error) and the mean
body-rate error over the forecast (rad/s). The models: ``nominal``, ``physics`` (+ observer), ``learned``
and ``oracle`` (the simulator's physics without the wind, from the same measured row).

Then where the fitted physics prior misses in steady flight: the RMS of its one-step acceleration residual
(true Δv/dt minus the prior's acceleration at the true state and rotor speeds, m/s² world), what is left
after the disturbance observer's estimate from the measured window, per body axis, and what is left after
an in-sample least-squares fit of the body-frame residual on ``v, |v| v, Σu² v, Σu², 1`` (rotor drag and
translational-lift-like terms).

Then how each model responds to a change of the controls, which is what a planner's search reads (its
Gauss-Newton Jacobian, MPPI's ranking), against the oracle's response from the same measured row: from every
25th tick of steady flight, the flown rotor speeds and the same with a pulse of :data:`PULSE` rad/s on the
first :data:`PULSE_STEPS` steps, one per pattern of :data:`PATTERNS`; the response is the difference of the
two forecasts. Printed per model: the body-rate response's gain (its projection on the oracle's, median over
ticks and the torque patterns; 1 is the oracle's) at steps 1, 2 and 5, and the RMS error of the velocity
response at step 10 relative to the oracle's (all patterns).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

VEL_STEPS = (1, 2, 5, 10, 15)
#: the control-response pulse, rad/s on each rotor's speed, over the first PULSE_STEPS forecast steps
PULSE = 20.0
PULSE_STEPS = 5
#: its patterns over the four rotors: each rotor alone, all four (thrust), and the three sign patterns whose
#: thrust is unchanged (torques)
PATTERNS = {"rotor 1": (1, 0, 0, 0), "rotor 2": (0, 1, 0, 0), "rotor 3": (0, 0, 1, 0), "rotor 4": (0, 0, 0, 1),
            "thrust": (1, 1, 1, 1), "torque a": (1, 1, -1, -1), "torque b": (1, -1, -1, 1),
            "torque c": (1, -1, 1, -1)}
RATE_STEPS = (1, 2, 5)


def errors(model, measured, truth, ticks, steps: int) -> dict:
    """Mean errors of ``model``'s forecasts from each tick in ``ticks`` (module doc)."""
    from lhdyn_ros import state

    pos = {m: [] for m in (5, 15, steps)}
    vel, rate = [], []
    for k in ticks:
        pred = model.rollout(measured[k - model.history + 1:k + 1], truth[k:k + steps, state.U][None])[0]
        true = truth[k + 1:k + steps + 1]
        e = np.linalg.norm(pred[:, state.P] - true[:, state.P], axis=1)
        for m in pos:
            pos[m].append(e[m - 1])
        vel.append(np.linalg.norm(pred[:, state.V] - true[:, state.V], axis=1)[[s - 1 for s in VEL_STEPS]])
        rate.append(np.linalg.norm(pred[:, state.W] - true[:, state.W], axis=1).mean())
    return {"pos_cm": {m: 100 * float(np.mean(v)) for m, v in pos.items()},
            "vel": [float(x) for x in np.mean(vel, axis=0)], "rate": float(np.mean(rate)), "n": len(rate)}


def response(models: dict, measured, truth, ticks, steps: int = 10) -> dict:
    """Per model of ``models`` (the oracle's ``"oracle"`` entry included): the control-response gains and
    error of the module doc, from each tick in ``ticks``."""
    from lhdyn_ros import state

    pulses = np.array(list(PATTERNS.values()), dtype=np.float64) * PULSE  # (P, 4)
    torque = np.isclose(pulses.sum(axis=1), 0.0)  # the thrust-neutral patterns
    out = {name: [] for name in models}
    for k in ticks:
        u = truth[k:k + steps, state.U]
        c = np.repeat(u[None], 1 + len(pulses), axis=0)
        c[1:, :PULSE_STEPS] += pulses[:, None, :]
        for name, d in models.items():
            y = d.rollout(measured[k - d.history + 1:k + 1], c)
            out[name].append(y[1:] - y[:1])  # (P, steps, 13)
    o = np.array(out["oracle"])  # (ticks, P, steps, 13)
    result = {}
    for name, r in out.items():
        r = np.array(r)
        gains = []
        for s in RATE_STEPS:
            a, b = r[:, torque, s - 1, state.W], o[:, torque, s - 1, state.W]
            gains.append(float(np.median(np.sum(a * b, -1) / np.maximum(np.sum(b * b, -1), 1e-12))))
        dv = r[:, :, steps - 1, state.V] - o[:, :, steps - 1, state.V]
        err = float(np.sqrt(np.mean(np.sum(dv * dv, -1)) / np.mean(np.sum(o[:, :, steps - 1, state.V] ** 2, -1))))
        result[name] = {"rate_gain": gains, "velocity_error": err, "n": len(r)}
    return result


def prior_residual(model, measured, truth, first: int, history: int = 20) -> dict:
    """RMS of ``model``'s (a DynamicsModel with a physics prior) one-step acceleration residual from tick
    ``first`` on (module doc), m/s²."""
    import torch

    from lhdyn_ros import quaternion as quat
    from lhdyn_ros import state
    from lhdyn_ros.baselines import body_accelerations, window_estimate

    c = [getattr(model, "prior_" + k) for k in ("g", "thrust", "drag", "mixer", "gyro", "bias")]
    rows_t = torch.tensor(truth, dtype=torch.float32)
    rows_m = torch.tensor(measured, dtype=torch.float32)
    dt = model.cfg.dt
    f, _ = body_accelerations(rows_t, *c[1:])
    a_prior = c[0] + quat.rotate(rows_t[:, state.Q], f)
    ks = np.arange(max(first, history), len(truth) - 1)
    res = ((rows_t[ks + 1, state.V] - rows_t[ks, state.V]) / dt - a_prior[ks])
    window = torch.stack([rows_m[k - history + 1:k + 1] for k in ks])
    d, _, _ = window_estimate(window, *c, dt)
    after = res - quat.rotate(window[:, -1, state.Q], d)
    body = quat.rotate_inverse(rows_t[ks, state.Q], res).numpy()
    vb = quat.rotate_inverse(rows_t[ks, state.Q], rows_t[ks, state.V]).numpy()
    u2 = ((rows_t[ks][:, state.U] * state.U_SCALE) ** 2).sum(1, keepdim=True).numpy()
    X = np.hstack([vb, np.linalg.norm(vb, axis=1, keepdims=True) * vb, u2 * vb, u2, np.ones_like(u2)])
    fit = X @ np.linalg.lstsq(X, body, rcond=None)[0]

    def rms(x):
        return float(np.sqrt((np.asarray(x) ** 2).sum(-1).mean()))

    return {"prior": rms(res.numpy()), "after_observer": rms(after.numpy()),
            "body_axes": [float(x) for x in np.sqrt((body ** 2).mean(0))], "after_fit": rms(body - fit)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reference", default="minsnap:3", help="family[:speed] or a CSV file (default minsnap:3)")
    ap.add_argument("--seed", type=int, default=104, help="seed of the reference, wind and noise (default 104)")
    ap.add_argument("--wind", default="none", help="wind (default none)")
    ap.add_argument("--noise", type=float, default=1.0, help="measurement noise scale (default 1)")
    ap.add_argument("--seconds", type=float, default=5.0, help="flight length, s (default 5)")
    ap.add_argument("--flyer", default="physics", help="who flies: a planner's model or se3 (default physics)")
    ap.add_argument("--steps", type=int, default=30, help="forecast steps, at least 15 (default 30)")
    ap.add_argument("--split", type=float, default=1.5, help="s: forecasts before it are the start's (default 1.5)")
    ap.add_argument("--model", default=None, help="checkpoint of the physics and learned models (default bundled)")
    ap.add_argument("--markdown", help="append the table to this file (with the command and machine)")
    a = ap.parse_args(argv)
    if a.steps < max(VEL_STEPS):
        ap.error(f"--steps must be at least {max(VEL_STEPS)}")

    import torch

    from lhdyn_ros.planning import dynamics
    from lhdyn_ros.planning import fly as flymod
    from lhdyn_ros.tools import results

    torch.set_num_threads(1)
    ref = flymod.load_reference(a.reference, a.seed, a.seconds)
    models = {k: dynamics.make(k, a.model) for k in ("nominal", "physics", "learned", "oracle")}
    planner = None if a.flyer == "se3" else flymod.Planner(models[a.flyer], flymod.PlannerConfig())
    r = flymod.fly(ref, a.flyer, planner, wind=a.wind, noise=a.noise, seed=a.seed, seconds=a.seconds,
                   keep_rows=True, max_error=50.0 if a.flyer == "se3" else 3.0)
    print(flymod.line(r))
    measured, truth, T = r["rows_measured"], r["rows_true"], a.steps
    split = int(round(a.split / flymod.TICK))
    windows = {"start": range(40, split, 5), "steady": range(split, len(measured) - T - 1, 5)}
    rows = []
    for name, d in models.items():
        for win, ticks in windows.items():
            if len(ticks) == 0:
                continue
            e = errors(d, measured, truth, ticks, T)
            pos = ", ".join(f"@{m} {v:.2f} cm" for m, v in e["pos_cm"].items())
            vel = " ".join(f"{v:.3f}" for v in e["vel"])
            print(f"{name:>8} {win:>6}: position error {pos}; velocity error at steps {VEL_STEPS} {vel} m/s; "
                  f"body-rate error {e['rate']:.3f} rad/s ({e['n']} forecasts)")
            rows.append(f"| {name} | {win} | " + " | ".join(f"{v:.2f}" for v in e["pos_cm"].values()) + " | "
                        + " | ".join(f"{v:.3f}" for v in e["vel"]) + f" | {e['rate']:.3f} | {e['n']} |")
    pr = prior_residual(models["learned"].model, measured, truth, split)  # the checkpoint's prior
    axes = " / ".join(f"{x:.2f}" for x in pr["body_axes"])
    resid = (f"prior's one-step acceleration residual in steady flight: RMS {pr['prior']:.2f} m/s² "
             f"(body x / y / z {axes}); after the observer {pr['after_observer']:.2f}; after the "
             f"least-squares fit {pr['after_fit']:.2f}")
    print(resid)
    resp = response(models, measured, truth, range(split, len(measured) - T - 1, 25))
    resp_rows = []
    for name, e in resp.items():
        gains = " / ".join(f"{g:.2f}" for g in e["rate_gain"])
        print(f"{name:>8} control response: body-rate gain at steps {RATE_STEPS} {gains}; velocity response "
              f"error at step 10 {e['velocity_error']:.2f} of the oracle's ({e['n']} ticks)")
        resp_rows.append(f"| {name} | " + " | ".join(f"{g:.2f}" for g in e["rate_gain"])
                         + f" | {e['velocity_error']:.2f} | {e['n']} |")
    if a.markdown:
        head = " | ".join(f"pos @{m} cm" for m in (5, 15, T))
        vhead = " | ".join(f"vel @{s} m/s" for s in VEL_STEPS)
        results.append(a.markdown, [
            results.header(f"flown by {a.flyer}: {flymod.line(r).strip()}; {a.wind} wind, noise x{a.noise:g}; "
                           f"model {a.model or 'bundled'}; "
                           f"start: ticks 40 to {a.split:g} s, steady: after"),
            "", f"| model | window | {head} | {vhead} | body rate rad/s | forecasts |",
            "|---|---|" + "---|" * (3 + len(VEL_STEPS) + 2), *rows, "", resid[0].upper() + resid[1:] + ".", "",
            f"Response to a {PULSE:g} rad/s pulse on the flown rotor speeds over {PULSE_STEPS} steps, against the "
            "oracle's:",
            "", "| model | " + " | ".join(f"body-rate gain @{s}" for s in RATE_STEPS)
            + " | velocity response error @10 | ticks |", "|---|" + "---|" * (len(RATE_STEPS) + 2), *resp_rows])
    return 0


if __name__ == "__main__":
    sys.exit(main())
