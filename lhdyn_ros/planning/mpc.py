"""Model-predictive control on any :class:`lhdyn_ros.planning.dynamics.Dynamics`: choose the next motor speeds
that make the forecast track a reference.

The plan is ``knots`` control points (4 rotor speeds each, rad/s) spread over the horizon of ``horizon``
model steps, linear between them (:func:`interpolation_matrix`); the dense controls (T, 4) are in the
dynamics' candidate convention (control j acts over ``[t + j·dt, t + (j+1)·dt)``).

The cost of a control sequence is a sum of squared residuals (:func:`residuals`), so Gauss-Newton can use it:
per forecast step j, position and velocity error against the reference at ``t + (j+1)·dt`` (the last step
weighted ``terminal`` times), the thrust axis against the reference's flatness thrust axis
``normalize(a_ref + g)`` and (``w_max_tilt`` > 0) a penalty on tilt beyond ``max_tilt``, the yaw error, the
body rates and (``w_max_rate`` > 0) their norm beyond ``max_rate``, and per control step the deviation from
hover and the change from the previous control (the first one from the last measured speeds). Position errors
beyond ``huber`` m cost linearly.

Method (``method``):

- ``gauss-newton`` (default): a real-time-iteration style solver. Each iteration rolls out, in ONE batched
  dynamics call, the current plan and the plan with each of its ``4 · knots`` parameters perturbed by
  ``fd_step`` rad/s (a finite-difference Jacobian of all residuals), solves the Levenberg-damped normal
  equations, clips the step to ``max_step`` and the motor limits, and tries the step at full, half and
  quarter length in one more batched call; the best one is kept if it lowers the cost (else the damping
  grows). With ``skip_line_search`` the step is taken as it is (one call per iteration; ``cost`` is then that
  of the plan before the last step). Warm started from the previous plan shifted by the time since it was
  made.
- ``mppi``: model-predictive path integral control over the same knots, ``samples`` candidates per
  iteration (knot noise ``sigma`` rad/s, the previous plan and the hover plan among them), weights
  ``exp(-(cost - min) / (temperature · (median - min)))``; the last iteration's weighted mean is rolled out and
  kept unless a sample was cheaper (``skip_mean_check``: kept as it is). It reads only a cost per candidate (and the
  cheapest one's states), from a cost function object (:class:`RolloutCosts`: ``dynamics.rollout`` and
  :func:`residuals` in this process, the default; or another source of the same costs, e.g. planner_node's
  round trip to candidate_node), so one MPPI serves both. Its noise comes from ``default_rng(0)``, restarted
  by :meth:`Planner.reset`: the same history, reference and config give the same plans.

Safety: :meth:`Planner.plan` always returns finite controls within ``[u_min, u_max]``. A history or a
forecast that is not finite makes it fall back to the last good plan, shifted, or else to hover speeds;
``PlanResult.ok`` is False and ``reason`` says why.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np

from .. import quaternion as quat
from .. import state
from ..options import option

METHODS = ("gauss-newton", "mppi")
_GRAVITY = np.array(state.GRAVITY)


@dataclass
class PlannerConfig:
    """The planner's settings (CLI flags and ROS parameters derive from these fields)."""

    method: str = option("gauss-newton", "optimiser: gauss-newton or mppi", choices=METHODS)
    horizon: int = option(50, "planning horizon T, model steps", minimum=2)
    knots: int = option(8, "control knots over the horizon (linear between them)", minimum=1)
    iterations: int = option(2, "solver iterations per plan", minimum=1)
    first_iterations: int = option(6, "solver iterations of the first plan after a reset", minimum=1)
    fd_step: float = option(10.0, "finite-difference step of the Gauss-Newton Jacobian, rad/s", minimum=1e-3)
    damping: float = option(1e-2, "initial Levenberg damping (relative to the Gauss-Newton diagonal)", minimum=0.0)
    max_step: float = option(150.0, "largest change of one knot per iteration, rad/s", minimum=1.0)
    skip_line_search: bool = option(False, "gauss-newton: take each step without trying it at 1, 1/2, 1/4 "
                                                  "(one batched call per iteration instead of two)")
    restart: bool = option(False, "gauss-newton: each plan also costs the hover plan and the rotor speeds held "
                                  "(two rollouts in its first batch) and starts from the cheapest of them and "
                                  "the last plan")
    restart_hover: bool = option(True, "restart: the hover plan is one of the other starts (false: only the rotor "
                                       "speeds held; in fast flight the hover plan can look cheaper over the "
                                       "horizon and start a crash)")
    restart_margin: float = option(1.0, "restart: another start replaces the last plan only when its cost is below "
                                        "this fraction of the last plan's (1: whenever it is cheaper)", minimum=0.0)
    samples: int = option(32, "mppi: candidates per iteration (a plan's rollouts are better spent on iterations "
                              "than on samples)", minimum=2)
    sigma: float = option(30.0, "mppi: knot noise standard deviation, rad/s", minimum=0.0)
    temperature: float = option(0.1, "mppi: temperature relative to the cost spread", minimum=1e-6)
    skip_mean_check: bool = option(False, "mppi: plan the last iteration's weighted mean without rolling it out "
                                          "(one rollout, or candidate_node round trip, less per plan; its cost is "
                                          "then the cheapest sample's)")
    w_pos: float = option(40.0, "position error weight, 1/m", minimum=0.0)
    w_vel: float = option(1.0, "velocity error weight, s/m", minimum=0.0)
    w_tilt: float = option(0.5, "thrust-axis error weight (against the flatness axis)", minimum=0.0)
    w_yaw: float = option(1.0, "yaw error weight, 1/rad", minimum=0.0)
    w_rate: float = option(0.05, "body-rate weight, s/rad", minimum=0.0)
    w_effort: float = option(1e-3, "weight on the deviation from hover speed, 1/(rad/s)", minimum=0.0)
    w_smooth: float = option(1e-2, "weight on the control change per step, 1/(rad/s)", minimum=0.0)
    terminal: float = option(3.0, "weight multiple of the last step's position and velocity", minimum=0.0)
    max_tilt: float = option(60.0, "tilt beyond which the cost rises steeply, deg", minimum=0.0)
    w_max_tilt: float = option(0.0, "weight on cos(max_tilt) - cos(tilt) beyond max_tilt (0: off)", minimum=0.0)
    max_rate: float = option(20.0, "body-rate norm beyond which the cost rises steeply, rad/s", minimum=0.0)
    w_max_rate: float = option(3.0, "weight on the body-rate norm beyond max_rate, s/rad (0: off)", minimum=0.0)
    huber: float = option(0.25, "position error beyond which its cost grows linearly, m (0: quadratic)",
                          minimum=0.0)

    def __post_init__(self):
        # an int given for a float field (PlannerConfig(sigma=20)) is stored as that float, so that the
        # config's values keep their fields' types wherever they go (ROS parameters are typed: 20 is an integer)
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(f.default, float) and isinstance(v, int) and not isinstance(v, bool):
                setattr(self, f.name, float(v))


