"""``lhdyn train``: fit a dynamics model with the multi-step loss of eq. (6).

Each iteration draws ``batch`` windows of ``history + unroll`` rows from the training flights
(:class:`~lhdyn_ros.data.windows.WindowSet`), unrolls the model ``unroll`` steps on its own predictions
with the recorded controls (:func:`lhdyn_ros.rollout.unroll`), and minimises

    L = 1/(U B) Σ_b Σ_i  ‖v - v̂‖² + ‖ω - ω̂‖² + min(‖q - q̂‖², ‖q + q̂‖²)

(the squared state error; the quaternion term is sign-invariant, ``= 2 - 2 |q·q̂|``). AdamW (β 0.9/0.999,
weight decay 1e-4), a constant warm-up at lr/3 then cosine annealing to lr/100, gradient-norm clipping.
``init`` starts from a checkpoint's weights and model options (fine-tuning, e.g. on a new vehicle); a
physics prior (``prior="physics"``) is fitted on the training flights of the run's dataset at step 0, also
when fine-tuning. Every ``eval_every`` iterations the model is scored on the validation flights;
``RUN/model.pt`` holds the best weights so far (``keep`` last: the newest), ``RUN/last.pt`` the newest
weights with the optimizer state (``--resume``). Both are written atomically. Batches are drawn from
``default_rng([seed, step])``, so a resumed run sees the same batches as an uninterrupted one.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from . import checkpoint, files, metrics, options, rollout
from .data.flight import Dataset
from .data.windows import WindowSet
from .engine import check_weights
from .errors import ModelError, TrainingError, UsageError
from .model import ENCODERS, PRESETS, ModelConfig, build_model, describe, preset
from .options import flag, option
from .state import Q, U, V, W

DEFAULT_ITERATIONS = 3000
LOSSES = ("mse", "log")
#: which weights a run's model.pt holds (TrainConfig.keep)
KEEP = ("best", "last")
#: ``--parametrisation``: the options each recipe sets; every option it does not name keeps its own default,
#: the paper's model (world frames, no prior, no observer, no rate prior, the mse loss of eq. 6). ``bundled``
#: is the bundled model's recipe, the better of the two on the recipe benchmark (docs/training.md, "Recipes")
#: and the default; ``paper`` reproduces the paper's model.
PARAMETRISATIONS = {
    "bundled": dict(attitude_frame="body", velocity_frame="body", rate_prior="midpoint", prior="physics",
                    observer=True, detach_attitude=True, out_lr_scale=0.03, loss="log"),
    "paper": {},
}
DEFAULT_PARAMETRISATION = "bundled"


@dataclass
class TrainConfig:
    """The options of a training run (``lhdyn train``'s flags are generated from these fields).

    ``model`` holds the model options (``--encoder``, ``--history`` ...: the option fields of
    :class:`~lhdyn_ros.model.ModelConfig`); the layer sizes come from ``preset``, the step from the dataset.
    ``parametrisation`` chooses the defaults of the options :data:`PARAMETRISATIONS` names: built with
    :func:`lhdyn_ros.options.build` (``lhdyn train``, ``lhdyn sweep``) the options not given take the
    recipe's values; constructed directly, a TrainConfig holds the field defaults (the paper's) and
    ``parametrisation`` None.
    """

    RECIPES = options.Recipes("parametrisation", PARAMETRISATIONS, DEFAULT_PARAMETRISATION)

    dataset: str = option(help="dataset directory (from lhdyn bag2dataset)", metavar="DIR")
    out: str = option(help="run directory: model.pt (see --keep), last.pt (for --resume)", metavar="RUN")
    parametrisation: str | None = option(None, "the recipe of the options whose help names one: "
                                         "bundled (the bundled model's: body frames, physics prior, observer, "
                                         "midpoint rate prior, detached attitude, log loss; measured best in "
                                         "docs/training.md) or paper (the paper's model, for reproduction)",
                                         choices=tuple(PARAMETRISATIONS))
    preset: str = option("compact", "layer sizes (independent of --parametrisation)", choices=PRESETS)
    model: ModelConfig = field(default_factory=ModelConfig)
    unroll: int = option(10, "multi-step loss horizon U, steps", minimum=1, metavar="U")
    detach_attitude: bool = option(False, "velocity errors do not train the attitude network (q detached where "
                                   "the velocity network reads it)")
    init: str | None = option(None, "fine-tune from this checkpoint ('bundled': the bundled model, 'planner': "
                              "the bundled planner model); its model options win", metavar="MODEL.pt",
                              default_text="none")
    refit_prior: bool = option(True, "with --init: refit the physics prior on the training flights; "
                               "--no-refit-prior keeps the checkpoint's (when the new flights are few or "
                               "narrower than those it was fitted on)")
    iterations: int | None = option(None, "training iterations", minimum=1, metavar="N",
                                    default_text=f"{DEFAULT_ITERATIONS}, or the saved run's on --resume")
    loss: str = option("mse", "multi-step loss: mse (eq. 6) or log (each window's log error; see "
                       "docs/training.md)", choices=LOSSES)
    w_weight: float = option(1.0, "weight of the body-rate term in the loss", metavar="X")
    response_weight: float = option(0.0, "weight of the control-response penalty: the network's residual is "
                                    "held to the physics prior's response to a change of the last rotor "
                                    "speeds (needs --prior physics; see docs/training.md)", minimum=0.0,
                                    metavar="X")
    batch: int = option(512, "windows per iteration", minimum=1, metavar="B")
    lr: float = option(1e-3, "peak learning rate", metavar="LR")
    warmup: int = option(-1, "iterations of constant lr/3 before the cosine decay; -1: 10% of the run",
                        metavar="N")
    weight_decay: float = option(1e-4, "AdamW weight decay", metavar="X")
    out_lr_scale: float = option(1.0, "learning-rate factor of the decoders' output layers (see param_groups)",
                                 metavar="F")
    clip: float = option(1.0, "gradient-norm clipping threshold", metavar="X")
    seed: int = option(0, "seed of the initial weights and of the batches", metavar="S")
    device: str = option("cpu", "torch device: cpu or cuda", metavar="DEVICE")
    eval_every: int = option(250, "validate and checkpoint every N iterations", minimum=1, metavar="N")
    keep: str = option("best", "the weights RUN/model.pt holds: best (the lowest validation loss so far) or last "
                       "(the newest; where the validation flights do not tell which weights fly best)",
                       choices=KEEP)
    valid_windows: int = option(4096, "validation windows (evenly spaced over the valid flights)", minimum=1,
                                metavar="N")

    def model_config(self, dt: float) -> ModelConfig:
        """The model this run builds: the preset's layer sizes with the options of ``model``, step ``dt``."""
        return preset(self.preset, **options.values(self.model), dt=dt)

    def to_dict(self) -> dict:
        """Plain containers (train_config.json, the training state of last.pt)."""
        return {**asdict(self), "model": self.model.to_dict()}

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        """Inverse of :meth:`to_dict`; TypeError, KeyError or ValueError for a record of another version."""
        return cls(**{**d, "model": ModelConfig.from_dict(dict(d["model"]))})


