"""The forecast engine: 60-step coupled rollouts of a trained model, fast, for the node and ``lhdyn evaluate``.

``ForecastEngine(model, info, mode)`` has one call, :meth:`ForecastEngine.forecast`: history rows
``(K, H, 17)`` (layout of :mod:`lhdyn_ros.state`, u in rad/s) and future controls ``(K, T, 4)`` (rad/s, the
controls of steps ``k .. k+T-1`` as in :func:`lhdyn_ros.rollout.unroll`) -> ``(K, T, 13)`` states
``[p, v, q, w]`` for steps ``k .. k+T-1``, coupled protocol (each network reads the other's predictions).
:meth:`ForecastEngine.forecast_candidates` takes one history and K control sequences in the planners'
convention instead (:func:`candidate_inputs`: control j acts over ``[t + j·dt, t + (j+1)·dt)``).

Modes:

- ``exact``: the model's own modules on a sliding view of one preallocated row buffer; the same arithmetic
  as the eager reference :func:`lhdyn_ros.rollout.unroll`, so it equals it to float rounding (tested to
  1e-5). Works for every encoder and predictor type.
- ``fast`` (decoupled TCN, H >= RF only; other models fall back to ``exact``): the TCN is *streamed*. A TCN's last
  output column depends only on the last ``RF <= H`` rows (see :mod:`lhdyn_ros.model`), so after one
  full pass over the history, each step computes just the newest column of every level from cached older
  columns. Batch norm is folded into the convolutions, both networks run in one batched matmul per layer
  (the first level shares its input, so its convolution, both networks' and the residuals, is one matmul),
  the whole state update (velocity rotated by R(q) plus gravity, rates, quaternion product, the rate prior)
  is one batched matmul with a matrix quadratic in ``[ω, q, 1]`` (:func:`_update_map`); the physics prior's
  control part is computed for all steps before the loop and its state part (drag, gyroscopic) by one small
  matmul per step that also gives the body velocity (:func:`_post_map`); the observer runs as a TorchScript
  trace (:func:`_observer`); positions are integrated once after the loop, and all buffers are allocated
  once per batch size. The per-step loop is TorchScript, which removes the Python interpreter from it; at
  batch 1 its time is the count of tensor ops (~1 µs each), so it is written with as few as it takes.
  Agreement with ``exact`` is float32 rounding (tested).

Inputs may be NumPy arrays or torch tensors; the result has the same kind (NumPy float64 / torch float32).
"""
from __future__ import annotations

import warnings
from typing import List

import numpy as np
import torch
from torch import nn

from . import quaternion as quat
from . import rollout, state

MODES = ("fast", "exact")

# Internal column order of the fast engine's state buffer: [v, w, q, 1, u * U_SCALE, v_body, X]. v, w and q
# sit together so that the whole state update is one batched matmul (see :func:`_update_map`); [w, q, 1]
# is one view whose outer product gives that update's matrix (the constant 1 carries its linear and constant
# terms); the first level's weights are permuted to read this order instead of model.features' [v, q, w, u]
# (v_body = R(q)ᵀ v is what a ``velocity_frame="body"`` model reads as its v input). X (physics prior only):
# the prior's increment dt [Δv_body, Δω] of the column, added to the velocity network's raw output.
_S_V, _S_W, _S_Q, _S_ONE, _S_U, _S_VB = slice(0, 3), slice(3, 6), slice(6, 10), 10, slice(11, 15), slice(15, 18)
_S_DIM, _S_DIM_PRIOR = 18, 24
_FEATURE_COLUMN = {"v": (0, 3), "q": (6, 10), "w": (3, 6), "u": (11, 15)}  # -> columns of the S buffer
_BODY_V_COLUMN = (15, 18)
_N_OUT = 7  # decoder outputs per network in the fast engine: velocity [Δv, Δω, 1], attitude [δq, 0, 0, 0]
# z = [w, q, 1] (S columns 3:11), the vector whose outer product the per-step matrices are linear in
_Z_Q, _Z_ONE = slice(3, 7), 7


def _control_map(model) -> torch.Tensor:
    """(4, 6) map from ``(u·U_SCALE)²`` to the physics prior's control part of ``dt [Δv_body, Δω]`` (thrust
    and mixer of :meth:`lhdyn_ros.model.DynamicsModel.prior_increment`); its state part is :func:`_post_map`,
    its constant ``dt b`` is folded into the velocity decoder's output bias (:class:`_StreamedDecoupledTCN`)."""
    M = torch.zeros(4, 6)
    dt = float(model.cfg.dt)
    M[:, 2] = model.prior_thrust * dt
    M[:, 3:6] = model.prior_mixer.t() * dt
    return M


