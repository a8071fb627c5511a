"""Training throughput: lhdyn's training step against a plain eager loop (the paper code's way).

Same model architecture, batch, unroll and machine, measured in the same process:

- **baseline**: every window materialised up front as one float64 array (N, H+U, 17), the model in
  float64, each unroll step recomputes the TCN layer by layer over the whole window (``forward_full``).
- **lhdyn**: windows gathered lazily from :class:`~lhdyn_ros.data.windows.WindowSet` in float32, the
  TCN computing only the columns its last output depends on (:class:`~lhdyn_ros.model.TCNEncoder`).
- **lhdyn, full conv**: lhdyn's data path in float32 with the baseline's layer-by-layer TCN, to show
  how much each change contributes.

Each measures samples/s = batch * iterations / seconds of full training iterations (batch gather, unroll,
loss, backward, clipping, AdamW step), after warm-up iterations. Bar: lhdyn >= 1.5x the baseline.

    .venv/bin/python benchmarks/bench_training.py [--dataset DIR] [--iterations 20] [--baseline-iterations 3]
        [--batch 512]
"""
from __future__ import annotations

import argparse
import copy
import time
import types

import numpy as np
import torch

from lhdyn_ros import model as M
from lhdyn_ros import quaternion as quat
from lhdyn_ros import state
from lhdyn_ros.data.flight import Dataset, Flight
from lhdyn_ros.data.windows import WindowSet
from lhdyn_ros.train import train_step


def synthetic_flights(n=4, seconds=60, seed=0):
    """Smooth random flights (only the data volume matters for throughput)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        m = int(seconds * 100)
        t = np.arange(m) * state.DT
        v = np.cumsum(rng.normal(0, 0.02, (m, 3)), 0)
        w = np.cumsum(rng.normal(0, 0.02, (m, 3)), 0)
        q = np.zeros((m, 4))
        q[0] = [1, 0, 0, 0]
        for k in range(1, m):
            q[k] = quat.integrate_body_rates(q[k - 1], w[k - 1], state.DT)
        p = np.cumsum(v, 0) * state.DT
        u = 550 + np.cumsum(rng.normal(0, 1, (m, 4)), 0)
        out.append(Flight.from_arrays(f"f{i}", t, p, v, q, w, u))
    return out


def full_conv(model):
    """A copy of ``model`` whose TCN encoders run layer by layer over the whole window."""
    m = copy.deepcopy(model)
    for mod in m.modules():
        if isinstance(mod, M.TCNEncoder):
            mod.forward = types.MethodType(M.TCNEncoder.forward_full, mod)
    return m


def measure(model, next_batch, history, iterations, warmup, dtype):
    model = model.to(dtype).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, betas=(0.9, 0.999), weight_decay=1e-4)
    seconds = 0.0
    batch = None
    for i in range(warmup + iterations):
        t0 = time.perf_counter()
        b = next_batch(i)
        batch = len(b)
        train_step(model, opt, b, history, model.cfg.dt, clip=1.0)
        if i >= warmup:
            seconds += time.perf_counter() - t0
    return batch * iterations / seconds


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", help="dataset directory (default: synthetic flights)")
    ap.add_argument("--preset", default="compact")
    ap.add_argument("--history", type=int, default=20)
    ap.add_argument("--unroll", type=int, default=10)
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("--iterations", type=int, default=20, help="timed iterations of the lhdyn variants")
    ap.add_argument("--baseline-iterations", type=int, default=3,
                    help="timed iterations of the baseline (each takes seconds: float64 convolutions are slow)")
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    flights = Dataset.open(args.dataset).flights("train") if args.dataset else synthetic_flights()
    H, U, B = args.history, args.unroll, args.batch
    torch.manual_seed(0)
    model = M.build_model(M.preset(args.preset, history=H))
    print(M.describe(model))

    # baseline: materialised float64 windows, index a random batch each iteration
    ws64 = WindowSet.from_flights(flights, H, U, dtype=np.float64)
    t0 = time.perf_counter()
    windows = torch.from_numpy(ws64.batch(np.arange(len(ws64))))  # (N, H+U, 17) float64, all of them
    t_mat = time.perf_counter() - t0
    print(f"{len(ws64)} windows; materialised float64 array {windows.numel() * 8 / 2**20:.0f} MiB "
          f"in {t_mat:.2f} s (not counted)")

    def base_batch(i):
        idx = torch.from_numpy(np.random.default_rng([1, i]).integers(0, len(windows), B))
        return windows[idx]

    ws32 = WindowSet.from_flights(flights, H, U, dtype=np.float32)

    def lazy_batch(i):
        return torch.from_numpy(ws32.sample(B, np.random.default_rng([1, i])))

    base = measure(full_conv(model), base_batch, H, args.baseline_iterations, args.warmup, torch.float64)
    ours = measure(copy.deepcopy(model), lazy_batch, H, args.iterations, args.warmup, torch.float32)
    mid = measure(full_conv(model), lazy_batch, H, args.iterations, args.warmup, torch.float32)
    print(f"batch {B}, H {H}, U {U}, {args.baseline_iterations} / {args.iterations} timed iterations "
          f"(baseline / lhdyn), {torch.get_num_threads()} threads")
    print(f"baseline (float64 materialised windows, layer-by-layer TCN): {base:9.0f} samples/s")
    print(f"lhdyn, full conv (float32 WindowSet, layer-by-layer TCN):    {mid:9.0f} samples/s  "
          f"({mid / base:.2f}x)")
    print(f"lhdyn (float32 WindowSet, pruned-column TCN):                {ours:9.0f} samples/s  "
          f"({ours / base:.2f}x)")
    ok = ours >= 1.5 * base
    print(f"bar >= 1.5x: {'met' if ok else 'NOT met'} ({ours / base:.2f}x)")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
