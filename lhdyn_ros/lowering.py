"""A traced torch function -> C: how the fast engine gets native code from the model's own definition.

:func:`trace` records a function written with the model's methods as an ATen-level ``torch.fx`` graph at
fixed shapes; :class:`CFunction` writes that graph as one C function over float32 buffers, one loop nest
per ATen op (views are index arithmetic, no code). Nothing of the model is written here: the graph holds
whatever the model's code computes, and an op this module does not know is an error
(:class:`Unsupported`), never a guess. Subgraphs that read only weights (transposes, batch-norm statistics)
are evaluated once by torch at emit time (constant folding); the weights the loops read are passed in as an
array of pointers, so the C source depends on the model's shapes and options, not on its weights.

Each matmul with a constant right-hand side (a layer's weights) is packed once, at emit time, into column
panels of :data:`PANEL` (:func:`pack_panels`, zero-padded) and run by a kernel specialised to its sizes: with
AVX2 and FMA (chosen by the compiler's target, ``-march=native``) register blocks of :data:`MR` rows x one
panel, 12 vector accumulators fed by one broadcast of the left-hand side per row and two panel loads per
step of the inner dimension (fewer rows: more panels at once); plain C otherwise. A right-hand side computed
at run time gets a plain tiled kernel. Workspace buffers are reused once no live value lies in them.
"""
from __future__ import annotations

import bisect
import hashlib
import operator
import os
import platform
import subprocess
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.fx.experimental.proxy_tensor import make_fx

BIG = 1 << 62  # slice ends at or beyond this mean "to the end"
MR = 6  # rows of the vectorised matmul's register block
PANEL = 16  # columns of a packed weight panel (two AVX vectors)


class Unsupported(RuntimeError):
    """The traced graph holds an op (or an argument) the emitter does not translate."""


def trace(fn, *example):
    """``fn`` (torch tensors in, a tensor or tuple of tensors out) as an ATen-level ``torch.fx`` graph at the
    example's shapes; the weights it reads stay constants of the graph; dead code removed."""
    with torch.inference_mode(False), torch.no_grad():
        gm = make_fx(fn, tracing_mode="real")(*example)
    gm.graph.eliminate_dead_code()
    return gm


def _lit(x) -> str:
    return f"{float(np.float32(x))!r}f".replace("inf", "INFINITY")


@dataclass
class View:
    """A strided float32 view: ``base`` (a C pointer expression), element offset, shape and strides."""

    base: str
    off: int
    shape: tuple
    strides: tuple

    @property
    def numel(self) -> int:
        return int(np.prod(self.shape)) if self.shape else 1

    def at(self, idx: list) -> str:
        terms = [str(self.off)] + [f"{i}*{s}" if s != 1 else i for i, s in zip(idx, self.strides) if s != 0]
        return f"{self.base}[{' + '.join(terms)}]"

    def contiguous(self) -> bool:
        expect = 1
        for n, s in zip(reversed(self.shape), reversed(self.strides)):
            if n != 1 and s != expect:
                return False
            expect *= n
        return True

    def broadcast(self, shape: tuple) -> View:
        pad = len(shape) - len(self.shape)
        sh, st = (1,) * pad + tuple(self.shape), (0,) * pad + tuple(self.strides)
        return View(self.base, self.off, tuple(shape), tuple(0 if a == 1 and b != 1 else s
                                                             for a, b, s in zip(sh, shape, st)))


def _contig_strides(shape) -> tuple:
    out, acc = [], 1
    for n in reversed(shape):
        out.append(acc)
        acc *= n
    return tuple(reversed(out))