def _quat_product_matrix() -> torch.Tensor:
    """(16, 4) matrix E whose row ``4j + k`` is ``e_j ⊗ e_k`` of the basis quaternions (Hamilton), taken
    from :func:`lhdyn_ros.quaternion.multiply`: ``a ⊗ b = Σ_jk a_j b_k E[4j + k]``."""
    basis = torch.eye(4)
    return quat.multiply(basis[:, None, :].expand(4, 4, 4), basis[None, :, :].expand(4, 4, 4)).reshape(16, 4)


def _rotation_matrix_map() -> torch.Tensor:
    """(16, 9) matrix M with ``R(q).reshape(-1, 9) = (q[:, :, None] * q[:, None, :]).reshape(-1, 16) @ M``
    for unit q (row-major R, body -> world), derived from :func:`lhdyn_ros.quaternion.rotate`.

    Each entry of R is a quadratic form in q once the unit norm is written as ``|q|² = 1``: the form's
    coefficients come from rotating the basis vectors by the basis quaternions and their pairwise sums.
    """
    eye = torch.eye(4, dtype=torch.float64)

    def f(q):  # |q|² R(q / |q|), homogeneous of degree 2, as (9,) row-major
        n2 = float(q.dot(q))
        cols = quat.rotate((q / n2 ** 0.5).expand(3, 4), torch.eye(3, dtype=torch.float64))  # row j: R e_j
        return n2 * cols.t().reshape(9)

    M = torch.zeros(4, 4, 9, dtype=torch.float64)
    for a in range(4):
        M[a, a] = f(eye[a])
        for b in range(a + 1, 4):
            M[a, b] = M[b, a] = 0.5 * (f(eye[a] + eye[b]) - f(eye[a]) - f(eye[b]))
    return M.reshape(16, 9)


def _update_map(vel_body: bool, body_frame: bool, g_step: torch.Tensor, rate_prior: str,
                dt: float) -> torch.Tensor:
    """(8, 8, 10, 2·_N_OUT) map from ``z ⊗ z``, ``z = [ω, q, 1]``, to the step matrix A.

    One step of the coupled model is ``[v, w, q]' = [v, w, q] + A [e_vel, e_att]`` (then q normalised),
    with the decoders' outputs ``e_vel = [Δv, Δω, 1]`` and ``e_att = [δq, 0, 0, 0]``:

    - v rows: ``R(q)`` on Δv and ``g dt`` on the 1 (``vel_body``), else the identity on Δv;
    - ω rows: the identity on Δω;
    - q rows: ``q ⊗ ·`` (``body_frame``) or ``· ⊗ q`` on δq, so that ``q + A δq = q ⊗ (1 + δq)`` (or
      ``(1 + δq) ⊗ q``): the model's raw attitude output is the offset from the identity quaternion. The
      rate prior's ``δq += (0, ω̄ dt / 2)`` is ``q ⊗ (0, ω dt / 2)`` on the 1 and, for ``midpoint``
      (``ω̄ = ω + Δω / 2``), ``q ⊗ (0, Δω dt / 4)`` on Δω.

    Every entry is a constant, linear in ω or q, or quadratic in them, so all are quadratic forms in z
    (constants on ``1·1``, linear terms on ``z_a·1``, R(q) on ``q_a q_b`` for unit q, the rates on ``ω_i q_a``).
    """
    n = _N_OUT
    A = torch.zeros(8, 8, 10, 2 * n, dtype=torch.float64)
    one, q0 = _Z_ONE, _Z_Q.start
    for j in range(3, 6):
        A[one, one, j, j] = 1.0
    if vel_body:
        A[_Z_Q, _Z_Q, 0:3, 0:3] = _rotation_matrix_map().view(4, 4, 3, 3)
        A[one, one, 0:3, 6] = g_step.double()
    else:
        for j in range(3):
            A[one, one, j, j] = 1.0
    E = _quat_product_matrix().double().view(4, 4, 4)  # E[j, k] = e_j ⊗ e_k
    for a in range(4):
        for k in range(4):
            A[q0 + a, one, 6:10, n + k] = E[a, k] if body_frame else E[k, a]
    if rate_prior != "none":  # needs body_frame (ModelConfig)
        for a in range(4):
            for i in range(3):
                A[i, q0 + a, 6:10, 6] += 0.5 * dt * E[a, 1 + i]
                if rate_prior == "midpoint":
                    A[q0 + a, one, 6:10, 3 + i] += 0.25 * dt * E[a, 1 + i]
    return A.float()