def _init_from(cfg: TrainConfig, dt: float):
    """``(model config, state_dict, path)`` of the ``init`` checkpoint; model options given that disagree
    with it (the records differ where ``cfg.model`` is not the default of its parametrisation), or a
    different step ``dt``, are refused."""
    from . import resources

    path = resources.model_file(cfg.init)
    blob = checkpoint.read_checkpoint(path)
    try:
        mcfg = ModelConfig.from_dict(blob["config"])
    except (KeyError, TypeError, ValueError) as exc:
        raise TrainingError(f"its model config is unusable ({exc})", str(path), hint="use another --init") from exc
    recipe = PARAMETRISATIONS.get(cfg.parametrisation, {})  # the values an option not given holds
    default = {**options.values(ModelConfig()), **recipe}
    given, saved = (options.values(c) for c in (cfg.model, mcfg))
    for name, value in given.items():
        if value != default[name] and value != saved[name]:
            raise UsageError(f"{flag(name)} {options.shown(value)} disagrees with the checkpoint's "
                             f"{options.shown(saved[name])}", str(path),
                             hint="drop the option: --init takes the model from the checkpoint")
    if abs(mcfg.dt - dt) > 1e-9:
        raise TrainingError(f"the checkpoint's step is {mcfg.dt} s, the dataset's {dt} s", str(path),
                            hint="convert the dataset with `lhdyn bag2dataset --rate` to the checkpoint's rate")
    return mcfg, blob["state_dict"], path


