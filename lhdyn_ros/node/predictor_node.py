"""predictor_node: 60-step forecasts of a learned quadrotor model, on ROS 2 topics and on request.

Subscribes ``nav_msgs/msg/Odometry`` and the motor speeds, keeps the recent samples in a bounded ring,
resamples the last H = 20 of them onto the model's 100 Hz grid ending at the newest odometry stamp, rolls
the decoupled predictor out (coupled: both networks read each other's predictions, :mod:`lhdyn_ros.engine`)
and publishes:

- ``~/forecast`` ``nav_msgs/msg/Path``: ``horizon`` poses at ``t + k·dt``, k = 1..horizon, positions
  integrated from the predicted world velocity from the current position, orientations the predicted
  attitude; header stamp ``t`` (the odometry stamp) and frame the odometry frame (or ``frame_id``).
- ``~/forecast_state`` ``std_msgs/msg/Float32MultiArray`` (horizon x 13): ``p, v, q, w`` per step
  (layout in :mod:`lhdyn_ros.node.convert`).
- ``~/candidate_forecasts`` (K x T x 13) for each ``~/candidates`` (K x T x 4) message.
- ``/diagnostics`` ``diagnostic_msgs/msg/DiagnosticArray`` once per ``diagnostics_period_s``.

Service ``~/get_forecast`` (``nav_msgs/srv/GetPlan``; the request fields are ignored) returns the latest
forecast Path. Future controls: the last motor command held, or the latest ``~/planned_controls`` while it
is younger than ``planned_controls_timeout_s``. Parameters and their defaults: ``config/predictor.yaml``
and docs/node.md. Bad input never crashes the node and never yields a NaN forecast: the message is dropped,
a throttled warning names the cause, ``/diagnostics`` shows it, and forecasts resume with good data.
"""
from __future__ import annotations

import sys
import time
from collections import deque

import numpy as np

import rclpy
import rclpy.executors
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy, DurabilityPolicy
from nav_msgs.msg import Odometry, Path
from nav_msgs.srv import GetPlan
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32MultiArray
from diagnostic_msgs.msg import DiagnosticArray

from .. import resources, state
from ..errors import LhdynError
from . import convert
from .health import ERROR, WARN, Health
from .history import NotReady, SampleRing

BUNDLED_MODEL = "compact_tcn.pt"

#: name -> (default, description). The one list of parameters; config/predictor.yaml mirrors it.
PARAMETERS = {
    "model_path": ("", "checkpoint file (.pt from `lhdyn train`); empty: the bundled model "
                       "lhdyn_ros/pretrained/compact_tcn.pt"),
    "engine_mode": ("fast", "fast (streamed TCN) or exact (the reference computation)"),
    "torch_threads": (1, "torch intra-op threads (1 is fastest for one forecast at a time)"),
    "odom_topic": ("/odom", "nav_msgs/msg/Odometry input"),
    "motor_topic": ("/motor_speeds", "motor speeds input"),
    "motor_type": ("std_msgs/msg/Float32MultiArray",
                   "std_msgs/msg/Float32MultiArray (data, 4 values) or sensor_msgs/msg/JointState (velocity)"),
    "motor_units": ("rad_s", "units of motor speeds (and of planned controls / candidates): rad_s or rpm"),
    "twist_frame": ("body", "frame of the odometry twist: body (REP 105 child frame) or world"),
    "horizon": (60, "forecast steps of dt = 1/rate of the model (10 ms)"),
    "publish_mode": ("every_odometry", "every_odometry: forecast on each odometry message (at most "
                                       "max_forecast_rate_hz); rate: on a timer at publish_rate_hz"),
    "publish_rate_hz": (50.0, "forecast rate in publish_mode 'rate'"),
    "forecast_newest_only": (True, "every_odometry: odometry messages already waiting behind the current one "
                                   "all enter the history, but only the newest is forecast (when forecasting "
                                   "falls behind, a stale message's forecast is wasted work and delays the rest)"),
    "max_forecast_rate_hz": (200.0, "every_odometry: skip a message less than 0.8/this after the last "
                                    "forecast, in odometry time (1 kHz bursts)"),
    "control_assumption": ("hold_last", "future controls without a fresh plan: hold_last (the last motor "
                                        "speeds, held over the horizon)"),
    "planned_controls_timeout_s": (0.2, "a ~/planned_controls message is used for this long after arrival"),
    "motor_stale_s": (0.1, "motor speeds older than this (arrival time) at an odometry message are stale"),
    "odom_stale_s": (0.25, "publish_mode 'rate': no forecast when the newest odometry arrived longer ago"),
    "max_gap_s": (0.05, "largest odometry gap interpolated over inside the history window"),
    "reset_backwards_s": (1.0, "odometry stamps this far backwards restart the history (clock reset); "
                               "smaller backward steps drop the message"),
    "frame_id": ("", "frame of the published Path; empty: the odometry header frame_id"),
    "ring_capacity": (1024, "odometry samples kept (bounded memory whatever the input rate)"),
    "max_candidates": (1024, "largest K accepted on ~/candidates"),
    "qos_depth": (10, "queue depth of the publishers and of the command subscriptions"),
    "odom_qos_depth": (5, "queue depth of the odometry subscription: when forecasting falls behind, older "
                          "messages are shed, so latency stays bounded"),
    "input_reliability": ("best_effort", "QoS reliability of the odometry and motor subscriptions: "
                                         "best_effort (accepts any publisher) or reliable"),
    "warn_throttle_s": (2.0, "a warning with the same cause is logged at most this often"),
    "diagnostics_period_s": (1.0, "period of the /diagnostics status"),
    "trace_path": ("", "benchmarks: at shutdown, write each forecast's timing (odometry stamp; callback "
                       "start, compute start and end, published, as time.perf_counter s) to this .npz (the "
                       "last 100 000 forecasts); empty: off"),
}