def _post_map(model) -> torch.Tensor:
    """(8, 8, 6, 9) map from ``z ⊗ z`` to the matrix P with ``[v, ω] P = [Rᵀv, dt (-drag ⊙ Rᵀv),
    dt (gyro ⊙ gyro(ω))]``: the body velocity the TCN reads and the physics prior's state part (drag and
    gyroscopic terms of :meth:`lhdyn_ros.model.DynamicsModel.prior_increment`), ``gyro(ω)_i = ω_{i+1} ω_{i+2}``."""
    dt = float(model.cfg.dt)
    P = torch.zeros(8, 8, 6, 9, dtype=torch.float64)
    R = _rotation_matrix_map().view(4, 4, 3, 3)
    P[_Z_Q, _Z_Q, 0:3, 0:3] = R
    P[_Z_Q, _Z_Q, 0:3, 3:6] = R * (-dt * model.prior_drag.double()).view(1, 1, 1, 3)
    for i in range(3):  # ω_{i+1} (row) times ω_{i+2} (from z's ω·1 terms)
        P[(i + 2) % 3, _Z_ONE, 3 + (i + 1) % 3, 6 + i] = dt * float(model.prior_gyro[i])
    return P.float()


def _fold_bn(conv: nn.Conv1d, bn: nn.BatchNorm1d):
    """Conv weight (C_out, C_in, k) and bias with the eval-mode batch norm folded in."""
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    w = conv.weight * scale[:, None, None]
    b = (conv.bias if conv.bias is not None else torch.zeros_like(bn.running_mean)) - bn.running_mean
    return w, b * scale + bn.bias


def _tap_matrix(w: torch.Tensor) -> torch.Tensor:
    """Conv weight (C_out, C_in, k) -> (k * C_in, C_out) for taps laid out ``[x[t-(k-1)d], ..., x[t]]``."""
    return w.permute(2, 1, 0).reshape(-1, w.shape[0])


def _stream(S: torch.Tensor, bufs: List[torch.Tensor], W0: torch.Tensor, b0: torch.Tensor,
            Ws: List[torch.Tensor], bs: List[torch.Tensor], res_conv: List[bool], dil: List[int],
            Wd: List[torch.Tensor], bd: List[torch.Tensor], Zmap: torch.Tensor, z0: int, nz: int,
            slope: float, first: int, steps: int, kernel: int, vel_body: bool, prior: bool,
            Umap: torch.Tensor, observer: bool, dist: torch.Tensor) -> None:
    """The fast per-step loop (in place on ``S``, columns ``first+1 .. first+steps``).

    S: (B, L, D) state buffer (columns ``_S_*``); bufs[l]: (2, B, L, C_l) outputs of TCN level l of both
    networks; W0: (k*D, 4*C0) first level [conv vel | conv att | residual vel | residual att]; Ws/bs:
    levels >= 1, (2, k*C, C' or 2*C') with the residual 1x1 conv appended when ``res_conv``; Wd/bd: decoder
    layers (2, in, out), the last with ``_N_OUT`` outputs. Zmap: from the outer product of S columns
    ``z0 .. z0+nz`` (z, or its ``[q, 1]`` part) to the step matrix A (:func:`_update_map`), and with ``prior``
    also to the post-update matrix (:func:`_post_map`). ``vel_body``: columns 15:18 carry ``R(q)ᵀ v``.
    ``prior``: columns 18:24 carry the prior's increment, added to [Δv, Δω]; its control part
    ``u² @ Umap`` (:func:`_control_map`) and, with ``observer``, the held disturbance ``dist`` (B, 3, 1) are
    written for every step before the loop, its state part (drag, gyroscopic) after each update.
    Each operation is written to be one tensor op (narrow/select, not ``[:, ...]`` indexing, which costs a
    slice per dimension): the loop's time is the number of ops, the arithmetic is a small part of it.
    """
    B, L, D = S.shape
    Sf = S.view(B, L * D)
    n_levels = len(Ws) + 1
    C0 = W0.shape[1] // 4
    n2 = Wd[len(Wd) - 1].shape[2] * 2
    na = 10 * n2
    z = Sf.narrow(1, first * D + z0, nz)
    Z = torch.bmm(z.unsqueeze(2), z.unsqueeze(1)).view(B, nz * nz).mm(Zmap)
    A = Z.narrow(1, 0, na).view(B, 10, n2)
    h = bufs[n_levels - 1].select(2, first)
    if prior:  # the increment's parts known before the loop; column `first`'s state part from its history
        cols = S.narrow(1, first, steps)
        u = cols.narrow(2, 11, 4)
        cols.narrow(2, 18, 6).copy_(torch.matmul(u * u, Umap))
        if observer:
            cols.narrow(2, 18, 3).add_(dist.view(B, 1, 3))
        S.narrow(1, first + 1, steps).narrow(2, 15, 3).zero_()  # v_body of the forecast: added to below
        S.select(1, first + steps).narrow(1, 18, 6).zero_()
        post = torch.bmm(Sf.narrow(1, first * D, 6).unsqueeze(1), Z.narrow(1, na, 6 * 9).view(B, 6, 9))
        Sf.narrow(1, first * D + 18, 6).add_(post.view(B, 9).narrow(1, 3, 6))
    for i in range(steps):
        c = first + i
        if i > 0:  # column c's state was written at the end of step i-1; compute all levels at column c
            o = torch.addmm(b0, Sf.narrow(1, (c - kernel + 1) * D, kernel * D), W0)
            h = torch.nn.functional.leaky_relu(o.narrow(1, 0, 2 * C0), slope) + o.narrow(1, 2 * C0, 2 * C0)
            h = h.view(B, 2, C0).transpose(0, 1)
            bufs[0].select(2, c).copy_(h)
            for l in range(1, n_levels):
                d = dil[l]
                taps = torch.ops.aten.slice(bufs[l - 1], 2, c - (kernel - 1) * d, c + 1, d).reshape(2, B, -1)
                o = torch.baddbmm(bs[l - 1], taps, Ws[l - 1])
                if res_conv[l - 1]:
                    C = o.shape[2] // 2
                    h = torch.nn.functional.leaky_relu(o.narrow(2, 0, C), slope) + o.narrow(2, C, C)
                else:  # identity residual: the previous level's newest column, which is h
                    h = torch.nn.functional.leaky_relu(o, slope) + h
                if l < n_levels - 1:  # the last level's columns are read by the decoder only, right here
                    bufs[l].select(2, c).copy_(h)
        e = h
        for j in range(len(Wd)):
            e = torch.baddbmm(bd[j], e, Wd[j])
            if j < len(Wd) - 1:
                e = torch.nn.functional.leaky_relu(e, slope)
        ef = e.transpose(0, 1).reshape(B, n2, 1)  # [e_vel, e_att] per sample
        if prior:
            ef.narrow(1, 0, 6).add_(Sf.narrow(1, c * D + 18, 6).unsqueeze(2))
        sc = Sf.narrow(1, c * D, 10)  # [v, w, q] of column c
        sn = Sf.narrow(1, (c + 1) * D, D)
        sn.narrow(1, 0, 10).copy_(torch.baddbmm(sc.unsqueeze(2), A, ef).view(B, 10))
        qn = sn.narrow(1, 6, 4)
        qn.div_(torch.linalg.vector_norm(qn, dim=1, keepdim=True).clamp_min_(1e-12))
        z = sn.narrow(1, z0, nz)
        Z = torch.bmm(z.unsqueeze(2), z.unsqueeze(1)).view(B, nz * nz).mm(Zmap)
        if prior:  # [Rᵀv, drag, gyro] of the new state, onto columns 15:24 (v_body 0, the increment's known part)
            A = Z.narrow(1, 0, na).view(B, 10, n2)
            post = torch.bmm(sn.narrow(1, 0, 6).unsqueeze(1), Z.narrow(1, na, 6 * 9).view(B, 6, 9))
            sn.narrow(1, 15, 9).add_(post.view(B, 9))
        else:
            A = Z.view(B, 10, n2)
            if vel_body:  # vᵀ A[0:3] = vᵀ [R, 0, g dt]: its first 3 entries are (Rᵀ v)ᵀ
                vb = torch.bmm(sn.narrow(1, 0, 3).unsqueeze(1), A.narrow(1, 0, 3))
                sn.narrow(1, 15, 3).copy_(vb.view(B, n2).narrow(1, 0, 3))


