"""Draw docs/architecture.png: where each module sits (data -> model -> training -> evaluation -> engine ->
nodes and planner) and the ROS 2 processes with their topics and services.

    .venv/bin/python scripts/architecture_diagram.py [--out docs/architecture.png]

The picture is drawn from the lists below; change them with the code they describe.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import FancyBboxPatch  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent

#: the package's rooms in the order data flows: (title, modules, commands)
ROOMS = [
    ("data", "data/: bagio, importers, resample, limits,\nflight (datasets), windows, simulate",
     "lhdyn simulate, lhdyn bag2dataset"),
    ("model", "model.py (encoders, predictors, physics prior),\nrollout.py, baselines.py, state.py, quaternion.py",
     ""),
    ("training", "train.py, checkpoint.py (model.pt), sweep.py", "lhdyn train, lhdyn sweep"),
    ("evaluation", "evaluate.py, metrics.py, sweep_report.py", "lhdyn evaluate, lhdyn sweep-report"),
    ("engine", "engine.py (fast forecasts), export.py (ONNX)", "lhdyn export"),
    ("node", "node/: forecaster (ROS-free), predictor_node,\ncandidate_node, planner_node, sim_node, parameters",
     "lhdyn demo"),
    ("planner", "planning/: dynamics, reference, mpc (Planner),\nplant (RotorPy), fly", "lhdyn fly"),
]

#: processes: name -> (x, y, text, height); ours are drawn blue
PROCESSES = {
    "drone": (7.6, 4.6, "sim_node\n(RotorPy plant,\n400 Hz)\n\nor your drone", 7.4),
    "predictor": (11.6, 7.6, "predictor_node\n(model.pt -> engine)", 1.2),
    "candidate": (11.6, 4.6, "candidate_node\n(model.pt -> engine)", 1.2),
    "planner": (11.6, 1.6, "planner_node\n(MPC on model.pt's\ndynamics)", 1.2),
    "clients": (15.6, 7.6, "planners, RViz,\nany client", 1.2),
    "sampler": (15.6, 4.6, "a sampling planner\n(MPPI, CEM, ...)", 1.2),
    "route": (15.6, 1.6, "mission / route", 1.2),
}
OURS = ("drone", "predictor", "candidate", "planner")
#: topics and services, all horizontal: (from, to, label, style, offset in y); a service has both heads
LINKS = [
    ("drone", "predictor", "/odom (Odometry)\n/motor_speeds", "topic", 0.0),
    ("drone", "candidate", "/odom, /motor_speeds", "topic", 0.0),
    ("drone", "planner", "/odom, /motor_speeds", "topic", 0.3),
    ("planner", "drone", "/motor_commands (4, rad/s)", "topic", -0.3),
    ("predictor", "clients", "~/forecast (Path), ~/forecast_state", "topic", 0.35),
    ("clients", "predictor", "~/get_forecast (GetPlan service)", "service", 0.0),
    ("clients", "predictor", "~/planned_controls", "topic", -0.35),
    ("sampler", "candidate", "~/candidates, ~/candidate_cost_requests\n~/candidate_reference (Path)", "topic", 0.25),
    ("candidate", "sampler", "~/candidate_forecasts (K x T x 13)\n~/candidate_costs (K costs + best)", "topic",
     -0.25),
    ("route", "planner", "~/reference (Path)", "topic", 0.0),
]


def box(ax, x, y, text, w=2.5, h=1.0, face="#eef3fb", edge="#3465a4", size=9, weight="normal"):
    ax.add_patch(FancyBboxPatch((x - w / 2, y - h / 2), w, h, boxstyle="round,pad=0.06", fc=face, ec=edge, lw=1.3))
    ax.text(x, y, text, ha="center", va="center", fontsize=size, weight=weight)


def arrow(ax, a, b, label="", style="topic", offset=0.0, color="#333333"):
    (x0, y0), (x1, y1) = a, b
    arrowstyle = "<|-|>" if style == "service" else "-|>"
    ax.annotate("", xy=(x1, y1 + offset), xytext=(x0, y0 + offset),
                arrowprops=dict(arrowstyle=arrowstyle, color=color, lw=1.2, shrinkA=4, shrinkB=4,
                                linestyle="--" if style == "dashed" else "-"))
    if label:
        ax.text((x0 + x1) / 2, (y0 + y1) / 2 + offset + 0.05, label, ha="center", va="bottom", fontsize=7.5,
                color=color, bbox=dict(fc="white", ec="none", alpha=0.85, pad=0.5))


def side(name, towards) -> float:
    """x of the side of process ``name``'s box that faces process ``towards`` (boxes 2.5 wide)."""
    x, tx = PROCESSES[name][0], PROCESSES[towards][0]
    return x + (1.3 if tx > x else -1.3)


def draw(out: Path) -> Path:
    fig, ax = plt.subplots(figsize=(17, 9.6))
    ax.set_xlim(0, 17)
    ax.set_ylim(-0.6, 9.3)
    ax.axis("off")

    # left: the package's rooms, top to bottom in the order data flows
    ax.text(2.9, 9.05, "lhdyn_ros: where each module sits", ha="center", fontsize=12, weight="bold")
    ys = [8.2 - 1.22 * i for i in range(len(ROOMS))]
    for (title, modules, commands), y in zip(ROOMS, ys):
        text = f"{title}\n{modules}" + (f"\n[{commands}]" if commands else "")
        box(ax, 2.9, y, text, w=5.3, h=0.86, size=8)
    for y0, y1 in zip(ys, ys[1:]):
        arrow(ax, (2.9, y0 - 0.47), (2.9, y1 + 0.47))
    ax.text(2.9, -0.3, "bags -> dataset -> model.pt -> tables; model.pt -> nodes and planner\n"
            "shared by all: cli.py (lhdyn COMMAND), options.py, errors.py, files.py, resources.py", ha="center",
            va="center", fontsize=8, style="italic")

    # right: the ROS 2 processes, topics and services
    ax.text(11.6, 9.05, "ROS 2 processes, topics (->) and services (<->)", ha="center", fontsize=12,
            weight="bold")
    for name, (x, y, text, h) in PROCESSES.items():
        ours = name in OURS
        box(ax, x, y, text, w=2.5, h=h, face="#eef3fb" if ours else "#f4f4f4",
            edge="#3465a4" if ours else "#888888", size=9, weight="bold" if ours else "normal")
    for src, dst, label, style, offset in LINKS:
        y = PROCESSES[dst if src == "drone" else src][1]
        arrow(ax, (side(src, dst), y), (side(dst, src), y), label, style, offset)
    arrow(ax, (11.6, 6.95), (11.6, 5.25), "starts, restarts\n(candidate_node: spawn)", "dashed", color="#8f5902")
    box(ax, 11.45, -0.2, "/diagnostics (DiagnosticArray): every node above publishes its status and counts",
        w=10.4, h=0.45, face="#fff7e6", edge="#c17d11", size=8.5)
    ax.plot([6.05, 6.05], [-0.5, 9.2], color="#bbbbbb", lw=1)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=str(ROOT / "docs" / "architecture.png"))
    a = p.parse_args(argv)
    print(f"wrote {draw(Path(a.out))}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
