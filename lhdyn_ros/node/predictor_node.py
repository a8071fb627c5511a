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
- ``~/candidate_forecasts`` (K x T x 13) for each ``~/candidates`` (K x T x 4) message: answered by
  candidate_node (:mod:`.candidate_node`), which this node starts as its child process
  (``candidate_node: spawn``) and starts again when it ends.
- ``/diagnostics`` ``diagnostic_msgs/msg/DiagnosticArray`` once per ``diagnostics_period_s``.

Service ``~/get_forecast`` (``nav_msgs/srv/GetPlan``; the request fields are ignored) returns the latest
forecast Path. Future controls: the last motor command held, or the latest ``~/planned_controls`` while it
is younger than ``planned_controls_timeout_s``. Parameters: :mod:`.parameters` (read-only, declared with their
ranges and choices; ``config/predictor.yaml`` is generated from them). The node is wiring only: parameters ->
QoS -> callbacks -> publish; what it does with a message is :class:`.forecaster.Forecaster`'s. Candidate
batches are another process's, so they never hold up the odometry forecasts here.
Bad input never crashes the node and never yields a NaN forecast: the message is dropped, a throttled
warning names the cause, ``/diagnostics`` shows it, and forecasts resume with good data.
"""
from __future__ import annotations

import sys
import time

from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry, Path
from nav_msgs.srv import GetPlan
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32MultiArray

from . import convert, forecaster, parameters, spin
from .candidate_node import Spawner, spawn_argv
from .convert import qos as _qos
from .forecaster import Skip, release_large_blocks
from .health import ERROR, Health
from .parameters import with_params_file

__all__ = ["PredictorNode", "main", "release_large_blocks", "with_params_file"]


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
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", _qos(p["qos_depth"]))
        motor_cls = JointState if p["motor_type"] == "sensor_msgs/msg/JointState" else Float32MultiArray
        # before odometry: the executor serves ready subscriptions in creation order, so motor speeds stay fresh
        self.create_subscription(motor_cls, p["motor_topic"], self.on_motors, _qos(p["qos_depth"], reliable_in))
        self._odom_sub = self.create_subscription(Odometry, p["odom_topic"], self.on_odometry,
                                                  _qos(p["odom_qos_depth"], reliable_in))
        self._drain_limit = 4 * int(p["odom_qos_depth"]) if p["forecast_newest_only"] else 0
        self._plan_sub = self.create_subscription(Float32MultiArray, "~/planned_controls", self.on_plan,
                                                  _qos(p["qos_depth"]))
        # candidate batches: answered by candidate_node, this node's child process (or started on its own)
        self.candidates = Spawner(spawn_argv(self, p)) if p["candidate_node"] == "spawn" else None
        self._check_candidates()
        self.create_service(GetPlan, "~/get_forecast", self.on_get_forecast, qos_profile=_qos(p["service_qos_depth"]))
        self.create_timer(float(p["diagnostics_period_s"]), self.publish_diagnostics)
        if p["publish_mode"] == "rate":
            self.create_timer(1.0 / float(p["publish_rate_hz"]), self.on_timer)
        self.get_logger().info(f"forecasting {p['horizon']} steps of {self.dt * 1e3:.0f} ms from {p['odom_topic']} + "
                               f"{p['motor_topic']} ({p['motor_type'].split('/')[-1]}, {p['motor_units']}), "
                               f"publish {p['publish_mode']}; model {self.fc.info['model']}; engine {self.fc.engine!r}")

    def report(self, r) -> None:
        """A forecaster :class:`Skip` or :class:`~.forecaster.Note` to the log and /diagnostics (None: nothing)."""
        self.health.report(r)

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
        for waiting in spin.queued(self._odom_sub, self._drain_limit):
            t_new = self._ingest(waiting)
            if t_new is not None:
                if t is not None:
                    self.health.count("odometry_superseded")
                t = t_new
        # and the newest plan that arrived meanwhile is used
        for plan in spin.queued(self._plan_sub, self._drain_limit):
            self.on_plan(plan)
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

    def _check_candidates(self) -> None:
        """candidate_node's state on /diagnostics; one that ended is started again (or not), one ERROR line."""
        if self.candidates is None:
            self.health.values["candidate_node"] = "not started here (candidate_node: none)"
            return
        ended = self.candidates.check()
        if ended is not None:
            self.health.problem("candidate_node_failed", f"{ended}; odometry forecasts go on", ERROR)
        self.health.values["candidate_node"] = self.candidates.status()
        self.health.values["candidate_restarts"] = f"{self.candidates.restarts} of {self.candidates.max_restarts}"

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
        self._check_candidates()
        self.pub_diag.publish(self.health.diagnostics(self.get_clock().now().to_msg()))

    def destroy_node(self):
        if self.candidates is not None:
            self.candidates.close()
        try:
            if self._trace is not None:
                self._trace.write()
        except OSError as exc:
            print(f"predictor_node: error: trace_path {self.p['trace_path']}: {exc}", file=sys.stderr)
        super().destroy_node()


def main(argv=None) -> int:
    release_large_blocks()
    return spin.run("predictor_node", with_params_file(sys.argv if argv is None else argv), PredictorNode)


if __name__ == "__main__":
    sys.exit(main())
