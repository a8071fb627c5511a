"""Forecast compute: ForecastEngine against the eager reference rollout, same model, same run.

60-step coupled forecast of the decoupled TCN, batch 1, one thread, for the compact and the paper
presets (untrained weights: the cost does not depend on their values) and the bundled model (compact sizes,
body-frame velocity), plus K candidate sequences per batch.
Bar: fast >= 3x the reference for compact. ``--paced S``: instead, the bundled model's fast forecast
paced at 100 Hz for S seconds, no ROS, as the node calls it: the spread of compute time on this machine.

    .venv/bin/python benchmarks/bench_forecast.py [--repeats 20] [--candidates 256] [--paced 30]
    .venv/bin/python benchmarks/bench_forecast.py --compare OTHER.pt   # the bundled model against another
"""
import argparse
import time

import torch

from lhdyn_ros import checkpoint, model as M, resources
from lhdyn_ros import rollout, state
from lhdyn_ros.engine import ForecastEngine


def timeit(fn, repeats):
    fn()
    fn()
    best = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best.append(time.perf_counter() - t)
    best.sort()
    return best[len(best) // 2]  # median


def inputs(batch, steps=60):
    h = torch.zeros(batch, 20, state.ROW_DIM)
    h[..., state.Q.start] = 1.0
    h[..., state.V] = torch.randn(batch, 1, 3)
    h[..., state.U] = 600.0
    return h, torch.full((batch, steps, 4), 600.0)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--candidates", type=int, default=256)
    ap.add_argument("--paced", type=float, default=0.0, metavar="S")
    ap.add_argument("--compare", metavar="OTHER.pt",
                    help="instead: the bundled model's fast forecast against OTHER.pt's, interleaved, and the ratio")
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.paced:
        return paced(args.paced)
    if args.compare:
        return compare(args.compare, args.repeats)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, 60 steps, coupled protocol")
    bundled = checkpoint.load_model(resources.bundled_model())[0]  # what the node serves by default
    for name, m in (("compact", M.build_model(M.preset("compact")).eval()), ("bundled", bundled),
                    ("paper", M.build_model(M.preset("paper")).eval())):
        h, u = inputs(1)
        with torch.inference_mode():
            ref = timeit(lambda: rollout.unroll(m, h, u), max(5, args.repeats // 4))
        fast = ForecastEngine(m, mode="fast")
        exact = ForecastEngine(m, mode="exact")
        t_fast = timeit(lambda: fast.forecast(h, u), args.repeats)
        t_exact = timeit(lambda: exact.forecast(h, u), max(5, args.repeats // 4))
        print(f"{name:8s} batch 1: reference {ref * 1e3:8.2f} ms | exact {t_exact * 1e3:8.2f} ms "
              f"({ref / t_exact:4.1f}x) | fast {t_fast * 1e3:7.2f} ms ({ref / t_fast:5.1f}x)")
        hk, uk = inputs(args.candidates)
        t_k = timeit(lambda: fast.forecast(hk, uk), max(3, args.repeats // 4))
        with torch.inference_mode():
            ref_k = timeit(lambda: rollout.unroll(m, hk, uk), 3)
        print(f"{name:8s} K={args.candidates}: reference {ref_k * 1e3:8.2f} ms | fast {t_k * 1e3:8.2f} ms per batch "
              f"({ref_k / t_k:4.1f}x, {t_k / args.candidates * 1e6:.0f} us per candidate)")


def compare(other: str, repeats: int, rounds: int = 5) -> None:
    """Batch-1 fast forecasts of the bundled model and ``other``, alternated ``rounds`` times (same machine
    state for both); the median of each and their ratio."""
    engines = {name: ForecastEngine(checkpoint.load_model(path)[0], mode="fast")
               for name, path in (("bundled", resources.bundled_model()), ("other", other))}
    h, u = inputs(1)
    times = {name: [] for name in engines}
    for _ in range(rounds):
        for name, eng in engines.items():
            times[name].append(timeit(lambda: eng.forecast(h, u), repeats))
    med = {name: sorted(t)[len(t) // 2] for name, t in times.items()}
    print(f"bundled {med['bundled'] * 1e3:.2f} ms, {other} {med['other'] * 1e3:.2f} ms (batch 1, fast, "
          f"{rounds} alternating rounds of {repeats}): ratio {med['bundled'] / med['other']:.2f}")


def paced(seconds: float, rate_hz: float = state.RATE_HZ) -> None:
    """The bundled model's batch-1 forecast every 1/rate s for ``seconds``: compute time percentiles."""
    engine = ForecastEngine(checkpoint.load_model(resources.bundled_model())[0], mode="fast")
    h, u = inputs(1)
    engine.warm_up()
    times, start = [], time.perf_counter()
    due = start
    while time.perf_counter() - start < seconds:
        t = time.perf_counter()
        engine.forecast(h, u)
        times.append(time.perf_counter() - t)
        due += 1.0 / rate_hz
        time.sleep(max(0.0, due - time.perf_counter()))
    a = torch.tensor(times) * 1e3
    q = torch.quantile(a, torch.tensor([0.5, 0.9, 0.99])).tolist()
    print(f"bundled fast, batch 1, paced {rate_hz:.0f} Hz for {seconds:.0f} s ({len(a)} forecasts): "
          f"p50 {q[0]:.2f} ms  p90 {q[1]:.2f} ms  p99 {q[2]:.2f} ms  max {a.max().item():.2f} ms")


if __name__ == "__main__":
    main()
