"""The paper's dynamics models (§IV-A, §IV-C, §V-B): an encoder over the history window, an MLP decoder,
and one of three predictor types that turn the decoder outputs into the next state.

Read top to bottom: config -> input features -> encoders (MLP, LSTM, GRU, TCN) -> decoder -> ``Network``
(encoder + decoder) -> ``DynamicsModel`` (the predictor types) -> presets and ``build_model``.

Conventions (see :mod:`lhdyn_ros.state`): a window is ``(B, H, 17)`` rows for steps ``[k-H, k)``, each the
state and the control applied at that step; the model returns the state at step ``k`` without position,
``[v, q, w]`` (B, 10). Positions are integrated by :mod:`lhdyn_ros.rollout`.

Predictor types (the output of step ``k`` is computed from the last row ``x_{k-1}`` of the window):

- ``decoupled`` (the paper's): two independent networks. The velocity network gives ``(Δv, Δω)`` added to
  ``v_{k-1}, ω_{k-1}``; the attitude network gives ``δq`` and ``q_k = normalize(δq ⊗ q_{k-1})``. The raw
  attitude output is offset by the identity quaternion (1, 0, 0, 0), so an untrained network predicts
  "no rotation" rather than a random one. ``attitude_frame="body"`` composes on the other side,
  ``q_k = normalize(q_{k-1} ⊗ δq)``: δq is then the rotation increment in the body frame, about
  ``exp(ω dt)``, linear in the body-rate inputs and far easier to learn than the world-frame increment
  ``exp(R(q) ω dt)`` (both are "δq ⊙ q" of the paper under one of the two quaternion conventions).
- ``multi_head``: one shared encoder, a velocity decoder head and an attitude decoder head, same outputs.
- ``full_state``: one encoder and one decoder giving ``(Δv, Δq, Δω)``; ``q_k = normalize(q_{k-1} + Δq)``.

Known kinematics in the structure (options beyond the paper, default off): ``velocity_frame="body"`` feeds
``v`` as ``R(q)ᵀ v`` and reads ``Δv`` as a body-frame specific-force increment, ``v_k = v_{k-1} + R(q_{k-1})
Δv + g dt`` (:data:`lhdyn_ros.state.GRAVITY`); ``rate_prior`` adds the first-order body-rate increment
``(0, ω̄ dt/2)`` to a body-frame δq; ``DynamicsModel.detach_attitude`` (training only) lets the velocity
network read ``q`` without its gradient, so velocity errors do not train the attitude network.

Physics prior (``prior="physics"``, with ``velocity_frame="body"``): the velocity network predicts the
residual of the nominal rigid-body model of :mod:`lhdyn_ros.baselines` (its coefficients fitted by least
squares on the training flights and stored as buffers): ``Δv = dt (c_T Σu² e3 - d ⊙ Rᵀv) + raw`` (body
frame, then rotated, plus the fitted gravity ``g dt``) and ``Δω = dt (A u² + k ⊙ (ω_y ω_z, ω_z ω_x, ω_x ω_y)
+ b) + raw``. An untrained network then forecasts what the fitted physics does; with ``rate_prior``
``midpoint`` the attitude too. With ``observer`` the prior also adds the disturbance that the nominal model
leaves unexplained over the forecast's history window (:func:`lhdyn_ros.baselines.window_estimate`, a
body-frame specific force), held over the forecast: the thrust-to-mass ratio and steady wind of *this*
vehicle and flight, which one fit over many vehicles cannot know; and the forecast starts from the same
fit's estimate of the last velocity and body rates instead of their last noisy measurement.
:meth:`DynamicsModel.observe` estimates both; :func:`lhdyn_ros.rollout.unroll` replaces the history's last
row by the estimate and passes the disturbance of the first window to every step.

TCN receptive field: one causal convolution per level, kernel ``k`` and dilations ``1, 2, 4, ...``, so the
output at the last step sees ``RF = 1 + (k-1) * (1 + 2 + 4 + ...)`` rows (15 for kernel 3 and 3 levels).
The encoder reads exactly the last ``RF`` rows: a window with ``history < RF`` (the paper's H 1, 5, 10) is
left-padded with zero feature rows up to ``RF``; with ``history >= RF`` the older rows never reach the
last column, and a streaming implementation that computes the newest column of every level from cached
older columns (``lhdyn_ros.engine``, ``fast`` mode) is exactly equal to recomputing the window.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from . import quaternion as quat
from . import state
from .baselines import body_accelerations, observed_start, window_estimate
from .options import option

#: Order of the input components inside the feature vector (any subset keeps this order).
INPUT_ORDER = ("v", "q", "w", "u")
ENCODERS = ("tcn", "gru", "lstm", "mlp")
PREDICTORS = ("decoupled", "multi_head", "full_state")
FRAMES = ("world", "body")
RATE_PRIORS = ("none", "last", "midpoint")
PRIORS = ("none", "physics")


# ----------------------------------------------------------------------------------------------- config
@dataclass
class ModelConfig:
    """Everything needed to rebuild a model (stored whole in every checkpoint).

    The fields declared with :func:`~lhdyn_ros.options.option` are ``lhdyn train``'s model flags
    (``--encoder`` ...); the layer sizes come from a :func:`preset`, ``dt`` from the dataset.

    ``encoder_sizes``: TCN channels per level / LSTM-GRU hidden size per layer / MLP layer widths.
    ``decoder_sizes``: hidden widths of the MLP decoder (a final linear layer maps to the outputs).
    """

    encoder: str = option("tcn", "encoder type", choices=ENCODERS)
    predictor: str = option("decoupled", "predictor type", choices=PREDICTORS)
    history: int = option(state.HISTORY, "history length H, steps", minimum=1, metavar="H")
    inputs: tuple = option(INPUT_ORDER, "input components, a subset of v,q,w,u", metavar="LIST")
    encoder_sizes: tuple = (512, 256, 256)
    decoder_sizes: tuple = (512, 256, 256)
    kernel_size: int = 3
    dropout: float = 0.0
    leaky_slope: float = 0.01
    #: how δq composes with q_t (decoupled, multi-head): "world" q' = δq ⊗ q, "body" q' = q ⊗ δq
    attitude_frame: str = option("world", "δq composition: world q'=δq⊗q or body q'=q⊗δq (see docs/training.md)",
                                 choices=FRAMES)
    #: frame of the velocity input and increment: "world" (the paper's) or "body" (see the module doc)
    velocity_frame: str = option("world", "velocity input and Δv: world (the paper's) or body with gravity "
                                 "added (see docs/training.md)", choices=FRAMES)
    #: add the first-order increment of the body rates to δq, q' = q ⊗ (1 + (0, ω̄ dt / 2) + raw): "none",
    #: "last" (ω̄ = ω_t, the attitude window's last rates) or "midpoint" (ω̄ = (ω_t + ω̂_{t+1}) / 2)
    rate_prior: str = option("none", "add the first-order body-rate increment (0, ω̄ dt/2) to δq: none, last or "
                             "midpoint rates (needs --attitude-frame body)", choices=RATE_PRIORS)
    #: model step, s (the dataset's grid); used by ``velocity_frame="body"``, ``rate_prior`` and ``prior``
    dt: float = state.DT
    #: "physics": the velocity network learns the residual of the fitted nominal model (module doc)
    prior: str = option("none", "physics: the velocity network learns the residual of the nominal physics model "
                        "fitted on the training flights (needs --velocity-frame body; see docs/training.md)",
                        choices=PRIORS)
    #: the physics prior adds the disturbance estimated from the forecast's history window (module doc)
    observer: bool = option(False, "the physics prior adds the disturbance estimated from each forecast's "
                            "history window (needs --prior physics; see docs/training.md)")

    def __post_init__(self):
        self.inputs = tuple(c for c in INPUT_ORDER if c in tuple(self.inputs))
        self.encoder_sizes = tuple(int(s) for s in self.encoder_sizes)
        self.decoder_sizes = tuple(int(s) for s in self.decoder_sizes)
        self.validate()

    def validate(self) -> None:
        if self.encoder not in ENCODERS:
            raise ValueError(f"encoder must be one of {ENCODERS}, not {self.encoder!r}")
        if self.predictor not in PREDICTORS:
            raise ValueError(f"predictor must be one of {PREDICTORS}, not {self.predictor!r}")
        if not self.inputs:
            raise ValueError(f"inputs must be a non-empty subset of {INPUT_ORDER}")
        if self.attitude_frame not in FRAMES:
            raise ValueError(f"attitude_frame must be one of {FRAMES}, not {self.attitude_frame!r}")
        if self.velocity_frame not in FRAMES:
            raise ValueError(f"velocity_frame must be one of {FRAMES}, not {self.velocity_frame!r}")
        if self.rate_prior not in RATE_PRIORS:
            raise ValueError(f"rate_prior must be one of {RATE_PRIORS}, not {self.rate_prior!r}")
        if self.rate_prior != "none" and (self.attitude_frame != "body" or self.predictor == "full_state"):
            raise ValueError("rate_prior needs attitude_frame 'body' and a decoupled or multi_head predictor")
        if self.prior not in PRIORS:
            raise ValueError(f"prior must be one of {PRIORS}, not {self.prior!r}")
        if self.prior == "physics" and self.velocity_frame != "body":
            raise ValueError("prior 'physics' needs velocity_frame 'body'")
        if self.observer and (self.prior != "physics" or self.history < 3):
            raise ValueError("observer needs prior 'physics' and history >= 3")
        if not self.dt > 0:
            raise ValueError(f"dt must be > 0 s, not {self.dt}")
        if self.history < 1:
            raise ValueError(f"history must be >= 1, not {self.history}")

    @property
    def n_features(self) -> int:
        return sum(_COMPONENT_DIM[c] for c in self.inputs)

    @property
    def dilations(self) -> tuple:
        return tuple(2 ** i for i in range(len(self.encoder_sizes)))

    @property
    def receptive_field(self) -> int:
        """Rows of the window the TCN's last output column depends on."""
        return 1 + (self.kernel_size - 1) * sum(self.dilations)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["inputs"] = list(self.inputs)
        d["encoder_sizes"] = list(self.encoder_sizes)
        d["decoder_sizes"] = list(self.decoder_sizes)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        known = {f for f in cls.__dataclass_fields__}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown model config keys {sorted(unknown)}")
        return cls(**d)


