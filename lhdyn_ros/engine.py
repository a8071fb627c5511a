"""The forecast engine: 60-step coupled rollouts of a trained model, fast, for the node and ``lhdyn evaluate``.

``ForecastEngine(model, info, mode)`` has one call, :meth:`ForecastEngine.forecast`: history rows
``(K, H, 17)`` (layout of :mod:`lhdyn_ros.state`, u in rad/s) and future controls ``(K, T, 4)`` (rad/s, the
controls of steps ``k .. k+T-1`` as in :func:`lhdyn_ros.rollout.unroll`) -> ``(K, T, 13)`` states
``[p, v, q, w]`` for steps ``k .. k+T-1``, coupled protocol (each network reads the other's predictions).
:meth:`ForecastEngine.forecast_candidates` takes one history and K control sequences in the planners'
convention instead (:func:`candidate_inputs`: control j acts over ``[t + j·dt, t + (j+1)·dt)``).

Modes:

- ``exact``: the model's own modules on a sliding view of one preallocated row buffer; the same arithmetic
  as the eager reference :func:`lhdyn_ros.rollout.unroll`, so it equals it to float rounding (tested to
  1e-5). Works for every encoder and predictor type.
- ``fast`` (TCN encoders with H >= RF, any predictor type; other models fall back to ``exact``): the
  *native form*. The forecast is written with the model's own methods in streamed form
  (:meth:`lhdyn_ros.model.DynamicsModel.observe` once, :meth:`~lhdyn_ros.model.DynamicsModel.push` of the
  window's last RF - 1 rows, then :func:`lhdyn_ros.rollout.stream_step` T times: each step computes the
  newest column of every TCN level from cached older columns), traced to ATen graphs at batch 1 and
  :data:`TILE` and lowered to C by :mod:`lhdyn_ros.lowering`, which a C compiler builds into a shared
  library run through ``ctypes``: one call per forecast, no Python or torch dispatch per step. A batch runs
  in tiles of :data:`TILE` samples (a remainder as one padded tile, or sample by sample when it is small);
  :meth:`ForecastEngine.forecast_candidates` (one history, K control sequences) observes and pushes the
  shared history once and steps every tile from copies of its caches. So the
  engine holds no second copy of the prior, the observer, the TCN step or the state update: a change to
  the model's code changes the native form too (tested). The library is built in the background and
  cached (:func:`lhdyn_ros.lowering.cache_dir`; keyed by the C source, the compiler flags and the CPU),
  the traced form too (keyed by the model's tensors and the source of the modules that define its math);
  until it is ready the engine forecasts in ``exact`` mode and :attr:`ForecastEngine.status` says so.
  Before use it is checked against :func:`lhdyn_ros.rollout.unroll` on a probe; on disagreement the
  engine stays ``exact`` and its status says why.

Inputs may be NumPy arrays or torch tensors; the result has the same kind (NumPy float64 / torch float32).
"""
from __future__ import annotations

import subprocess
import time

import numpy as np
import torch

from . import files, rollout, state
from . import quaternion as quat

MODES = ("fast", "exact")
#: samples per call of the batched native function (a multiple of the matmul's row block, lowering.MR)
TILE = 24
#: a remainder of this many samples or more runs as one padded tile, a smaller one sample by sample (the
#: batch-1 function costs about twice a tile's time per sample)
PAD_FROM = TILE // 2
#: the agreement the load-time check asks of the native form against :func:`lhdyn_ros.rollout.unroll`
CHECK_ATOL, CHECK_RTOL = 1e-4, 1e-4


def streamable(cfg) -> bool:
    """Whether a model streams (:func:`lhdyn_ros.rollout.stream_step`): TCN encoders and a history that
    holds the receptive field (a shorter window is zero-padded, which a stream does not do)."""
    return cfg.encoder == "tcn" and int(cfg.history) >= cfg.receptive_field


