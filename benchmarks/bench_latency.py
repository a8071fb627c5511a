"""End-to-end latency: odometry in -> Path out, measured by the replay client, against a bare rclpy echo.

Runs predictor_node and the echo node (lhdyn_ros.tools.replay echo) as separate processes on the loopback
DDS profile, replays the sample flights of bags/ back to back at 100 Hz odometry in real time (4 x 15 s =
60 s), and reports for both the p50/p99 of send -> receive, the odometry messages that got no forecast,
and non-finite forecasts. Bar: forecast p99 <= 2 x echo p99 + the node's own forecast compute p99 (over
all forecasts of the run, from the node's ``trace_path`` timings, which also split each forecast's latency
into its parts: in = send -> node callback start (DDS, executor, waiting behind the previous forecast),
before = ingest + history, compute, publish, back = published -> received).

``--phases sequential`` (default): one run, one client, the same messages replayed twice: first into the
echo node alone, then into predictor_node alone, so neither baseline nor node competes with the other for
the 2 CPU cores. ``--phases concurrent``: both processes up at once and fed the same
messages, so the echo's numbers include the node's CPU load (and vice versa). Each phase starts once its
process is up: predictor_node with its candidate_node (spawned by default) done loading, which takes the
two cores for a few seconds. The client's garbage collector is off while it replays (its one full
collection of a run pauses it ~100 ms).

``--receive raw`` (default): the client notes the receive time of a forecast or echo when its serialized
bytes are handed over, then converts them (the same for both; rclpy's Python conversion of a 60-pose Path
alone costs ~1 ms of the client's time). ``--receive message``: after that conversion.

    .venv/bin/python benchmarks/bench_latency.py [--seconds 60] [--phases sequential|concurrent]
        [--receive raw|message] [-p NAME:=VALUE] [--model PATH] [--json OUT] [--runs N] [--markdown FILE]

``--runs N`` repeats the measurement N times in a row (each with its processes started afresh);
``--markdown FILE`` appends one table row per run (and the command, machine and load) to FILE
(docs/results/node_benchmarks.md).
"""
import argparse
import gc
import json
import sys
import time
from pathlib import Path

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray

from lhdyn_ros import resources, state
from lhdyn_ros.tools import results
from lhdyn_ros.tools.replay import Received, ReplayClient, accuracy, latency_summary, launch, load_flights, stop

REPO = Path(__file__).resolve().parents[1]
TRACE = "/tmp/lhdyn_bench_trace.npz"
PARTS = ("in", "before", "compute", "publish", "back", "total")


def breakdown(rx: Received, trace_file: str) -> dict:
    """Per-forecast latency parts (ms, see the module docstring) for the forecasts the client received:
    p50, p99, and their mean over the slowest 1 % of forecasts (what makes the tail); None if none matched."""
    tr = np.load(trace_file)
    rows = []
    for stamp, (start, c0, c1, pub) in zip(tr["stamp_ns"].tolist(), tr["times"]):
        sent, lat = rx.sent.get(stamp), rx.path_latency.get(stamp)
        if sent is not None and lat is not None:
            rows.append((start - sent, c0 - start, c1 - c0, pub - c1, sent + lat - pub, lat))
    if not rows:
        return None
    a = np.array(rows) * 1e3
    slow = a[a[:, -1] >= np.percentile(a[:, -1], 99)]
    compute = (tr["times"][:, 2] - tr["times"][:, 1]) * 1e3  # every traced forecast, received or not
    return {"n": len(a), "compute_all_p50_ms": float(np.percentile(compute, 50)),
            "compute_all_p99_ms": float(np.percentile(compute, 99)),
            **{name: {"p50": float(np.percentile(a[:, i], 50)), "p99": float(np.percentile(a[:, i], 99)),
                      "slowest_1pct_mean": float(slow[:, i].mean())} for i, name in enumerate(PARTS)}}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--model", default=None, help="checkpoint; default: bundled model, else untrained")
    ap.add_argument("--json", default=None)
    ap.add_argument("--phases", choices=("sequential", "concurrent"), default="sequential",
                    help="echo and node one after the other on the same messages (default), or at once")
    ap.add_argument("--receive", choices=("raw", "message"), default="raw",
                    help="client receive time: when the serialized message arrives (default), or after "
                         "rclpy has converted it to a Python message (~1 ms more for a 60-pose Path)")
    ap.add_argument("-p", "--param", action="append", default=[], metavar="NAME:=VALUE",
                    help="extra predictor_node parameter, e.g. -p forecast_newest_only:=false")
    ap.add_argument("--runs", type=int, default=1, help="measurements in a row, processes started afresh for each")
    ap.add_argument("--markdown", default=None, help="append one table row per run to this file")
    args = ap.parse_args()
    model = args.model or str(resources.bundled_model())
    if not Path(model).is_file():
        from lhdyn_ros import checkpoint
        from lhdyn_ros import model as M
        model = "/tmp/lhdyn_bench_untrained.pt"
        checkpoint.save_checkpoint(model, M.build_model(M.preset("compact")), state.RATE_HZ)
        print(f"no bundled model yet: untrained compact model of the same shape ({model})")
    manifest = json.loads((REPO / "bags" / "manifest.json").read_text())
    bags = [REPO / "bags" / f["bag"] for f in manifest["flights"]]
    flights = load_flights(bags)
    total, chosen = 0.0, []
    for f in flights:
        if total >= args.seconds:
            break
        chosen.append(f.from_first_motors())  # so that the fill is each flight's first 19 messages
        total += float(f.t[-1])
    rows = [measure(args, model, chosen, total) for _ in range(args.runs)]
    if args.markdown:
        append_markdown(args.markdown, rows, len(chosen))