# --------------------------------------------------------------------------------------------- features
_COMPONENT_DIM = {"v": 3, "q": 4, "w": 3, "u": 4}


def features(rows, inputs=INPUT_ORDER, velocity_frame: str = "world"):
    """Network input from rows laid out as :mod:`lhdyn_ros.state`: ``(..., 17) -> (..., F)``.

    The selected components of ``[v, q, w, u * U_SCALE]`` concatenated in that order (position is never an
    input: the dynamics are position independent); ``velocity_frame="body"`` gives ``v`` in the body frame,
    ``R(q)ᵀ v``. Works on torch tensors (and NumPy arrays).
    """
    parts = []
    for c in INPUT_ORDER:
        if c not in inputs:
            continue
        x = rows[..., state.COMPONENTS[c]]
        if c == "v" and velocity_frame == "body":
            x = quat.rotate_inverse(rows[..., state.Q], x)
        parts.append(x * state.U_SCALE if c == "u" else x)
    if isinstance(rows, torch.Tensor):
        return torch.cat(parts, dim=-1)
    import numpy as np
    return np.concatenate(parts, axis=-1)


# --------------------------------------------------------------------------------------------- encoders
class MLPEncoder(nn.Module):
    """The flattened window ``(B, H * F)`` through fully connected layers with LeakyReLU."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        layers, width = [], cfg.history * cfg.n_features
        for size in cfg.encoder_sizes:
            layers += [nn.Linear(width, size), nn.LeakyReLU(cfg.leaky_slope), nn.Dropout(cfg.dropout)]
            width = size
        self.net = nn.Sequential(*layers)
        self.out_dim = width

    def forward(self, x):  # x: (B, H, F)
        return self.net(x.flatten(1))


class RNNEncoder(nn.Module):
    """A stacked LSTM or GRU over the window; the embedding is the top layer's output at the last step."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        kind = nn.LSTM if cfg.encoder == "lstm" else nn.GRU
        sizes = set(cfg.encoder_sizes)
        if len(sizes) != 1:
            raise ValueError(f"{cfg.encoder} layers must share one hidden size, got {cfg.encoder_sizes}")
        self.rnn = kind(cfg.n_features, cfg.encoder_sizes[0], num_layers=len(cfg.encoder_sizes),
                        batch_first=True, dropout=cfg.dropout if len(cfg.encoder_sizes) > 1 else 0.0)
        self.out_dim = cfg.encoder_sizes[0]

    def forward(self, x):  # x: (B, H, F)
        out, _ = self.rnn(x)
        return out[:, -1]


