"""predictor_node under load: large candidate batches beside 100 Hz odometry, then a burst of service calls.

1. Each sample flight (15 s; ``--seconds``, default 30, of them) is replayed twice at 100 Hz odometry into
   one node: first alone, then while a second process publishes K x T candidate batches (default 1024 x 600,
   the largest valid request) on ``~/candidates`` at ``--rate`` Hz (alternating, so that both halves see
   the machine's load alike; the publisher waits for the node's verdict on its last batch, so no batch
   computes during the next run alone). Reported: odometry -> Path latency p50/p99 of both runs (bar: p99
   with candidates <= 1.5 x p99 without), the peak RSS of the node and of its candidate process before and
   after the candidate runs (bar: their growth together stays under ``candidate_memory_mb``), and what
   became of every batch sent (answered on ``~/candidate_forecasts`` or refused, counted on /diagnostics;
   bar: sent = answered + refused).
2. ``--calls`` (default 1000) ``~/get_forecast`` calls made at once from ``--clients`` (default 50) clients
   (each with a response queue as deep as all the calls in flight: on Fast DDS every client's reader
   receives the responses to all clients of the service); bar: every call answered.

    .venv/bin/python benchmarks/bench_candidates_load.py [--seconds 30] [--k 1024] [--steps 600] [--rate 2]
        [--calls 1000] [--clients 50]
"""
import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.srv import GetPlan
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float32MultiArray

from lhdyn_ros.node import convert
from lhdyn_ros.node.forecaster import default_model_path
from lhdyn_ros.node.parameters import BY_NAME
from lhdyn_ros.tools.replay import ReplayClient, Received, latency_summary, launch, load_flights, stop

REPO = Path(__file__).resolve().parents[1]
REFUSALS = ("candidates_busy", "candidates_too_large", "candidates_bad", "candidates_not_ready",
            "candidates_unavailable", "no_model")


def publisher(args) -> None:
    """The candidate source (its own process): K x T batches at ``rate`` Hz for ``seconds``, answers counted."""
    rclpy.init()
    node = rclpy.create_node("bench_candidates")
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    pub = node.create_publisher(Float32MultiArray, "/predictor_node/candidates", qos)
    answers, counts = [], {}
    node.create_subscription(Float32MultiArray, "/predictor_node/candidate_forecasts",
                             lambda m: answers.append(m.layout.dim[0].label), qos)

    def on_diag(msg):
        for s in msg.status:
            if s.name == "lhdyn_ros: predictor_node":
                counts.update({kv.key: int(kv.value) for kv in s.values if kv.key.startswith("count.")})
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)

    def decided() -> int:  # batches the node has answered or refused so far
        return sum(counts.get(f"count.{k}", 0) for k in ("candidate_batches",) + REFUSALS)
    rng = np.random.default_rng(0)
    cand = (800.0 + rng.uniform(-50, 50, size=(args.k, args.steps, 4))).astype(np.float32)
    end = time.monotonic() + 30
    while pub.get_subscription_count() < 1 and time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    end = time.monotonic() + 1.5  # the node's reader matches this writer a little after the reverse
    while time.monotonic() < end or (not counts and time.monotonic() < end + 10):  # and a diagnostics message
        rclpy.spin_once(node, timeout_sec=0.05)
    before, answered_before = decided(), counts.get("count.candidate_batches", 0)
    sent, start = 0, time.monotonic()
    while time.monotonic() - start < args.seconds:
        msg = convert.multiarray_out(cand, [f"batch#{sent}", "step", "motor"])
        pub.publish(msg)
        sent += 1
        due = start + sent / args.rate
        while time.monotonic() < due:
            rclpy.spin_once(node, timeout_sec=max(0.0, due - time.monotonic()))
    # the batch still computing (at nice +10: many seconds on a busy machine), and the counts after it
    end = time.monotonic() + 150
    while time.monotonic() < end and (decided() - before < sent or
                                      len(answers) < counts.get("count.candidate_batches", 0) - answered_before):
        rclpy.spin_once(node, timeout_sec=0.1)
    Path(args.out).write_text(json.dumps({"sent": sent, "answered": len(answers)}))
    node.destroy_node()
    rclpy.shutdown()


def merge(into: Received, rx: Received) -> None:
    into.sent.update(rx.sent)
    into.path_latency.update(rx.path_latency)
    into.nonfinite += rx.nonfinite


def peak_rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def candidate_process_pid(node_pid: int) -> int | None:
    """The node's candidate process (lhdyn_ros/node/candidate_process.py), None in versions without one."""
    for d in Path("/proc").iterdir():
        try:
            if d.name.isdigit() and int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == node_pid and \
                    b"candidate_process" in (d / "cmdline").read_bytes():
                return int(d.name)
        except (FileNotFoundError, ProcessLookupError, IndexError):
            continue
    return None


