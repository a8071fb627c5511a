"""sim_node: the RotorPy plant (:class:`lhdyn_ros.planning.plant.Plant`) as a ROS 2 node, in real time.

The plant integrates at 400 Hz (RK4, drag, motor lag, wind) and is advanced to the wall clock on every
odometry tick, in whole 2.5 ms steps: each command acts from the step in which the middleware received it,
the commands of a tick taken in their arrival order at the tick. All of the plant's work is done then, just
before the measurement, never in between, where it would take the CPU from the nodes that are answering the
last measurement (a vehicle's physics costs its computer nothing). When
the process is starved of CPU and the plant would run more than ``max_catchup_s`` past its last odometry
message, it pauses instead of integrating the lost time in one go on a stale command (counted: ``pauses``,
``paused_s``; its stamps then lag the ROS clock by that much, which the planner's odometry-clock commands
allow for), so the odometry stamps never jump by more than that (the nodes' ``max_gap_s``). It publishes,
``odom_rate_hz`` (100) times a second, the noisy measurement of :meth:`Plant.measure`:

- ``/motor_speeds`` ``std_msgs/msg/Float32MultiArray``: the 4 measured rotor speeds, rad/s (first, so a
  subscriber that holds the motor speeds at each odometry message has this tick's);
- ``/odom`` ``nav_msgs/msg/Odometry``: header stamp = the plant time (``t0`` + plant t, ROS time of the
  start), frame ``world`` -> ``base_link``, pose in the world frame, twist in the body frame (REP 105), as
  the simulated bags have it.

It subscribes ``/motor_commands`` (4 motor speeds, rad/s): a command with a non-finite value or the wrong
size is refused and counted (the previous one is held); before the first command the plant gets its
vehicle's hover speeds. For the first ``warmup_s`` RotorPy's SE(3) controller flies it from the
measurements instead (as lockstep ``lhdyn fly`` does, to fill the planner's history); commands arriving
meanwhile are held for afterwards. At ``seconds`` of plant time, when the plant diverges or the position
error passes ``max_error_m`` (or on SIGINT) it writes ``result_path`` (JSON, atomically: the keys of
lockstep ``lhdyn fly``, :meth:`SimNode.result`) and exits. ``wait_subscribers``: the clock starts once the
odometry has that many subscribers and the command topic a publisher, so the nodes that fly it see the
flight from t = 0.

``clock: lockstep`` (tests): the plant advances one odometry period per tick once a command has arrived
since the last odometry message (at most ``wait_command_s`` of waiting; at most real-time speed), and
``/clock`` (``rosgraph_msgs/msg/Clock``) is the plant time, so a planner with ``use_sim_time`` waits for
the plant and the plant for the planner: the flight does not depend on the machine's load.
"""
from __future__ import annotations

import collections
import sys
import time

import numpy as np
import rclpy
import rclpy.executors
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float32MultiArray

from .. import quaternion as quat
from .. import state
from ..errors import LhdynError
from . import convert, parameters, spin
from .planner_parameters import SIM_PARAMETERS
from .priority import set_priority

#: the plant's integration step, s (400 Hz)
PHYSICS_DT = 1.0 / 400.0
#: commands kept between two ticks at most (the oldest go first; 100 Hz commands need 1 or 2)
PENDING_COMMANDS = 256


def odometry_of_row(row: np.ndarray, stamp_ns: int, frame_id: str, child_frame_id: str,
                    msg: Odometry | None = None) -> Odometry:
    """``nav_msgs/msg/Odometry`` of a state row (p world, v world, q (w,x,y,z) body->world, ω body): the twist
    in the body frame (REP 105)."""
    m = Odometry() if msg is None else msg
    m.header.stamp = convert.ns_to_stamp(stamp_ns)
    m.header.frame_id, m.child_frame_id = frame_id, child_frame_id
    q = row[state.Q]
    v_body = quat.rotate_inverse(q, row[state.V])
    pp, oo = m.pose.pose.position, m.pose.pose.orientation
    pp.x, pp.y, pp.z = (float(x) for x in row[state.P])
    oo.w, oo.x, oo.y, oo.z = (float(x) for x in q)
    tl, ta = m.twist.twist.linear, m.twist.twist.angular
    tl.x, tl.y, tl.z = (float(x) for x in v_body)
    ta.x, ta.y, ta.z = (float(x) for x in row[state.W])
    return m


