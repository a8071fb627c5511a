"""Forecast compute against this machine's floors, measured in the same run.

Floors, measured here and now (each engine figure is measured between two measurements of its floor, and
divided by their mean, so a machine busy with other work moves both alike):

- matmul: ``torch`` 512 x 512 float32 matmul, GFLOP/s (one thread, or two with ``--threads 2``);
- memory: GB/s reading an array the size of the model's weights (where they live: L2, L3 or DRAM);
- one small torch op from Python, µs.

FLOP floor of a forecast: the streamed step's multiply-adds (every weight of the networks once per sample and
step: TCN convolutions and residuals, decoder layers) x 2 x K x T / the matmul rate. Memory floor: the
weights streamed once per step, T x weight bytes / the memory rate (what bounds a batch-1 forecast of a
model too large for the caches). Printed: the engine's time, its floors, and the ratio to the larger floor.

Models: the bundled one (compact sizes with the prior, observer and rate prior, the node's default), the
paper preset (untrained: the cost does not depend on the weights). Batch 1 (the node) and K candidates x T
steps through ``forecast`` (K histories) and through ``forecast_candidates`` (``cand``: one history, K control
sequences, the planners' call). ``--kernel``: the engine's lowered matmul kernel alone, GFLOP/s at the model's
shapes and at 512³, beside torch's in the same run. ``--paced S``: the bundled model's batch-1 forecast paced
at 100 Hz for S seconds, no ROS, as the node calls it: the spread of compute time.

    .venv/bin/python benchmarks/bench_forecast.py [--threads 1] [--batches 64x30,256x60,1024x600] [--kernel]
        [--models bundled,paper] [--paced 30] [--markdown docs/results/node_benchmarks.md]
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from lhdyn_ros import checkpoint, resources, rollout, state
from lhdyn_ros import model as M
from lhdyn_ros.engine import TILE, ForecastEngine


def median_time(fn, repeats: int, warm: int = 1) -> float:
    for _ in range(warm):
        fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return sorted(ts)[len(ts) // 2]


def matmul_gflops(repeats: int = 15) -> float:
    a, b = torch.randn(512, 512), torch.randn(512, 512)
    return 2 * 512 ** 3 / median_time(lambda: a @ b, repeats, warm=3) / 1e9


def _times(w):
    return lambda x: x @ w


def kernel_gflops(shapes, repeats: int = 7) -> dict:
    """GFLOP/s of the engine's lowered matmul kernel (:mod:`lhdyn_ros.lowering`: a constant right-hand side,
    packed panels) at each ``(M, K, N)`` of ``shapes``, each call looped in C (no Python per call)."""
    import ctypes

    from lhdyn_ros import lowering

    g = torch.Generator().manual_seed(0)
    fns, extra, calls = [], [], {}
    for i, (m, k, n) in enumerate(shapes):
        w = torch.randn(k, n, generator=g)
        f = lowering.CFunction(lowering.trace(_times(w), torch.randn(m, k, generator=g)), f"k{i}")
        extra.append(f"void loop{i}(long n, const float *const *K, float *ws, const float *a, float *c) "
                     f"{{ for (long r = 0; r < n; r++) k{i}(K, ws, a, c); }}\n")
        fns.append(f)
    path, proc = lowering.start_build(lowering.module_source(fns, "".join(extra)))
    if proc is not None and proc.wait() != 0:
        raise RuntimeError(proc.stderr.read().decode())
    lib = ctypes.CDLL(str(path))
    for i, ((m, k, n), f) in enumerate(zip(shapes, fns)):
        consts = [np.ascontiguousarray(c, dtype=np.float32) for c in f.consts]
        table = (ctypes.c_void_p * len(consts))(*[c.ctypes.data for c in consts])
        ws = np.zeros(max(16, f.ws_floats), dtype=np.float32)
        a, c = np.random.default_rng(0).standard_normal((m, k)).astype(np.float32), np.empty((m, n), np.float32)
        loop = getattr(lib, f"loop{i}")
        loop.restype = None
        reps = max(1, int(2e8 / (2 * m * k * n)))
        args = (ctypes.c_long(reps), table, *(x.ctypes.data_as(ctypes.c_void_p) for x in (ws, a, c)))
        t = median_time(lambda loop=loop, args=args: loop(*args), repeats)
        calls[(m, k, n)] = 2 * m * k * n * reps / t / 1e9
    return calls


def read_gbps(nbytes: int, repeats: int = 15) -> float:
    x = torch.randn(max(1024, nbytes // 4))
    return x.numel() * 4 / median_time(lambda: x.sum(), repeats, warm=3) / 1e9


def op_us(repeats: int = 200) -> float:
    x = torch.randn(4)
    return median_time(lambda: x.add(1.0), repeats, warm=20) * 1e6


def step_macs(model) -> int:
    """Multiply-adds per sample and step of the streamed forecast: every weight of the networks once."""
    n = 0
    for mod in model.modules():
        if isinstance(mod, (torch.nn.Conv1d, torch.nn.Linear)):
            n += mod.weight.numel()
    return n


def weight_bytes(model) -> int:
    return 4 * step_macs(model)


def inputs(batch: int, steps: int, history: int):
    g = torch.Generator().manual_seed(0)
    h = torch.zeros(batch, history, state.ROW_DIM)
    h[..., state.Q.start] = 1.0
    h[..., state.V] = torch.randn(batch, 1, 3, generator=g)
    h[..., state.U] = 600.0 + torch.randn(batch, history, 4, generator=g)
    return h.numpy(), np.full((batch, steps, 4), 600.0, dtype=np.float32)


def measured(fn, repeats: int, threads: int, wbytes: int):
    """``(engine s, matmul GFLOP/s, read GB/s)``: the engine's median between two floor measurements."""
    g0, b0 = matmul_gflops(), read_gbps(wbytes)
    t = median_time(fn, repeats)
    g1, b1 = matmul_gflops(), read_gbps(wbytes)
    return t, 0.5 * (g0 + g1), 0.5 * (b0 + b1)