def learning_rate(step: int, cfg: TrainConfig) -> float:
    """Constant warm-up at lr/3, then cosine annealing from lr to lr/100 over the remaining iterations."""
    warm = cfg.warmup if cfg.warmup >= 0 else cfg.iterations // 10
    if step < warm:
        return cfg.lr / 3
    span = max(1, cfg.iterations - warm)
    t = min(1.0, (step - warm) / span)
    low = cfg.lr / 100
    return low + 0.5 * (cfg.lr - low) * (1 + math.cos(math.pi * t))


#: floors of the ``log`` loss: about the squared measurement noise of v [m²/s²], ω [rad²/s²] and the q term
_LOG_FLOOR = (1e-4, 1e-4, 1e-6)


def multistep_loss(pred, truth, kind: str = "mse", w_weight: float = 1.0):
    """The multi-step loss on ``[v, q, w]`` (see module doc).

    ``mse`` is eq. (6): mean over windows and steps of ``‖v - v̂‖² + w_weight ‖ω - ω̂‖² + (2 - 2|q·q̂|)``.
    ``log``: per window, the log of each term's mean over the steps (plus a noise floor), averaged over the
    windows: a window's weight is then inverse to its own error, so gentle flights (small absolute errors)
    count as much as gusty, fast ones.
    """
    dv = (pred[..., V] - truth[..., V]).pow(2).sum(-1)
    dw = (pred[..., W] - truth[..., W]).pow(2).sum(-1)
    dq = 2.0 - 2.0 * (pred[..., Q] * truth[..., Q]).sum(-1).abs()
    if kind == "log":
        fv, fw, fq = _LOG_FLOOR
        terms = (dv.mean(-1) + fv).log() + w_weight * (dw.mean(-1) + fw).log() + (dq.mean(-1) + fq).log()
        return terms.mean()
    return (dv + w_weight * dw + dq).mean()


#: the control-response penalty's pulse on the rotor speeds, rad/s, and the most rows it covers
RESPONSE_PULSE = 20.0
RESPONSE_ROWS = 5


def response_penalty(model, hist, generator: torch.Generator | None = None):
    """How much the network's residual responds to a change of the controls, relative to the physics prior's
    response: each window of ``hist`` (B, H, 17) gets a pulse of ±:data:`RESPONSE_PULSE` rad/s (a random sign
    per rotor) on its last m rows (m uniform in 1..:data:`RESPONSE_ROWS`: a change of the controls m steps
    ago); the penalty is the mean squared change of the velocity network's raw ``(Δv, Δω)`` over the mean
    squared change of the prior's increment, Δv and Δω each. In flights that a controller flies the rotor
    speeds follow the state, so the loss alone cannot tell their effect from the state's; held near 0, the
    penalty leaves the model's immediate response to a control change to its prior. The pulses are drawn from
    ``generator`` (default: torch's, on the CPU)."""
    b, h = hist.shape[0], hist.shape[1]
    sign = (torch.randint(0, 2, (b, 1, 4), generator=generator) * 2.0 - 1.0).to(hist)
    rows = torch.randint(1, min(RESPONSE_ROWS, h) + 1, (b, 1, 1), generator=generator).to(hist.device)
    mask = (torch.arange(h, device=hist.device).view(1, h, 1) >= h - rows).to(hist.dtype)
    pulsed = torch.cat([hist[..., :U.start], hist[..., U] + RESPONSE_PULSE * sign * mask], -1)
    raw, _ = model.raw_outputs(model.features(hist))
    raw_pulsed, _ = model.raw_outputs(model.features(pulsed))
    with torch.no_grad():
        prior = model.prior_increment(pulsed[:, -1]) - model.prior_increment(hist[:, -1])
    change = (raw_pulsed - raw).pow(2)
    return sum(change[:, s].mean() / (prior[:, s].pow(2).mean() + 1e-12) for s in (slice(0, 3), slice(3, 6)))


def param_groups(model, out_lr_scale: float) -> list:
    """Two AdamW groups: the decoders' output layers (lr x ``out_lr_scale``) and everything else.

    The outputs are per-step increments (Δv ~ 0.1 m/s, δq ~ 0.01), far below the O(1) changes an Adam step
    of the full learning rate makes in an output layer; for Adam, a smaller rate on that layer is the same
    as predicting the increment as ``out_lr_scale`` x a unit-scale output. The model itself is unchanged.
    """
    out_ids = {id(p) for m in model.modules() if hasattr(m, "out") and isinstance(m.out, torch.nn.Linear)
               for p in m.out.parameters()}
    rest = [p for p in model.parameters() if id(p) not in out_ids]
    outs = [p for p in model.parameters() if id(p) in out_ids]
    return [{"params": rest, "lr_scale": 1.0}, {"params": outs, "lr_scale": float(out_lr_scale)}]


