"""lhdyn train's parametrisations: no flag trains the bundled recipe, --parametrisation paper the paper's model,
a flag given overrides either, --help states each default once, --init needs no other flag, the studies keep
the paper's model."""
import argparse
from pathlib import Path

import pytest
import synthetic_flights as sf
import torch

from lhdyn_ros import checkpoint, cli, options, resources
from lhdyn_ros import train as T
from lhdyn_ros.model import ModelConfig, preset

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parents[1]
BUNDLED_TRAINING = dict(detach_attitude=True, out_lr_scale=0.03, loss="log")  # the recipe's non-model options


def _parser():
    p = argparse.ArgumentParser()
    T.add_arguments(p)
    return p


def _cfg(*argv):
    return options.from_args(T.TrainConfig, _parser().parse_args(["--dataset", "D", "--out", "R", *argv]))


def test_no_flag_trains_the_bundled_models_recipe():
    """The options of no flag build exactly the bundled checkpoint's model (its record), and train it with its
    training options."""
    cfg = _cfg()
    bundled = ModelConfig.from_dict(checkpoint.read_checkpoint(resources.bundled_model())["config"])
    assert cfg.parametrisation == "bundled"
    assert cfg.model_config(0.01) == bundled
    assert {k: getattr(cfg, k) for k in BUNDLED_TRAINING} == BUNDLED_TRAINING
    assert options.build(T.TrainConfig, {"dataset": "D", "out": "R"}) == cfg  # lhdyn sweep builds the same


def test_parametrisation_paper_is_the_papers_model():
    cfg = _cfg("--parametrisation", "paper")
    assert cfg.parametrisation == "paper"
    assert cfg.model_config(0.01) == preset("compact", dt=0.01)  # world frames, no prior, observer, rate prior
    m = cfg.model
    assert (m.attitude_frame, m.velocity_frame, m.rate_prior, m.prior, m.observer) == ("world", "world", "none",
                                                                                      "none", False)
    assert (cfg.detach_attitude, cfg.out_lr_scale, cfg.loss) == (False, 1.0, "mse")
    # the paper's model at the paper's sizes: --preset chooses the sizes only
    assert _cfg("--parametrisation", "paper", "--preset", "paper").model_config(0.01) == preset("paper", dt=0.01)


def test_a_flag_given_overrides_the_recipe():
    cfg = _cfg("--attitude-frame", "world", "--rate-prior", "none", "--no-observer", "--loss", "mse",
               "--no-detach-attitude", "--out-lr-scale", "1")
    m = cfg.model
    assert (m.attitude_frame, m.rate_prior, m.observer, m.velocity_frame, m.prior) == ("world", "none", False,
                                                                                      "body", "physics")
    assert (cfg.loss, cfg.detach_attitude, cfg.out_lr_scale) == ("mse", False, 1.0)
    cfg = _cfg("--parametrisation", "paper", "--velocity-frame", "body", "--prior", "physics", "--observer",
               "--detach-attitude")
    assert (cfg.model.prior, cfg.model.observer, cfg.model.attitude_frame, cfg.detach_attitude,
            cfg.loss) == ("physics", True, "world", True, "mse")


def test_help_states_each_default_once():
    p = _parser()
    helps = {a.dest: " ".join((a.help or "").split()) for a in p._actions}
    recipe = T.PARAMETRISATIONS["bundled"]
    for name, value in recipe.items():
        text = helps[name]
        assert text.count("default") == 1, text
        shown = ("on" if value else "off") if isinstance(value, bool) else options.shown(value)
        assert f"(default {shown}; --parametrisation paper: " in text, text
    assert helps["attitude_frame"].endswith("(default body; --parametrisation paper: world)")
    assert helps["observer"].endswith("(default on; --parametrisation paper: off)")
    assert helps["parametrisation"].count("default") == 1 and helps["parametrisation"].endswith("(default bundled)")
    assert helps["history"].endswith("(default 20)")  # an option no recipe names: its own default