class _Graphs:
    """The model's streamed forecast as three traced graphs at batch ``batch`` (see :mod:`.lowering`):
    ``observe`` (history -> start rows, disturbance; observer models only), ``push`` (a history row into
    the TCN caches) and ``step`` (:func:`lhdyn_ros.rollout.stream_step`)."""

    def __init__(self, model, batch: int, suffix: str):
        from . import lowering

        cfg = model.cfg
        H = int(cfg.history)
        self.observer = rollout.observes(model)
        g = torch.Generator().manual_seed(0)
        hist = torch.randn(batch, H, state.ROW_DIM, generator=g)
        hist[..., state.Q] = quat.normalize(hist[..., state.Q])
        hist[..., state.U] = 500.0
        caches = model.stream_state(batch)
        self.caches = [tuple(c.shape[1:]) for c in caches]
        n = len(caches)
        row, u = hist[:, -1], hist[:, -1, state.U]

        def push(row, *c):
            return tuple(model.push(list(c), model.features(row))[2])

        def step(row, u_next, *rest):
            nxt, c = rollout.stream_step(model, row, u_next, list(rest[:n]), rest[n] if self.observer else None)
            return (nxt, *c)

        fns = []
        if self.observer:
            fns.append(lowering.CFunction(lowering.trace(lambda h: model.observe(h), hist), f"observe{suffix}"))
        dist = [model.observe(hist)[1]] if self.observer else []
        fns.append(lowering.CFunction(lowering.trace(push, row, *caches), f"push{suffix}"))
        fns.append(lowering.CFunction(lowering.trace(step, row, u, *caches, *dist), f"step{suffix}"))
        self.functions = fns
        self.consts = [f.consts for f in fns]
        self.ws = max(f.ws_floats for f in fns)

    def driver(self, name: str, batch: int, history: int, rf: int, suffix: str) -> str:
        """The exported C function: tiles of ``batch`` samples, each observed, its last ``rf - 1`` history rows
        pushed and then stepped T times (writes ``out`` (tiles * batch, T, 13))."""
        B, H, R, S = batch, history, state.ROW_DIM, state.STATE_DIM
        cache_sizes = [B * a * b for a, b in self.caches]
        offs, o = [], 0
        for size in cache_sizes:
            offs.append(o)
            o += size
        total = o
        ca = ", ".join(f"ca + {x}" for x in offs)
        cb = ", ".join(f"cb + {x}" for x in offs)
        obs = (f"observe{suffix}(KO, gws, h, rows, dist);" if self.observer
               else f"memcpy(rows, h, sizeof(float) * {B * H * R});")
        dist_arg = ", dist" if self.observer else ""
        tables = ("const float *const *KO, " if self.observer else "") + \
            "const float *const *KP, const float *const *KS"
        return f"""
void {name}(long tiles, long T, const float *hist, const float *fut, float *out, {tables}, float *ws)
{{
    float *rows = ws, *dist = rows + {B * H * R}, *ca = dist + {B * 3}, *cb = ca + {total};
    float *row = cb + {total}, *row2 = row + {B * R}, *u = row2 + {B * R}, *gws = u + {B * 4 + 16};
    (void)dist;
    for (long t = 0; t < tiles; t++) {{
        const float *h = hist + t * {B * H * R};
        const float *f = fut + t * {B} * T * 4;
        float *o = out + t * {B} * T * {S};
        {obs}
        memset(ca, 0, sizeof(float) * {total});
        for (long j = {H - rf}; j < {H - 1}; j++) {{
            for (long b = 0; b < {B}; b++) memcpy(row + b * {R}, rows + (b * {H} + j) * {R}, sizeof(float) * {R});
            push{suffix}(KP, gws, row, {ca}, {cb});
            float *sw = ca; ca = cb; cb = sw;
        }}
        for (long b = 0; b < {B}; b++) memcpy(row + b * {R}, rows + (b * {H} + {H - 1}) * {R}, sizeof(float) * {R});
        for (long i = 0; i < T; i++) {{
            for (long b = 0; b < {B}; b++) memcpy(u + b * 4, f + (b * T + i) * 4, sizeof(float) * 4);
            step{suffix}(KS, gws, row, u, {ca}{dist_arg}, row2, {cb});
            float *sw = ca; ca = cb; cb = sw;
            sw = row; row = row2; row2 = sw;
            for (long b = 0; b < {B}; b++) memcpy(o + (b * T + i) * {S}, row + b * {R}, sizeof(float) * {S});
        }}
    }}
}}

long {name}_ws(void) {{ return {B * H * R + B * 3 + 2 * total + 3 * B * R + B * 4 + 16 + 16} + {self.ws}; }}
"""