def train_step(model, opt, batch: torch.Tensor, history: int, dt: float, clip: float, loss: str = "mse",
               w_weight: float = 1.0, response_weight: float = 0.0) -> float:
    """One iteration on windows ``(B, H + U, 17)``: unroll U steps, the multi-step loss (plus
    ``response_weight`` times :func:`response_penalty`), backward, gradient-norm clipping, optimizer step.
    Returns the multi-step loss; a non-finite loss or gradient leaves the weights untouched (and is returned
    as ``nan`` for a non-finite penalty or gradient)."""
    hist, fut_u, truth = rollout.split_window(batch, history)
    loss = multistep_loss(rollout.unroll(model, hist, fut_u, dt=dt), truth, loss, w_weight)
    value = loss.item()
    if not math.isfinite(value):
        return value
    if response_weight > 0:
        loss = loss + response_weight * response_penalty(model, hist)
        if not math.isfinite(loss.item()):
            return math.nan
    opt.zero_grad(set_to_none=True)
    loss.backward()
    norm = torch.nn.utils.clip_grad_norm_(model.parameters(), clip)
    if not math.isfinite(float(norm)):
        opt.zero_grad(set_to_none=True)
        return math.nan
    opt.step()
    return value


def weights_finite(model) -> bool:
    """Every parameter and buffer of ``model`` is finite (:func:`lhdyn_ros.engine.check_weights`)."""
    try:
        check_weights(model, "model")
    except ModelError:
        return False
    return True


def _resume_state(blob, path: Path) -> dict:
    """The training state of a ``last.pt``, checked field by field; TrainingError naming the bad one."""
    def bad(what):
        return TrainingError(f"last.pt is damaged: {what}", str(path),
                             hint="restore a good copy, or delete it to start the run over")

    state = blob.get("train")
    if not isinstance(state, dict):
        raise TrainingError("last.pt has no training state", str(path), hint="start a new run")
    for key, kind in (("step", int), ("best", (int, float)), ("history", list), ("config", dict),
                      ("optimizer", dict), ("torch_rng", torch.Tensor)):
        if key not in state:
            raise bad(f"no {key!r}")
        value = state[key]
        if not isinstance(value, kind) or isinstance(value, bool):
            raise bad(f"{key!r} is a {type(value).__name__}, not a {getattr(kind, '__name__', 'number')}")
    if state["step"] < 0:
        raise bad(f"'step' is {state['step']}")
    if not all(isinstance(h, dict) and isinstance(h.get("step"), int) for h in state["history"]):
        raise bad("'history' entries are not step records")
    rng = state["torch_rng"]
    if rng.dtype != torch.uint8 or rng.dim() != 1:
        raise bad(f"'torch_rng' is a {rng.dtype} tensor of shape {tuple(rng.shape)}, not a byte state")
    try:
        TrainConfig.from_dict(state["config"])
    except (TypeError, KeyError, ValueError) as exc:
        raise bad(f"'config' does not fit this version ({exc})") from None
    return state


def _restore(model, opt, blob, state, path: Path):
    """Load weights, optimizer and RNG state of a checked ``last.pt`` into ``model`` and ``opt``."""
    def bad(what, exc):
        text = " ".join(str(exc).strip().splitlines()[:1])[:200]
        return TrainingError(f"last.pt is damaged: {what} ({text})", str(path),
                             hint="restore a good copy, or delete it to start the run over")

    try:
        model.load_state_dict(blob["state_dict"])
    except (RuntimeError, KeyError, TypeError, ValueError) as exc:
        raise bad("weights do not fit the saved config", exc) from None
    try:
        check_weights(model, str(path))
    except ModelError as exc:
        raise TrainingError(f"last.pt is damaged: {exc.what}", str(path),
                            hint="restore a good copy, or delete it to start the run over") from exc
    try:
        opt.load_state_dict(state["optimizer"])
    except (RuntimeError, KeyError, TypeError, ValueError, IndexError) as exc:
        raise bad("optimizer state does not fit the model", exc) from None
    for group in opt.param_groups:
        for p in group["params"]:
            for key, value in opt.state.get(p, {}).items():
                if isinstance(value, torch.Tensor) and value.dim() and value.shape != p.shape:
                    raise bad("optimizer state does not fit the model",
                              f"{key} has shape {tuple(value.shape)}, the weight {tuple(p.shape)}") from None
                if isinstance(value, torch.Tensor) and not bool(torch.isfinite(value).all()):
                    raise bad("optimizer state is not finite", key)
    try:
        torch.set_rng_state(state["torch_rng"])
    except (RuntimeError, TypeError, ValueError) as exc:
        raise bad("'torch_rng' is not a valid RNG state", exc) from None


