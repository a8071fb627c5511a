"""``lhdyn fly --realtime``: one closed-loop flight through ROS 2, in real time (wall clock).

Three processes on the loopback-only DDS profile (:func:`lhdyn_ros.resources.loopback_env`), in a DDS domain
of their own (``ROS_DOMAIN_ID`` 150 + pid % 80, or ``LHDYN_FLY_DOMAIN_ID``), so no other ROS graph on the
machine sees the commands:

- ``predictor_node`` (:mod:`lhdyn_ros.node.predictor_node`): 60-step forecasts of every odometry message,
  as any user of the flight would have them; its odometry -> Path latency is measured here;
- ``planner_node`` (:mod:`lhdyn_ros.node.planner_node`): the same :class:`~lhdyn_ros.planning.mpc.Planner`
  as lockstep on the ``controller``'s dynamics, in its own process, the reference from a CSV written here,
  at :data:`PLANNER_NICE` (its plans yield the CPU to the predictor's forecasts and the plant on a shared
  core); not started for ``--controller se3``. With ``--forecast-source candidates`` (``--method mppi``) its MPPI
  gets the costs from a ``candidate_node`` started on its own (``candidate_torch_threads`` 1); sim_node is
  started once this process sees both ends of the cost requests and answers too (a request sent while they
  still match is lost), and it also waits for candidate_node's odometry subscription;
- ``sim_node`` (:mod:`lhdyn_ros.node.sim_node`): the plant in real time, flown by RotorPy's SE(3)
  controller for the warm-up (the whole flight for ``se3``) and then by the planner's commands, at
  :data:`SIM_NICE` (it stands in for the vehicle, whose physics takes no CPU from the nodes under test). It
  starts its clock once the other two subscribe to its odometry and the planner publishes commands.

This process receives the forecasts (serialized, the receive time noted before any conversion) and
matches them with the odometry send times the simulator records; sim_node is started only once this
process's forecast subscription has matched predictor_node's publisher, so no forecast of the flight is
missed for discovery.

CPUs (``--cpus``, :func:`cpu_sets`): ``split`` runs planner_node and candidate_node on the last CPU this
process may use and predictor_node, sim_node and this process's receiver on the others, so a plan never holds
a forecast or the plant back, and the plant (which stands in for the vehicle) never holds a plan back (each
process inherits the CPU set it is started with, every thread of it); ``shared`` lets every process run on
every CPU. Returned (``lhdyn fly`` prints its line and writes it to ``--json``): the lockstep keys
(:func:`lhdyn_ros.planning.fly.summarize`: ``rmse_m``, ``max_error_m``, ``crashed``,
``plan_ms_p50`` / ``plan_ms_p99`` (the planner node's, per plan), ``effort_rad_s``, ...) plus
``nonfinite_commands`` (commands the simulator refused as non-finite or malformed, and any the planner
replaced), ``fallbacks`` (plans not made or not used: :mod:`lhdyn_ros.node.controller`) with
``fallback_reasons`` and ``fallback_commands``, and ``predictor_latency_ms`` (odometry -> Path p50 / p99 of
the odometry from the warm-up's end on, ``from_s``).
"""
from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from ..errors import LhdynError

#: seconds a node may take to start (load its model, discover the others) before the flight is abandoned
START_TIMEOUT_S = 120.0


def _domain_id() -> str:
    return os.environ.get("LHDYN_FLY_DOMAIN_ID", str(150 + os.getpid() % 80))


def _ros_args(params: dict) -> list:
    """``--ros-args -p name:=value ...``; a float keeps its type (``20.0``, ``1.0e-05``: a ROS double)."""
    from ..node.parameters import yaml_value

    out = ["--ros-args"]
    for k, v in params.items():
        text = yaml_value(v) if isinstance(v, (bool, float)) else str(v)
        out += ["-p", f"{k}:={text}"]
    return out


