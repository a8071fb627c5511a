"""ForecastEngine against the eager reference rollout (lhdyn_ros.rollout.unroll)."""
import functools

import numpy as np
import pytest
import torch

from lhdyn_ros import engine as E
from lhdyn_ros import model as M
from lhdyn_ros import rollout, state
from lhdyn_ros.engine import BufferLimit, ForecastEngine

torch.set_num_threads(1)


def _perturbed(cfg, seed=0):
    """A model whose batch norms and output layers are far from their initial values (else the test would
    only see a near-identity update)."""
    torch.manual_seed(seed)
    m = M.build_model(cfg).eval()
    with torch.no_grad():
        for mod in m.modules():
            if isinstance(mod, torch.nn.BatchNorm1d):
                mod.running_mean.uniform_(-0.3, 0.3)
                mod.running_var.uniform_(0.5, 2.0)
                mod.weight.uniform_(0.5, 1.5)
                mod.bias.uniform_(-0.1, 0.1)
        for net in [getattr(m, n) for n in ("velocity_net", "attitude_net", "net") if hasattr(m, n)]:
            net.decoder.out.weight.uniform_(-0.03, 0.03)
            net.decoder.out.bias.uniform_(-0.01, 0.01)
    return m


def _inputs(batch, history=20, steps=60, seed=1):
    g = torch.Generator().manual_seed(seed)
    h = torch.randn(batch, history, state.ROW_DIM, generator=g) * 0.5
    h[..., state.Q] = torch.nn.functional.normalize(h[..., state.Q], dim=-1)
    h[..., state.U] = 700 + 100 * torch.rand(batch, history, 4, generator=g)
    u = 700 + 100 * torch.rand(batch, steps, 4, generator=g)
    return h, u


FRAMES = [dict(attitude_frame="world"), dict(attitude_frame="body"),
          dict(attitude_frame="body", velocity_frame="body"),
          dict(attitude_frame="body", velocity_frame="body", rate_prior="last"),
          dict(attitude_frame="body", velocity_frame="world", rate_prior="midpoint"),
          dict(attitude_frame="body", velocity_frame="body", rate_prior="midpoint", prior="physics"),
          dict(attitude_frame="body", velocity_frame="body", rate_prior="midpoint", prior="physics", observer=True)]

#: physics-prior coefficients of a plausible quadrotor (see baselines.fit_physics), for the prior's tests
PHYSICS = {"g": np.array([0.01, -0.02, -9.7]), "c_thrust": 2.0, "drag": np.array([0.2, 0.25, 0.4]),
           "mixer": np.random.default_rng(0).normal(0, 5, (3, 4)), "gyro": np.array([-0.9, 0.9, 0.01]),
           "bias": np.array([0.1, -0.1, 0.02])}


@pytest.mark.parametrize("frames", FRAMES, ids=lambda f: "-".join(str(v) for v in f.values()))
@pytest.mark.parametrize("mode", ["exact", "fast"])
def test_engine_matches_reference_rollout(mode, frames):
    m = _perturbed(M.preset("compact", **frames))
    if m.cfg.prior == "physics":
        m.set_physics_prior(PHYSICS)
    h, u = _inputs(3)
    with torch.inference_mode():
        ref = rollout.unroll(m, h, u, protocol="coupled")
    eng = ForecastEngine(m, None, mode=mode)
    assert eng.mode == mode
    out = eng.forecast(h, u)
    assert out.shape == (3, 60, 13)
    # the reference really moves (else equality would be trivial), in velocity and attitude
    assert (ref[:, -1, state.V] - h[:, -1, state.V]).abs().max() > 0.05
    assert (ref[:, -1, state.Q] - h[:, -1, state.Q]).abs().max() > 0.05
    assert (out - ref).abs().max().item() < 1e-5
    # again, with the buffers reused, and a different batch size
    out1 = eng.forecast(h[1:2], u[1:2])
    assert (out1 - ref[1:2]).abs().max().item() < 1e-5


