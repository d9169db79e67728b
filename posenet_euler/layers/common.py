"""Blob plumbing: Concat, Slice, Split, Flatten, Reshape, Eltwise, Softmax, Silence, ArgMax.

Shapes are recomputed from the actual bottoms at forward, so a net built for one batch size runs
any other (Caffe reshapes every forward).
"""
from __future__ import annotations

import math

import torch

from .base import Layer, canonical_axis, register


def _count(shape, start=0, end=None) -> int:
    return int(math.prod(shape[start:end]))


@register("Concat")
class ConcatLayer(Layer):
    NUM_BOTTOM = (1, None)

    def setup(self, bottom_shapes):
        cp = self.param.concat_param
        first = bottom_shapes[0]
        if cp.HasField("concat_dim"):
            if cp.HasField("axis"):
                raise self.error("give either concat_dim or axis, not both")
            self.axis = int(cp.concat_dim)
            if self.axis >= len(first):
                raise self.error(f"concat_dim {self.axis} is out of range for the {len(first)}-axis "
                                 f"bottom '{self.param.bottom[0]}'")
        else:
            self.axis = canonical_axis(self, cp.axis, len(first))
        return [self._top_shape(bottom_shapes)]

    def _top_shape(self, shapes):
        first = shapes[0]
        total = 0
        for i, s in enumerate(shapes):
            if len(s) != len(first) or any(a != b for k, (a, b) in enumerate(zip(s, first))
                                           if k != self.axis):
                raise self.error(
                    f"all bottoms must match except on axis {self.axis}: bottom 0 "
                    f"('{self.param.bottom[0]}') has shape {first}, bottom {i} "
                    f"('{self.param.bottom[i]}') has shape {s}")
            total += s[self.axis]
        return first[:self.axis] + (total,) + first[self.axis + 1:]

    def forward(self, *bottoms):
        if len(bottoms) == 1:
            return bottoms[0]
        shapes = [tuple(b.shape) for b in bottoms]
        if shapes != self.bottom_shapes:
            self._top_shape(shapes)
        return torch.cat(bottoms, dim=self.axis)