class SimNode(Node):
    """The plant in real time (see the module docstring)."""

    def __init__(self, **kwargs):
        super().__init__("sim_node", **kwargs)
        from rotorpy.controllers.quadrotor_control import SE3Control

        from ..planning.plant import Plant
        from ..planning.reference import Reference

        self.p = p = parameters.declare(self, SIM_PARAMETERS, "the sim_node parameters")
        try:
            self.reference = (Reference.parse(p["reference"], seed=p["reference_seed"], seconds=p["seconds"])
                              if p["reference"] else None)
        except ValueError as exc:
            raise LhdynError(str(exc), "parameter reference") from None
        self.plant = Plant(vehicle=p["vehicle"], wind=p["wind"], noise_scale=p["noise_scale"], seed=p["seed"],
                           reference=self.reference)
        self.se3 = SE3Control(self.plant.params)
        self.hover = np.full(4, float(self.plant.u_hover))
        self.cmd = self.hover.copy()     # the command held now
        self.topic_cmd = None            # the newest accepted command from the topic
        self.cmd_arrival = None          # wall time (perf_counter) of the last accepted command
        self._pending = collections.deque(maxlen=PENDING_COMMANDS)  # (arrival, command) since the last tick
        self.p_start = self.plant.truth()[state.P].copy()
        self.counts = {"commands": 0, "commands_bad": 0, "command_stale_steps": 0, "late_ticks": 0, "pauses": 0,
                       "command_waits_timed_out": 0}
        self.paused_s = 0.0              # wall time the plant stood still because the process was starved
        self.max_command_gap_s = 0.0
        self.max_lag_s = 0.0
        self.command_late_s = []         # plant time by which each command (after the warm-up) acted late
        self.log = {k: [] for k in ("t", "p", "p_ref", "cmd", "wind")}  # per tick (lhdyn_ros.planning.fly's)
        self.n_warm = 0                  # ticks in the warm-up
        self.sent = []                   # (stamp_ns, perf_counter at publish) of every odometry message
        self.t0_ns = None                # ROS time of plant t = 0
        self.wall0 = None                # perf_counter of plant t = 0
        self.steps = 0                   # physics steps done
        self._published_steps = 0        # steps done at the last odometry message
        self.done = False
        self.crash_reason = ""
        self._odom = Odometry()
        self.pub_motor = self.create_publisher(Float32MultiArray, p["motor_topic"], convert.qos(p["qos_depth"]))
        self.pub_odom = self.create_publisher(Odometry, p["odom_topic"], convert.qos(p["qos_depth"]))
        self.lockstep = p["clock"] == "lockstep"
        self.pub_clock = self.create_publisher(Clock, "/clock", convert.qos(1)) if self.lockstep else None
        self._fresh_command = False      # a command arrived since the last odometry message
        self._cmd_sub = self.create_subscription(Float32MultiArray, p["command_topic"], self.on_command,
                                                 convert.qos(p["qos_depth"]))
        self._wait_start = time.monotonic()
        self.timer = self.create_timer(1.0 / p["odom_rate_hz"], self.on_tick)
        self.priority = set_priority(p["nice"], p["sched_policy"])
        self.get_logger().info(f"plant {p['vehicle']} wind {p['wind']} noise x{p['noise_scale']}, reference "
                               f"{p['reference'] or 'hover'}, "
                               f"{p['seconds']} s; odometry {p['odom_rate_hz']:g} Hz on {p['odom_topic']}, "
                               f"commands from {p['command_topic']}; priority {self.priority}")

    def _started(self) -> bool:
        if self.wall0 is not None:
            return True
        need = int(self.p["wait_subscribers"])
        commanded = self.p["warmup_s"] < self.p["seconds"]  # else SE(3) flies it all: no commander to wait for
        if need and (self.pub_odom.get_subscription_count() < need or
                     (commanded and self.count_publishers(self.p["command_topic"]) < 1)):
            if time.monotonic() - self._wait_start > self.p["start_timeout_s"]:
                raise LhdynError(f"{self.pub_odom.get_subscription_count()} odometry subscribers and "
                                 f"{self.count_publishers(self.p['command_topic'])} command publishers after "
                                 f"{self.p['start_timeout_s']} s", "sim_node",
                                 hint="start the nodes that fly it, or lower wait_subscribers")
            return False
        self.wall0 = time.perf_counter()
        self.t0_ns = self.get_clock().now().nanoseconds
        self.get_logger().info("flight started")
        return True

    def advance(self, until: float | None = None) -> None:
        """Integrate the plant to the wall clock (or to perf_counter time ``until``, if earlier), in whole
        physics steps, with the held command."""
        now = time.perf_counter()
        upto = now if until is None else min(until, now)
        target = int((upto - self.wall0) / PHYSICS_DT)
        # never more than max_catchup_s past the last odometry published (ticks and commands both advance it)
        behind = target - self._published_steps - int(round(self.p["max_catchup_s"] / PHYSICS_DT))
        if behind > 0:  # starved of CPU: the world pauses rather than leaps (counted)
            self.wall0 += behind * PHYSICS_DT
            self.paused_s += behind * PHYSICS_DT
            self.counts["pauses"] += 1
            target -= behind
        target = min(target, int(round(self.p["seconds"] / PHYSICS_DT)))
        n = target - self.steps
        if n <= 0:
            return
        if self.cmd_arrival is not None and upto - self.cmd_arrival > self.p["command_timeout_s"]:
            self.counts["command_stale_steps"] += n
        self.plant.step(self.cmd, n * PHYSICS_DT)
        self.steps = target

    def on_command(self, msg: Float32MultiArray, info: dict | None = None) -> None:
        """A command, to act from the time the middleware received it (``info['received_timestamp']``, system
        clock ns), not from when this process got the CPU to take it: kept for the next tick
        (:meth:`_apply_commands`), or applied at once before the flight starts and in lockstep."""
        try:
            u = convert.motors_in(msg)
        except convert.BadInput as exc:
            self.counts["commands_bad"] += 1
            self.get_logger().warning(f"{self.p['command_topic']}: refused command: {exc}",
                                      throttle_duration_sec=2.0)
            return
        now = time.perf_counter() - min(spin.received_age(info), 1.0)  # the arrival on perf_counter's clock
        self._fresh_command = True
        self.counts["commands"] += 1
        if self.wall0 is not None and not self.done and not self.lockstep:
            self._pending.append((now, u))
        else:
            self._command(now, u)

    def _command(self, arrival: float, u: np.ndarray) -> None:
        """``u`` is the topic's command from ``arrival`` (perf_counter s) on; the held one unless warming up."""
        if self.cmd_arrival is not None:
            self.max_command_gap_s = max(self.max_command_gap_s, arrival - self.cmd_arrival)
        self.topic_cmd, self.cmd_arrival = u, arrival
        if not self._warming_up():
            self.cmd = u

    def _apply_commands(self) -> None:
        """The commands received since the last tick, in their arrival order: the plant integrated to each
        one's arrival with the one before it. One taken after the plant already passed its arrival acts from
        then (its lateness in plant time is kept: ``command_late_ms``)."""
        pending = sorted(self._pending, key=lambda a: a[0])
        self._pending.clear()
        for arrival, u in pending:
            self.advance(until=arrival)
            if not self._warming_up():
                self.command_late_s.append(max(0.0, self.steps * PHYSICS_DT - (arrival - self.wall0)))
            self._command(arrival, u)

    def _step_lockstep(self) -> bool:
        """``clock: lockstep``: one odometry period of plant time once a command arrived after the last
        odometry message (or ``wait_command_s`` passed; during the warm-up at once); whether it stepped."""
        waited = time.perf_counter() - (self.sent[-1][1] if self.sent else self.wall0)
        if self.sent and not self._warming_up() and not self._fresh_command:
            if waited < self.p["wait_command_s"]:
                return False
            self.counts["command_waits_timed_out"] += 1
        n = int(round(1.0 / (self.p["odom_rate_hz"] * PHYSICS_DT)))
        n = min(n, int(round(self.p["seconds"] / PHYSICS_DT)) - self.steps)
        if n > 0:
            self.plant.step(self.cmd, n * PHYSICS_DT)
            self.steps += n
        return True

    def _warming_up(self) -> bool:
        return self.steps * PHYSICS_DT < self.p["warmup_s"] - 1e-9

    def _take_commands(self) -> None:
        """The commands already waiting, each from its arrival (:meth:`on_command`), before the tick advances
        the plant to now (the executor would hand them over after it)."""
        sub = self._cmd_sub
        for _ in range(int(self.p["qos_depth"])):
            try:
                with sub.handle:
                    taken = sub.handle.take_message(sub.msg_type, sub.raw)
            except Exception:  # noqa: BLE001 - rclpy's internals changed or the node is closing: the executor takes them
                return
            if taken is None:
                return
            self.on_command(*taken)

    def on_tick(self) -> None:
        if self.done or not self._started():
            return
        if not self.lockstep:
            self._take_commands()
            self._apply_commands()
        if self.lockstep:
            if not self._step_lockstep():
                return
        else:
            lag = time.perf_counter() - self.wall0 - self.steps * PHYSICS_DT
            self.advance()
            self.max_lag_s = max(self.max_lag_s, lag)
            if lag > 2.0 / self.p["odom_rate_hz"]:
                self.counts["late_ticks"] += 1
        t = self.steps * PHYSICS_DT
        row = self.plant.measure()
        if self._warming_up():  # SE(3) on this measurement until the next tick
            flat = self.reference.flat(t) if self.reference is not None else self._hold
            self.cmd = np.asarray(self.se3.update(t, self.plant.rotorpy_state(row), flat)["cmd_motor_speeds"],
                                  dtype=np.float64)
        elif self.topic_cmd is not None:
            self.cmd = self.topic_cmd
        stamp_ns = self.t0_ns + int(round(t * 1e9))
        self.pub_motor.publish(convert.multiarray_out(row[state.U], ["motor"]))
        msg = odometry_of_row(row, stamp_ns, self.p["frame_id"], self.p["child_frame_id"], self._odom)
        self.sent.append((stamp_ns, time.perf_counter()))  # before publishing: a subscriber may run first
        self.pub_odom.publish(msg)
        self._published_steps = self.steps
        if self.pub_clock is not None:  # last: a node on this clock acts once this tick's messages are in
            self.pub_clock.publish(Clock(clock=convert.ns_to_stamp(stamp_ns)))
        self._fresh_command = False
        truth, log = self.plant.truth(), self.log
        log["t"].append(t)
        log["p"].append(truth[state.P].copy())
        log["p_ref"].append(self._reference_at(t))
        log["cmd"].append(self.cmd.copy())
        log["wind"].append(self.plant.wind_velocity())
        self.n_warm += self._warming_up()
        err = float(np.linalg.norm(log["p"][-1] - log["p_ref"][-1]))
        if not self._warming_up() and not err <= self.p["max_error_m"]:
            self.crash_reason = f"position error {err:.1f} m > {self.p['max_error_m']:g} m"
        elif self.plant.crashed:
            self.crash_reason = "the plant diverged"
        if self.crash_reason or t >= self.p["seconds"] - 1e-9:
            self.done = True
            self.get_logger().info(f"flight ended at {t:.2f} s" + (f" ({self.crash_reason})" if self.crash_reason
                                                                   else ""))

    @property
    def _hold(self) -> dict:
        """Flat outputs of hovering at the start (no reference)."""
        z = np.zeros(3)
        return {"x": self.p_start, "x_dot": z, "x_ddot": z, "x_dddot": z, "x_ddddot": z, "yaw": 0.0, "yaw_dot": 0.0,
                "yaw_ddot": 0.0}

    def _reference_at(self, t: float) -> np.ndarray:
        if self.reference is None:
            return self.p_start
        return self.reference.sample(np.array([t]))[0][0]

    def result(self) -> dict:
        """:func:`lhdyn_ros.planning.fly.summarize` of the ticks (errors, effort, the flown path; the plan
        times are the planner's) plus the real-time counts and every odometry message's send time."""
        from ..planning.fly import summarize

        p = self.p
        sent = np.array(self.sent, dtype=float).reshape(-1, 2)
        meta = {"reference": p["reference"] or "hover", "vehicle": p["vehicle"], "wind": p["wind"],
                "noise": p["noise_scale"], "seed": p["seed"], "seconds": p["seconds"], "warmup_s": p["warmup_s"]}
        out = summarize(self.log, self.n_warm, self.plant, [], 0, {}, bool(self.crash_reason), self.crash_reason,
                        meta)
        out.update({"sim_seconds": self.steps * PHYSICS_DT, "t0_ns": self.t0_ns, "counts": dict(self.counts),
                    "paused_s": self.paused_s,
                    "commands_bad": self.counts["commands_bad"], "max_command_gap_s": self.max_command_gap_s,
                    "max_lag_s": self.max_lag_s, "hover_speed_rad_s": float(self.hover[0]), "priority": self.priority,
                    "cmd": np.round(np.array(self.log["cmd"]).reshape(-1, 4), 2).tolist(),
                    "command_late_ms": _percentiles(1e3 * np.asarray(self.command_late_s, dtype=float)),
                    "odom_sent_stamp_ns": [s for s, _ in self.sent], "odom_sent_perf_s": sent[:, 1].tolist()})
        return out

    def write_result(self) -> None:
        if self.p["result_path"] and self.log["t"]:  # nothing flown (it never started): no result
            from .. import files
            files.write_json(self.p["result_path"], self.result(), indent=None)


def _percentiles(a: np.ndarray) -> dict:
    return {"n": int(len(a)), "p50": float(np.percentile(a, 50)) if len(a) else None,
            "p99": float(np.percentile(a, 99)) if len(a) else None, "max": float(a.max()) if len(a) else None}


def _until_done(node: SimNode) -> None:
    while rclpy.ok() and not node.done:
        rclpy.spin_once(node, timeout_sec=0.1)


def _write_result(node: SimNode) -> int:
    try:
        node.write_result()
    except OSError as exc:
        print(f"sim_node: error: result_path {node.p['result_path']}: {exc}", file=sys.stderr)
        return 2
    return 0


def main(argv=None) -> int:
    return spin.run("sim_node", sys.argv if argv is None else argv, SimNode, _until_done, _write_result)


if __name__ == "__main__":
    sys.exit(main())
