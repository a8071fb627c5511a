"""Models, the unroll and checkpoints: shapes, the TCN's receptive field, gradients, save/load."""
import numpy as np
import pytest
import torch

from lhdyn_ros import checkpoint, files, rollout, state
from lhdyn_ros import model as M
from lhdyn_ros import quaternion as quat
from lhdyn_ros.errors import ModelError

torch.set_num_threads(1)
TINY = dict(encoder_sizes=(8, 8, 8), decoder_sizes=(16,))


def random_rows(b, n, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(b, n, 17, generator=g)
    x[..., state.Q] = quat.normalize(x[..., state.Q])
    x[..., state.U] = 500 + 50 * x[..., state.U]
    return x


def tiny(encoder="tcn", predictor="decoupled", history=20, **kw):
    sizes = {"tcn": (8, 8, 8), "gru": (8, 8), "lstm": (8, 8), "mlp": (16, 8)}[encoder]
    return M.build_model(M.ModelConfig(encoder=encoder, predictor=predictor, history=history,
                                       encoder_sizes=sizes, decoder_sizes=(16,), **kw))


def test_features_select_and_scale():
    rows = random_rows(2, 5)
    f = M.features(rows, ("v", "q", "w", "u"))
    assert f.shape == (2, 5, 14)
    assert torch.equal(f[..., 0:3], rows[..., state.V])
    assert torch.equal(f[..., 3:7], rows[..., state.Q])
    assert torch.equal(f[..., 7:10], rows[..., state.W])
    assert torch.allclose(f[..., 10:14], rows[..., state.U] * state.U_SCALE)
    g = M.features(rows, ("u", "v"))  # order is always v, q, w, u
    assert torch.allclose(g, torch.cat([rows[..., state.V], rows[..., state.U] * 1e-3], -1))
    assert M.ModelConfig(inputs=("w", "u")).n_features == 7


@pytest.mark.parametrize("encoder", M.ENCODERS)
@pytest.mark.parametrize("predictor", M.PREDICTORS)
def test_every_encoder_and_predictor(encoder, predictor):
    m = tiny(encoder, predictor).eval()
    rows = random_rows(3, 20)
    out = m(rows)
    assert out.shape == (3, 10)
    assert torch.allclose(out[:, 3:7].norm(dim=1), torch.ones(3), atol=1e-5)  # unit quaternion
    # freshly initialised: close to "state unchanged"
    last = rows[:, -1]
    assert (out[:, 0:3] - last[:, state.V]).abs().max() < 0.05
    assert quat.error_angle(last[:, state.Q], out[:, 3:7]).max() < 0.05


def test_paper_preset_sizes_and_parameter_bound(capsys):
    for enc in M.ENCODERS:
        m = M.build_model(M.preset("paper", encoder=enc))
        text = M.describe(m)
        print(text)
        per = max(M.count_parameters(m.velocity_net), M.count_parameters(m.attitude_net))
        assert f"{per / 1e6:.3f} M per network" in text
    tcn = M.build_model(M.preset("paper"))
    assert [lvl.conv.out_channels for lvl in tcn.velocity_net.encoder.levels] == [512, 256, 256]
    assert M.count_parameters(tcn.velocity_net) <= M.PAPER_PARAM_BOUND
    assert M.preset("paper", encoder="mlp").encoder_sizes == (1024, 512, 512)
    assert M.preset("paper", encoder="gru").encoder_sizes == (512, 512, 512)
    assert M.preset("paper").decoder_sizes == (512, 256, 256)


def test_tcn_receptive_field_pruned_equals_full():
    cfg = M.ModelConfig(encoder="tcn", **TINY)
    assert cfg.receptive_field == 15
    m = M.build_model(cfg)
    # make batch norm non-trivial, then compare in eval mode
    m.train()
    for _ in range(3):
        m(random_rows(16, 20, seed=5))
    m.eval()
    enc = m.velocity_net.encoder
    x = M.features(random_rows(4, 20, seed=1))
    assert torch.allclose(enc(x), enc.forward_full(x), atol=1e-5)
    y = x.clone()
    y[:, :20 - 15] = 123.0  # rows older than the receptive field do not matter
    assert torch.allclose(enc(y), enc(x), atol=1e-6)
    z = x.clone()
    z[:, 20 - 15] += 1.0  # the oldest row inside it does
    assert not torch.allclose(enc(z), enc(x), atol=1e-6)


@pytest.mark.parametrize("history", [1, 5, 10])
def test_tcn_shorter_history_is_the_zero_padded_window(history):
    m = M.build_model(M.ModelConfig(encoder="tcn", **dict(TINY, history=history)))
    m.train()
    for _ in range(3):
        m(random_rows(16, history, seed=5))
    m.eval()
    enc = m.velocity_net.encoder
    x = M.features(random_rows(4, history, seed=1))
    padded = torch.cat([torch.zeros(4, 15 - history, x.shape[2]), x], dim=1)
    assert torch.allclose(enc(x), enc(padded), atol=1e-6)
    assert torch.allclose(enc(x), enc.forward_full(x), atol=1e-5)
    z = x.clone()
    z[:, 0] += 1.0  # the oldest row of the short window reaches the embedding
    assert not torch.allclose(enc(z), enc(x), atol=1e-6)


def test_gradients_flow_through_the_whole_unroll():
    # MLP with H = 1: the last forecast depends on the history only through every earlier step
    m = tiny("mlp", history=1)
    hist = random_rows(4, 1).requires_grad_(True)
    fut_u = random_rows(4, 8, seed=2)[..., state.U]
    pred = rollout.unroll(m, hist, fut_u)
    pred[:, -1, 3:13].sum().backward()
    assert hist.grad is not None and hist.grad[..., 3:13].abs().sum() > 0
    # TCN: a loss on the last step only reaches every parameter
    m = tiny("tcn")
    pred = rollout.unroll(m, random_rows(4, 20), fut_u)
    pred[:, -1, 3:13].pow(2).sum().backward()
    for name, p in m.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def test_unroll_positions_and_protocols():
    m = tiny("tcn").eval()
    rows = random_rows(2, 26)
    hist, fut_u, truth = rollout.split_window(rows, 20)
    with torch.no_grad():
        c = rollout.unroll(m, hist, fut_u, protocol="coupled", dt=0.01)
        p = rollout.unroll(m, hist, fut_u, truth, protocol="paper", dt=0.01)
        one = rollout.step(m, hist, dt=0.01)
    assert c.shape == (2, 6, 13)
    assert torch.allclose(c[:, 0], one) and torch.allclose(p[:, 0], c[:, 0])  # same first window
    assert not torch.allclose(p[:, 1:], c[:, 1:])  # the paper protocol reads recorded states afterwards
    # trapezoid position integration from the predicted velocities
    v_prev = torch.cat([hist[:, -1:, state.V], c[:, :-1, state.V]], 1)
    p_prev = torch.cat([hist[:, -1:, state.P], c[:, :-1, state.P]], 1)
    assert torch.allclose(c[:, :, state.P], p_prev + 0.005 * (v_prev + c[:, :, state.V]), atol=1e-6)
    with pytest.raises(ValueError, match="truth"):
        rollout.unroll(m, hist, fut_u, protocol="paper")


def test_checkpoint_roundtrip_weights_only_and_atomic(tmp_path):
    m = tiny("gru", "multi_head", history=5, inputs=("v", "w", "u")).eval()
    path = checkpoint.save_checkpoint(tmp_path / "run" / "model.pt", m, 100.0, {"fingerprint": "abc"},
                                      {"loss": 0.5})
    assert [p.name for p in path.parent.iterdir()] == ["model.pt"]  # no temporary left behind
    blob = torch.load(path, weights_only=True)
    assert blob["config"]["encoder"] == "gru" and blob["preprocessing"]["history"] == 5
    assert blob["preprocessing"]["u_scale"] == state.U_SCALE and blob["preprocessing"]["rate_hz"] == 100.0
    assert blob["dataset"]["fingerprint"] == "abc" and blob["metrics"]["loss"] == 0.5
    m2, info = checkpoint.load_model(path)
    assert info["config"].inputs == ("v", "w", "u")
    x = random_rows(3, 5)
    assert torch.equal(m(x), m2(x))


def test_checkpoint_errors_are_one_line(tmp_path):
    with pytest.raises(ModelError, match="does not exist"):
        checkpoint.load_model(tmp_path / "nope.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint at all")
    with pytest.raises(ModelError, match="not a readable lhdyn checkpoint") as e:
        checkpoint.load_model(bad)
    assert "\n" not in e.value.line()
    m = tiny()
    good = checkpoint.save_checkpoint(tmp_path / "m.pt", m, 100.0)
    blob = torch.load(good, weights_only=True)
    blob["config"]["encoder_sizes"] = [9, 9, 9]  # weights no longer fit
    torch.save(blob, tmp_path / "mismatch.pt")
    with pytest.raises(ModelError, match="weights do not match"):
        checkpoint.load_model(tmp_path / "mismatch.pt")
    blob = torch.load(good, weights_only=True)
    blob["format"] = "something-else/3"
    torch.save(blob, tmp_path / "other.pt")
    with pytest.raises(ModelError, match="format"):
        checkpoint.load_model(tmp_path / "other.pt")
    np.save(tmp_path / "arr.npy", np.zeros(3))
    with pytest.raises(ModelError):
        checkpoint.load_model(tmp_path / "arr.npy")


@pytest.mark.parametrize("frame", ["world", "body"])
def test_attitude_frame_composition(frame):
    m = tiny("tcn", attitude_frame=frame).eval()
    dq = quat.exp(torch.tensor([[0.02, -0.01, 0.03]]))[0]
    with torch.no_grad():
        m.attitude_net.decoder.out.weight.zero_()
        m.attitude_net.decoder.out.bias.copy_(dq - torch.tensor([1.0, 0, 0, 0]))
    rows = random_rows(3, 20)
    q_prev = rows[:, -1, state.Q]
    want = quat.multiply(q_prev, dq.expand(3, 4)) if frame == "body" else quat.multiply(dq.expand(3, 4), q_prev)
    assert torch.allclose(m(rows)[:, 3:7], quat.normalize(want), atol=1e-6)
    with pytest.raises(ValueError, match="attitude_frame"):
        M.ModelConfig(attitude_frame="sideways")


def test_body_velocity_frame_and_rate_prior_composition():
    """velocity_frame body: v enters rotated into the body frame and v' = v + R(q) Δv_b + g dt; an untrained
    model starts at "hover thrust balances gravity". rate_prior: q' = q ⊗ (1 + (0, ω dt / 2) + raw)."""
    m = tiny("tcn", attitude_frame="body", velocity_frame="body", rate_prior="last", dt=0.02).eval()
    rows = random_rows(3, 20)
    q, v = rows[..., state.Q], rows[..., state.V]
    feat = m.features(rows)
    assert torch.allclose(feat[..., 0:3], quat.rotate_inverse(q, v), atol=1e-6)
    assert not torch.allclose(feat[..., 0:3], v, atol=1e-2)
    dv_b = torch.tensor([0.05, -0.02, 0.3])
    with torch.no_grad():
        for net in (m.velocity_net, m.attitude_net):
            net.decoder.out.weight.zero_()
        m.velocity_net.decoder.out.bias[0:3] = dv_b
        m.velocity_net.decoder.out.bias[3:6] = 0.0
        m.attitude_net.decoder.out.bias.zero_()
    out = m(rows)
    last = rows[:, -1]
    g_dt = torch.tensor(state.GRAVITY) * 0.02
    want_v = last[:, state.V] + quat.rotate(last[:, state.Q], dv_b.expand(3, 3)) + g_dt
    assert torch.allclose(out[:, 0:3], want_v, atol=1e-6)
    half = torch.nn.functional.pad(last[:, state.W] * 0.01, (1, 0))  # (0, ω dt / 2)
    want_q = quat.normalize(quat.multiply(last[:, state.Q], torch.tensor([1.0, 0, 0, 0]) + half))
    assert torch.allclose(out[:, 3:7], want_q, atol=1e-6)
    fresh = tiny("tcn", velocity_frame="body").eval()  # untrained: at hover attitude, v stays put
    hover = random_rows(2, 20)
    hover[..., state.Q] = torch.tensor([1.0, 0, 0, 0])
    assert (fresh(hover)[:, 0:3] - hover[:, -1, state.V]).abs().max() < 0.02
    with pytest.raises(ValueError, match="rate_prior"):
        M.ModelConfig(rate_prior="last")  # needs attitude_frame body
    with pytest.raises(ValueError, match="velocity_frame"):
        M.ModelConfig(velocity_frame="sideways")


def test_midpoint_rate_prior_and_detached_attitude_gradient():
    m = tiny("tcn", attitude_frame="body", velocity_frame="body", rate_prior="midpoint").eval()
    with torch.no_grad():
        m.attitude_net.decoder.out.weight.zero_()
        m.attitude_net.decoder.out.bias.zero_()
    rows = random_rows(3, 20)
    out = m(rows)
    mid = 0.5 * (rows[:, -1, state.W] + out[:, 7:10])
    half = torch.nn.functional.pad(mid * 0.005, (1, 0))
    want = quat.normalize(quat.multiply(rows[:, -1, state.Q], torch.tensor([1.0, 0, 0, 0]) + half))
    assert torch.allclose(out[:, 3:7], want, atol=1e-6)
    # to first order the kinematic rotation by the midpoint rates
    exact = quat.integrate_body_rates(rows[:, -1, state.Q], mid, 0.01)
    assert quat.error_angle(exact, out[:, 3:7]).max() < 1e-4
    # --detach-attitude: a velocity loss trains the velocity network only; the attitude loss still
    # reaches the attitude network through the unroll
    m = tiny("tcn", attitude_frame="body", velocity_frame="body").train()
    h, u = random_rows(4, 20), 500 + 10 * torch.rand(4, 5, 4)
    for detach, reaches in ((False, True), (True, False)):
        m.zero_grad()
        m.detach_attitude = detach
        rollout.unroll(m, h, u)[..., state.V].pow(2).sum().backward()
        g = sum(p.grad.abs().sum() for p in m.attitude_net.parameters() if p.grad is not None)
        assert (float(g) > 0) == reaches
    m.zero_grad()
    rollout.unroll(m, h, u)[..., state.Q].sum().backward()
    assert sum(p.grad.abs().sum() for p in m.attitude_net.parameters() if p.grad is not None) > 0


def test_bundled_model_loads_and_its_table_is_there():
    import json

    from lhdyn_ros import resources
    d = resources.pretrained_dir()
    m, info = checkpoint.load_model(resources.bundled_model())
    c = info["config"]
    assert (c.encoder, c.predictor, c.history) == ("tcn", "decoupled", 20)
    assert info["preprocessing"]["rate_hz"] == 100.0 and resources.bundled_model().stat().st_size < 5e6
    r = json.loads(resources.bundled_eval().read_text())
    assert r["horizon"] == 60 and r["candidates"][0]["protocol"] == "coupled"
    # the table scored these very weights: its first model's SHA-256 is the bundled file's
    assert r["candidates"][0].get("sha256") == files.file_sha256(resources.bundled_model()), \
        "compact_tcn_eval.json was not computed from compact_tcn.pt; re-run scripts/build_pretrained.sh"
    rows = {cand["label"]: o for cand, o in zip(r["candidates"], r["overall"])}
    ours, const, phys = rows["TCN H20 U10 (bundled)"], rows["constant velocity"], rows["nominal physics"]
    assert ours["dv"] < const["dv"] and ours["dq"] < const["dq"]
    assert ours["dv"] < phys["dv"] and ours["dq"] < phys["dq"]  # the bundled model beats both baselines
    assert (c.velocity_frame, c.attitude_frame) == ("body", "body")  # what build_pretrained.sh trains
    assert "| Flight | v_mean [m/s] |" in (d / "compact_tcn_eval.md").read_text()