def _candidate_driver(one: _Graphs, tile: _Graphs, history: int, rf: int) -> str:
    """The exported C function for candidates (:meth:`ForecastEngine.forecast_candidates`): one history,
    observed and its last ``rf - 1`` rows pushed once at batch 1 (the observer reads the history's last row
    but not its motor speeds, so this part is the same for every candidate: the load-time check holds it to
    the per-candidate rollout), then tiles of :data:`TILE` candidates, each starting from those caches with
    its own first control, stepped T times (writes ``out`` (tiles * TILE, T, 13))."""
    B, H, R, S, U = TILE, history, state.ROW_DIM, state.STATE_DIM, state.U.start
    sizes = [a * b for a, b in one.caches]
    offs1, offs_t, o1, ot = [], [], 0, 0
    for size in sizes:
        offs1.append(o1)
        offs_t.append(ot)
        o1, ot = o1 + size, ot + B * size
    total1, total_t = o1, ot
    c1a = ", ".join(f"c1a + {x}" for x in offs1)
    c1b = ", ".join(f"c1b + {x}" for x in offs1)
    ca = ", ".join(f"ca + {x}" for x in offs_t)
    cb = ", ".join(f"cb + {x}" for x in offs_t)
    fill = "\n".join(f"            for (long b = 0; b < {B}; b++) memcpy(ca + {ot_} + b * {n}, c1a + {o1_}, "
                     f"sizeof(float) * {n});" for ot_, o1_, n in zip(offs_t, offs1, sizes))
    obs = "observe_1(KO, gws, hist, rows, dist1);" if one.observer else \
        f"memcpy(rows, hist, sizeof(float) * {H * R});"
    dist_arg = ", dist" if one.observer else ""
    tables = ("const float *const *KO, " if one.observer else "") + "const float *const *KP, const float *const *KS"
    return f"""
void lhdyn_candidates_t(long tiles, long T, const float *hist, const float *u0, const float *fut, float *out,
                        {tables}, float *ws)
{{
    float *rows = ws, *dist1 = rows + {H * R}, *c1a = dist1 + 16, *c1b = c1a + {total1}, *row1 = c1b + {total1};
    float *dist = row1 + {R + 15}, *ca = dist + {B * 3}, *cb = ca + {total_t}, *row = cb + {total_t};
    float *row2 = row + {B * R}, *u = row2 + {B * R}, *gws = u + {B * 4 + 16};
    (void)dist; (void)dist1;
    {obs}
    memset(c1a, 0, sizeof(float) * {total1});
    for (long j = {H - rf}; j < {H - 1}; j++) {{
        memcpy(row1, rows + j * {R}, sizeof(float) * {R});
        push_1(KP, gws, row1, {c1a}, {c1b});
        float *sw = c1a; c1a = c1b; c1b = sw;
    }}
    for (long b = 0; b < {B}; b++) memcpy(dist + b * 3, dist1, sizeof(float) * 3);
    for (long t = 0; t < tiles; t++) {{
        const float *f = fut + t * {B} * T * 4;
        float *o = out + t * {B} * T * {S};
{fill}
        for (long b = 0; b < {B}; b++) {{
            memcpy(row + b * {R}, rows + {(H - 1) * R}, sizeof(float) * {R});
            memcpy(row + b * {R} + {U}, u0 + (t * {B} + b) * 4, sizeof(float) * 4);
        }}
        for (long i = 0; i < T; i++) {{
            for (long b = 0; b < {B}; b++) memcpy(u + b * 4, f + (b * T + i) * 4, sizeof(float) * 4);
            step_t(KS, gws, row, u, {ca}{dist_arg}, row2, {cb});
            float *sw = ca; ca = cb; cb = sw;
            sw = row; row = row2; row2 = sw;
            for (long b = 0; b < {B}; b++) memcpy(o + (b * T + i) * {S}, row + b * {R}, sizeof(float) * {S});
        }}
    }}
}}

long lhdyn_candidates_t_ws(void) {{ return {H * R + 16 + 2 * total1 + R + 15 + B * 3 + 2 * total_t + 2 * B * R
                                          + B * 4 + 16 + 16} + {max(one.ws, tile.ws)}; }}
"""


