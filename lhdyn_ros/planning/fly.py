"""``lhdyn fly``: one closed-loop flight in RotorPy, lockstep (the simulator waits for the controller).

The loop, per 10 ms tick (the odometry rate, 100 Hz, also the models' step):

1. the plant (:class:`lhdyn_ros.planning.plant.Plant`, RK4 at 400 Hz) is measured: a noisy row in the
   :mod:`lhdyn_ros.state` layout (odometry + measured rotor speeds), appended to the history of the last H;
2. the controller acts: ``se3`` (RotorPy's geometric controller) computes a rotor speed command from that
   measurement every tick; a planner (``nominal``, ``physics``, ``learned``: the same
   :class:`lhdyn_ros.planning.mpc.Planner`, only the dynamics differ) re-plans every ``1 / rate`` s from the
   history and in between the commands come from its plan;
3. the plant runs 10 ms on those commands. A plan's control j is the rotor speed the model expects over
   step j; the motors lag their command by the vehicle's time constant ``tau_m``, so each 2.5 ms physics
   step commands the plan's speed ``tau_m`` ahead (the first-order lag's inverse to first order).

Every flight starts on the reference (its position, velocity and flatness attitude) and flies the first
``warmup`` s to fill the history; the error counts from then on. ``warmup_by`` flies it: ``se3`` (RotorPy's
geometric controller, what a user's drone would do), or ``oracle-wind`` (the planner on the simulator's own
physics and wind, lockstep only: it hands over a few cm off the reference, so every controller that takes
over starts from the same nearly exact state; SE(3) hands over 0.1-0.2 m off at an aggressive start, and
the first second of any controller's tracking is then its recovery from that). It ends at
``seconds``, or as crashed when the plant diverges (non-finite, |v| > 40 m/s, |ω| > 40 rad/s) or the
position error exceeds ``max_error`` m. Planning time is wall-clock per plan (not part of the sim's time).
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import asdict, dataclass

import numpy as np

from .. import files, options, state
from ..errors import LhdynError
from . import delay
from .mpc import Planner, PlannerConfig
from .plant import Plant, command_index
from .reference import Reference

#: ``oracle`` and ``oracle-wind``: the planner on the simulator's own physics; ``physics-known-disturbance``
#: and ``learned-known-disturbance``: those models told the plant's current disturbance (benchmark bounds)
CONTROLLERS = ("se3", "nominal", "physics", "learned", "oracle", "oracle-wind", "physics-known-disturbance",
               "learned-known-disturbance")
#: who flies the warm-up (module doc)
WARMUP_BY = ("se3", "oracle-wind")
TICK = 0.01  # s: odometry period and the models' step


@dataclass
class FlyOptions:
    """``lhdyn fly`` (planner settings: :class:`lhdyn_ros.planning.mpc.PlannerConfig`)."""

    reference: str = options.option(options.REQUIRED, "a CSV file (t,x,y,z[,vx,vy,vz,yaw]) or family[:speed]",
                                    metavar="FILE.csv|FAMILY[:SPEED]")
    controller: str = options.option("learned", "who flies: se3 alone, or the planner on a model",
                                     choices=CONTROLLERS)
    model: str | None = options.option(None, "checkpoint of the learned and physics models, or planner (the "
                                       "bundled model fine-tuned on the planner's own flights); several, "
                                       "comma-separated: their ensemble (mean forecast)",
                                       default_text="the bundled model")
    regime: str | None = options.option(None, "take vehicle, wind and noise from this lhdyn simulate regime",
                                        default_text="hummingbird, no wind, noise x1")
    vehicle: str | None = options.option(None, "vehicle preset (overrides the regime's)",
                                         default_text="the regime's or hummingbird")
    wind: str | None = options.option(None, "wind: none, steady, gusty, strong (overrides the regime's)",
                                      default_text="the regime's or none")
    noise: float | None = options.option(None, "measurement noise scale (overrides the regime's)",
                                         default_text="the regime's or 1")
    seconds: float | None = options.option(None, "flight length, s", default_text="the reference's; 12 for a family")
    seed: int = options.option(0, "seed of a built-in reference, the wind and the noise")
    rate: float = options.option(50.0, "planning rate, Hz (at most 100)", minimum=1.0)
    warmup: float = options.option(0.2, "seconds flown first to fill the history", minimum=0.0)
    warmup_by: str = options.option("se3", "who flies the warm-up: se3, or oracle-wind (the planner on the "
                                    "simulator's physics and wind; lockstep): every controller then takes over "
                                    "on the reference", choices=WARMUP_BY)
    max_error: float = options.option(3.0, "position error that counts as a crash, m", minimum=0.1)
    json: str | None = options.option(None, "write the result here (atomically)", metavar="OUT.json")
    realtime: bool = options.option(False, "fly through ROS 2: predictor and planner nodes as processes")
    plan_delay: float = options.option(0.0, "lockstep: each plan acts this long after the state it starts from, "
                                       "the previous plan's controls in between (a real-time loop's delay), s",
                                       minimum=0.0)
    compensate_delay: bool = options.option(False, "lockstep with --plan-delay: plan from the history rolled "
                                            "forward over the delay under the queued controls (planner_node's "
                                            "latency compensation)")
    dither: float = options.option(0.0, "lockstep: add a random offset per rotor, normal with this standard "
                                   "deviation, to each plan's commands until the next plan (exploration for "
                                   "flights recorded as training data), rad/s", minimum=0.0)
    forecast_source: str = options.option("in_process", "--realtime: the planner's MPPI costs from its own "
                                          "rollout (in_process) or from the predictor's candidate_node "
                                          "(candidates; --method mppi)", choices=("in_process", "candidates"))
    cpus: str = options.option("split", "--realtime: split: planner_node and candidate_node on the last CPU "
                               "this process may use, predictor_node, the simulator and this process's forecast "
                               "receiver on the others (with 2 CPUs or more), so plans and forecasts never wait "
                               "for each other; shared: every process on every CPU", choices=("split", "shared"))


def setup(opts: FlyOptions) -> dict:
    """The flight's vehicle, wind and noise from ``--regime`` and the overrides."""
    from ..data.simulate import REGIMES, VEHICLES, WINDS

    vehicle, wind, noise = "hummingbird", "none", 1.0
    if opts.regime is not None:
        if opts.regime not in REGIMES:
            raise LhdynError(f"unknown regime {opts.regime!r}", "--regime", hint=f"use one of {', '.join(REGIMES)}")
        r = REGIMES[opts.regime]
        vehicle, wind, noise = r.vehicles[0], r.winds[0], float(r.noise[0])
    vehicle = opts.vehicle or vehicle
    wind = opts.wind or wind
    noise = noise if opts.noise is None else float(opts.noise)
    if vehicle not in VEHICLES:
        raise LhdynError(f"unknown vehicle {vehicle!r}", "--vehicle", hint=f"use one of {', '.join(VEHICLES)}")
    if wind not in WINDS:
        raise LhdynError(f"unknown wind {wind!r}", "--wind", hint=f"use one of {', '.join(WINDS)}")
    return {"vehicle": vehicle, "wind": wind, "noise": noise}