def _windows(ds: Dataset, split: str, history: int, future: int) -> WindowSet:
    how = f"--{split} PATTERN" if split in ("valid", "test") else "--auto"
    flights = ds.checked_flights(split, f"assign flights to it with `lhdyn split {ds.root} {how}`")
    return WindowSet.from_flights(flights, history, future, where=f"{ds.root} [{split} split]")


def _to_torch(batch: np.ndarray, device) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(batch)).to(device)


@torch.no_grad()
def validate(model, ws: WindowSet, index, history: int, dt: float, device, batch: int = 2048, loss: str = "mse",
             w_weight: float = 1.0, response_weight: float = 0.0) -> dict:
    """Multi-step loss and the §V-C metrics over the ``unroll``-step forecasts of windows ``index``; with
    ``response_weight``, ``response`` (:func:`response_penalty`, the same pulses at every validation) and
    ``loss`` the objective trained (the multi-step loss plus ``response_weight`` times ``response``)."""
    model.eval()
    loss_sum, response_sum, n = 0.0, 0.0, 0
    acc = metrics.Accumulator()
    pulses = torch.Generator().manual_seed(0)
    for k in range(0, len(index), batch):
        b = _to_torch(ws.batch(index[k:k + batch]), device)
        hist, fut_u, truth = rollout.split_window(b, history)
        pred = rollout.unroll(model, hist, fut_u, dt=dt)
        loss_sum += float(multistep_loss(pred, truth, loss, w_weight)) * len(b)
        if response_weight > 0:
            response_sum += float(response_penalty(model, hist, pulses)) * len(b)
        n += len(b)
        acc.add(pred.cpu().numpy(), truth.cpu().numpy())
    model.train()
    r = acc.result()
    out = {"loss": loss_sum / max(n, 1), "dv": r["dv"], "dw": r["dw"], "dq": r["dq"], "windows": n}
    if response_weight > 0:
        out["response"] = response_sum / max(n, 1)
        out["loss"] += response_weight * out["response"]
    return out


def _progress(total, initial, quiet):
    if quiet:
        return None
    from tqdm import tqdm
    return tqdm(total=total, initial=initial, desc="train", unit="it", dynamic_ncols=True, file=sys.stderr)


class Curves:
    """Training and validation curves as TensorBoard scalars in ``directory`` (nothing without one).

    ``train/loss`` (the running mean of the multi-step loss) and ``train/lr`` every 10 iterations;
    ``valid/loss``, ``valid/dv``, ``valid/dw``, ``valid/dq`` at every validation (x: the iteration).
    """

    def __init__(self, directory: str | None):
        self.directory, self.writer, self._make = directory, None, None
        if directory:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError as exc:
                raise UsageError("TensorBoard logging needs the tensorboard package", "--tensorboard",
                                 hint="pip install tensorboard, or drop --tensorboard") from exc
            self._make = SummaryWriter

    def _add(self, tag: str, value: float, step: int) -> None:
        if self._make is None:
            return
        if self.writer is None:
            self.writer = self._make(log_dir=str(self.directory))
        self.writer.add_scalar(tag, value, step)

    def train(self, step: int, loss: float, lr: float) -> None:
        self._add("train/loss", loss, step)
        self._add("train/lr", lr, step)

    def valid(self, step: int, val: dict) -> None:
        for key in ("loss", "dv", "dw", "dq"):
            self._add(f"valid/{key}", val[key], step)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


# ------------------------------------------------------------------------------------------- the run
# train() calls the steps in order: setup (start or resume), open_data, build (model and optimizer), loop
# (evaluate and save every eval_every steps), and writes the summary. The steps share a Run.

