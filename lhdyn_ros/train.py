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
``RUN/model.pt`` holds the best weights so far, ``RUN/last.pt`` the newest weights with the optimizer state
(``--resume``). Both are written atomically. Batches are drawn from ``default_rng([seed, step])``, so a
resumed run sees the same batches as an uninterrupted one.
"""
from __future__ import annotations

import math
import sys
import time
import argparse
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from . import checkpoint, files, metrics, options, rollout
from .data.flight import Dataset
from .data.windows import WindowSet
from .engine import check_weights
from .errors import ModelError, TrainingError, UsageError
from .model import (ENCODERS, FRAMES, PREDICTORS, PRESETS, PRIORS, RATE_PRIORS, ModelConfig, build_model, describe,
                    preset)
from .options import flag, option
from .state import Q, V, W


DEFAULT_ITERATIONS = 3000
LOSSES = ("mse", "log")


@dataclass
class TrainConfig:
    """The options of a training run (``lhdyn train``'s flags are generated from these fields)."""

    dataset: str = option(help="dataset directory (from lhdyn bag2dataset)", metavar="DIR")
    out: str = option(help="run directory: model.pt (best), last.pt (for --resume)", metavar="RUN")
    preset: str = option("compact", "layer sizes", choices=PRESETS)
    encoder: str = option(ModelConfig.encoder, "encoder type", choices=ENCODERS)
    predictor: str = option(ModelConfig.predictor, "predictor type", choices=PREDICTORS)
    history: int = option(ModelConfig.history, "history length H, steps", minimum=1, metavar="H")
    unroll: int = option(10, "multi-step loss horizon U, steps", minimum=1, metavar="U")
    inputs: str = option(",".join(ModelConfig.inputs), "input components, a subset of v,q,w,u", metavar="LIST")
    attitude_frame: str = option(ModelConfig.attitude_frame, "δq composition: world q'=δq⊗q or body q'=q⊗δq "
                                 "(see docs/training.md)", choices=FRAMES)
    velocity_frame: str = option(ModelConfig.velocity_frame, "velocity input and Δv: world (the paper's) or body "
                                 "with gravity added (see docs/training.md)", choices=FRAMES)
    rate_prior: str = option(ModelConfig.rate_prior, "add the first-order body-rate increment (0, ω̄ dt/2) to δq: "
                             "none, last or midpoint rates (needs --attitude-frame body)", choices=RATE_PRIORS)
    prior: str = option(ModelConfig.prior, "physics: the velocity network learns the residual of the nominal "
                        "physics model fitted on the training flights (needs --velocity-frame body; see "
                        "docs/training.md)", choices=PRIORS)
    observer: bool = option(ModelConfig.observer, "the physics prior adds the disturbance estimated from each "
                            "forecast's history window (needs --prior physics; see docs/training.md)")
    detach_attitude: bool = option(False, "velocity errors do not train the attitude network (q detached where "
                                   "the velocity network reads it)")
    init: str | None = option(None, "fine-tune from this checkpoint ('bundled': the bundled model); its model "
                              "options win", metavar="MODEL.pt", default_text="none")
    iterations: int | None = option(None, "training iterations", minimum=1, metavar="N",
                                    default_text=f"{DEFAULT_ITERATIONS}, or the saved run's on --resume")
    loss: str = option("mse", "multi-step loss: mse (eq. 6) or log (each window's log error; see "
                       "docs/training.md)", choices=LOSSES)
    w_weight: float = option(1.0, "weight of the body-rate term in the loss", metavar="X")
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
    valid_windows: int = option(4096, "validation windows (evenly spaced over the valid flights)", minimum=1,
                                metavar="N")

    def model_config(self, dt: float):
        return preset(self.preset, encoder=self.encoder, predictor=self.predictor, history=self.history,
                      inputs=tuple(c.strip() for c in self.inputs.split(",") if c.strip()),
                      attitude_frame=self.attitude_frame, velocity_frame=self.velocity_frame,
                      rate_prior=self.rate_prior, prior=self.prior, observer=self.observer, dt=dt)


#: TrainConfig fields that define the model: with ``init`` they come from the checkpoint
_MODEL_FIELDS = ("encoder", "predictor", "history", "inputs", "attitude_frame", "velocity_frame", "rate_prior",
                 "prior", "observer")


def _init_from(cfg: TrainConfig, dt: float):
    """``(model config, state_dict, path)`` of the ``init`` checkpoint; options given that disagree with it,
    or a different step ``dt``, are refused."""
    from . import resources

    path = resources.bundled_model() if cfg.init == "bundled" else Path(cfg.init)
    blob = checkpoint.read_checkpoint(path)
    try:
        mcfg = ModelConfig.from_dict(blob["config"])
    except (KeyError, TypeError, ValueError) as exc:
        raise TrainingError(f"its model config is unusable ({exc})", str(path), hint="use another --init") from exc
    defaults = TrainConfig(dataset="", out="")
    for field in _MODEL_FIELDS:
        given, saved = getattr(cfg, field), getattr(mcfg, field)
        if field == "inputs":
            given, saved = tuple(c.strip() for c in given.split(",") if c.strip()), tuple(saved)
            default = tuple(defaults.inputs.split(","))
        else:
            default = getattr(defaults, field)
        if given != default and given != saved:
            raise UsageError(f"{flag(field)} {getattr(cfg, field)} disagrees with the checkpoint's {saved}",
                             str(path), hint="drop the option: --init takes the model from the checkpoint")
    if abs(mcfg.dt - dt) > 1e-9:
        raise TrainingError(f"the checkpoint's step is {mcfg.dt} s, the dataset's {dt} s", str(path),
                            hint="convert the dataset with `lhdyn bag2dataset --rate` to the checkpoint's rate")
    for field in _MODEL_FIELDS:  # the run records the model it trains
        value = getattr(mcfg, field)
        setattr(cfg, field, ",".join(value) if field == "inputs" else value)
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
               w_weight: float = 1.0) -> float:
    """One iteration on windows ``(B, H + U, 17)``: unroll U steps, the multi-step loss, backward,
    gradient-norm clipping, optimizer step. Returns the loss; a non-finite loss or gradient leaves the
    weights untouched (and is returned as ``nan`` for a non-finite gradient)."""
    hist, fut_u, truth = rollout.split_window(batch, history)
    loss = multistep_loss(rollout.unroll(model, hist, fut_u, dt=dt), truth, loss, w_weight)
    value = loss.item()
    if not math.isfinite(value):
        return value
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
        TrainConfig(**state["config"])
    except TypeError as exc:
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
    flights = ds.checked_flights(split, f"assign some flights to {split!r} in dataset.json (lhdyn bag2dataset "
                                        "does this)")
    return WindowSet.from_flights(flights, history, future, where=f"{ds.root} [{split} split]")


