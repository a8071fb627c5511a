"""candidate_node's costs answer without ROS: a reference Path in, a request's K costs and its best
candidate's states out, each refusal a :class:`~.forecaster.Skip`.

A sampling planner sends K control sequences (the ``~/candidates`` layout) on ``candidate_cost_requests_topic``
and gets back, instead of all K x T x 13 forecast states, the planner's cost of each
(:func:`lhdyn_ros.planning.mpc.evaluate_action_sequences` with the ``cost_<field>`` parameters as its
:class:`~lhdyn_ros.planning.mpc.PlannerConfig`) and the states of the cheapest one, against the reference last
received on ``candidate_reference_topic`` (``nav_msgs/msg/Path``, read by
:func:`.controller.path_reference`, as planner_node reads ``~/reference``).

Time: a request's history ends at the newest odometry stamp t (s, the odometry's clock); its cost is taken at
reference time ``t - t_first`` (the first pose's stamp, on the same clock), so forecast row j is compared with
the reference at the stamp ``t + (j+1)·dt``. A request whose t is outside ``[t_first, t_last]`` is refused;
past ``t_last`` the horizon sees the last pose held (zero velocity).

A planner's request may say more in the label of its step dim (:func:`step_label`, :func:`request_spec`):
``step;t=<s>;queued=<n>;cost=<w,...>``, each item optional:

- ``t``: the odometry stamp (s, Python's float text, exact) its history ends at, instead of the newest: the
  ring's window at that stamp (refused, ``costs_not_in_history``, when the ring does not hold it);
- ``queued`` = n > 0: the first n steps of every candidate are the rotor speeds at t, t + dt, ...,
  t + (n-1)·dt (the commands already sent, identical in every candidate, else refused): the history is rolled
  forward n - 1 steps under them (:func:`lhdyn_ros.planning.delay.predict_history`, planner_node's latency
  compensation) to the window ending at t' = t + (n-1)·dt, and the candidates are the remaining T steps from
  t'; costs and states are theirs, from t' (reference time ``t' - t_first``);
- ``cost``: the values of the cost fields (:data:`~.parameters.COST_FIELDS`, in that order) for this request
  instead of the ``cost_`` parameters, so a planner's costs are its own ``mpc_`` weights.

Answer (:func:`answer_bytes`): a ``Float32MultiArray`` with one dim ``[(label, K + 1 + 13·T)]`` (the request's
first-dim label echoed), data = the K costs (dimensionless, the planner's weighted sum of squares), then
the best candidate's index k (exact as a float32 for K < 2**24), then its T x 13 states row-major
(``[p world m, v world m/s, q (w, x, y, z) body→world, ω body rad/s]``, row j at ``t + (j+1)·dt``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import state
from . import convert, parameters
from .forecaster import CandidateRequest, Skip, candidate_budget
from .history import STAMP_TOL_S

#: candidate-steps per cost evaluation (one rollout and its residuals): bounds the float64 temporaries
COST_CHUNK_STEPS = 16384
#: bytes per candidate-step of one cost evaluation: the float32 states (52) and the residuals' float64
#: temporaries (~440, measured with tracemalloc at 256 x 64), rounded up
COST_CHUNK_BYTES = 512


@dataclass(frozen=True)
class CostReference:
    """A reference from ``candidate_reference_topic``: ``reference`` (t = 0 at ``t_first``), the first and
    last pose stamps ``t_first`` / ``t_last`` (s, the odometry's clock)."""

    reference: object
    t_first: float
    t_last: float


@dataclass(frozen=True)
class RequestSpec:
    """What a request's step label says (module doc): the history's end ``t`` (s; None: the newest odometry),
    the ``queued`` step count and the cost fields' values ``cost`` (None: the node's ``cost_`` parameters)."""

    t: float | None = None
    queued: int = 0
    cost: tuple | None = None


@dataclass(frozen=True)
class CostRequest:
    """A checked cost request: the :class:`~.forecaster.CandidateRequest`, the reference it is measured
    against and its reference time ``t`` (s since the reference's first pose, from t'), the ``queued`` step
    count of its controls (0: none) and the :class:`~lhdyn_ros.planning.mpc.PlannerConfig` ``cfg`` it names
    (None: the node's)."""

    request: CandidateRequest
    reference: CostReference
    t: float
    queued: int = 0
    cfg: object = None

    @property
    def label(self) -> str:
        return self.request.label


@dataclass(frozen=True)
class CandidateCosts:
    """``costs`` (K,) float32, the cheapest candidate's index ``best`` and its ``states`` (T, 13) float32."""

    costs: np.ndarray
    best: int
    states: np.ndarray
    label: str


def reference_in(msg, topic: str) -> CostReference | Skip:
    """A ``nav_msgs/msg/Path`` reference, or why it is refused (``reference_bad``)."""
    from .controller import path_reference
    try:
        return CostReference(*path_reference(msg))
    except convert.BadInput as exc:
        return Skip("reference_bad", f"{topic}: dropped reference: {exc}")


def cost_bytes(k: int, steps: int) -> int:
    """Bytes a cost request of ``k`` x ``steps`` adds to candidate_node besides the engine's buffers: the
    request in DDS's reader history (depth 4) and as rclpy takes it (80 a candidate-step), the float64 controls
    of the one computing and the one waiting (64), and one evaluation's chunk (:data:`COST_CHUNK_BYTES` a
    candidate-step of at most :data:`COST_CHUNK_STEPS`); the answer is K + 1 + 13·T floats."""
    chunk = min(k, max(1, COST_CHUNK_STEPS // steps)) * steps
    return k * steps * (5 * 16 + 2 * 32) + chunk * COST_CHUNK_BYTES + 4 * (k + 1 + state.STATE_DIM * steps)


def step_label(t: float | None = None, queued: int = 0, cfg=None) -> str:
    """The step dim's label of a request that names its history's end ``t`` (s), its ``queued`` steps and the
    cost fields of ``cfg`` (a :class:`~lhdyn_ros.planning.mpc.PlannerConfig`); read by :func:`request_spec`."""
    items = ["step"]
    if t is not None:
        items.append(f"t={float(t)!r}")
    if queued:
        items.append(f"queued={int(queued)}")
    if cfg is not None:
        items.append("cost=" + ",".join(repr(float(getattr(cfg, f))) for f in parameters.COST_FIELDS))
    return ";".join(items)


def request_spec(label: str) -> RequestSpec:
    """A step dim label (:func:`step_label`; one without ``;``: nothing said) read; :class:`~.convert.BadInput`
    naming the item otherwise."""
    items = label.split(";")[1:]
    t, queued, cost = None, 0, None
    for item in items:
        key, _, value = item.partition("=")
        if key not in ("t", "queued", "cost"):
            raise convert.BadInput(f"step label item {item!r} is not t=, queued= or cost=")
        try:
            if key == "t":
                t = float(value)
                ok = bool(np.isfinite(t))
            elif key == "queued":
                queued = int(value)
                ok = 0 <= queued <= 10_000
            else:
                cost = tuple(float(v) for v in value.split(","))
                ok = len(cost) == len(parameters.COST_FIELDS) and bool(np.all(np.isfinite(cost)))
        except ValueError:
            ok = False
        if not ok:
            raise convert.BadInput(f"step label item {item!r} is not valid (t=<s>, queued=<n>, "
                                   f"cost=<{len(parameters.COST_FIELDS)} values>)")
        for f, v in zip(parameters.COST_FIELDS, cost if key == "cost" else ()):
            lo = parameters.BY_NAME[parameters.COST_PREFIX + f].range[0]
            if v < lo:
                raise convert.BadInput(f"step label item cost: {f} {v!r} is below its minimum {lo!r}")
    return RequestSpec(t, queued, cost)


def request_in(fc, raw, now: float, ref: CostReference | None, topic: str) -> CostRequest | Skip:
    """A serialized cost request checked (layout and values by :meth:`~.forecaster.Forecaster.candidate_request`
    with ``need`` = :func:`cost_bytes`, its step label by :func:`request_spec`) with its history and against
    the reference ``ref`` (None: none received on ``topic`` yet)."""
    try:
        msg = convert.RawMultiArray(raw) if isinstance(raw, (bytes, bytearray, memoryview)) else raw
        dims = msg.layout.dim
        spec = request_spec(dims[1].label if len(dims) == 3 else "")
    except convert.BadInput as exc:
        return Skip("candidates_bad", f"dropped cost request: {exc}")
    if spec.t is not None:
        ring, H, dt = fc.ring, fc.history, fc.dt
        oldest = ring.oldest_t
        if oldest is None or spec.t > ring.newest_t + STAMP_TOL_S or spec.t - (H - 1) * dt < oldest - STAMP_TOL_S:
            held = "nothing" if oldest is None else f"{oldest:.3f} .. {ring.newest_t:.3f} s"
            return Skip("costs_not_in_history", f"dropped cost request {dims[0].label}: its history ends at "
                        f"odometry stamp {spec.t:.3f} s, not in this node's history ({held})")
    return cost_request(fc.candidate_request(msg, now, need=cost_bytes, t_end=spec.t), ref, topic, spec, fc.dt)


def cost_request(req: CandidateRequest | Skip, ref: CostReference | None, topic: str,
                 spec: RequestSpec = RequestSpec(), dt: float = state.DT) -> CostRequest | Skip:
    """A request checked by :meth:`~.forecaster.Forecaster.candidate_request` (with ``need`` =
    :func:`cost_bytes`) checked against the reference ``ref`` (None: none received on ``topic`` yet) and its
    step label's ``spec``; ``dt`` the model's step (s)."""
    if isinstance(req, Skip):
        return req
    n = spec.queued
    if n:
        if n >= req.controls.shape[1]:
            return Skip("candidates_bad", f"dropped cost request {req.label}: {n} queued steps leave none of its "
                        f"{req.controls.shape[1]} steps to the candidates")
        if not np.array_equal(req.controls[:, :n], np.broadcast_to(req.controls[:1, :n], req.controls[:, :n].shape)):
            return Skip("candidates_bad", f"dropped cost request {req.label}: its {n} queued steps differ between "
                        "candidates")
    if ref is None:
        return Skip("costs_no_reference", f"dropped cost request {req.label}: no reference received yet on {topic}")
    t = req.t + (n - 1) * dt if n else req.t  # t', as planner_node's t + k·dt
    if not ref.t_first <= t <= ref.t_last:
        return Skip("costs_outside_reference", f"dropped cost request {req.label}: its odometry time {t:.3f} s "
                    f"is outside the reference's {ref.t_first:.3f} .. {ref.t_last:.3f} s (stamps on {topic})")
    cfg = None
    if spec.cost is not None:
        from ..planning.mpc import PlannerConfig
        cfg = PlannerConfig(**dict(zip(parameters.COST_FIELDS, spec.cost)))
    return CostRequest(req, ref, t - ref.t_first, n, cfg)


class _Rollout:
    """The candidate engine as a :class:`lhdyn_ros.planning.dynamics.Dynamics` for
    ``evaluate_action_sequences``: float32 states (the engine's own precision)."""

    def __init__(self, engine, u_hover):
        self.engine, self.u_hover, self.dt = engine, u_hover, float(engine.dt)

    def rollout(self, history_rows, controls):
        out = np.empty((len(controls), controls.shape[1], state.STATE_DIM), dtype=np.float32)
        return self.engine.forecast_candidates(history_rows, controls, out=out)


def hover_speed(engine) -> np.ndarray:
    """(4,) rad/s: the rotor speed at which the engine's model's prior thrust balances its gravity (the
    effort cost's reference, as the planner's :attr:`~lhdyn_ros.planning.dynamics.Dynamics.u_hover`)."""
    from ..planning.dynamics import hover_speed as speed
    return np.full(4, speed(engine.model))


def compute_costs(fc, req: CostRequest, cfg, u_hover) -> CandidateCosts | Skip:
    """The costs of a checked request in chunks of :data:`COST_CHUNK_STEPS` candidate-steps, with ``cfg``
    (a :class:`~lhdyn_ros.planning.mpc.PlannerConfig`) and the hover speeds ``u_hover`` (4,); a cost that is
    not finite (a forecast that is not, from finite inputs) refuses the request (``forecast_nonfinite``)."""
    from ..planning.delay import predict_history
    from ..planning.mpc import evaluate_action_sequences

    controls, rows = req.request.controls, req.request.rows
    k, steps = controls.shape[:2]
    engine = fc.candidate_engine
    engine.max_buffer_bytes = candidate_budget(fc.p) - cost_bytes(k, steps)
    dyn = _Rollout(engine, u_hover)
    cfg = req.cfg if req.cfg is not None else cfg
    if req.queued:  # the history rolled forward over the queued steps; the candidates from t'
        rows = predict_history(dyn.rollout, rows, controls[0, :req.queued])
        if not np.all(np.isfinite(rows)):
            return fc._model_fault(f"the queued steps' forecast of {req.label}")
        controls = controls[:, req.queued:]
        steps = controls.shape[1]
    chunk = max(1, COST_CHUNK_STEPS // steps)
    costs = np.empty(k)
    best, best_states = -1, None
    for lo in range(0, k, chunk):
        c, states = evaluate_action_sequences(dyn, rows, controls[lo:lo + chunk], req.reference.reference, req.t,
                                              cfg, return_states=True)
        costs[lo:lo + len(c)] = c
        i = int(np.argmin(c))
        if best < 0 or c[i] < costs[best]:
            best, best_states = lo + i, np.array(states[i], dtype=np.float32)
    out = costs.astype(np.float32)
    if not (np.all(np.isfinite(out)) and np.all(np.isfinite(best_states))):
        return fc._model_fault(f"costs of {req.label}")
    return CandidateCosts(out, best, best_states, req.label)


def answer_bytes(r: CandidateCosts) -> bytes:
    """The serialized answer (module doc): the CDR header and the float32 data, no Python message built."""
    data = np.concatenate([r.costs, np.float32([r.best]), r.states.reshape(-1)]).astype("<f4")
    return convert.multiarray_header((len(data),), [r.label]) + data.tobytes()


def answer_in(msg, k: int, steps: int) -> tuple:
    """A planner's side: ``(costs (K,), best index, states (T, 13), label)`` of an answer message (a message
    object or its bytes) to a request of ``k`` x ``steps`` (the candidates' steps, the queued ones not
    counted); :class:`~.convert.BadInput` if it is not one."""
    msg = convert.RawMultiArray(msg) if isinstance(msg, (bytes, bytearray, memoryview)) else msg
    data = np.asarray(msg.data, dtype=np.float32)
    n = k + 1 + state.STATE_DIM * steps
    if len(msg.layout.dim) != 1 or len(data) != n:
        raise convert.BadInput(f"costs answer of {len(data)} values in {len(msg.layout.dim)} dims, expected "
                               f"1 dim of {n} for {k} x {steps}")
    return data[:k], int(data[k]), data[k + 1:].reshape(steps, state.STATE_DIM), msg.layout.dim[0].label