class _Native:
    """The compiled form of a streamable model (see the module docstring): the C source of its traced
    graphs at batch 1 and :data:`TILE`, built in the background (:func:`lowering.start_build`) and cached;
    :meth:`poll` loads it once built; :meth:`forecast` runs it."""

    def __init__(self, model):
        from . import lowering

        cfg = model.cfg
        H, rf = int(cfg.history), cfg.receptive_field
        t0 = time.perf_counter()
        traced = lowering.cache_dir() / f"trace_{_model_key(model)}.npz"
        try:
            with np.load(traced) as z:
                src = str(z["source"])
                consts = {key: [[z[f"{key}_{g}_{i}"] for i in range(int(n))] for g, n in enumerate(z[f"{key}_n"])]
                          for key in ("1", "t")}
        except (OSError, KeyError, ValueError):
            one, tile = _Graphs(model, 1, "_1"), _Graphs(model, TILE, "_t")
            src = lowering.module_source(one.functions + tile.functions,
                                         one.driver("lhdyn_forecast_1", 1, H, rf, "_1")
                                         + tile.driver("lhdyn_forecast_t", TILE, H, rf, "_t")
                                         + _candidate_driver(one, tile, H, rf))
            consts = {"1": one.consts, "t": tile.consts}
            arrays = {f"{key}_{g}_{i}": a for key, c in consts.items() for g, graph in enumerate(c)
                      for i, a in enumerate(graph)}
            arrays.update({f"{key}_n": np.array([len(graph) for graph in c]) for key, c in consts.items()})

            def save(tmp):
                with open(tmp, "wb") as f:  # a file object: np.savez appends .npz to a name without it
                    np.savez(f, source=np.array(src), **arrays)
            files.write_atomic(traced, save)
        self.consts = consts
        self.trace_s = time.perf_counter() - t0
        self.source = src
        self.path, self.proc = lowering.start_build(src)
        self.started = time.perf_counter()
        self.lib = None
        self.error = None

    def poll(self, wait: float | None = 0.0) -> bool:
        """Whether the library is loaded (after waiting up to ``wait`` s for the compiler; None: no limit)."""
        if self.lib is not None or self.error is not None:
            return self.lib is not None
        if self.proc is not None:
            try:
                self.proc.wait(timeout=wait)
            except subprocess.TimeoutExpired:
                return False
            if self.proc.returncode != 0:
                err = self.proc.stderr.read().decode(errors="replace").strip().splitlines()
                self.error = f"compiler failed: {err[-1] if err else self.proc.returncode}"
                return False
        self._load()
        return self.lib is not None

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()

    def _load(self) -> None:
        import ctypes

        lib = ctypes.CDLL(str(self.path))
        self.fns = {}
        for key in ("1", "t"):
            fn = getattr(lib, f"lhdyn_forecast_{key}")
            fn.restype = None
            size = getattr(lib, f"lhdyn_forecast_{key}_ws")
            size.restype = ctypes.c_long
            arrays = [[np.ascontiguousarray(a, dtype=np.float32) for a in consts] for consts in self.consts[key]]
            tables = [(ctypes.c_void_p * max(1, len(a)))(*[x.ctypes.data for x in a]) for a in arrays]
            fn.argtypes = [ctypes.c_long, ctypes.c_long] + [ctypes.c_void_p] * (3 + len(tables) + 1)
            self.fns[key] = (fn, int(size()), arrays, tables)
        fn = lib.lhdyn_candidates_t
        fn.restype = None
        size = lib.lhdyn_candidates_t_ws
        size.restype = ctypes.c_long
        one, tile = self.fns["1"], self.fns["t"]  # batch 1's observer and push, the tile's step
        arrays, tables = one[2][:-1] + tile[2][-1:], one[3][:-1] + tile[3][-1:]
        fn.argtypes = [ctypes.c_long, ctypes.c_long] + [ctypes.c_void_p] * (4 + len(tables) + 1)
        self.fns["c"] = (fn, int(size()), arrays, tables)
        self.lib = lib

    def run(self, key: str, ws: np.ndarray, hist: np.ndarray, fut: np.ndarray, out: np.ndarray) -> None:
        """``hist`` (n, H, 17), ``fut`` (n, T, 4), ``out`` (n, T, 13): contiguous float32, n a multiple of the
        function's batch; ``ws`` its workspace (one per caller and thread)."""
        fn, _, _, tables = self.fns[key]
        tiles = hist.shape[0] // (1 if key == "1" else TILE)
        fn(tiles, fut.shape[1], hist.ctypes.data, fut.ctypes.data, out.ctypes.data, *tables, ws.ctypes.data)

    def forecast(self, hist: np.ndarray, fut: np.ndarray, threads: int = 1, spaces: dict | None = None) -> np.ndarray:
        """(K, H, 17), (K, T, 4) contiguous float32 -> (K, T, 13) float32. Whole tiles of :data:`TILE` run
        through the batched function; a remainder of at least :data:`PAD_FROM` samples runs as one more tile,
        padded with copies of its last sample, a smaller one through the batch-1 function. ``threads`` 2
        splits the tiles over two threads (the library runs without the GIL); ``spaces``: the caller's
        workspaces, by function and thread."""
        spaces = {} if spaces is None else spaces

        def run(key, thread, h, f, o):
            ws = spaces.get((key, thread))
            if ws is None:
                ws = spaces[(key, thread)] = np.zeros(self.fns[key][1], dtype=np.float32)
            self.run(key, ws, h, f, o)

        k = hist.shape[0]
        out = np.empty((k, fut.shape[1], state.STATE_DIM), dtype=np.float32)
        full = k // TILE * TILE
        jobs = []  # (key, samples it costs, hist, fut, out)
        if full:
            halves = [0, full // TILE // 2 * TILE, full] if threads > 1 and full >= 2 * TILE else [0, full]
            jobs += [("t", hi - lo, hist[lo:hi], fut[lo:hi], out[lo:hi]) for lo, hi in zip(halves, halves[1:])]
        rest = k - full
        padded = None
        if rest >= PAD_FROM:
            pick = np.minimum(np.arange(full, full + TILE), k - 1)
            padded = np.empty((TILE, fut.shape[1], state.STATE_DIM), dtype=np.float32)
            jobs.append(("t", TILE, np.ascontiguousarray(hist[pick]), np.ascontiguousarray(fut[pick]), padded))
        elif rest:
            jobs.append(("1", 2 * rest, hist[full:], fut[full:], out[full:]))
        if threads > 1 and len(jobs) > 1:  # the larger share on this thread, the rest on the other
            load = [0, 0]
            mine, other = [], []
            for job in sorted(jobs, key=lambda j: -j[1]):
                side = 0 if load[0] <= load[1] else 1
                load[side] += job[1]
                (mine if side == 0 else other).append(job)
            with _pool() as pool:
                pending = [pool.submit(run, j[0], 1, *j[2:]) for j in other]
                for j in mine:
                    run(j[0], 0, *j[2:])
                for f in pending:
                    f.result()
        else:
            for j in jobs:
                run(j[0], 0, *j[2:])
        if padded is not None:
            out[full:] = padded[:rest]
        return out


    def candidates(self, hist: np.ndarray, u0: np.ndarray, fut: np.ndarray, threads: int = 1,
                   spaces: dict | None = None) -> np.ndarray:
        """One history (H, 17), each candidate's first control (K, 4) and the rest (K, T, 4) (the convention
        of :func:`candidate_inputs`), contiguous float32 -> (K, T, 13) float32: whole tiles and a padded last
        one (at least :data:`PAD_FROM` candidates) through the candidate function, a smaller remainder
        through :meth:`forecast`. ``threads`` 2: the tiles split over two threads."""
        spaces = {} if spaces is None else spaces
        k, steps = fut.shape[0], fut.shape[1]
        out = np.empty((k, steps, state.STATE_DIM), dtype=np.float32)
        tiles = k // TILE + (1 if k % TILE >= PAD_FROM else 0)
        n = tiles * TILE
        if n > k:  # the last tile padded with copies of the last candidate
            pick = np.minimum(np.arange(n), k - 1)
            u0, fut = np.ascontiguousarray(u0[pick]), np.ascontiguousarray(fut[pick])
        res = out[:n] if n <= k else np.empty((n, steps, state.STATE_DIM), dtype=np.float32)

        def run(thread, lo, hi):
            fn, size, _, tables = self.fns["c"]
            ws = spaces.get(("c", thread))
            if ws is None:
                ws = spaces[("c", thread)] = np.zeros(size, dtype=np.float32)
            fn((hi - lo) // TILE, steps, hist.ctypes.data, u0[lo:].ctypes.data, fut[lo:].ctypes.data,
               res[lo:].ctypes.data, *tables, ws.ctypes.data)

        if threads > 1 and tiles >= 2:
            half = tiles // 2 * TILE
            with _pool() as pool:
                other = pool.submit(run, 1, half, n)
                run(0, 0, half)
                other.result()
        elif tiles:
            run(0, 0, n)
        if n > k:
            out[:] = res[:k]
        done = min(n, k)
        if done < k:  # a few candidates left: one by one
            h = np.repeat(hist[None], k - done, axis=0)
            h[:, -1, state.U] = u0[done:]
            out[done:] = self.forecast(h, np.ascontiguousarray(fut[done:]), threads, spaces)
        return out


def _model_key(model) -> str:
    """Digest of what the traced form depends on: the model's config and tensors, and the source of the
    modules that define its math and its lowering (a change to any of them traces anew)."""
    import hashlib
    import json
    from pathlib import Path

    h = hashlib.sha256(json.dumps(model.cfg.to_dict(), sort_keys=True).encode())
    h.update(torch.__version__.encode())
    for name, t in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().contiguous().cpu().numpy().tobytes())
    here = Path(__file__).resolve().parent
    for mod in ("model.py", "baselines.py", "rollout.py", "quaternion.py", "state.py", "lowering.py", "engine.py"):
        h.update((here / mod).read_bytes())
    return h.hexdigest()[:24]