@dataclass
class PlanResult:
    """One plan: ``controls`` (T, 4) rad/s, finite and within the motor limits; ``cost`` its cost (inf when
    not evaluated); ``ok`` False for a fallback (``reason`` says why); ``ms`` the planning time;
    ``states`` the forecast of the controls (T, 13) when known."""

    controls: np.ndarray
    cost: float
    ok: bool
    reason: str
    ms: float
    states: np.ndarray | None = None
    rollouts: int = 0
    iterations: int = 0
    info: dict = field(default_factory=dict)


# ------------------------------------------------------------------------------------------------- cost
def reference_window(reference, t: float, steps: int, dt: float) -> dict:
    """The reference at ``t + (j+1)·dt``, j < steps: p, v (m, m/s world), yaw (rad), thrust axis b3."""
    times = t + dt * np.arange(1, steps + 1)
    p, v, yaw = reference.sample(times)
    a = reference.acceleration(times) - _GRAVITY
    b3 = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-6)
    return {"p": p, "v": v, "yaw": yaw, "b3": b3}


def _thrust_axis(q):
    """R(q) e3 for q (..., 4) = (w, x, y, z)."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], axis=-1)


def residuals(states, controls, ref: dict, u_prev, u_hover, cfg: PlannerConfig):
    """(K, M) residuals of forecasts ``states`` (K, T, 13) under ``controls`` (K, T, 4) (module doc);
    ``u_prev`` (4,) the rotor speeds before the first control, ``u_hover`` (4,)."""
    K, T, _ = states.shape
    wt = np.ones((T, 1))
    wt[-1] = cfg.terminal
    e = states[..., state.P] - ref["p"]
    if cfg.huber > 0:  # Huber in residual form: |r|² = δ (2|e| - δ) beyond δ, so large errors pull, not jerk
        n = np.linalg.norm(e, axis=-1, keepdims=True)
        big = n > cfg.huber
        e = np.where(big, e * np.sqrt(np.maximum(2.0 * n - cfg.huber, 0.0) * cfg.huber / np.maximum(n * n, 1e-12)), e)
    parts = [cfg.w_pos * wt * e,
             cfg.w_vel * wt * (states[..., state.V] - ref["v"])]
    q = states[..., state.Q]
    b3 = _thrust_axis(q)
    parts.append(cfg.w_tilt * (b3 - ref["b3"]))
    parts.append(cfg.w_max_tilt * np.maximum(np.cos(np.radians(cfg.max_tilt)) - b3[..., 2:3], 0.0))
    dyaw = np.angle(np.exp(1j * (quat.yaw(q) - ref["yaw"])))
    parts.append(cfg.w_yaw * dyaw[..., None])
    w = states[..., state.W]
    parts.append(cfg.w_rate * w)
    parts.append(cfg.w_max_rate * np.maximum(np.linalg.norm(w, axis=-1, keepdims=True) - cfg.max_rate, 0.0))
    parts.append(cfg.w_effort * (controls - u_hover))
    du = np.diff(controls, axis=1, prepend=np.broadcast_to(u_prev, (K, 1, 4)))
    parts.append(cfg.w_smooth * du)
    return np.concatenate([x.reshape(K, -1) for x in parts], axis=1)


def _costs(r):
    c = np.sum(r * r, axis=1)
    return np.where(np.isfinite(c), c, np.inf)


class CostsUnavailable(Exception):
    """A cost function could not give the costs (a remote one got no answer in time); ``str(exc)`` says why.
    :meth:`Planner.plan` lets it through: the caller falls back as for a plan that took too long."""


class RolloutCosts:
    """MPPI's cost function in this process: ``costs(history_rows (H, 17), controls (K, T, 4), ref, u_prev)
    -> (costs (K,), index of the cheapest, its states (T, 13))``, the forecasts of ``dynamics.rollout`` scored
    by :func:`residuals` with ``cfg`` (inf for a forecast that is not finite)."""

    def __init__(self, dynamics, cfg: PlannerConfig):
        self.dynamics, self.cfg = dynamics, cfg

    def __call__(self, history_rows, controls, ref: dict, u_prev):
        states = self.dynamics.rollout(history_rows, controls)
        c = _costs(residuals(states, controls, ref, u_prev, self.dynamics.u_hover, self.cfg))
        i = int(np.argmin(c))
        return c, i, states[i]


def evaluate_action_sequences(dynamics, history_rows, controls, reference, t: float, cfg: PlannerConfig | None = None,
                              return_states: bool = False):
    """Costs (K,) of control sequences ``controls`` (K, T, 4) rad/s from ``history_rows`` (H, 17) at time
    ``t`` (s, the reference's clock) against ``reference``; inf for a forecast that is not finite. With
    ``return_states`` also the forecasts (K, T, 13)."""
    cfg = cfg or PlannerConfig()
    history_rows = np.asarray(history_rows, dtype=np.float64)
    controls = np.asarray(controls, dtype=np.float64)
    states = dynamics.rollout(history_rows, controls)
    ref = reference_window(reference, t, controls.shape[1], dynamics.dt)
    c = _costs(residuals(states, controls, ref, history_rows[-1, state.U], dynamics.u_hover, cfg))
    return (c, states) if return_states else c


# --------------------------------------------------------------------------------------------- planner
def interpolation_matrix(steps: int, knots: int) -> np.ndarray:
    """(T, N) matrix B with dense controls = B @ knots: knots at steps ``linspace(0, T-1, N)``, linear
    between (one knot: constant)."""
    if knots == 1:
        return np.ones((steps, 1))
    at = np.linspace(0.0, steps - 1, knots)
    B = np.zeros((steps, knots))
    for j in range(steps):
        i = min(int(np.searchsorted(at, j, side="right")) - 1, knots - 2)
        s = (j - at[i]) / (at[i + 1] - at[i])
        B[j, i], B[j, i + 1] = 1.0 - s, s
    return B


class Planner:
    """MPC over ``dynamics`` with ``cfg`` (module doc). ``plan(history_rows, t, reference)`` each control
    period; ``reset()`` before a new flight. ``costs``: MPPI's cost function (default :class:`RolloutCosts` of
    ``dynamics``; Gauss-Newton always rolls out ``dynamics`` itself, it needs the residual vectors)."""

    def __init__(self, dynamics, cfg: PlannerConfig | None = None, costs=None):
        self.dynamics = dynamics
        self.cfg = cfg or PlannerConfig()
        self.costs = costs if costs is not None else RolloutCosts(dynamics, self.cfg)
        if self.cfg.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, not {self.cfg.method!r}")
        if self.cfg.knots > self.cfg.horizon:
            raise ValueError(f"knots ({self.cfg.knots}) must be at most the horizon ({self.cfg.horizon})")
        self.B = interpolation_matrix(self.cfg.horizon, self.cfg.knots)
        self.knot_steps = np.linspace(0.0, self.cfg.horizon - 1, self.cfg.knots) if self.cfg.knots > 1 \
            else np.zeros(1)
        self.u_min = np.asarray(dynamics.u_min, dtype=np.float64)
        self.u_max = np.asarray(dynamics.u_max, dtype=np.float64)
        self.reset()

    def reset(self) -> None:
        self._rng = np.random.default_rng(0)  # MPPI's noise: the same sequence in every flight
        self._knots = None     # (N, 4) of the last good plan
        self._t_plan = None    # its time, s
        self._lam = self.cfg.damping
        self.restarts = 0      # plans that started from a restart candidate (cfg.restart)

    # ------------------------------------------------------------------------------------------ helpers
    def dense(self, knots):
        """(..., N, 4) knots -> (..., T, 4) controls."""
        return np.einsum("tn,...nc->...tc", self.B, knots)

    def _clip(self, x):
        return np.clip(x, self.u_min, self.u_max)

    def _hover(self, history_rows):
        u = np.asarray(self.dynamics.u_hover, dtype=np.float64)
        if not (np.all(np.isfinite(u)) and np.all(u > 0)):
            last = history_rows[-1, state.U] if history_rows is not None else np.full(4, np.nan)
            u = last if np.all(np.isfinite(last)) else 0.5 * (self.u_min + self.u_max)
        return self._clip(np.broadcast_to(u, (4,)).astype(np.float64))

    def _shifted(self, t: float):
        """The last good plan's knots moved to start at ``t`` (held past its end), or None."""
        if self._knots is None:
            return None
        shift = (t - self._t_plan) / self.dynamics.dt
        dense = self.dense(self._knots)
        steps = np.clip(self.knot_steps + shift, 0.0, self.cfg.horizon - 1)
        grid = np.arange(self.cfg.horizon)
        return np.stack([np.interp(steps, grid, dense[:, c]) for c in range(4)], axis=1)

    def _fallback(self, t, history_rows, reason, start):
        knots = self._shifted(t)
        if knots is None or not np.all(np.isfinite(knots)):
            controls = np.broadcast_to(self._hover(history_rows), (self.cfg.horizon, 4)).copy()
            reason += "; holding hover speeds"
        else:
            controls = self._clip(self.dense(knots))
            reason += "; the last good plan, shifted"
        return PlanResult(controls, float("inf"), False, reason, 1e3 * (time.perf_counter() - start))

    # --------------------------------------------------------------------------------------------- plan
    def plan(self, history_rows, t: float, reference) -> PlanResult:
        """Controls (T, 4) rad/s from the last H measured rows ``history_rows`` (H, 17) at time ``t`` (s,
        the reference's clock, the time of the last row)."""
        start = time.perf_counter()
        cfg, dyn = self.cfg, self.dynamics
        hist = np.asarray(history_rows, dtype=np.float64)
        if hist.ndim != 2 or hist.shape[1] != state.ROW_DIM or len(hist) < dyn.history:
            return self._fallback(t, None, f"history of shape {hist.shape}, need ({dyn.history}, 17)", start)
        hist = hist[-dyn.history:]
        if not np.all(np.isfinite(hist)):
            return self._fallback(t, None, "non-finite history", start)
        ref = reference_window(reference, t, cfg.horizon, dyn.dt)
        if not all(np.all(np.isfinite(x)) for x in ref.values()):
            return self._fallback(t, hist, "non-finite reference", start)
        knots = self._shifted(t)
        first = knots is None
        if first:
            knots = np.broadcast_to(self._clip(hist[-1, state.U]), (cfg.knots, 4)).copy()
        iterations = cfg.first_iterations if first else cfg.iterations
        u_prev = hist[-1, state.U]
        solve = self._gauss_newton if cfg.method == "gauss-newton" else self._mppi
        knots, cost, states, rollouts = solve(hist, knots, ref, u_prev, iterations)
        controls = self._clip(self.dense(knots)) if knots is not None else None
        if controls is None or not np.all(np.isfinite(controls)) or not np.isfinite(cost):
            return self._fallback(t, hist, "no finite forecast of any candidate", start)
        self._knots, self._t_plan = knots, t
        return PlanResult(controls, float(cost), True, "", 1e3 * (time.perf_counter() - start), states,
                          rollouts, iterations)

    def _evaluate(self, hist, knots, ref, u_prev):
        controls = self._clip(self.dense(knots))
        states = self.dynamics.rollout(hist, controls)
        r = residuals(states, controls, ref, u_prev, self.dynamics.u_hover, self.cfg)
        return r, states

    def _jacobian_batch(self, x, hi):
        """``(batch, eps)``: (n + 1, n) flat knots, ``x`` then ``x`` with knot i moved by ``eps[i]`` (``fd_step``,
        down at the upper limit)."""
        eps = np.where(x + self.cfg.fd_step <= hi, self.cfg.fd_step, -self.cfg.fd_step)
        batch = np.repeat(x[None], len(x) + 1, axis=0)
        batch[1:] += np.diag(eps)
        return batch, eps

    def _gauss_newton(self, hist, knots, ref, u_prev, iterations):
        cfg = self.cfg
        n = knots.size
        x = knots.reshape(-1).copy()
        lo, hi = np.tile(self.u_min, cfg.knots), np.tile(self.u_max, cfg.knots)
        rollouts, best_states, cost = 0, None, np.inf
        # restart: the other starts ride in the first Jacobian batch; when one is cheaper by restart_margin,
        # that batch is redone from it
        starts = np.stack(([np.tile(self._hover(hist), cfg.knots)] if cfg.restart_hover else [])
                          + [np.tile(self._clip(u_prev), cfg.knots)]) if cfg.restart else None
        for _ in range(iterations):
            batch, eps = self._jacobian_batch(x, hi)
            if starts is not None:
                batch = np.concatenate([batch, starts])
            r, states = self._evaluate(hist, batch.reshape(-1, cfg.knots, 4), ref, u_prev)
            rollouts += len(batch)
            if starts is not None:
                c = _costs(r[[0, *range(n + 1, len(batch))]])
                i = int(np.argmin(c))
                i = i if c[i] < cfg.restart_margin * c[0] else 0
                starts = None
                if i > 0:
                    self.restarts += 1
                    x = batch[n + i].copy()
                    batch, eps = self._jacobian_batch(x, hi)
                    r, states = self._evaluate(hist, batch.reshape(-1, cfg.knots, 4), ref, u_prev)
                    rollouts += len(batch)
                r, states = r[:n + 1], states[:n + 1]
            r0 = r[0]
            cost = float(r0 @ r0)
            if not np.isfinite(cost):
                return None, np.inf, None, rollouts
            best_states = states[0]
            J = (r[1:] - r0) / eps[:, None]  # (n, M): row i = d r / d x_i
            J = np.where(np.isfinite(J), J, 0.0)
            H = J @ J.T
            g = J @ r0
            diag = np.diag(H).copy() + 1e-9
            try:
                step = -np.linalg.solve(H + self._lam * np.diag(diag) + 1e-6 * np.eye(n), g)
            except np.linalg.LinAlgError:
                step = -g / diag
            step = np.clip(step, -cfg.max_step, cfg.max_step)
            if cfg.skip_line_search:  # real-time iteration: take the step; the next plan's rollout judges it
                x = np.clip(x + step, lo, hi)
                continue
            trial = np.stack([np.clip(x + a * step, lo, hi) for a in (1.0, 0.5, 0.25)])
            rt, st = self._evaluate(hist, trial.reshape(-1, cfg.knots, 4), ref, u_prev)
            rollouts += len(trial)
            ct = _costs(rt)
            i = int(np.argmin(ct))
            if ct[i] < cost:
                x, cost, best_states = trial[i], float(ct[i]), st[i]
                self._lam = max(self._lam * (0.5 if i == 0 else 1.0), 1e-6)
            else:
                self._lam = min(self._lam * 8.0, 1e4)
        return x.reshape(cfg.knots, 4), cost, best_states, rollouts

    def _mppi(self, hist, knots, ref, u_prev, iterations):
        cfg = self.cfg
        mean = knots.copy()
        hover = np.broadcast_to(self._hover(hist), knots.shape)
        rollouts, best = 0, (None, np.inf, None)
        for _ in range(iterations):
            noise = self._rng.normal(0.0, cfg.sigma, (cfg.samples, cfg.knots, 4))
            noise[0] = 0.0
            cand = np.clip(mean[None] + noise, self.u_min, self.u_max)
            cand[1] = hover
            c, i, states = self.costs(hist, self._clip(self.dense(cand)), ref, u_prev)
            rollouts += len(cand)
            c = np.asarray(c, dtype=np.float64)  # inf for a forecast that is not finite (the cost function's)
            if c[i] < best[1]:
                best = (cand[i], float(c[i]), states)
            finite = np.isfinite(c)
            if not finite.any():
                break
            cmin, cmed = c[finite].min(), np.median(c[finite])
            w = np.zeros(len(c))
            w[finite] = np.exp(-(c[finite] - cmin) / (cfg.temperature * max(cmed - cmin, 1e-9)))
            mean = np.einsum("k,knc->nc", w / w.sum(), cand)
        if cfg.skip_mean_check:  # the next plan's first sample (noise 0) is this mean, shifted
            return mean, best[1], best[2], rollouts
        c, _, states = self.costs(hist, self._clip(self.dense(mean[None])), ref, u_prev)
        rollouts += 1
        c = float(c[0]) if np.isfinite(c[0]) else np.inf
        if c <= best[1]:
            return mean, c, states, rollouts
        return best[0], best[1], best[2], rollouts