try:  # TorchScript removes the interpreter from the per-step loop; plain Python is the fallback
    with warnings.catch_warnings():  # torch 2.13 marks jit.script deprecated; it is still the fastest here
        warnings.simplefilter("ignore", DeprecationWarning)
        _stream_compiled = torch.jit.script(_stream)
except Exception:  # pragma: no cover - depends on the torch build
    _stream_compiled = _stream


class _StreamedDecoupledTCN:
    """The weights of a decoupled TCN model rearranged for :func:`_stream` (see the module docstring)."""

    def __init__(self, model):
        cfg = model.cfg
        self.cfg = cfg
        self.dim = _S_DIM_PRIOR if cfg.prior == "physics" else _S_DIM  # columns of the S buffer
        self.kernel = cfg.kernel_size
        self.dilations = list(cfg.dilations)
        self.slope = float(cfg.leaky_slope)
        nets = (model.velocity_net, model.attitude_net)
        levels = [net.encoder.levels for net in nets]
        k = self.kernel
        with torch.no_grad():
            # first level: shared input, both convolutions and both residuals in one (k*18, 4*C0) matrix
            blocks_w, blocks_b, res_w, res_b = [], [], [], []
            for lv in (levels[0][0], levels[1][0]):
                w, b = _fold_bn(lv.conv, lv.bn)
                blocks_w.append(self._permute_features(w))
                blocks_b.append(b)
                if isinstance(lv.residual, nn.Conv1d):
                    r, rb = lv.residual.weight, lv.residual.bias
                else:  # identity: a square selection matrix
                    r, rb = torch.eye(w.shape[0], w.shape[1])[:, :, None], torch.zeros(w.shape[0])
                r_full = torch.zeros(w.shape[0], r.shape[1], k)
                r_full[:, :, k - 1] = r[:, :, 0]  # the residual reads the newest tap only
                res_w.append(self._permute_features(r_full))
                res_b.append(rb)
            self.W0 = torch.cat(blocks_w + res_w, dim=1).contiguous()
            self.b0 = torch.cat(blocks_b + res_b).contiguous()
            self.Ws, self.bs, self.res_conv = [], [], []
            for li in range(1, len(self.dilations)):
                ws, bs = [], []
                conv_res = isinstance(levels[0][li].residual, nn.Conv1d)
                for lv in (levels[0][li], levels[1][li]):
                    w, b = _fold_bn(lv.conv, lv.bn)
                    wm = _tap_matrix(w)
                    if conv_res:
                        r = torch.zeros(w.shape[0], w.shape[1], k)
                        r[:, :, k - 1] = lv.residual.weight[:, :, 0]
                        wm = torch.cat([wm, _tap_matrix(r)], dim=1)
                        b = torch.cat([b, lv.residual.bias])
                    ws.append(wm)
                    bs.append(b)
                self.Ws.append(torch.stack(ws).contiguous())
                self.bs.append(torch.stack(bs)[:, None, :].contiguous())
                self.res_conv.append(conv_res)
            # decoder: stacked (2, in, out) matrices; both output layers padded to _N_OUT outputs, the
            # velocity one with a constant 1 (weight 0, bias 1) that carries g dt in the step matrix
            dec = [list(net.decoder.hidden) + [net.decoder.out] for net in nets]
            lin = [[m for m in layers if isinstance(m, nn.Linear)] for layers in dec]
            self.Wd, self.bd = [], []
            for li, (a, b) in enumerate(zip(*lin)):
                wa, wb = a.weight.t(), b.weight.t()
                ba, bb = a.bias, b.bias
                if li == len(lin[0]) - 1:  # the output layers: (in, 6) and (in, 4) -> (in, 7)
                    wa = torch.cat([wa, torch.zeros(wa.shape[0], _N_OUT - wa.shape[1])], dim=1)
                    ba = torch.cat([ba, torch.ones(_N_OUT - ba.shape[0])])
                    if cfg.prior == "physics":  # the prior's constant torque term, dt b, as a bias
                        ba = ba + nn.functional.pad(model.prior_bias * float(cfg.dt), (3, _N_OUT - 6))
                    wb = torch.cat([wb, torch.zeros(wb.shape[0], _N_OUT - wb.shape[1])], dim=1)
                    bb = torch.cat([bb, torch.zeros(_N_OUT - bb.shape[0])])
                self.Wd.append(torch.stack([wa, wb]).contiguous())
                self.bd.append(torch.stack([ba, bb])[:, None, :].contiguous())
        self.prior = cfg.prior == "physics"
        A = _update_map(cfg.velocity_frame == "body", cfg.attitude_frame == "body",
                        model.g_step().detach().clone(), cfg.rate_prior, float(cfg.dt))
        full_z = self.prior or cfg.rate_prior != "none"  # else A is quadratic in [q, 1] alone
        zs = slice(0, 8) if full_z else slice(_Z_Q.start, 8)
        self.z0, self.nz = (_S_W.start, 8) if full_z else (_S_Q.start, 5)
        self.Zmap = A[zs, zs].reshape(self.nz ** 2, -1)
        if self.prior:
            self.Zmap = torch.cat([self.Zmap, _post_map(model).reshape(64, -1)], dim=1).contiguous()
        self.Umap = _control_map(model) if self.prior else torch.zeros(4, 6)
        self.no_dist = torch.zeros(1, 3, 1)  # the disturbance argument of a model without an observer
        self.channels = list(cfg.encoder_sizes)

    def _permute_features(self, w: torch.Tensor) -> torch.Tensor:
        """Weight (C_out, F, k) over model.features' columns -> (k * D, C_out) over the S buffer's columns."""
        c_out, _, k = w.shape
        full = torch.zeros(c_out, self.dim, k)
        offset = 0
        for comp in self.cfg.inputs:
            lo, hi = _FEATURE_COLUMN[comp]
            if comp == "v" and self.cfg.velocity_frame == "body":
                lo, hi = _BODY_V_COLUMN
            n = hi - lo
            full[:, lo:hi, :] = w[:, offset:offset + n, :]
            offset += n
        return _tap_matrix(full)

    def init_levels(self, S: torch.Tensor, bufs: list, history: int) -> None:
        """All valid columns of every level over the history (S columns 0..H-1), with the folded weights.

        Column j of level l is valid (free of the zero padding) from j = (k-1)(d_0 + ... + d_l); only
        valid columns are ever read (history >= receptive field), so the others are left as they are.
        """
        B, k, slope = S.shape[0], self.kernel, self.slope
        x = S[:, :history].unfold(1, k, 1)  # (B, n, D, k)
        n = x.shape[1]
        o = torch.addmm(self.b0, x.permute(0, 1, 3, 2).reshape(B * n, -1), self.W0)
        c0 = self.W0.shape[1] // 4
        h = torch.nn.functional.leaky_relu(o[:, :2 * c0], slope) + o[:, 2 * c0:]
        start = k - 1
        bufs[0][:, :, start:history] = h.view(B, n, 2, c0).permute(2, 0, 1, 3)
        for li in range(1, len(self.dilations)):
            d = self.dilations[li]
            span = (k - 1) * d
            prev = bufs[li - 1][:, :, start:history]  # (2, B, m, C)
            win = prev.unfold(2, span + 1, 1)[..., ::d]  # (2, B, m - span, C, k)
            m = win.shape[2]
            taps = win.permute(0, 1, 2, 4, 3).reshape(2, B * m, -1)
            o = torch.baddbmm(self.bs[li - 1], taps, self.Ws[li - 1])
            if self.res_conv[li - 1]:
                c = o.shape[2] // 2
                h = torch.nn.functional.leaky_relu(o[..., :c], slope) + o[..., c:]
            else:
                h = torch.nn.functional.leaky_relu(o, slope) + prev[:, :, span:].reshape(2, B * m, -1)
            start += span
            bufs[li][:, :, start:history] = h.view(2, B, m, -1)


