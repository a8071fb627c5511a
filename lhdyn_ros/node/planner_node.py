"""planner_node: model-predictive control on the learned (or physics, or nominal) dynamics, over ROS 2.

Subscribes ``nav_msgs/msg/Odometry`` and the measured motor speeds (the same topics, checks and history
window as predictor_node: :mod:`.forecaster`), and a reference: ``reference_file`` (CSV, header
``t,x,y,z[,vx,vy,vz,yaw]``) or ``~/reference`` ``nav_msgs/msg/Path`` (pose times from their header stamps,
yaw from their orientations). ``control_rate_hz`` (50) times a second it plans from the newest odometry,
rolled forward over the delay until the plan acts (``plan_delay_s``: :mod:`lhdyn_ros.planning.delay`), with
:class:`lhdyn_ros.planning.mpc.Planner` in this process (the dynamics' forecasts in-process, no round
trip; or, ``forecast_source: candidates``, MPPI's costs from candidate_node: :class:`RemoteCosts`), and
``command_rate_hz`` (100) times a second it publishes:

- ``/motor_commands`` ``std_msgs/msg/Float32MultiArray``: 4 motor speeds, rad/s: the newest good plan's
  control for the current time, or the safe command (:mod:`.controller`: the last good plan while it is at
  most ``plan_hold_s`` old, then the hover motor speeds of the dynamics' vehicle). Every command is checked
  finite before it is published. Commands start with the first odometry message.
- ``/diagnostics`` (``lhdyn_ros: planner_node``): the status, plan time p50/p99 (``compute_ms_*``), and
  counts: plans, commands by source (``command.plan``, ``command.held_plan``, ``command.hover``) and each
  cause of a plan not made or not used (``odom_bad``, ``odom_stale``, ``plan_timeout``, ``reference_bad``,
  ... see :mod:`.controller`).

Parameters: :mod:`.planner_parameters` (read-only; the planner's own options are ``mpc_<field>`` of
:class:`~lhdyn_ros.planning.mpc.PlannerConfig`; ``config/planner.yaml`` is generated from them and loaded
first). With ``use_sim_time`` every time it keeps (arrivals, staleness, timers) is the ``/clock`` (sim_node's
``clock: lockstep``). The node is wiring only; what it does with a message is
:class:`.controller.Controller`'s.
"""
from __future__ import annotations

import math
import os
import sys
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry, Path
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32MultiArray

from .. import state
from ..errors import LhdynError
from ..planning.mpc import CostsUnavailable
from . import candidate_costs, convert, parameters, planner_parameters, spin
from .controller import Controller
from .forecaster import Skip
from .health import ERROR, Health
from .priority import set_priority

CONFIG = "config/planner.yaml"


def build_dynamics(p: dict):
    """The :class:`~lhdyn_ros.planning.dynamics.Dynamics` of the ``controller`` parameter;
    :class:`LhdynError` when the checkpoint cannot serve it."""
    from ..planning import dynamics
    try:
        dyn = dynamics.make(p["controller"], p["model_path"] or None, p["vehicle"])
    except LhdynError:
        raise
    except (ValueError, OSError, KeyError) as exc:
        raise LhdynError(str(exc), f"controller {p['controller']}",
                         hint="check model_path (a checkpoint of lhdyn train) and vehicle") from None
    motors = getattr(dyn, "motors", None)
    if motors is not None and not motors.serves(p["motor_units"]):
        raise LhdynError(f"the model takes motor inputs in {motors.units}, the node's motor_units is "
                         f"{p['motor_units']}", f"controller {p['controller']}",
                         hint=f"set motor_units:={motors.units}, or plan with a model trained on {p['motor_units']}")
    return dyn


def command_lead(p: dict) -> float:
    """``command_lead_s``, its -1 resolved to the vehicle's motor time constant (s)."""
    if p["command_lead_s"] >= 0:
        return float(p["command_lead_s"])
    from ..data.simulate import vehicle_params
    return float(vehicle_params(p["vehicle"], 0.0, np.random.default_rng(0))["tau_m"])