def measure(args, model: str, chosen: list, total: float) -> dict:
    """One run (see the module docstring): prints its figures and returns them."""
    node_cmd = [sys.executable, "-m", "lhdyn_ros.node.predictor_node", "--ros-args", "-p", f"model_path:={model}",
                "-p", f"trace_path:={TRACE}"]
    Path(TRACE).unlink(missing_ok=True)
    for extra in args.param:
        node_cmd += ["-p", extra]
    echo_cmd = [sys.executable, "-m", "lhdyn_ros.tools.replay", "echo"]
    node_log, echo_log = "/tmp/lhdyn_bench_node.log", "/tmp/lhdyn_bench_echo.log"
    diag = {}
    procs = []
    rclpy.init()
    c = ReplayClient(echo_topic="/odom_echo", keep_paths=True, receive_raw=args.receive == "raw")

    def on_diag(msg):
        for s in msg.status:
            if s.name == "lhdyn_ros: predictor_node":
                diag.update({kv.key: kv.value for kv in s.values})
    c.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)

    spawned = not any(x.replace(" ", "") == "candidate_node:=none" for x in args.param)

    def node_up():  # and its candidate_node, if it spawns one, done loading (it subscribes to requests last)
        readers = 2 if spawned else 1  # predictor_node's and candidate_node's subscriptions to the inputs
        return (c.count_publishers("/predictor_node/forecast") >= 1
                and c.pub_motor.get_subscription_count() >= readers and c.pub_odom.get_subscription_count() >= readers
                and (not spawned or c.count_subscribers("/predictor_node/candidates") >= 1))

    def echo_up():
        return c.count_publishers("/odom_echo") >= 1

    def wait(cond, what, log, timeout=60.0):
        end = time.monotonic() + timeout
        while not cond():
            if time.monotonic() > end:
                sys.exit(f"{what} did not come up; see {log}")
            rclpy.spin_once(c, timeout_sec=0.05)
        c.spin_for(1.0)

    def phase():
        c.rx = Received()
        gc.collect()
        gc.disable()  # the measuring client adds no collector pauses of its own (~100 ms for its full heap)
        try:
            c.replay(chosen, rate_hz=state.RATE_HZ)
            c.spin_for(1.5)
        finally:
            gc.enable()
        return c.rx
    try:
        if args.phases == "concurrent":
            procs += [launch(node_cmd, node_log), launch(echo_cmd, echo_log)]
            wait(lambda: node_up() and echo_up(), "predictor_node / echo", node_log)
            rx_echo = rx_node = phase()
        else:
            procs.append(launch(echo_cmd, echo_log))
            wait(echo_up, "echo node", echo_log)
            rx_echo = phase()
            stop(procs.pop())
            procs.append(launch(node_cmd, node_log))
            wait(node_up, "predictor_node", node_log)
            rx_node = phase()
        lat = latency_summary(rx_node)
        lat["echo"] = latency_summary(rx_echo)["echo"]
        acc = accuracy(chosen, rx_node)
        acc.pop("per_step_mean_m", None)
    finally:
        for proc in procs:
            stop(proc)  # the node writes its trace on the way out
        c.destroy_node()
        rclpy.shutdown()
    parts = breakdown(rx_node, TRACE) if Path(TRACE).is_file() else None
    compute_p99 = parts["compute_all_p99_ms"] if parts else float(diag.get("compute_ms_p99", "nan"))
    f, e = lat["forecast"], lat["echo"]
    bound = 2 * e["p99_ms"] + compute_p99
    print(f"replayed {len(chosen)} flights, {total:.1f} s, {lat['odometry_sent']} odometry messages at 100 Hz, "
          f"echo and node {args.phases}, receive {args.receive}")
    print(f"echo     : p50 {e['p50_ms']:.2f} ms  p99 {e['p99_ms']:.2f} ms  (n {e['n']})")
    print(f"forecast : p50 {f['p50_ms']:.2f} ms  p99 {f['p99_ms']:.2f} ms  max {f['max_ms']:.2f} ms (n {f['n']})")
    if parts:
        print(f"node forecast compute, all {parts['n']} forecasts: p50 {parts['compute_all_p50_ms']:.2f} ms  "
              f"p99 {compute_p99:.2f} ms")
        print("forecast latency parts [ms]  " + "  ".join(f"{k:>8s}" for k in PARTS))
        for stat in ("p50", "p99", "slowest_1pct_mean"):
            print(f"  {stat:26s}" + "  ".join(f"{parts[k][stat]:8.2f}" for k in PARTS))
    else:
        print(f"no trace from the node ({TRACE}); compute from /diagnostics (last 500 forecasts): "
              f"p50 {diag.get('compute_ms_p50')} ms  p99 {compute_p99:.2f} ms")
    print(f"odometry without forecast: {lat['odometry_without_forecast']} "
          f"(of which {19 * len(chosen)} are the 0.19 s history fill at each flight start)")
    superseded = diag.get("count.odometry_superseded", "0")
    print(f"non-finite forecasts: {lat['nonfinite_paths']}; stale odometry superseded by a newer one: {superseded}")
    counts = {k[len("count."):]: v for k, v in sorted(diag.items()) if k.startswith("count.")}
    print("predictor_node's counts (its last /diagnostics): " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    print(f"bar: forecast p99 {f['p99_ms']:.2f} ms <= 2 x echo p99 + compute p99 = {bound:.2f} ms: "
          f"{'PASS' if f['p99_ms'] <= bound else 'FAIL'}")
    print(f"accuracy: {json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in acc.items()})}")
    result = {"latency": lat, "accuracy": acc, "compute_ms_p99": compute_p99, "bound_ms": bound, "parts_ms": parts,
              "fill": 19 * len(chosen), "superseded": int(superseded)}
    if args.json:
        from lhdyn_ros import files
        files.write_json(args.json, result)
    return result


def append_markdown(path: str, rows: list, flights: int) -> None:
    """The runs as table rows under the command line, machine and load."""
    lines = [results.header(f"{flights} flights"), "",
             "| run | echo p99 | forecast p50 | forecast p99 | compute p99 | back p99 | bound 2·echo p99 + compute "
             "p99 | bar | odometry without forecast beyond the history fill |", "|---|---|---|---|---|---|---|---|---|"]
    for i, r in enumerate(rows, 1):
        f, e = r["latency"]["forecast"], r["latency"]["echo"]
        back = r["parts_ms"]["back"]["p99"] if r["parts_ms"] else float("nan")
        lines.append(f"| {i} | {e['p99_ms']:.2f} ms | {f['p50_ms']:.2f} ms | {f['p99_ms']:.2f} ms | "
                     f"{r['compute_ms_p99']:.2f} ms | {back:.2f} ms | {r['bound_ms']:.2f} ms | "
                     f"{'PASS' if f['p99_ms'] <= r['bound_ms'] else 'FAIL'} | "
                     f"{r['latency']['odometry_without_forecast'] - r['fill']} |")
    results.append(path, lines)


if __name__ == "__main__":
    main()