class TCNLevel(nn.Module):
    """One TCN level: causal dilated conv -> batch norm -> LeakyReLU -> dropout, plus a residual.

    ``conv`` has no padding of its own; :meth:`forward` pads ``(kernel-1) * dilation`` zeros on the left,
    so output column ``t`` depends on input columns ``t - (kernel-1)*dilation ... t`` only. ``residual`` is a
    1x1 convolution when the channel count changes, else the identity.
    """

    def __init__(self, c_in: int, c_out: int, kernel: int, dilation: int, slope: float, dropout: float):
        super().__init__()
        self.kernel, self.dilation = kernel, dilation
        self.pad = (kernel - 1) * dilation
        self.conv = nn.Conv1d(c_in, c_out, kernel, dilation=dilation)
        self.bn = nn.BatchNorm1d(c_out)
        self.act = nn.LeakyReLU(slope)
        self.drop = nn.Dropout(dropout)
        self.residual = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x):  # x: (B, C_in, L) -> (B, C_out, L)
        y = self.conv(nn.functional.pad(x, (self.pad, 0)))
        return self.drop(self.act(self.bn(y))) + self.residual(x)

    def column(self, taps, newest):
        """One output column from its inputs: ``taps`` (N, kernel * C_in) the input columns ``t - (k-1) d,
        ..., t`` concatenated (channels last), ``newest`` (N, C_in) the column ``t`` -> (N, C_out). The same
        arithmetic as :meth:`forward` at one column, written as a matmul (the TCN's step, used by
        :meth:`TCNEncoder.forward` and :meth:`TCNEncoder.push`)."""
        w = self.conv.weight.permute(0, 2, 1).reshape(self.conv.out_channels, -1)
        y = self.drop(self.act(self.bn(nn.functional.linear(taps, w, self.conv.bias))))
        if isinstance(self.residual, nn.Conv1d):
            newest = nn.functional.linear(newest, self.residual.weight[:, :, 0], self.residual.bias)
        return y + newest


