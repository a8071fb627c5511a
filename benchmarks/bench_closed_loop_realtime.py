"""Real-time closed loop through ROS 2: planning time, the predictor's latency with and without the planner,
non-finite commands, and where the planner's forecasts should come from.

One run, every phase on the same machine in the same minutes (report ratios), seed by seed: phases 1, 2, 3
and 5 of a seed, then those of the next (``--seeds``), so that the machine's drift over the run reaches the
baseline and the planner flights alike; then the ``--command-rates`` and the lockstep flight.

1. ``baseline``: sim_node flown by RotorPy's SE(3) controller + predictor_node (no planner), once per seed:
   the predictor's odometry -> Path p50/p99 without the planner (``lhdyn fly --realtime --controller se3``);
   the ratios below are to the p99 of all their samples pooled, and each configuration's pooled the same way
   is compared with it (every sample after the warm-up: ``predictor_latency_ms.samples_ms``);
2. one flight per planner budget and seed (``--budgets HxKxI[s],...``: horizon T x knots x iterations, s: no
   line search; GN; ``--cfg``: other PlannerConfig fields for all of them; ``--seeds``), the planner node on
   ``--controller``'s dynamics in its own process beside the predictor, latency compensation on
   (``plan_delay_s`` -1, measured): plan p50/p99 against the control period, the planner's odometry ->
   plan-ready delay and the error of its predicted start against the stale one, the predictor's p99 as a
   ratio to phase 1, non-finite commands, fallbacks, RMSE;
3. ``--uncompensated``: the ``--compare`` budget with the compensation off (``plan_delay_s`` 0), and
   ``--command-rates``: with the commands taken from the plan at each rate instead of 100 Hz;
4. ``--lockstep`` (default on): the ``--compare`` budget through the same three nodes with the plant in
   lockstep with the planner (what they fly when the CPU is not what limits them);
5. ``--sources``: an MPPI budget flown per seed with its candidates' costs in-process and through
   candidate_node (planner_node ``forecast_source`` candidates);
6. ``--round-trip`` (default off): the ``--compare`` planner on one history planned in this process, alternately
   with its rollouts computed in-process (:class:`lhdyn_ros.planning.dynamics.EngineDynamics`) and sent as
   ``/predictor_node/candidates`` batches to the running predictor's candidate server (the answers' states
   are the predictor's, from its own newest odometry), while an SE(3) hover flight feeds it odometry at
   100 Hz.

    .venv/bin/python benchmarks/bench_closed_loop_realtime.py [--reference lemniscate:1] [--seconds 6]
        [--controller learned] [--budgets 30x2x1s,20x2x1s] [--cfg w_smooth=0.1,w_rate=0.5] [--seeds 0,1]
        [--command-rates 50] [--sources 30x3x1 [--mppi-cfg samples=64,...]] [--json OUT]
        [--markdown docs/results/closed_loop_realtime.md]
    .venv/bin/python benchmarks/bench_closed_loop_realtime.py --from-json OUT --markdown FILE   # the table again

Machine: say which (cores, load); every figure of a run is measured in that run.
"""
from __future__ import annotations

import argparse
import os
import re
import sys
import threading
import time
from pathlib import Path

import numpy as np

from lhdyn_ros.planning.fly import FlyOptions, load_reference, setup
from lhdyn_ros.planning.mpc import PlannerConfig
from lhdyn_ros.planning.realtime import run_realtime


def _fly_realtime(opts, cfg=None, **kw) -> dict:
    """One real-time flight of ``opts`` (a FlyOptions), as ``lhdyn fly --realtime`` flies it."""
    return run_realtime(opts, cfg, setup(opts), load_reference(opts.reference, opts.seed, opts.seconds), **kw)


KEYS = ("rmse_m", "max_error_m", "crashed", "plan_ms_p50", "plan_ms_p99", "plans", "fallbacks", "fallback_commands",
        "nonfinite_commands", "effort_rad_s")


def node_params(items: list) -> dict:
    """``NAME:=VALUE`` items as a node's parameters: true / false as bools, others as given (the node parses
    and checks them)."""
    out = {}
    for item in items:
        name, _, value = item.partition(":=")
        out[name] = {"true": True, "false": False}.get(value.lower(), value)
    return out