#: planner_node's ``nice`` in a flight: the predictor's forecasts and the plant run first on a shared core, and
#: the plans still fit their period (docs/results/closed_loop_realtime.md, ``--planner-param nice:=0`` beside it)
PLANNER_NICE = 2
#: sim_node's ``nice`` in a flight: the plant (~half a core: RotorPy at 400 Hz and the odometry) yields to the
#: nodes under test on their shared core, as a vehicle's physics would not take their CPU; without it the
#: predictor's forecasts queue behind the plant's ticks (odometry -> Path p99 about twice as long)
SIM_NICE = 10
#: predictor_node's parameters in a flight besides the model: no candidate server of its own
PREDICTOR_PARAMS = {"torch_threads": 1, "candidate_node": "none"}
#: ``--forecast-source candidates``: candidate_node on its own (one torch thread, as the in-process planner's),
#: on predictor_node's default topics, answering the planner's cost requests
CANDIDATE_PARAMS = {"candidate_torch_threads": 1}
#: ``--cpus split``: the processes on the last CPU (the planner's); the rest on the others
PLANNER_CPU = ("planner_node", "candidate_node")


def cpu_sets(layout: str, allowed: set | None = None) -> dict:
    """``{process: CPUs}`` of a flight's processes (names of :func:`node_commands` and ``receiver``) for
    ``layout`` ``split`` or ``shared``, from the CPUs this process may use (``allowed``, default
    ``os.sched_getaffinity(0)``); empty (every process on every CPU) for ``shared`` or a single CPU."""
    allowed = sorted(os.sched_getaffinity(0) if allowed is None else allowed)
    if layout == "shared" or len(allowed) < 2:
        return {}
    last, rest = {allowed[-1]}, set(allowed[:-1])
    return {name: last if name in PLANNER_CPU else rest
            for name in ("predictor_node", "sim_node", "receiver", *PLANNER_CPU)}


@contextlib.contextmanager
def _on_cpus(cpus: set | None):
    """This thread on ``cpus`` (None: unchanged) while the block runs: what it starts (a process, a DDS
    participant's threads) keeps them."""
    if not cpus:
        yield
        return
    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, cpus)
    try:
        yield
    finally:
        os.sched_setaffinity(0, before)


#: predictor_node's forecasts, which this process receives to measure their latency
FORECAST_TOPIC = "/predictor_node/forecast"


def paths_ready(node, topics) -> bool:
    """Whether ``node`` (an rclpy node in the flight's domain) sees a publisher and a subscriber on every one
    of ``topics``: both ends of each path (this process's own subscription counts as an end)."""
    return all(node.count_publishers(t) >= 1 and node.count_subscribers(t) >= 1 for t in topics)


def node_commands(opts, cfg, where: dict, run_dir: Path, reference_csv: Path, seconds: float,
                  planner_params: dict | None = None, predictor_params: dict | None = None,
                  sim_params: dict | None = None) -> dict:
    """``{name: argv}`` of the processes of a flight (module doc); ``cfg`` the planner's
    :class:`~lhdyn_ros.planning.mpc.PlannerConfig`; ``planner_params`` / ``predictor_params``: more (or other)
    parameters of those nodes."""
    from ..node.planner_parameters import MPC_PREFIX

    py = [sys.executable, "-m"]
    model = {"model_path": str(opts.model)} if opts.model else {}
    source = getattr(opts, "forecast_source", "in_process")
    planner = opts.controller != "se3"
    remote = planner and source == "candidates"
    cmds = {"predictor_node": py + ["lhdyn_ros.node.predictor_node"] + _ros_args(
        {**model, **PREDICTOR_PARAMS, **(predictor_params or {})})}
    if remote:
        cmds["candidate_node"] = py + ["lhdyn_ros.node.candidate_node"] + _ros_args({**model, **CANDIDATE_PARAMS})
    if planner:
        params = {**model, "controller": opts.controller, "vehicle": where["vehicle"], "torch_threads": 1,
                  "reference_file": str(reference_csv), "control_rate_hz": float(opts.rate),
                  "forecast_source": source, "nice": PLANNER_NICE, "result_path": str(run_dir / "planner.json")}
        params.update({MPC_PREFIX + k: v for k, v in asdict(cfg).items()})
        params.update(planner_params or {})
        cmds["planner_node"] = py + ["lhdyn_ros.node.planner_node"] + _ros_args(params)
    cmds["sim_node"] = py + ["lhdyn_ros.node.sim_node"] + _ros_args({
        "vehicle": where["vehicle"], "wind": where["wind"], "noise_scale": float(where["noise"]),
        "seed": int(opts.seed), "reference": str(opts.reference), "reference_seed": int(opts.seed),
        "seconds": float(seconds), "warmup_s": float(seconds if not planner else opts.warmup),
        "max_error_m": float(opts.max_error), "wait_subscribers": (3 if remote else 2) if planner else 1,
        "start_timeout_s": START_TIMEOUT_S, "result_path": str(run_dir / "sim.json"), "nice": SIM_NICE,
        **(sim_params or {})})
    return cmds