class TCNEncoder(nn.Module):
    """Causal temporal convolutions (kernel 3, dilations 1, 2, 4); the embedding is the last column.

    Only the last ``receptive_field`` rows of the window can influence that column; a shorter window is
    left-padded with zero rows to that length (:meth:`crop`), so any history works. :meth:`forward` runs
    the levels on the columns that column actually depends on (7 of level 1, 3 of level 2, 1 of level 3
    for kernel 3): in eval mode this equals :meth:`forward_full` exactly; in training mode batch norm takes
    its batch statistics over those columns. It computes each conv as one matmul over the gathered
    columns (channels last), several times faster on a CPU than conv1d for these sizes.
    :meth:`forward_full` is the plain layer-by-layer version (same weights, equal up to float round-off).
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.receptive_field = cfg.receptive_field
        levels, c_in = [], cfg.n_features
        for size, dilation in zip(cfg.encoder_sizes, cfg.dilations):
            levels.append(TCNLevel(c_in, size, cfg.kernel_size, dilation, cfg.leaky_slope, cfg.dropout))
            c_in = size
        self.levels = nn.ModuleList(levels)
        self.out_dim = c_in
        for i, (gather, res) in enumerate(_tcn_plan(cfg.kernel_size, cfg.dilations)):
            self.register_buffer(f"_gather{i}", torch.tensor(gather), persistent=False)
            self.register_buffer(f"_res{i}", torch.tensor(res), persistent=False)

    def crop(self, x):
        """``(B, H, F) -> (B, RF, F)``: the last RF rows, or the window left-padded with zero rows."""
        short = self.receptive_field - x.shape[1]
        return nn.functional.pad(x, (0, 0, short, 0)) if short > 0 else x[:, -self.receptive_field:]

    def forward(self, x):  # x: (B, H, F) -> (B, C)
        h = self.crop(x)  # (B, RF, F), channels last; all RF columns feed level 1
        batch = h.shape[0]
        for i, level in enumerate(self.levels):
            gather, res = getattr(self, f"_gather{i}"), getattr(self, f"_res{i}")
            n_out = len(res)
            # the dilated conv at the needed columns only: each output's kernel taps gathered side by side
            taps = h[:, gather].reshape(batch * n_out, -1)
            h = level.column(taps, h[:, res].reshape(batch * n_out, -1)).reshape(batch, n_out, -1)
        return h[:, -1]

    def stream_state(self, batch: int, like=None) -> list:
        """Zero caches for :meth:`push`: per level (batch, (kernel-1) * dilation, C_in), the input columns
        before the newest one that the level's next output reads."""
        return [torch.zeros(batch, lv.pad, lv.conv.in_channels, dtype=None if like is None else like.dtype)
                for lv in self.levels]

    def push(self, caches: list, x):
        """Streaming: the newest feature row ``x`` (B, F) and the caches of :meth:`stream_state` -> (the
        embedding at this row (B, C), the caches moved on by one row). After the last ``receptive_field``
        rows of a window were pushed (from zero caches), the embedding equals :meth:`forward` on that window
        (the older columns it reads are then free of the zero start)."""
        out, h = [], x
        for level, cache in zip(self.levels, caches):
            cols = torch.cat([cache, h.unsqueeze(1)], dim=1)  # (B, pad + 1, C_in), oldest first
            h = level.column(cols[:, ::level.dilation].reshape(cols.shape[0], -1), h)
            out.append(cols[:, 1:])
        return h, out

    def forward_full(self, x):  # every column of every level, then the last one
        h = self.crop(x).transpose(1, 2)
        for level in self.levels:
            h = level(h)
        return h[:, :, -1]