@dataclass
class Run:
    """One training run's state, shared by the steps of :func:`train`."""

    cfg: TrainConfig
    out: Path
    log: Callable[[str], object]
    resumed: dict | None = None  #: the checked last.pt being continued (its ``train`` entry checked)
    init_state: dict | None = None  #: ``--init``'s weights
    init_path: Path | None = None
    ds: Dataset | None = None
    train_ws: WindowSet | None = None
    valid_ws: WindowSet | None = None
    valid_index: np.ndarray | None = None
    model: torch.nn.Module | None = None
    opt: torch.optim.Optimizer | None = None
    step: int = 0
    best: float = math.inf
    history: list = field(default_factory=list)

    @property
    def last_path(self) -> Path:
        return self.out / "last.pt"

    @property
    def best_path(self) -> Path:
        return self.out / "model.pt"

    @property
    def dt(self) -> float:
        return self.cfg.model.dt

    @property
    def device(self) -> torch.device:
        return torch.device(self.cfg.device)

    def data_info(self) -> dict:
        """The dataset entry of the checkpoints."""
        return {"fingerprint": self.ds.fingerprint(), "path": str(Path(self.cfg.dataset).resolve()),
                "train_flights": list(self.train_ws.names), "valid_flights": list(self.valid_ws.names),
                # the node turns its inputs into rows with the same motor record
                "motors": self.ds.manifest.get("motors") or {"units": "rad_s"}}

    def stopped(self, what: str, kept: int) -> TrainingError:
        return TrainingError(f"{what}; stopped, the last good checkpoint (step {kept}) is kept in "
                             f"{self.last_path} and {self.best_path}", str(self.out),
                             hint="lower --lr or check the dataset, then --resume")


def setup(cfg: TrainConfig, resume: bool, log) -> Run:
    """A new run of ``cfg``, or, with ``resume`` and a ``RUN/last.pt``, that run continued: its saved
    options win except ``--iterations`` (and the dataset path, checked against the run's fingerprint)."""
    out = Path(cfg.out)
    files.clean_stale(out)
    run = Run(cfg, out, log)
    if resume and run.last_path.is_file():
        blob = checkpoint.read_checkpoint(run.last_path)
        state = _resume_state(blob, run.last_path)
        saved = TrainConfig.from_dict(state["config"])
        if cfg.iterations is not None:  # --iterations extends (or shortens) the saved run
            saved.iterations = cfg.iterations
        saved.dataset, saved.out = cfg.dataset, cfg.out
        run.cfg, run.resumed = saved, blob
    elif resume:
        log(f"lhdyn train: no {run.last_path} to resume from, starting a new run")
    if run.cfg.iterations is None:
        run.cfg.iterations = DEFAULT_ITERATIONS
    if run.cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise UsageError("CUDA requested but not available", "--device", hint="use --device cpu")
    return run


def open_data(run: Run) -> None:
    """The dataset (the run's own when resuming) and the model config it trains: the resumed run's, the
    ``--init`` checkpoint's or the options' at the dataset's step; then the training and validation windows."""
    cfg = run.cfg
    run.ds = ds = Dataset.open(cfg.dataset)
    if run.resumed is not None and run.resumed["train"].get("fingerprint") != ds.fingerprint():
        raise TrainingError("not the dataset this run was trained on, or it changed since (fingerprint "
                            f"{ds.fingerprint()}, the run's {run.resumed['train'].get('fingerprint')})",
                            cfg.dataset, hint="resume with the run's dataset or start a new --out")
    try:
        if run.resumed is not None:  # the run's own model, whole (also when it was started with --init)
            cfg.model = ModelConfig.from_dict(run.resumed["config"])
        elif not cfg.init:
            cfg.model = cfg.model_config(ds.dt)
    except (ValueError, TypeError, KeyError) as exc:
        if run.resumed is not None:
            raise TrainingError(f"last.pt is damaged: its model config does not load ({exc})", str(run.last_path),
                                hint="restore a good copy, or delete it to start the run over") from exc
        raise UsageError(str(exc), "model options") from exc
    if cfg.init and run.resumed is None:
        cfg.model, run.init_state, run.init_path = _init_from(cfg, ds.dt)
    if cfg.detach_attitude and cfg.model.predictor != "decoupled":
        raise UsageError("--detach-attitude separates the two networks of a decoupled predictor",
                         f"--predictor {cfg.model.predictor}",
                         hint="use --predictor decoupled or --no-detach-attitude (--parametrisation bundled sets it)")
    if cfg.response_weight > 0 and cfg.model.prior != "physics":
        raise UsageError("--response-weight holds the network to the physics prior's response to the controls",
                         f"--prior {cfg.model.prior}", hint="use --prior physics, or --response-weight 0")
    run.train_ws = _windows(ds, "train", cfg.model.history, cfg.unroll)
    run.valid_ws = _windows(ds, "valid", cfg.model.history, cfg.unroll)
    n = len(run.valid_ws)
    run.valid_index = np.unique(np.linspace(0, n - 1, min(cfg.valid_windows, n)).astype(int))