@register("Slice")
class SliceLayer(Layer):
    NUM_TOP = (1, None)

    def setup(self, bottom_shapes):
        sp = self.param.slice_param
        shape = bottom_shapes[0]
        if sp.HasField("slice_dim"):
            if sp.HasField("axis"):
                raise self.error("give either slice_dim or axis, not both")
            self.axis = int(sp.slice_dim)
            if self.axis >= len(shape):
                raise self.error(f"slice_dim {self.axis} is out of range for the {len(shape)}-axis "
                                 f"bottom '{self.param.bottom[0]}'")
        else:
            self.axis = canonical_axis(self, sp.axis, len(shape))
        self.points = [int(p) for p in sp.slice_point]
        self.n_top = n_top = len(self.param.top)
        if self.points and len(self.points) != n_top - 1:
            raise self.error(f"{len(self.points)} slice_point(s) given for {n_top} tops; give "
                             f"{n_top - 1} (one fewer than tops) or none for equal parts")
        sizes = self._sizes(shape)
        return [shape[:self.axis] + (s,) + shape[self.axis + 1:] for s in sizes]

    def _sizes(self, shape):
        dim = shape[self.axis]
        n_top = self.n_top
        if not self.points:
            if dim % n_top:
                raise self.error(f"{n_top} tops do not evenly divide axis {self.axis} of bottom "
                                 f"'{self.param.bottom[0]}' (size {dim}, shape {shape})")
            return [dim // n_top] * n_top
        sizes, prev = [], 0
        for p in self.points:
            if p <= prev or p > dim:
                raise self.error(f"slice_point {p} is out of range: slice points must increase "
                                 f"strictly within (0, {dim}] for axis {self.axis} of bottom "
                                 f"'{self.param.bottom[0]}' (shape {shape}); given {self.points}")
            sizes.append(p - prev)
            prev = p
        sizes.append(dim - prev)
        return sizes

    def forward(self, x):
        if self.n_top == 1:
            return x
        sizes = self._sizes(tuple(x.shape)) if tuple(x.shape) != self.bottom_shapes[0] else \
            [s[self.axis] for s in self.top_shapes]
        return tuple(torch.split(x, sizes, dim=self.axis))


@register("Split")
class SplitLayer(Layer):
    NUM_TOP = (1, None)

    def setup(self, bottom_shapes):
        self.n_top = len(self.param.top)
        return [bottom_shapes[0]] * self.n_top

    def forward(self, x):
        # Autograd sums the gradients of the copies, as Caffe's Split backward does.
        return tuple(x for _ in range(self.n_top))


@register("Flatten")
class FlattenLayer(Layer):
    def setup(self, bottom_shapes):
        fp = self.param.flatten_param
        n = len(bottom_shapes[0])
        self.start = canonical_axis(self, fp.axis, n)
        self.end = canonical_axis(self, fp.end_axis, n, "end_axis")
        if self.end < self.start:
            raise self.error(f"end_axis {fp.end_axis} comes before axis {fp.axis}")
        return [self._shape(bottom_shapes[0])]

    def _shape(self, s):
        return s[:self.start] + (_count(s, self.start, self.end + 1),) + s[self.end + 1:]

    def forward(self, x):
        return x.reshape(self._shape(tuple(x.shape)))


@register("Reshape")
class ReshapeLayer(Layer):
    """Caffe's ReshapeLayer: dim 0 copies the bottom's axis, one -1 is inferred."""

    def setup(self, bottom_shapes):
        rp = self.param.reshape_param
        self.dims = [int(d) for d in rp.shape.dim]
        self.copy_axes = [i for i, d in enumerate(self.dims) if d == 0]
        inferred = [i for i, d in enumerate(self.dims) if d == -1]
        if len(inferred) > 1:
            raise self.error(f"new shape {self.dims} contains several -1 dims; at most one may be "
                             f"inferred")
        bad = [d for d in self.dims if d < -1]
        if bad:
            raise self.error(f"new shape {self.dims} has invalid dim {bad[0]}")
        self.inferred = inferred[0] if inferred else -1
        self.constant = _count([d for d in self.dims if d > 0])
        self.axis_param, self.num_axes = int(rp.axis), int(rp.num_axes)
        if self.num_axes < -1:
            raise self.error(f"num_axes must be >= 0, or -1 for all, got {self.num_axes}")
        return [self._shape(bottom_shapes[0])]

    def _shape(self, bs):
        n = len(bs)
        a = self.axis_param
        start = a if a >= 0 else n + a + 1
        if not 0 <= start <= n:
            raise self.error(f"axis {a} is out of range for the {n}-axis bottom "
                             f"'{self.param.bottom[0]}' (shape {bs})")
        end = n if self.num_axes == -1 else start + self.num_axes
        if end > n:
            raise self.error(f"axis + num_axes = {end} is out of range for the {n}-axis bottom "
                             f"'{self.param.bottom[0]}' (shape {bs})")
        top = list(bs[:start]) + list(self.dims) + list(bs[end:])
        for i in self.copy_axes:
            if start + i >= n:
                raise self.error(f"new shape {self.dims} has a 0 at index {i} but bottom "
                                 f"'{self.param.bottom[0]}' (shape {bs}) has no axis {start + i} "
                                 f"to copy")
            top[start + i] = bs[start + i]
        count = _count(bs)
        if self.inferred >= 0:
            explicit = self.constant * _count(bs, 0, start) * _count(bs, end)
            explicit *= _count([bs[start + i] for i in self.copy_axes])
            if explicit == 0 or count % explicit:
                raise self.error(f"bottom count {count} (shape {bs}) is not divisible by the product "
                                 f"of the specified dimensions ({explicit}) of new shape {self.dims}")
            top[start + self.inferred] = count // explicit
        if _count(top) != count:
            raise self.error(f"new shape {tuple(top)} has {_count(top)} entries but bottom "
                             f"'{self.param.bottom[0]}' (shape {bs}) has {count}")
        return tuple(top)

    def forward(self, x):
        s = tuple(x.shape)
        return x.reshape(self.top_shapes[0] if s == self.bottom_shapes[0] else self._shape(s))


# EltwiseParameter.EltwiseOp
_PROD, _SUM, _MAX = 0, 1, 2


@register("Eltwise")
class EltwiseLayer(Layer):
    NUM_BOTTOM = (2, None)

    def setup(self, bottom_shapes):
        ep = self.param.eltwise_param
        self.op = int(ep.operation)
        n = len(bottom_shapes)
        coeff = [float(c) for c in ep.coeff]
        if coeff and self.op != _SUM:
            raise self.error("coeff is only used with operation SUM")
        if coeff and len(coeff) != n:
            raise self.error(f"takes one coeff per bottom: {n} bottoms, {len(coeff)} coeffs")
        self.coeff = coeff or [1.0] * n
        self._check([tuple(s) for s in bottom_shapes])
        return [bottom_shapes[0]]

    def _check(self, shapes):
        for i, s in enumerate(shapes[1:], 1):
            if s != shapes[0]:
                raise self.error(f"all bottoms must have one shape: bottom 0 ('{self.param.bottom[0]}') "
                                 f"has {shapes[0]}, bottom {i} ('{self.param.bottom[i]}') has {s}")

    def forward(self, *bottoms):
        shapes = [tuple(b.shape) for b in bottoms]
        if shapes != self.bottom_shapes:
            self._check(shapes)
        if self.op == _SUM:
            out = bottoms[0] * self.coeff[0] if self.coeff[0] != 1.0 else bottoms[0]
            for b, c in zip(bottoms[1:], self.coeff[1:]):
                out = out + (b * c if c != 1.0 else b)
            return out
        if self.op == _PROD:
            # Autograd's product rule is Caffe's stable_prod_grad (product of the other bottoms).
            out = bottoms[0]
            for b in bottoms[1:]:
                out = out * b
            return out
        # MAX, with Caffe's tie rule: bottoms 0 and 1 compare with '>', so a tie goes to bottom 1;
        # a later bottom wins only when strictly greater.  The gradient goes to the winner only.
        with torch.no_grad():
            idx = torch.where(bottoms[0] > bottoms[1], 0, 1).to(torch.int64)
            best = torch.maximum(bottoms[0], bottoms[1])
            for k, b in enumerate(bottoms[2:], 2):
                gt = b > best
                idx = torch.where(gt, k, idx)
                best = torch.where(gt, b, best)
        out = torch.where(idx == 0, bottoms[0], bottoms[1])
        for k, b in enumerate(bottoms[2:], 2):
            out = torch.where(idx == k, b, out)
        return out


@register("Softmax")
class SoftmaxLayer(Layer):
    def setup(self, bottom_shapes):
        self.axis = canonical_axis(self, self.param.softmax_param.axis, len(bottom_shapes[0]))
        return [bottom_shapes[0]]

    def forward(self, x):
        return torch.softmax(x, dim=self.axis)


@register("Silence")
class SilenceLayer(Layer):
    NUM_BOTTOM = (1, None)
    NUM_TOP = (0, 0)

    def setup(self, bottom_shapes):
        return []

    def forward(self, *bottoms):
        return ()


@register("ArgMax")
class ArgMaxLayer(Layer):
    """Indices (or values) of the top_k largest entries; no gradient, as in Caffe."""

    def setup(self, bottom_shapes):
        ap = self.param.argmax_param
        shape = bottom_shapes[0]
        self.top_k = int(ap.top_k)
        self.out_max_val = bool(ap.out_max_val)
        if self.top_k < 1:
            raise self.error("top_k must be at least 1")
        self.has_axis = ap.HasField("axis")
        if self.has_axis:
            self.axis = canonical_axis(self, ap.axis, len(shape))
            if self.top_k > shape[self.axis]:
                raise self.error(f"top_k {self.top_k} exceeds axis {self.axis} of size "
                                 f"{shape[self.axis]}")
        elif self.top_k > _count(shape, 1):
            raise self.error(f"top_k {self.top_k} exceeds the {_count(shape, 1)} entries per item")
        return [self._shape(shape)]

    def _shape(self, shape):
        if self.has_axis:
            return shape[:self.axis] + (self.top_k,) + shape[self.axis + 1:]
        out = [1] * max(3, len(shape))
        out[0], out[2] = shape[0], self.top_k
        if self.out_max_val:
            out[1] = 2
        return tuple(out)

    def forward(self, x):
        x = x.detach()
        if self.has_axis:
            val, ind = torch.topk(x, self.top_k, dim=self.axis)
            return (val if self.out_max_val else ind.to(x.dtype)).contiguous()
        flat = x.reshape(x.shape[0], -1)
        val, ind = torch.topk(flat, self.top_k, dim=1)
        out = ind.to(x.dtype)
        if self.out_max_val:
            out = torch.cat([out, val], dim=1)
        return out.reshape(self._shape(tuple(x.shape)))