def load_reference(spec: str, seed: int, seconds: float | None) -> Reference:
    try:
        return Reference.parse(spec, seed=seed, seconds=12.0 if seconds is None else seconds)
    except ValueError as exc:
        raise LhdynError(str(exc), "--reference") from exc


def make_planner(controller: str, model=None, vehicle: str = "hummingbird", cfg: PlannerConfig | None = None):
    """The planner of ``controller`` (``nominal``, ``physics``, ``learned``) on its dynamics."""
    from . import dynamics

    return Planner(dynamics.make(controller, model, vehicle), cfg or PlannerConfig())


def fly(reference: Reference, controller: str = "learned", planner: Planner | None = None, vehicle="hummingbird",
        wind="none", noise=1.0, seed=0, seconds: float | None = None, rate: float = 50.0, warmup: float = 0.2,
        max_error: float = 3.0, model=None, keep_rows: bool = False, warmup_by: str = "se3",
        plan_delay: float = 0.0, compensate_delay: bool = False, dither: float = 0.0) -> dict:
    """Fly ``reference`` once (module doc); returns the result dict (see :func:`summarize`); ``keep_rows``
    adds the measured and true rows every tick (``rows_measured``, ``rows_true``, NumPy (N, 17)).
    ``plan_delay`` (s): a plan of ``planner`` made from the state at t acts from t + plan_delay (physics step
    resolution), the commands before it (the warm-up's until the first) until then; its controls keep their
    times (control j over ``[t + j·dt, t + (j+1)·dt)``). ``compensate_delay``: the plan starts from the
    history rolled forward ⌈plan_delay / dt⌉ steps under the controls already queued, its time base that much
    later (:mod:`lhdyn_ros.planning.delay`, as planner_node does). ``dither`` (rad/s): each plan of ``planner``
    is commanded with a random offset per rotor added (normal, this standard deviation, drawn from the seed;
    clipped to the motor limits), so that flights recorded as training data hold rotor speeds that do not
    follow from the state alone; the plan kept for the next warm start is the planner's own."""
    from rotorpy.controllers.quadrotor_control import SE3Control

    if controller not in CONTROLLERS:
        raise ValueError(f"controller must be one of {CONTROLLERS}, not {controller!r}")
    if warmup_by not in WARMUP_BY:
        raise ValueError(f"warmup_by must be one of {WARMUP_BY}, not {warmup_by!r}")
    if controller != "se3" and planner is None:
        planner = make_planner(controller, model, vehicle)
    warm = None
    if warmup_by != "se3":
        warm = make_planner(warmup_by, None, vehicle, planner.cfg if planner else None)
    seconds = reference.duration if seconds is None else float(seconds)
    every = max(1, int(round(1.0 / (rate * TICK))))
    plant = Plant(vehicle, wind, noise, seed, reference)
    se3 = SE3Control(plant.params)
    lead = float(plant.params["tau_m"])
    sub = int(round(TICK / plant.dt))
    history = deque(maxlen=planner.dynamics.history if planner else state.HISTORY)
    n_ticks = int(round(seconds / TICK))
    n_warm = int(round(warmup / TICK))
    log = {k: [] for k in ("t", "p", "p_ref", "cmd", "wind", "measured", "true")}
    plan_ms, fallbacks, reasons = [], 0, {}
    plan, plan_t, plan_by = None, 0.0, None
    pending = deque()  # (acts from s, time base s, controls) of the plans made and not yet acting (plan_delay)
    newest = None      # (time base, controls) of the newest plan made: the controls queued over the delay
    ahead = delay.steps_ahead(plan_delay, TICK, 10 ** 6) if compensate_delay else 0
    crashed, why = False, ""
    explore = np.random.default_rng([int(seed), 31])
    if planner is not None:
        planner.reset()

    def commanded(controls):  # a plan of the planner as commanded, dithered by --dither
        if dither <= 0:
            return controls
        return np.clip(controls + explore.normal(0.0, dither, 4), planner.u_min, planner.u_max)

    for k in range(n_ticks + 1):
        t = k * TICK
        row = plant.measure()
        history.append(row)
        truth = plant.truth()
        if keep_rows:
            log["measured"].append(row)
            log["true"].append(truth)
        p_ref = reference.sample([t])[0][0]
        log["t"].append(t)
        log["p"].append(truth[state.P])
        log["p_ref"].append(p_ref)
        log["wind"].append(plant.wind_velocity())
        err = float(np.linalg.norm(truth[state.P] - p_ref))
        if plant.crashed or not math.isfinite(err):
            crashed, why = True, "the plant diverged"
            break
        if k >= n_warm and err > max_error:
            crashed, why = True, f"position error {err:.1f} m > {max_error:g} m"
            break
        if k == n_ticks:
            break
        warming = k < n_warm or len(history) < history.maxlen
        flier = warm if warming else (None if controller == "se3" else planner)
        if flier is None:
            cmd = se3.update(t, plant.rotorpy_state(row), reference.flat(t))["cmd_motor_speeds"]
            cmds = [np.asarray(cmd, dtype=np.float64)] * sub
        elif flier is planner and (plan_delay > 0 or ahead):  # a real-time loop's delay, in lockstep
            if newest is None or (k - n_warm) % every == 0:
                if hasattr(planner.dynamics, "observe_plant"):
                    planner.dynamics.observe_plant(plant)
                start, t_base = np.array(history), t
                if ahead:
                    queued = delay.queued_controls(newest, t + TICK * np.arange(ahead + 1), TICK, math.inf,
                                                   row[state.U])
                    start, t_base = delay.predict_history(planner.dynamics.rollout, start, queued), t + ahead * TICK
                result = planner.plan(start, t_base, reference)
                newest = (t_base, commanded(result.controls))
                pending.append((t + plan_delay, t_base, newest[1]))
                plan_ms.append(result.ms)
                if not result.ok:
                    fallbacks += 1
                    reasons[result.reason] = reasons.get(result.reason, 0) + 1
            cmds, cmd = [], None
            for i in range(sub):
                ts = t + i * plant.dt
                while pending and pending[0][0] <= ts + 1e-9:
                    _, plan_t, plan = pending.popleft()
                    plan_by = planner
                if plan is None:  # SE(3)'s warm-up until the first plan acts
                    if cmd is None:
                        cmd = np.asarray(se3.update(t, plant.rotorpy_state(row), reference.flat(t))["cmd_motor_speeds"],
                                         dtype=np.float64)
                    cmds.append(cmd)
                else:
                    cmds.append(plan[min(command_index(ts - plan_t, lead, TICK), len(plan) - 1)])
        else:
            if plan is None or flier is not plan_by or (k - n_warm) % every == 0:
                if hasattr(flier.dynamics, "observe_plant"):  # a benchmark bound's view of the plant
                    flier.dynamics.observe_plant(plant)
                window = np.array(history)
                if len(window) < flier.dynamics.history:  # the oracle's warm-up: it reads the last row only
                    window = np.concatenate([np.repeat(window[:1], flier.dynamics.history - len(window), 0),
                                             window])
                result = flier.plan(window, t, reference)
                plan, plan_t, plan_by = result.controls, t, flier
                if flier is planner:
                    plan = commanded(plan)
                    plan_ms.append(result.ms)
                    if not result.ok:
                        fallbacks += 1
                        reasons[result.reason] = reasons.get(result.reason, 0) + 1
            cmds = [plan[min(command_index(t + i * plant.dt - plan_t, lead, TICK), len(plan) - 1)]
                    for i in range(sub)]
        for c in cmds:
            plant.step(c, plant.dt)
        log["cmd"].append(np.mean(cmds, axis=0))
    rows = {"rows_measured": np.array(log["measured"]), "rows_true": np.array(log["true"])} if keep_rows else {}
    return rows | summarize(log, n_warm, plant, plan_ms, fallbacks, reasons, crashed, why,
                     {"controller": controller, "reference": reference.name, "vehicle": vehicle, "wind": wind,
                      "noise": noise, "seed": seed, "seconds": seconds, "rate_hz": rate, "warmup_s": warmup,
                      "warmup_by": warmup_by, "dither_rad_s": dither, "reference_mean_speed": reference.mean_speed(),
                      "planner": asdict(planner.cfg) if planner else None,
                      "model": getattr(planner.dynamics, "name", None) if planner else None,
                      "checkpoint": getattr(planner.dynamics, "path", None) if planner else None})