class CFunction:
    """One traced graph as ``static void NAME(const float *const *K, float *ws, inputs..., outputs...)``:
    inputs and outputs contiguous float32 at the traced shapes; ``ws`` a workspace of :attr:`ws_floats`;
    ``K`` the constants (:attr:`consts`, contiguous float32 arrays, in order)."""

    def __init__(self, gm: torch.fx.GraphModule, name: str):
        self.gm, self.name = gm, name
        self.lines: list[str] = []
        self.kernels: dict = {}  # kernel name -> source (shared by the module)
        self.const: dict = {}
        self.views: dict = {}
        self.consts: list = []
        self.ws_floats = 0
        self._bufs: dict = {}  # workspace buffers: offset -> floats
        self._starts: list = []  # their offsets, sorted
        self._refs: dict = {}  # offset -> how many live nodes' values lie in it
        self._free_bufs: list = []
        self._fresh: list = []  # buffers allocated by the node being emitted
        self.inputs: list = []
        self.outputs: list = []
        self._run()

    # --------------------------------------------------------------------------------------- values
    def alloc(self, shape) -> View:
        """A workspace buffer of ``shape``: a freed one that is large enough (the smallest), else a new one at
        the end, 64-byte aligned. Buffers are freed once no live node's value lies in them (:meth:`_free`),
        so the workspace is the live set, not the sum of every op's result (it stays in the caches)."""
        shape = tuple(int(s) for s in shape)
        n = int(np.prod(shape)) if shape else 1
        size = (n + 15) // 16 * 16
        fits = [off for off in self._free_bufs if self._bufs[off] >= size]
        if fits:
            off = min(fits, key=lambda o: self._bufs[o])
            self._free_bufs.remove(off)
        else:
            off = self.ws_floats
            self.ws_floats += size
            self._bufs[off] = size
            bisect.insort(self._starts, off)
        self._refs[off] = 0
        self._fresh.append(off)
        return View("ws", off, shape, _contig_strides(shape))

    def _owner(self, v) -> int | None:
        """The workspace buffer (its offset) a node's value lies in; None for inputs and constants."""
        if isinstance(v, tuple):
            v = v[1]
        if not isinstance(v, View) or v.base != "ws":
            return None
        return self._starts[bisect.bisect_right(self._starts, v.off) - 1]

    def _free(self, off: int | None) -> None:
        if off is not None and self._refs.get(off, 0) == 0 and off not in self._free_bufs:
            self._free_bufs.append(off)

    def is_const(self, a) -> bool:
        if isinstance(a, torch.fx.Node):
            return a in self.const
        if isinstance(a, (list, tuple)):
            return all(self.is_const(x) for x in a)
        return True

    def value(self, a):
        if isinstance(a, torch.fx.Node):
            return self.const[a]
        if isinstance(a, (list, tuple)):
            return type(a)(self.value(x) for x in a)
        return a

    def view(self, a) -> View | str:
        """A runtime operand: a :class:`View`, or a C scalar literal (a number or 0-dim constant)."""
        if isinstance(a, torch.fx.Node) and a in self.views:
            return self.views[a]
        v = self.value(a)
        if isinstance(v, torch.Tensor):
            if v.dim() == 0:
                return _lit(v.item())
            arr = np.ascontiguousarray(v.detach().to(torch.float32).contiguous().numpy())
            self.consts.append(arr)
            view = View(f"K[{len(self.consts) - 1}]", 0, tuple(arr.shape), _contig_strides(arr.shape))
            if isinstance(a, torch.fx.Node):
                self.views[a] = view
            return view
        if isinstance(v, (bool, int, float)):
            return _lit(v)
        raise Unsupported(f"{self.name}: cannot pass {type(v).__name__} {v!r}")

    def tensor(self, a) -> View:
        v = self.view(a)
        if isinstance(v, str):
            raise Unsupported(f"{self.name}: a scalar where a tensor is needed")
        return v

    # ---------------------------------------------------------------------------------------- loops
    def loop(self, shape, body: str, idx_name: str = "i") -> None:
        """``body`` (with ``{i0}``, ``{i1}``, ... for the indices) inside a loop nest over ``shape``."""
        ind = "    "
        names = [f"{idx_name}{d}" for d in range(len(shape))]
        code = []
        for d, n in enumerate(shape):
            code.append(f"{ind * (d + 1)}for (long {names[d]} = 0; {names[d]} < {n}; {names[d]}++)")
        code.append(f"{ind * (len(shape) + 1)}{body.format(**{f'i{d}': names[d] for d in range(len(shape))})}")
        if not shape:
            code = [f"{ind}{body}"]
        self.lines.append("    {\n" + "\n".join(code) + "\n    }")

    def pointwise(self, shape, expr, operands) -> View:
        """A new buffer of ``shape`` with ``expr`` (``{0}``, ``{1}``, ... the operands' elements)."""
        out = self.alloc(shape)
        self.write(out, expr, operands)
        return out

    def write(self, out: View, expr, operands) -> None:
        idx = [f"{{i{d}}}" for d in range(len(out.shape))]
        elems = []
        for op in operands:
            if isinstance(op, str):
                elems.append(op)
            else:
                elems.append(op.broadcast(out.shape).at(idx))
        self.loop(out.shape, f"{out.at(idx)} = {expr.format(*elems)};")

    def contig(self, v: View) -> View:
        return v if v.contiguous() else self.pointwise(v.shape, "{0}", [v])

    # ---------------------------------------------------------------------------------------- graph
    def _run(self) -> None:
        outs = None
        nodes = list(self.gm.graph.nodes)
        order = {n: i for i, n in enumerate(nodes)}
        dying: dict = {}  # graph position -> the nodes whose last use it is
        for n in nodes:
            dying.setdefault(max((order[u] for u in n.users), default=order[n]), []).append(n)
        for i, n in enumerate(nodes):
            self._fresh = []
            if n.op == "placeholder":
                val = n.meta["val"]
                if val.dtype != torch.float32:
                    raise Unsupported(f"{self.name}: input {n.name} is {val.dtype}")
                v = View(f"in{len(self.inputs)}", 0, tuple(val.shape), _contig_strides(val.shape))
                self.inputs.append(tuple(val.shape))
                self.views[n] = v
            elif n.op == "get_attr":
                self.const[n] = getattr(self.gm, n.target)
            elif n.op == "call_function":
                self.call(n)
                owner = self._owner(self.views.get(n))
                if owner is not None:
                    self._refs[owner] += 1
            elif n.op == "output":
                outs = n.args[0]
            for off in self._fresh:  # temporaries of this node that no value lies in
                self._free(off)
            for d in dying.get(i, []):
                owner = self._owner(self.views.get(d))
                if owner is not None:
                    self._refs[owner] -= 1
                    self._free(owner)
        outs = list(outs) if isinstance(outs, (list, tuple)) else [outs]
        for i, o in enumerate(outs):
            v = self.tensor(o)
            dst = View(f"out{i}", 0, v.shape, _contig_strides(v.shape))
            self.write(dst, "{0}", [v])
            self.outputs.append(tuple(v.shape))

    def call(self, n: torch.fx.Node) -> None:
        if n.target is not torch.ops.aten.copy_.default and self.is_const(list(n.args)) and \
                self.is_const(list(n.kwargs.values())):
            with torch.no_grad():
                self.const[n] = n.target(*self.value(list(n.args)), **self.value(dict(n.kwargs)))
            return
        out = self.op(n)
        if out is not None:
            self.views[n] = out

    def source(self) -> str:
        args = ["const float *const *K", "float *ws"]
        args += [f"const float *in{i}" for i in range(len(self.inputs))]
        args += [f"float *out{i}" for i in range(len(self.outputs))]
        return f"static void {self.name}({', '.join(args)})\n{{\n" + "\n".join(self.lines) + "\n}\n"

    # ------------------------------------------------------------------------------------------ ops
    def op(self, n: torch.fx.Node):  # noqa: C901 - one branch per ATen op
        a, kw, t = n.args, n.kwargs, n.target
        aten = torch.ops.aten
        x = a[0] if a else None
        if t in (aten.alias.default, aten.lift_fresh_copy.default, aten.detach.default, aten.detach_.default):
            return self.view(x)
        if t in (aten.clone.default, aten._to_copy.default, aten.contiguous.default):
            v = self.tensor(x)
            return self.pointwise(v.shape, "{0}", [v])
        if t is aten.slice.Tensor:
            v = self.tensor(x)
            dim = (a[1] if len(a) > 1 else 0) % len(v.shape)
            size = v.shape[dim]
            start, end, step = (a[2] if len(a) > 2 else 0), (a[3] if len(a) > 3 else BIG), (a[4] if len(a) > 4 else 1)
            start = 0 if start is None else start
            end = size if end is None else end
            start, end = (s + size if s < 0 else s for s in (start, end))
            start, end = max(0, min(start, size)), max(0, min(end, size))
            count = max(0, (end - start + step - 1) // step)
            shape = list(v.shape)
            shape[dim] = count
            strides = list(v.strides)
            strides[dim] = v.strides[dim] * step
            return View(v.base, v.off + start * v.strides[dim], tuple(shape), tuple(strides))
        if t is aten.select.int:
            v = self.tensor(x)
            dim = a[1] % len(v.shape)
            i = a[2] + v.shape[dim] if a[2] < 0 else a[2]
            return View(v.base, v.off + i * v.strides[dim], v.shape[:dim] + v.shape[dim + 1:],
                        v.strides[:dim] + v.strides[dim + 1:])
        if t is aten.unsqueeze.default:
            v = self.tensor(x)
            dim = a[1] % (len(v.shape) + 1)
            return View(v.base, v.off, v.shape[:dim] + (1,) + v.shape[dim:], v.strides[:dim] + (0,) + v.strides[dim:])
        if t is aten.t.default:
            v = self.tensor(x)
            return View(v.base, v.off, tuple(reversed(v.shape)), tuple(reversed(v.strides)))
        if t is aten.permute.default:
            v = self.tensor(x)
            dims = [d % len(v.shape) for d in a[1]]
            return View(v.base, v.off, tuple(v.shape[d] for d in dims), tuple(v.strides[d] for d in dims))
        if t is aten.expand.default:
            v = self.tensor(x)
            shape = tuple(s if s != -1 else v.shape[i - (len(a[1]) - len(v.shape))] for i, s in enumerate(a[1]))
            return v.broadcast(shape)
        if t in (aten.view.default, aten._unsafe_view.default, aten.reshape.default):
            v = self.contig(self.tensor(x))
            shape = tuple(n.meta["val"].shape)
            return View(v.base, v.off, shape, _contig_strides(shape))
        if t in (aten.cat.default, aten.stack.default):
            parts = [self.tensor(p) for p in a[0]]
            shape = tuple(n.meta["val"].shape)
            dim = (a[1] if len(a) > 1 else 0) % len(shape)
            out = self.alloc(shape)
            pos = 0
            for p in parts:
                if t is aten.stack.default:
                    p = View(p.base, p.off, p.shape[:dim] + (1,) + p.shape[dim:],
                             p.strides[:dim] + (0,) + p.strides[dim:])
                width = p.shape[dim]
                sub = list(out.shape)
                sub[dim] = width
                dst = View(out.base, out.off + pos * out.strides[dim], tuple(sub), out.strides)
                self.write(dst, "{0}", [p])
                pos += width
            return out
        shape = tuple(n.meta["val"].shape) if isinstance(n.meta.get("val"), torch.Tensor) else ()
        binary = {aten.add.Tensor: "({0} + {1})", aten.sub.Tensor: "({0} - {1})", aten.mul.Tensor: "({0} * {1})",
                  aten.div.Tensor: "({0} / {1})"}
        if t in binary:
            if kw.get("alpha", 1) != 1 or kw.get("rounding_mode") is not None:
                raise Unsupported(f"{self.name}: {t} with {dict(kw)}")
            return self.pointwise(shape, binary[t], [self.view(a[0]), self.view(a[1])])
        if t is aten.rsub.Scalar:
            return self.pointwise(shape, "({1} - {0})", [self.view(a[0]), self.view(a[1])])
        unary = {aten.neg.default: "(-{0})", aten.sqrt.default: "sqrtf({0})", aten.rsqrt.default: "(1.0f / sqrtf({0}))"}
        if t in unary:
            return self.pointwise(shape, unary[t], [self.view(x)])
        if t is aten.pow.Tensor_Scalar:
            if a[1] == 2:
                return self.pointwise(shape, "({0} * {0})", [self.view(x)])
            return self.pointwise(shape, "powf({0}, {1})", [self.view(x), _lit(a[1])])
        if t is aten.clamp_min.default:
            return self.pointwise(shape, "fmaxf({0}, {1})", [self.view(x), _lit(a[1])])
        if t is aten.clamp.default:
            lo = a[1] if len(a) > 1 else kw.get("min")
            hi = a[2] if len(a) > 2 else kw.get("max")
            expr = "{0}"
            if lo is not None:
                expr = f"fmaxf({expr}, {_lit(lo)})"
            if hi is not None:
                expr = f"fminf({expr}, {_lit(hi)})"
            return self.pointwise(shape, expr, [self.view(x)])
        if t is aten.leaky_relu.default:
            slope = _lit(a[1] if len(a) > 1 else 0.01)
            return self.pointwise(shape, f"({{0}} > 0.0f ? {{0}} : {{0}} * {slope})", [self.view(x)])
        if t in (aten.sum.dim_IntList, aten.mean.dim, aten.sum.default):
            v = self.tensor(x)
            dims = list(range(len(v.shape))) if t is aten.sum.default else [d % len(v.shape) for d in a[1]]
            count = int(np.prod([v.shape[d] for d in dims])) if dims else 1
            scale = f" * {_lit(1.0 / count)}" if t is aten.mean.dim else ""
            return self.reduce(v, dims, shape, "{0}", scale)
        if t is aten.linalg_vector_norm.default:
            v = self.tensor(x)
            order = a[1] if len(a) > 1 else kw.get("ord", 2)
            dims = a[2] if len(a) > 2 else kw.get("dim")
            if order != 2 or dims is None:
                raise Unsupported(f"{self.name}: vector norm {order} over {dims}")
            return self.reduce(v, [d % len(v.shape) for d in dims], shape, "({0} * {0})", "", post="sqrtf")
        if t is aten.cumsum.default:
            v = self.tensor(x)
            dim = a[1] % len(v.shape)
            out = self.alloc(v.shape)
            outer = [s for d, s in enumerate(v.shape) if d != dim]
            names = [f"j{d}" for d in range(len(v.shape))]
            idx = [names[d] for d in range(len(v.shape))]
            loops = "".join(f"for (long {names[d]} = 0; {names[d]} < {v.shape[d]}; {names[d]}++) "
                            for d in range(len(v.shape)) if d != dim)
            del outer
            self.lines.append(f"    {{ {loops}{{ float s = 0.0f; for (long {names[dim]} = 0; {names[dim]} < "
                              f"{v.shape[dim]}; {names[dim]}++) {{ s += {v.at(idx)}; {out.at(idx)} = s; }} }} }}")
            return out
        if t is aten.linalg_cross.default:
            u, w = self.tensor(a[0]), self.tensor(a[1])
            dim = (a[2] if len(a) > 2 else kw.get("dim", -1)) % len(shape)
            u, w = u.broadcast(shape), w.broadcast(shape)
            out = self.alloc(shape)

            def comp(v, c):
                return View(v.base, v.off + c * v.strides[dim], v.shape[:dim] + v.shape[dim + 1:],
                            v.strides[:dim] + v.strides[dim + 1:])
            for c in range(3):
                c1, c2 = (c + 1) % 3, (c + 2) % 3
                self.write(comp(out, c), "({0} * {1} - {2} * {3})",
                           [comp(u, c1), comp(w, c2), comp(u, c2), comp(w, c1)])
            return out
        if t is aten.constant_pad_nd.default:
            v = self.tensor(x)
            pad = list(a[1])
            fill = _lit(a[2] if len(a) > 2 else 0.0)
            out = self.alloc(shape)
            self.write(out, fill, [])
            off = out.off
            for i in range(len(pad) // 2):
                d = len(shape) - 1 - i
                if pad[2 * i] < 0 or pad[2 * i + 1] < 0:
                    raise Unsupported(f"{self.name}: negative padding {pad}")
                off += pad[2 * i] * out.strides[d]
            self.write(View(out.base, off, v.shape, out.strides), "{0}", [v])
            return out
        if t is aten.index.Tensor:
            v = self.tensor(x)
            idx = list(a[1])
            live = [(d, i) for d, i in enumerate(idx) if i is not None]
            if len(live) != 1 or not self.is_const(live[0][1]):
                raise Unsupported(f"{self.name}: index with {idx}")
            d, i = live[0]
            table = [int(j) for j in self.value(i).reshape(-1).tolist()]
            out = self.alloc(shape)
            for pos, j in enumerate(table):
                j = j + v.shape[d] if j < 0 else j
                src = View(v.base, v.off + j * v.strides[d], v.shape[:d] + v.shape[d + 1:],
                           v.strides[:d] + v.strides[d + 1:])
                dst = View(out.base, out.off + pos * out.strides[d], out.shape[:d] + out.shape[d + 1:],
                           out.strides[:d] + out.strides[d + 1:])
                self.write(dst, "{0}", [src])
            return out
        if t in (aten.addmm.default, aten.mm.default):
            if t is aten.addmm.default and (kw.get("beta", 1) != 1 or kw.get("alpha", 1) != 1):
                raise Unsupported(f"{self.name}: addmm with beta/alpha")
            bias, lhs, rhs = (a[0], a[1], a[2]) if t is aten.addmm.default else (None, a[0], a[1])
            return self.matmul(bias, lhs, rhs, shape)
        if t in (aten.native_batch_norm.default, aten._native_batch_norm_legit_no_training.default):
            training = a[5] if t is aten.native_batch_norm.default else False
            w, b, mean, var = a[1], a[2], a[3], a[4]
            eps = a[7] if t is aten.native_batch_norm.default else a[6]
            if training or not self.is_const([w, b, mean, var]):
                raise Unsupported(f"{self.name}: batch norm in training mode or with runtime statistics")
            v = self.tensor(x)
            if len(v.shape) != 2:
                raise Unsupported(f"{self.name}: batch norm over a rank-{len(v.shape)} input")
            wv, bv, mv, vv = (self.value(u) for u in (w, b, mean, var))
            scale = (1.0 if wv is None else wv) * torch.rsqrt(vv + eps)
            shift = (0.0 if bv is None else bv) - mv * scale
            return ("bn", self.pointwise(v.shape, "({0} * {1} + {2})", [v, self.view(scale), self.view(shift)]))
        if t is operator.getitem:
            src = self.views.get(x)
            if isinstance(src, tuple) and src and src[0] == "bn":
                return src[1] if a[1] == 0 else None
            raise Unsupported(f"{self.name}: getitem of {x}")
        if t is aten.copy_.default:
            dst = self.tensor(a[0])
            self.write(dst, "{0}", [self.view(a[1])])
            return dst
        if t is aten.arange.default:
            if len(a) != 1:
                raise Unsupported(f"{self.name}: arange{a}")
            return self.pointwise((int(a[0]),), "(float){i0}".replace("{i0}", "{0}"), ["i0"])
        if t is aten.empty.memory_format:
            return None
        raise Unsupported(f"{self.name}: no translation for {t}")

    def reduce(self, v: View, dims, shape, term: str, scale: str, post: str = "") -> View:
        out = self.alloc(shape)
        keep = len(shape) == len(v.shape)
        names = [f"j{d}" for d in range(len(v.shape))]
        outer = [d for d in range(len(v.shape)) if d not in dims]
        out_idx = [names[d] if d in outer else "0" for d in range(len(v.shape))] if keep else [names[d] for d in outer]
        loops_o = "".join(f"for (long {names[d]} = 0; {names[d]} < {v.shape[d]}; {names[d]}++) " for d in outer)
        loops_i = "".join(f"for (long {names[d]} = 0; {names[d]} < {v.shape[d]}; {names[d]}++) " for d in dims)
        val = f"{post}(s{scale})" if post else f"s{scale}"
        self.lines.append(f"    {{ {loops_o}{{ float s = 0.0f; {loops_i}s += {term.format(v.at(names))}; "
                          f"{out.at(out_idx) if out.shape else out.base + '[' + str(out.off) + ']'} = {val}; }} }}")
        return out

    def matmul(self, bias, lhs, rhs, shape) -> View:
        A, W = self.tensor(lhs), self.view(rhs) if not self.is_const(rhs) else None
        M, Kd = A.shape
        N = int(shape[1])
        out = self.alloc((M, N))
        b = None if bias is None else self.tensor(bias).broadcast((M, N))
        if b is not None and b.strides[0] != 0:  # a per-row bias: add it after
            b_rows, b = b, None
        else:
            b_rows = None
        a_ptr = f"{A.base} + {A.off}"
        if W is None and (bias is None or b_rows is not None or self.is_const(bias)):
            # a constant right-hand side: packed once here into panels, the vectorised kernel
            w = self.value(rhs).detach().to(torch.float32).numpy()
            self.consts.append(pack_panels(w))
            w_ptr = f"K[{len(self.consts) - 1}]"
            bias_ptr = "0"
            if b is not None:
                vec = torch.as_tensor(self.value(bias)).detach().to(torch.float32).expand(M, N)[0].numpy()
                self.consts.append(np.pad(vec, (0, -N % PANEL)).astype(np.float32))
                bias_ptr = f"K[{len(self.consts) - 1}]"
            name = f"mmp_{M}_{Kd}_{N}"
            if name not in self.kernels:
                self.kernels[name] = _packed_kernel(name, M, Kd, N)
            self.lines.append(f"    {name}({a_ptr}, {A.strides[0]}, {A.strides[1]}, {w_ptr}, {bias_ptr}, "
                              f"{out.base} + {out.off});")
        else:
            W = self.tensor(rhs)
            if not (W.strides[1] == 1 and W.base.startswith("K[")):
                W = self.contig(W)
            name = f"mm_{M}_{Kd}_{N}_{W.strides[0]}"
            if name not in self.kernels:
                self.kernels[name] = _mm_kernel(name, M, Kd, N, W.strides[0])
            bias_ptr = "0" if b is None else f"{b.base} + {b.off}"
            self.lines.append(f"    {name}({a_ptr}, {A.strides[0]}, {A.strides[1]}, {W.base} + {W.off}, {bias_ptr}, "
                              f"{out.base} + {out.off});")
        if b_rows is not None:
            self.write(out, "({0} + {1})", [out, b_rows])
        return out


def pack_panels(w: np.ndarray) -> np.ndarray:
    """A constant ``(K, N)`` right-hand side as ``ceil(N / PANEL)`` contiguous ``(K, PANEL)`` column panels,
    zero-padded (what :func:`_packed_kernel` reads: one panel row is two AVX vectors)."""
    k, n = w.shape
    p = np.zeros(((n + PANEL - 1) // PANEL, k, PANEL), dtype=np.float32)
    for j in range(p.shape[0]):
        cols = w[:, j * PANEL:(j + 1) * PANEL]
        p[j, :, :cols.shape[1]] = cols
    return p


def _packed_block(M: int, K: int, N: int, rows: int, group: int, row0: str) -> list:
    """AVX2/FMA C for rows ``row0 .. row0 + rows`` of C, ``group`` panels at a time: ``rows x group x 2``
    vector accumulators, one broadcast of A per row and k, two panel loads per panel and k."""
    NP = (N + PANEL - 1) // PANEL
    last = N - (NP - 1) * PANEL
    code = []

    def one(g: int, jp: str) -> list:
        acc = [(r, p) for r in range(rows) for p in range(g)]
        s = ["        {"]
        s += [f"            __m256 c{r}_{p}a = bias ? _mm256_loadu_ps(bias + ({jp} + {p}) * {PANEL}) : "
              f"_mm256_setzero_ps(), c{r}_{p}b = bias ? _mm256_loadu_ps(bias + ({jp} + {p}) * {PANEL} + 8) : "
              f"_mm256_setzero_ps();" for r, p in acc]
        s.append(f"            const float *a = A + ({row0}) * sa0;")
        s.append(f"            for (long k = 0; k < {K}; k++) {{")
        for p in range(g):
            s.append(f"                const __m256 w{p}a = _mm256_loadu_ps(P + (({jp} + {p}) * {K} + k) * {PANEL}), "
                     f"w{p}b = _mm256_loadu_ps(P + (({jp} + {p}) * {K} + k) * {PANEL} + 8);")
        for r in range(rows):
            s.append(f"                {{ const __m256 x = _mm256_broadcast_ss(a + {r} * sa0 + k * sa1); " +
                     " ".join(f"c{r}_{p}a = _mm256_fmadd_ps(x, w{p}a, c{r}_{p}a); "
                              f"c{r}_{p}b = _mm256_fmadd_ps(x, w{p}b, c{r}_{p}b);" for p in range(g)) + " }")
        s.append("            }")
        for r, p in acc:
            dst = f"C + ({row0} + {r}) * {N} + ({jp} + {p}) * {PANEL}"
            s.append(f"            if ({jp} + {p} < {NP - 1} || {int(last == PANEL)}) {{ _mm256_storeu_ps({dst}, "
                     f"c{r}_{p}a); _mm256_storeu_ps({dst} + 8, c{r}_{p}b); }}")
            s.append(f"            else {{ float t[{PANEL}]; _mm256_storeu_ps(t, c{r}_{p}a); _mm256_storeu_ps(t + 8, "
                     f"c{r}_{p}b); for (long j = 0; j < {last}; j++) ({dst})[j] = t[j]; }}")
        s.append("        }")
        return s

    full = NP // group * group
    if full:
        code.append(f"        for (long jp = 0; jp < {full}; jp += {group})")
        code += one(group, "jp")
    if NP > full:
        code += one(NP - full, str(full))
    return code


def _packed_kernel(name: str, M: int, K: int, N: int) -> str:
    """C for ``C (M, N) = A (M, K; strides sa0, sa1) @ W [+ bias]``, W packed by :func:`pack_panels` (and the
    bias zero-padded to whole panels): AVX2/FMA register blocks of :data:`MR` rows x one panel (fewer rows:
    more panels at once, so a batch-1 row still has 8 independent accumulators), chosen at build time;
    plain C where the compiler targets no AVX2/FMA."""
    lines = [f"static void {name}(const float *A, long sa0, long sa1, const float *P, const float *bias, float *C)",
             "{", "#if defined(__AVX2__) && defined(__FMA__)"]
    full = M // MR * MR
    if full:
        lines.append(f"    for (long i0 = 0; i0 < {full}; i0 += {MR}) {{")
        lines += _packed_block(M, K, N, MR, 1, "i0")
        lines.append("    }")
    rest = M - full
    if rest:
        lines.append("    {")
        lines += _packed_block(M, K, N, rest, max(1, min(4, MR // rest)), str(full))
        lines.append("    }")
    lines += ["#else", f"""    for (long i = 0; i < {M}; i++)
        for (long j = 0; j < {N}; j++) {{
            float s = bias ? bias[j] : 0.0f;
            const float *w = P + (j / {PANEL}) * {K * PANEL} + j % {PANEL};
            for (long k = 0; k < {K}; k++) s += A[i * sa0 + k * sa1] * w[k * {PANEL}];
            C[i * {N} + j] = s;
        }}""", "#endif", "}", ""]
    return "\n".join(lines)


def _mm_kernel(name: str, M: int, K: int, N: int, ldw: int) -> str:
    """C for ``C (M, N) = A (M, K; strides sa0, sa1) @ W (K, N; row stride ldw) [+ bias (N,)]`` (a right-hand
    side computed at run time), tiled 4 x 16 with constant bounds."""
    MR = 4
    NR = 16
    return f"""static void {name}(const float *A, long sa0, long sa1, const float *W, const float *bias, float *C)
{{
    for (long i0 = 0; i0 < {M}; i0 += {MR}) {{
        const long mr = {M} - i0 < {MR} ? {M} - i0 : {MR};
        for (long j0 = 0; j0 < {N}; j0 += {NR}) {{
            float acc[{MR}][{NR}];
            for (long r = 0; r < {MR}; r++)
                for (long c = 0; c < {NR}; c++)
                    acc[r][c] = (bias && j0 + c < {N}) ? bias[j0 + c] : 0.0f;
            if (mr == {MR} && j0 + {NR} <= {N}) {{
                for (long k = 0; k < {K}; k++) {{
                    const float *w = W + k * {ldw} + j0;
                    for (long r = 0; r < {MR}; r++) {{
                        const float a = A[(i0 + r) * sa0 + k * sa1];
                        for (long c = 0; c < {NR}; c++) acc[r][c] += a * w[c];
                    }}
                }}
            }} else {{
                const long nr = {N} - j0 < {NR} ? {N} - j0 : {NR};
                for (long k = 0; k < {K}; k++) {{
                    const float *w = W + k * {ldw} + j0;
                    for (long r = 0; r < mr; r++) {{
                        const float a = A[(i0 + r) * sa0 + k * sa1];
                        for (long c = 0; c < nr; c++) acc[r][c] += a * w[c];
                    }}
                }}
            }}
            const long nr = {N} - j0 < {NR} ? {N} - j0 : {NR};
            for (long r = 0; r < mr; r++)
                for (long c = 0; c < nr; c++) C[(i0 + r) * {N} + j0 + c] = acc[r][c];
        }}
    }}
}}
"""


# ------------------------------------------------------------------------------------------- a module
def module_source(functions: list, extra: str) -> str:
    """One C file: the kernels the functions use, the functions (``static``), then ``extra`` (the exported
    driver)."""
    kernels: dict = {}
    for f in functions:
        kernels.update(f.kernels)
    head = ("#include <math.h>\n#include <string.h>\n#if defined(__AVX2__) && defined(__FMA__)\n"
            "#include <immintrin.h>\n#endif\n\n")
    return head + "\n".join(kernels.values()) + "\n" + "\n".join(f.source() for f in functions) + "\n" + extra


def cache_dir() -> Path:
    """Where compiled forms are kept: ``$LHDYN_ENGINE_CACHE``, else ``~/.cache/lhdyn_ros/engine``."""
    return Path(os.environ.get("LHDYN_ENGINE_CACHE") or Path.home() / ".cache" / "lhdyn_ros" / "engine")


#: -fno-trapping-math lets the compiler turn selects (leaky ReLU) into vector blends instead of branches
CFLAGS = ("-O3", "-march=native", "-fno-math-errno", "-fno-trapping-math", "-shared", "-fPIC")


def _machine_key() -> str:
    try:
        flags = next((line for line in open("/proc/cpuinfo") if line.startswith(("flags", "model name"))), "")
    except OSError:
        flags = ""
    return platform.machine() + flags


def library_path(source: str, flags: tuple = CFLAGS) -> Path:
    key = hashlib.sha256((source + " ".join(flags) + _machine_key()).encode()).hexdigest()[:20]
    return cache_dir() / f"lhdyn_{key}.so"


def start_build(source: str, flags: tuple = CFLAGS):
    """``(path of the shared library, the compiler process or None when it is cached)``. The compiler
    writes beside the final path and the file is renamed into place, so a library there is whole.
    ``flags``: the compiler's (a target without ``-march=native`` builds the portable kernels)."""
    path = library_path(source, flags)
    if path.is_file():
        return path, None
    path.parent.mkdir(parents=True, exist_ok=True)
    c_file = path.with_suffix(f".{os.getpid()}.c")
    c_file.write_text(source)
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    cc = os.environ.get("CC", "gcc")
    cmd = f"{cc} {' '.join(flags)} -o {tmp} {c_file} -lm && mv -f {tmp} {path}; rc=$?; rm -f {c_file}; exit $rc"
    proc = subprocess.Popen(["sh", "-c", cmd], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    return path, proc
