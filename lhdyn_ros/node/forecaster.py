"""predictor_node's logic without ROS: messages in, forecasts out, each refusal a :class:`Skip`.

:class:`Forecaster` holds the motor and plan state, the odometry ring (:class:`~.history.SampleRing`) and
its resets, makes the history window, the future controls and the candidate forecasts, and checks every
result is finite. Its methods take message objects (read by duck typing through :mod:`.convert`) and
times passed in by the caller, so it runs the same under rclpy, in a test, or in a replay script:
``now`` is a monotonic arrival time (s), ``clock_ns`` the node clock (ns). Each refusal is a
:class:`Skip` (a cause key for counters and diagnostics and one line of text); an accepted message that
still needs saying (a repaired quaternion, a restarted history) carries :class:`Note` s.

Controls, everywhere (plans, candidates, held motor speeds): control j of a sequence is commanded over
``[t + j·dt, t + (j+1)·dt)`` from the forecast time t (:func:`lhdyn_ros.engine.candidate_inputs`).
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import numpy as np

from .. import files, state
from ..data.motors import MotorInput
from ..errors import LhdynError, ModelError
from ..rollout import DEFAULT_DT
from . import convert
from .history import NotReady, SampleRing

#: longest accepted odometry header.frame_id (characters); it is copied into every published pose
MAX_FRAME_ID = 256
#: builtin_interfaces/Time seconds are int32: no forecast stamp may pass this
MAX_STAMP_NS = (2**31 - 1) * 1_000_000_000
#: consecutive future stamps that follow each other at the odometry rate: a clock that jumped forward
FUTURE_CONFIRM = 10


@dataclass(frozen=True)
class Skip:
    """A message or request not served: ``key`` (the ``count.`` key of /diagnostics), ``text`` (one line)."""

    key: str
    text: str
    error: bool = False  # ERROR level (the model's fault) rather than WARN


@dataclass(frozen=True)
class Note:
    """Something to report about an accepted message; ``status``: it also becomes the diagnostics status."""

    key: str
    text: str
    status: bool = False


@dataclass(frozen=True)
class Accepted:
    """An odometry sample in the history: its time ``t`` (s) and what to report about it."""

    t: float
    notes: tuple = ()


@dataclass(frozen=True)
class Forecast:
    """``states`` (T, 13) ``[p, v, q, w]`` of steps 1..T after ``stamp_ns``; compute start/end (perf_counter s)."""

    stamp_ns: int
    states: np.ndarray
    frame_id: str
    with_plan: bool
    compute: tuple = field(default=(0.0, 0.0))


@dataclass(frozen=True)
class CandidateRequest:
    """A checked ``~/candidates`` message: ``controls`` (K, T, 4) rad/s float64, ``rows`` (H, 17) the history
    it starts from, ending at odometry time ``t`` (s), ``label`` its first dim's label (echoed in the answer)."""

    controls: np.ndarray
    rows: np.ndarray
    label: str
    t: float = float("nan")


@dataclass(frozen=True)
class CandidateForecasts:
    """``states`` (K, T, 13) float32 for a ``~/candidates`` message whose first dim label is ``label``."""

    states: np.ndarray
    label: str


#: the share of candidate_memory_mb planned for a batch's arrays and buffers; the rest is the allocator's slack
CANDIDATE_MEMORY_PLANNED = 0.9


def candidate_bytes(k: int, steps: int) -> int:
    """Bytes a batch of ``k`` candidates of ``steps`` adds to candidate_node besides the engine's buffers:
    352 a (candidate, step), checked against the node's peak RSS by benchmarks/bench_candidates_load.py.
    The request (4 float32 controls, 16 bytes) in DDS's reader history (depth 4, 64) and as rclpy takes it
    (16); the float64 controls of the batch computing and of the one waiting (``candidate_pending``, 64);
    the float32 results (13 values, 52), the answer's bytes (52), rclpy's serialized message and DDS's
    writer history (depth 1) of it (104)."""
    request, answer = 4 * 4, 4 * state.STATE_DIM
    return k * steps * (4 * request + request + 2 * 2 * request + answer + answer + 2 * answer)