def summarize(log, n_warm, plant, plan_ms, fallbacks, reasons, crashed, why, meta) -> dict:
    """The result: ``rmse_m`` and ``max_error_m`` (true position against the reference, every 10 ms after the
    warm-up, up to the crash if any), ``crashed`` and ``crash_reason``, ``plan_ms_p50/p99`` (wall clock),
    ``effort_rad_s`` (RMS command deviation from the vehicle's hover speed), ``smoothness_rad_s`` (RMS command
    change per tick), ``fallbacks``, the flown path (``t``, ``p``, ``p_ref``) and the settings."""
    p, p_ref = np.array(log["p"]), np.array(log["p_ref"])
    e = np.linalg.norm(p - p_ref, axis=1)[n_warm:]
    cmd = np.array(log["cmd"])[n_warm:]
    ms = np.array(plan_ms) if plan_ms else np.zeros(0)
    pct = (lambda q: float(np.percentile(ms, q)) if len(ms) else 0.0)  # noqa: E731
    out = dict(meta)
    out.update({
        "rmse_m": float(np.sqrt(np.mean(e * e))) if len(e) else float("nan"),
        "max_error_m": float(e.max()) if len(e) else float("nan"),
        "crashed": bool(crashed), "crash_reason": why,
        "flown_s": float(log["t"][-1]) if log["t"] else 0.0,
        "plan_ms_p50": pct(50), "plan_ms_p99": pct(99), "plan_ms_mean": float(ms.mean()) if len(ms) else 0.0,
        "plans": int(len(ms)), "fallbacks": int(fallbacks), "fallback_reasons": reasons,
        "effort_rad_s": float(np.sqrt(np.mean((cmd - plant.u_hover) ** 2))) if len(cmd) else 0.0,
        "smoothness_rad_s": float(np.sqrt(np.mean(np.diff(cmd, axis=0) ** 2))) if len(cmd) > 1 else 0.0,
        "wind_rms_m_s": float(np.sqrt(np.mean(np.sum(np.array(log["wind"]) ** 2, axis=1)))),
        "t": [round(x, 4) for x in log["t"]],
        "p": np.round(p, 4).tolist(), "p_ref": np.round(p_ref, 4).tolist(),
    })
    return out


