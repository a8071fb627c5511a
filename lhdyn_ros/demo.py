"""``lhdyn demo``: start predictor_node on the bundled model, replay a sample bag into it in real time with
each odometry message's recorded future motor speeds as ``~/planned_controls`` (what a planner sends: its
plan), print forecast accuracy beside the constant-velocity and hold-position guesses; then fly the same
path in closed loop in RotorPy (lockstep, no wind), with RotorPy's SE(3) controller and with the planner on
the bundled planner model; write a PNG of the forecasts against the real path, of the three errors over the
same time axis and of the two closed-loop flights.

    lhdyn demo [--bag bags/flight_001_parabola] [--model PATH] [--seconds 15] [--controls planned|held]
               [--fly | --no-fly] [--out out/demo]

The figure is a row of panels, each a function ``(ax, flight, rx, acc, loop)`` in :data:`PANELS`.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from . import files, quaternion, resources, state
from .errors import DataError, LhdynError

REPO = Path(__file__).resolve().parents[1]


def add_arguments(p) -> None:
    p.add_argument("--bag", default=None, help="bag to replay (default: the test flight of bags/manifest.json)")
    p.add_argument("--model", default=None, help="checkpoint (default: the bundled lhdyn_ros/pretrained model)")
    p.add_argument("--seconds", type=float, default=None, help="replay only the first S seconds")
    p.add_argument("--controls", choices=("planned", "held"), default="planned",
                   help="future motor speeds of each forecast: planned (the recorded ones, sent as "
                   "~/planned_controls, as a planner sends its plan) or held (the node holds the last command)")
    p.add_argument("--fly", action=argparse.BooleanOptionalAction, default=True,
                   help="fly the flight's path in closed loop too: SE(3) and the planner on the bundled planner "
                   "model (lockstep RotorPy, no wind)")
    p.add_argument("--out", default="out/demo", help="directory for forecast_vs_real.png and demo.json")


def _default_bag() -> Path:
    manifest = REPO / "bags" / "manifest.json"
    if not manifest.is_file():
        raise DataError("no sample bags", REPO / "bags", hint="pass --bag PATH")
    m = json.loads(manifest.read_text())
    test = [f for f in m["flights"] if f["split"] == "test"] or m["flights"]
    return REPO / "bags" / test[0]["bag"]


def _paths_panel(ax, flight, rx, acc, loop) -> None:
    """Top view: the real path and every few 60-step forecasts."""
    ax.plot(flight.p[:, 0], flight.p[:, 1], color="0.3", lw=1.5, label="real path (odometry)")
    # those whose horizon the recording covers (the ones compared): beyond its end the plan is held
    keys = sorted(k for k in rx.paths if k in rx.flight_time and rx.flight_time[k][1] + 0.6 <= flight.t[-1])
    every = max(1, len(keys) // 30)
    for n, key in enumerate(keys[::every]):
        pos = rx.paths[key]
        ax.plot(pos[:, 0], pos[:, 1], color="tab:red", lw=1.0, alpha=0.8, label="60-step forecasts" if n == 0 else None)
        ax.plot(pos[0, 0], pos[0, 1], ".", color="tab:red", ms=3)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best")
    ax.set_title(f"{flight.name}: forecasts from predictor_node (every {every * 10} ms shown)")


def _error_panel(ax, flight, rx, acc, loop) -> None:
    """Mean position error against time ahead: the forecast and the two guesses, same axis."""
    import numpy as np

    steps = np.arange(1, acc["horizon_steps"] + 1) * 10
    ax.plot(steps, acc["per_step_mean_m"], color="tab:red", label="forecast (learned model)")
    ax.plot(steps, acc["cv_per_step_mean_m"], color="tab:blue", ls="--", label="constant velocity")
    ax.plot(steps, acc["hold_per_step_mean_m"], color="0.5", ls=":", label="hold position")
    ax.set_xlabel("time ahead [ms]")
    ax.set_ylabel("mean position error [m]")
    ax.set_title(f"position error over {acc['compared']} forecasts")
    ax.legend()


def _closed_loop_panel(ax, flight, rx, acc, loop) -> None:
    """Top view: the flight's path flown in closed loop by SE(3) and by the planner (``loop``: None to skip)."""
    if not loop:
        ax.set_axis_off()
        ax.set_title("closed loop not flown (--no-fly)")
        return
    ref = loop["se3"]["p_ref"]
    ax.plot(ref[:, 0], ref[:, 1], color="0.3", lw=1.5, label="reference (the recorded path)")
    for key, color in (("se3", "tab:blue"), ("physics", "tab:green"), ("planner", "tab:red")):
        r = loop[key]
        p = r["p"]
        ax.plot(p[:, 0], p[:, 1], color=color, lw=1.0, label=f"{r['label']}: RMSE {r['rmse_m']:.3f} m")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best")
    ax.set_title("the same path flown in closed loop (RotorPy, lockstep, no wind)")