def budget(spec: str, **fields) -> PlannerConfig:
    """``HxKxI`` (horizon T x knots x Gauss-Newton iterations), ``s`` at the end: skip_line_search (one
    batched call of 4·K + 1 rollouts per iteration); ``fields``: other PlannerConfig fields; the rest the
    planner's defaults."""
    skip = spec.endswith("s")
    h, k, i = (int(x) for x in spec.lower().rstrip("s").split("x"))
    return PlannerConfig(**{**dict(horizon=h, knots=k, iterations=i, first_iterations=max(i, 2),
                                   skip_line_search=skip), **fields})


def cfg_fields(text: str) -> dict:
    """``name=value,...`` -> PlannerConfig fields, each value of its field's type."""
    import dataclasses
    types = {f.name: type(f.default) for f in dataclasses.fields(PlannerConfig)}
    out = {}
    for item in filter(None, text.split(",")):
        k, v = item.split("=")
        out[k] = (v.lower() in ("1", "true")) if types[k] is bool else types[k](v)
    return out


def summary(r: dict) -> dict:
    out = {k: r.get(k) for k in KEYS}
    out["fallback_reasons"] = r.get("fallback_reasons")
    out["predictor_latency_ms"] = r["predictor_latency_ms"]
    out["sim_late_ticks"] = r["counts"]["late_ticks"]
    out["sim_max_lag_s"] = r["max_lag_s"]
    out["sim_pauses"], out["sim_paused_s"] = r["counts"]["pauses"], r["paused_s"]
    out["command_late_ms"] = r.get("command_late_ms")
    out["delay"] = r.get("delay")
    return out


class CandidateDynamics:
    """A Dynamics whose rollout is a round trip through ``/predictor_node/candidates``: the controls published
    as one batch, the answer (K, T, 13) awaited (float64). The predictor forecasts from its own history."""

    def __init__(self, like, node, timeout_s: float = 2.0):
        from std_msgs.msg import Float32MultiArray

        from lhdyn_ros.tools.replay import QOS
        self.name, self.dt, self.history = "candidates", like.dt, like.history
        self.u_hover, self.u_min, self.u_max = like.u_hover, like.u_min, like.u_max
        self.node, self.timeout_s = node, timeout_s
        self.pub = node.create_publisher(Float32MultiArray, "/predictor_node/candidates", QOS)
        node.create_subscription(Float32MultiArray, "/predictor_node/candidate_forecasts", self._on_answer, QOS)
        self.seq, self.answers, self.lost = 0, {}, 0
        self.cond = threading.Condition()

    def _on_answer(self, msg) -> None:
        label = msg.layout.dim[0].label
        dims = [d.size for d in msg.layout.dim]
        with self.cond:
            self.answers[label] = np.asarray(msg.data, dtype=np.float64).reshape(dims)
            self.cond.notify_all()

    def rollout(self, history_rows, controls):
        from lhdyn_ros.node import convert
        self.seq += 1
        label = f"candidate#{self.seq}"
        msg = convert.multiarray_out(np.asarray(controls, dtype=np.float32), [label, "step", "motor"])
        self.pub.publish(msg)
        end = time.monotonic() + self.timeout_s
        with self.cond:
            while label not in self.answers and time.monotonic() < end:
                self.cond.wait(0.005)
            out = self.answers.pop(label, None)
        if out is None:
            self.lost += 1
            return np.full(controls.shape[:2] + (13,), np.nan)
        return out