def max_candidate_steps(p: dict) -> int:
    """The largest K x T accepted (K <= ``max_candidates``, T <= 10 x ``horizon``, its arrays within
    :func:`candidate_budget`)."""
    return min(int(p["max_candidates"]) * 10 * int(p["horizon"]), candidate_budget(p) // candidate_bytes(1, 1))


def candidate_budget(p: dict) -> int:
    """Bytes planned for one candidate batch (arrays and engine buffers) under ``candidate_memory_mb``."""
    return int(CANDIDATE_MEMORY_PLANNED * int(p["candidate_memory_mb"]) * 2**20)


def release_large_blocks() -> None:
    """glibc: serve every allocation of 1 MiB or more with its own mapping, returned to the system when freed.
    Its default threshold rises to 32 MiB after the first large free, after which batch-sized arrays come
    from the heap and fragment it, so a process's peak memory would drift above ``candidate_memory_mb``."""
    try:
        import ctypes
        ctypes.CDLL("libc.so.6").mallopt(-3, 1 << 20)  # M_MMAP_THRESHOLD
    except (OSError, AttributeError):  # not glibc
        pass


def model_path(p: dict) -> str:
    """The checkpoint file of ``p["model_path"]``: a file, ``bundled`` or ``planner``
    (:func:`lhdyn_ros.resources.model_file`); empty: the bundled model."""
    from .. import resources
    return str(resources.model_file(p["model_path"]))


def model_digest(p: dict) -> str:
    """SHA-256 (hex) of the checkpoint file ``p["model_path"]`` (empty: the bundled model), "" if it cannot be
    read: candidate_node serves batches only with the very file predictor_node serves."""
    from ..files import file_sha256
    try:
        return file_sha256(model_path(p))
    except OSError:
        return ""


def load_engines(p: dict):
    """``(engine for the odometry forecasts, engine for candidate batches)`` of the checkpoint
    ``p["model_path"]`` (empty: the bundled model); :class:`~lhdyn_ros.errors.ModelError` if the node cannot
    serve it (see :func:`lhdyn_ros.engine.load_engine`; a history longer than the ring)."""
    from ..engine import ForecastEngine, load_engine

    path = model_path(p)
    engine, info = load_engine(path, mode=p["engine_mode"], wait=False)  # exact until the native form is built
    motor_input = MotorInput.from_dict((info.get("preprocessing") or {}).get("motors"))
    if not motor_input.serves(p["motor_units"]):
        raise ModelError(f"the model takes motor inputs in {motor_input.units}, the node's motor_units is "
                         f"{p['motor_units']}", path, hint=f"set motor_units:={motor_input.units}, or serve a "
                                                           f"model trained on {p['motor_units']}")
    if engine.history > int(p["ring_capacity"]):
        raise ModelError(f"config history {engine.history} is longer than ring_capacity {p['ring_capacity']}",
                         path, hint="raise ring_capacity or use a model with a shorter history")
    candidates = ForecastEngine(engine.model, info, mode=p["engine_mode"], max_buffer_bytes=candidate_budget(p),
                                wait=False, like=engine, threads=int(p["candidate_torch_threads"]))
    if motor_input.is_command:  # the model's thrust curve turns incoming commands into its rows
        engine.motor_input = candidates.motor_input = motor_input
    return engine, candidates


def build(p: dict, candidates: bool = False) -> Forecaster:
    """The forecaster of the parameters ``p``, its engines loaded and warmed up (``candidates``: the engine for
    candidate batches, with ``candidate_torch_threads`` and the checkpoint's digest checked against
    ``model_sha256``; else the one for the odometry forecasts, with ``torch_threads``); a model that cannot be
    served gives one without a model whose ``fatal`` says why (the node stays up and reports it)."""
    import torch
    torch.set_num_threads(int(p["candidate_torch_threads" if candidates else "torch_threads"]))
    path = model_path(p)
    try:
        if candidates and p["model_sha256"] and model_digest(p) != p["model_sha256"]:
            raise ModelError("the checkpoint was replaced since predictor_node loaded it", path,
                             hint="restart predictor_node to serve the new one")
        engines = load_engines(p)
        engines[1 if candidates else 0].warm_up(int(p["horizon"]), batch=16 if candidates else 1)
    except LhdynError as exc:
        return Forecaster(p, None, f"model: {exc.line()}; no forecasts until restarted with a valid model_path")
    except Exception as exc:  # anything torch raises on a damaged file
        return Forecaster(p, None, f"model: {path}: cannot load ({type(exc).__name__}: {exc}); no forecasts")
    return Forecaster(p, engines)


class Forecaster:
    """See the module docstring. ``p``: the node's parameter values (:mod:`.parameters`); ``engines``: the
    pair of :func:`load_engines`, or None when there is no model (``fatal`` says why): every forecast is
    then a :class:`Skip`. ``grid`` ``(H, dt)``: no engines, only the inputs and :meth:`history_rows` of that
    grid (a planner with its own dynamics)."""

    def __init__(self, p: dict, engines=None, fatal: str | None = None, grid: tuple | None = None):
        self.p = p
        self.engine, self.candidate_engine = engines if engines is not None else (None, None)
        self.fatal = fatal or (None if engines is not None or grid is not None else "no model")
        self.dt = self.engine.dt if self.engine is not None else DEFAULT_DT  # without a model: only logged
        self.history = self.engine.history if self.engine is not None else 1
        if grid is not None:  # inputs only (planner_node): history rows of H = grid[0] rows dt = grid[1] s apart
            self.history, self.dt = int(grid[0]), float(grid[1])
        self.horizon = int(p["horizon"])
        self.info = {"model": model_path(p)}  # for /diagnostics
        if self.engine is not None:
            from ..engine import StatusText
            self.info["engine"] = StatusText(self.engine)  # the mode in use and its load-time check, live
        self.ring = SampleRing(int(p["ring_capacity"]), float(p["reset_backwards_s"]))
        #: motor values -> rows: the node's units, or a command model's thrust curve (set by load_engines)
        self.motor_units = getattr(self.engine, "motor_input", None) or p["motor_units"]
        self.lock = threading.Lock()  # the ring and the motor state, between a node's threads
        self.u_last = None           # latest motor speeds (rad/s)
        self.u_arrival = None        # their arrival time
        self.plan = None             # (T, 4) rad/s
        self.plan_arrival = None
        self.odom_arrival = None     # arrival time of the newest accepted odometry
        self.odom_frame = ""
        self.newest_stamp_ns = 0
        self.last_forecast_t = None
        self._future = []            # (t, arrival) of consecutive future stamps
        self._row = np.empty(state.ROW_DIM)

    # ---------------------------------------------------------------------------------------- inputs
    def motors(self, msg, now: float) -> Skip | None:
        try:
            u = convert.motors_in(msg, self.motor_units)
        except convert.BadInput as exc:
            return Skip("motor_bad", f"{self.p['motor_topic']}: dropped motor message: {exc}")
        with self.lock:
            self.u_last, self.u_arrival = u, now
        return None

    def planned_controls(self, msg, now: float) -> Skip | None:
        try:
            plan = convert.multiarray_in(msg, (4,), self.motor_units, "~/planned_controls",
                                         max_lead=10 * self.horizon)
        except convert.BadInput as exc:
            return Skip("plan_bad", f"dropped planned controls: {exc}")
        self.plan, self.plan_arrival = plan, now
        return None

    def odometry(self, msg, now: float, clock_ns: int) -> Accepted | Skip:
        """Check, convert and store one odometry message."""
        topic = self.p["odom_topic"]
        notes = []
        try:
            t, x = convert.odometry_in(msg, self.p["twist_frame"], notes)
            stamp_ns = convert.stamp_to_ns(msg.header.stamp)
            if not 0 <= int(msg.header.stamp.nanosec) < 1_000_000_000:
                raise convert.BadInput(f"header.stamp.nanosec {msg.header.stamp.nanosec} is not below 1e9")
            last_ns = stamp_ns + int(round(self.horizon * self.dt * 1e9))
            if last_ns > MAX_STAMP_NS:
                raise convert.BadInput(f"stamp {stamp_ns * 1e-9:.3f} s: the forecast's stamps would pass the "
                                       "int32 seconds of builtin_interfaces/Time")
            frame = msg.header.frame_id
            if len(frame) > MAX_FRAME_ID:
                raise convert.BadInput(f"header.frame_id of {len(frame)} characters (limit {MAX_FRAME_ID})")
        except convert.BadInput as exc:
            return Skip("odom_bad", f"{topic}: dropped odometry: {exc}")
        reports = [Note("odom_repaired", f"{topic}: {n}") for n in notes]
        with self.lock:
            future = self._is_future(t, stamp_ns, now, clock_ns)
            if future:
                return Skip("odom_future", f"{topic}: dropped odometry: stamp {t:.6f} s is {future}")
            row = self._row
            row[:state.STATE_DIM] = x
            fresh = self.u_last is not None and now - self.u_arrival <= self.p["motor_stale_s"]
            row[state.U] = self.u_last if fresh else np.nan  # the history is kept, forecasts wait for motors
            result = self.ring.push(t, row)  # copies the row into the ring
            if result == "reset":
                reports.append(Note("odom_clock_reset", f"{topic}: stamp jumped back more than "
                                    f"{self.p['reset_backwards_s']} s: history restarted", status=True))
                self.last_forecast_t = None
            elif result is not None:
                return Skip("odom_backwards", f"{topic}: dropped odometry: {result}")
            if self._future:
                reports.append(Note("odom_clock_jump", f"{topic}: {len(self._future)} stamps in a row ahead of "
                                    "the history at the odometry rate: taken as a clock jump", status=True))
                self._future = []
            self.odom_arrival = now
            self.odom_frame = frame
            self.newest_stamp_ns = stamp_ns
        return Accepted(t, tuple(reports))

    def _is_future(self, t: float, stamp_ns: int, now: float, clock_ns: int) -> str:
        """Why stamp ``t`` is too far in the future to adopt ('' if it is not): more than ``future_stamp_s``
        ahead of the node clock and of the newest stamp advanced by the time since it arrived. A run of
        ``FUTURE_CONFIRM`` such stamps that follow each other at that rate is a forward clock jump: adopted."""
        tol = float(self.p["future_stamp_s"])
        last = self.ring.newest_t
        if last is None or stamp_ns <= clock_ns + tol * 1e9:
            self._future = []
            return ""
        ahead = (t - last) - (now - self.odom_arrival)
        if ahead <= tol:
            self._future = []
            return ""
        if self._future:
            t_prev, a_prev = self._future[-1]
            if not 0 < t - t_prev <= (now - a_prev) + tol:
                self._future = []
        self._future.append((t, now))
        if len(self._future) >= FUTURE_CONFIRM:
            return ""
        return (f"{ahead:.3f} s ahead of the odometry rate and {(stamp_ns - clock_ns) * 1e-9:.3f} s ahead of the "
                f"node clock (limit future_stamp_s {tol} s)")

    # -------------------------------------------------------------------------------------- forecast
    def rate_limited(self, t: float) -> bool:
        """Whether a forecast at odometry time ``t`` is too soon after the last one (``max_forecast_rate_hz``)."""
        last = self.last_forecast_t
        return last is not None and t - last < 0.8 / float(self.p["max_forecast_rate_hz"])

    def history_rows(self, t_end, now: float) -> np.ndarray | Skip:
        """(H, 17) rows ending at ``t_end`` (a new array) or why not."""
        if self.fatal is not None:
            return Skip("no_model", self.fatal, error=True)
        if t_end is None:
            return Skip("no_odom", f"{self.p['odom_topic']}: no odometry received yet")
        try:
            with self.lock:
                rows = self.ring.window(t_end, self.history, self.dt, float(self.p["max_gap_s"]))
        except NotReady as exc:
            return Skip("not_ready", f"no forecast: {exc}")
        if not np.all(np.isfinite(rows[:, state.U])):
            cause = ("no motor speeds received yet on " if self.u_last is None else
                     f"motor speeds older than {self.p['motor_stale_s']} s on ")
            return Skip("motor_stale", f"no forecast: {cause}{self.p['motor_topic']}")
        return rows

    def future_controls(self, rows: np.ndarray, now: float):
        """``(future controls (T, 4) for the engine, whether a plan was used)``; a fresh plan's step 0 is
        written into ``rows[-1]`` (the control convention of the module docstring), else the last motor
        speeds are held."""
        T, plan = self.horizon, self.plan
        if plan is not None and now - self.plan_arrival <= self.p["planned_controls_timeout_s"]:
            seq = plan[:T] if len(plan) >= T else np.concatenate([plan, np.repeat(plan[-1:], T - len(plan), 0)])
            rows[-1, state.U] = seq[0]
            return np.concatenate([seq[1:], seq[-1:]]), True
        return np.repeat(rows[-1:, state.U], T, axis=0), False

    def forecast(self, t_end, now: float) -> Forecast | Skip:
        """The forecast from odometry time ``t_end`` (the newest accepted sample's)."""
        rows = self.history_rows(t_end, now)
        if isinstance(rows, Skip):
            return rows
        fut, with_plan = self.future_controls(rows, now)
        t0 = time.perf_counter()
        out = self.engine.forecast(rows, fut)
        t1 = time.perf_counter()
        if not np.all(np.isfinite(out)):
            return self._model_fault("forecast")
        self.last_forecast_t = t_end
        return Forecast(self.newest_stamp_ns, out, self.p["frame_id"] or self.odom_frame, with_plan, (t0, t1))

    def timer_forecast(self, now: float) -> Forecast | Skip:
        """publish_mode 'rate': the forecast from the newest odometry, unless it is stale."""
        if self.odom_arrival is None:
            return Skip("no_odom", f"{self.p['odom_topic']}: no odometry received yet")
        if now - self.odom_arrival > self.p["odom_stale_s"]:
            return Skip("odom_stale", f"{self.p['odom_topic']}: no odometry for more than {self.p['odom_stale_s']} s")
        return self.forecast(self.ring.newest_t, now)

    def _model_fault(self, what: str) -> Skip:
        # every input was checked finite (odometry, motors, plans, candidates): the model diverged
        return Skip("forecast_nonfinite", f"{what} not finite from finite inputs: the model "
                    f"({self.p['model_path'] or 'bundled'}) diverges on this state; not published", error=True)

    def candidate_layout(self, msg, need=candidate_bytes) -> tuple | Skip:
        """``(K, T)`` of a ``~/candidates`` message from its layout alone (cheap: no data read), or why not;
        ``need(K, T)``: the bytes its answer adds besides the engine's buffers (:func:`candidate_bytes`)."""
        if self.engine is None:
            return Skip("no_model", f"candidates ignored: {self.fatal}", error=True)
        dims = [int(d.size) for d in msg.layout.dim]
        if len(dims) != 3:
            return Skip("candidates_bad", f"dropped candidates: layout has {len(dims)} dims, expected 3 (K, T, 4)")
        k, steps = dims[0], dims[1]
        if not 1 <= steps <= 10 * self.horizon:
            return Skip("candidates_bad", f"dropped candidates: {steps} steps out of range 1..{10 * self.horizon}")
        if not 1 <= k <= int(self.p["max_candidates"]):
            return Skip("candidates_bad", f"dropped candidates: {k} candidates, the limit is max_candidates "
                        f"{self.p['max_candidates']}")
        if need(k, steps) + self.candidate_engine.buffer_bytes(1, steps) > candidate_budget(self.p):
            return Skip("candidates_too_large", f"dropped candidates: {k} x {steps} steps needs "
                        f"{need(k, steps) / 2**20:.0f} MiB for its controls and results (with their DDS "
                        f"copies) alone, over candidate_memory_mb {self.p['candidate_memory_mb']} MiB")
        return k, steps

    def candidate_request(self, msg, now: float, need=candidate_bytes, t_end: float | None = None
                          ) -> CandidateRequest | Skip:
        """A ``~/candidates`` message checked (layout, values; ``need``: as :meth:`candidate_layout`) with the
        history it starts from: the newest odometry's, now (``t_end``: the window ending at that odometry
        time instead, s). ``msg``: a message object or its serialized bytes,
        read in place (:class:`~.convert.RawMultiArray`; rclpy's conversion of a large message holds the GIL
        for ~10 ms)."""
        try:
            msg = convert.RawMultiArray(msg) if isinstance(msg, (bytes, bytearray, memoryview)) else msg
        except convert.BadInput as exc:
            return Skip("candidates_bad", f"dropped candidates: {exc}")
        layout = self.candidate_layout(msg, need)
        if isinstance(layout, Skip):
            return layout
        try:
            controls = convert.multiarray_in(msg, (layout[1], 4), self.motor_units, "~/candidates",
                                             max_lead=int(self.p["max_candidates"]))
        except convert.BadInput as exc:
            return Skip("candidates_bad", f"dropped candidates: {exc}")
        t = self.ring.newest_t if t_end is None else t_end
        rows = self.history_rows(t, now)
        if isinstance(rows, Skip):
            return Skip("candidates_not_ready", f"dropped candidates: {rows.text}", rows.error)
        return CandidateRequest(controls, rows, msg.layout.dim[0].label or "candidate", t)

    def compute_candidates(self, req: CandidateRequest, out: np.ndarray | None = None) -> CandidateForecasts | Skip:
        """The forecasts of a checked request (:meth:`candidate_request`); ``out``: a float32 (K, T, 13) array
        to write them into. Results that are not all finite are refused (ERROR, ``forecast_nonfinite``)."""
        k, steps = req.controls.shape[:2]
        if out is None:
            out = np.empty((k, steps, state.STATE_DIM), dtype=np.float32)
        engine = self.candidate_engine  # the rest of the budget for its buffers: computed in that many parts
        engine.max_buffer_bytes = candidate_budget(self.p) - candidate_bytes(k, steps)
        engine.forecast_candidates(req.rows, req.controls, out=out)
        if not np.all(np.isfinite(out)):
            return self._model_fault("candidate forecasts")
        return CandidateForecasts(out, req.label)

    def candidates(self, msg, now: float, out: np.ndarray | None = None) -> CandidateForecasts | Skip:
        """:meth:`candidate_request` then :meth:`compute_candidates`: a message's forecasts, or why not."""
        req = self.candidate_request(msg, now)
        return req if isinstance(req, Skip) else self.compute_candidates(req, out)


class Trace:
    """Benchmarks: the timing of the last ``maxlen`` forecasts (odometry stamp ns; callback start, compute
    start and end, published, perf_counter s), written to an .npz (``stamp_ns`` (N,), ``times`` (N, 4))."""

    def __init__(self, path: str, maxlen: int = 100_000):
        from collections import deque
        self.path, self.rows = path, deque(maxlen=maxlen)

    def add(self, stamp_ns: int, callback_start: float, compute: tuple, published: float) -> None:
        self.rows.append((stamp_ns, callback_start, compute[0], compute[1], published))

    def write(self) -> None:
        """Write the trace atomically (:func:`lhdyn_ros.files.write_atomic`); ``.npz`` is appended to a path
        without it, as :func:`numpy.savez` does."""
        if self.rows:
            rows = list(self.rows)
            path = self.path if str(self.path).endswith(".npz") else f"{self.path}.npz"

            def save(tmp):
                with open(tmp, "wb") as fh:  # a file object: np.savez would append .npz to the temporary name
                    np.savez(fh, stamp_ns=np.array([r[0] for r in rows], dtype=np.int64),
                             times=np.array([r[1:] for r in rows], dtype=float))

            files.write_atomic(path, save)