class _ForecastReceiver:
    """An rclpy node in this process: the receive time (perf_counter, system-wide monotonic) of every
    forecast Path, by its header stamp (ns), taken as serialized bytes."""

    def __init__(self, domain_id: int):
        import rclpy
        from nav_msgs.msg import Path as PathMsg
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

        # a context of its own: the caller may have rclpy initialised already (a test, a benchmark)
        self.context = rclpy.Context()
        rclpy.init(args=["lhdyn_fly_realtime"], context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node("lhdyn_fly_receiver", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.received: dict[int, float] = {}
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=50, reliability=ReliabilityPolicy.RELIABLE)
        self.node.create_subscription(PathMsg, FORECAST_TOPIC, self._on_path, qos, raw=True)

    def _on_path(self, raw: bytes) -> None:
        now = time.perf_counter()
        # header.stamp is the first field: int32 sec, uint32 nanosec after the 4-byte encapsulation
        sec, nsec = int.from_bytes(raw[4:8], "little", signed=True), int.from_bytes(raw[8:12], "little")
        self.received.setdefault(sec * 1_000_000_000 + nsec, now)

    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=min(0.05, max(0.0, end - time.monotonic())))

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        if self.context.ok():
            self.context.shutdown()


def latency(sent_stamps, sent_perf, received: dict, from_ns: int = 0) -> dict:
    """Odometry -> Path latency (ms) of every odometry message stamped at ``from_ns`` or later that got a
    forecast: p50, p99, max, n, how many got none, and each one (``samples_ms``, in send order: percentiles
    over several flights pool these)."""
    sent = [(s, p) for s, p in zip(sent_stamps, sent_perf) if s >= from_ns]
    a = np.asarray([received[s] - p for s, p in sent if s in received], dtype=float) * 1e3
    if not len(a):
        return {"n": 0, "without_forecast": len(sent), "samples_ms": []}
    return {"n": int(len(a)), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max()), "without_forecast": int(len(sent) - len(a)),
            "samples_ms": np.round(a, 3).tolist()}


