"""The one multi-step unroll: training (with gradients), evaluation, and the engine's eager reference.

Convention: the window holds rows for steps ``[k-H, k)`` (state and the control applied at that step) and
predicts the state at step ``k``. Each step recomputes the model on the whole window (the paper code's way),
then slides the window: the new row is ``[predicted state at k, recorded control u_k]``.

Positions are not predicted by the network; they are integrated from the predicted world-frame velocity
with the trapezoid rule ``p_k = p_{k-1} + dt * (v_{k-1} + v_k) / 2``.

Protocols:

A model with an observer (``cfg.observer``) estimates a disturbance from the recorded history window once
(``model.disturbance``) and holds it over the forecast; without it, a model reads nothing but its window.

- ``coupled``: every part of the model reads its own predictions (what a deployed forecaster must do).
- ``paper``: as the paper's evaluation code does for decoupled models, the velocity network's window holds
  the predicted ``v, ω`` with the *recorded* attitude, and the attitude network's window holds the
  predicted ``q`` with the *recorded* ``v, ω``. Needs ``truth``. Other predictor types have one network,
  so ``paper`` equals ``coupled`` for them.
"""
from __future__ import annotations

import torch

from . import state

PROTOCOLS = ("coupled", "paper")
#: The grid step, s, for a checkpoint that does not record one (models carry theirs in ``cfg.dt``).
DEFAULT_DT = state.DT


def integrate_position(p_prev, v_prev, v_next, dt: float):
    """Trapezoid rule: ``p_prev + dt * (v_prev + v_next) / 2`` (world frame, m)."""
    return p_prev + 0.5 * dt * (v_prev + v_next)


def next_state(last_row, vqw, dt: float):
    """Full state ``[p, v, q, w]`` (B, 13) from the previous row and the model's ``[v, q, w]`` (B, 10)."""
    p = integrate_position(last_row[:, state.P], last_row[:, state.V], vqw[:, 0:3], dt)
    return torch.cat([p, vqw], dim=1)


def observes(model) -> bool:
    """Whether ``model`` has an observer (``cfg.observer``): it starts a forecast from its estimate of the last
    state and holds a disturbance, both from the forecast's history (``model.observe``)."""
    return bool(getattr(model.cfg, "observer", False))


def observe(model, history_rows, observe_fn=None):
    """``(rows, extra)`` a forecast starts from: for a model with an observer the history with its last row's
    v, ω replaced by the estimate and ``{"disturbance": dt d}`` for every step; else the history and ``{}``.
    ``observe_fn``: what computes the estimate, default ``model.observe`` (the engine passes a compiled one)."""
    if not observes(model):
        return history_rows, {}
    rows, d = (model.observe if observe_fn is None else observe_fn)(history_rows)
    return rows, {"disturbance": d}


def step(model, window_rows, dt: float | None = None, att_rows=None, disturbance=None):
    """One prediction: window ``(B, H, 17)`` for steps ``[k-H, k)`` -> state at ``k`` (B, 13).

    ``dt`` (s) defaults to the model's own step, ``model.cfg.dt``; ``disturbance``: the estimate a model with
    an observer holds over a forecast (:func:`observe` of the first window; default: from this window)."""
    extra = {} if disturbance is None else {"disturbance": disturbance}
    return next_state(window_rows[:, -1], model(window_rows, att_rows, **extra), model.cfg.dt if dt is None else dt)


def stream_step(model, row, u_next, caches, disturbance=None, dt: float | None = None):
    """:func:`step` streamed, for a model with TCN encoders: the window's newest row ``row`` (B, 17), the
    control of the next row ``u_next`` (B, 4) and the encoders' caches (``model.stream_state``, then this
    function's own) -> (the next row ``[state at k, u_next]`` (B, 17), the caches moved on). Equal to
    :func:`step` on the window once the window's last ``receptive_field`` rows were pushed
    (``model.push``); the coupled protocol of :func:`unroll`."""
    vel, att, caches = model.push(caches, model.features(row))
    extra = {} if disturbance is None else {"disturbance": disturbance}
    x = next_state(row, model.compose(row, vel, att, **extra), model.cfg.dt if dt is None else dt)
    return torch.cat([x, u_next], dim=1), caches


def _slide(window, new_state, u):
    row = torch.cat([new_state, u], dim=1).unsqueeze(1)
    return torch.cat([window[:, 1:], row], dim=1)


def unroll(model, history_rows, future_u, truth=None, protocol: str = "coupled", dt: float | None = None):
    """Forecast ``T`` states from a history window and the recorded future controls.

    ``history_rows``: (B, H, 17) rows for steps ``[k-H, k)``; ``future_u``: (B, T, 4) controls for steps
    ``k .. k+T-1`` (the last one is not needed: it acts after the horizon); ``truth``: (B, T, >= 13)
    recorded states for steps ``k .. k+T-1`` (only protocol ``paper``). Returns (B, T, 13) ``[p, v, q, w]``
    for steps ``k .. k+T-1``; ``dt`` (s) defaults to the model's own step, ``model.cfg.dt``.
    Differentiable; call under ``torch.no_grad()`` for evaluation.
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {PROTOCOLS}, not {protocol!r}")
    steps = future_u.shape[1]
    dt = model.cfg.dt if dt is None else dt
    paper = protocol == "paper" and model.cfg.predictor == "decoupled"
    if paper and truth is None:
        raise ValueError("protocol 'paper' needs the recorded states (truth)")
    att_window = history_rows if paper else None
    # a model with an observer estimates the start and the disturbance once, from the recorded history
    window, extra = observe(model, history_rows)
    out = []
    for i in range(steps):
        # paper: the combined forecast, v, w from the velocity network and q from the attitude network
        x = next_state(window[:, -1], model(window, att_window, **extra), dt)
        out.append(x)
        if i + 1 == steps:
            break
        if paper:
            true_i = truth[:, i, :state.STATE_DIM]
            x_vel = torch.cat([x[:, state.P], x[:, state.V], true_i[:, state.Q], x[:, state.W]], dim=1)
            x_att = torch.cat([true_i[:, state.P], true_i[:, state.V], x[:, state.Q], true_i[:, state.W]], dim=1)
            window = _slide(window, x_vel, future_u[:, i])
            att_window = _slide(att_window, x_att, future_u[:, i])
        else:
            window = _slide(window, x, future_u[:, i])
    return torch.stack(out, dim=1)


def split_window(batch, history: int):
    """A WindowSet batch (B, H + T, 17) -> (history rows, future controls (B, T, 4), truth (B, T, 13))."""
    hist = batch[:, :history]
    fut = batch[:, history:]
    return hist, fut[..., state.U], fut[..., :state.STATE_DIM]