def report(name: str, engine: ForecastEngine, batch: int, steps: int, repeats: int, threads: int,
           candidates: bool = False) -> dict:
    h, u = inputs(batch, steps, engine.history)
    macs, wbytes = step_macs(engine.model), weight_bytes(engine.model)
    if candidates:  # one history, K control sequences: ForecastEngine.forecast_candidates, the planners' call
        c = (u + np.random.default_rng(1).uniform(-30, 30, u.shape)).astype(np.float32)
        t, gflops, gbps = measured(lambda: engine.forecast_candidates(h[0], c), repeats, threads, wbytes)
        name = f"{name} cand"
    else:
        t, gflops, gbps = measured(lambda: engine.forecast(h, u), repeats, threads, wbytes)
    flop_floor = 2 * macs * batch * steps / (gflops * 1e9)
    mem_floor = steps * wbytes / (gbps * 1e9)
    floor = max(flop_floor, mem_floor)
    print(f"{name:12s} {batch:5d} x {steps:4d}: {t * 1e3:9.2f} ms | FLOP floor {flop_floor * 1e3:8.3f} ms "
          f"(matmul {gflops:5.1f} GFLOP/s) | memory floor {mem_floor * 1e3:7.3f} ms ({gbps:5.1f} GB/s over "
          f"{wbytes / 2**20:.2f} MiB) | {t / floor:5.2f}x its floor | "
          f"{batch * steps / t / 1e3:8.1f} k candidate-steps/s")
    return {"model": name, "batch": batch, "steps": steps, "s": t, "flop_floor_s": flop_floor, "macs": macs,
            "mem_floor_s": mem_floor, "ratio": t / floor, "gflops": gflops, "gbps": gbps}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--threads", type=int, default=1, help="torch threads for the floors, engine threads")
    ap.add_argument("--batches", default="64x30,64x600,256x30,256x60,1024x30,1024x600",
                    help="K x T pairs for the batched figures")
    ap.add_argument("--models", default="bundled,paper")
    ap.add_argument("--reference", action="store_true", help="also time the eager rollout.unroll (slow)")
    ap.add_argument("--paced", type=float, default=0.0, metavar="S")
    ap.add_argument("--kernel", action="store_true", help="also the engine's matmul kernel's GFLOP/s (one thread)")
    ap.add_argument("--markdown", default=None, help="append the run's table (command, machine, load) to this file")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.paced:
        return paced(args.paced)
    models = {"bundled": lambda: checkpoint.load_model(resources.bundled_model())[0],
              "paper": lambda: M.build_model(M.preset("paper")).eval(),
              "compact": lambda: M.build_model(M.preset("compact")).eval()}
    rows, notes = [], []
    print(f"torch {torch.__version__}, {args.threads} thread(s); floors: matmul {matmul_gflops():.1f} GFLOP/s, "
          f"one small torch op {op_us():.1f} us, read {read_gbps(64 << 20):.1f} GB/s (64 MiB), "
          f"{read_gbps(256 << 10):.1f} GB/s (256 KiB)")
    if args.kernel:
        shapes = [(TILE, 192, 64), (TILE, 64, 128), (1, 192, 64), (512, 512, 512)]
        before = matmul_gflops()
        rates = kernel_gflops(shapes)
        after = matmul_gflops()
        notes.append(f"engine matmul kernel (one thread; torch 512³ {0.5 * (before + after):.1f} GFLOP/s around it): " +
                     ", ".join(f"{m}x{k}x{n} {r:.1f} GFLOP/s" for (m, k, n), r in rates.items()))
        print(notes[-1])
    for name in args.models.split(","):
        m = models[name]()
        t0 = time.perf_counter()
        engine = ForecastEngine(m, threads=args.threads)
        print(f"{name}: {M.describe(m)}; {step_macs(m) / 1e3:.0f} k multiply-adds per step; engine "
              f"{engine.status} (ready in {time.perf_counter() - t0:.1f} s)")
        rows.append(report(name, engine, 1, 60, args.repeats * 4, args.threads))
        if args.reference:
            h, u = (torch.from_numpy(x) for x in inputs(1, 60, engine.history))
            with torch.inference_mode():
                ref = median_time(lambda m=m, h=h, u=u: rollout.unroll(m, h, u), 3)
            print(f"{name:8s}     1 x   60: eager rollout.unroll {ref * 1e3:.1f} ms")
        for pair in args.batches.split(","):
            k, t = (int(x) for x in pair.split("x"))
            for cand in (False, True):
                rows.append(report(name, engine, k, t, max(3, args.repeats // (1 + k * t // 20000)), args.threads,
                                   cand))
    if args.markdown:
        write_markdown(args, rows, notes)


def write_markdown(args, rows: list, notes: list) -> None:
    """Append the run's table to ``args.markdown``: per model and K x T, the time, the FLOP floor (the
    multiply-adds of a candidate-step x 2 x K x T / torch's matmul rate measured around it) and the ratio."""
    from lhdyn_ros.tools import results

    lines = [results.header(f"{args.threads} thread(s)"), ""]
    lines += [f"- {n}" for n in notes] + ([""] if notes else [])
    lines += ["| model | call | K x T | ms | FLOP per candidate-step | matmul GFLOP/s (torch, around it) | "
              "FLOP floor ms | / FLOP floor | engine GFLOP/s |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        model, _, call = r["model"].partition(" ")
        flop = 2 * r["macs"] * r["batch"] * r["steps"]
        lines.append(f"| {model} | {'forecast_candidates' if call else 'forecast'} | {r['batch']} x {r['steps']} | "
                     f"{r['s'] * 1e3:.2f} | {2 * r['macs'] / 1e3:.1f} k | {r['gflops']:.1f} | "
                     f"{r['flop_floor_s'] * 1e3:.2f} | {r['s'] / r['flop_floor_s']:.2f} | {flop / r['s'] / 1e9:.1f} |")
    results.append(args.markdown, lines)


def paced(seconds: float, rate_hz: float = state.RATE_HZ) -> None:
    """The bundled model's batch-1 forecast every 1/rate s for ``seconds``: compute time percentiles."""
    engine = ForecastEngine(checkpoint.load_model(resources.bundled_model())[0], mode="fast")
    h, u = inputs(1, 60, engine.history)
    engine.warm_up()
    times, start = [], time.perf_counter()
    due = start
    while time.perf_counter() - start < seconds:
        t = time.perf_counter()
        engine.forecast(h, u)
        times.append(time.perf_counter() - t)
        due += 1.0 / rate_hz
        time.sleep(max(0.0, due - time.perf_counter()))
    a = np.array(times) * 1e3
    q = np.percentile(a, [50, 90, 99])
    print(f"bundled {engine.mode}, batch 1, paced {rate_hz:.0f} Hz for {seconds:.0f} s ({len(a)} forecasts): "
          f"p50 {q[0]:.2f} ms  p90 {q[1]:.2f} ms  p99 {q[2]:.2f} ms  max {a.max():.2f} ms")


if __name__ == "__main__":
    main()