def _observer(model, history: int):
    """``model.observe`` for :func:`lhdyn_ros.rollout.observe`, or None for a model without an observer. It is
    over a hundred small tensor ops, so it runs as a TorchScript trace of itself (the model's buffers are
    read live), checked against the eager call on a probe window; eager where tracing fails."""
    if not rollout.observes(model):
        return None
    probe = torch.zeros(2, history, state.ROW_DIM)
    probe[..., state.Q.start] = 1.0
    probe[..., state.U] = 500.0
    probe += 0.01 * torch.randn(probe.shape, generator=torch.Generator().manual_seed(0))
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # TracerWarnings: H and the end-point weights are constants
            traced = torch.jit.trace_module(model, {"observe": (probe[:1],)}, check_trace=False)
            got, ref = traced.observe(probe), model.observe(probe)
        if all(torch.allclose(a, b, rtol=1e-5, atol=1e-6) for a, b in zip(got, ref)):
            return traced.observe
    except Exception:  # pragma: no cover - depends on the torch build
        pass
    return model.observe


class BufferLimit(ValueError):
    """A forecast whose buffers would exceed the engine's byte bound (``str(exc)`` names the bound)."""


def candidate_inputs(history_rows, controls):
    """One history ``(H', 17)`` and K candidate control sequences ``(K, T, 4)`` -> the ``(K, H', 17)``
    rows and ``(K, T, 4)`` future controls of :meth:`ForecastEngine.forecast`.

    The candidate convention (engine, node and ``~/candidates`` alike): ``controls[:, j]`` is the control
    commanded over ``[t + j·dt, t + (j+1)·dt)``, t the time of the history's last row. So ``controls[:, 0]``
    replaces that row's motor speeds (it produces forecast step 1), ``controls[:, j]`` produces step j + 1,
    and the last one is held for step T. NumPy or torch, the kind of ``controls``.
    """
    if isinstance(controls, np.ndarray):
        hist = np.repeat(np.asarray(history_rows, dtype=np.float64)[None], len(controls), axis=0)
        fut = np.concatenate([controls[:, 1:], controls[:, -1:]], axis=1)
    else:
        hist = torch.as_tensor(history_rows, dtype=torch.float32).unsqueeze(0).repeat(controls.shape[0], 1, 1)
        fut = torch.cat([controls[:, 1:], controls[:, -1:]], dim=1)
    hist[:, -1, state.U] = controls[:, 0]
    return hist, fut


