"""Model checkpoints: one ``torch.save`` file of plain containers, loadable with ``weights_only=True``.

Contents (a dict)::

    format          "lhdyn-model/1"
    config          ModelConfig.to_dict()            (the whole model config)
    state_dict      the weights
    preprocessing   rate_hz, dt, history, u_scale, inputs, row_columns, frames, units
    dataset         fingerprint, path, splits used
    metrics         validation metrics of these weights
    train           optional: step, optimizer/scheduler state, rng state, train config (for --resume)

Files are written atomically (a temporary file in the same directory, then ``os.replace``), so a kill at
any moment leaves either the old or the new checkpoint, never a torn one.
"""
from __future__ import annotations

import os
import pickle
import zipfile
from pathlib import Path

import torch

from . import state
from .data.flight import file_sha256  # noqa: F401  (ties an evaluation result to the exact weights)
from .errors import ModelError
from .model import DynamicsModel, ModelConfig, build_model

FORMAT = "lhdyn-model/1"


def preprocessing(cfg: ModelConfig, rate_hz: float) -> dict:
    """The input conventions a model was trained with (checked again by the node and evaluation)."""
    return {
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
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {
        "format": FORMAT,
        "config": model.cfg.to_dict(),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "preprocessing": preprocessing(model.cfg, rate_hz),
        "dataset": dict(dataset or {}),
        "metrics": dict(metrics or {}),
    }
    if train is not None:
        blob["train"] = train
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        torch.save(blob, tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def write_text_atomic(path, text: str) -> Path:
    """Write ``text`` to ``path`` through ``.NAME.tmpPID`` and a rename: a kill leaves the old file or the
    new one, never a torn one (the temporary file is removed by :func:`clean_stale`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def clean_stale(directory) -> int:
    """Remove temporary files of checkpoint writes whose process is gone (killed mid-write). Returns how
    many were removed."""
    removed = 0
    for tmp in Path(directory).glob(".*.tmp*"):
        pid = tmp.name.rsplit(".tmp", 1)[-1]
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            os.kill(int(pid), 0)
            continue  # a live process is writing it
        except ProcessLookupError:
            pass
        except PermissionError:
            continue
        try:
            tmp.unlink()
            removed += 1
        except OSError:
            pass
    return removed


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