def test_fast_engine_channel_changes_and_one_decoder_layer():
    """Levels whose channel count changes (a 1x1-conv residual, as in the paper preset's 512 -> 256) and a
    single hidden decoder layer, both streamed."""
    cfg = M.preset("compact", encoder_sizes=(32, 24, 24), decoder_sizes=(48,), attitude_frame="body",
                   velocity_frame="body")
    m = _perturbed(cfg, seed=6)
    h, u = _inputs(2, seed=7)
    with torch.inference_mode():
        ref = rollout.unroll(m, h, u, protocol="coupled")
    eng = ForecastEngine(m, None, mode="fast")
    assert eng.mode == "fast"
    assert (ref[:, -1, state.V] - h[:, -1, state.V]).abs().max() > 0.05
    assert (eng.forecast(h, u) - ref).abs().max().item() < 1e-5


def test_fast_engine_input_subset_and_numpy():
    cfg = M.preset("compact", inputs=("v", "w", "u"))
    m = _perturbed(cfg, seed=3)
    h, u = _inputs(2, seed=4)
    with torch.inference_mode():
        ref = rollout.unroll(m, h, u).numpy()
    eng = ForecastEngine(m, {"preprocessing": {"dt": 0.01}}, mode="fast")
    out = eng.forecast(h.numpy().astype(np.float64), u.numpy())
    assert isinstance(out, np.ndarray) and out.dtype == np.float64
    np.testing.assert_allclose(out, ref, atol=1e-5)
    single = eng.forecast(h[0].numpy(), u[0].numpy())
    assert single.shape == (60, 13)
    np.testing.assert_allclose(single, ref[0], atol=1e-5)


def test_non_streamable_model_falls_back_to_exact():
    m = _perturbed(M.preset("compact", encoder="gru"))
    h, u = _inputs(2, steps=12)
    eng = ForecastEngine(m, None, mode="fast")
    assert eng.mode == "exact"
    with torch.inference_mode():
        ref = rollout.unroll(m, h, u)
    assert (eng.forecast(h, u) - ref).abs().max().item() < 1e-5


def test_candidates_share_one_history_and_longer_history_is_cut():
    """Candidate control j acts over [t + j dt, t + (j+1) dt): control 0 replaces the history's last row's
    motor speeds, and the rest are the reference unroll's future controls, the last one held."""
    m = _perturbed(M.preset("compact"), seed=5)
    h, u = _inputs(4, history=30)
    eng = ForecastEngine(m)
    cand = eng.forecast_candidates(h[0], u)
    assert cand.shape == (4, 60, 13)
    hist = h[:1, -20:].repeat(4, 1, 1)
    hist[:, -1, state.U] = u[:, 0]
    with torch.inference_mode():
        ref = rollout.unroll(m, hist, torch.cat([u[:, 1:], u[:, -1:]], dim=1))
    assert (cand - ref).abs().max().item() < 1e-5
    # NumPy in, NumPy out, the same numbers
    np.testing.assert_allclose(eng.forecast_candidates(h[0].numpy(), u.numpy().astype(np.float64)), ref.numpy(),
                               atol=1e-5)
    with pytest.raises(ValueError):
        eng.forecast(h[:, :10], u)
    with pytest.raises(ValueError):
        eng.forecast(h, u[..., :3])


def _zero_residual(**options):
    """A decoupled TCN with the physics prior (:data:`PHYSICS`) whose networks output zero: the prior alone."""
    m = M.build_model(M.preset("compact", attitude_frame="body", velocity_frame="body", rate_prior="midpoint",
                               prior="physics", **options))
    m.set_physics_prior(PHYSICS)
    m.eval()
    with torch.no_grad():
        for net in (m.velocity_net, m.attitude_net):
            net.decoder.out.weight.zero_()
            net.decoder.out.bias.zero_()
    return m


def test_physics_prior_with_a_zero_residual_is_the_fitted_physics():
    from lhdyn_ros.baselines import NominalPhysics

    m = _zero_residual()
    h, u = _inputs(4, steps=30)
    with torch.no_grad():
        ref = rollout.unroll(NominalPhysics(0.01, PHYSICS), h[:, -1:], u)
        got = ForecastEngine(m, None, mode="fast").forecast(h, u)
    assert (ref[..., state.V] - h[:, -1:, state.V]).abs().max() > 0.5  # the physics really moves it
    assert (got[..., state.W] - ref[..., state.W]).abs().max() < 1e-4
    # the attitude differs only by the first-order form of the rate increment (and v through it)
    assert (got[..., state.Q] - ref[..., state.Q]).abs().max() < 2e-3
    assert (got[..., state.V] - ref[..., state.V]).abs().max() < 2e-3
    with pytest.raises(ValueError, match="velocity_frame"):
        M.preset("compact", prior="physics")