def test_a_recipe_option_in_the_way_is_one_line_naming_the_recipe(capsys):
    assert cli.main(["train", "--dataset", "D", "--out", "R", "--history", "1"]) == 2
    line = capsys.readouterr().err.strip()
    assert "observer needs prior 'physics' and history >= 3" in line
    assert "--parametrisation bundled sets" in line and "--observer" in line and "--parametrisation paper" in line
    assert _cfg("--history", "1", "--no-observer").model.history == 1  # the override is accepted


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return sf.make_dataset(tmp_path_factory.mktemp("synth") / "ds", n_train=2, n_valid=1, n_test=1, seconds=4)


def _opened(dataset, out, *argv):
    """The run after lhdyn train's setup and open_data (what --init checks), no training."""
    cfg = options.from_args(T.TrainConfig, _parser().parse_args(["--dataset", str(dataset), "--out", str(out),
                                                                 *argv]))
    run = T.setup(cfg, False, lambda m: None)
    T.open_data(run)
    return run


def test_init_needs_no_other_flag(dataset, tmp_path):
    """--init bundled with no other flag (or under --parametrisation paper) takes the checkpoint's model;
    a model option given that disagrees with it is refused."""
    bundled = ModelConfig.from_dict(checkpoint.read_checkpoint(resources.bundled_model())["config"])
    run = _opened(dataset, tmp_path / "a", "--init", "bundled")
    assert run.cfg.model == bundled and run.init_state is not None
    assert {k: getattr(run.cfg, k) for k in BUNDLED_TRAINING} == BUNDLED_TRAINING
    assert _opened(dataset, tmp_path / "b", "--init", "bundled", "--parametrisation", "paper").cfg.model == bundled
    with pytest.raises(T.UsageError, match="--encoder mlp disagrees with the checkpoint's tcn"):
        _opened(dataset, tmp_path / "c", "--init", "bundled", "--encoder", "mlp")


def test_init_from_a_paper_model_needs_no_other_flag(dataset, tmp_path):
    """A paper-parametrised checkpoint fine-tunes under the default recipe without repeating its options."""
    paper = tmp_path / "paper"
    rc = cli.main(["train", "--dataset", str(dataset), "--out", str(paper), "--parametrisation", "paper",
                   "--iterations", "1", "--batch", "4", "--eval-every", "1", "--unroll", "2", "--quiet"])
    assert rc == 0
    run = _opened(dataset, tmp_path / "tuned", "--init", str(paper / "model.pt"))
    assert run.cfg.model == checkpoint.load_model(paper / "model.pt")[0].cfg
    assert run.cfg.model.attitude_frame == "world" and run.cfg.parametrisation == "bundled"


def test_the_studies_keep_the_papers_model():
    """Every study trial is the paper's model but the options its parametrisation names (as when the paper's
    were lhdyn train's defaults)."""
    from lhdyn_ros import sweep

    for study in sorted((REPO / "studies").glob("*.yaml")):
        for t in sweep.load_study(study)["trials"]:
            cfg = options.build(T.TrainConfig, {**t["train"], "dataset": "", "out": ""})
            named = set(t["train"])
            for k, v in options.values(T.TrainConfig(dataset="", out="")).items():
                if k not in named and k != "parametrisation":
                    assert options.values(cfg)[k] == v, (study.name, t["key"], k)
            assert cfg.loss == "mse" and cfg.model.prior == "none" and cfg.model.observer is False


def test_a_saved_record_loads_as_it_was_saved():
    """train_config.json / last.pt hold the resolved options: loading one applies no recipe again, and a record
    written before --parametrisation existed (no such key) loads with the values it holds."""
    cfg = _cfg("--loss", "mse")
    assert T.TrainConfig.from_dict(cfg.to_dict()) == cfg
    old = {k: v for k, v in _cfg("--parametrisation", "paper").to_dict().items() if k != "parametrisation"}
    loaded = T.TrainConfig.from_dict(old)
    assert loaded.parametrisation is None and loaded.model.prior == "none" and loaded.loss == "mse"


def test_a_bool_option_on_by_default_has_a_no_flag():
    """An option whose default is True is switched off with --no-x (a store_true flag could not)."""
    assert _cfg().refit_prior is True
    assert _cfg("--no-refit-prior").refit_prior is False and _cfg("--refit-prior").refit_prior is True
    assert "--no-refit-prior" in _parser().format_help()