def peak_rss(pids) -> list:
    return [peak_rss_mb(p) if p is not None else 0.0 for p in pids]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--k", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--rate", type=float, default=2.0)
    ap.add_argument("--calls", type=int, default=1000)
    ap.add_argument("--clients", type=int, default=50)
    ap.add_argument("--role", choices=("main", "publisher"), default="main")
    ap.add_argument("--out", default="/tmp/lhdyn_bench_candidates.json")
    args = ap.parse_args()
    if args.role == "publisher":
        return publisher(args)

    manifest = json.loads((REPO / "bags" / "manifest.json").read_text())
    flights, total = [], 0.0
    for f in load_flights([REPO / "bags" / m["bag"] for m in manifest["flights"]]):
        if total < args.seconds:
            flights.append(f)
            total += float(f.t[-1])
    node_log = "/tmp/lhdyn_bench_candidates_node.log"
    proc = launch([sys.executable, "-m", "lhdyn_ros.node.predictor_node", "--ros-args",
                   "-p", f"model_path:={default_model_path()}"], node_log)
    rclpy.init()
    c = ReplayClient(receive_raw=True, keep_paths=False)
    diag = {}

    def on_diag(msg):
        for s in msg.status:
            if s.name == "lhdyn_ros: predictor_node":
                diag.update({kv.key: kv.value for kv in s.values})
    c.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)
    pub_proc = None
    try:
        if not c.wait_for({c.pub_odom: 1, c.pub_motor: 1}, 60):
            sys.exit(f"predictor_node did not come up; see {node_log}")
        c.spin_for(1.0)

        def run(flight):
            c.rx = Received()
            c.replay([flight], rate_hz=100.0)
            c.spin_for(1.5)
            return c.rx
        # one flight at a time, without then with candidates, so both see the machine's load alike
        rx_alone, rx_loaded, rss_alone, sent, answered_batches = Received(), Received(), None, 0, 0
        pids = (proc.pid, candidate_process_pid(proc.pid))
        for flight in flights:
            merge(rx_alone, run(flight))
            rss_alone = rss_alone or peak_rss(pids)
            Path(args.out).unlink(missing_ok=True)
            pub_proc = launch([sys.executable, __file__, "--role", "publisher", "--seconds", str(flight.t[-1]),
                               "--k", str(args.k), "--steps", str(args.steps), "--rate", str(args.rate),
                               "--out", args.out], "/tmp/lhdyn_bench_candidates_pub.log")
            c.spin_for(2.0)
            merge(rx_loaded, run(flight))
            pub_proc.wait(200)
            batches = json.loads(Path(args.out).read_text())
            sent, answered_batches = sent + batches["sent"], answered_batches + batches["answered"]
        alone, loaded = latency_summary(rx_alone), latency_summary(rx_loaded)
        c.spin_for(2.5)  # two diagnostics periods
        rss_loaded = peak_rss(pids)
        batches = {"sent": sent, "answered": answered_batches}

        # the service burst
        # every client's response reader sees the responses to all clients: as deep as all calls in flight
        qos = QoSProfile(depth=args.calls + 10, reliability=ReliabilityPolicy.RELIABLE)
        clients = [c.create_client(GetPlan, "/predictor_node/get_forecast", qos_profile=qos)
                   for _ in range(args.clients)]
        for cli in clients:
            cli.wait_for_service(timeout_sec=10.0)
        c.spin_for(3.0)  # the service's response writer discovers each client's reader after the request side
        t0 = time.perf_counter()
        futures = [clients[i % args.clients].call_async(GetPlan.Request()) for i in range(args.calls)]
        end = time.monotonic() + 60
        while not all(f.done() for f in futures) and time.monotonic() < end:
            rclpy.spin_once(c, timeout_sec=0.05)
        took = time.perf_counter() - t0
        answered = sum(1 for f in futures if f.done() and len(f.result().plan.poses) > 0)
    finally:
        if pub_proc is not None:
            stop(pub_proc)
        stop(proc)
        c.destroy_node()
        rclpy.shutdown()
    a, b = alone["forecast"], loaded["forecast"]
    refused = {k: int(diag.get(f"count.{k}", 0)) for k in REFUSALS if int(diag.get(f"count.{k}", 0))}
    done = int(diag.get("count.candidate_batches", 0))
    bound = BY_NAME["candidate_memory_mb"].default
    print(f"replayed {len(flights)} flights, {total:.1f} s at 100 Hz odometry, each twice; candidates {args.k} x "
          f"{args.steps} at {args.rate} Hz in every second run")
    print(f"odometry -> Path without candidates: p50 {a['p50_ms']:.2f} ms  p99 {a['p99_ms']:.2f} ms  "
          f"(n {a['n']} of {alone['odometry_sent']})")
    print(f"odometry -> Path with candidates   : p50 {b['p50_ms']:.2f} ms  p99 {b['p99_ms']:.2f} ms  "
          f"(n {b['n']} of {loaded['odometry_sent']})")
    ok = b["p99_ms"] <= 1.5 * a["p99_ms"]
    print(f"bar: p99 ratio {b['p99_ms'] / a['p99_ms']:.2f} <= 1.5: {'PASS' if ok else 'FAIL'}")
    growth = sum(rss_loaded) - sum(rss_alone)
    print(f"peak RSS, node + candidate process: {rss_alone[0]:.0f} + {rss_alone[1]:.0f} MiB without candidates, "
          f"{rss_loaded[0]:.0f} + {rss_loaded[1]:.0f} MiB after; growth {growth:.0f} MiB <= candidate_memory_mb "
          f"{bound}: {'PASS' if growth <= bound else 'FAIL'}")
    total_refused = sum(refused.values())
    print(f"candidate batches: sent {batches['sent']}, answered {batches['answered']} (node: computed {done}), "
          f"refused {refused} (node: {done + total_refused} received); bar every batch answered or refused: "
          f"{'PASS' if batches['answered'] == done and done + total_refused >= batches['sent'] else 'FAIL'}")
    print(f"service: {answered} of {args.calls} calls from {args.clients} clients answered with a forecast in "
          f"{took:.2f} s: {'PASS' if answered == args.calls else 'FAIL'}")


if __name__ == "__main__":
    main()
