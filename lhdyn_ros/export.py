"""``lhdyn export``: a checkpoint's one-step model as an ONNX graph, for planners outside Python.

    lhdyn export --onnx OUT.onnx RUN/model.pt       (or ``bundled`` for the bundled model)

The graph is :func:`lhdyn_ros.rollout.step` of the model (eval mode, float32):

- input ``window``: (B, H, 17) rows of steps ``[k-H, k)`` in the row layout of :mod:`lhdyn_ros.state`:
  ``p`` m and ``v`` m/s in the world frame, ``q = (w, x, y, z)`` body -> world, ``ω`` rad/s body frame, and
  the four motor speeds ``u`` in rad/s applied over each step (unscaled: the graph applies ``U_SCALE``);
- output ``next_state``: (B, 13) ``[p, v, q, ω]`` at step ``k``, the position integrated with the
  trapezoid rule over the model's step ``dt``.

``B`` is free; ``H`` is the model's history. A T-step forecast repeats the graph, sliding the window by one
row ``[next_state, u_k]`` each step (what :func:`lhdyn_ros.rollout.unroll` does). A model with an observer
(metadata ``observer`` = 1) has a second input ``history``, (B, H, 17): the forecast's first window, the
recorded one, from which the held disturbance and the estimated last state are computed; pass the same rows
as ``window`` at the first step and keep passing them while ``window`` slides (the graph puts the estimate
in place of the recorded last row wherever that row is in ``window``). The file's metadata
(``metadata_props``) records ``dt``, ``history``, the row columns and the source checkpoint's SHA-256.
After writing, the graph is run with onnxruntime (when installed) on a probe window and compared with the
eager step.
"""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch

from . import checkpoint, files, resources, rollout, state
from . import quaternion as quat
from .errors import ModelError, UsageError

INPUT = "window"
HISTORY_INPUT = "history"  # models with an observer only
OUTPUT = "next_state"
OPSET = 17
#: largest |onnxruntime - eager| accepted on the probe window (float32 arithmetic, states of order 10)
TOLERANCE = 1e-5


class OneStep(torch.nn.Module):
    """``window (B, H, 17) [, history (B, H, 17)] -> next_state (B, 13)``: :func:`lhdyn_ros.rollout.step` as a
    module; ``history`` (observer models) gives the rows the held disturbance is estimated from."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, window, history=None):
        if history is None:
            return rollout.step(self.model, window)
        start, extra = rollout.observe(self.model, history)
        # rows of the window equal to the recorded last row are that row: the observer's estimate replaces it
        recorded = (window == history[:, -1:]).all(dim=2, keepdim=True)
        window = torch.where(recorded, start[:, -1:], window)
        return rollout.step(self.model, window, **extra)


def input_names(model) -> list:
    """The graph's inputs for ``model``: ``window``, and ``history`` for a model with an observer."""
    return [INPUT, HISTORY_INPUT] if rollout.observes(model) else [INPUT]


def probe_window(history: int, batch: int = 3, seed: int = 0) -> torch.Tensor:
    """Plausible rows (B, H, 17): moving, rotating, motors near hover; for checks of an exported graph."""
    g = torch.Generator().manual_seed(seed)
    rows = torch.zeros(batch, history, state.ROW_DIM)
    rows[..., state.P] = torch.randn(batch, history, 3, generator=g)
    rows[..., state.V] = 3.0 * torch.randn(batch, history, 3, generator=g)
    wobble = 0.05 * torch.randn(batch, history, 4, generator=g)
    rows[..., state.Q] = quat.normalize(torch.randn(batch, 1, 4, generator=g) + wobble)
    rows[..., state.W] = torch.randn(batch, history, 3, generator=g)
    rows[..., state.U] = 600.0 + 100.0 * torch.rand(batch, history, 4, generator=g)
    return rows


def export_onnx(model_path, out_path) -> dict:
    """Write the one-step graph of checkpoint ``model_path`` to ``out_path`` (atomically); returns a summary
    (history, dt, and the probe's max difference to the eager step, None without onnxruntime)."""
    try:
        import onnx
    except ImportError as exc:
        raise UsageError("writing ONNX needs the onnx package", "--onnx",
                         hint="pip install 'lhdyn_ros[export]' (onnx, onnxruntime)") from exc
    model, info = checkpoint.load_model(model_path)
    model = model.float().eval()
    step = OneStep(model).eval()
    history = int(model.cfg.history)
    out = Path(out_path)
    example = probe_window(history, batch=2)
    names = input_names(model)
    diff = None

    def write(tmp: Path) -> None:
        nonlocal diff
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the TorchScript-based exporter announces its deprecation
            torch.onnx.export(step, (example,) * len(names), str(tmp), dynamo=False, input_names=names,
                              output_names=[OUTPUT], dynamic_axes={n: {0: "batch"} for n in names + [OUTPUT]},
                              opset_version=OPSET)
        graph = onnx.load(str(tmp))
        meta = {"dt": repr(float(model.cfg.dt)), "history": str(history),
                "row_columns": ",".join(state.ROW_COLUMNS),
                "state_columns": ",".join(state.ROW_COLUMNS[:state.STATE_DIM]),
                "u_scale": repr(state.U_SCALE), "source_sha256": files.file_sha256(model_path),
                "observer": str(int(rollout.observes(model)))}
        for key, value in meta.items():
            graph.metadata_props.add(key=key, value=value)
        onnx.save(graph, str(tmp))
        diff = check_onnx(tmp, model)  # a graph that disagrees with the model is never moved into place

    files.write_atomic(out, write)
    return {"path": str(out), "history": history, "dt": float(model.cfg.dt), "max_abs_diff": diff,
            "model": info["path"], "inputs": input_names(model)}


def check_onnx(onnx_path, model, batch: int = 3) -> float | None:
    """Max |onnxruntime - eager :class:`OneStep`| on a probe window (the first step of a forecast);
    ModelError above :data:`TOLERANCE`; None when onnxruntime is not installed."""
    try:
        import onnxruntime
    except ImportError:
        return None
    window = probe_window(int(model.cfg.history), batch=batch, seed=1)
    names = input_names(model)
    with torch.no_grad():
        want = OneStep(model)(*(window,) * len(names)).numpy()
    session = onnxruntime.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    got = session.run([OUTPUT], {n: window.numpy() for n in names})[0]
    diff = float(np.abs(got - want).max())
    if not diff <= TOLERANCE:
        raise ModelError(f"the exported graph differs from the model by {diff:.3g} (> {TOLERANCE:g})",
                         str(onnx_path),
                         hint="this model uses an operation the ONNX exporter translates differently")
    return diff


def add_arguments(p) -> None:
    p.add_argument("model", metavar="MODEL.pt", help="checkpoint: RUN/model.pt, or 'bundled' for the bundled model")
    p.add_argument("--onnx", required=True, metavar="OUT.onnx", help="write the one-step model here")


def run(args) -> int:
    s = export_onnx(resources.model_file(args.model), args.onnx)
    check = "not checked (no onnxruntime)" if s["max_abs_diff"] is None else \
        f"onnxruntime matches the model to {s['max_abs_diff']:.1e}"
    inputs = ", ".join(f"{n} (B, {s['history']}, {state.ROW_DIM})" for n in s["inputs"])
    print(f"lhdyn export: {s['path']}: {inputs} -> next_state (B, {state.STATE_DIM}), dt {s['dt']:g} s; {check}")
    return 0