CHOICES = {
    "engine_mode": ("fast", "exact"),
    "motor_type": ("std_msgs/msg/Float32MultiArray", "sensor_msgs/msg/JointState"),
    "motor_units": ("rad_s", "rpm"),
    "twist_frame": ("body", "world"),
    "publish_mode": ("every_odometry", "rate"),
    "control_assumption": ("hold_last",),
    "input_reliability": ("best_effort", "reliable"),
}


def apply_controls(rows: np.ndarray, seq: np.ndarray) -> np.ndarray:
    """Commanded controls ``seq`` (..., T, 4) from now on: step 0 acts over the history's last row, so it
    is written into ``rows[..., -1, U]`` (in place); returns the controls of steps 1..T (..., T, 4), the
    last one held."""
    rows[..., -1, state.U] = seq[..., 0, :]
    return np.concatenate([seq[..., 1:, :], seq[..., -1:, :]], axis=-2)


def default_model_path() -> str:
    return str(resources.pretrained_dir() / BUNDLED_MODEL)


class PredictorNode(Node):
    """Odometry + motor speeds in, 60-step forecasts out (see the module docstring)."""

    def __init__(self, **kwargs):
        super().__init__("predictor_node", **kwargs)
        for name, (default, text) in PARAMETERS.items():
            self.declare_parameter(name, default, ParameterDescriptor(description=text))
        p = {name: self.get_parameter(name).value for name in PARAMETERS}
        for name, allowed in CHOICES.items():
            if p[name] not in allowed:
                raise LhdynError(f"{p[name]!r} is not one of {', '.join(allowed)}", f"parameter {name}",
                                 hint="fix config/predictor.yaml or the --ros-args -p value")
        if int(p["horizon"]) < 1 or int(p["horizon"]) > 1000:
            raise LhdynError(f"{p['horizon']} out of range 1..1000", "parameter horizon")
        self.p = p
        self.horizon = int(p["horizon"])
        self.health = Health(self.get_logger(), "lhdyn_ros: predictor_node", p["warn_throttle_s"])
        self.ring = SampleRing(int(p["ring_capacity"]), float(p["reset_backwards_s"]))

        self.engine, self.dt, self.history = None, 0.01, 20
        self._load_model(p["model_path"] or default_model_path())

        self._u_last = None          # latest motor speeds (rad/s)
        self._u_arrival = None       # monotonic arrival time of them
        self._odom_arrival = None
        self._odom_frame = ""
        self._newest_stamp_ns = 0
        self._plan = None            # (T, 4) rad/s
        self._plan_arrival = None
        self._last_forecast_t = None
        self._latest = None          # (stamp_ns, (T, 13) forecast, frame) of the last published forecast
        self._path_builder = convert.PathBuilder()      # Path messages for the service
        self._path_serializer = convert.PathSerializer()  # the published Path, as CDR bytes
        self._compute_ms = []        # recent forecast compute times, for diagnostics
        self._trace = deque(maxlen=100_000) if p["trace_path"] else None
        self._callback_start = 0.0   # perf_counter at the start of the callback that forecasts
        self._row = np.empty(state.ROW_DIM)

        depth = int(p["qos_depth"])
        reliability = (ReliabilityPolicy.BEST_EFFORT if p["input_reliability"] == "best_effort"
                       else ReliabilityPolicy.RELIABLE)
        qos_in = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=reliability,
                            durability=DurabilityPolicy.VOLATILE)
        # outputs and the command inputs (planned controls, candidates) share one reliable profile
        qos_out = qos_cmd = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                                       reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
        self.pub_path = self.create_publisher(Path, "~/forecast", qos_out)
        self.pub_state = self.create_publisher(Float32MultiArray, "~/forecast_state", qos_out)
        self.pub_cand = self.create_publisher(Float32MultiArray, "~/candidate_forecasts", qos_out)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", qos_out)
        qos_odom = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=int(p["odom_qos_depth"]),
                              reliability=reliability, durability=DurabilityPolicy.VOLATILE)
        self._odom_sub = self.create_subscription(Odometry, p["odom_topic"], self.on_odometry, qos_odom)
        self._drain_limit = 4 * max(1, int(p["odom_qos_depth"]))  # bounded work per callback
        motor_cls = JointState if p["motor_type"] == "sensor_msgs/msg/JointState" else Float32MultiArray
        self.create_subscription(motor_cls, p["motor_topic"], self.on_motors, qos_in)
        self.create_subscription(Float32MultiArray, "~/planned_controls", self.on_plan, qos_cmd)
        self.create_subscription(Float32MultiArray, "~/candidates", self.on_candidates, qos_cmd)
        self.create_service(GetPlan, "~/get_forecast", self.on_get_forecast)
        self.create_timer(float(p["diagnostics_period_s"]), self.publish_diagnostics)
        if p["publish_mode"] == "rate":
            self.create_timer(1.0 / float(p["publish_rate_hz"]), self.on_timer)
        self.get_logger().info(
            f"forecasting {self.horizon} steps of {self.dt * 1e3:.0f} ms from {p['odom_topic']} + "
            f"{p['motor_topic']} ({p['motor_type'].split('/')[-1]}, {p['motor_units']}), publish "
            f"{p['publish_mode']}; engine {self.engine!r}")

    # --------------------------------------------------------------------------------------- model
    def _load_model(self, path: str) -> None:
        import torch  # imported here, not at module import
        from ..engine import load_engine
        torch.set_num_threads(max(1, int(self.p["torch_threads"])))
        try:
            self.engine, info = load_engine(path, mode=self.p["engine_mode"])
            self.engine.warm_up(self.horizon)
        except LhdynError as exc:
            self.health.set_fatal(f"model: {exc.line()}; no forecasts until restarted with a valid "
                                  f"model_path")
            self.health.values["model"] = path
            return
        except Exception as exc:  # anything torch raises on a damaged file
            self.health.set_fatal(f"model: {path}: cannot load ({type(exc).__name__}: {exc}); no forecasts")
            self.health.values["model"] = path
            return
        self.dt = self.engine.dt
        self.history = self.engine.history
        self.health.values.update(model=path, engine=repr(self.engine))

    # ---------------------------------------------------------------------------------------- inputs
    def on_motors(self, msg) -> None:
        try:
            u = convert.motors_in(msg, self.p["motor_units"])
        except convert.BadInput as exc:
            self.health.problem("motor_bad", f"{self.p['motor_topic']}: dropped motor message: {exc}")
            return
        self._u_last = u
        self._u_arrival = time.monotonic()

    def on_odometry(self, msg: Odometry) -> None:
        self._callback_start = time.perf_counter()
        t = self._ingest_odometry(msg)
        if self.p["publish_mode"] != "every_odometry":
            return
        if self.p["forecast_newest_only"]:
            # Messages that arrived while this one waited (or while the last forecast ran): into the
            # history, every one of them; the forecast is made for the newest accepted only.
            for _ in range(self._drain_limit):
                waiting = self._take_waiting_odometry()
                if waiting is None:
                    break
                t_new = self._ingest_odometry(waiting)
                if t_new is not None:
                    if t is not None:
                        self.health.count("odometry_superseded")
                    t = t_new
        if t is None:
            return
        last = self._last_forecast_t
        if last is not None and t - last < 0.8 / float(self.p["max_forecast_rate_hz"]):
            self.health.count("odometry_rate_limited")
            return
        self.forecast_and_publish(t)

    def _take_waiting_odometry(self):
        """The next odometry message already queued on the subscription, or None (the executor's own take)."""
        sub = self._odom_sub
        try:
            with sub.handle:
                taken = sub.handle.take_message(sub.msg_type, sub.raw)
        except Exception:  # rclpy internals changed or the subscription is being destroyed: no draining
            self._drain_limit = 0
            return None
        return None if taken is None else taken[0]

    def _ingest_odometry(self, msg: Odometry):
        """Check, convert and store one odometry sample; its time (s) if accepted, else None (reported)."""
        self.health.count("odometry")
        now = time.monotonic()
        notes = []
        try:
            t, x = convert.odometry_in(msg, self.p["twist_frame"], notes)
        except convert.BadInput as exc:
            self.health.problem("odom_bad", f"{self.p['odom_topic']}: dropped odometry: {exc}")
            return None
        for n in notes:
            self.health.note("odom_repaired", f"{self.p['odom_topic']}: {n}")
        row = self._row
        row[:state.STATE_DIM] = x
        fresh = self._u_last is not None and now - self._u_arrival <= self.p["motor_stale_s"]
        row[state.U] = self._u_last if fresh else np.nan  # the history is kept, forecasts wait for motors
        result = self.ring.push(t, row)  # copies the row into the ring
        if result == "reset":
            self.health.problem("odom_clock_reset", f"{self.p['odom_topic']}: stamp jumped back more than "
                                f"{self.p['reset_backwards_s']} s: history restarted")
            self._last_forecast_t = None
        elif result is not None:
            self.health.problem("odom_backwards", f"{self.p['odom_topic']}: dropped odometry: {result}")
            return None
        self._odom_arrival = now
        self._odom_frame = msg.header.frame_id
        self._newest_stamp_ns = convert.stamp_to_ns(msg.header.stamp)
        return t

    def on_timer(self) -> None:
        self._callback_start = time.perf_counter()
        if self._odom_arrival is None:
            self.health.problem("no_odom", f"{self.p['odom_topic']}: no odometry received yet")
            return
        if time.monotonic() - self._odom_arrival > self.p["odom_stale_s"]:
            self.health.problem("odom_stale", f"{self.p['odom_topic']}: no odometry for more than "
                                f"{self.p['odom_stale_s']} s")
            return
        self.forecast_and_publish(self.ring.newest_t)

    def on_plan(self, msg: Float32MultiArray) -> None:
        try:
            plan = convert.multiarray_in(msg, (4,), self.p["motor_units"], "~/planned_controls",
                                         max_lead=10 * self.horizon)
        except convert.BadInput as exc:
            self.health.problem("plan_bad", f"dropped planned controls: {exc}")
            return
        self._plan, self._plan_arrival = plan, time.monotonic()

    def on_candidates(self, msg: Float32MultiArray) -> None:
        if self.engine is None:
            self.health.problem("no_model", "candidates ignored: no model loaded", ERROR)
            return
        dims = [int(d.size) for d in msg.layout.dim]
        try:
            if len(dims) != 3:
                raise convert.BadInput(f"~/candidates: layout has {len(dims)} dims, expected 3 (K, T, 4)")
            cand = convert.multiarray_in(msg, (dims[1], 4), self.p["motor_units"], "~/candidates",
                                         max_lead=int(self.p["max_candidates"]))
            if dims[1] < 1 or dims[1] > 10 * self.horizon:
                raise convert.BadInput(f"~/candidates: {dims[1]} steps out of range 1..{10 * self.horizon}")
        except convert.BadInput as exc:
            self.health.problem("candidates_bad", f"dropped candidates: {exc}")
            return
        hist = self._history(self.ring.newest_t)
        if hist is None:
            return
        k, steps = cand.shape[0], cand.shape[1]
        hist_k = np.repeat(hist[None], k, axis=0)
        fut = apply_controls(hist_k, cand)
        out = self.engine.forecast(hist_k, fut)
        if not np.all(np.isfinite(out)):
            self.health.problem("forecast_nonfinite", "candidate forecasts not finite: not published")
            return
        label = msg.layout.dim[0].label or "candidate"
        self.pub_cand.publish(convert.multiarray_out(out, [label, "step", "state"]))
        self.health.count("candidate_batches")

    # -------------------------------------------------------------------------------------- forecast
    def _history(self, t_end):
        """(H, 17) rows ending at ``t_end`` or None (reason reported)."""
        if self.engine is None:
            self.health.problem("no_model", self.health.fatal or "no model", ERROR)
            return None
        if t_end is None:
            self.health.problem("no_odom", f"{self.p['odom_topic']}: no odometry received yet")
            return None
        try:
            rows = self.ring.window(t_end, self.history, self.dt, float(self.p["max_gap_s"]))
        except NotReady as exc:
            self.health.problem("not_ready", f"no forecast: {exc}")
            return None
        if not np.all(np.isfinite(rows[:, state.U])):
            cause = ("no motor speeds received yet on " if self._u_last is None else
                     f"motor speeds older than {self.p['motor_stale_s']} s on ")
            self.health.problem("motor_stale", f"no forecast: {cause}{self.p['motor_topic']}")
            return None
        return rows  # a new array: callers write step 0's control into it

    def _future_controls(self, rows: np.ndarray) -> np.ndarray:
        """(T, 4) controls for steps 1..T (step 0's control is written into the history's last row)."""
        T = self.horizon
        plan = self._plan
        if plan is not None and time.monotonic() - self._plan_arrival <= self.p["planned_controls_timeout_s"]:
            seq = plan[:T] if len(plan) >= T else np.concatenate([plan, np.repeat(plan[-1:], T - len(plan), 0)])
            self.health.count("forecasts_with_plan")
            return apply_controls(rows, seq)
        return np.repeat(rows[-1:, state.U], T, axis=0)

    def forecast_and_publish(self, t_end) -> None:
        rows = self._history(t_end)
        if rows is None:
            return
        fut = self._future_controls(rows)
        t0 = time.perf_counter()
        out = self.engine.forecast(rows, fut)
        t1 = time.perf_counter()
        ms = (t1 - t0) * 1e3
        self._compute_ms.append(ms)
        if len(self._compute_ms) > 1000:
            del self._compute_ms[:500]
        if not np.all(np.isfinite(out)):
            self.health.problem("forecast_nonfinite", "forecast not finite (model diverged on this input): "
                                "not published")
            return
        frame = self.p["frame_id"] or self._odom_frame
        self.pub_path.publish(self._path_serializer.serialize(self._newest_stamp_ns, self.dt, out, frame))
        if self.pub_state.get_subscription_count():  # volatile topic: nobody listening, nothing to build
            self.pub_state.publish(convert.multiarray_out(out, ["step", "state"]))
        if self._trace is not None:
            self._trace.append((self._newest_stamp_ns, self._callback_start, t0, t1, time.perf_counter()))
        self._latest = (self._newest_stamp_ns, out, frame)
        self._last_forecast_t = t_end
        self.health.count("forecasts")
        self.health.good()

    # ----------------------------------------------------------------------------------- on request
    def latest_path(self) -> Path | None:
        """The last published forecast as a ``nav_msgs/msg/Path`` (None before the first one)."""
        if self._latest is None:
            return None
        return self._path_builder.fill(self._latest[0], self.dt, self._latest[1], self._latest[2])

    def on_get_forecast(self, request, response):
        path = self.latest_path()
        if path is not None:
            response.plan = path
        else:
            response.plan = Path()
            response.plan.header.frame_id = self.p["frame_id"] or self._odom_frame
            response.plan.header.stamp = self.get_clock().now().to_msg()
        return response

    def write_trace(self) -> None:
        """The forecast timings to ``trace_path`` (see PARAMETERS): ``stamp_ns`` (N,) int64 and ``times``
        (N, 4) perf_counter s [callback start, compute start, compute end, published]."""
        if not self._trace:
            return
        rows = list(self._trace)
        np.savez(self.p["trace_path"], stamp_ns=np.array([r[0] for r in rows], dtype=np.int64),
                 times=np.array([r[1:] for r in rows], dtype=float))

    def destroy_node(self):
        if self._trace is not None:
            try:
                self.write_trace()
            except OSError as exc:
                print(f"predictor_node: error: trace_path {self.p['trace_path']}: {exc}", file=sys.stderr)
        super().destroy_node()

    def publish_diagnostics(self) -> None:
        if self._compute_ms:
            arr = np.asarray(self._compute_ms[-500:])
            self.health.values["compute_ms_p50"] = f"{np.percentile(arr, 50):.3f}"
            self.health.values["compute_ms_p99"] = f"{np.percentile(arr, 99):.3f}"
        self.pub_diag.publish(self.health.diagnostics(self.get_clock().now().to_msg()))


def with_default_params(args: list) -> list:
    """``args`` with config/predictor.yaml loaded first, so later ``--params-file`` / ``-p`` override it."""
    try:
        defaults = str(resources.config_file("predictor.yaml"))
    except FileNotFoundError:  # the code defaults equal the file's
        return list(args)
    return [args[0], "--ros-args", "--params-file", defaults] + list(args[1:])


def main(argv=None) -> int:
    args = with_default_params(sys.argv if argv is None else argv)
    rclpy.init(args=args)
    node = None
    code = 0
    try:
        node = PredictorNode()
        rclpy.spin(node)
    except LhdynError as exc:
        print(f"predictor_node: error: {exc.line()}", file=sys.stderr)
        code = 2
    except KeyboardInterrupt:
        pass
    except rclpy.executors.ExternalShutdownException:
        pass
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