def round_trip(opts, cfg, n_plans: int, run_dir: Path) -> dict:
    """Phase 4 (module doc): in-process against candidates round-trip plan times, alternately, during an SE(3)
    real-time flight that feeds the predictor."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from lhdyn_ros import state
    from lhdyn_ros.planning import dynamics
    from lhdyn_ros.planning.mpc import Planner
    from lhdyn_ros.planning.reference import Reference

    local = dynamics.make(opts.controller, opts.model)
    rclpy.init()
    node = rclpy.create_node("lhdyn_bench_round_trip")
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    spinner = threading.Thread(target=ex.spin, daemon=True)
    spinner.start()
    remote = CandidateDynamics(local, node)
    rows = np.zeros((local.history, state.ROW_DIM))
    rows[:, state.Q.start], rows[:, state.P.start + 2], rows[:, state.U] = 1.0, 1.0, local.u_hover
    ref = Reference.from_poses(np.array([0.0, 60.0]), np.array([[0, 0, 1.0], [3, 0, 1.0]]), np.zeros(2))
    plans = {"in_process": Planner(local, cfg), "round_trip": Planner(remote, cfg)}
    times = {k: [] for k in plans}
    result = {}

    def flight():  # long enough for the start-up and the plans; the SE(3) flight feeds the predictor meanwhile
        result["flight"] = _fly_realtime(FlyOptions(reference="hover:0.3", controller="se3",
                                                   seconds=60.0 + 0.2 * n_plans, model=opts.model), cfg,
                                        run_dir=run_dir, predictor_params={"candidate_node": "spawn"})
    th = threading.Thread(target=flight, daemon=True)
    th.start()
    end = time.monotonic() + 180.0  # until the candidate server answers (its model loaded, odometry flowing)
    while time.monotonic() < end and not np.all(np.isfinite(remote.rollout(rows, rows[None, -1:, state.U]))):
        time.sleep(0.5)
    for p in plans.values():
        p.plan(rows, 0.0, ref)  # buffers built
    for i in range(n_plans):
        for name, p in plans.items():
            r = p.plan(rows, 0.02 * (i + 1), ref)
            times[name].append(r.ms)
        time.sleep(0.02)
    th.join()
    ex.shutdown()
    node.destroy_node()
    rclpy.shutdown()
    out = {name: {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)), "n": len(v)}
           for name, v in times.items()}
    out["round_trip_lost_batches"] = remote.lost
    out["predictor_latency_ms"] = result.get("flight", {}).get("predictor_latency_ms")
    return out


def pooled_p99(flights) -> float | None:
    """The predictor's odometry -> Path p99 (ms) over every sample of ``flights`` (summaries) together: a burst
    that lands in one flight moves a pooled percentile far less than that flight's own."""
    a = np.concatenate([np.asarray(f["predictor_latency_ms"].get("samples_ms") or [], dtype=float)
                        for f in flights] or [np.zeros(0)])
    return float(np.percentile(a, 99)) if len(a) else None


def baseline_p99(report: dict) -> float:
    """The predictor's odometry -> Path p99 without the planner (ms): pooled over the baseline flights."""
    return pooled_p99(report["baselines"].values())


def groups(report: dict) -> dict:
    """``{configuration: [flight summaries]}``: each planner configuration's flights over the seeds, by each
    flight's ``configuration`` (a run's JSON without it: its name less " seed N")."""
    out = {}
    for part in ("budgets", "uncompensated", "command_rates", "sources"):
        for name, s in report.get(part, {}).items():
            label = {"budgets": "{} compensated", "uncompensated": "{} uncompensated"}.get(part, "{}")
            key = s.get("configuration") or label.format(re.sub(r" seed \d+", "", name))
            out.setdefault(key, []).append(s)
    return out