class RemoteCosts:
    """MPPI's cost function of ``forecast_source`` candidates: each call one request on
    ``candidate_cost_requests_topic`` and its answer on ``candidate_costs_topic`` (candidate_node,
    :mod:`.candidate_costs`), in place of :class:`~lhdyn_ros.planning.mpc.RolloutCosts`.

    The request names what the in-process source would plan from, so that candidate_node makes the same start
    and the same costs: the odometry stamp t its history ends at, the queued rotor speeds over the delay (the
    first steps of every candidate, :meth:`begin`) and the planner's cost weights (its ``mpc_`` values); its
    first-dim label ``<node>#<n>`` matches the answer. The reference goes to ``candidate_reference_topic``
    (:meth:`set_reference`). The answers are taken by a node of its own spun in a thread of its own, so a
    plan waits on an event, at most until ``plan_timeout_s`` after :meth:`begin`; no answer by then (no
    candidate_node, a refused request, a slow one): :class:`~lhdyn_ros.planning.mpc.CostsUnavailable`. A request
    given up on is still computed by candidate_node; the next one waits behind it there at most (its
    ``candidate_pending``: one waits, a newer one replaces it), and its late answer is ignored here."""

    def __init__(self, node: Node, p: dict, cfg):
        import threading

        from rclpy.executors import SingleThreadedExecutor

        from .candidate_node import reference_qos
        self.cfg, self.timeout_s = cfg, float(p["plan_timeout_s"])
        self.topic = node.resolve_topic_name(p["candidate_cost_requests_topic"])
        self.answers_topic = node.resolve_topic_name(p["candidate_costs_topic"])
        self.prefix = f"{node.get_fully_qualified_name()}:{os.getpid()}"
        self._node = Node(f"_{node.get_name()}_costs", namespace=node.get_namespace(), context=node.context,
                          use_global_arguments=False, start_parameter_services=False, enable_rosout=False)
        self.pub = self._node.create_publisher(Float32MultiArray, self.topic, convert.qos(4))
        self.pub_ref = self._node.create_publisher(Path, node.resolve_topic_name(p["candidate_reference_topic"]),
                                                   reference_qos())
        self._node.create_subscription(Float32MultiArray, self.answers_topic, self._on_answer, convert.qos(1),
                                       raw=True)
        self._lock, self._event = threading.Lock(), threading.Event()
        self._waiting, self._answer, self.n = None, None, 0
        self._t, self._queued, self._deadline = None, None, 0.0
        #: rows' motor units -> the units candidate_node takes (its motor_units: a command model's, or rad/s)
        self.outgoing = lambda u: u
        self.executor = SingleThreadedExecutor(context=node.context)
        self.executor.add_node(self._node)
        self._thread = threading.Thread(target=self._spin, name="planner_costs", daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception:  # the context shut down (Ctrl-C): the thread ends
            pass

    def _on_answer(self, raw: bytes) -> None:
        try:
            label = convert.RawMultiArray(raw).layout.dim[0].label
        except (convert.BadInput, IndexError):
            return
        with self._lock:
            if label == self._waiting:
                self._answer = raw
                self._event.set()

    def set_reference(self, msg: Path) -> None:
        """The reference the costs are measured against (transient local: a candidate_node started later gets
        it)."""
        self.pub_ref.publish(msg)

    def begin(self, t: float, queued) -> None:
        """A plan starts: its history ends at odometry stamp ``t`` (s) and ``queued`` (k + 1, 4) rad/s are the
        rotor speeds over the delay (None: none); its answers are due within ``plan_timeout_s`` from now."""
        self._t, self._queued = float(t), None if queued is None else np.asarray(queued, dtype=np.float32)
        self._deadline = time.perf_counter() + self.timeout_s

    def __call__(self, history_rows, controls, ref, u_prev):
        if self.pub.get_subscription_count() == 0:
            raise CostsUnavailable(f"no candidate_node subscribes to {self.topic}")
        k, steps = controls.shape[:2]
        data = np.asarray(self.outgoing(controls), dtype=np.float32)
        n = 0 if self._queued is None else len(self._queued)
        if n:
            queued = np.asarray(self.outgoing(self._queued), dtype=np.float32)
            data = np.concatenate([np.broadcast_to(queued, (k, n, 4)), data], axis=1)
        self.n += 1
        label = f"{self.prefix}#{self.n}"
        head = convert.multiarray_header(data.shape, [label, candidate_costs.step_label(self._t, n, self.cfg), "motor"])
        with self._lock:
            self._waiting, self._answer = label, None
            self._event.clear()
        self.pub.publish(head + np.ascontiguousarray(data, dtype="<f4").tobytes())
        if not self._event.wait(max(0.0, self._deadline - time.perf_counter())):
            raise CostsUnavailable(f"no costs answer on {self.answers_topic} within plan_timeout_s "
                                   f"{self.timeout_s} s")
        with self._lock:
            raw, self._waiting = self._answer, None
        try:
            c, best, states, _ = candidate_costs.answer_in(raw, k, steps)
        except convert.BadInput as exc:
            raise CostsUnavailable(f"{self.answers_topic}: {exc}") from None
        return c.astype(np.float64), best, states.astype(np.float64)

    def close(self) -> None:
        try:
            self.executor.shutdown(1.0)
            self._node.destroy_node()
        except Exception as exc:  # the context is already shut down (Ctrl-C): nothing left to release
            print(f"planner_node: costs client closed with {type(exc).__name__}: {exc}", file=sys.stderr)


def reference_path(reference, origin_s: float) -> Path:
    """A :class:`~lhdyn_ros.planning.reference.Reference` whose t = 0 is ``origin_s`` (s, the odometry's clock)
    as a ``nav_msgs/msg/Path``: one pose per sample at its stamp, its position and yaw."""
    msg = Path()
    msg.header.frame_id = "world"
    origin_ns = int(round(origin_s * 1e9))
    for t, p, yaw in zip(reference.t, reference.p, reference.yaw):
        ps = PoseStamped()
        ps.header.stamp = convert.ns_to_stamp(origin_ns + int(round(float(t) * 1e9)))
        ps.header.frame_id = "world"
        ps.pose.position.x, ps.pose.position.y, ps.pose.position.z = (float(x) for x in p)
        ps.pose.orientation.w, ps.pose.orientation.z = math.cos(yaw / 2), math.sin(yaw / 2)
        msg.poses.append(ps)
    return msg


def warm_up(planner, dyn, n: int = 3) -> None:
    """A few plans from a hover at the origin, so the first real plan is not the slow one; then reset."""
    from ..planning.reference import Reference
    rows = np.zeros((dyn.history, state.ROW_DIM))
    rows[:, state.Q.start] = 1.0
    rows[:, state.U] = dyn.u_hover
    ref = Reference.from_poses(np.array([0.0, 1.0]), np.zeros((2, 3)), np.zeros(2))
    for _ in range(n):
        planner.plan(rows, 0.0, ref)
    planner.reset()


class PlannerNode(Node):
    """Odometry + motor speeds + a reference in, motor-speed commands out (see the module docstring)."""

    def __init__(self, **kwargs):
        super().__init__("planner_node", **kwargs)
        from ..planning.mpc import Planner
        from ..planning.reference import Reference

        self.p = p = parameters.declare(self, planner_parameters.planner_records(), CONFIG)
        self.sim_time = bool(self.get_parameter("use_sim_time").value)  # rclpy's own parameter
        import torch
        torch.set_num_threads(int(p["torch_threads"]))
        self.health = Health(self.get_logger(), "lhdyn_ros: planner_node", p["warn_throttle_s"])
        self.cfg = planner_parameters.planner_config(p)
        planner_parameters.check_source(p)
        self.dynamics = dyn = build_dynamics(p)
        self.remote = None
        if p["forecast_source"] == "candidates":  # MPPI's costs from candidate_node; the dynamics for the delay
            warm_up(Planner(dyn, self.cfg), dyn)
            self.remote = RemoteCosts(self, p, self.cfg)
            planner = Planner(dyn, self.cfg, costs=self.remote)
        else:
            planner = Planner(dyn, self.cfg)
            warm_up(planner, dyn)
        self._reference_sent = False
        self.ctl = Controller(dict(p, command_lead_s=command_lead(p)), dyn, planner, self.cfg, self.remote)
        if self.remote is not None:
            self.remote.outgoing = self.ctl.outgoing
        if not np.all(np.isfinite(self.ctl.u_hover)):
            raise LhdynError("the dynamics' hover motor speeds are not finite", f"controller {p['controller']}")
        if p["reference_file"]:
            self.ctl.set_reference_file(Reference.from_csv(p["reference_file"]))
        self.health.values.update({"controller": p["controller"], "dynamics": getattr(dyn, "name", "?"),
                                   "reference": p["reference_file"] or self.resolve_topic_name(p["reference_topic"])})
        self._sources: dict[str, int] = {}
        self._at_odometry = ({}, {})     # (counts, command sources) when the newest odometry was accepted
        self.nonfinite_commands = 0
        self.pub_cmd = self.create_publisher(Float32MultiArray, p["command_topic"], convert.qos(p["qos_depth"]))
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", convert.qos(p["qos_depth"]))
        reliable_in = p["input_reliability"] == "reliable"
        motor_cls = JointState if p["motor_type"] == "sensor_msgs/msg/JointState" else Float32MultiArray
        # before odometry: the executor serves ready subscriptions in creation order, so motor speeds stay fresh
        self._motor_sub = self.create_subscription(motor_cls, p["motor_topic"], self.on_motors,
                                                   convert.qos(p["qos_depth"], reliable_in))
        self._odom_sub = self.create_subscription(Odometry, p["odom_topic"], self.on_odometry,
                                                  convert.qos(p["odom_qos_depth"], reliable_in))
        self.create_subscription(Path, p["reference_topic"], self.on_reference, convert.qos(p["qos_depth"]))
        self.create_timer(1.0 / float(p["command_rate_hz"]), self.on_tick)
        self.create_timer(float(p["diagnostics_period_s"]), self.publish_diagnostics)
        self.get_logger().info(f"planning at {self.ctl.plan_rate_hz:g} Hz with {p['controller']} "
                               f"dynamics ({getattr(dyn, 'name', '?')}), commands at {p['command_rate_hz']:g} Hz "
                               f"on {p['command_topic']}")

    def _now(self) -> float:
        """Arrival and staleness time, s: monotonic, or the node's ROS clock under ``use_sim_time`` (a
        simulator's /clock, which pauses with it)."""
        return self.get_clock().now().nanoseconds * 1e-9 if self.sim_time else time.monotonic()

    def _arrival(self, info) -> float:
        """A message's arrival on :meth:`_now`'s clock: when the middleware received it (its message info's
        ``received_timestamp``), not when this process got the CPU to take it (after a plan, behind a timer
        or another process), so the time since the newest odometry (the commands' time, the delay) counts
        from its real arrival; under ``use_sim_time`` the ROS clock now (the simulator's clock stands while it
        waits)."""
        now = self._now()
        return now if self.sim_time else now - spin.received_age(info)

    def report(self, r) -> None:
        """A :class:`Skip` or :class:`~.forecaster.Note` to the log and /diagnostics (None: nothing)."""
        self.health.report(r)

    def on_motors(self, msg, info, arrival: float | None = None) -> None:
        """(message, message info): rclpy hands the info to a callback of two arguments."""
        self.report(self.ctl.motors(msg, self._arrival(info) if arrival is None else arrival))

    def on_odometry(self, msg: Odometry, info, arrival: float | None = None) -> None:
        self.health.count("odometry")
        now = self._arrival(info) if arrival is None else arrival
        r = self.ctl.odometry(msg, now, self.get_clock().now().nanoseconds)
        for note in ((r,) if isinstance(r, Skip) else r.notes):
            self.report(note)
        if not isinstance(r, Skip):  # the counts as of the newest odometry: the result's, not the silence after
            self._at_odometry = (dict(self.health.counts), dict(self._sources))

    def on_reference(self, msg: Path) -> None:
        r = self.ctl.reference_msg(msg)
        self.report(r)
        if r is None:
            self.health.count("references")
            if self.remote is not None:
                self.remote.set_reference(msg)
                self._reference_sent = True

    def _send_file_reference(self) -> None:
        """forecast_source candidates, a reference file: once its origin is known (the first odometry), the file
        as a Path to candidate_node, and the planner on that same Path (velocities from the poses' differences,
        as candidate_node reads them)."""
        ctl = self.ctl
        if self._reference_sent or ctl.reference is None or ctl.ref_origin is None:
            return
        msg = reference_path(ctl.reference, ctl.ref_origin)
        self.report(ctl.reference_msg(msg))
        ctl.ref_end = None  # a file reference: held at its end, as in process
        self.remote.set_reference(msg)
        self._reference_sent = True

    def _drain(self) -> None:
        """Messages already waiting into the history, so a plan starts from the newest: motor speeds and
        odometry in the order they were received, so each odometry row gets the motor speeds of its time,
        each at its arrival (:meth:`_arrival`)."""
        now = self._now()
        for i, msg, arrival in spin.queued_in_order((self._motor_sub, self._odom_sub), 16, clock=lambda: now):
            (self.on_motors, self.on_odometry)[i](msg, None, now if self.sim_time else arrival)

    def on_tick(self) -> None:
        if self.ctl.inputs.odom_arrival is not None and self.ctl.plan_due(self._now()):
            self._drain()
            if self.remote is not None:
                self._send_file_reference()
            r = self.ctl.replan(self._now(), self.get_clock().now().nanoseconds * 1e-9, clock=self._now)
            if isinstance(r, Skip):
                self.report(r)
            else:
                self.health.count("plans")
                self.health.compute_ms.append(float(r.ms))
                self.health.values.update({"delay_steps": str(self.ctl.delay_steps[-1]),
                                           "latency_ms": f"{1e3 * self.ctl.latency_s[-1]:.1f}"})
                self.health.good("planning")
        if self.ctl.inputs.odom_arrival is not None:  # commands start with the first odometry
            self.publish_command()

    def publish_command(self) -> None:
        c = self.ctl.command(self._now())
        u = np.asarray(c.u, dtype=np.float64)
        if u.shape != (4,) or not np.all(np.isfinite(u)):  # never reached by construction; never published
            self.nonfinite_commands += 1
            self.health.problem("command_nonfinite", "a non-finite command was replaced by hover", ERROR)
            u, c = self.ctl.u_hover, c.__class__(self.ctl.u_hover, "hover")
        self.pub_cmd.publish(Float32MultiArray(data=self.ctl.outgoing(u).astype(np.float32).tolist()))
        self.health.count(f"command.{c.source}")
        self._sources[c.source] = self._sources.get(c.source, 0) + 1

    def publish_diagnostics(self) -> None:
        self.pub_diag.publish(self.health.diagnostics(self.get_clock().now().to_msg()))

    def result(self) -> dict:
        """Plan times, command counts and fallbacks of the run (``result_path``): counts as of the newest
        odometry message (``after_last_odometry``: all of them, the time after it included)."""
        ms = np.asarray(self.ctl.plan_ms, dtype=float)

        def pct(q):
            return float(np.percentile(ms, q)) if len(ms) else None
        counts, sources = self._at_odometry  # up to the newest odometry: not the silence after a flight ended

        def causes(c):
            return {k: v for k, v in c.items()
                    if k not in ("odometry", "plans", "references") and not k.startswith("command.")}
        return {"controller": self.p["controller"], "forecast_source": self.p["forecast_source"],
                "plan_ms_p50": pct(50), "plan_ms_p99": pct(99),
                "plan_ms_max": float(ms.max()) if len(ms) else None, "plans": self.ctl.plans_timed,
                "plans_good": counts.get("plans", 0), "commands": sources,
                "fallback_commands": sources.get("held_plan", 0) + sources.get("hover", 0),
                "fallbacks": causes(counts), "nonfinite_commands": self.nonfinite_commands,
                "after_last_odometry": {"fallbacks": causes(self.health.counts), "commands": dict(self._sources)},
                "control_rate_hz": self.ctl.plan_rate_hz,
                "command_rate_hz": self.p["command_rate_hz"],
                "config": {k: v for k, v in self.p.items() if k.startswith(planner_parameters.MPC_PREFIX)},
                "delay": self.ctl.delay_stats(), "plan_ms": ms.round(3).tolist()}

    def destroy_node(self):
        if self.p.get("result_path"):
            from .. import files
            try:
                files.write_json(self.p["result_path"], self.result(), indent=None)
            except OSError as exc:
                print(f"planner_node: error: result_path {self.p['result_path']}: {exc}", file=sys.stderr)
        if self.remote is not None:
            self.remote.close()
        super().destroy_node()


def _started() -> PlannerNode:
    """The node, at the priority its parameters ask for (logged)."""
    node = PlannerNode()
    node.health.values["priority"] = set_priority(node.p["nice"], node.p["sched_policy"])
    node.get_logger().info(f"priority {node.health.values['priority']}")
    return node


def main(argv=None) -> int:
    args = parameters.with_params_file(sys.argv if argv is None else argv, "planner.yaml")
    return spin.run("planner_node", args, _started)


if __name__ == "__main__":
    sys.exit(main())