def as_flight(result: dict, name: str, split: str = "train", crash_cut: float = 0.3):
    """The measured rows of a ``fly(..., keep_rows=True)`` result as a :class:`lhdyn_ros.data.flight.Flight`
    on the 100 Hz tick grid, t from 0 s: what the controller saw (noisy odometry and rotor speeds, the SE(3)
    warm-up included). A crashed flight loses its last ``crash_cut`` s (the divergence is the plant's, not
    data to learn)."""
    from ..data.flight import Flight

    rows = np.asarray(result.get("rows_measured", ()), dtype=np.float64)
    if rows.ndim != 2 or rows.shape[1] != state.ROW_DIM:
        raise ValueError(f"{name}: the result has no measured rows (fly with keep_rows=True)")
    if result["crashed"]:
        rows = rows[:max(0, len(rows) - int(round(crash_cut / TICK)))]
    t = np.arange(len(rows)) * TICK
    meta = {k: result.get(k) for k in ("controller", "reference", "vehicle", "wind", "noise", "seed")}
    return Flight(name, np.column_stack([t, rows]), split=split, meta={"source": "lhdyn fly", **meta})


def write_json(path, result: dict) -> None:
    """``result`` to ``path`` atomically (:func:`lhdyn_ros.files.write_json`)."""
    files.write_json(path, result, indent=None)