def _pool():
    from concurrent.futures import ThreadPoolExecutor
    return ThreadPoolExecutor(max_workers=2)


def _probe(history: int, batch: int = TILE + 1, steps: int = 8):
    """A history and controls for the load-time check: varied states, motor speeds about hover."""
    g = torch.Generator().manual_seed(0)
    hist = torch.zeros(batch, history, state.ROW_DIM)
    hist[..., state.V] = torch.randn(batch, 1, 3, generator=g)
    hist[..., state.W] = torch.randn(batch, 1, 3, generator=g)
    hist[..., state.Q] = quat.normalize(torch.randn(batch, 1, 4, generator=g))
    hist[..., state.U] = 500.0 + 20.0 * torch.randn(batch, history, 4, generator=g)
    hist += 0.01 * torch.randn(hist.shape, generator=g)
    fut = 500.0 + 20.0 * torch.randn(batch, steps, 4, generator=g)
    return hist, fut


class StatusText:
    """``str()`` is the engine's :attr:`ForecastEngine.status` now (for a diagnostics value that follows it)."""

    def __init__(self, engine):
        self.engine = engine

    def __str__(self) -> str:
        return self.engine.status

    __repr__ = __str__


class BufferLimit(ValueError):
    """A forecast whose buffers would exceed the engine's byte bound (``str(exc)`` names the bound)."""


def candidate_inputs(history_rows, controls):
    """One history ``(H', 17)`` and K candidate control sequences ``(K, T, 4)`` -> the ``(K, H', 17)``
    rows and ``(K, T, 4)`` future controls of :meth:`ForecastEngine.forecast`.

    The candidate convention (engine, node and ``~/candidates`` alike): ``controls[:, j]`` is the control
    commanded over ``[t + j·dt, t + (j+1)·dt)``, t the time of the history's last row. So ``controls[:, 0]``
    replaces that row's motor speeds (it produces forecast step 1), ``controls[:, j]`` produces step j + 1,
    and the last one is held for step T. NumPy or torch, the kind of ``controls``.
    """
    if isinstance(controls, np.ndarray):
        hist = np.repeat(np.asarray(history_rows, dtype=np.float64)[None], len(controls), axis=0)
        fut = np.concatenate([controls[:, 1:], controls[:, -1:]], axis=1)
    else:
        hist = torch.as_tensor(history_rows, dtype=torch.float32).unsqueeze(0).repeat(controls.shape[0], 1, 1)
        fut = torch.cat([controls[:, 1:], controls[:, -1:]], dim=1)
    hist[:, -1, state.U] = controls[:, 0]
    return hist, fut