def _tcn_plan(kernel: int, dilations) -> list:
    """Per level: (gather index, residual index) into that level's input columns, for the pruned forward.

    Columns are numbered 0 .. RF-1 in the cropped window. Going down from the last column, a level of
    dilation ``d`` that must output columns ``outs`` reads ``c - d*(kernel-1-j)``, j = 0..kernel-1, for each;
    the gather index lists those output by output, so an undilated conv of stride ``kernel`` over the
    gathered columns computes the dilated causal conv at exactly ``outs``.
    """
    rf = 1 + (kernel - 1) * sum(dilations)
    outs = [rf - 1]
    levels = []
    for d in reversed(dilations):
        ins = sorted({c - d * j for c in outs for j in range(kernel)})
        levels.append((d, outs, ins))
        outs = ins
    plan = []
    for d, outs, ins in reversed(levels):
        pos = {c: i for i, c in enumerate(ins)}
        gather = [pos[c - d * (kernel - 1 - j)] for c in outs for j in range(kernel)]
        plan.append((gather, [pos[c] for c in outs]))
    return plan


def make_encoder(cfg: ModelConfig) -> nn.Module:
    if cfg.encoder == "tcn":
        return TCNEncoder(cfg)
    if cfg.encoder in ("lstm", "gru"):
        return RNNEncoder(cfg)
    return MLPEncoder(cfg)


# ---------------------------------------------------------------------------------------------- decoder
class Decoder(nn.Module):
    """MLP from the embedding to ``out_dim`` raw outputs (hidden layers with LeakyReLU, linear output)."""

    def __init__(self, in_dim: int, sizes, out_dim: int, slope: float, dropout: float):
        super().__init__()
        layers, width = [], in_dim
        for size in sizes:
            layers += [nn.Linear(width, size), nn.LeakyReLU(slope), nn.Dropout(dropout)]
            width = size
        self.hidden = nn.Sequential(*layers)
        self.out = nn.Linear(width, out_dim)
        # start close to "state unchanged": small output weights, zero bias
        nn.init.uniform_(self.out.weight, -1e-3, 1e-3)
        nn.init.zeros_(self.out.bias)

    def forward(self, e):
        return self.out(self.hidden(e))


class Network(nn.Module):
    """Encoder + decoder: features ``(B, H, F)`` -> raw outputs ``(B, out_dim)``."""

    def __init__(self, cfg: ModelConfig, out_dim: int):
        super().__init__()
        self.encoder = make_encoder(cfg)
        self.decoder = Decoder(self.encoder.out_dim, cfg.decoder_sizes, out_dim, cfg.leaky_slope, cfg.dropout)

    def forward(self, x):
        return self.decoder(self.encoder(x))


# ------------------------------------------------------------------------------------------- predictors
_IDENTITY = (1.0, 0.0, 0.0, 0.0)