def line(result: dict) -> str:
    """One line of a result for the terminal."""
    text = (f"{result['controller']:>8} on {result['reference']}: RMSE {result['rmse_m']:.3f} m, max "
            f"{result['max_error_m']:.3f} m, effort {result['effort_rad_s']:.0f} rad/s")
    if result["plans"]:
        text += f", plan p50 {result['plan_ms_p50']:.1f} ms p99 {result['plan_ms_p99']:.1f} ms"
    if result["fallbacks"]:
        text += f", {result['fallbacks']} fallbacks"
    if result["crashed"]:
        text += f", CRASHED at {result['flown_s']:.2f} s ({result['crash_reason']})"
    return text


# ----------------------------------------------------------------------------------------------- CLI
def add_arguments(parser):
    options.add_arguments(parser, FlyOptions)
    group = parser.add_argument_group("planner")
    options.add_arguments(group, PlannerConfig)


def run(args) -> int:
    import torch

    from .dynamics import BOUNDS

    torch.set_num_threads(1)
    opts = options.from_args(FlyOptions, args)
    cfg = options.from_args(PlannerConfig, args)
    if opts.rate > 100.0:
        raise LhdynError(f"{opts.rate:g} Hz is above the odometry rate", "--rate", hint="use at most 100")
    where = setup(opts)
    reference = load_reference(opts.reference, opts.seed, opts.seconds)
    if opts.realtime and opts.controller in BOUNDS:
        raise LhdynError(f"{opts.controller} is a lockstep benchmark bound (it reads the simulator's state)",
                         "--controller", hint="fly it without --realtime")
    if opts.realtime and opts.warmup_by != "se3":
        raise LhdynError(f"the {opts.warmup_by} warm-up is a lockstep benchmark tool", "--warmup-by",
                         hint="fly --realtime with the se3 warm-up")
    if opts.forecast_source != "in_process" and not opts.realtime:
        raise LhdynError(f"--forecast-source {opts.forecast_source} flies through ROS 2", "--forecast-source",
                         hint="add --realtime")
    if opts.realtime and opts.dither:
        raise LhdynError("--dither perturbs the commands of a lockstep flight", "--dither",
                         hint="drop it with --realtime, or fly lockstep")
    if opts.realtime and (opts.plan_delay or opts.compensate_delay):
        raise LhdynError("--plan-delay and --compensate-delay emulate a real-time loop in lockstep",
                         "--plan-delay", hint="drop them with --realtime (planner_node measures its delay)")
    if opts.realtime:
        try:
            from .realtime import run_realtime
        except ImportError as exc:
            raise LhdynError(f"the real-time mode is not available ({exc})", "--realtime",
                             hint="fly lockstep (without --realtime)") from exc
        result = run_realtime(opts, cfg, where, reference)
    else:
        planner = None if opts.controller == "se3" else make_planner(opts.controller, opts.model, where["vehicle"],
                                                                     cfg)
        result = fly(reference, opts.controller, planner, where["vehicle"], where["wind"], where["noise"],
                     opts.seed, opts.seconds, opts.rate, opts.warmup, opts.max_error, warmup_by=opts.warmup_by,
                     plan_delay=opts.plan_delay, compensate_delay=opts.compensate_delay, dither=opts.dither)
    print(line(result))
    if opts.json:
        write_json(opts.json, result)
    return 0


__all__ = ["FlyOptions", "fly", "make_planner", "summarize", "as_flight", "write_json", "line", "CONTROLLERS",
           "add_arguments", "run"]