class ForecastEngine:
    """Coupled multi-step forecasts of one model; see the module docstring.

    The step dt (s) is the model's (``model.cfg.dt``, which :func:`lhdyn_ros.checkpoint.load_model` checks
    against the checkpoint's preprocessing). ``max_buffer_bytes``: the bound on the memory one call may
    hold (a forecast that alone needs more raises :class:`BufferLimit`; None: unbounded), the exact mode's
    kept buffers included (least recently used shapes are freed first). ``wait``: block until the native
    form is built and checked (else forecasts run in ``exact`` mode until it is, see :attr:`status`).
    ``threads``: how many threads a batch is split over (the native form only). One engine is not for
    concurrent calls: give each thread its own (they share the model's weights).
    """

    def __init__(self, model, info: dict | None = None, mode: str = "fast",
                 max_buffer_bytes: int | None = None, wait: bool = True, threads: int = 1,
                 like: ForecastEngine | None = None):
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, not {mode!r}")
        self.model = model.eval()
        self.cfg = model.cfg
        self.dt = float(self.cfg.dt)
        self.history = int(self.cfg.history)
        self.threads = int(threads)
        self.requested = mode
        self.max_buffer_bytes = None if max_buffer_bytes is None else int(max_buffer_bytes)
        self._buffers: dict = {}  # (batch, steps) -> tensors of the exact mode, least recently used first
        self._native = None
        self._status = "exact (asked for)" if mode == "exact" else \
            f"exact ({self.cfg.encoder} encoder, H {self.history}: no streamed form)"
        self.check: dict | None = None
        self._spaces: dict = {}  # the native form's workspaces of this engine
        if mode == "fast" and like is not None and like.model is model and like._native is not None:
            self._native = like._native  # the same compiled form; this engine's own workspaces
            self._status = "exact until the native form is built"
        elif mode == "fast" and streamable(self.cfg):
            try:
                self._native = _Native(model)
                self._status = "exact until the native form is built"
            except Exception as exc:  # an op the lowering does not translate, a tracing failure
                self._status = f"exact (no native form: {type(exc).__name__}: {exc})"
        self._native_ok = False
        if wait:
            self.wait()

    def __repr__(self) -> str:
        return (f"ForecastEngine(mode={self.mode!r}, {self.cfg.predictor} {self.cfg.encoder}, "
                f"H={self.history}, dt={self.dt}: {self.status})")

    # ------------------------------------------------------------------------------------------ status
    @property
    def mode(self) -> str:
        """The mode forecasts run in now: ``fast`` (the native form, checked) or ``exact``."""
        self._poll()
        return "fast" if self._native_ok else "exact"

    @property
    def ready(self) -> bool:
        """False while the native form is still being built (forecasts run in ``exact`` meanwhile)."""
        self._poll()
        return self._native is None or self._native_ok or self._native.error is not None

    @property
    def status(self) -> str:
        """One line: the mode in use and why (built, being built, checked against the eager rollout)."""
        self._poll()
        return self._status

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the native form is built and checked (or failed); whether it is in use."""
        self._poll(timeout)
        return self._native_ok

    def _poll(self, wait: float | None = 0.0) -> None:
        nat = self._native
        if nat is None or self._native_ok or nat.error is not None:
            return
        if not nat.poll(wait):
            if nat.error is not None:
                self._status = f"exact (native form: {nat.error})"
            else:
                self._status = f"exact until the native form is built ({time.perf_counter() - nat.started:.0f} s)"
            return
        self.check = self._check(nat)
        if self.check["ok"]:
            self._native_ok = True
            self._status = (f"fast (native, checked against rollout.unroll: max diff {self.check['max_diff']:.1e}"
                            f" over {self.check['shape']})")
        else:
            nat.error = "disagrees with rollout.unroll"
            self._status = (f"exact (the native form disagrees with rollout.unroll: max diff "
                            f"{self.check['max_diff']:.3g}; falling back)")

    def _check(self, nat) -> dict:
        """The native form against :func:`lhdyn_ros.rollout.unroll` on a probe: its batch-1 and tile
        functions, and its candidate function (one history, a tile and a padded one of candidates)."""
        hist, fut = _probe(self.history)
        with torch.inference_mode():
            ref = rollout.unroll(self.model, hist, fut, dt=self.dt).numpy()
        controls = torch.cat([hist[:1, -1, state.U].expand(TILE + PAD_FROM, 1, 4),
                              _probe(self.history, TILE + PAD_FROM, fut.shape[1] - 1)[1]], dim=1)
        controls[:, 0] += torch.linspace(-30.0, 30.0, TILE + PAD_FROM).unsqueeze(1)
        with torch.inference_mode():
            ref_c = rollout.unroll(self.model, *candidate_inputs(hist[0], controls), dt=self.dt).numpy()
        try:
            got = nat.forecast(hist.numpy(), fut.numpy(), 1)
            c = controls.numpy()
            got_c = nat.candidates(np.ascontiguousarray(hist[0].numpy()), np.ascontiguousarray(c[:, 0]),
                                   np.ascontiguousarray(np.concatenate([c[:, 1:], c[:, -1:]], axis=1)))
            diff = max(float(np.abs(g - r).max()) if np.isfinite(g).all() else float("inf")
                       for g, r in ((got, ref), (got_c, ref_c)))
            ok = all(np.allclose(g, r, rtol=CHECK_RTOL, atol=CHECK_ATOL) for g, r in ((got, ref), (got_c, ref_c)))
        except Exception as exc:  # pragma: no cover - a broken library
            diff, ok = float("inf"), False
            nat.error = f"{type(exc).__name__}: {exc}"
        return {"ok": ok, "max_diff": diff,
                "shape": f"{hist.shape[0]}x{fut.shape[1]} and {TILE + PAD_FROM} candidates x {fut.shape[1]}"}

    # ------------------------------------------------------------------------------------------ buffers
    def buffer_bytes(self, batch: int, steps: int) -> int:
        """Bytes one forecast of ``batch`` x ``steps`` holds: its buffers and the temporaries of the call
        (inputs and result as float32 and float64)."""
        per_sample = (self.history * state.ROW_DIM * 12 + steps * (4 * 12 + state.STATE_DIM * 12)
                      + 4 * (self.history + steps) * state.ROW_DIM)
        return int(batch) * per_sample

    def buffered_bytes(self) -> int:
        """Bytes of the buffers kept now."""
        return sum(self.buffer_bytes(b, s) for b, s in self._buffers)

    def trim(self, room: int = 0) -> None:
        """Free the least recently used buffers until ``room`` more bytes fit under ``max_buffer_bytes``."""
        while self._buffers and self.max_buffer_bytes is not None and \
                self.buffered_bytes() + room > self.max_buffer_bytes:
            del self._buffers[next(iter(self._buffers))]

    def max_batch(self, steps: int) -> int:
        """The largest batch whose buffers fit ``max_buffer_bytes`` at ``steps`` (0: none; no bound: huge)."""
        if self.max_buffer_bytes is None:
            return 1 << 30
        return self.max_buffer_bytes // self.buffer_bytes(1, steps)

    def _reserve(self, batch: int, steps: int) -> None:
        need = self.buffer_bytes(batch, steps)
        if self.max_buffer_bytes is not None:
            if need > self.max_buffer_bytes:
                raise BufferLimit(f"{batch} x {steps} steps needs {need / 2**20:.1f} MiB of engine buffers, "
                                  f"over the bound of {self.max_buffer_bytes / 2**20:.1f} MiB")
            self.trim(need)

    def _get_buffers(self, batch: int, steps: int):
        key = (batch, steps)
        buf = self._buffers.pop(key, None)
        if buf is None:
            self._reserve(batch, steps)
            buf = (torch.zeros(batch, self.history + steps, state.ROW_DIM),)
        self._buffers[key] = buf  # now the most recently used
        return buf

    def warm_up(self, steps: int = 60, batch: int = 1, calls: int = 3) -> None:
        """A few forecasts of a hovering state, so the first real one is not slowed by first-call work."""
        hist = torch.zeros(batch, self.history, state.ROW_DIM)
        hist[..., state.Q.start] = 1.0
        hist[..., state.U] = 500.0
        fut = torch.full((batch, steps, 4), 500.0)
        for _ in range(calls):
            self.forecast(hist, fut)

    # --------------------------------------------------------------------------------------------- call
    def forecast(self, history_rows, future_u):
        """(K, H', 17) or (H', 17) rows (the last H are used) and (K, T, 4) or (T, 4) controls, rad/s
        -> (K, T, 13) (or (T, 13)) ``[p, v, q, w]``; NumPy in -> NumPy float64 out, torch in -> torch out."""
        as_numpy = isinstance(history_rows, np.ndarray)
        hist = torch.as_tensor(history_rows, dtype=torch.float32)
        fut = torch.as_tensor(future_u, dtype=torch.float32)
        single = hist.dim() == 2
        if single:
            hist, fut = hist.unsqueeze(0), fut.unsqueeze(0) if fut.dim() == 2 else fut
        if hist.dim() != 3 or hist.shape[-1] != state.ROW_DIM or hist.shape[1] < self.history:
            raise ValueError(f"history_rows must be (K, >= {self.history}, {state.ROW_DIM}), got "
                             f"{tuple(hist.shape)}")
        if fut.dim() != 3 or fut.shape[-1] != 4 or fut.shape[0] not in (1, hist.shape[0]) or fut.shape[1] < 1:
            raise ValueError(f"future_u must be (K, T, 4) with K = {hist.shape[0]}, got {tuple(fut.shape)}")
        if fut.shape[0] != hist.shape[0]:
            fut = fut.expand(hist.shape[0], -1, -1)
        hist = hist[:, -self.history:]
        if self.mode == "fast":
            self.trim()
            self._reserve(hist.shape[0], fut.shape[1])
            out = torch.from_numpy(self._native.forecast(np.ascontiguousarray(hist.numpy()),
                                                         np.ascontiguousarray(fut.numpy()), self.threads,
                                                         self._spaces))
        else:
            with torch.inference_mode():
                out = self._exact_forecast(hist, fut)
        if single:
            out = out[0]
        return out.double().numpy() if as_numpy else out

    def forecast_candidates(self, history_rows, controls, out=None):
        """One history (H', 17) against K control sequences (K, T, 4), rad/s, in the candidate convention
        of :func:`candidate_inputs` -> (K, T, 13) states of steps 1..T (NumPy float64 or torch float32, the
        kind of ``controls``; ``out``: an array of that shape to fill instead). Computed in as many batches
        as ``max_buffer_bytes`` needs, so any K fits; :class:`BufferLimit` if not even one candidate does."""
        k, steps = controls.shape[0], controls.shape[1]
        self.trim()
        chunk = self.max_batch(steps)
        if chunk < 1:
            self._reserve(1, steps)  # raises BufferLimit with the figures
        numpy = isinstance(controls, np.ndarray)
        if out is None:
            out = np.empty((k, steps, state.STATE_DIM)) if numpy else torch.empty(k, steps, state.STATE_DIM)
        for lo in range(0, k, chunk):
            part = controls[lo:lo + chunk]
            if self.mode == "fast":
                res = self._native_candidates(history_rows, part)
            else:
                res = self.forecast(*candidate_inputs(history_rows, part))
            out[lo:lo + len(res)] = res
        return out

    def _native_candidates(self, history_rows, controls):
        """:meth:`forecast_candidates` of one batch by the native candidate function (the shared history
        observed and pushed once)."""
        hist = np.asarray(history_rows if isinstance(history_rows, np.ndarray) else
                          torch.as_tensor(history_rows).numpy(), dtype=np.float32)
        if hist.ndim != 2 or hist.shape[1] != state.ROW_DIM or hist.shape[0] < self.history:
            raise ValueError(f"history_rows must be (>= {self.history}, {state.ROW_DIM}), got {hist.shape}")
        c = np.asarray(controls if isinstance(controls, np.ndarray) else controls.numpy(), dtype=np.float32)
        if c.ndim != 3 or c.shape[-1] != 4 or c.shape[1] < 1:
            raise ValueError(f"controls must be (K, T, 4), got {c.shape}")
        self._reserve(c.shape[0], c.shape[1])
        res = self._native.candidates(np.ascontiguousarray(hist[-self.history:]), np.ascontiguousarray(c[:, 0]),
                                      np.ascontiguousarray(np.concatenate([c[:, 1:], c[:, -1:]], axis=1)),
                                      self.threads, self._spaces)
        return res.astype(np.float64) if isinstance(controls, np.ndarray) else torch.from_numpy(res)

    def _exact_forecast(self, hist: torch.Tensor, fut: torch.Tensor) -> torch.Tensor:
        (R,) = self._get_buffers(hist.shape[0], fut.shape[1])
        H, T = self.history, fut.shape[1]
        hist, extra = rollout.observe(self.model, hist)
        R[:, :H] = hist
        R[:, H:, state.U] = fut
        dist = extra.get("disturbance")
        for i in range(T):
            window = R[:, i:i + H]
            R[:, H + i, :state.STATE_DIM] = rollout.step(self.model, window, self.dt, disturbance=dist)
        return R[:, H:, :state.STATE_DIM].clone()


def check_weights(model, where: str) -> None:
    """:class:`ModelError` naming the first parameter or buffer of ``model`` that is not finite, or batch-norm
    running variance below 0 (a model that cannot give finite forecasts whatever its input)."""
    from .errors import ModelError
    for name, t in list(model.named_parameters()) + list(model.named_buffers()):
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise ModelError(f"weights not finite in {name}", where, hint="use a checkpoint of a finite training run")
        if name.endswith("running_var") and bool((t < 0).any()):
            raise ModelError(f"batch-norm {name} < 0", where, hint="the checkpoint is damaged; re-train")


def load_engine(path, mode: str = "fast", max_buffer_bytes: int | None = None, wait: bool = True,
                threads: int = 1):
    """``(ForecastEngine, info)`` for a checkpoint file; :class:`ModelError` if it cannot serve forecasts
    (unreadable, incompatible, or weights that are not finite: :func:`check_weights`). ``info["engine"]``
    is the engine's :attr:`ForecastEngine.status` at load (with ``wait``: after its load-time check)."""
    from .checkpoint import load_model
    model, info = load_model(path)
    check_weights(model, str(path))
    engine = ForecastEngine(model, info, mode=mode, max_buffer_bytes=max_buffer_bytes, wait=wait, threads=threads)
    info["engine"] = engine.status
    return engine, info
