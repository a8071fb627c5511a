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
- ``~/candidate_forecasts`` (K x T x 13) for each ``~/candidates`` (K x T x 4) message: taken, computed and
  published by a child process (:mod:`.candidate_process`); this node checks each request in shared memory
  and hands the child the history to start from.
- ``/diagnostics`` ``diagnostic_msgs/msg/DiagnosticArray`` once per ``diagnostics_period_s``.

Service ``~/get_forecast`` (``nav_msgs/srv/GetPlan``; the request fields are ignored) returns the latest
forecast Path. Future controls: the last motor command held, or the latest ``~/planned_controls`` while it
is younger than ``planned_controls_timeout_s``. Parameters: :mod:`.parameters` (read-only, declared with their
ranges and choices; ``config/predictor.yaml`` is generated from them). The node is wiring only: parameters ->
QoS -> callbacks -> publish; what it does with a message is :class:`.forecaster.Forecaster`'s. A candidate
batch is received, computed and answered by another process, so it never holds up the odometry forecasts.
Bad input never crashes the node and never yields a NaN forecast: the message is dropped, a throttled
warning names the cause, ``/diagnostics`` shows it, and forecasts resume with good data.
"""
from __future__ import annotations

import sys
import time

import rclpy
import rclpy.executors
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy, DurabilityPolicy
from nav_msgs.msg import Odometry, Path
from nav_msgs.srv import GetPlan
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32MultiArray
from diagnostic_msgs.msg import DiagnosticArray

from .. import resources, state
from ..errors import LhdynError
from . import convert, forecaster, parameters
from .candidate_process import CandidateProcess, request_qos
from .forecaster import Skip, default_model_path, release_large_blocks
from .health import ERROR, WARN, Health

__all__ = ["PredictorNode", "default_model_path", "main", "release_large_blocks"]


def _qos(depth, reliable: bool = True) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=int(depth), durability=DurabilityPolicy.VOLATILE,
                      reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT)


def _take_waiting(sub):
    """The next message already queued on ``sub`` (the executor's own take), or None; raises if rclpy's
    internals changed."""
    with sub.handle:
        taken = sub.handle.take_message(sub.msg_type, sub.raw)
    return None if taken is None else taken[0]


class PredictorNode(Node):
    """Odometry + motor speeds in, 60-step forecasts out (see the module docstring)."""

    def __init__(self, **kwargs):
        super().__init__("predictor_node", **kwargs)
        self.p = p = parameters.declare(self)
        self.health = Health(self.get_logger(), "lhdyn_ros: predictor_node", p["warn_throttle_s"])
        self.fc = forecaster.build(p)
        self.health.values.update(self.fc.info)
        if self.fc.fatal:
            self.health.set_fatal(self.fc.fatal)
        self.ring, self.dt = self.fc.ring, self.fc.dt
        self._latest = None          # (stamp_ns, (T, 13) forecast, frame) of the last published forecast
        self._served = (None, None)  # (stamp_ns, Path) the service answered with last
        self._path_builder = convert.PathBuilder()      # Path messages for the service
        self._path_serializer = convert.PathSerializer()  # the published Path, as CDR bytes
        self._trace = forecaster.Trace(p["trace_path"]) if p["trace_path"] else None
        self._callback_start = 0.0   # perf_counter at the start of the callback that forecasts
        reliable_in = p["input_reliability"] == "reliable"
        self.pub_path = self.create_publisher(Path, "~/forecast", _qos(p["qos_depth"]))
        self.pub_state = self.create_publisher(Float32MultiArray, "~/forecast_state", _qos(p["qos_depth"]))
        # candidate requests: taken, computed and answered by a child process through shared memory
        self._candidate_process = None
        self._refusing_sub = None  # ~/candidates in this node when there is no candidate process
        if self.fc.engine is not None:
            kt = forecaster.max_candidate_steps(p)
            self._candidate_process = CandidateProcess(
                self.get_name(), self.get_namespace(), self.resolve_topic_name("~/candidates"),
                self.resolve_topic_name("~/candidate_forecasts"), kt * state.STATE_DIM, kt * 4, dict(p),
                forecaster.model_digest(p), self._on_candidate_request, self._on_candidates_refused,
                self._on_candidates_done, self._on_candidate_process_failed)
            self.health.values["candidate_buffer"] = f"/dev/shm/{self._candidate_process.segment}"
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", _qos(p["qos_depth"]))
        motor_cls = JointState if p["motor_type"] == "sensor_msgs/msg/JointState" else Float32MultiArray
        # before odometry: the executor serves ready subscriptions in creation order, so motor speeds stay fresh
        self.create_subscription(motor_cls, p["motor_topic"], self.on_motors, _qos(p["qos_depth"], reliable_in))
        self._odom_sub = self.create_subscription(Odometry, p["odom_topic"], self.on_odometry,
                                                  _qos(p["odom_qos_depth"], reliable_in))
        self._drain_limit = 4 * int(p["odom_qos_depth"]) if p["forecast_newest_only"] else 0
        self.create_subscription(Float32MultiArray, "~/planned_controls", self.on_plan, _qos(p["qos_depth"]))
        self._check_candidate_process()
        self.create_service(GetPlan, "~/get_forecast", self.on_get_forecast, qos_profile=_qos(p["service_qos_depth"]))
        self.create_timer(float(p["diagnostics_period_s"]), self.publish_diagnostics)
        if p["publish_mode"] == "rate":
            self.create_timer(1.0 / float(p["publish_rate_hz"]), self.on_timer)
        self.get_logger().info(f"forecasting {p['horizon']} steps of {self.dt * 1e3:.0f} ms from {p['odom_topic']} + "
                               f"{p['motor_topic']} ({p['motor_type'].split('/')[-1]}, {p['motor_units']}), "
                               f"publish {p['publish_mode']}; engine {self.fc.engine!r}")

    def report(self, r) -> None:
        """A forecaster :class:`Skip` or :class:`~.forecaster.Note` to the log and /diagnostics (None: nothing)."""
        if isinstance(r, Skip) or (r is not None and r.status):
            self.health.problem(r.key, r.text, ERROR if getattr(r, "error", False) else WARN)
        elif r is not None:
            self.health.note(r.key, r.text)

    def on_motors(self, msg) -> None:
        self.report(self.fc.motors(msg, time.monotonic()))

    def on_plan(self, msg: Float32MultiArray) -> None:
        self.report(self.fc.planned_controls(msg, time.monotonic()))

    def on_odometry(self, msg: Odometry) -> None:
        self._callback_start = time.perf_counter()
        t = self._ingest(msg)
        if self.p["publish_mode"] != "every_odometry":
            return
        # messages that arrived while this one waited (or while the last forecast ran) all enter the
        # history; the forecast is made for the newest accepted only
        for _ in range(self._drain_limit):
            try:
                waiting = _take_waiting(self._odom_sub)
            except Exception:  # rclpy internals changed or the subscription is being destroyed: no draining
                self._drain_limit, waiting = 0, None
            if waiting is None:
                break
            t_new = self._ingest(waiting)
            if t_new is not None:
                if t is not None:
                    self.health.count("odometry_superseded")
                t = t_new
        if t is not None and self.fc.rate_limited(t):
            self.health.count("odometry_rate_limited")
        elif t is not None:
            self.publish(self.fc.forecast(t, time.monotonic()))

    def _ingest(self, msg: Odometry):
        """One odometry message into the history: its time (s) if accepted, else None (reported)."""
        self.health.count("odometry")
        r = self.fc.odometry(msg, time.monotonic(), self.get_clock().now().nanoseconds)
        for note in ((r,) if isinstance(r, Skip) else r.notes):
            self.report(note)
        return None if isinstance(r, Skip) else r.t

    def on_timer(self) -> None:
        self._callback_start = time.perf_counter()
        self.publish(self.fc.timer_forecast(time.monotonic()))

    def _on_candidate_request(self, seq: int, raw) -> None:
        """A ``~/candidates`` request taken by the candidate process (``raw``: its bytes in shared memory), read
        in place and checked here (the process's reader thread); an accepted one is computed by the process
        from the history as it is now; one arriving while a batch computes is refused at once."""
        cp = self._candidate_process
        msg = self.fc.candidate_request(raw)
        raw = None
        if not isinstance(msg, Skip) and cp.computing is not None:
            msg = Skip("candidates_busy", "dropped candidates: the previous batch is still computing")
        if not isinstance(msg, Skip):
            msg = self.fc.candidate_rows(time.monotonic())
        if isinstance(msg, Skip):
            self.report(msg)
            return cp.release(seq)
        cp.compute(seq, msg)

    def _on_candidates_refused(self, what: str, nbytes: int) -> None:
        if what == "busy":
            self.report(Skip("candidates_busy", "dropped candidates: the previous batch is still computing"))
        else:
            self.report(Skip("candidates_bad", f"dropped candidates: a {nbytes}-byte message, larger than the "
                             f"largest valid request ({self._candidate_process.request_bytes} bytes)"))

    def _on_candidates_done(self, seq: int, error: str | None, refusal: tuple | None) -> None:
        """The candidate process's end of a batch: published, refused by the forecaster, or failed."""
        if refusal is not None:
            self.report(Skip(*refusal))
        elif error is not None:
            self.report(Skip("candidates_unavailable", f"dropped candidates: {error}", error=True))
        else:
            self.health.count("candidate_batches")

    def _on_candidate_process_failed(self, text: str, restarted: bool, dropped) -> None:
        """The candidate process died or hung: one ERROR line each time (a batch it was computing is counted
        refused, ``candidates_unavailable``)."""
        cp = self._candidate_process
        then = (f"started again ({cp.restarts} of {cp.max_restarts})" if restarted else
                "candidates are refused until the node is restarted")
        lost = ""
        if dropped is not None:
            self.health.count("candidates_unavailable")
            lost = ", the batch it computed dropped"
        self.health.problem("candidate_process_failed", f"{text}; {then}{lost}, odometry forecasts go on", ERROR)

    def _on_candidates_here(self, raw: bytes) -> None:
        """``~/candidates`` while there is no candidate process: refused, naming why."""
        if self._candidate_process is None:
            # its own key: the forecasts' "no_model" ERROR, logged every few seconds, must not throttle this line
            return self.report(Skip("candidates_unavailable", "candidates ignored: no model loaded", error=True))
        self.report(Skip("candidates_unavailable", f"dropped candidates: {self._candidate_process.failure}; candidates "
                         "are refused until the node is restarted", error=True))

    def _check_candidate_process(self) -> None:
        """The candidate process's state on /diagnostics (a hung one is ended here); once there is none for
        good, this node takes ``~/candidates`` itself to refuse them."""
        cp = self._candidate_process
        values = self.health.values
        if cp is not None:
            cp.check()
        if cp is None or cp.failure is not None:
            if self._refusing_sub is None:
                self._refusing_sub = self.create_subscription(Float32MultiArray, "~/candidates",
                                                              self._on_candidates_here, request_qos(), raw=True)
        if cp is None:
            values["candidate_process"] = "none (no model)"
        elif cp.failure is not None:
            values["candidate_process"] = f"failed: {cp.failure}"
        else:
            values["candidate_process"] = f"{'running' if cp.ready.is_set() else 'starting'}, pid {cp.pid}"
        if cp is not None:
            values["candidate_restarts"] = f"{cp.restarts} of {cp.max_restarts}"

    def publish(self, r) -> None:
        """A forecaster result: a :class:`~.forecaster.Forecast` published, a :class:`Skip` reported."""
        if isinstance(r, Skip):
            return self.report(r)
        self.health.compute_ms.append((r.compute[1] - r.compute[0]) * 1e3)
        self.pub_path.publish(self._path_serializer.serialize(r.stamp_ns, self.dt, r.states, r.frame_id))
        if self.pub_state.get_subscription_count():  # volatile topic: nobody listening, nothing to build
            self.pub_state.publish(convert.multiarray_out(r.states, ["step", "state"]))
        if self._trace is not None:
            self._trace.add(r.stamp_ns, self._callback_start, r.compute, time.perf_counter())
        self._latest = (r.stamp_ns, r.states, r.frame_id)
        self.health.count("forecasts")
        if r.with_plan:
            self.health.count("forecasts_with_plan")
        self.health.good()

    def latest_path(self) -> Path | None:
        """The last published forecast as a Path (None before the first), built once however many ask."""
        latest = self._latest
        if latest is not None and self._served[0] != latest[0]:
            self._served = (latest[0], self._path_builder.fill(latest[0], self.dt, latest[1], latest[2]))
        return None if latest is None else self._served[1]

    def on_get_forecast(self, request, response):
        self.health.count("service_calls")
        response.plan = self.latest_path() or response.plan
        if not response.plan.poses:
            response.plan.header.frame_id = self.p["frame_id"] or self.fc.odom_frame
            response.plan.header.stamp = self.get_clock().now().to_msg()
        return response

    def publish_diagnostics(self) -> None:
        self._check_candidate_process()
        self.pub_diag.publish(self.health.diagnostics(self.get_clock().now().to_msg()))

    def destroy_node(self):
        if self._candidate_process is not None:
            self._candidate_process.close()
        try:
            if self._trace is not None:
                self._trace.write()
        except OSError as exc:
            print(f"predictor_node: error: trace_path {self.p['trace_path']}: {exc}", file=sys.stderr)
        super().destroy_node()


def with_default_params(args: list) -> list:
    """``args`` with config/predictor.yaml loaded first, so later ``--params-file`` / ``-p`` override it."""
    try:
        defaults = str(resources.config_file("predictor.yaml"))
    except FileNotFoundError:  # the code defaults equal the file's
        return list(args)
    return [args[0], "--ros-args", "--params-file", defaults] + list(args[1:])


def main(argv=None) -> int:
    release_large_blocks()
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
