"""How long candidate batches stall the node's odometry forecasts, without DDS on the odometry side.

One predictor_node in this process, its odometry callback called directly at 100 Hz from this thread, which
also spins the node between calls (as its executor would: same GIL, same node), while a second process
publishes K x T candidate batches (default 1024 x 600, the largest valid request) on ``~/candidates`` when
told to and subscribes to ``~/candidate_forecasts`` (so each answer really is serialised and sent). Phases
alternate: ``--seconds`` of odometry alone, then as long with batches at ``--rate`` Hz; ``--rounds`` times
(an alone phase starts once the last batch is done). Reported:
the latency of each odometry call from its due time to the end of its forecast (p50, p99, max) alone and
with candidates, and their p99 ratio (the same process, interleaved, so both see the machine's load alike);
then the calls made with candidates (and while the last batch finishes) split by what they overlapped:
``take`` (a spin of the node that took more than 2 ms), ``batch`` (from the node handing a batch to the
candidate process to its report that the answer is published: taken, computed and answered there),
``idle`` (no batch in flight); batches answered and refused. Whatever holds the GIL in the node's process,
or its CPU, during a step shows up as the odometry latency of that step.

    .venv/bin/python benchmarks/bench_candidate_stalls.py [--seconds 8] [--rounds 2] [--k 1024] [--steps 600] [--rate 2]
"""
import argparse
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def peer(node_ns: str, k: int, steps: int, rate: float) -> None:
    """The planner (its own process): publishes batches on ``~/candidates`` at ``rate`` Hz between SIGUSR1 and
    SIGUSR2, and takes each answer on ``~/candidate_forecasts`` (serialized) and drops it."""
    import signal

    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float32MultiArray

    from lhdyn_ros.node import convert

    active = []
    signal.signal(signal.SIGUSR1, lambda *_: active.append(1))
    signal.signal(signal.SIGUSR2, lambda *_: active.clear())
    rclpy.init()
    node = rclpy.create_node("bench_candidate_stalls_peer")
    qos = QoSProfile(depth=2, reliability=ReliabilityPolicy.RELIABLE)
    pub = node.create_publisher(Float32MultiArray, f"{node_ns}/candidates", qos)
    node.create_subscription(Float32MultiArray, f"{node_ns}/candidate_forecasts", lambda m: None, qos, raw=True)
    rng = np.random.default_rng(0)
    cand = (800.0 * rng.uniform(0.95, 1.05, size=(k, steps, 4))).astype(np.float32)
    msg = convert.multiarray_out(cand, ["batch", "step", "motor"])
    due = time.monotonic()
    try:
        while True:
            rclpy.spin_once(node, timeout_sec=0.01)
            if active and time.monotonic() >= due:
                pub.publish(msg)
                due = max(due + 1.0 / rate, time.monotonic())
            elif not active:
                due = time.monotonic()
    except (KeyboardInterrupt, Exception):
        pass


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=8.0, help="length of each phase (s)")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--k", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--rate", type=float, default=2.0)
    ap.add_argument("--role", choices=("main", "peer"), default="main")
    ap.add_argument("--node", default="")
    args = ap.parse_args()
    if args.role == "peer":
        return peer(args.node, args.k, args.steps, args.rate)

    from lhdyn_ros import resources
    os.environ.update(resources.loopback_env())
    import rclpy
    from rclpy.parameter import Parameter
    from lhdyn_ros.node.predictor_node import PredictorNode, release_large_blocks
    from lhdyn_ros.tools.replay import launch, load_flights, motor_msg, odometry_msg, stop

    release_large_blocks()
    rclpy.init()
    node = PredictorNode(namespace="stall_bench", parameter_overrides=[
        Parameter("odom_topic", value="/stall_bench/odom"), Parameter("motor_topic", value="/stall_bench/motors"),
        Parameter("motor_stale_s", value=1e3)])
    node_ns = node.resolve_topic_name("~")
    topic = f"{node_ns}/candidate_forecasts"
    peer_proc = launch([sys.executable, __file__, "--role", "peer", "--node", node_ns, "--k", str(args.k),
                        "--steps", str(args.steps), "--rate", str(args.rate)], "/tmp/lhdyn_bench_candidate_stalls.log")
    try:
        end = time.monotonic() + 60
        while (node.count_subscribers(topic) < 1 or node.count_publishers(f"{node_ns}/candidates") < 1) and \
                time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.1)
        answers = node._candidate_process
        answers.ready.wait(60)
        end = time.monotonic() + 2.0  # the writers match the readers
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.1)
        steps = []  # (step, start, end) perf_counter s

        def timed(fn, record):
            def call(*a, **kw):
                t = time.perf_counter()
                try:
                    return fn(*a, **kw)
                finally:
                    record(t, time.perf_counter())
            return call
        sent_at = []
        answers.compute = timed(answers.compute, lambda a, b: sent_at.append(a))
        answers.on_done = timed(answers.on_done,
                                lambda a, b: steps.append(("batch", sent_at.pop() if sent_at else a, b)))
        flight = load_flights([REPO / "bags" / "flight_000_lemniscate"])[0]
        node.on_motors(motor_msg(np.full(4, 800.0)))
        i, base = 0, 10**18
        calls = []  # (due, end) of the odometry calls with candidates

        def odometry(seconds: float, with_candidates: bool, record: bool = False) -> list:
            nonlocal i
            lat = []
            t0 = time.perf_counter()
            for k in range(int(seconds * 100)):
                due = t0 + k * 0.01
                while (left := due - time.perf_counter()) > 0:
                    a = time.perf_counter()
                    rclpy.spin_once(node, timeout_sec=0.0)
                    if time.perf_counter() - a > 0.002 and (with_candidates or record):
                        steps.append(("take", a, time.perf_counter()))
                    time.sleep(min(left, 0.001))
                node.on_odometry(odometry_msg(flight, i % len(flight.t), base + i * 10_000_000))
                i += 1
                lat.append(time.perf_counter() - due)
                if with_candidates or record:
                    calls.append((due, time.perf_counter()))
            return lat

        def until_idle():
            end = time.monotonic() + 120
            while answers.computing is not None and time.monotonic() < end:
                odometry(0.2, False, record=True)

        odometry(2.0, False)  # history filled, caches warm
        alone, loaded = [], []
        counts0 = dict(node.health.counts)
        for _ in range(args.rounds):
            alone += odometry(args.seconds, False)
            os.kill(peer_proc.pid, signal.SIGUSR1)
            loaded += odometry(args.seconds, True)
            os.kill(peer_proc.pid, signal.SIGUSR2)
            odometry(0.5, False, record=True)  # a batch on its way
            until_idle()
        counts = {k: v - counts0.get(k, 0) for k, v in node.health.counts.items() if v != counts0.get(k, 0)}
    finally:
        stop(peer_proc)
        node.destroy_node()
        rclpy.shutdown()

    def summary(lat):
        a = np.asarray(lat) * 1e3
        return np.percentile(a, 50), np.percentile(a, 99), a.max()
    a, b = summary(alone), summary(loaded)
    print(f"candidates {args.k} x {args.steps} at {args.rate} Hz, {args.rounds} x {args.seconds:.0f} s phases")
    print(f"odometry call latency without candidates: p50 {a[0]:.2f} ms  p99 {a[1]:.2f} ms  max {a[2]:.1f} ms "
          f"(n {len(alone)})")
    print(f"odometry call latency with candidates   : p50 {b[0]:.2f} ms  p99 {b[1]:.2f} ms  max {b[2]:.1f} ms "
          f"(n {len(loaded)})")
    print(f"p99 ratio {b[1] / a[1]:.2f}, max ratio {b[2] / a[2]:.2f}")
    by_step = {}
    for due, end in calls:  # the step a call overlapped (the later one if it overlapped two)
        step = "idle"
        for name, a, b in steps:
            if a < end and b > due:
                step = name
        by_step.setdefault(step, []).append(end - due)
    for name in ("take", "batch", "idle"):
        if name in by_step:
            s = summary(by_step[name])
            print(f"  with candidates, during {name:8s}: p99 {s[1]:7.2f} ms  max {s[2]:6.1f} ms "
                  f"(n {len(by_step[name])})")
    batch_s = [b - a for name, a, b in steps if name == "batch"]
    if batch_s:
        print(f"  batch: {np.mean(batch_s):.2f} s on average over {len(batch_s)} batches")
    print(f"batches answered {counts.get('candidate_batches', 0)}, refused "
          f"{ {k: v for k, v in counts.items() if k.startswith('candidates_')} }")


if __name__ == "__main__":
    main()
