"""planner_node's logic without ROS: odometry, motor speeds and a reference in; motor-speed commands out.

:class:`Controller` keeps the inputs in a :class:`~.forecaster.Forecaster` (the same checks, ring and history
window as predictor_node; it has no engine, only the grid of the planner's dynamics), the reference, and
the last good plan. :meth:`Controller.replan` runs :meth:`lhdyn_ros.planning.mpc.Planner.plan` on the
history ending at the newest odometry t, rolled forward over the expected delay until the plan's commands
act (:mod:`lhdyn_ros.planning.delay`, ``plan_delay_s``): k whole steps under the controls already queued,
so the plan's time base is ``t + k·dt``; :meth:`Controller.command` is the command for a given time:

1. the newest good plan's control for that time plus ``command_lead_s`` (the motors' lag; control j of a
   plan with time base t' is held over ``[t' + j·dt, t' + (j+1)·dt)``), while the plan is at most
   ``plan_hold_s`` old;
2. else the hover motor speeds of the dynamics' vehicle (``Dynamics.u_hover``).

The delay (``plan_delay_s`` -1, measured): the newest odometry's age when planning starts plus the median
of the last :data:`DELAY_WINDOW` planning times, both on the node's clock (under ``use_sim_time`` the
simulator's, which stands while a lockstep plant waits); 0: off; > 0: that fixed delay; at most
``plan_hold_s``. Delays and times since the newest odometry are scaled by :meth:`Controller.clock_rate`,
the odometry clock's measured rate (a simulator starved of CPU runs slower than the node's clock). Each
good plan's odometry -> plan-ready delay and, once the odometry of its time base
arrived, the position error of the predicted start against it (and of the uncompensated start) are kept
for :meth:`Controller.delay_stats`.

With ``forecast_source`` candidates the planner's MPPI takes its costs from ``remote`` (planner_node's round
trip to candidate_node), told the odometry stamp t and the queued controls of each plan first (``begin``), so
that candidate_node makes the same start; a :class:`~lhdyn_ros.planning.mpc.CostsUnavailable` (no answer in
time) is a ``plan_timeout``.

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
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from .. import quaternion as quat
from .. import state
from ..planning import delay
from ..planning.mpc import CostsUnavailable
from . import convert
from .forecaster import Forecaster, Skip
from .history import NotReady

#: the most poses a reference Path may hold
MAX_REFERENCE_POSES = 1_000_000
#: planning times whose median is the expected planning time of the measured delay
DELAY_WINDOW = 20
#: delay figures kept for the statistics (the newest)
STATS_KEPT = 100_000
#: the slowest odometry clock rate taken (against the node's clock)
MIN_CLOCK_RATE = 0.1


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
    return times, pos, quat.yaw(q)


def path_reference(msg) -> tuple:
    """``nav_msgs/msg/Path`` -> ``(Reference, t_first, t_last)``: the reference whose t = 0 is the first pose's
    stamp ``t_first`` (s, the stamps' clock) and ``t_last`` its last pose's (one pose: held, a second pose
    1 s later); :class:`~.convert.BadInput` as :func:`path_reference_in`."""
    from ..planning.reference import Reference
    times, pos, yaw = path_reference_in(msg)
    if len(times) == 1:  # one pose: hold it
        times, pos, yaw = np.r_[times, times + 1.0], np.repeat(pos, 2, 0), np.repeat(yaw, 2)
    return Reference.from_poses(times - times[0], pos, yaw), float(times[0]), float(times[-1])


class Controller:
    """See the module docstring. ``p``: planner_node's parameter values; ``dynamics``: a
    :class:`lhdyn_ros.planning.dynamics.Dynamics`; ``planner``: a :class:`lhdyn_ros.planning.mpc.Planner`
    over it with the :class:`~lhdyn_ros.planning.mpc.PlannerConfig` ``cfg``."""

    def __init__(self, p: dict, dynamics, planner, cfg, remote=None):
        self.p = p
        self.dynamics, self.planner = dynamics, planner
        self.remote = remote         # the planner's costs object of forecast_source candidates (its begin(t, queued))
        steps = int(cfg.horizon)
        # the forecaster reads "horizon" only to keep stamps within builtin_interfaces/Time
        self.inputs = Forecaster(dict(p, horizon=steps, frame_id="", model_path=p.get("model_path", ""),
                                      planned_controls_timeout_s=0.0, max_forecast_rate_hz=1e9),
                                 grid=(dynamics.history, dynamics.dt))
        #: the rows' motor units: a command-trained model's thrust curve takes incoming commands to its rows
        #: (its motor_units checked by planner_node.build_dynamics), and :meth:`outgoing` takes plans back
        self.motor_input = getattr(dynamics, "motors", None)
        if self.motor_input is not None and self.motor_input.is_command:
            self.inputs.motor_units = self.motor_input
        self.dt = float(dynamics.dt)
        self.lead = float(p["command_lead_s"])
        self.u_hover = np.asarray(dynamics.u_hover, dtype=np.float64).reshape(4)
        self.u_min = np.broadcast_to(np.asarray(dynamics.u_min, dtype=np.float64), (4,))
        self.u_max = np.broadcast_to(np.asarray(dynamics.u_max, dtype=np.float64), (4,))
        self.reference = None        # lhdyn_ros.planning.reference.Reference
        self.ref_origin = None       # node-clock time (s) of the reference's t = 0
        self.ref_end = None          # node-clock time (s) of its last pose (topic references)
        self.plan = None             # (time base t' s on the odometry clock, controls (T, 4)) of the newest good plan
        self.plan_ms = deque(maxlen=STATS_KEPT)     # planning times, ms (good and bad plans)
        self.plans_timed = 0         # plans timed in all (plan_ms keeps the newest STATS_KEPT)
        self.last_skip: Skip | None = None
        self.delay_s = float(p["plan_delay_s"])
        self.max_delay_steps = int(math.floor(float(p["plan_hold_s"]) / self.dt + 1e-9))
        self.plan_s = deque(maxlen=DELAY_WINDOW)        # node-clock planning times, s
        self.latency_s = deque(maxlen=STATS_KEPT)      # odometry stamp -> plan ready, s (good plans)
        self.delay_steps = deque(maxlen=STATS_KEPT)    # k of each good plan
        self.rates = deque(maxlen=STATS_KEPT)          # the odometry clock rate at each good plan
        self.start_error_m = deque(maxlen=STATS_KEPT)  # (predicted, uncompensated) start against the odometry
        self._checks = deque(maxlen=32)  # (t', predicted p (3,), uncompensated p (3,)) awaiting the odometry of t'
        self.delay_nonfinite = 0     # forecasts over the delay that were not finite (planned from t instead)
        self.rate_window = float(p["odom_rate_window_s"])
        #: the plan period (s): whole command periods, ``control_rate_hz`` rounded to them; the plan rate, Hz
        self.command_period = 1.0 / float(p["command_rate_hz"])
        per_plan = max(1, int(round(float(p["command_rate_hz"]) / float(p["control_rate_hz"]))))
        self.plan_period = per_plan * self.command_period
        self.plan_rate_hz = float(p["command_rate_hz"]) / per_plan
        self._plan_started = None   # node-clock time (s) the last plan was started
        self._arrivals = deque(maxlen=256)  # (arrival now, stamp t) of the accepted odometry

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
        try:
            self.reference, self.ref_origin, self.ref_end = path_reference(msg)
        except convert.BadInput as exc:
            return Skip("reference_bad", f"{self.p['reference_topic']}: dropped reference: {exc}")
        return None

    def odometry(self, msg, now: float, clock_ns: int):
        r = self.inputs.odometry(msg, now, clock_ns)
        if not isinstance(r, Skip):
            if self._arrivals and r.t < self._arrivals[-1][1]:  # the history restarted: so does the rate
                self._arrivals.clear()
            self._arrivals.append((now, r.t))
            if self.ref_origin is None and self.reference is not None:
                self.ref_origin = r.t
        return r

    def clock_rate(self) -> float:
        """The odometry clock's rate against the node's (``now``) over the last ``odom_rate_window_s``: 1 for a
        vehicle, below 1 for a simulator that runs slower than real time (starved of CPU, it pauses); between
        :data:`MIN_CLOCK_RATE` and 1; 1 with too little odometry or a window of 0."""
        a = self._arrivals
        if self.rate_window <= 0 or len(a) < 5:
            return 1.0
        now, t = a[-1]
        i = next((j for j in range(len(a) - 1, -1, -1) if now - a[j][0] >= self.rate_window), 0)
        span = now - a[i][0]
        if span < 0.5 * self.rate_window:
            return 1.0
        return float(min(1.0, max(MIN_CLOCK_RATE, (t - a[i][1]) / span)))

    def motors(self, msg, now: float) -> Skip | None:
        return self.inputs.motors(msg, now)

    # -------------------------------------------------------------------------------------- planning
    def plan_due(self, now: float) -> bool:
        """Whether a plan is due at ``now`` (s, the node's clock) on the command timer's tick: ``plan_period``
        after the last one started (less half a command period, the ticks' jitter); if so, ``now`` is the new
        plan's start. By time, not by counting ticks: a plan longer than a command period covers ticks that
        the timer then skips, so every n-th tick would stretch the plan interval by them (17 ms plans at 50 Hz
        on 100 Hz ticks: one every 30 ms), and MPPI, which converges from plan to plan, falls behind."""
        if self._plan_started is not None and now < self._plan_started + self.plan_period - 0.5 * self.command_period:
            return False
        self._plan_started = now
        return True

    def replan(self, now: float, t_now: float, clock=None):
        """Plan from the newest odometry: the :class:`~lhdyn_ros.planning.mpc.PlanResult` if it is good (it
        becomes the plan commands come from), else the :class:`Skip` saying why not. ``clock``: the node
        clock (the ``now`` kind of time) read when the plan is done; None: ``now`` plus the planning time."""
        r = self._replan(now, t_now, clock)
        self.last_skip = r if isinstance(r, Skip) else None
        return r

    def expected_delay(self, now: float) -> float:
        """The delay (s) from the newest odometry stamp to a plan started at ``now`` acting (module doc)."""
        if self.delay_s >= 0:
            return self.delay_s
        age = max(0.0, now - self.inputs.odom_arrival)
        return self.clock_rate() * (age + (float(np.median(self.plan_s)) if self.plan_s else 0.0))

    def _check_start(self) -> None:
        """The predicted start of the last plan against the odometry of its time, once that has arrived."""
        fc = self.inputs
        while self._checks and fc.ring.newest_t is not None and fc.ring.newest_t >= self._checks[0][0] - 1e-9:
            t1, p_pred, p_stale = self._checks.popleft()
            try:
                p = fc.ring.window(t1, 2, self.dt, float(self.p["max_gap_s"]))[-1, state.P]
            except NotReady:  # the ring moved on (a gap, a reset): no figure
                continue
            self.start_error_m.append((float(np.linalg.norm(p_pred - p)), float(np.linalg.norm(p_stale - p))))

    def _replan(self, now: float, t_now: float, clock):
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
        self._check_start()
        k = delay.steps_ahead(self.expected_delay(now), self.dt, self.max_delay_steps)
        start, queued = rows, None
        if k > 0:  # the rotor speeds over the delay: the commands already sent (they act command_lead_s later)
            queued = delay.queued_controls(self.plan, t + self.dt * np.arange(k + 1), self.dt,
                                           float(self.p["plan_hold_s"]) + self.lead, self.u_hover)
            start = delay.predict_history(self.dynamics.rollout, rows, queued)
            if not np.all(np.isfinite(start)):  # the planner would refuse it: plan from the measured state
                self.delay_nonfinite += 1
                k, start, queued = 0, rows, None
        t_base = t + k * self.dt
        if self.remote is not None:  # candidate_node makes the same start: the window at t, then the queued steps
            self.remote.begin(t, queued)
        t0 = time.perf_counter()
        try:
            res, unavailable = self.planner.plan(start, t_base - self.ref_origin, self.reference), None
        except CostsUnavailable as exc:  # no costs answer within the budget: as a plan that took too long
            res, unavailable = None, exc
        ms = float(res.ms) if res is not None else 1e3 * (time.perf_counter() - t0)
        done = clock() if clock is not None else now + 1e-3 * ms
        self.plan_s.append(max(0.0, done - now))
        self.plan_ms.append(ms)
        self.plans_timed += 1
        if unavailable is not None:
            return Skip("plan_timeout", f"plan discarded: {unavailable}")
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
        self.plan = (t_base, u)
        self.latency_s.append(max(0.0, done - fc.odom_arrival))
        self.delay_steps.append(k)
        self.rates.append(self.clock_rate())
        if k > 0:
            self._checks.append((t_base, start[-1, state.P].copy(), rows[-1, state.P].copy()))
        return res

    def delay_stats(self) -> dict:
        """Latency figures of the good plans: odometry stamp -> plan ready (ms, p50 / p99 / max, on the
        node's clock), the steps k planned ahead (mean, max), the odometry clock rate (mean, min), and the
        position error (m, p50 / p99) of the predicted start and of the uncompensated one (the state at t)
        against the odometry of the plan's time base."""
        def pct(a, q):
            return float(np.percentile(a, q)) if len(a) else None
        lat = 1e3 * np.asarray(self.latency_s, dtype=float)
        steps = np.asarray(self.delay_steps, dtype=float)
        err = np.asarray(self.start_error_m, dtype=float).reshape(-1, 2)
        return {"plan_delay_s": self.delay_s, "latency_ms_p50": pct(lat, 50), "latency_ms_p99": pct(lat, 99),
                "latency_ms_max": float(lat.max()) if len(lat) else None,
                "delay_steps_mean": float(steps.mean()) if len(steps) else None,
                "delay_steps_max": int(steps.max()) if len(steps) else None,
                "start_error_m_p50": pct(err[:, 0], 50), "start_error_m_p99": pct(err[:, 0], 99),
                "uncompensated_error_m_p50": pct(err[:, 1], 50), "uncompensated_error_m_p99": pct(err[:, 1], 99),
                "start_checks": int(len(err)), "delay_nonfinite": self.delay_nonfinite,
                "clock_rate_mean": float(np.mean(self.rates)) if self.rates else None,
                "clock_rate_min": float(np.min(self.rates)) if self.rates else None}

    def odometry_time(self, now: float) -> float | None:
        """The time now on the odometry's clock (s): the newest accepted stamp plus the (monotonic) time since
        it arrived times :meth:`clock_rate`; None before the first. Commands are indexed on it, so an odometry
        source whose clock is not the node's (or a simulator that pauses) gets the plan's controls for its own
        time."""
        fc = self.inputs
        return None if fc.odom_arrival is None else fc.ring.newest_t + self.clock_rate() * (now - fc.odom_arrival)

    def outgoing(self, u) -> np.ndarray:
        """A command (4,) in row units as published: rad/s, or a command-trained model's units."""
        u = np.asarray(u, dtype=np.float64)
        mi = self.motor_input
        return mi.from_rows(u) if mi is not None and mi.is_command else u

    def command(self, now: float) -> Command:
        """The command for monotonic time ``now`` (s) (:meth:`odometry_time`): see the module docstring.
        Always finite."""
        t_now = self.odometry_time(now)
        if t_now is not None:
            # the control the motors should reach command_lead_s from now (before the plan's time base: its
            # first), while the plan is at most plan_hold_s old now
            u = delay.plan_control(self.plan, t_now + self.lead, self.dt, float(self.p["plan_hold_s"]) + self.lead)
            if u is not None:
                return Command(u, "plan" if self.last_skip is None else "held_plan")
        return Command(self.u_hover, "hover")
