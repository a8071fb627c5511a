"""lhdyn train on small synthetic flights: learning, resume after a real kill, NaN stop, bad input."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import synthetic_flights as sf
import torch

from lhdyn_ros import checkpoint, cli, options
from lhdyn_ros.data.flight import Dataset, write_dataset
from lhdyn_ros.train import TrainConfig, learning_rate, train

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return sf.make_dataset(tmp_path_factory.mktemp("synth") / "ds", n_train=3, n_valid=1, n_test=1, seconds=6)


def quiet_train(**kw):
    return train(options.build(TrainConfig, kw), quiet=True, log=lambda m: None)


def test_a_few_hundred_steps_lower_the_validation_loss(dataset, tmp_path):
    s = quiet_train(dataset=str(dataset), out=str(tmp_path / "run"), iterations=300, batch=32, eval_every=100,
                    history=20, unroll=5, parametrisation="paper")  # eq. 6's loss: positive, halved
    vals = [h["loss"] for h in s["history"]]
    assert vals[-1] < 0.5 * vals[0], vals
    model, info = checkpoint.load_model(tmp_path / "run" / "model.pt")
    assert info["metrics"]["loss"] == pytest.approx(min(vals))  # model.pt is the best
    assert info["dataset"]["fingerprint"] == Dataset.open(dataset).fingerprint()
    assert info["preprocessing"]["rate_hz"] == 100.0 and info["preprocessing"]["history"] == 20


def test_tcn_with_history_one_trains(dataset, tmp_path):
    """H = 1 (the paper's first Table I row) is below the TCN's receptive field: the window is zero-padded."""
    s = quiet_train(dataset=str(dataset), out=str(tmp_path / "run"), iterations=60, batch=32, eval_every=30,
                    history=1, unroll=3, parametrisation="paper")  # the observer needs H >= 3
    vals = [h["loss"] for h in s["history"]]
    assert vals[-1] < vals[0], vals
    model, info = checkpoint.load_model(tmp_path / "run" / "model.pt")
    assert model.cfg.encoder == "tcn" and info["preprocessing"]["history"] == 1


def test_learning_rate_schedule():
    cfg = TrainConfig(dataset="", out="", iterations=1000, lr=1e-3, warmup=100)
    assert learning_rate(0, cfg) == learning_rate(99, cfg) == pytest.approx(1e-3 / 3)
    assert learning_rate(100, cfg) == pytest.approx(1e-3)
    assert learning_rate(1000, cfg) == pytest.approx(1e-5)
    assert learning_rate(550, cfg) == pytest.approx(1e-5 + 0.5 * (1e-3 - 1e-5))


def _cmd(*args):
    return [sys.executable, "-m", "lhdyn_ros.cli", "train", *map(str, args)]


@pytest.mark.integration
@pytest.mark.slow
def test_resume_after_kill_continues_from_the_saved_step(dataset, tmp_path):
    run = tmp_path / "run"
    args = ["--dataset", dataset, "--out", run, "--iterations", 3000, "--batch", 16, "--eval-every", 10,
            "--history", 20, "--unroll", 3, "--threads", 1, "--quiet"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen(_cmd(*args), env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    last = run / "last.pt"
    deadline = time.time() + 120
    step = 0
    while time.time() < deadline:
        time.sleep(0.5)
        if last.is_file():  # written atomically: never torn, so every read must succeed
            step = checkpoint.read_checkpoint(last)["train"]["step"]
            if step >= 30:
                break
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    saved = checkpoint.read_checkpoint(last)["train"]["step"]  # still loadable after the kill
    assert 30 <= saved < 3000
    target = saved + 20
    res = subprocess.run(_cmd(*args[:4], "--iterations", target, "--resume", "--threads", 1, "--quiet"),
                         env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert f"resuming {run} at step {saved}/{target}" in res.stderr
    blob = checkpoint.read_checkpoint(last)
    assert blob["train"]["step"] == target
    steps = [h["step"] for h in blob["train"]["history"]]
    assert steps[0] == 0 and steps[-1] == target and saved in steps
    assert blob["train"]["config"]["unroll"] == 3  # the saved options win
    # a kill mid-write may leave the temporary file; the resumed run removes it
    assert not [p for p in run.iterdir() if ".tmp" in p.name]


def test_nan_loss_stops_with_a_clear_message_and_keeps_the_checkpoint(dataset, tmp_path, capsys):
    run = tmp_path / "run"
    rc = cli.main(["train", "--dataset", str(dataset), "--out", str(run), "--iterations", "50", "--batch", "16",
                   "--lr", "1e5", "--warmup", "0", "--unroll", "3", "--quiet", "--parametrisation", "paper"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert err[-1].startswith("lhdyn train: error: ") and "loss became" in err[-1]
    assert "last good checkpoint" in err[-1]
    model, info = checkpoint.load_model(run / "model.pt")
    assert all(torch.isfinite(p).all() for p in model.parameters())
    last = checkpoint.read_checkpoint(run / "last.pt")
    assert all(torch.isfinite(v).all() for v in last["state_dict"].values() if v.is_floating_point())


def _one_line_error(capsys, argv):
    rc = cli.main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2, err
    assert len(err) >= 1 and err[-1].startswith("lhdyn train: error: ")
    assert "Traceback" not in "\n".join(err)
    return err[-1]


def test_bad_input_gives_one_clear_line(dataset, tmp_path, capsys):
    out = str(tmp_path / "run")
    line = _one_line_error(capsys, ["train", "--dataset", str(tmp_path / "missing"), "--out", out, "--quiet"])
    assert "does not exist" in line
    # no validation flights
    flights = Dataset.open(dataset).flights("train")
    write_dataset(tmp_path / "novalid", flights, 100.0)
    line = _one_line_error(capsys, ["train", "--dataset", str(tmp_path / "novalid"), "--out", out, "--quiet"])
    assert "'valid' split has no flights" in line
    # flights shorter than history + unroll
    short = [sf.make_flight(f"s{i}", 0.2, i, split) for i, split in enumerate(("train", "valid"))]
    write_dataset(tmp_path / "short", short, 100.0)
    line = _one_line_error(capsys, ["train", "--dataset", str(tmp_path / "short"), "--out", out, "--quiet"])
    assert "long enough" in line and "20 history + 10 future" in line
    # NaN in the data
    bad = sf.make_flight("bad", 2.0, 7, "train")
    bad.data[50, 4] = np.nan
    write_dataset(tmp_path / "nan", [bad, sf.make_flight("v", 2.0, 8, "valid")], 100.0)
    line = _one_line_error(capsys, ["train", "--dataset", str(tmp_path / "nan"), "--out", out, "--quiet"])
    assert "NaN" in line and "bad" in line
    # model options that do not go together (the paper's parametrisation: no recipe option in the way)
    line = _one_line_error(capsys, ["train", "--dataset", str(dataset), "--out", out, "--quiet",
                                    "--parametrisation", "paper", "--rate-prior", "last"])
    assert "rate_prior needs attitude_frame 'body'" in line
    line = _one_line_error(capsys, ["train", "--dataset", str(dataset), "--out", out, "--quiet", "--detach-attitude",
                                    "--predictor", "full_state", "--parametrisation", "paper"])
    assert "--detach-attitude" in line and "full_state" in line


def test_output_layer_learning_rate_groups():
    from lhdyn_ros import model as M
    from lhdyn_ros.train import param_groups
    m = M.build_model(M.ModelConfig(encoder_sizes=(8, 8, 8), decoder_sizes=(16,)))
    rest, outs = param_groups(m, 0.03)
    assert outs["lr_scale"] == 0.03 and rest["lr_scale"] == 1.0
    want = {id(p) for net in (m.velocity_net, m.attitude_net) for p in net.decoder.out.parameters()}
    assert {id(p) for p in outs["params"]} == want
    assert len(rest["params"]) + len(outs["params"]) == len(list(m.parameters()))


def test_physics_prior_is_fitted_and_init_fine_tunes(dataset, tmp_path, capsys):
    from lhdyn_ros.baselines import fit_physics

    opts = dict(velocity_frame="body", attitude_frame="body", rate_prior="midpoint", prior="physics",
                detach_attitude=True)
    quiet_train(dataset=str(dataset), out=str(tmp_path / "a"), iterations=20, batch=32, eval_every=10, **opts)
    model, _ = checkpoint.load_model(tmp_path / "a" / "model.pt")
    fitted = fit_physics(Dataset.open(dataset).flights("train"), 0.01)
    assert model.prior_thrust.item() == pytest.approx(fitted["c_thrust"], rel=1e-5)
    np.testing.assert_allclose(model.prior_mixer.numpy(), fitted["mixer"], rtol=1e-4, atol=1e-6)
    # fine-tuning starts from the checkpoint: its step-0 validation equals the checkpoint's score
    s = quiet_train(dataset=str(dataset), out=str(tmp_path / "b"), iterations=10, batch=32, eval_every=10,
                    init=str(tmp_path / "a" / "model.pt"))
    _, info_a = checkpoint.load_model(tmp_path / "a" / "model.pt")
    assert s["history"][0]["loss"] == pytest.approx(info_a["metrics"]["loss"], rel=1e-4)
    tuned, _ = checkpoint.load_model(tmp_path / "b" / "model.pt")
    assert tuned.cfg == model.cfg
    # on other flights, a fine-tune refits the prior, or keeps the checkpoint's with --no-refit-prior
    other = sf.make_dataset(tmp_path / "other", n_train=2, n_valid=1, n_test=0, seconds=4, seed=5, noise=0.01)
    for flag, name in ((True, "refit"), (False, "kept")):
        quiet_train(dataset=str(other), out=str(tmp_path / name), iterations=1, batch=8, eval_every=1,
                    init=str(tmp_path / "a" / "model.pt"), refit_prior=flag)
    refit, _ = checkpoint.load_model(tmp_path / "refit" / "model.pt")
    kept, _ = checkpoint.load_model(tmp_path / "kept" / "model.pt")
    assert refit.prior_thrust.item() == pytest.approx(fit_physics(Dataset.open(other).flights("train"),
                                                                  0.01)["c_thrust"], rel=1e-5)
    assert refit.prior_thrust.item() != pytest.approx(model.prior_thrust.item(), rel=1e-3)
    for name in ("thrust", "drag", "mixer", "gyro", "bias", "g"):
        assert torch.equal(getattr(kept, "prior_" + name), getattr(model, "prior_" + name)), name
    # a model option that disagrees with the checkpoint is refused in one line
    line = _one_line_error(capsys, ["train", "--dataset", str(dataset), "--out", str(tmp_path / "c"),
                                    "--init", str(tmp_path / "a" / "model.pt"), "--history", "25"])
    assert "--history 25 disagrees with the checkpoint's 20" in line


def test_flags_come_from_the_config_fields(dataset, tmp_path, capsys):
    """Every TrainConfig option (the model's included) is a flag with the dataclass default (or, for the options
    a parametrisation sets, None: not given), listed once; --model (an evaluate flag) is refused."""
    import argparse

    from lhdyn_ros import train as T
    p = argparse.ArgumentParser()
    T.add_arguments(p)
    args = p.parse_args(["--dataset", "D", "--out", "R"])
    cfg = T.TrainConfig(dataset="D", out="R")
    values = options.values(cfg)
    assert {"encoder", "history", "inputs", "observer", "unroll", "lr", "parametrisation"} <= set(values)
    by_recipe = {*T.PARAMETRISATIONS["bundled"], "parametrisation"}
    assert all(getattr(args, name) == (None if name in by_recipe else value) for name, value in values.items())
    assert options.from_args(T.TrainConfig, p.parse_args(["--dataset", "D", "--out", "R", "--parametrisation",
                                                          "paper"])) == T.TrainConfig(dataset="D", out="R",
                                                                                      parametrisation="paper")
    built = options.from_args(T.TrainConfig, p.parse_args(["--dataset", "D", "--out", "R", "--inputs", "u, v",
                                                           "--parametrisation", "paper"]))
    assert built.model.inputs == ("v", "u") and built.model == T.ModelConfig(inputs=("v", "u"))
    assert p.parse_args(["--dataset", "D", "--out", "R", "--encoder", "gru", "--history", "7"]).encoder == "gru"
    text = " ".join(p.format_help().split())
    assert "history length H, steps (default 20)" in text and "-1: 10% of the run (default -1)" in text
    assert sorted(a.dest for a in p._actions if a.dest in values) == sorted(values)  # each listed once
    assert "--model" not in text and "(default 3000, or the saved run's on --resume)" in text
    line = _one_line_error(capsys, ["train", "--dataset", str(dataset), "--out", str(tmp_path), "--model", "tcn"])
    assert "--model" in line and "--encoder" in line
    line = _one_line_error(capsys, ["train", "--dataset", str(dataset), "--out", str(tmp_path), "--unroll", "0"])
    assert "--unroll: must be >= 1, got 0" in line


def test_tensorboard_curves_are_the_history(dataset, tmp_path, capsys, monkeypatch):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    run, tb = tmp_path / "run", tmp_path / "tb"
    rc = cli.main(["train", "--dataset", str(dataset), "--out", str(run), "--iterations", "30", "--batch", "8",
                   "--eval-every", "10", "--unroll", "2", "--quiet", "--tensorboard", str(tb)])
    assert rc == 0, capsys.readouterr().err
    events = EventAccumulator(str(tb))
    events.Reload()
    valid = [(e.step, e.value) for e in events.Scalars("valid/loss")]
    hist = json.loads((run / "history.json").read_text())["history"]
    assert [s for s, _ in valid] == [h["step"] for h in hist] == [0, 10, 20, 30]
    assert [v for _, v in valid] == pytest.approx([h["loss"] for h in hist], rel=1e-6)
    assert [e.step for e in events.Scalars("train/loss")] == [10, 20, 30]
    assert {"valid/dv", "valid/dq", "valid/dw", "train/lr"} <= set(events.Tags()["scalars"])
    # without the tensorboard package: one line, before any work
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)
    line = _one_line_error(capsys, ["train", "--dataset", str(tmp_path / "nowhere"), "--out", str(run),
                                    "--tensorboard", str(tb)])
    assert "--tensorboard" in line and "tensorboard package" in line


def test_the_response_penalty_measures_the_networks_answer_to_a_control_change_and_training_lowers_it(dataset,
                                                                                                      tmp_path,
                                                                                                      capsys):
    from lhdyn_ros import model as M
    from lhdyn_ros.train import response_penalty

    torch.manual_seed(0)
    cfg = M.preset("compact", velocity_frame="body", prior="physics", observer=True)
    model = M.build_model(cfg)
    prior = {"g": [0.0, 0.0, -9.81], "c_thrust": 1.0, "drag": [0.3, 0.3, 0.1], "gyro": [0.0, 0.0, 0.0],
             "mixer": np.array([[1.0, 1.0, -1.0, -1.0], [1.0, -1.0, -1.0, 1.0], [0.1, -0.1, 0.1, -0.1]]),
             "bias": [0.0, 0.0, 0.0]}
    model.set_physics_prior(prior)
    windows = torch.as_tensor(Dataset.open(dataset).flights("train")[0].data[100:120, 1:], dtype=torch.float32)
    hist = windows.unsqueeze(0).repeat(16, 1, 1)
    assert response_penalty(model, hist).item() > 0  # a fresh network answers a change of the rotor speeds
    # without the rotor speeds among its inputs, the network has no answer to give: exactly 0
    blind = M.build_model(M.preset("compact", velocity_frame="body", prior="physics", inputs=("v", "q", "w")))
    blind.set_physics_prior(prior)
    assert response_penalty(blind, hist).item() == 0.0
    # train steps with the penalty teach a network that answers loudly (its rotor-speed inputs' first-layer
    # weights x30) to answer less; the same steps without it do not
    from lhdyn_ros.train import train_step

    batch = torch.as_tensor(np.stack([Dataset.open(dataset).flights("train")[0].data[i:i + 25, 1:]
                                      for i in range(0, 400, 25)]), dtype=torch.float32)
    after = {}
    for weight in (0.0, 100.0):
        torch.manual_seed(2)
        loud = M.build_model(cfg)
        loud.load_state_dict(model.state_dict())
        with torch.no_grad():
            loud.velocity_net.encoder.levels[0].conv.weight[:, 10:14] *= 30.0
        opt = torch.optim.Adam(loud.parameters(), lr=1e-3)
        torch.manual_seed(3)
        before = response_penalty(loud, hist).item()
        for _ in range(30):
            train_step(loud, opt, batch, 20, 0.01, clip=1.0, response_weight=weight)
        torch.manual_seed(3)
        after[weight] = response_penalty(loud, hist).item()
    assert after[100.0] < 0.3 * before and after[100.0] < 0.3 * after[0.0], (before, after)
    # with the penalty, validation scores the objective trained: the multi-step loss plus the weighted penalty
    from lhdyn_ros.train import _windows, validate

    opts = dict(velocity_frame="body", attitude_frame="body", rate_prior="midpoint", prior="physics",
                iterations=10, batch=16, eval_every=10, unroll=3)
    s = quiet_train(dataset=str(dataset), out=str(tmp_path / "held"), response_weight=5.0, **opts)
    last = s["history"][-1]
    assert last["response"] > 0
    trained, _ = checkpoint.load_model(tmp_path / "held" / "last.pt")
    ws = _windows(Dataset.open(dataset), "valid", 20, 3)
    index = np.unique(np.linspace(0, len(ws) - 1, min(4096, len(ws))).astype(int))
    plain = validate(trained, ws, index, 20, 0.01, torch.device("cpu"), loss="log")
    assert "response" not in plain
    assert last["loss"] == pytest.approx(plain["loss"] + 5.0 * last["response"], rel=1e-5)
    # a model without the physics prior has no prior response to hold the network to: refused in one line
    line = _one_line_error(capsys, ["train", "--dataset", str(dataset), "--out", str(tmp_path / "c"), "--quiet",
                                    "--parametrisation", "paper", "--response-weight", "1"])
    assert "--response-weight" in line and "--prior none" in line


def test_keep_last_writes_the_newest_weights_where_best_keeps_the_lowest_validation_loss(dataset, tmp_path):
    """A fine-tune at a learning rate that makes the validation loss worse than its start: ``keep`` best keeps
    the start (step 0), ``keep`` last the newest weights, those of last.pt."""
    quiet_train(dataset=str(dataset), out=str(tmp_path / "a"), iterations=100, batch=32, eval_every=50,
                history=20, unroll=3, parametrisation="paper")
    steps = {}
    for keep in ("best", "last"):
        s = quiet_train(dataset=str(dataset), out=str(tmp_path / keep), init=str(tmp_path / "a" / "model.pt"),
                        iterations=20, batch=32, eval_every=10, history=20, unroll=3, lr=0.03, keep=keep)
        vals = [h["loss"] for h in s["history"]]
        assert vals[-1] > vals[0], vals  # the premise: the newest weights are not the best
        steps[keep] = checkpoint.load_model(tmp_path / keep / "model.pt")[1]["metrics"]["step"]
    assert steps == {"best": 0, "last": 20}
    last = torch.load(tmp_path / "last" / "last.pt", weights_only=False)["state_dict"]
    kept = torch.load(tmp_path / "last" / "model.pt", weights_only=False)["state_dict"]
    assert all(torch.equal(last[k], kept[k]) for k in last)
