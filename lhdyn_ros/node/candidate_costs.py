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

Answer (:func:`answer_bytes`): a ``Float32MultiArray`` with one dim ``[(label, K + 1 + 13·T)]`` (the request's
first-dim label echoed), data = the K costs (dimensionless, the planner's weighted sum of squares), then
the best candidate's index k (exact as a float32 for K < 2**24), then its T x 13 states row-major
(``[p world m, v world m/s, q (w, x, y, z) body→world, ω body rad/s]``, row j at ``t + (j+1)·dt``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import state
from . import convert
from .forecaster import CandidateRequest, Skip, candidate_budget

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
class CostRequest:
    """A checked cost request: the :class:`~.forecaster.CandidateRequest`, the reference it is measured
    against and its reference time ``t`` (s since the reference's first pose)."""

    request: CandidateRequest
    reference: CostReference
    t: float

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


def cost_request(req: CandidateRequest | Skip, ref: CostReference | None, topic: str) -> CostRequest | Skip:
    """A request checked by :meth:`~.forecaster.Forecaster.candidate_request` (with ``need`` =
    :func:`cost_bytes`) checked against the reference ``ref`` (None: none received on ``topic`` yet)."""
    if isinstance(req, Skip):
        return req
    if ref is None:
        return Skip("costs_no_reference", f"dropped cost request {req.label}: no reference received yet on {topic}")
    if not ref.t_first <= req.t <= ref.t_last:
        return Skip("costs_outside_reference", f"dropped cost request {req.label}: its odometry time {req.t:.3f} s "
                    f"is outside the reference's {ref.t_first:.3f} .. {ref.t_last:.3f} s (stamps on {topic})")
    return CostRequest(req, ref, req.t - ref.t_first)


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
    from ..planning.mpc import evaluate_action_sequences

    controls, rows = req.request.controls, req.request.rows
    k, steps = controls.shape[:2]
    engine = fc.candidate_engine
    engine.max_buffer_bytes = candidate_budget(fc.p) - cost_bytes(k, steps)
    dyn = _Rollout(engine, u_hover)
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
    object or its bytes) to a request of ``k`` x ``steps``; :class:`~.convert.BadInput` if it is not one."""
    msg = convert.RawMultiArray(msg) if isinstance(msg, (bytes, bytearray, memoryview)) else msg
    data = np.asarray(msg.data, dtype=np.float32)
    n = k + 1 + state.STATE_DIM * steps
    if len(msg.layout.dim) != 1 or len(data) != n:
        raise convert.BadInput(f"costs answer of {len(data)} values in {len(msg.layout.dim)} dims, expected "
                               f"1 dim of {n} for {k} x {steps}")
    return data[:k], int(data[k]), data[k + 1:].reshape(steps, state.STATE_DIM), msg.layout.dim[0].label