def test_observer_with_a_zero_residual_is_physics_plus_observer():
    """The observer model's prior is the physics + observer baseline; the held disturbance is the history's."""
    from lhdyn_ros.baselines import NominalPhysics

    m = _zero_residual(observer=True)
    # a smooth history (an observer over white-noise rows would see huge disturbances)
    t = torch.arange(20, dtype=torch.float32)[None, :, None] * 0.01
    h, u = _inputs(4, steps=30)
    h[..., state.V] = h[:, -1:, state.V] + 2.0 * t * torch.tensor([0.3, -0.2, 0.5])
    h[..., state.W] = h[:, -1:, state.W] + t * torch.tensor([1.0, 0.5, -0.5])
    h[..., state.Q] = h[:, -1:, state.Q]
    phys = NominalPhysics(0.01, PHYSICS, observer_history=20)
    with torch.no_grad():
        ref = rollout.unroll(phys, h, u)
        plain = rollout.unroll(NominalPhysics(0.01, PHYSICS), h[:, -1:], u)
        got = ForecastEngine(m, None, mode="fast").forecast(h, u)
        (start_m, d_m), (start_p, d_p) = m.observe(h), phys.observe(h)
        assert (d_m - d_p).abs().max() < 1e-6 and (start_m - start_p).abs().max() < 1e-5
    assert (ref - plain)[..., state.V].abs().max() > 0.5  # the disturbance really changes the forecast
    assert (got[..., state.W] - ref[..., state.W]).abs().max() < 1e-4
    assert (got[..., state.Q] - ref[..., state.Q]).abs().max() < 2e-3
    assert (got[..., state.V] - ref[..., state.V]).abs().max() < 2e-3
    # the newest row's motor speeds (a candidate's first control) do not enter the estimate
    h2 = h.clone()
    h2[:, -1, state.U] += 100.0
    (s2, d2), (s1, d1) = m.observe(h2), m.observe(h)
    assert torch.equal(d2, d1) and torch.equal(s2[:, -1, :state.STATE_DIM], s1[:, -1, :state.STATE_DIM])
    for bad in (dict(prior="none"), dict(prior="physics", history=2)):
        with pytest.raises(ValueError, match="observer needs"):
            M.preset("compact", velocity_frame="body", observer=True, **bad)


@pytest.mark.parametrize("mode", ["exact", "fast"])
def test_positions_integrate_with_the_models_dt(mode):
    m = _perturbed(M.preset("compact", dt=0.02, attitude_frame="body"), seed=8)
    h, u = _inputs(2, steps=20)
    eng = ForecastEngine(m, None, mode=mode)
    assert eng.dt == 0.02
    with torch.inference_mode():
        ref = rollout.unroll(m, h, u, dt=0.02)
    assert (ref[:, -1, state.P] - h[:, -1, state.P]).abs().max() > 0.05
    assert (eng.forecast(h, u) - ref).abs().max().item() < 1e-5