def run_realtime(opts, cfg, where: dict, reference, run_dir=None, env: dict | None = None,
                 planner_params: dict | None = None, predictor_params: dict | None = None,
                 sim_params: dict | None = None) -> dict:
    """Fly once in real time (module doc): ``opts`` :class:`~lhdyn_ros.planning.fly.FlyOptions`, ``cfg`` the
    planner's :class:`~lhdyn_ros.planning.mpc.PlannerConfig` (None: the defaults), ``where`` the vehicle, wind
    and noise (:func:`lhdyn_ros.planning.fly.setup`), ``reference`` the
    :class:`~lhdyn_ros.planning.reference.Reference` of ``opts.reference``; ``run_dir`` keeps the nodes' logs
    and results (default: a temporary directory, removed afterwards); ``planner_params`` /
    ``predictor_params`` / ``sim_params``: more parameters of those nodes (``command_rate_hz``, ...;
    ``sim_params={"clock": "lockstep"}`` with ``planner_params={"use_sim_time": True}``: the same nodes
    in lockstep, independent of the machine's load)."""
    from .. import resources
    from ..node.parameters import BY_NAME
    from ..node.planner_parameters import source_problem
    from ..tools.replay import stop  # rclpy: loaded only for the real-time mode
    from .mpc import PlannerConfig

    cfg = cfg or PlannerConfig()
    if opts.rate > 100.0:
        raise LhdynError(f"{opts.rate:g} Hz is above the odometry rate", "--rate", hint="use at most 100")
    problem = source_problem(getattr(opts, "forecast_source", "in_process"), cfg.method)
    if problem:
        raise LhdynError(problem, "--forecast-source candidates", hint="add --method mppi")
    seconds = reference.duration if opts.seconds is None else float(opts.seconds)
    tmp = None
    if run_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="lhdyn_fly_realtime_")
        run_dir = tmp.name
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    reference_csv = run_dir / "reference.csv"
    reference.write_csv(reference_csv)
    env = resources.loopback_env(env)
    env.setdefault("ROS_DOMAIN_ID", _domain_id())
    env["OMP_NUM_THREADS"] = "1"
    # this process's receiver on the same loopback profile (read when its DDS participant is made)
    os.environ.update({k: env[k] for k in ("FASTRTPS_DEFAULT_PROFILES_FILE", "ROS_AUTOMATIC_DISCOVERY_RANGE",
                                           "RMW_IMPLEMENTATION")})
    cmds = node_commands(opts, cfg, where, run_dir, reference_csv, seconds, planner_params, predictor_params,
                         sim_params)
    procs, logs, signalled = {}, {}, set()
    remote = "candidate_node" in cmds
    cost_topics = {k: BY_NAME[k].default for k in ("candidate_cost_requests_topic", "candidate_costs_topic")}
    cpus = cpu_sets(getattr(opts, "cpus", "split"))
    with _on_cpus(cpus.get("receiver")):  # this thread spins the receiver: on its CPUs for the flight
        receiver = _ForecastReceiver(int(env["ROS_DOMAIN_ID"]))
        try:
            for name, argv in cmds.items():
                if name == "sim_node":  # the flight starts once every path it measures or needs is matched
                    p = {**cost_topics, **(planner_params or {})}
                    _await_paths(receiver, procs, run_dir, (FORECAST_TOPIC,) + (
                        (p["candidate_cost_requests_topic"], p["candidate_costs_topic"]) if remote else ()))
                logs[name] = open(run_dir / f"{name}.log", "wb")
                with _on_cpus(cpus.get(name)):
                    procs[name] = subprocess.Popen(argv, env=env, stdout=logs[name], stderr=subprocess.STDOUT)
            sim = procs["sim_node"]
            deadline = time.monotonic() + START_TIMEOUT_S + seconds + 30.0
            while sim.poll() is None and time.monotonic() < deadline:
                receiver.spin_for(0.2)
                dead = [n for n, p in procs.items() if n != "sim_node" and p.poll() is not None]
                if dead:
                    raise LhdynError(f"{dead[0]} exited with code {procs[dead[0]].returncode}: "
                                     f"{_tail(run_dir / f'{dead[0]}.log')}", "--realtime")
            if "planner_node" in procs:  # at once: its counts stop with the odometry
                procs["planner_node"].send_signal(signal.SIGINT)
                signalled.add("planner_node")
            receiver.spin_for(0.3)  # the last forecasts
            if sim.poll() is None:
                raise LhdynError(f"the flight did not end within {deadline:.0f} s: {_tail(run_dir / 'sim_node.log')}",
                                 "--realtime")
            if sim.returncode != 0:
                raise LhdynError(f"sim_node exited with code {sim.returncode}: {_tail(run_dir / 'sim_node.log')}",
                                 "--realtime")
        finally:
            for name, proc in procs.items():
                stop(proc, 60.0, signalled=name in signalled)
            for f in logs.values():
                f.close()
            receiver.close()
    result = _combine(run_dir, opts, cfg, where, reference, seconds, receiver.received)
    result["cpus"] = {name: sorted(c) for name, c in cpus.items() if name in (*procs, "receiver")}
    if tmp is not None:
        tmp.cleanup()
    return result


