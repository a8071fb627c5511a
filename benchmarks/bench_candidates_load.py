"""A planner's candidate batches through the nodes, beside 100 Hz odometry: how many are answered.

One predictor_node (which spawns its candidate_node, started with ``--node-args``) gets a sample flight's
odometry and motor speeds at 100 Hz in real time, ``--seconds`` per phase. First a phase without candidates
(the odometry -> Path latency floor), then one phase per ``--sizes`` entry K x T: a planner process publishes
K x T batches on ``/predictor_node/candidates`` at ``--rate`` Hz and takes the answers on
``/predictor_node/candidate_forecasts``. Reported per size: batches asked and answered (their ratio is the
figure; the bar: all answered, none refused busy), how many reached candidate_node and how the others were
refused (its /diagnostics counts: ``candidates_busy``, ``candidates_superseded``, ...), the answer's latency
(send -> receipt) p50/p99, and the odometry -> Path p99 against the phase without candidates. On a shared
machine the rate is the machine's as much as the node's, so two figures go with it: the CPU time
candidate_node used per answered batch, beyond what keeping its history costs (its CPU time in the
phase without candidates), against the CPU time of one batch in this process on one torch thread
(``ForecastEngine.forecast_candidates``, measured just before the phase): the node's overhead, which the
load does not change much; and the cores candidate_node got during the phase (its CPU time / the phase's wall
time): the machine's share. ``--answers states,costs``: each size once per answer kind, in the same node
run: ``states`` asks on ``~/candidates`` for the K x T x 13 forecasts, ``costs`` publishes a reference Path
(``~/candidate_reference``, transient local) and asks on ``~/candidate_cost_requests`` for the K costs and the
best candidate's states (``~/candidate_costs``); the answer's bytes are reported with each. ``--node-args`` given
several times: the settings take turns, ``--rounds``
times, each with a node started afresh, so that all see the machine's load alike. Where a core is free for
it, the node answers ``min(rate, 1 / CPU per batch)`` a second. Then candidate_node's peak RSS growth against
``candidate_memory_mb``, and ``--calls`` ``~/get_forecast`` calls at once from ``--clients`` clients.

    .venv/bin/python benchmarks/bench_candidates_load.py [--sizes 256x60,512x60] [--rate 10] [--seconds 10]
        [--answers states,costs] [--node-args "-p candidate_torch_threads:=2" ...] [--rounds 1] [--calls 1000]
        [--clients 50] [--markdown FILE]

``--markdown FILE`` appends the run's table (and its command and machine) to FILE
(docs/results/node_benchmarks.md).
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
REFUSALS = ("candidates_busy", "candidates_superseded", "candidates_too_large", "candidates_bad",
            "candidates_not_ready", "candidates_failed", "forecast_nonfinite", "no_model", "costs_no_reference",
            "costs_outside_reference", "reference_bad")
#: per answer kind: (request topic, answer topic, candidate_node's count of requests, of answers)
ANSWERS = {"states": ("/predictor_node/candidates", "/predictor_node/candidate_forecasts", "candidate_requests",
                      "candidate_batches"),
           "costs": ("/predictor_node/candidate_cost_requests", "/predictor_node/candidate_costs", "cost_requests",
                     "cost_answers")}


def reference_path(seconds: float):
    """A nav_msgs/msg/Path from 10 s ago to ``seconds`` + 60 s ahead on this clock (a straight line at 1 m up,
    0.5 m/s along x, 10 poses a second): the costs' reference, whatever the odometry's stamps of the phase."""
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Path as PathMsg

    from lhdyn_ros.node import convert
    now_ns = time.time_ns()
    msg = PathMsg()
    msg.header.frame_id = "world"
    for i, dt in enumerate(np.arange(-10.0, seconds + 60.0, 0.1)):
        ps = PoseStamped()
        ps.header.stamp = convert.ns_to_stamp(now_ns + int(round(dt * 1e9)))
        ps.pose.position.x, ps.pose.position.z, ps.pose.orientation.w = 0.05 * i, 1.0, 1.0
        msg.poses.append(ps)
    return msg


def planner(args) -> None:
    """The candidate source (its own process): K x T batches at ``rate`` Hz for ``seconds``; writes what came
    back and candidate_node's counts to ``--out``."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Path as PathMsg
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float32MultiArray

    from lhdyn_ros.node import convert
    from lhdyn_ros.node.candidate_node import reference_qos

    rclpy.init()
    node = rclpy.create_node("bench_planner")
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    request_topic, answer_topic, requests, answers = ANSWERS[args.answer]
    pub = node.create_publisher(Float32MultiArray, request_topic, qos)
    if args.answer == "costs":
        pub_ref = node.create_publisher(PathMsg, "/predictor_node/candidate_reference", reference_qos())
        pub_ref.publish(reference_path(args.seconds))
    sent, answered, counts, nbytes = {}, {}, {}, []

    def on_answer(raw):
        answered[convert.RawMultiArray(raw).layout.dim[0].label] = time.perf_counter()
        nbytes.append(len(raw))

    def on_diag(msg):
        for s in msg.status:
            if s.name == "lhdyn_ros: candidate_node":
                counts.update({kv.key[6:]: int(kv.value) for kv in s.values if kv.key.startswith("count.")})
    node.create_subscription(Float32MultiArray, answer_topic, on_answer, qos, raw=True)
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)
    rng = np.random.default_rng(0)
    k, steps = args.size
    cand = (800.0 + rng.uniform(-50, 50, size=(k, steps, 4))).astype(np.float32)
    end = time.monotonic() + 60
    while (pub.get_subscription_count() < 1 or not counts) and time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    end = time.monotonic() + 1.5  # the node's reader matches this writer a little after the reverse
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    before = dict(counts)
    start = time.monotonic()
    n = 0
    while time.monotonic() - start < args.seconds:
        label = f"b#{n}"
        msg = convert.multiarray_out(cand, [label, "step", "motor"])
        sent[label] = time.perf_counter()
        pub.publish(msg)
        n += 1
        due = start + n / args.rate
        while time.monotonic() < due:
            rclpy.spin_once(node, timeout_sec=max(0.0, due - time.monotonic()))
    # the batch computing and the one waiting, then two diagnostics periods for the counts
    end = time.monotonic() + 30
    decided = lambda: sum(counts.get(key, 0) - before.get(key, 0)  # noqa: E731
                          for key in (answers,) + REFUSALS)
    reached = lambda: counts.get(requests, 0) - before.get(requests, 0)  # noqa: E731
    computed = lambda: counts.get(answers, 0) - before.get(answers, 0)  # noqa: E731
    while time.monotonic() < end and (decided() < reached() or reached() == 0 or len(answered) < computed()):
        rclpy.spin_once(node, timeout_sec=0.1)
    end = time.monotonic() + 2.2
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.1)
    lat = [(answered[label] - sent[label]) * 1e3 for label in answered if label in sent]
    Path(args.out).write_text(json.dumps({
        "sent": n, "answered": len(lat), "latency_ms": lat, "answer_bytes": float(np.mean(nbytes)) if nbytes else 0,
        "reached": counts.get(requests, 0) - before.get(requests, 0),
        "counts": {key: counts.get(key, 0) - before.get(key, 0) for key in (answers,) + REFUSALS}}))
    node.destroy_node()
    rclpy.shutdown()