def markdown(report: dict) -> str:
    """The run as a markdown table (docs/planner_node.md splices it in: scripts/update_docs_tables.py)."""
    nan = float("nan")

    def f(x, fmt=".1f"):
        return "-" if x is None else format(x, fmt)
    p99_base = baseline_p99(report)
    rows = []
    for name, b in report["baselines"].items():
        lat = b["predictor_latency_ms"]
        rows.append((f"SE(3) alone, no planner, {name} (baseline)", "-", "-", "-", "-", "-", "-", f(lat.get("p50")),
                     f(lat.get("p99")), f(lat["p99"] / p99_base, ".2f") if lat.get("n") else "-", "-", "-",
                     f(b.get("sim_paused_s"), ".2f"), f(b["rmse_m"], ".3f")))

    def row(name, s):
        lat, d = s["predictor_latency_ms"], s.get("delay") or {}
        ratio = lat["p99"] / p99_base if lat.get("n") and p99_base else None
        start = (f"{f(d.get('start_error_m_p50'), '.3f')} / {f(d.get('uncompensated_error_m_p50'), '.3f')}"
                 if d.get("start_checks") else "-")
        return (name, f(s["plan_ms_p50"]), f(s["plan_ms_p99"]), "yes" if s["plan_p99_within_period"] else "no",
                f"{f(d.get('latency_ms_p50'))} / {f(d.get('latency_ms_p99'))}", f(d.get("delay_steps_mean")),
                start, f(lat.get("p50", nan)), f(lat.get("p99", nan)), f(ratio, ".2f"),
                str(s["nonfinite_commands"]), str(s["fallback_commands"]), f(s.get("sim_paused_s"), ".2f"),
                f"{s['rmse_m']:.3f}" + (" (crashed)" if s["crashed"] else ""))
    for name, s in report["budgets"].items():
        rows.append(row(f"planner {name}, compensated", s))
    for name, s in report.get("uncompensated", {}).items():
        rows.append(row(f"planner {name}, uncompensated (plan_delay_s 0)", s))
    for rate, s in report["command_rates"].items():
        rows.append(row(f"planner {report['compare']}, commands {rate} Hz", s))
    for name, s in report.get("sources", {}).items():
        rows.append(row(f"planner {name}", s))
    head = ("run", "plan p50 ms", "plan p99 ms", f"p99 within {report['period_ms']:.0f} ms",
            "odometry -> plan p50 / p99 ms", "steps ahead", "start error m, predicted / stale",
            "predictor p50 ms", "predictor p99 ms", "p99 / baseline", "non-finite commands", "fallback commands",
            "plant paused s", "RMSE m")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    lines += ["", "The predictor's odometry -> Path p99 pooled over each configuration's flights (every sample "
              "after the warm-up), against the baseline flights pooled the same way:", "",
              "| configuration | flights | pooled p99 ms | / baseline |", "|---|---|---|---|",
              f"| SE(3) alone, no planner (baseline) | {len(report['baselines'])} | {f(p99_base)} | 1.00 |"]
    for name, flights in groups(report).items():
        p99 = pooled_p99(flights)
        lines.append(f"| planner {name} | {len(flights)} | {f(p99)} | "
                     f"{f(p99 / p99_base, '.2f') if p99 and p99_base else '-'} |")
    ls = report.get("lockstep")
    if ls:
        lines += ["", "The same nodes in lockstep (the plant waits for each command; sim_node `clock: lockstep`, "
                  f"the planner on its /clock), planner {report['compare']}: RMSE {ls['rmse_m']:.4f} m, max "
                  f"{ls['max_error_m']:.3f} m, crashed {ls['crashed']}, non-finite commands "
                  f"{ls['nonfinite_commands']}, plan p50 {ls['plan_ms_p50']:.1f} / p99 {ls['plan_ms_p99']:.1f} ms "
                  "of wall time."]
    rt = report.get("round_trip")
    if rt:
        lines += ["", f"Plan {report['compare']}, same planner and history, alternately: in-process "
                  f"p50 {rt['in_process']['p50']:.1f} / p99 {rt['in_process']['p99']:.1f} ms; through "
                  f"`/predictor_node/candidates` p50 {rt['round_trip']['p50']:.1f} / p99 "
                  f"{rt['round_trip']['p99']:.1f} ms ({rt['round_trip_lost_batches']} batches unanswered in 2 s)."]
    if report.get("sources"):
        mcfg = ", ".join(f"{k} {v}" for k, v in report.get("mppi_cfg", {}).items())
        lines += ["", f"MPPI {report['mppi']} ({mcfg}): in-process, its candidates' costs from the planner's own "
                  "engine; candidates, from candidate_node's costs answer (planner_node forecast_source candidates, "
                  "candidate_node started on its own)."]
    cfg = ", ".join(f"{k} {v}" for k, v in report.get("cfg", {}).items()) or "the planner's defaults"
    for node in ("predictor", "planner", "sim"):
        if report.get(f"{node}_params"):
            cfg += f"; {node}_node " + ", ".join(f"{k} {v}" for k, v in report[f"{node}_params"].items())
    lines += ["", f"{report['controller']} dynamics, reference {report['reference']}, {report['seconds']:g} s per "
              f"flight (SE(3) for the first {report['warmup_s']:g} s), planning at {report['rate_hz']:g} Hz, cost "
              f"weights: {cfg}; budgets T x knots x iterations (s: one batched call per iteration, no line "
              f"search); {CPUS_TEXT[report.get('cpus', 'shared')]}; machine: {report['machine']}, load "
              f"{report['load_at_end']:.1f} at the end ({report['others']})."]
    return "\n".join(lines) + "\n"


