"""Real-time replay of recorded flights into a running predictor_node, and what came back.

Used by the tests, the latency benchmark and ``lhdyn demo``. :func:`load_flights` reads bags through
:func:`lhdyn_ros.data.bagio.read_streams`; :class:`ReplayClient` publishes their odometry (twist in the
body frame, re-stamped onto the current ROS time so the flight looks live) and motor speeds at the
recorded pace, optionally each odometry message's recorded future motor speeds as the node's
``~/planned_controls`` (as a planner sends its plan), subscribes to the node's ``~/forecast`` (and
optionally to an echo of the odometry, see :class:`EchoNode`), and records receive latencies and every
forecast. :func:`accuracy` compares the forecasts, and the constant-velocity and hold-position guesses,
with the flight's recorded future.

``python -m lhdyn_ros.tools.replay echo`` runs the bare echo node (odometry in, the same message out on
``/odom_echo``): the latency floor of rclpy + DDS on this machine, the baseline of the latency bar.
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field, replace

import numpy as np
import rclpy
import rclpy.executors
from nav_msgs.msg import Odometry, Path
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from std_msgs.msg import Float32MultiArray

from .. import quaternion as quat
from ..data.resample import bracket, lerp
from ..node import convert

QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)


@dataclass
class RecordedFlight:
    """One recorded flight's raw streams: odometry ``t`` (s from the flight start), ``p``, ``q`` (w,x,y,z),
    ``v_world``, ``w_body``; motors ``tu``, ``u`` (rad/s)."""

    name: str
    t: np.ndarray
    p: np.ndarray
    q: np.ndarray
    v_world: np.ndarray
    w_body: np.ndarray
    tu: np.ndarray
    u: np.ndarray
    frame_id: str = "world"
    child_frame_id: str = "base_link"

    def from_first_motors(self) -> RecordedFlight:
        """The flight without the odometry recorded before its first motor speeds (a forecast needs both)."""
        keep = self.t >= self.tu[0]
        return replace(self, t=self.t[keep], p=self.p[keep], q=self.q[keep],
                                   v_world=self.v_world[keep], w_body=self.w_body[keep])

    def position_at(self, t: np.ndarray) -> np.ndarray:
        """Recorded position (m, world) interpolated at times ``t`` (s); NaN outside the recording."""
        i, s, inside = bracket(self.t, np.asarray(t, dtype=float))
        return np.where(inside[:, None], lerp(self.p, i, s), np.nan)

    def motors_at(self, t: np.ndarray) -> np.ndarray:
        """Recorded motor speeds (rad/s) interpolated at times ``t`` (s), the first / last held outside."""
        t = np.clip(np.asarray(t, dtype=float), self.tu[0], self.tu[-1])
        i, s, _ = bracket(self.tu, t)
        i = np.minimum(i, len(self.tu) - 2)
        return lerp(self.u, i, np.where(t >= self.tu[-1], 1.0, s))


def load_flights(paths, seconds: float | None = None) -> list:
    """Flights of the given bags, optionally cut to their first ``seconds``."""
    from ..data.bagio import read_streams

    flights = []
    for path in paths:
        s = read_streams(path)
        t0 = float(s.odom.t[0])
        t = s.odom.t - t0
        keep = slice(None) if seconds is None else t <= seconds
        tu = s.motors.t - t0
        keep_u = slice(None) if seconds is None else tu <= seconds
        flights.append(RecordedFlight(
            name=str(getattr(path, "name", path)), t=t[keep], p=s.odom.p[keep], q=quat.normalize(s.odom.q[keep]),
            v_world=s.odom.v_world[keep], w_body=s.odom.w_body[keep], tu=tu[keep_u], u=s.motors.u[keep_u],
            frame_id=s.frame_id or "world", child_frame_id=s.child_frame_id or "base_link"))
    return flights


def odometry_msg(flight: RecordedFlight, i: int, stamp_ns: int, frame_id: str | None = None) -> Odometry:
    m = Odometry()
    m.header.stamp = convert.ns_to_stamp(stamp_ns)
    m.header.frame_id = frame_id or flight.frame_id
    m.child_frame_id = flight.child_frame_id
    p, q = flight.p[i], flight.q[i]
    v_body = quat.rotate_inverse(q, flight.v_world[i])
    w = flight.w_body[i]
    pp, oo = m.pose.pose.position, m.pose.pose.orientation
    pp.x, pp.y, pp.z = (float(x) for x in p)
    oo.w, oo.x, oo.y, oo.z = (float(x) for x in q)
    tl, ta = m.twist.twist.linear, m.twist.twist.angular
    tl.x, tl.y, tl.z = (float(x) for x in v_body)
    ta.x, ta.y, ta.z = (float(x) for x in w)
    return m


def motor_msg(u) -> Float32MultiArray:
    m = Float32MultiArray()
    m.data = [float(x) for x in u]
    return m


@dataclass
class Received:
    """What the client saw: per odometry stamp (ns) the send time, and the forecasts and echoes."""

    sent: dict = field(default_factory=dict)          # stamp_ns -> perf_counter at publish
    flight_time: dict = field(default_factory=dict)   # stamp_ns -> (flight index, t in flight)
    path_latency: dict = field(default_factory=dict)  # stamp_ns -> s
    echo_latency: dict = field(default_factory=dict)  # stamp_ns -> s
    paths: dict = field(default_factory=dict)         # stamp_ns -> (T, 3) positions
    path_stamps_ok: int = 0
    path_stamps_bad: int = 0
    frames: set = field(default_factory=set)
    lengths: set = field(default_factory=set)
    nonfinite: int = 0


class ReplayClient(Node):
    """Publishes flights in real time and records the predictor's answers (see the module docstring)."""

    def __init__(self, node_name: str = "predictor_node", odom_topic: str = "/odom",
                 motor_topic: str = "/motor_speeds", echo_topic: str | None = None, keep_paths: bool = True,
                 dt: float = 0.01, receive_raw: bool = False):
        """``receive_raw``: take forecasts and echoes as serialized bytes and note the receive time before
        converting them to Python messages (rclpy's conversion of a 60-pose Path costs ~1 ms, an
        Odometry ~0.04 ms: that is this client's cost, not the link's); else the time is noted in the
        callback, after rclpy's conversion."""
        super().__init__("lhdyn_replay_client")
        self.pub_odom = self.create_publisher(Odometry, odom_topic, QOS)
        self.pub_motor = self.create_publisher(Float32MultiArray, motor_topic, QOS)
        self.pub_plan = self.create_publisher(Float32MultiArray, f"/{node_name}/planned_controls", QOS)
        self.receive_raw = receive_raw
        self.create_subscription(Path, f"/{node_name}/forecast", self._on_path, QOS, raw=receive_raw)
        if echo_topic:
            self.create_subscription(Odometry, echo_topic, self._on_echo, QOS, raw=receive_raw)
        self.rx = Received()
        self.keep_paths = keep_paths
        self.dt_ns = int(round(dt * 1e9))

    def _arrival(self, msg, msg_type, latencies: dict):
        """``(message, stamp in ns)`` of an arrival; its latency since it was sent goes into ``latencies``."""
        now = time.perf_counter()
        if self.receive_raw:
            msg = deserialize_message(msg, msg_type)
        key = convert.stamp_to_ns(msg.header.stamp)
        sent = self.rx.sent.get(key)
        if sent is not None:
            latencies[key] = now - sent
        return msg, key

    def _on_path(self, msg: Path) -> None:
        msg, key = self._arrival(msg, Path, self.rx.path_latency)
        self.rx.frames.add(msg.header.frame_id)
        self.rx.lengths.add(len(msg.poses))
        ok = all(convert.stamp_to_ns(p.header.stamp) == key + (k + 1) * self.dt_ns for k, p in enumerate(msg.poses))
        if ok:
            self.rx.path_stamps_ok += 1
        else:
            self.rx.path_stamps_bad += 1
        pos = convert.path_positions(msg)
        if not np.all(np.isfinite(pos)):
            self.rx.nonfinite += 1
        if self.keep_paths:
            self.rx.paths[key] = pos

    def _on_echo(self, msg: Odometry) -> None:
        self._arrival(msg, Odometry, self.rx.echo_latency)

    def wait_for(self, topic_subscribers: dict, timeout: float = 20.0) -> bool:
        """Spin until each publisher has the wanted number of subscribers (discovery done)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if all(pub.get_subscription_count() >= n for pub, n in topic_subscribers.items()):
                return True
            rclpy.spin_once(self, timeout_sec=0.05)
        return False

    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            rclpy.spin_once(self, timeout_sec=min(0.02, max(0.0, end - time.monotonic())))

    def replay(self, flights, rate_hz: float | None = 100.0, gap_s: float = 0.5, speed: float = 1.0,
               plan_steps: int = 0, dt: float = 0.01) -> None:
        """Publish the flights one after the other (``gap_s`` of silence between them) at ``speed`` x real
        time; odometry decimated to ``rate_hz`` (None: as recorded). Stamps: now + time in flight.
        ``plan_steps``: before each odometry message at flight time t, the recorded motor speeds at
        ``t + k·dt``, k = 0..plan_steps-1, on ``~/planned_controls`` (step k is commanded over
        ``[t + k·dt, t + (k+1)·dt)``: the future the flight really flew)."""
        base_ns = self.get_clock().now().nanoseconds
        start = time.perf_counter()
        offset = 0.0
        for fi, f in enumerate(flights):
            events, last = [], -np.inf
            for i, t in enumerate(f.t):
                if rate_hz is None or t - last >= 0.75 / rate_hz:
                    events.append((t, 0, i))
                    last = t
            events += [(t, -1, j) for j, t in enumerate(f.tu)]  # motors first at equal times
            events.sort()
            for t, kind, i in events:
                due = start + (offset + t) / speed
                while True:  # serve callbacks while waiting (receive times stay honest), sleep only the
                    left = due - time.perf_counter()  # last 0.6 ms (rclpy's wait overshoots ~0.2-0.4 ms)
                    if left <= 0:
                        break
                    if left > 0.0006:
                        rclpy.spin_once(self, timeout_sec=left - 0.0004)
                    else:
                        time.sleep(left)
                if kind < 0:
                    self.pub_motor.publish(motor_msg(f.u[i]))
                else:
                    if plan_steps:
                        plan = f.motors_at(t + dt * np.arange(plan_steps))
                        self.pub_plan.publish(convert.multiarray_out(plan, ["step", "motor"]))
                    stamp = base_ns + int(round((offset + t) * 1e9))
                    msg = odometry_msg(f, i, stamp)
                    self.rx.sent[stamp] = time.perf_counter()
                    self.rx.flight_time[stamp] = (fi, float(t))
                    self.pub_odom.publish(msg)
            offset += float(f.t[-1]) + gap_s


def accuracy(flights, rx: Received, dt: float = 0.01) -> dict:
    """Position error (m) of the received forecasts against each flight's recorded future, and of two
    guesses from the same odometry: constant velocity (``cv``: p + v·τ) and hold position (``hold``: p).

    Returns, for each of ``forecast`` (unprefixed keys), ``cv_`` and ``hold_``: the mean error at the
    horizon and averaged over it and the mean per step (``per_step_mean_m``, step k at ``(k+1)·dt``); for
    the forecast also the 95th percentiles; and how many forecasts were compared.
    """
    errs, cv, hold = [], [], []
    for key, pos in rx.paths.items():
        if key not in rx.flight_time:
            continue
        fi, t = rx.flight_time[key]
        f = flights[fi]
        ahead = dt * np.arange(1, len(pos) + 1)
        truth = f.position_at(t + ahead)
        if not np.all(np.isfinite(truth)):
            continue  # horizon beyond the end of the flight
        i = int(np.argmin(np.abs(f.t - t)))  # the odometry message the forecast was made from
        errs.append(np.linalg.norm(pos - truth, axis=1))
        cv.append(np.linalg.norm(f.p[i] + ahead[:, None] * f.v_world[i] - truth, axis=1))
        hold.append(np.linalg.norm(f.p[i] - truth, axis=1))
    if not errs:
        return {"compared": 0}
    e, c, h = np.array(errs), np.array(cv), np.array(hold)
    out = {"compared": int(len(e)), "horizon_steps": int(e.shape[1]),
           "final_p95_m": float(np.percentile(e[:, -1], 95)), "avg_p95_m": float(np.percentile(e.mean(1), 95))}
    for prefix, a in (("", e), ("cv_", c), ("hold_", h)):
        out.update({f"{prefix}final_mean_m": float(a[:, -1].mean()), f"{prefix}avg_mean_m": float(a.mean()),
                    f"{prefix}per_step_mean_m": a.mean(0).tolist()})
    return out


def latency_summary(rx: Received) -> dict:
    def pct(values):
        a = np.array(list(values)) * 1e3
        if not len(a):
            return {"n": 0}
        return {"n": int(len(a)), "p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)),
                "max_ms": float(a.max())}
    return {"odometry_sent": len(rx.sent), "forecast": pct(rx.path_latency.values()),
            "echo": pct(rx.echo_latency.values()),
            "odometry_without_forecast": int(len(rx.sent) - len(rx.path_latency)),
            "nonfinite_paths": rx.nonfinite}


class EchoNode(Node):
    """Bare rclpy echo: each odometry message republished unchanged (same QoS as the predictor)."""

    def __init__(self, topic: str = "/odom", out: str = "/odom_echo"):
        super().__init__("lhdyn_odom_echo")
        from ..node.parameters import BY_NAME
        depth = BY_NAME["qos_depth"].default
        qos_in = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.BEST_EFFORT)
        self.pub = self.create_publisher(Odometry, out, QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                                                                   reliability=ReliabilityPolicy.RELIABLE))
        self.create_subscription(Odometry, topic, self.pub.publish, qos_in)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m lhdyn_ros.tools.replay")
    ap.add_argument("what", choices=["echo"])
    args, rest = ap.parse_known_args(sys.argv[1:] if argv is None else argv)
    rclpy.init(args=[sys.argv[0]] + rest)
    node = EchoNode()
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0


def launch(args: list, log_path=None, env: dict | None = None):
    """Start a ROS process (``[python -m module, ...]`` style args) on the loopback-only DDS profile,
    output to ``log_path``. Callers must terminate it (see :func:`stop`)."""
    import subprocess

    from .. import resources
    out = open(log_path, "wb") if log_path else subprocess.DEVNULL
    return subprocess.Popen(args, env=resources.loopback_env(env), stdout=out, stderr=subprocess.STDOUT)


def stop(proc, timeout: float = 10.0, signalled: bool = False) -> int | None:
    """SIGINT (unless ``signalled`` already: a second one could cut short what the process writes on the way
    out), then SIGKILL after ``timeout``; returns the exit code."""
    import signal
    import subprocess

    if proc.poll() is None:
        if not signalled:
            proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    return proc.returncode


if __name__ == "__main__":
    sys.exit(main())