class ForecastEngine:
    """Coupled multi-step forecasts of one model; see the module docstring.

    The step dt (s) is the model's (``model.cfg.dt``, which :func:`lhdyn_ros.checkpoint.load_model` checks
    against the checkpoint's preprocessing). ``max_buffer_bytes``: the bound on the buffers kept for all
    batch shapes together (least recently used shapes are freed first); a forecast that alone needs more
    raises :class:`BufferLimit` (None: unbounded). One engine is not for concurrent calls: give each thread
    its own (they share the model's weights).
    """

    def __init__(self, model, info: dict | None = None, mode: str = "fast",
                 max_buffer_bytes: int | None = None):
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, not {mode!r}")
        self.model = model.eval()
        self.cfg = model.cfg
        self.dt = float(self.cfg.dt)
        self.history = int(self.cfg.history)
        streamable = (self.cfg.encoder == "tcn" and self.cfg.predictor == "decoupled"
                      and self.history >= self.cfg.receptive_field)  # a shorter window is zero-padded
        self.mode = "fast" if (mode == "fast" and streamable) else "exact"
        self._fast = _StreamedDecoupledTCN(model) if self.mode == "fast" else None
        self._observe = _observer(model, self.history)
        self.max_buffer_bytes = None if max_buffer_bytes is None else int(max_buffer_bytes)
        self._buffers: dict = {}  # (batch, steps) -> tensors, least recently used first

    def __repr__(self) -> str:
        return (f"ForecastEngine(mode={self.mode!r}, {self.cfg.predictor} {self.cfg.encoder}, "
                f"H={self.history}, dt={self.dt})")

    # ------------------------------------------------------------------------------------------ buffers
    def buffer_bytes(self, batch: int, steps: int) -> int:
        """Bytes one forecast of ``batch`` x ``steps`` holds: its buffers (float32, kept) and the temporaries
        of the call (inputs as float32, the result in float32 and float64, the history pass's im2col)."""
        columns = self._fast.dim + 2 * sum(self._fast.channels) if self.mode == "fast" else state.ROW_DIM
        kernel = self._fast.kernel if self.mode == "fast" else 1
        per_sample = (4 * (self.history + steps) * columns + steps * (4 * 4 + state.STATE_DIM * 12)
                      + self.history * 4 * (state.ROW_DIM + 2 * kernel * max(columns, _S_DIM_PRIOR)))
        return int(batch) * per_sample

    def buffered_bytes(self) -> int:
        """Bytes of the buffers kept now."""
        return sum(self.buffer_bytes(b, s) for b, s in self._buffers)

    def trim(self, room: int = 0) -> None:
        """Free the least recently used buffers until ``room`` more bytes fit under ``max_buffer_bytes``."""
        while self._buffers and self.max_buffer_bytes is not None and \
                self.buffered_bytes() + room > self.max_buffer_bytes:
            del self._buffers[next(iter(self._buffers))]

    def max_batch(self, steps: int) -> int:
        """The largest batch whose buffers fit ``max_buffer_bytes`` at ``steps`` (0: none; no bound: huge)."""
        if self.max_buffer_bytes is None:
            return 1 << 30
        return self.max_buffer_bytes // self.buffer_bytes(1, steps)

    def _get_buffers(self, batch: int, steps: int):
        key = (batch, steps)
        buf = self._buffers.pop(key, None)
        if buf is None:
            need = self.buffer_bytes(batch, steps)
            if self.max_buffer_bytes is not None:
                if need > self.max_buffer_bytes:
                    raise BufferLimit(f"{batch} x {steps} steps needs {need / 2**20:.1f} MiB of engine buffers, "
                                      f"over the bound of {self.max_buffer_bytes / 2**20:.1f} MiB")
                self.trim(need)
            length = self.history + steps
            if self.mode == "fast":
                S = torch.zeros(batch, length, self._fast.dim)
                S[:, :, _S_ONE] = 1.0  # constant; never written again
                bufs = [torch.zeros(2, batch, length, c) for c in self._fast.channels]
                buf = (S, bufs)
            else:
                buf = (torch.zeros(batch, length, state.ROW_DIM),)
        self._buffers[key] = buf  # now the most recently used
        return buf

    def warm_up(self, steps: int = 60, batch: int = 1, calls: int = 3) -> None:
        """A few forecasts of a hovering state, so the first real one is not slowed by TorchScript's
        first-call work and buffer allocation."""
        hist = torch.zeros(batch, self.history, state.ROW_DIM)
        hist[..., state.Q.start] = 1.0
        hist[..., state.U] = 500.0
        fut = torch.full((batch, steps, 4), 500.0)
        for _ in range(calls):
            self.forecast(hist, fut)

    # --------------------------------------------------------------------------------------------- call
    def forecast(self, history_rows, future_u):
        """(K, H', 17) or (H', 17) rows (the last H are used) and (K, T, 4) or (T, 4) controls, rad/s
        -> (K, T, 13) (or (T, 13)) ``[p, v, q, w]``; NumPy in -> NumPy float64 out, torch in -> torch out."""
        as_numpy = isinstance(history_rows, np.ndarray)
        hist = torch.as_tensor(history_rows, dtype=torch.float32)
        fut = torch.as_tensor(future_u, dtype=torch.float32)
        single = hist.dim() == 2
        if single:
            hist, fut = hist.unsqueeze(0), fut.unsqueeze(0) if fut.dim() == 2 else fut
        if hist.dim() != 3 or hist.shape[-1] != state.ROW_DIM or hist.shape[1] < self.history:
            raise ValueError(f"history_rows must be (K, >= {self.history}, {state.ROW_DIM}), got "
                             f"{tuple(hist.shape)}")
        if fut.dim() != 3 or fut.shape[-1] != 4 or fut.shape[0] not in (1, hist.shape[0]) or fut.shape[1] < 1:
            raise ValueError(f"future_u must be (K, T, 4) with K = {hist.shape[0]}, got {tuple(fut.shape)}")
        if fut.shape[0] != hist.shape[0]:
            fut = fut.expand(hist.shape[0], -1, -1)
        hist = hist[:, -self.history:]
        with torch.inference_mode():
            out = self._fast_forecast(hist, fut) if self.mode == "fast" else self._exact_forecast(hist, fut)
        if single:
            out = out[0]
        return out.double().numpy() if as_numpy else out

    def forecast_candidates(self, history_rows, controls, out=None):
        """One history (H', 17) against K control sequences (K, T, 4), rad/s, in the candidate convention
        of :func:`candidate_inputs` -> (K, T, 13) states of steps 1..T (NumPy float64 or torch float32, the
        kind of ``controls``; ``out``: an array of that shape to fill instead). Computed in as many batches
        as ``max_buffer_bytes`` needs, so any K fits; :class:`BufferLimit` if not even one candidate does."""
        k, steps = controls.shape[0], controls.shape[1]
        self.trim()
        chunk = self.max_batch(steps)
        if chunk < 1:
            self._get_buffers(1, steps)  # raises BufferLimit with the figures
        numpy = isinstance(controls, np.ndarray)
        if out is None:
            out = np.empty((k, steps, state.STATE_DIM)) if numpy else torch.empty(k, steps, state.STATE_DIM)
        for lo in range(0, k, chunk):
            hist, fut = candidate_inputs(history_rows, controls[lo:lo + chunk])
            res = self.forecast(hist, fut)
            out[lo:lo + len(res)] = res
        return out

    def _exact_forecast(self, hist: torch.Tensor, fut: torch.Tensor) -> torch.Tensor:
        (R,) = self._get_buffers(hist.shape[0], fut.shape[1])
        H, T = self.history, fut.shape[1]
        hist, extra = rollout.observe(self.model, hist, self._observe)
        R[:, :H] = hist
        R[:, H:, state.U] = fut
        dist = extra.get("disturbance")
        for i in range(T):
            window = R[:, i:i + H]
            R[:, H + i, :state.STATE_DIM] = rollout.step(self.model, window, self.dt, disturbance=dist)
        return R[:, H:, :state.STATE_DIM].clone()

    def _fast_forecast(self, hist: torch.Tensor, fut: torch.Tensor) -> torch.Tensor:
        S, bufs = self._get_buffers(hist.shape[0], fut.shape[1])
        H, T, f = self.history, fut.shape[1], self._fast
        hist, extra = rollout.observe(self.model, hist, self._observe)
        S[:, :H, _S_V] = hist[:, :, state.V]
        S[:, :H, _S_W] = hist[:, :, state.W]
        S[:, :H, _S_Q] = hist[:, :, state.Q]
        S[:, :H, _S_U] = hist[:, :, state.U] * state.U_SCALE
        S[:, H:, _S_U] = fut * state.U_SCALE
        vel_body = self.cfg.velocity_frame == "body"
        if vel_body:
            S[:, :H, _S_VB] = quat.rotate_inverse(hist[:, :, state.Q], hist[:, :, state.V])
        f.init_levels(S, bufs, H)
        observer = "disturbance" in extra
        dist = extra["disturbance"].unsqueeze(2) if observer else f.no_dist
        _stream_compiled(S, bufs, f.W0, f.b0, f.Ws, f.bs, f.res_conv, f.dilations, f.Wd, f.bd, f.Zmap, f.z0,
                         f.nz, f.slope, H - 1, T, f.kernel, vel_body, f.prior, f.Umap, observer, dist)
        out = torch.empty(hist.shape[0], T, state.STATE_DIM)
        vs = S[:, H - 1:H + T, _S_V]
        steps = 0.5 * self.dt * (vs[:, 1:] + vs[:, :-1])
        out[:, :, state.P] = hist[:, -1:, state.P] + torch.cumsum(steps, dim=1)
        out[:, :, state.V] = S[:, H:, _S_V]
        out[:, :, state.Q] = S[:, H:, _S_Q]
        out[:, :, state.W] = S[:, H:, _S_W]
        return out


def check_weights(model, where: str) -> None:
    """:class:`ModelError` naming the first parameter or buffer of ``model`` that is not finite, or batch-norm
    running variance below 0 (a model that cannot give finite forecasts whatever its input)."""
    from .errors import ModelError
    for name, t in list(model.named_parameters()) + list(model.named_buffers()):
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise ModelError(f"weights not finite in {name}", where, hint="use a checkpoint of a finite training run")
        if name.endswith("running_var") and bool((t < 0).any()):
            raise ModelError(f"batch-norm {name} < 0", where, hint="the checkpoint is damaged; re-train")


def load_engine(path, mode: str = "fast", max_buffer_bytes: int | None = None):
    """``(ForecastEngine, info)`` for a checkpoint file; :class:`ModelError` if it cannot serve forecasts
    (unreadable, incompatible, or weights that are not finite: :func:`check_weights`)."""
    from .checkpoint import load_model
    model, info = load_model(path)
    check_weights(model, str(path))
    return ForecastEngine(model, info, mode=mode, max_buffer_bytes=max_buffer_bytes), info