class DynamicsModel(nn.Module):
    """A window of rows -> the next ``[v, q, w]`` (B, 10), for one of the three predictor types.

    Sub-networks by type (each part is a plain module so the engine can batch or stream them):
    ``decoupled``: ``velocity_net``, ``attitude_net`` (each a :class:`Network`); ``multi_head``:
    ``encoder``, ``velocity_head``, ``attitude_head``; ``full_state``: ``net``.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        if cfg.predictor == "decoupled":
            self.velocity_net = Network(cfg, 6)
            self.attitude_net = Network(cfg, 4)
        elif cfg.predictor == "multi_head":
            self.encoder = make_encoder(cfg)
            d = self.encoder.out_dim
            self.velocity_head = Decoder(d, cfg.decoder_sizes, 6, cfg.leaky_slope, cfg.dropout)
            self.attitude_head = Decoder(d, cfg.decoder_sizes, 4, cfg.leaky_slope, cfg.dropout)
        else:
            self.net = Network(cfg, 10)
        #: training only (set by ``lhdyn train --detach-attitude``): the velocity network reads the
        #: attitude without its gradient, so velocity errors do not train the attitude network
        self.detach_attitude = False
        self.register_buffer("identity_q", torch.tensor(_IDENTITY), persistent=False)
        self.register_buffer("gravity_step", torch.tensor(state.GRAVITY) * cfg.dt, persistent=False)
        if cfg.prior == "physics":  # coefficients of baselines.NominalPhysics, set by set_physics_prior
            for name, shape in PHYSICS_PRIOR_SHAPES.items():
                self.register_buffer(f"prior_{name}", torch.zeros(shape))
            self.prior_g.copy_(torch.tensor(state.GRAVITY))
        if cfg.velocity_frame == "body" and cfg.prior == "none":  # start at "hover holds": thrust balances g
            if cfg.predictor == "decoupled":
                out = self.velocity_net.decoder.out
            elif cfg.predictor == "multi_head":
                out = self.velocity_head.out
            else:
                out = self.net.decoder.out
            with torch.no_grad():
                out.bias[0:3] = -self.gravity_step

    @property
    def history(self) -> int:
        return self.cfg.history

    def set_physics_prior(self, params: dict) -> None:
        """Set the prior's coefficients from :func:`lhdyn_ros.baselines.fit_physics`' result."""
        with torch.no_grad():
            for name, shape in PHYSICS_PRIOR_SHAPES.items():
                getattr(self, f"prior_{name}").copy_(torch.as_tensor(params[_PRIOR_KEYS[name]],
                                                                     dtype=torch.float32).reshape(shape))

    def g_step(self) -> torch.Tensor:
        """Gravity times dt, world frame (the fitted one under the physics prior)."""
        return self.prior_g * self.cfg.dt if self.cfg.prior == "physics" else self.gravity_step

    def prior_increment(self, last_rows):
        """``dt (c_T Σu² e3 - d ⊙ Rᵀv, A u² + k ⊙ gyro(ω) + b)`` (B, 6) of the physics prior, body frame."""
        f, w_dot = body_accelerations(last_rows, self.prior_thrust, self.prior_drag, self.prior_mixer,
                                      self.prior_gyro, self.prior_bias)
        return torch.cat([f, w_dot], dim=1) * self.cfg.dt

    def observe(self, rows):
        """``(rows with the estimated last state, dt d_a (B, 3))``: the observer over a window ``rows``
        (B, H, 17), :func:`lhdyn_ros.baselines.window_estimate` with the prior's coefficients; ``dt d_a`` is the
        per-step velocity increment, body frame."""
        d, v, w = window_estimate(rows, self.prior_g, self.prior_thrust, self.prior_drag, self.prior_mixer,
                                  self.prior_gyro, self.prior_bias, self.cfg.dt)
        return observed_start(rows, v, w), d * self.cfg.dt

    def features(self, rows):
        return features(rows, self.cfg.inputs, self.cfg.velocity_frame)

    def raw_outputs(self, feat_vel, feat_att=None):
        """Raw network outputs ``(vel (B, 6) = [Δv, Δω], att (B, 4))`` from input features.

        ``feat_att`` feeds the attitude network of a decoupled model (default: ``feat_vel``); other types
        use ``feat_vel`` only. For ``full_state`` ``att`` is the additive ``Δq``.
        """
        p = self.cfg.predictor
        if p == "decoupled":
            return self.velocity_net(feat_vel), self.attitude_net(feat_vel if feat_att is None else feat_att)
        if p == "multi_head":
            e = self.encoder(feat_vel)
            return self.velocity_head(e), self.attitude_head(e)
        out = self.net(feat_vel)
        return torch.cat([out[:, 0:3], out[:, 7:10]], dim=1), out[:, 3:7]

    def stream_state(self, batch: int) -> list:
        """Zero caches for :meth:`push` (TCN encoders only): :meth:`TCNEncoder.stream_state` of each encoder
        of the model, velocity network's first for a decoupled one."""
        encoders = self.encoders()
        if not all(isinstance(e, TCNEncoder) for e in encoders):
            raise ValueError(f"streaming needs TCN encoders, not {self.cfg.encoder}")
        return [c for e in encoders for c in e.stream_state(batch)]

    def encoders(self) -> list:
        p = self.cfg.predictor
        if p == "decoupled":
            return [self.velocity_net.encoder, self.attitude_net.encoder]
        return [self.encoder] if p == "multi_head" else [self.net.encoder]

    def push(self, caches: list, feat):
        """:meth:`raw_outputs` streamed: the newest feature row ``feat`` (B, F) and the caches of
        :meth:`stream_state` -> ``(vel, att, caches moved on by one row)``; equal to :meth:`raw_outputs` on
        a window once its last ``receptive_field`` rows were pushed (see :meth:`TCNEncoder.push`)."""
        p = self.cfg.predictor
        if p == "decoupled":
            n = len(self.velocity_net.encoder.levels)
            ev, cv = self.velocity_net.encoder.push(caches[:n], feat)
            ea, ca = self.attitude_net.encoder.push(caches[n:], feat)
            return self.velocity_net.decoder(ev), self.attitude_net.decoder(ea), cv + ca
        if p == "multi_head":
            e, c = self.encoder.push(caches, feat)
            return self.velocity_head(e), self.attitude_head(e), c
        e, c = self.net.encoder.push(caches, feat)
        out = self.net.decoder(e)
        return torch.cat([out[:, 0:3], out[:, 7:10]], dim=1), out[:, 3:7], c

    def compose(self, last_vel_rows, vel, att, last_att_rows=None, disturbance=None):
        """Next ``[v, q, w]`` from the window's last rows ``(B, 17)`` and the raw outputs.

        ``last_att_rows`` gives the attitude the attitude output is applied to (default ``last_vel_rows``);
        ``disturbance`` the observer's ``dt d_a`` (B, 3), added to the prior's Δv (``observer`` only).
        """
        cfg = self.cfg
        last_att_rows = last_vel_rows if last_att_rows is None else last_att_rows
        if cfg.prior == "physics":
            vel = vel + self.prior_increment(last_vel_rows)
        if disturbance is not None:
            vel = torch.cat([vel[:, 0:3] + disturbance, vel[:, 3:6]], dim=1)
        dv = vel[:, 0:3]
        if cfg.velocity_frame == "body":  # a body-frame specific-force increment, gravity added in the world
            dv = quat.rotate(last_vel_rows[:, state.Q], dv) + self.g_step()
        v = last_vel_rows[:, state.V] + dv
        w = last_vel_rows[:, state.W] + vel[:, 3:6]
        q_prev = last_att_rows[:, state.Q]
        if cfg.predictor == "full_state":
            q = quat.normalize(q_prev + att)
        elif cfg.attitude_frame == "body":
            dq = att + self.identity_q
            if cfg.rate_prior != "none":  # the learned δq is the residual on the kinematic (0, ω̄ dt / 2)
                rates = last_att_rows[:, state.W]
                if cfg.rate_prior == "midpoint":
                    rates = 0.5 * (rates + w)
                dq = dq + nn.functional.pad(rates * (0.5 * cfg.dt), (1, 0))
            q = quat.normalize(quat.multiply(q_prev, dq))
        else:
            q = quat.normalize(quat.multiply(att + self.identity_q, q_prev))
        return torch.cat([v, q, w], dim=1)

    def forward(self, rows, att_rows=None, disturbance=None):
        """``rows`` (B, H, 17) -> next ``[v, q, w]`` (B, 10). ``att_rows``: the attitude network's own window
        (decoupled models, the paper's evaluation protocol); default ``rows``. ``disturbance``: the
        observer's estimate held over a forecast (``observer`` only; default: estimated from ``rows``)."""
        if self.cfg.observer and disturbance is None:
            disturbance = self.observe(rows)[1]
        if att_rows is None and self.detach_attitude and torch.is_grad_enabled():
            att_rows = rows  # the attitude network keeps the graph, the velocity network reads a detached q
            rows = torch.cat([rows[..., :state.Q.start], rows[..., state.Q].detach(), rows[..., state.Q.stop:]], -1)
        fa = None if att_rows is None else self.features(att_rows)
        vel, att = self.raw_outputs(self.features(rows), fa)
        return self.compose(rows[:, -1], vel, att, None if att_rows is None else att_rows[:, -1], disturbance)


