"""Latency compensation for a planner whose commands reach the vehicle some time after the state they start from.

A plan made from the odometry of time t (s, the odometry's clock) is ready, published and applied only at
t + d: the odometry's age when planning starts, the planning time, the transport. Over ``[t, t + d)`` the
motors still get the controls already sent (the previous plan's), so a plan from the state at t optimises
controls that are never applied and starts from a state the vehicle has left. Instead:

1. ``k = steps_ahead(d, dt)`` whole model steps (the history grid);
2. the controls of those steps are the ones already queued: :func:`queued_controls` of the previous plan
   for the times ``t + i·dt`` (a plan's control j is the rotor speed over ``[t_plan + j·dt, t_plan + (j+1)·dt)``;
   past its hold or its end, the fallback speeds);
3. :func:`predict_history` rolls the history forward k steps with the same dynamics under those controls
   and returns the H-row window ending at ``t + k·dt``, the rows the planner plans from; its plan's time base
   is ``t + k·dt``, and a command picks the plan's control for its own time (:func:`control_index`).

Rows follow :mod:`lhdyn_ros.state` (17 columns ``[p, v, q, ω, u]``, world / body FLU, rad/s); the rollout is a
:class:`lhdyn_ros.planning.dynamics.Dynamics` ``rollout`` in the candidate convention (control j over
``[t + j·dt, t + (j+1)·dt)``, row j the state at ``t + (j+1)·dt``). Pure NumPy besides that call.
"""
from __future__ import annotations

import math

import numpy as np

from .. import state


def control_index(t_plan: float, t: float, dt: float) -> int:
    """Index of the control of a plan with time base ``t_plan`` (s) that acts at time ``t`` (s): control j
    covers ``[t_plan + j·dt, t_plan + (j+1)·dt)``; before ``t_plan``, 0."""
    return max(0, int(math.floor((t - t_plan) / dt + 1e-9)))


def steps_ahead(delay_s: float, dt: float, max_steps: int) -> int:
    """Whole steps of ``dt`` covering ``delay_s`` (s), 0 to ``max_steps``; not finite or <= 0: 0."""
    if not math.isfinite(delay_s) or delay_s <= 0.0:
        return 0
    return int(min(max_steps, math.ceil(delay_s / dt - 1e-6)))


def plan_control(plan, t: float, dt: float, hold_s: float) -> np.ndarray | None:
    """The control (4,) of ``plan`` = ``(t_plan, controls (T, 4))`` acting at time ``t`` (s), while ``t`` is at
    most ``hold_s`` after ``t_plan``, within the plan and finite; else None (also for no plan)."""
    if plan is None:
        return None
    t_plan, u = plan
    j = control_index(t_plan, t, dt)
    if t - t_plan <= hold_s and j < len(u) and np.all(np.isfinite(u[j])):
        return np.asarray(u[j], dtype=np.float64)
    return None


def queued_controls(plan, times, dt: float, hold_s: float, fallback) -> np.ndarray:
    """(n, 4) rotor speeds (rad/s) at ``times`` (n,) s: :func:`plan_control` of ``plan`` for each time, else
    ``fallback`` (4,)."""
    times = np.asarray(times, dtype=np.float64).reshape(-1)
    out = np.broadcast_to(np.asarray(fallback, dtype=np.float64).reshape(4), (len(times), 4)).copy()
    for i, t in enumerate(times):
        u = plan_control(plan, t, dt, hold_s)
        if u is not None:
            out[i] = u
    return out


def predict_history(rollout, rows: np.ndarray, controls: np.ndarray) -> np.ndarray:
    """The window of ``rows`` (H, 17) rolled forward ``k = len(controls) - 1`` steps: ``controls`` (k + 1, 4) are
    the rotor speeds at the rows' last time t and at the k steps after it (:func:`queued_controls`); the
    result is the (H, 17) window ending at ``t + k·dt``: the last ``H - k`` measured rows (the one at t with
    the control the rollout gave it), then the k predicted states with their queued speeds. ``rollout``:
    ``Dynamics.rollout``. k = 0: a copy of ``rows`` with the speed at t replaced. Not finite where the
    forecast is not (the caller checks)."""
    rows = np.asarray(rows, dtype=np.float64)
    controls = np.asarray(controls, dtype=np.float64).reshape(-1, 4)
    k = len(controls) - 1
    if k < 0:
        raise ValueError("predict_history needs the control at the history's last time")
    hist = rows.copy()
    hist[-1, state.U] = controls[0]
    if k == 0:
        return hist
    states = np.asarray(rollout(hist, controls[None, :k]), dtype=np.float64)[0]  # (k, 13): t + dt .. t + k·dt
    ahead = np.empty((k, state.ROW_DIM))
    ahead[:, :state.STATE_DIM] = states
    ahead[:, state.U] = controls[1:]
    return np.concatenate([hist, ahead])[-len(rows):]