def _to_torch(batch: np.ndarray, device) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(batch)).to(device)


@torch.no_grad()
def validate(model, ws: WindowSet, index, history: int, dt: float, device, batch: int = 2048, loss: str = "mse",
             w_weight: float = 1.0) -> dict:
    """Multi-step loss and the §V-C metrics over the ``unroll``-step forecasts of windows ``index``."""
    model.eval()
    loss_sum, n = 0.0, 0
    acc = metrics.Accumulator()
    for k in range(0, len(index), batch):
        b = _to_torch(ws.batch(index[k:k + batch]), device)
        hist, fut_u, truth = rollout.split_window(b, history)
        pred = rollout.unroll(model, hist, fut_u, dt=dt)
        loss_sum += float(multistep_loss(pred, truth, loss, w_weight)) * len(b)
        n += len(b)
        acc.add(pred.cpu().numpy(), truth.cpu().numpy())
    model.train()
    r = acc.result()
    return {"loss": loss_sum / max(n, 1), "dv": r["dv"], "dw": r["dw"], "dq": r["dq"], "windows": n}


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


def train(cfg: TrainConfig, resume: bool = False, quiet: bool = False, log=print,
          tensorboard: str | None = None) -> dict:
    """Run (or resume) training; returns a summary dict. Raises LhdynError subclasses on bad input.

    ``tensorboard``: a directory for the curves (:class:`Curves`)."""
    curves = Curves(tensorboard)  # first: a missing tensorboard package is reported before any work
    out = Path(cfg.out)
    last_path, best_path = out / "last.pt", out / "model.pt"
    resumed = None
    files.clean_stale(out)
    if resume and last_path.is_file():
        blob = checkpoint.read_checkpoint(last_path)
        resumed = _resume_state(blob, last_path)
        saved = TrainConfig(**resumed["config"])
        if cfg.iterations is not None:  # --iterations extends (or shortens) the saved run
            saved.iterations = cfg.iterations
        saved.dataset, saved.out = cfg.dataset, cfg.out  # the given dataset must be the run's (checked below)
        cfg = saved
    elif resume:
        log(f"lhdyn train: no {last_path} to resume from, starting a new run")
    if cfg.iterations is None:
        cfg.iterations = DEFAULT_ITERATIONS

    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise UsageError("CUDA requested but not available", "--device", hint="use --device cpu")
    device = torch.device(cfg.device)
    ds = Dataset.open(cfg.dataset)
    if resumed is not None and resumed.get("fingerprint") != ds.fingerprint():
        raise TrainingError("not the dataset this run was trained on, or it changed since (fingerprint "
                            f"{ds.fingerprint()}, the run's {resumed.get('fingerprint')})", cfg.dataset,
                            hint="resume with the run's dataset or start a new --out")
    init_state = None
    try:
        if resumed is not None:  # the run's own model, whole (also when it was started with --init)
            mcfg = ModelConfig.from_dict(blob["config"])
        elif cfg.init:
            mcfg, init_state, init_path = _init_from(cfg, ds.dt)
        else:
            mcfg = cfg.model_config(ds.dt)
    except (ValueError, TypeError, KeyError) as exc:
        if resumed is not None:
            raise TrainingError(f"last.pt is damaged: its model config does not load ({exc})", str(last_path),
                                hint="restore a good copy, or delete it to start the run over") from exc
        raise UsageError(str(exc), "model options") from exc
    if cfg.detach_attitude and cfg.predictor != "decoupled":
        raise UsageError("--detach-attitude separates the two networks of a decoupled predictor",
                         f"--predictor {cfg.predictor}", hint="use --predictor decoupled or drop it")
    train_ws = _windows(ds, "train", cfg.history, cfg.unroll)
    valid_ws = _windows(ds, "valid", cfg.history, cfg.unroll)
    valid_index = np.unique(np.linspace(0, len(valid_ws) - 1, min(cfg.valid_windows, len(valid_ws))).astype(int))
    dt = mcfg.dt  # the model's step (the dataset's grid)

    torch.manual_seed(cfg.seed)
    model = build_model(mcfg).to(device)
    model.detach_attitude = bool(cfg.detach_attitude)
    opt = torch.optim.AdamW(param_groups(model, cfg.out_lr_scale), lr=cfg.lr, betas=(0.9, 0.999),
                            weight_decay=cfg.weight_decay)
    step, best, history = 0, math.inf, []
    if init_state is not None:
        model.load_state_dict(init_state)
        log(f"lhdyn train: fine-tuning from {init_path}")
    if mcfg.prior == "physics" and resumed is None:
        from .baselines import fit_physics
        try:
            params = fit_physics(ds.flights("train"), ds.dt)
        except ValueError as exc:
            raise TrainingError(f"cannot fit the physics prior: {exc}", cfg.dataset) from exc
        model.set_physics_prior(params)
        log(f"lhdyn train: physics prior fitted on {len(ds.flights('train'))} training flights")
    if resumed is not None:
        _restore(model, opt, blob, resumed, last_path)
        step, best, history = int(resumed["step"]), float(resumed["best"]), list(resumed["history"])
        log(f"lhdyn train: resuming {out} at step {step}/{cfg.iterations}")
    log(f"lhdyn train: {describe(model)}")
    log(f"lhdyn train: {len(train_ws)} training windows from {len(train_ws.names)} flights, "
        f"{len(valid_index)} validation windows from {len(valid_ws.names)} flights, dt {dt:g} s")
    data_info = {"fingerprint": ds.fingerprint(), "path": str(Path(cfg.dataset).resolve()),
                 "train_flights": list(train_ws.names), "valid_flights": list(valid_ws.names)}

    def save(val: dict):
        nonlocal best
        if not (math.isfinite(val["loss"]) and weights_finite(model)):
            kept = history[-2]["step"] if len(history) > 1 else 0
            raise TrainingError(f"weights or validation loss became non-finite by step {step}; stopped, the "
                                f"last good checkpoint (step {kept}) is kept in {last_path} and {best_path}",
                                str(out), hint="lower --lr or check the dataset, then --resume")
        scores = {"step": step, **val}
        if val["loss"] < best:
            best = val["loss"]
            checkpoint.save_checkpoint(best_path, model, ds.rate_hz, data_info, scores)
        train_state = {"step": step, "optimizer": opt.state_dict(), "config": asdict(cfg), "best": best,
                       "history": history, "torch_rng": torch.get_rng_state(),
                       "fingerprint": data_info["fingerprint"]}
        checkpoint.save_checkpoint(last_path, model, ds.rate_hz, data_info, scores, train_state)

    out.mkdir(parents=True, exist_ok=True)
    files.write_json(out / "train_config.json", asdict(cfg))
    try:
        if resumed is None:
            val = validate(model, valid_ws, valid_index, cfg.history, dt, device, loss=cfg.loss,
                           w_weight=cfg.w_weight)
            history.append({"step": 0, "train_loss": None, **val})
            save(val)
            curves.valid(0, val)

        bar = _progress(cfg.iterations, step, quiet)
        model.train()
        t0, done0, running = time.time(), step, None
        while step < cfg.iterations:
            lr = learning_rate(step, cfg)
            for g in opt.param_groups:
                g["lr"] = lr * g["lr_scale"]
            rng = np.random.default_rng([cfg.seed, step])
            value = train_step(model, opt, _to_torch(train_ws.sample(cfg.batch, rng), device), cfg.history, dt,
                               cfg.clip, cfg.loss, cfg.w_weight)
            if not math.isfinite(value):
                if bar:
                    bar.close()
                kept = history[-1]["step"] if history else 0
                raise TrainingError(f"loss became {value} at step {step}; stopped, the last good checkpoint "
                                    f"(step {kept}) is kept in {last_path} and {best_path}", str(out),
                                    hint="lower --lr or check the dataset, then --resume")
            step += 1
            running = value if running is None else 0.95 * running + 0.05 * value
            if step % 10 == 0:
                curves.train(step, running, lr)
            if step % cfg.eval_every == 0 or step == cfg.iterations:
                val = validate(model, valid_ws, valid_index, cfg.history, dt, device, loss=cfg.loss,
                           w_weight=cfg.w_weight)
                history.append({"step": step, "train_loss": running, **val})
                save(val)
                curves.valid(step, val)
                if bar:
                    bar.set_postfix(loss=f"{running:.4g}", val=f"{val['loss']:.4g}", best=f"{best:.4g}", lr=f"{lr:.2g}")
            elif bar and step % 10 == 0:
                bar.set_postfix(loss=f"{running:.4g}", best=f"{best:.4g}", lr=f"{lr:.2g}")
            if bar:
                bar.update(1)
        if bar:
            bar.close()
    finally:
        curves.close()
    seconds = time.time() - t0
    summary = {"run": str(out), "model": str(best_path), "steps": step, "best_val_loss": best,
               "seconds": seconds, "samples_per_s": (step - done0) * cfg.batch / max(seconds, 1e-9),
               "history": history}
    files.write_json(out / "history.json", summary)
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
