"""Model checkpoints: one ``torch.save`` file of plain containers, loadable with ``weights_only=True``.

Contents (a dict)::

    format          "lhdyn-model/1"
    config          ModelConfig.to_dict()            (the whole model config)
    state_dict      the weights
    preprocessing   rate_hz, dt, history, u_scale, inputs, row_columns, frames, units, motors
    dataset         fingerprint, path, splits used
    metrics         validation metrics of these weights
    train           optional (for --resume): step, AdamW state, torch RNG state, train config, best
                    validation loss, validation history, dataset fingerprint; no scheduler state: the
                    learning rate is a function of the step (lhdyn_ros.train.learning_rate)

Files are written atomically (:func:`lhdyn_ros.files.write_atomic`), so a kill at any moment leaves either
the old or the new checkpoint, never a torn one.
"""
from __future__ import annotations

import pickle
import zipfile
from pathlib import Path

import torch

from . import files, state
from .errors import ModelError
from .model import DynamicsModel, ModelConfig, build_model

FORMAT = "lhdyn-model/1"


def preprocessing(cfg: ModelConfig, rate_hz: float, motors: dict | None = None) -> dict:
    """The input conventions a model was trained with (checked again by the node and evaluation); ``motors``:
    the dataset's motor input record (units, thrust curve; :class:`lhdyn_ros.data.motors.MotorInput`)."""
    return {
        "motors": dict(motors or {"units": "rad_s"}),
        "rate_hz": float(rate_hz),
        "dt": 1.0 / float(rate_hz),
        "history": int(cfg.history),
        "u_scale": state.U_SCALE,
        "inputs": list(cfg.inputs),
        "row_columns": list(state.ROW_COLUMNS),
        "frames": dict(state.ROW_FRAMES),
        "units": dict(state.ROW_UNITS),
        "position_integration": "trapezoid",
    }


def save_checkpoint(path, model: DynamicsModel, rate_hz: float, dataset: dict | None = None,
                    metrics: dict | None = None, train: dict | None = None) -> Path:
    """Write ``model`` (+ optional training state) to ``path`` atomically. Returns the path."""
    path = Path(path)
    blob = {
        "format": FORMAT,
        "config": model.cfg.to_dict(),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "preprocessing": preprocessing(model.cfg, rate_hz, (dataset or {}).get("motors")),
        "dataset": dict(dataset or {}),
        "metrics": dict(metrics or {}),
    }
    if train is not None:
        blob["train"] = train
    files.write_atomic(path, lambda tmp: torch.save(blob, tmp))
    return path


def read_checkpoint(path, map_location="cpu") -> dict:
    """The raw checkpoint dict, checked for format; :class:`ModelError` if missing or unreadable."""
    path = Path(path)
    if not path.is_file():
        raise ModelError("model file does not exist", str(path),
                         hint="train one with `lhdyn train` or use the bundled model")
    try:
        blob = torch.load(path, map_location=map_location, weights_only=True)
    except (RuntimeError, pickle.UnpicklingError, zipfile.BadZipFile, EOFError, OSError, ValueError) as exc:
        text = str(exc).strip()
        if "Weights only load failed" in text or not text:
            text = f"{type(exc).__name__}: not a torch file of plain tensors and containers"
        raise ModelError(f"not a readable lhdyn checkpoint ({text.splitlines()[0][:160]})", str(path),
                         hint="the file is corrupt or not a model; re-train or re-copy it") from exc
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        found = blob.get("format") if isinstance(blob, dict) else type(blob).__name__
        raise ModelError(f"checkpoint format {found!r}, expected {FORMAT!r}", str(path),
                         hint="re-train the model with this version of lhdyn")
    for key in ("config", "state_dict", "preprocessing"):
        if key not in blob:
            raise ModelError(f"checkpoint has no {key!r}", str(path), hint="re-train the model")
    return blob


def load_model(path, map_location="cpu"):
    """``(model in eval mode, info)``; ``info`` is the checkpoint without the weights and training state.

    Raises :class:`ModelError` (one clear line) for a missing, corrupt or incompatible file.
    """
    blob = read_checkpoint(path, map_location)
    try:
        cfg = ModelConfig.from_dict(dict(blob["config"]))
    except (TypeError, ValueError) as exc:
        raise ModelError(f"incompatible model config: {exc}", str(path), hint="re-train the model") from exc
    pre = blob["preprocessing"]
    if list(pre.get("row_columns", [])) != list(state.ROW_COLUMNS) or pre.get("u_scale") != state.U_SCALE:
        raise ModelError("checkpoint uses a different row layout or control scaling", str(path),
                         hint="re-train the model with this version of lhdyn")
    if int(pre.get("history", cfg.history)) != cfg.history:
        raise ModelError("checkpoint history does not match its model config", str(path), hint="re-train")
    if abs(float(pre.get("dt", cfg.dt)) - cfg.dt) > 1e-9 * cfg.dt:
        raise ModelError(f"checkpoint step {pre.get('dt')} s does not match its model config ({cfg.dt} s)",
                         str(path), hint="re-train")
    model = build_model(cfg)
    try:
        model.load_state_dict(blob["state_dict"])
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()
        raise ModelError(f"weights do not match the config ({' '.join(first[:2])[:200]})", str(path),
                         hint="the checkpoint is damaged or from another version; re-train") from exc
    model.to(map_location).eval()
    info = {k: v for k, v in blob.items() if k not in ("state_dict", "train")}
    info["config"] = cfg
    info["path"] = str(path)
    return model, info