#: buffer name -> shape of the physics prior's coefficients (see :class:`lhdyn_ros.baselines.NominalPhysics`)
PHYSICS_PRIOR_SHAPES = {"g": (3,), "thrust": (1,), "drag": (3,), "mixer": (3, 4), "gyro": (3,), "bias": (3,)}
_PRIOR_KEYS = {"g": "g", "thrust": "c_thrust", "drag": "drag", "mixer": "mixer", "gyro": "gyro", "bias": "bias"}


# ---------------------------------------------------------------------------------------------- presets
_PAPER_ENCODERS = {"tcn": (512, 256, 256), "lstm": (512, 512, 512), "gru": (512, 512, 512),
                   "mlp": (1024, 512, 512)}
_COMPACT_ENCODERS = {"tcn": (64, 64, 64), "lstm": (64, 64), "gru": (64, 64), "mlp": (256, 128, 128)}
PRESETS = ("paper", "compact")
#: The paper's real-time bound on the parameter count (§V-B), for one network.
PAPER_PARAM_BOUND = 5.2e6


def preset(name: str, **overrides) -> ModelConfig:
    """``paper``: §V-B sizes. ``compact``: small enough to train a useful model in ~15 min on 2 CPU cores.

    ``overrides`` replace any :class:`ModelConfig` field (e.g. ``encoder="gru", history=1``); the encoder
    sizes follow the chosen encoder unless ``encoder_sizes`` is given.
    """
    if name not in PRESETS:
        raise ValueError(f"preset must be one of {PRESETS}, not {name!r}")
    encoder = overrides.get("encoder", ModelConfig.encoder)
    sizes = (_PAPER_ENCODERS if name == "paper" else _COMPACT_ENCODERS)[encoder]
    decoder = (512, 256, 256) if name == "paper" else (128, 64)
    base = dict(encoder=encoder, encoder_sizes=sizes, decoder_sizes=decoder)
    base.update(overrides)
    return ModelConfig(**base)