def test_buffers_bounded_in_bytes_and_candidates_computed_in_parts():
    m = _perturbed(M.preset("compact"), seed=9)
    free = ForecastEngine(m)
    one = free.buffer_bytes(1, 60)
    bounded = ForecastEngine(m, max_buffer_bytes=5 * one)
    h, u = _inputs(12, steps=60)
    want = free.forecast_candidates(h[0], u)
    # 12 candidates in parts of 5, the buffers never above the bound
    got = bounded.forecast_candidates(h[0], u)
    assert (got - want).abs().max().item() < 1e-5
    assert bounded.buffered_bytes() <= 5 * one
    for k in (1, 2, 3, 4, 5):  # distinct shapes: the least recently used are freed
        bounded.forecast(h[:k], u[:k])
        assert bounded.buffered_bytes() <= 5 * one
    with pytest.raises(BufferLimit, match="over the bound"):
        bounded.forecast(h[:6], u[:6])
    tiny = ForecastEngine(m, max_buffer_bytes=one // 2)
    with pytest.raises(BufferLimit):
        tiny.forecast_candidates(h[0], u)


@pytest.mark.parametrize("history", [5, 10, 20])
def test_tcn_any_history_matches_reference(history):
    """H below the receptive field (15) runs the zero-padded window in exact mode; H >= 15 streams."""
    m = _perturbed(M.preset("compact", history=history, attitude_frame="body", velocity_frame="body"), seed=8)
    h, u = _inputs(3, history=history, seed=9)
    with torch.inference_mode():
        ref = rollout.unroll(m, h, u, protocol="coupled")
    eng = ForecastEngine(m, None, mode="fast")
    assert eng.mode == ("fast" if history >= 15 else "exact")
    assert (ref[:, -1, state.V] - h[:, -1, state.V]).abs().max() > 0.05
    assert (eng.forecast(h, u) - ref).abs().max().item() < 1e-5


SHAPES = [dict(kernel_size=2, encoder_sizes=(16,)), dict(kernel_size=5, encoder_sizes=(16, 12)),
          dict(kernel_size=3, encoder_sizes=(8, 8, 8, 8), history=32),
          dict(kernel_size=2, encoder_sizes=(24, 16, 16, 8), decoder_sizes=(16,)),
          dict(kernel_size=3, encoder_sizes=(5, 3), decoder_sizes=(7,))]  # tiny, odd: under one register block
PREDICTORS = [dict(predictor="multi_head", attitude_frame="body", velocity_frame="body"),
              dict(predictor="full_state", velocity_frame="body", prior="physics", observer=True)]


@pytest.mark.parametrize("options", SHAPES + PREDICTORS, ids=lambda o: "-".join(str(v) for v in o.values()))
def test_native_engine_any_tcn_shape_and_predictor(options):
    """Kernels 2, 3, 5, one to four levels, channels that change (1x1-conv residuals) and all three predictor
    types, the prior and the observer: the native form equals the eager rollout, and runs (mode fast)."""
    m = _perturbed(M.preset("compact", **options), seed=11)
    if m.cfg.prior == "physics":
        m.set_physics_prior(PHYSICS)
    assert m.cfg.history >= m.cfg.receptive_field
    h, u = _inputs(TILE_PLUS, history=m.cfg.history, steps=25, seed=12)
    with torch.inference_mode():
        ref = rollout.unroll(m, h, u, protocol="coupled")
    eng = ForecastEngine(m, None, mode="fast")
    assert eng.mode == "fast", eng.status
    assert "checked against rollout.unroll" in eng.status
    assert (ref[:, -1, state.V] - h[:, -1, state.V]).abs().max() > 0.05
    assert (eng.forecast(h, u) - ref).abs().max().item() < 1e-5  # one tile and a remainder of 1
    assert (eng.forecast(h[:1], u[:1]) - ref[:1]).abs().max().item() < 1e-5


TILE_PLUS = E.TILE + 1  # one batched tile and one sample through the batch-1 function


@pytest.mark.parametrize("k", [E.TILE - 1, E.PAD_FROM - 1 + E.TILE, E.PAD_FROM + E.TILE, 3 * E.TILE])
def test_native_engine_any_batch_one_thread_and_two(k):
    """Batches that are not a multiple of the tile: a remainder run sample by sample (below PAD_FROM) or as
    one padded tile; one thread and two give the same numbers, equal to the eager rollout."""
    m = _perturbed(M.preset("compact", attitude_frame="body", velocity_frame="body"), seed=13)
    h, u = _inputs(k, steps=12, seed=14)
    one = ForecastEngine(m, None, mode="fast").forecast(h, u)
    two = ForecastEngine(m, None, mode="fast", threads=2).forecast(h, u)
    with torch.inference_mode():
        ref = rollout.unroll(m, h, u)
    assert (one - ref).abs().max().item() < 1e-5
    assert torch.equal(one, two)


@pytest.mark.parametrize("k", [E.PAD_FROM - 1, E.TILE + E.PAD_FROM - 1, 2 * E.TILE + E.PAD_FROM])
def test_native_candidates_any_batch_one_thread_and_two(k):
    """The candidate function (the shared history observed and pushed once, tiles stepped from copies of its
    caches) with a remainder run sample by sample or as a padded tile, on one thread and two, equals the
    eager rollout of each candidate's own history (an observer model: its estimate is shared too)."""
    m = _perturbed(M.preset("compact", attitude_frame="body", velocity_frame="body", prior="physics",
                            observer=True), seed=22)
    m.set_physics_prior(PHYSICS)
    h, u = _inputs(1, steps=12, seed=23)
    controls = 700 + 100 * torch.rand(k, 12, 4, generator=torch.Generator().manual_seed(24))
    with torch.inference_mode():
        ref = rollout.unroll(m, *E.candidate_inputs(h[0], controls))
    one = ForecastEngine(m, None, mode="fast")
    assert one.mode == "fast", one.status
    got = one.forecast_candidates(h[0], controls)
    assert (got - ref).abs().max().item() < 1e-5
    assert (ref[:, -1] - ref[:1, -1]).abs().max() > 1e-3  # the candidates differ
    assert torch.equal(got, ForecastEngine(m, None, mode="fast", threads=2).forecast_candidates(h[0], controls))


def test_a_change_to_the_definition_changes_baselines_model_and_engine(monkeypatch, tmp_path):
    """The prior's gyroscopic term is written once (baselines); patched there, the nominal-physics baseline,
    the model's eager rollout and the engine's native form (traced anew) all follow it."""
    from lhdyn_ros import baselines

    m = _zero_residual()  # its native form before the patch: the one the physics-prior test cached
    h, u = _inputs(2, steps=20, seed=15)
    h[..., state.W] *= 4.0  # fast body rates: the gyroscopic term matters
    phys = baselines.NominalPhysics(0.01, PHYSICS)
    with torch.no_grad():
        before = (rollout.unroll(phys, h[:, -1:], u), rollout.unroll(m, h, u),
                  ForecastEngine(m, None, mode="fast").forecast(h, u))
    original = baselines._gyro
    monkeypatch.setattr(baselines, "_gyro", lambda w: 3.0 * original(w))
    monkeypatch.setenv("LHDYN_ENGINE_CACHE", str(tmp_path))  # a patch is not in the sources' digest
    with torch.no_grad():
        after = (rollout.unroll(phys, h[:, -1:], u), rollout.unroll(m, h, u))
        eng = ForecastEngine(m, None, mode="fast")
        assert eng.mode == "fast", eng.status
        got = eng.forecast(h, u)
    for b, a in zip(before, after):
        assert (a - b)[..., state.W].abs().max() > 1e-2  # the baseline and the model changed
    assert (got - after[1]).abs().max().item() < 1e-5  # the engine changed with them
    assert (got - before[2]).abs().max() > 1e-2


def test_engine_falls_back_to_exact_when_the_native_form_disagrees(monkeypatch):
    """The load-time check: a native form that disagrees with rollout.unroll is not used, and says so."""
    m = _perturbed(M.preset("compact"), seed=16)
    real = E._Native.forecast

    def wrong(self, hist, fut, threads=1, spaces=None):
        out = real(self, hist, fut, threads, spaces)
        out[:, -1, 0] += 1e-2
        return out

    monkeypatch.setattr(E._Native, "forecast", wrong)
    eng = ForecastEngine(m, None, mode="fast")
    assert eng.mode == "exact"
    assert "disagrees with rollout.unroll" in eng.status and eng.check["max_diff"] > 5e-3
    h, u = _inputs(2, steps=10)
    with torch.inference_mode():
        ref = rollout.unroll(m, h, u)
    assert (eng.forecast(h, u) - ref).abs().max().item() < 1e-5


def test_engine_answers_in_exact_mode_while_the_native_form_builds(tmp_path, monkeypatch):
    monkeypatch.setenv("LHDYN_ENGINE_CACHE", str(tmp_path))
    m = _perturbed(M.preset("compact", encoder_sizes=(12, 12, 12)), seed=17)
    eng = ForecastEngine(m, None, mode="fast", wait=False)
    assert eng.mode == "exact" and not eng.ready and "until the native form is built" in eng.status
    h, u = _inputs(1, steps=10)
    with torch.inference_mode():
        ref = rollout.unroll(m, h, u)
    assert (eng.forecast(h, u) - ref).abs().max().item() < 1e-5  # answered meanwhile, by the exact mode
    assert eng.wait(600) and eng.ready and eng.mode == "fast"
    assert (eng.forecast(h, u) - ref).abs().max().item() < 1e-5


#: (rows M, inner K, columns N) of the lowering's matmul kernels: M below, at and off the register block
#: (lowering.MR = 6), N below, at and off a panel (16) and one or several panels, K of 1
MATMULS = [(1, 1, 1), (1, 14, 64), (2, 3, 17), (5, 70, 3), (7, 5, 16), (13, 42, 40), (24, 192, 64),
           (25, 64, 6), (6, 1, 33)]


def _three(w, b, w2):
    """``leaky_relu(x @ w.T + b)``, ``x @ w2`` (no bias) and ``x @ y`` (a right-hand side computed at run time)."""
    return lambda x, y: (torch.nn.functional.leaky_relu(torch.nn.functional.linear(x, w, b), 0.1), x @ w2, x @ y)


@functools.lru_cache(maxsize=1)
def _matmul_functions():
    """Each MATMULS shape traced as :func:`_three` and lowered (once for both targets): the functions, the
    exported wrappers' C, and [(wrapper name, CFunction, torch function, inputs)]."""
    from lhdyn_ros import lowering

    g = torch.Generator().manual_seed(21)
    cases, fns, extra = [], [], []
    for i, (m, k, n) in enumerate(MATMULS):
        fn = _three(torch.randn(n, k, generator=g), torch.randn(n, generator=g), torch.randn(k, n, generator=g))
        args = (torch.randn(m, k, generator=g), torch.randn(k, n, generator=g))
        f = lowering.CFunction(lowering.trace(fn, *args), f"f{i}")
        extra.append(f"void call{i}(const float *const *K, float *ws, const float *in0, const float *in1, "
                     f"float *out0, float *out1, float *out2) {{ f{i}(K, ws, in0, in1, out0, out1, out2); }}\n")
        fns.append(f)
        cases.append((f"call{i}", f, fn, args))
    return fns, "".join(extra), cases


def _matmul_library(flags):
    """:func:`_matmul_functions` built with ``flags``: [(C function, its constants' table, CFunction, torch
    function, inputs)]."""
    import ctypes

    from lhdyn_ros import lowering

    fns, extra, cases = _matmul_functions()
    path, proc = lowering.start_build(lowering.module_source(fns, extra), flags)
    assert proc is None or proc.wait() == 0, proc.stderr.read().decode()
    lib = ctypes.CDLL(str(path))
    out = []
    for name, f, fn, args in cases:
        consts = [np.ascontiguousarray(c, dtype=np.float32) for c in f.consts]
        table = (ctypes.c_void_p * max(1, len(consts)))(*[c.ctypes.data for c in consts])
        out.append((getattr(lib, name), consts, table, f, fn, args))
    return out


@pytest.mark.parametrize("target", ["native", "portable"])
def test_lowered_matmul_kernels_equal_torch_at_every_shape_edge(target, tmp_path, monkeypatch):
    """The vectorised kernel (AVX2/FMA, packed weight panels; ``native``) and its plain-C fallback (a target
    without AVX2: ``-march=x86-64``), and the kernel for a right-hand side computed at run time: rows not a
    multiple of the register block, columns not a multiple of a panel, one column, an inner size of 1."""
    import ctypes

    from lhdyn_ros import lowering

    monkeypatch.setenv("LHDYN_ENGINE_CACHE", str(tmp_path))
    flags = lowering.CFLAGS if target == "native" else \
        tuple("-march=x86-64" if f == "-march=native" else f for f in lowering.CFLAGS)
    checked = 0
    for fn_c, _, table, f, fn, args in _matmul_library(flags):
        ws = np.zeros(max(16, f.ws_floats), dtype=np.float32)
        ins = [np.ascontiguousarray(a.numpy()) for a in args]
        got = [np.full(shape, np.nan, dtype=np.float32) for shape in f.outputs]
        fn_c.restype = None
        fn_c(table, ws.ctypes.data_as(ctypes.c_void_p), *[a.ctypes.data_as(ctypes.c_void_p) for a in ins + got])
        for g, ref in zip(got, fn(*args)):
            ref = ref.numpy()
            assert g.shape == ref.shape
            assert np.abs(g - ref).max() <= 1e-5 * max(1.0, np.abs(ref).max()), (f.name, ref.shape)
            checked += 1
    assert checked == 3 * len(MATMULS)