def build(run: Run) -> None:
    """The model and its optimizer: fresh (seeded), from ``--init``'s weights, with the physics prior fitted
    on the training flights (or kept from ``--init`` with ``refit_prior`` False), or restored from the resumed
    ``last.pt`` (weights, optimizer, RNG, progress)."""
    cfg, ds, log = run.cfg, run.ds, run.log
    torch.manual_seed(cfg.seed)
    run.model = model = build_model(cfg.model).to(run.device)
    model.detach_attitude = bool(cfg.detach_attitude)
    run.opt = torch.optim.AdamW(param_groups(model, cfg.out_lr_scale), lr=cfg.lr, betas=(0.9, 0.999),
                                weight_decay=cfg.weight_decay)
    if run.init_state is not None:
        model.load_state_dict(run.init_state)
        log(f"lhdyn train: fine-tuning from {run.init_path}")
    if cfg.model.prior == "physics" and run.resumed is None and run.init_state is not None and not cfg.refit_prior:
        log(f"lhdyn train: physics prior kept from {run.init_path}")
    elif cfg.model.prior == "physics" and run.resumed is None:
        from .baselines import fit_physics
        try:
            params = fit_physics(ds.flights("train"), ds.dt)
        except ValueError as exc:
            raise TrainingError(f"cannot fit the physics prior: {exc}", cfg.dataset) from exc
        model.set_physics_prior(params)
        log(f"lhdyn train: physics prior fitted on {len(ds.flights('train'))} training flights")
    if run.resumed is not None:
        state = run.resumed["train"]
        _restore(model, run.opt, run.resumed, state, run.last_path)
        run.step, run.best, run.history = int(state["step"]), float(state["best"]), list(state["history"])
        log(f"lhdyn train: resuming {run.out} at step {run.step}/{cfg.iterations}")
    log(f"lhdyn train: {describe(model)}")
    log(f"lhdyn train: {len(run.train_ws)} training windows from {len(run.train_ws.names)} flights, "
        f"{len(run.valid_index)} validation windows from {len(run.valid_ws.names)} flights, dt {run.dt:g} s")


def evaluate(run: Run, train_loss: float | None) -> dict:
    """Validate the current weights, append them to the run's history and checkpoint them (:func:`save`)."""
    cfg = run.cfg
    val = validate(run.model, run.valid_ws, run.valid_index, cfg.model.history, run.dt, run.device,
                   loss=cfg.loss, w_weight=cfg.w_weight, response_weight=cfg.response_weight)
    run.history.append({"step": run.step, "train_loss": train_loss, **val})
    save(run, val)
    return val


def save(run: Run, val: dict) -> None:
    """``RUN/last.pt`` (weights, optimizer and RNG state, progress) and, when ``val`` is the best so far (or
    with ``keep`` last, every time), ``RUN/model.pt``; a non-finite validation loss or weight stops the run
    and keeps the last good files."""
    if not (math.isfinite(val["loss"]) and weights_finite(run.model)):
        kept = run.history[-2]["step"] if len(run.history) > 1 else 0
        raise run.stopped(f"weights or validation loss became non-finite by step {run.step}", kept)
    scores, info, rate = {"step": run.step, **val}, run.data_info(), run.ds.rate_hz
    best = val["loss"] < run.best
    run.best = min(run.best, val["loss"])
    if best or run.cfg.keep == "last":
        checkpoint.save_checkpoint(run.best_path, run.model, rate, info, scores)
    state = {"step": run.step, "optimizer": run.opt.state_dict(), "config": run.cfg.to_dict(), "best": run.best,
             "history": run.history, "torch_rng": torch.get_rng_state(), "fingerprint": info["fingerprint"]}
    checkpoint.save_checkpoint(run.last_path, run.model, rate, info, scores, state)