def build_model(cfg: ModelConfig) -> DynamicsModel:
    """A freshly initialised :class:`DynamicsModel` for ``cfg``."""
    return DynamicsModel(cfg)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def describe(model: DynamicsModel) -> str:
    """One line: type, sizes and parameter counts (per network, vs the paper's 5.2 M bound)."""
    cfg = model.cfg
    total = count_parameters(model)
    if cfg.predictor == "decoupled":
        per = max(count_parameters(model.velocity_net), count_parameters(model.attitude_net))
        parts = f"{total / 1e6:.3f} M parameters ({per / 1e6:.3f} M per network"
    else:
        per = total
        parts = f"{total / 1e6:.3f} M parameters (one network"
    bound = "within" if per <= PAPER_PARAM_BOUND else "ABOVE"
    text = (f"{cfg.predictor} {cfg.encoder.upper()} encoder {list(cfg.encoder_sizes)} decoder "
            f"{list(cfg.decoder_sizes)}, H {cfg.history}, inputs {''.join(cfg.inputs)}: {parts}, "
            f"{bound} the paper's {PAPER_PARAM_BOUND / 1e6:.1f} M bound)")
    if cfg.encoder == "tcn":
        text += f", receptive field {cfg.receptive_field}"
    return text


__all__ = ["ModelConfig", "features", "preset", "build_model", "DynamicsModel", "Network", "TCNEncoder",
           "TCNLevel", "RNNEncoder", "MLPEncoder", "Decoder", "count_parameters", "describe", "INPUT_ORDER",
           "ENCODERS", "PREDICTORS", "PRESETS", "FRAMES", "RATE_PRIORS", "PRIORS", "PAPER_PARAM_BOUND",
           "PHYSICS_PRIOR_SHAPES"]
