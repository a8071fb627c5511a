"""lhdyn export --onnx: the one-step graph run by onnxruntime equals the engine's and the rollout's step."""
import numpy as np
import onnx
import onnxruntime
import pytest
import torch

from lhdyn_ros import checkpoint, cli, files, resources, rollout, state
from lhdyn_ros import model as M
from lhdyn_ros.engine import ForecastEngine
from lhdyn_ros.export import HISTORY_INPUT, INPUT, OUTPUT, input_names, probe_window

torch.set_num_threads(1)

CONFIGS = {
    "tcn-decoupled-body": dict(encoder="tcn", attitude_frame="body", velocity_frame="body", rate_prior="midpoint"),
    "gru-multi_head": dict(encoder="gru", predictor="multi_head", history=5),
    "mlp-full_state": dict(encoder="mlp", predictor="full_state", history=3, inputs=("v", "w", "u")),
    "tcn-physics-prior": dict(encoder="tcn", velocity_frame="body", attitude_frame="body", prior="physics"),
    "tcn-observer": dict(encoder="tcn", velocity_frame="body", attitude_frame="body", prior="physics",
                         observer=True, rate_prior="midpoint"),
}


def _small(tmp_path, **kw) -> str:
    torch.manual_seed(0)
    m = M.build_model(M.preset("compact", **kw)).eval()
    for p in m.parameters():  # weights away from their initialisation, so every path matters
        p.data.add_(0.02 * torch.randn_like(p))
    if m.cfg.prior == "physics":
        m.set_physics_prior({"g": [0.1, -0.2, -9.7], "c_thrust": 8.0, "drag": [0.3, 0.3, 0.1],
                             "mixer": torch.randn(3, 4) * 10, "gyro": [0.1, -0.1, 0.05], "bias": [0.01, 0.0, -0.02]})
    return str(checkpoint.save_checkpoint(tmp_path / "model.pt", m, 1.0 / m.cfg.dt))


def _export(capsys, model_path, out):
    rc = cli.main(["export", str(model_path), "--onnx", str(out)])
    text = capsys.readouterr()
    assert rc == 0, text.err
    assert "onnxruntime matches the model" in text.out
    return out


@pytest.mark.parametrize("name", ["bundled", *CONFIGS])
def test_onnx_step_matches_engine_and_rollout(name, tmp_path, capsys):
    path = str(resources.bundled_model()) if name == "bundled" else _small(tmp_path, **CONFIGS[name])
    model, info = checkpoint.load_model(path)
    out = _export(capsys, "bundled" if name == "bundled" else path, tmp_path / "step.onnx")
    graph = onnx.load(str(out))
    meta = {p.key: p.value for p in graph.metadata_props}
    assert float(meta["dt"]) == model.cfg.dt and int(meta["history"]) == model.cfg.history
    assert meta["source_sha256"] == files.file_sha256(path)
    assert meta["observer"] == str(int(rollout.observes(model)))

    window = probe_window(model.cfg.history, batch=5, seed=7)
    session = onnxruntime.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == input_names(model)
    got = session.run([OUTPUT], {n: window.numpy() for n in input_names(model)})[0]
    assert got.shape == (5, state.STATE_DIM)
    with torch.no_grad():  # the first step of a forecast (for an observer model, from its estimated start)
        eager = rollout.unroll(model, window, window[:, -1:, state.U])[:, 0].numpy()
    engine = ForecastEngine(model, info, mode="fast")
    first = np.asarray(engine.forecast(window.numpy().astype(np.float64), window[:, -1:, state.U].numpy()))[:, 0]
    assert np.abs(got - eager).max() < 1e-5
    assert np.abs(got - first).max() < 1e-5
    # a batch of one (the batch axis is free)
    one = session.run([OUTPUT], {n: window[:1].numpy() for n in input_names(model)})[0]
    assert np.abs(one - got[:1]).max() < 1e-6
    if rollout.observes(model):  # the second step: the window slides, the history stays the recorded one
        u = window[:, -1:, state.U]
        slid = torch.cat([window[:, 1:], torch.cat([torch.from_numpy(got), u[:, 0]], 1)[:, None]], 1)
        second = session.run([OUTPUT], {INPUT: slid.numpy(), HISTORY_INPUT: window.numpy()})[0]
        with torch.no_grad():
            want = rollout.unroll(model, window, u.repeat(1, 2, 1))[:, 1].numpy()
        assert np.abs(second - want).max() < 1e-4
        wrong = session.run([OUTPUT], {INPUT: slid.numpy(), HISTORY_INPUT: slid.numpy()})[0]
        assert np.abs(wrong - want).max() > 1e-3  # the history input matters


def test_export_errors_are_one_line(tmp_path, capsys):
    rc = cli.main(["export", str(tmp_path / "missing.pt"), "--onnx", str(tmp_path / "x.onnx")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "model file does not exist" in err[0]
    assert not (tmp_path / "x.onnx").exists()