def loop(run: Run, curves: Curves, quiet: bool) -> float:
    """Iterate from the run's step to ``cfg.iterations``: learning rate, one :func:`train_step` on
    ``default_rng([seed, step])``'s batch, validation and checkpoints every ``eval_every`` steps and at the
    end. Returns the seconds it took."""
    cfg, model, opt = run.cfg, run.model, run.opt
    bar = _progress(cfg.iterations, run.step, quiet)
    model.train()
    t0, running = time.time(), None
    try:
        while run.step < cfg.iterations:
            lr = learning_rate(run.step, cfg)
            for g in opt.param_groups:
                g["lr"] = lr * g["lr_scale"]
            rng = np.random.default_rng([cfg.seed, run.step])
            batch = _to_torch(run.train_ws.sample(cfg.batch, rng), run.device)
            value = train_step(model, opt, batch, cfg.model.history, run.dt, cfg.clip, cfg.loss, cfg.w_weight,
                               cfg.response_weight)
            if not math.isfinite(value):
                raise run.stopped(f"loss became {value} at step {run.step}",
                                  run.history[-1]["step"] if run.history else 0)
            run.step += 1
            running = value if running is None else 0.95 * running + 0.05 * value
            if run.step % 10 == 0:
                curves.train(run.step, running, lr)
            if run.step % cfg.eval_every == 0 or run.step == cfg.iterations:
                val = evaluate(run, running)
                curves.valid(run.step, val)
                if bar:
                    bar.set_postfix(loss=f"{running:.4g}", val=f"{val['loss']:.4g}", best=f"{run.best:.4g}",
                                    lr=f"{lr:.2g}")
            elif bar and run.step % 10 == 0:
                bar.set_postfix(loss=f"{running:.4g}", best=f"{run.best:.4g}", lr=f"{lr:.2g}")
            if bar:
                bar.update(1)
    finally:
        if bar:
            bar.close()
    return time.time() - t0


def train(cfg: TrainConfig, resume: bool = False, quiet: bool = False, log=print,
          tensorboard: str | None = None) -> dict:
    """Run (or resume) training; returns a summary dict. Raises LhdynError subclasses on bad input.

    ``tensorboard``: a directory for the curves (:class:`Curves`)."""
    curves = Curves(tensorboard)  # first: a missing tensorboard package is reported before any work
    run = setup(cfg, resume, log)
    open_data(run)
    build(run)
    files.write_json(run.out / "train_config.json", run.cfg.to_dict())
    first = run.step
    try:
        if run.resumed is None:
            curves.valid(0, evaluate(run, None))
        seconds = loop(run, curves, quiet)
    finally:
        curves.close()
    summary = {"run": str(run.out), "model": str(run.best_path), "steps": run.step, "best_val_loss": run.best,
               "seconds": seconds, "samples_per_s": (run.step - first) * run.cfg.batch / max(seconds, 1e-9),
               "history": run.history}
    files.write_json(run.out / "history.json", summary)
    return summary


@dataclass
class RunOptions:
    """How ``lhdyn train`` runs (not part of the saved training config)."""

    threads: int = option(0, "torch CPU threads (0: torch's choice)", minimum=0, metavar="N")
    resume: bool = option(False, "continue RUN/last.pt (its saved options win, except --iterations)")
    quiet: bool = option(False, "no progress bar")
    tensorboard: str | None = option(None, "write training and validation curves for TensorBoard here",
                                     metavar="DIR", default_text="none")


def add_arguments(p):
    options.add_arguments(p, TrainConfig)
    options.add_arguments(p, RunOptions)
    p.add_argument("--model", dest="renamed_model", help=argparse.SUPPRESS)


def run(args) -> int:
    if args.renamed_model is not None:
        raise UsageError("lhdyn train has no --model option", "--model",
                         hint=f"the encoder type is --encoder (one of {', '.join(ENCODERS)})")
    cfg = options.from_args(TrainConfig, args)
    opts = options.from_args(RunOptions, args)
    if opts.threads:
        torch.set_num_threads(opts.threads)
    s = train(cfg, resume=opts.resume, quiet=opts.quiet, log=lambda m: print(m, file=sys.stderr),
              tensorboard=opts.tensorboard)
    last = s["history"][-1]
    print(f"lhdyn train: {s['steps']} steps, best validation loss {s['best_val_loss']:.5g} "
          f"(last: dv {last['dv']:.4g}, dq {last['dq']:.4g} over {cfg.unroll} steps), "
          f"{s['samples_per_s']:.0f} samples/s -> {s['model']}")
    return 0