#: the figure's panels, left to right
PANELS = [_paths_panel, _error_panel, _closed_loop_panel]


def recorded_path(bag: Path, flight):
    """``(t, p, v, yaw)`` of the flight's path: the simulator's ground truth where the bag has one beside it
    (``<name>.gt.npz``, the sample bags), else the odometry's positions and velocities averaged over 0.1 s
    (a reference's acceleration is the central difference of its velocities: raw odometry noise would make it
    a few m/s² of noise). s from the flight's start, m and m/s world, rad."""
    import numpy as np

    gt = bag.parent / (bag.name.removesuffix(".bag") + ".gt.npz")
    if gt.is_file():
        with np.load(gt) as d:
            t, p, v, q = (np.asarray(d[k], dtype=np.float64) for k in ("t", "p", "v", "q"))
        keep = t <= flight.t[-1] + 1e-9
        t, p, v, q = t[keep] - t[0], p[keep], v[keep], q[keep]
    else:
        kernel = np.ones(11) / 11.0
        smooth = lambda x: np.stack([np.convolve(np.pad(c, 5, mode="edge"), kernel, "valid") for c in x.T], 1)  # noqa: E731
        t, p, v, q = flight.t - flight.t[0], smooth(flight.p), smooth(flight.v_world), flight.q
    return t, p, v, np.unwrap(quaternion.yaw(q))


def fly_the_path(bag: Path, flight) -> dict:
    """The flight's path (:func:`recorded_path`) as a reference, flown in RotorPy (lockstep, hummingbird, no
    wind, noise x1) by SE(3), by the planner on the bundled planner model's fitted physics + observer and by
    the planner on the bundled planner model: ``{"se3": result, "physics": result, "planner": result}``
    (:func:`lhdyn_ros.planning.fly.fly`'s, ``p`` as an array)."""
    import numpy as np

    from .planning.fly import fly
    from .planning.reference import Reference

    t, p, v, yaw = recorded_path(bag, flight)
    ref = Reference(t, p, v, yaw, name=flight.name)
    out = {}
    for key, controller, label in (("se3", "se3", "SE(3)"), ("physics", "physics", "planner, fitted physics"),
                                   ("planner", "learned", "planner, bundled planner model")):
        r = fly(ref, controller, model=None if controller == "se3" else "planner")
        out[key] = dict(r, p=np.asarray(r["p"]), p_ref=np.asarray(r["p_ref"]), label=label)
    return out


def _plot(flight, rx, acc, png: Path, loop=None, panels=PANELS) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(panels), figsize=(6.5 * len(panels), 5.5), squeeze=False)
    for panel, ax in zip(panels, axes[0]):
        panel(ax, flight, rx, acc, loop)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    files.write_atomic(png, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)