def peak_rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def child_pid(pid: int, name: str) -> int | None:
    """The child of ``pid`` whose command line names ``name``."""
    for d in Path("/proc").iterdir():
        try:
            if d.name.isdigit() and int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid and \
                    name.encode() in (d / "cmdline").read_bytes():
                return int(d.name)
        except (FileNotFoundError, ProcessLookupError, IndexError):
            continue
    return None


def cpu_s(pid: int) -> float:
    """CPU time (s, user + system, all threads) of process ``pid``."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def in_process_batch_cpu_ms(engine, k: int, steps: int, repeats: int = 3) -> float:
    """Median CPU time (ms) of one K x T ``forecast_candidates`` on one torch thread in this process."""
    rows = np.zeros((engine.history, 17))
    rows[:, 6], rows[:, 13:] = 1.0, 800.0
    controls = np.full((k, steps, 4), 800.0)
    engine.forecast_candidates(rows, controls)
    times = []
    for _ in range(repeats):
        t0 = time.process_time()
        engine.forecast_candidates(rows, controls)
        times.append((time.process_time() - t0) * 1e3)
    return float(np.median(times))


def pct(values, q):
    return float(np.percentile(values, q)) if len(values) else float("nan")


def run(c, engine, flight, sizes, node_args: str, args) -> dict:
    """One predictor_node (and its candidate_node) with ``node_args``: the phase without candidates, then one
    phase per size; then the service burst if ``args.calls``."""
    import rclpy
    from nav_msgs.srv import GetPlan
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from lhdyn_ros.tools.replay import Received, launch, stop

    node_log = "/tmp/lhdyn_bench_candidates_node.log"
    proc = launch([sys.executable, "-m", "lhdyn_ros.node.predictor_node", "--ros-args", *shlex.split(node_args)],
                  node_log)
    out = {"node_args": node_args, "rows": [], "calls": None}  # what run() returns (None: the nodes did not start)
    planner_proc = None
    try:
        if not c.wait_for({c.pub_odom: 2, c.pub_motor: 2}, 240):  # predictor_node and candidate_node
            print(f"{node_args!r}: the nodes did not come up in 240 s; see {node_log}", file=sys.stderr)
            return None
        c.spin_for(1.0)
        cand_pid = child_pid(proc.pid, "candidate_node")

        def phase():
            c.rx = Received()
            cpu0, t0 = cpu_s(cand_pid), time.monotonic()
            c.replay([flight], rate_hz=100.0)
            c.spin_for(1.0)
            return [v * 1e3 for v in c.rx.path_latency.values()], cpu_s(cand_pid) - cpu0, time.monotonic() - t0
        out["alone"], cpu, wall = phase()
        out["idle_cores"] = cpu / wall  # candidate_node keeping its history, no batches
        out["rss_alone"] = peak_rss_mb(cand_pid)
        for size, answer in ((s, a) for s in sizes for a in args.answers.split(",")):
            Path(args.out).unlink(missing_ok=True)
            planner_proc = launch([sys.executable, __file__, "--role", "planner", "--size", f"{size[0]}x{size[1]}",
                                   "--rate", str(args.rate), "--seconds", str(args.seconds), "--out", args.out,
                                   "--answers", answer], "/tmp/lhdyn_bench_candidates_planner.log")
            batch_ms = in_process_batch_cpu_ms(engine, *size)  # meanwhile the planner starts
            end = time.monotonic() + 120
            while c.count_publishers(ANSWERS[answer][0]) < 1 and time.monotonic() < end:
                c.spin_for(0.1)
            c.spin_for(1.0)  # it waits 1.5 s before its first batch: the odometry flows by then
            loaded, cpu, wall = phase()
            planner_proc.wait(120)
            planner_proc = None
            out["rows"].append((size, answer, json.loads(Path(args.out).read_text()), loaded, batch_ms, cpu, wall))
        out["rss_loaded"] = peak_rss_mb(cand_pid)
        if args.calls:
            # every client's response reader sees the responses to all clients: as deep as all calls in flight
            qos = QoSProfile(depth=args.calls + 10, reliability=ReliabilityPolicy.RELIABLE)
            clients = [c.create_client(GetPlan, "/predictor_node/get_forecast", qos_profile=qos)
                       for _ in range(args.clients)]
            for cli in clients:
                cli.wait_for_service(timeout_sec=10.0)
            c.spin_for(3.0)
            t0 = time.perf_counter()
            futures = [clients[i % args.clients].call_async(GetPlan.Request()) for i in range(args.calls)]
            end = time.monotonic() + 60
            while not all(f.done() for f in futures) and time.monotonic() < end:
                rclpy.spin_once(c, timeout_sec=0.05)
            out["calls"] = (sum(1 for f in futures if f.done() and len(f.result().plan.poses) > 0),
                            time.perf_counter() - t0)
            for cli in clients:
                c.destroy_client(cli)
    finally:
        if planner_proc is not None:
            stop(planner_proc)
        stop(proc)
    c.spin_for(2.0)  # the nodes' endpoints leave discovery
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="256x60", help="comma-separated K x T sizes, one phase each")
    ap.add_argument("--rate", type=float, default=10.0, help="batches a second the planner asks for")
    ap.add_argument("--answers", default="states", help="comma-separated answer kinds, one phase each per size: "
                    "states (~/candidates: K x T x 13 forecasts) and/or costs (~/candidate_cost_requests: K costs "
                    "and the best candidate's states, against a reference Path)")
    ap.add_argument("--seconds", type=float, default=10.0, help="length of each phase (s)")
    ap.add_argument("--node-args", action="append", default=None, help="more --ros-args for predictor_node (and "
                    "so its candidate_node), e.g. '-p candidate_torch_threads:=2'; given several times: the "
                    "settings take turns, --rounds times, so that all see the machine's load alike")
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--calls", type=int, default=1000)
    ap.add_argument("--clients", type=int, default=50)
    ap.add_argument("--markdown", default=None, help="append the results table to this file")
    ap.add_argument("--role", choices=("main", "planner"), default="main")
    ap.add_argument("--size", default=None)
    ap.add_argument("--out", default="/tmp/lhdyn_bench_candidates.json")
    args = ap.parse_args()
    if args.role == "planner":
        args.size, args.answer = tuple(int(x) for x in args.size.split("x")), args.answers
        return planner(args)

    from lhdyn_ros import resources
    os.environ.update(resources.loopback_env())
    import rclpy
    import torch

    from lhdyn_ros.engine import load_engine
    from lhdyn_ros.node.parameters import BY_NAME
    from lhdyn_ros.tools.replay import ReplayClient, load_flights

    torch.set_num_threads(1)
    engine, _ = load_engine(resources.bundled_model())
    sizes = [tuple(int(x) for x in s.split("x")) for s in args.sizes.split(",")]
    # the replay outlasts the planner's batches by 2 s (it starts 1 s before them)
    flight = load_flights([REPO / "bags" / "flight_000_lemniscate"], seconds=args.seconds + 2.0)[0]
    configs = args.node_args or [""]
    rclpy.init()
    c = ReplayClient(receive_raw=True, keep_paths=False)
    try:
        runs = [run(c, engine, flight, sizes, node_args, args) for _ in range(args.rounds) for node_args in configs]
        runs = [r for r in runs if r is not None]
    finally:
        c.destroy_node()
        rclpy.shutdown()

    from lhdyn_ros.tools import results

    lines = [results.header(),
             "",
             "| node args | K x T | answer | asked | reached the node | answered | answered / asked | refused | "
             "answer bytes | batch CPU in-process, 1 thread (forecasts only) | node CPU per answered batch (beyond "
             "keeping the history) / in-process | cores the node got | answer p50 / p99 | odometry -> Path p99 / "
             "without |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in runs:
        for (k, steps), answer, got, loaded, batch_ms, cpu, wall in r["rows"]:
            counts = got["counts"]
            refused = ", ".join(f"{key} {n}" for key, n in counts.items() if n and key != ANSWERS[answer][3])
            cores = cpu / wall
            per = (cpu - r["idle_cores"] * wall) * 1e3 / max(got["answered"], 1) / batch_ms
            lines.append(f"| {r['node_args'] or 'defaults'} | {k} x {steps} | {answer} | {got['sent']} | "
                         f"{got['reached']} | {got['answered']} | {got['answered'] / max(got['sent'], 1):.2f} | "
                         f"{refused or 'none'} | {got['answer_bytes']:,.0f} | {batch_ms:.0f} ms | {per:.2f} | "
                         f"{cores:.2f} | {pct(got['latency_ms'], 50):.0f} / "
                         f"{pct(got['latency_ms'], 99):.0f} ms | {pct(loaded, 99) / pct(r['alone'], 99):.2f} |")
    bound = BY_NAME["candidate_memory_mb"].default
    lines.append("")
    for r in runs:
        growth = r["rss_loaded"] - r["rss_alone"]
        lines.append(f"- {r['node_args'] or 'defaults'}: odometry -> Path p99 without candidates "
                     f"{pct(r['alone'], 99):.1f} ms; candidate_node keeping its history {r['idle_cores']:.2f} cores; "
                     f"its peak RSS {r['rss_alone']:.0f} MiB before the batches, {r['rss_loaded']:.0f} MiB after: "
                     f"growth {growth:.0f} MiB <= candidate_memory_mb {bound}: {'PASS' if growth <= bound else 'FAIL'}")
        if r["calls"] is not None:
            n, took = r["calls"]
            lines.append(f"  service: {n} of {args.calls} calls from {args.clients} clients answered with a forecast "
                         f"in {took:.2f} s: {'PASS' if n == args.calls else 'FAIL'}")
    text = "\n".join(lines)
    print(text)
    if args.markdown:
        results.append(args.markdown, lines)


if __name__ == "__main__":
    main()
