"""planner_node's logic without ROS: odometry, motor speeds and a reference in; motor-speed commands out.

:class:`Controller` keeps the inputs in a :class:`~.forecaster.Forecaster` (the same checks, ring and history
window as predictor_node; it has no engine, only the grid of the planner's dynamics), the reference, and
the last good plan. :meth:`Controller.replan` runs :meth:`lhdyn_ros.planning.mpc.Planner.plan` on the
history ending at the newest odometry; :meth:`Controller.command` is the command for a given time:

1. the newest good plan's control for that time plus ``command_lead_s`` (the motors' lag; control j of a
   plan from odometry time t is held over ``[t + j·dt, t + (j+1)·dt)``), while the plan is at most
   ``plan_hold_s`` old;
2. else the hover motor speeds of the dynamics' vehicle (``Dynamics.u_hover``).

A plan is good when :class:`~lhdyn_ros.planning.mpc.PlanResult` says ok, its controls are finite and within
the motor limits, and it took at most ``plan_timeout_s``. Each plan not made or not good is a :class:`Skip`
(the cause key is the ``count.`` key on /diagnostics): ``no_odom``, ``odom_stale``, ``not_ready``,
``motor_stale``, ``no_reference``, ``reference_stale``, ``plan_failed``, ``plan_nonfinite``,
``plan_timeout``. Every command is checked finite once more (:meth:`command`); times: ``now`` monotonic
arrival time (s), ``t_now`` the node clock in s (for topic references, stamped on it), odometry stamps on
the odometry's clock (:meth:`Controller.odometry_time`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import convert
from .forecaster import Forecaster, Skip

#: the most poses a reference Path may hold
MAX_REFERENCE_POSES = 1_000_000


@dataclass(frozen=True)
class Command:
    """A motor-speed command (4,) rad/s and where it came from: ``plan``, ``held_plan`` (the last good plan
    while the newest plans failed) or ``hover``."""

    u: np.ndarray
    source: str


def path_reference_in(msg) -> tuple:
    """``nav_msgs/msg/Path`` -> ``(times (N,) s, positions (N, 3) m, yaws (N,) rad)`` from its poses' header
    stamps, positions and orientations; :class:`~.convert.BadInput` naming the pose and field otherwise."""
    n = len(msg.poses)
    if n == 0:
        raise convert.BadInput("reference Path has no poses")
    if n > MAX_REFERENCE_POSES:
        raise convert.BadInput(f"reference Path has {n} poses (limit {MAX_REFERENCE_POSES})")
    times, pos, q = np.empty(n), np.empty((n, 3)), np.empty((n, 4))
    for i, ps in enumerate(msg.poses):
        pp, oo = ps.pose.position, ps.pose.orientation
        times[i] = convert.stamp_to_s(ps.header.stamp)
        pos[i] = pp.x, pp.y, pp.z
        q[i] = oo.w, oo.x, oo.y, oo.z
    for what, arr in (("position", pos), ("orientation", q), ("header.stamp", times)):
        bad = ~np.all(np.isfinite(arr.reshape(n, -1)), axis=1)
        if bad.any():
            raise convert.BadInput(f"reference pose {int(np.argmax(bad))}: non-finite {what}")
    norm = np.linalg.norm(q, axis=1)
    if np.any(np.abs(norm - 1.0) > 0.5):
        i = int(np.argmax(np.abs(norm - 1.0)))
        raise convert.BadInput(f"reference pose {i}: orientation quaternion norm {norm[i]:.3g} is far from 1")
    if n > 1 and np.any(np.diff(times) <= 0):
        i = int(np.argmax(np.diff(times) <= 0)) + 1
        raise convert.BadInput(f"reference pose {i}: stamp {times[i]:.6f} s is not after the previous pose's")
    q = q / norm[:, None]
    # yaw of the body x axis in the world frame (z up)
    yaw = np.arctan2(2 * (q[:, 0] * q[:, 3] + q[:, 1] * q[:, 2]), 1 - 2 * (q[:, 2] ** 2 + q[:, 3] ** 2))
    return times, pos, yaw


class Controller:
    """See the module docstring. ``p``: planner_node's parameter values; ``dynamics``: a
    :class:`lhdyn_ros.planning.dynamics.Dynamics`; ``planner``: a :class:`lhdyn_ros.planning.mpc.Planner`
    over it with the :class:`~lhdyn_ros.planning.mpc.PlannerConfig` ``cfg``."""

    def __init__(self, p: dict, dynamics, planner, cfg):
        self.p = p
        self.dynamics, self.planner = dynamics, planner
        steps = int(cfg.horizon)
        # the forecaster reads "horizon" only to keep stamps within builtin_interfaces/Time
        self.inputs = Forecaster(dict(p, horizon=steps, frame_id="", model_path=p.get("model_path", ""),
                                      planned_controls_timeout_s=0.0, max_forecast_rate_hz=1e9),
                                 grid=(dynamics.history, dynamics.dt))
        self.dt = float(dynamics.dt)
        self.lead = float(p["command_lead_s"])
        self.u_hover = np.asarray(dynamics.u_hover, dtype=np.float64).reshape(4)
        self.u_min = np.broadcast_to(np.asarray(dynamics.u_min, dtype=np.float64), (4,))
        self.u_max = np.broadcast_to(np.asarray(dynamics.u_max, dtype=np.float64), (4,))
        self.reference = None        # lhdyn_ros.planning.reference.Reference
        self.ref_origin = None       # node-clock time (s) of the reference's t = 0
        self.ref_end = None          # node-clock time (s) of its last pose (topic references)
        self.plan = None             # (odometry time t s, controls (T, 4)) of the newest good plan
        self.plan_ms: list[float] = []
        self.last_skip: Skip | None = None

    # ---------------------------------------------------------------------------------------- inputs
    def set_reference_file(self, reference) -> None:
        """A reference whose t = 0 is ``reference_start_s`` (0: the first odometry stamp accepted)."""
        self.reference = reference
        start = float(self.p["reference_start_s"])
        self.ref_origin = start if start > 0 else None
        self.ref_end = None

    def reference_msg(self, msg) -> Skip | None:
        """A ``nav_msgs/msg/Path`` reference (replaces the current one), or why it was refused (the current one
        is kept)."""
        from ..planning.reference import Reference
        try:
            times, pos, yaw = path_reference_in(msg)
        except convert.BadInput as exc:
            return Skip("reference_bad", f"{self.p['reference_topic']}: dropped reference: {exc}")
        if len(times) == 1:  # one pose: hold it
            times, pos, yaw = np.r_[times, times + 1.0], np.repeat(pos, 2, 0), np.repeat(yaw, 2)
        self.reference = Reference.from_poses(times - times[0], pos, yaw)
        self.ref_origin, self.ref_end = float(times[0]), float(times[-1])
        return None

    def odometry(self, msg, now: float, clock_ns: int):
        r = self.inputs.odometry(msg, now, clock_ns)
        if not isinstance(r, Skip) and self.ref_origin is None and self.reference is not None:
            self.ref_origin = r.t
        return r

    def motors(self, msg, now: float) -> Skip | None:
        return self.inputs.motors(msg, now)

    # -------------------------------------------------------------------------------------- planning
    def replan(self, now: float, t_now: float):
        """Plan from the newest odometry: the :class:`~lhdyn_ros.planning.mpc.PlanResult` if it is good (it
        becomes the plan commands come from), else the :class:`Skip` saying why not."""
        r = self._replan(now, t_now)
        self.last_skip = r if isinstance(r, Skip) else None
        return r

    def _replan(self, now: float, t_now: float):
        fc = self.inputs
        if fc.odom_arrival is None:
            return Skip("no_odom", f"{self.p['odom_topic']}: no odometry received yet")
        if now - fc.odom_arrival > self.p["odom_stale_s"]:
            return Skip("odom_stale", f"{self.p['odom_topic']}: no odometry for more than {self.p['odom_stale_s']} s")
        if self.reference is None:
            return Skip("no_reference", f"no reference yet (reference_file or {self.p['reference_topic']})")
        timeout = float(self.p["reference_timeout_s"])
        if timeout > 0 and self.ref_end is not None and t_now - self.ref_end > timeout:
            return Skip("reference_stale", f"{self.p['reference_topic']}: the reference ended "
                        f"{t_now - self.ref_end:.2f} s ago (reference_timeout_s {timeout} s)")
        t = fc.ring.newest_t
        rows = fc.history_rows(t, now)
        if isinstance(rows, Skip):
            return Skip(rows.key, rows.text.replace("no forecast", "no plan"), rows.error)
        res = self.planner.plan(rows, t - self.ref_origin, self.reference)
        self.plan_ms.append(float(res.ms))
        u = np.asarray(res.controls, dtype=np.float64)
        if not res.ok:
            return Skip("plan_failed", f"no plan: {res.reason}", error=True)
        if u.ndim != 2 or u.shape[1] != 4 or not np.all(np.isfinite(u)):
            return Skip("plan_nonfinite", "no plan: the planner's controls are not finite", error=True)
        if np.any(u < self.u_min - 1e-6) or np.any(u > self.u_max + 1e-6):
            return Skip("plan_nonfinite", "no plan: the planner's controls are outside the motor limits", error=True)
        if res.ms > 1e3 * float(self.p["plan_timeout_s"]):
            return Skip("plan_timeout", f"plan discarded: it took {res.ms:.1f} ms (plan_timeout_s "
                        f"{self.p['plan_timeout_s']} s)")
        self.plan = (t, u)
        return res

    def odometry_time(self, now: float) -> float | None:
        """The time now on the odometry's clock (s): the newest accepted stamp plus the (monotonic) time since
        it arrived; None before the first. Commands are indexed on it, so an odometry source whose clock is
        not the node's (or a simulator that pauses) gets the plan's controls for its own time."""
        fc = self.inputs
        return None if fc.odom_arrival is None else fc.ring.newest_t + (now - fc.odom_arrival)

    def command(self, now: float) -> Command:
        """The command for monotonic time ``now`` (s) (:meth:`odometry_time`): see the module docstring.
        Always finite."""
        t_now = self.odometry_time(now)
        if self.plan is not None and t_now is not None:
            t, u = self.plan
            # the control the motors should reach command_lead_s from now (< 0: odometry ahead of the node clock)
            j = max(0, int(math.floor((t_now + self.lead - t) / self.dt + 1e-9)))
            if t_now - t <= float(self.p["plan_hold_s"]) and j < len(u) and np.all(np.isfinite(u[j])):
                return Command(u[j], "plan" if self.last_skip is None else "held_plan")
        return Command(self.u_hover, "hover")