def run(args) -> int:
    os.environ.update(resources.loopback_env())  # before rclpy starts: DDS traffic stays on 127.0.0.1
    import rclpy

    from .tools.replay import ReplayClient, accuracy, latency_summary, launch, load_flights, stop

    bag = Path(args.bag) if args.bag else _default_bag()
    model = Path(args.model) if args.model else resources.bundled_model()
    if not model.is_file():
        raise LhdynError("model file does not exist", str(model),
                         hint="pass --model RUN/model.pt, or rebuild the bundled model (see README)")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    flights = load_flights([bag], seconds=args.seconds)
    flight = flights[0]
    log = out / "predictor_node.log"
    print(f"starting predictor_node on {model} (log: {log})", flush=True)
    # no candidate batches in the demo: no candidate_node
    node = launch([sys.executable, "-m", "lhdyn_ros.node.predictor_node", "--ros-args", "-p",
                   f"model_path:={model}", "-p", "candidate_node:=none"], log)
    try:
        rclpy.init()
        client = ReplayClient()
        if not client.wait_for({client.pub_odom: 1, client.pub_motor: 1}, 60) or node.poll() is not None:
            raise LhdynError("predictor_node did not start", str(log), hint="read the log")
        client.spin_for(1.0)
        planned = args.controls == "planned"
        print(f"replaying {bag.name}: {flight.t[-1]:.1f} s at {state.RATE_HZ:g} Hz odometry, in real time, "
              + ("each with its recorded future motor speeds as ~/planned_controls" if planned else
                 "the last motor speeds held over the horizon") + " ...", flush=True)
        client.replay(flights, rate_hz=state.RATE_HZ, plan_steps=60 if planned else 0)
        client.spin_for(1.0)
        lat = latency_summary(client.rx)
        acc = accuracy(flights, client.rx)
    finally:
        stop(node)
        if rclpy.ok():
            rclpy.shutdown()
    if not acc.get("compared"):
        raise LhdynError("no forecasts came back", str(log), hint="read the node log")
    print(f"\nforecasts: {lat['forecast']['n']} for {lat['odometry_sent']} odometry messages, "
          f"latency p50 {lat['forecast']['p50_ms']:.1f} ms, p99 {lat['forecast']['p99_ms']:.1f} ms, "
          f"non-finite {lat['nonfinite_paths']}")
    print(f"position error over {acc['compared']} forecasts (mean):")
    print(f"  {'ahead':>8} {'forecast':>10} {'const. vel.':>12} {'hold pos.':>10}")
    for k in (10, 30, 60):
        if k <= acc["horizon_steps"]:
            e, c, h = (acc[f"{x}per_step_mean_m"][k - 1] for x in ("", "cv_", "hold_"))
            print(f"  {k * 10:>6} ms {e:>8.3f} m {c:>10.3f} m {h:>8.3f} m")
    print(f"  {'mean':>9} {acc['avg_mean_m']:>8.3f} m {acc['cv_avg_mean_m']:>10.3f} m {acc['hold_avg_mean_m']:>8.3f} m"
          "  (over the horizon)")
    loop = None
    if args.fly:
        print(f"\nflying {flight.name}'s path in closed loop (RotorPy, lockstep, no wind) ...", flush=True)
        loop = fly_the_path(bag, flight)
        for r in loop.values():
            plan = (f", plan p50 {r['plan_ms_p50']:.1f} ms p99 {r['plan_ms_p99']:.1f} ms"
                    if r["plans"] else "")
            print(f"  {r['label']:<31} RMSE {r['rmse_m']:.3f} m, max {r['max_error_m']:.3f} m"
                  + (f" (stopped: {r['crash_reason']})" if r["crashed"] else "") + plan)
    png = out / "forecast_vs_real.png"
    _plot(flight, client.rx, acc, png, loop)
    closed = {k: {f: r[f] for f in ("label", "rmse_m", "max_error_m", "crashed", "plan_ms_p50", "plan_ms_p99",
                                    "checkpoint")} for k, r in (loop or {}).items()}
    files.write_json(out / "demo.json", {"bag": str(bag), "model": str(model), "controls": args.controls,
                                         "latency": lat, "accuracy": acc, "closed_loop": closed})
    print(f"wrote {png} and {out / 'demo.json'}")
    return 0