#: the flights' --cpus, as the table's note says it
CPUS_TEXT = {"split": "CPUs split (`--cpus split`: planner_node and candidate_node on the last CPU, "
                      "predictor_node, sim_node and the latency receiver on the others)",
             "shared": "CPUs shared (`--cpus shared`: every process on every CPU)"}


def _planner_delay(run_dir: Path) -> dict | None:
    """The planner node's latency figures of a flight (its result file's ``delay``)."""
    import json
    try:
        return json.loads((run_dir / "planner.json").read_text()).get("delay")
    except (OSError, ValueError):
        return None


def others() -> str:
    """The other processes using the CPU (ps: %CPU over each one's lifetime, nice, program), for the report."""
    import subprocess
    try:
        out = subprocess.run(["ps", "-eo", "pid=,pcpu=,ni=,args="], capture_output=True, text=True,
                             timeout=10).stdout.splitlines()
    except (OSError, subprocess.SubprocessError):
        return "others unknown"
    busy = []
    for line in out:
        pid, cpu, ni, *args = line.split()
        if int(pid) == os.getpid() or float(cpu) < 10.0 or args[0] == "ps":
            continue
        prog = next((Path(a).name for a in args[1:] if a.endswith(".py") or a.startswith("lhdyn_ros.")),
                    Path(args[0]).name)
        busy.append((float(cpu), f"{prog} nice {ni} {float(cpu):.0f} %"))
    busy.sort(reverse=True)
    return "other processes at >= 10 % CPU: " + (", ".join(b for _, b in busy[:8]) or "none")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--reference", default="lemniscate:1")
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--warmup", type=float, default=0.5, help="seconds flown by SE(3) first (the planner's "
                    "history fills meanwhile)")
    ap.add_argument("--controller", default="learned", choices=("learned", "physics", "nominal"))
    ap.add_argument("--model", default=None)
    ap.add_argument("--rate", type=float, default=50.0, help="planning rate, Hz")
    ap.add_argument("--budgets", default="30x2x1s,20x2x1s",
                    help="horizon x knots x iterations[s], ... (s: skip_line_search; 50x8x2: the planner's defaults)")
    ap.add_argument("--cfg", default="w_smooth=0.1,w_rate=0.5", help="other PlannerConfig fields of every "
                    "budget, name=value,... (lockstep flies them too)")
    ap.add_argument("--seeds", default="0", help="seeds (noise) flown per budget")
    ap.add_argument("--compare", default="30x2x1s", help="the budget flown uncompensated, at the other command "
                    "rates, in lockstep and planned in-process against the candidates round trip")
    ap.add_argument("--uncompensated", type=int, default=1, help="fly --compare with plan_delay_s 0 too (0: skip)")
    ap.add_argument("--command-rates", default="", help="command rates to fly --compare with besides 100 Hz")
    ap.add_argument("--sources", default="", help="an MPPI budget HxKxI flown per seed twice, its costs in-process "
                    "and through candidate_node (forecast_source candidates), e.g. 30x3x1 (empty: skip)")
    ap.add_argument("--mppi-cfg", default="samples=32,sigma=30,skip_mean_check=1,first_iterations=1",
                    help="PlannerConfig fields of --sources besides --cfg")
    ap.add_argument("--round-trip", type=int, default=0, help="plans of each kind in phase 5 (0: skip)")
    ap.add_argument("--lockstep", type=int, default=1, help="fly the --compare budget through the same nodes in "
                    "lockstep too (sim_node clock: lockstep, planner on use_sim_time; 0: skip)")
    ap.add_argument("--predictor-param", action="append", default=[], metavar="NAME:=VALUE",
                    help="a predictor_node parameter for every flight, e.g. forecast_newest_only:=true")
    ap.add_argument("--planner-param", action="append", default=[], metavar="NAME:=VALUE",
                    help="a planner_node parameter for every planner flight, e.g. nice:=5")
    ap.add_argument("--sim-param", action="append", default=[], metavar="NAME:=VALUE",
                    help="a sim_node parameter for every flight, e.g. nice:=0")
    ap.add_argument("--cpus", default="split", choices=("split", "shared"),
                    help="lhdyn fly --cpus of every flight: split (the planner on a CPU of its own) or shared")
    ap.add_argument("--json", default=None)
    ap.add_argument("--from-json", default=None, help="no flights: write the table of a run's --json file")
    ap.add_argument("--markdown", default=None, help="write the table here (docs/results/closed_loop_realtime.md)")
    ap.add_argument("--keep", default="/tmp/lhdyn_bench_closed_loop_realtime", help="the nodes' logs and results")
    args = ap.parse_args()
    if args.from_json:
        import json

        from lhdyn_ros.tools import results
        results.publish(markdown(json.loads(Path(args.from_json).read_text())), args.markdown)
        return 0
    from lhdyn_ros import resources
    os.environ.update(resources.loopback_env())
    os.environ.setdefault("ROS_DOMAIN_ID", str(150 + os.getpid() % 80))  # this process and every node's
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    keep = Path(args.keep)
    period_ms = 1e3 / args.rate
    fields = cfg_fields(args.cfg)
    report = {"machine": f"{os.cpu_count()} cores, load {os.getloadavg()[0]:.1f} at start",
              "reference": args.reference, "seconds": args.seconds, "controller": args.controller,
              "rate_hz": args.rate, "period_ms": period_ms, "compare": args.compare, "cfg": fields,
              "warmup_s": args.warmup, "others": others(), "nice": os.nice(0), "cpus": args.cpus}
    base_opts = dict(reference=args.reference, seconds=args.seconds, model=args.model, rate=args.rate,
                     warmup=args.warmup, cpus=args.cpus)

    predictor, planner = node_params(args.predictor_param), node_params(args.planner_param)
    sim = node_params(args.sim_param)
    report["predictor_params"], report["planner_params"], report["sim_params"] = predictor, planner, sim

    def fly_realtime(opts, cfg=None, **kw):  # every flight with the predictor's and planner's parameters
        kw["planner_params"] = {**planner, **(kw.get("planner_params") or {})} or None
        kw["sim_params"] = {**sim, **(kw.get("sim_params") or {})} or None
        return _fly_realtime(opts, cfg, predictor_params=predictor or None, **kw)

    t0 = time.time()
    seeds = [int(x) for x in args.seeds.split(",") if x]
    budgets = [b for b in args.budgets.split(",") if b]

    def one(name, configuration, cfg, params=None, seed=0, source="in_process"):
        r = fly_realtime(FlyOptions(controller=args.controller, seed=seed, forecast_source=source, **base_opts), cfg,
                         run_dir=keep / name, planner_params=params)
        r["delay"] = _planner_delay(keep / name)
        s = summary(r)
        s["configuration"] = configuration  # what groups() pools this flight's latencies under
        lat = r["predictor_latency_ms"]
        s["plan_p99_within_period"] = bool(r["plans"] and r["plan_ms_p99"] <= period_ms)
        print(f"{name}: plan p50 {r['plan_ms_p50']:.1f} p99 {r['plan_ms_p99']:.1f} ms (period {period_ms:.0f} ms), "
              f"predictor p99 {lat.get('p99', float('nan')):.1f} ms, non-finite commands {r['nonfinite_commands']}, "
              f"fallbacks {r['fallbacks']} {r['fallback_reasons']}, RMSE {r['rmse_m']:.3f} m, crashed {r['crashed']}",
              flush=True)
        return s

    report["baselines"], report["budgets"], report["uncompensated"], report["sources"] = {}, {}, {}, {}
    report["mppi"] = args.sources
    if args.sources:
        mppi = budget(args.sources, **{**fields, "method": "mppi", **cfg_fields(args.mppi_cfg)})
        report["mppi_cfg"] = cfg_fields(args.mppi_cfg)
    for seed in seeds:  # seed by seed, the baseline first: the machine's drift over the run is in both sides
        base = fly_realtime(FlyOptions(controller="se3", seed=seed, **base_opts), run_dir=keep / f"baseline_{seed}")
        report["baselines"][f"seed {seed}"] = summary(base)
        lat = base["predictor_latency_ms"]
        print(f"baseline (SE(3), no planner) seed {seed}: predictor odometry->Path p50 {lat.get('p50', 0):.1f} p99 "
              f"{lat.get('p99', 0):.1f} ms, RMSE {base['rmse_m']:.3f} m", flush=True)
        for spec in budgets:
            report["budgets"][f"{spec} seed {seed}"] = one(f"budget_{spec}_{seed}", f"{spec} compensated",
                                                           budget(spec, **fields), seed=seed)
        if args.uncompensated:
            report["uncompensated"][f"{args.compare} seed {seed}"] = one(
                f"uncompensated_{args.compare}_{seed}", f"{args.compare} uncompensated", budget(args.compare, **fields),
                {"plan_delay_s": 0.0}, seed=seed)
        if args.sources:  # the same MPPI planner, its candidates' costs from its own engine or from candidate_node
            for source in ("in_process", "candidates"):
                shown = source.replace("_", "-")
                report["sources"][f"MPPI {args.sources} seed {seed}, {shown}"] = one(
                    f"mppi_{args.sources}_{seed}_{source}", f"MPPI {args.sources}, {shown}", mppi, seed=seed,
                    source=source)
    print(f"baseline p99 (pooled over {len(seeds)} flights): {baseline_p99(report):.2f} ms", flush=True)
    report["command_rates"] = {}
    for rate in [float(x) for x in args.command_rates.split(",") if x]:
        report["command_rates"][f"{rate:g}"] = one(f"commands_{rate:g}hz_{args.compare}",
                                                   f"{args.compare}, commands {rate:g} Hz",
                                                   budget(args.compare, **fields), {"command_rate_hz": rate})
    if args.lockstep:  # the same nodes, the plant waiting for each command: what they fly given the CPU
        r = fly_realtime(FlyOptions(controller=args.controller, **base_opts), budget(args.compare, **fields),
                         run_dir=keep / "lockstep", sim_params={"clock": "lockstep", "wait_command_s": 5.0},
                         planner_params={"use_sim_time": True, "plan_timeout_s": 10.0})
        report["lockstep"] = {k: r[k] for k in KEYS} | {
            "fallback_reasons": r["fallback_reasons"],
            "command_waits_timed_out": r["counts"]["command_waits_timed_out"]}
        print(f"lockstep {args.compare} through the same nodes: RMSE {r['rmse_m']:.4f} m, max "
              f"{r['max_error_m']:.3f} m, crashed {r['crashed']}, non-finite commands {r['nonfinite_commands']}",
              flush=True)
    if args.round_trip:
        rt = round_trip(argparse.Namespace(**base_opts, controller=args.controller), budget(args.compare, **fields),
                        args.round_trip, keep / "round_trip")
        report["round_trip"] = rt
        print(f"plan {args.compare} in-process p50 {rt['in_process']['p50']:.1f} p99 {rt['in_process']['p99']:.1f} ms; "
              f"through /predictor_node/candidates p50 {rt['round_trip']['p50']:.1f} p99 {rt['round_trip']['p99']:.1f}"
              f" ms ({rt['round_trip_lost_batches']} batches unanswered)", flush=True)
    report["wall_s"] = time.time() - t0
    report["load_at_end"] = os.getloadavg()[0]
    from lhdyn_ros import files
    from lhdyn_ros.tools import results
    if args.json:
        files.write_json(args.json, report, indent=1)
    results.publish(markdown(report), args.markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