def _await_paths(receiver, procs: dict, run_dir: Path, topics: tuple) -> None:
    """Spin ``receiver`` until :func:`paths_ready` on ``topics`` (at most START_TIMEOUT_S)."""
    end = time.monotonic() + START_TIMEOUT_S
    while not paths_ready(receiver.node, topics):
        dead = [n for n, proc in procs.items() if proc.poll() is not None]
        if dead:
            raise LhdynError(f"{dead[0]} exited with code {procs[dead[0]].returncode}: "
                             f"{_tail(run_dir / f'{dead[0]}.log')}", "--realtime")
        if time.monotonic() > end:
            raise LhdynError(f"no publisher and subscriber on each of {', '.join(topics)} within "
                             f"{START_TIMEOUT_S:.0f} s: {_tail(run_dir / 'predictor_node.log')}", "--realtime")
        receiver.spin_for(0.1)


def _tail(path: Path, lines: int = 3) -> str:
    try:
        return " | ".join(path.read_text(errors="replace").strip().splitlines()[-lines:])
    except OSError:
        return "(no log)"


def _read_json(path: Path, what: str) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise LhdynError(f"no result from {what} ({exc})", str(path)) from None


def _checkpoint(opts) -> str | None:
    """The model file the planner flew (as lockstep ``lhdyn fly`` records it): none for se3 and nominal."""
    if opts.controller not in ("learned", "physics"):
        return None
    from .. import resources
    return str(resources.model_file(opts.model))


def _combine(run_dir: Path, opts, cfg, where, reference, seconds, received) -> dict:
    """The flight's result: the simulator's summary, the planner's plan times and fallbacks, the latency."""
    sim = _read_json(run_dir / "sim.json", "sim_node")
    out = {"controller": opts.controller, "mode": "realtime", "reference": reference.name, **where,
           "forecast_source": getattr(opts, "forecast_source", "in_process"),
           "seed": opts.seed, "seconds": seconds, "rate_hz": float(opts.rate), "warmup_s": float(opts.warmup),
           "reference_mean_speed": reference.mean_speed(), "model": opts.model,
           "checkpoint": _checkpoint(opts)}
    out.update({k: v for k, v in sim.items() if k not in ("odom_sent_stamp_ns", "odom_sent_perf_s", "controller",
                                                        "reference", "seconds", "warmup_s", "priority")})
    out["sim_priority"] = sim.get("priority")
    planner = _read_json(run_dir / "planner.json", "planner_node") if opts.controller != "se3" else None
    out["planner"] = asdict(cfg) if planner else None
    out["plans"] = planner["plans"] if planner else 0
    for k in ("plan_ms_p50", "plan_ms_p99", "plan_ms_max"):
        out[k] = planner[k] if planner and planner[k] is not None else 0.0
    out["plan_ms_mean"] = float(np.mean(planner["plan_ms"])) if planner and planner["plan_ms"] else 0.0
    out["fallback_reasons"] = planner["fallbacks"] if planner else {}
    out["fallbacks"] = int(sum(out["fallback_reasons"].values()))
    out["fallback_commands"] = planner["fallback_commands"] if planner else 0
    out["commands_by_source"] = planner["commands"] if planner else {}
    out["nonfinite_commands"] = int(sim["commands_bad"]) + (planner["nonfinite_commands"] if planner else 0)
    # from the warm-up's end (a planner flies from then on; before it, the nodes' first forecasts)
    from_ns = int(sim["t0_ns"]) + int(round(float(opts.warmup) * 1e9)) if sim.get("t0_ns") is not None else 0
    out["predictor_latency_ms"] = latency(sim["odom_sent_stamp_ns"], sim["odom_sent_perf_s"], received, from_ns)
    out["predictor_latency_ms"]["from_s"] = float(opts.warmup)
    return out
