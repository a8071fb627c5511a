"""``lhdyn demo``: start predictor_node on the bundled model, replay a sample bag into it in real time,
print forecast accuracy, and write a PNG of forecasts against the real path.

    lhdyn demo [--bag bags/flight_001_parabola] [--model PATH] [--seconds 15] [--out out/demo]
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from . import resources, state
from .errors import DataError, LhdynError

REPO = Path(__file__).resolve().parents[1]


def add_arguments(p) -> None:
    p.add_argument("--bag", default=None, help="bag to replay (default: the test flight of bags/manifest.json)")
    p.add_argument("--model", default=None, help="checkpoint (default: the bundled lhdyn_ros/pretrained model)")
    p.add_argument("--seconds", type=float, default=None, help="replay only the first S seconds")
    p.add_argument("--out", default="out/demo", help="directory for forecast_vs_real.png and demo.json")


def _default_bag() -> Path:
    manifest = REPO / "bags" / "manifest.json"
    if not manifest.is_file():
        raise DataError("no sample bags", REPO / "bags", hint="pass --bag PATH")
    m = json.loads(manifest.read_text())
    test = [f for f in m["flights"] if f["split"] == "test"] or m["flights"]
    return REPO / "bags" / test[0]["bag"]


def _plot(flight, rx, acc, png: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(13, 5.5))
    ax.plot(flight.p[:, 0], flight.p[:, 1], color="0.3", lw=1.5, label="real path (odometry)")
    keys = sorted(rx.paths)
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
    steps = np.arange(1, len(acc["per_step_mean_m"]) + 1) * 10
    ax2.plot(steps, acc["per_step_mean_m"], color="tab:red", label="forecast")
    ax2.axhline(acc["hold_avg_mean_m"], color="0.5", ls="--", label="hold position (mean over horizon)")
    ax2.set_xlabel("forecast time ahead [ms]")
    ax2.set_ylabel("mean position error [m]")
    ax2.set_title(f"position error over {acc['compared']} forecasts")
    ax2.legend()
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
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
    node = launch([sys.executable, "-m", "lhdyn_ros.node.predictor_node", "--ros-args", "-p",
                   f"model_path:={model}"], log)
    try:
        rclpy.init()
        client = ReplayClient()
        if not client.wait_for({client.pub_odom: 1, client.pub_motor: 1}, 60) or node.poll() is not None:
            raise LhdynError("predictor_node did not start", str(log), hint="read the log")
        client.spin_for(1.0)
        print(f"replaying {bag.name}: {flight.t[-1]:.1f} s at {state.RATE_HZ:g} Hz odometry, in real time ...",
              flush=True)
        client.replay(flights, rate_hz=state.RATE_HZ)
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
    per = acc["per_step_mean_m"]
    print(f"position error over {acc['compared']} forecasts (mean):")
    print(f"  {'ahead':>8} {'forecast':>10}")
    for k in (10, 30, 60):
        if k <= len(per):
            print(f"  {k * 10:>6} ms {per[k - 1]:>8.3f} m")
    print(f"  over the horizon: {acc['avg_mean_m']:.3f} m (holding the current position: "
          f"{acc['hold_avg_mean_m']:.3f} m)")
    png = out / "forecast_vs_real.png"
    _plot(flight, client.rx, acc, png)
    (out / "demo.json").write_text(json.dumps({"bag": str(bag), "model": str(model), "latency": lat,
                                               "accuracy": acc}, indent=2))
    print(f"wrote {png} and {out / 'demo.json'}")
    return 0
