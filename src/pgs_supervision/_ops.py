"""The kernel layer: every torch op declared once, in one table, registered in one loop.

Each entry of :data:`OPS` is one op (namespace ``pgs_supervision``): its schema, the
metadata rules of its arguments, its eager reference, its fake (meta) kernel, its ``vmap``
rule, its autograd formula, its fast kernel per device and the differentiable formula
``torch.func`` transforms use. The loop at the end of this module registers all of it with
``torch.library``, so ``torch.compile(fullgraph=True)``, ``torch.export``, FakeTensor and
``vmap`` see the op and keep its fast kernel, and the tests (``tests/test_ops.py``) are
generated from the same table: a forgotten piece fails a test.

======================================  ==================  =========================
op                                      CPU (float32)       CUDA (float32, float64)
======================================  ==================  =========================
``box_separation(a, b)``                C (``_cpu``)        Triton (``_triton``)
``box_overlap(a, b)``                   C                   Triton
``box_separation_grads(a, b, grad)``    C                   Triton
``box_separation_backward``             (reference)         (reference)
``trajectory_overlap(..., min_step)``   C                   Triton (float32)
``top1_modes(agents, scores)``          C                   (reference)
``lane_nearest(pts, masks, ego)``       C                   (reference)
``lane_slots(pts, masks, ego, ...)``    C                   (reference)
``polyline_nearest(q, poly, mask, s)``  C                   (reference)
``ntps_hinge_sum(...)``                 C                   (reference)
``ntps_hinge_sum_backward(...)``        C                   (reference)
``poly_separation(a, b)``               C (<= 16 vertices)  (reference)
``poly_overlap(a, b)``                  C (<= 16 vertices)  (reference)
``poly_separation_grads(a, b, grad)``   (reference)         (reference)
``first_collision(ego, agents, ...)``   C                   blocks of ``box_overlap``
======================================  ==================  =========================

One path per call, written once (:func:`_kernel`): the entry's metadata check (shapes,
dtypes, devices of every argument, before any kernel touches memory; ValueError/TypeError
naming the argument, the expected and the received shape), then the device's kernel, which
returns ``None`` where it does not apply (another dtype, too many strided dims, kernels not
installed), then the eager reference (``_reference``, chunked, device-neutral, the tests'
oracle). ``PGS_KERNELS=reference`` makes every op run the reference (read at each call).
Every other device and dtype (float64 on CPU, MPS, CUDA without Triton) runs the reference.

Callers (``sat``, ``losses``, ``targets``) call the entries, ``OP["box_separation"](a, b)``:
the registered op, or, under a ``torch.func`` autodiff transform (where custom-op autograd
formulas do not run), the entry's differentiable eager formula. ``box_separation``,
``poly_separation``, ``top1_modes`` and ``ntps_hinge_sum`` have autograd formulas (first
order); the other ops have no gradient.

The schema of a released op never changes: inductor's caches key a compiled graph on its
forward graph only, so a warm cache of an earlier version would call a changed op with the
old outputs (a TypeError). A changed signature is a new op; the old one stays (as
``box_separation_backward`` did for ``box_separation_grads``).
"""

from __future__ import annotations

import functools
import os
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import ModuleType
from typing import Any, NamedTuple

import torch
from torch import Tensor

from . import _cpu, _reference
from ._validation import Dims
from ._validation import broadcast_named as _broadcast

__all__ = ["OP", "OPS", "Op", "check_args", "under_autodiff_transform"]

_MODES = ("auto", "reference")
_NAMESPACE = "pgs_supervision"
#: Box pairs per block of the CUDA ``first_collision`` (its (n, A, T) mask block: 16 MB).
_CUDA_BLOCK = 1 << 24

Fn = Callable[..., Any]


@dataclass(frozen=True)
class Op:
    """One op: its schema and everything registered for it (one entry of :data:`OPS`).

    Attributes:
        name: the op's name in ``torch.ops.pgs_supervision``.
        schema: its signature, e.g. ``"(Tensor a, Tensor b) -> Tensor"``; never changes
            once released.
        args: one rule per schema argument, checked before any kernel runs: ``None`` for a
            non-tensor; else the shape (``"B A K T 2"``: symbols bind across the arguments,
            digits are sizes, a leading ``...`` takes leading dims that broadcast against
            the other ``...`` arguments'), prefixed by ``"bool "`` for a mask (otherwise a
            floating-point tensor, every one of a call in the same dtype).
        reference: the eager reference (any device and dtype).
        fake: the fake (meta) kernel: output shapes and dtypes from the inputs' metadata.
        vmap: builds the ``vmap`` rule from the op overload.
        cpu: the CPU kernel, returning ``None`` where it does not apply.
        cuda: the CUDA kernel, returning ``None`` where it does not apply.
        autograd: ``(setup_context, backward)`` of the registered autograd formula.
        differentiable: the eager formula that ``torch.func`` autodiff transforms
            differentiate (they do not run custom-op autograd formulas).
        check: further metadata rules of the op (raising ValueError/TypeError).
    """

    name: str
    schema: str
    args: tuple[str | None, ...]
    reference: Fn
    fake: Fn
    vmap: Callable[[Fn], Fn]
    cpu: Fn | None = None
    cuda: Fn | None = None
    autograd: tuple[Fn, Fn] | None = None
    differentiable: Fn | None = None
    check: Callable[..., None] | None = None

    def __call__(self, *args: Any) -> Any:
        """Run the op (its differentiable formula under a ``torch.func`` autodiff transform)."""
        if self.differentiable is not None and under_autodiff_transform():
            return self.differentiable(*args)
        return _OVERLOADS[self.name](*args)


def under_autodiff_transform() -> bool:
    """Whether a ``torch.func`` autodiff transform (grad, vjp, jvp, jacrev, ...) is active.

    Custom-op autograd formulas do not run under them, so :meth:`Op.__call__` runs the
    entry's differentiable formula there instead (``vmap`` alone keeps the op).
    """
    if torch.compiler.is_compiling():
        return False  # dynamo traces the op itself
    stack = torch._C._functorch.get_interpreter_stack()
    vmap = torch._C._functorch.TransformType.Vmap
    return bool(stack) and any(i.key() != vmap for i in stack)


# --------------------------------------------------------------------------- the one path


def _use_kernels() -> bool:
    mode = os.environ.get("PGS_KERNELS", "auto")
    if mode not in _MODES:
        raise ValueError(f"PGS_KERNELS must be one of {_MODES}, got {mode!r}")
    return mode == "auto"


def _kernel(op: Op, kernel: Fn | None) -> Fn:
    """The registered kernel of ``op`` on one device: check, fast kernel, else the reference."""

    def run(*args: Any) -> Any:
        check_args(op, args)
        out = kernel(*args) if kernel is not None and _use_kernels() else None
        return op.reference(*args) if out is None else out

    return run


def _checked_fake(op: Op) -> Fn:
    """The fake kernel of ``op`` after its metadata check (tracing raises what eager raises)."""

    def fake(*args: Any) -> Any:
        check_args(op, args, fast=False)
        return op.fake(*args)

    return fake


# --------------------------------------------------------------------------- checks


class _Rule(NamedTuple):
    """One argument's rule of :attr:`Op.args`, parsed once (see :func:`_parse`)."""

    name: str
    spec: str  # the shape, as written ("... 5")
    mask: bool
    leading: bool
    dims: tuple[int | str, ...]  # the fixed dims: sizes and symbols


def _parse(op: Op, names: Sequence[str]) -> tuple[_Rule | None, ...]:
    rules: list[_Rule | None] = []
    for name, spec in zip(names, op.args, strict=True):
        if spec is None:
            rules.append(None)
            continue
        mask = spec.startswith("bool ")
        shape = spec[5:] if mask else spec
        tokens = shape.split()
        leading = bool(tokens) and tokens[0] == "..."
        fixed = tuple(int(t) if t.isdigit() else t for t in tokens[leading:])
        rules.append(_Rule(name, shape, mask, leading, fixed))
    return tuple(rules)


def _conforms(rules: tuple[_Rule | None, ...], args: Sequence[Any]) -> bool:
    """Whether ``args`` meet ``rules``: the fast test of every call (plain Python on metadata).

    No message: where it fails, :func:`_explain` finds the argument and says what is wrong.
    """
    sizes: dict[int | str, int] = {}
    dtype = device = None
    lead: list[int] | None = None
    for rule, x in zip(rules, args, strict=True):
        if rule is None or x is None:
            continue
        shape = x.shape
        extra = len(shape) - len(rule.dims)
        if extra < 0 or (extra and not rule.leading):
            return False
        for want, got in zip(rule.dims, shape[extra:], strict=True):
            if (got != want) if want.__class__ is int else (sizes.setdefault(want, got) != got):
                return False
        if rule.mask:
            if x.dtype is not torch.bool:
                return False
        elif dtype is None:
            if not x.is_floating_point():
                return False
            dtype = x.dtype
        elif x.dtype is not dtype:
            return False
        if device is None:
            device = x.device
        elif x.device != device:
            return False
        if rule.leading:  # broadcast the leading dims with those before
            head = list(shape[:extra])
            if lead is None or len(head) > len(lead):
                lead, head = head, lead or []
            for k in range(1, len(head) + 1):
                if head[-k] != lead[-k] and head[-k] != 1:
                    if lead[-k] != 1:
                        return False
                    lead[-k] = head[-k]
    return True


def _explain(op: Op, args: Sequence[Any]) -> None:
    """Raise the error that names what ``args`` get wrong (the slow, wordy check)."""
    dims = Dims()
    first: tuple[str, Tensor] | None = None
    dtype: tuple[str, torch.dtype] | None = None
    leading: list[tuple[str, tuple[Any, ...]]] = []
    for rule, x in zip(_RULES[op.name], args, strict=True):
        if rule is None or x is None:
            continue
        dims.check(rule.name, x, rule.spec, kind="bool" if rule.mask else "float")
        if not rule.mask and dtype is None:
            dtype = (rule.name, x.dtype)
        elif not rule.mask and dtype is not None and x.dtype != dtype[1]:
            raise TypeError(
                f"`{rule.name}` must have the dtype of `{dtype[0]}` ({dtype[1]}), got {x.dtype}"
            )
        if first is None:
            first = (rule.name, x)
        elif x.device != first[1].device:
            raise ValueError(
                f"`{rule.name}` is on device {x.device} but `{first[0]}` is on device "
                f"{first[1].device}"
            )
        if rule.leading:
            leading.append((rule.name, tuple(x.shape[: x.dim() - len(rule.dims)])))
    if len(leading) > 1:
        _broadcast(leading)


def _shapes(args: Sequence[Any]) -> list[Any]:
    return [tuple(x.shape) if isinstance(x, Tensor) else x for x in args]


def check_args(op: Op, args: Sequence[Any], *, fast: bool = True) -> None:
    """Check ``args`` against ``op``'s argument rules from metadata only (no data access).

    Every kernel entry calls it (a few microseconds per call); ``fast=False`` (the fake
    kernels, which may see symbolic sizes) goes straight to the wordy check. Strides need
    no rule: each kernel reads its operands through their strides or copies them
    contiguous first (``tests/test_op_hostile.py`` passes strided, stride-0 and
    misaligned operands to every op).

    Raises:
        TypeError: a tensor of the wrong dtype (a float argument in another dtype than the
            first one, a mask that is not bool).
        ValueError: a wrong rank or size, leading dims that do not broadcast, operands on
            different devices; the message names the op, the argument, the expected and
            the received shape.
    """
    try:
        if not (fast and _conforms(_RULES[op.name], args)):
            _explain(op, args)
            if fast:  # the two checks disagree: a bug here, never a pass
                raise ValueError(f"arguments of shapes {_shapes(args)} break the op's rules")
        if op.check is not None:
            op.check(*args)
    except (TypeError, ValueError) as err:
        raise type(err)(f"{_NAMESPACE}::{op.name}: {err}") from None


def _grad_fits(a: Tensor, b: Tensor, grad: Tensor, tail: int = 1) -> None:
    """``grad`` (the output's gradient) broadcasts to the pairs' batch without growing it."""
    batch = _broadcast([("a", tuple(a.shape[:-tail])), ("b", tuple(b.shape[:-tail]))])
    if _broadcast([("a, b", batch), ("grad", tuple(grad.shape))]) != batch:
        raise ValueError(
            f"`grad` must broadcast to the batch of `a` and `b` {batch}, got {tuple(grad.shape)}"
        )


def _polygon_sizes(a: Tensor, b: Tensor) -> None:
    for name, x in (("a", a), ("b", b)):
        if x.shape[-2] == 0:
            raise ValueError(f"`{name}` must have at least one vertex, got {tuple(x.shape)}")


def _polygon_grads(a: Tensor, b: Tensor, grad: Tensor) -> None:
    _polygon_sizes(a, b)
    _grad_fits(a, b, grad, tail=2)


def _some_modes(agents: Tensor, scores: Tensor) -> None:
    if agents.shape[2] == 0:
        raise ValueError(f"`agents` must have K >= 1 modes, got {tuple(agents.shape)}")


# --------------------------------------------------------------------------- shared pieces


class _Triton:
    module: ModuleType | None = None
    tried = False


def _triton() -> ModuleType | None:
    """``pgs_supervision._triton`` (imports triton), or ``None`` with one warning."""
    if not _Triton.tried:
        _Triton.tried = True
        try:
            from . import _triton

            _Triton.module = _triton
        except ImportError as err:
            warnings.warn(
                f"pgs_supervision: Triton is not importable ({err}); the CUDA ops run the "
                "eager reference instead (same results, slower).",
                RuntimeWarning,
                stacklevel=4,
            )
    return _Triton.module


def _batch(a: Tensor, b: Tensor, tail: int = 1) -> tuple[int, ...]:
    return tuple(torch.broadcast_shapes(a.shape[:-tail], b.shape[:-tail]))


def _save_inputs(ctx: Any, inputs: tuple[Any, ...], output: Any) -> None:
    ctx.save_for_backward(*inputs)


def _front(x: Tensor, dim: int | None, lead: int, tail: int) -> Tensor:
    """``x`` with its vmap dim first (size 1 if unbatched) and ``lead`` leading dims after it.

    Broadcasting aligns dims from the right, so the logical leading dims are padded with
    size-1 dims to a common count before the vmapped dim is put in front of them.
    """
    x = x.unsqueeze(0) if dim is None else x.movedim(dim, 0)
    missing = lead - (x.dim() - 1 - tail)
    return x.reshape(x.shape[0], *([1] * missing), *x.shape[1:])


def _pairs_vmap(tails: tuple[int, ...], out_dims: Any) -> Callable[[Fn], Fn]:
    """The vmap rule of a broadcasting op: the vmapped dim becomes one more leading dim.

    ``tails``: the trailing (non-broadcast) dims of each operand (5 box fields: 1; N x 2
    vertices: 2; a gradient of the output: 0). ``out_dims``: where the outputs have it.
    """

    def make(op: Fn) -> Fn:
        def rule(info: Any, in_dims: tuple[int | None, ...], *args: Tensor) -> tuple[Any, Any]:
            lead = max(
                x.dim() - t - (d is not None) for x, d, t in zip(args, in_dims, tails, strict=True)
            )
            moved = [_front(x, d, lead, t) for x, d, t in zip(args, in_dims, tails, strict=True)]
            return op(*moved), out_dims

        return rule

    return make


def _fold_vmap(batch_dims: tuple[int | None, ...], out_dims: Any) -> Callable[[Fn], Fn]:
    """The vmap rule of an op with a batch dim in every operand: fold the vmapped dim into it.

    ``batch_dims``: where each argument has the batch (``None``: not a batched tensor);
    ``out_dims``: where each output has it (an int for one output). The vmapped dim goes in
    front of the batch dim (so it is the slower one of the two) and is split off the
    outputs' batch dims again.
    """

    def make(op: Fn) -> Fn:
        def rule(info: Any, in_dims: tuple[int | None, ...], *args: Any) -> tuple[Any, Any]:
            size = info.batch_size
            folded = []
            for x, d, bd in zip(args, in_dims, batch_dims, strict=True):
                if bd is not None and x is not None:
                    x = x.unsqueeze(0).expand(size, *x.shape) if d is None else x.movedim(d, 0)
                    x = x.movedim(0, bd)  # (..., V, B, ...)
                    x = x.reshape(*x.shape[:bd], size * x.shape[bd + 1], *x.shape[bd + 2 :])
                folded.append(x)
            out = op(*folded)

            def split(o: Tensor, k: int) -> Tensor:
                return o.reshape(*o.shape[:k], size, o.shape[k] // size, *o.shape[k + 1 :])

            if isinstance(out_dims, int):
                return split(out, out_dims), out_dims
            outs = [split(o, k) for o, k in zip(out, out_dims, strict=True)]
            return type(out)(outs), type(out)(out_dims)

        return rule

    return make


# --------------------------------------------------------------------------- box pairs


def _pairs_fake(dtype: torch.dtype | None, tail: int = 1) -> Fn:
    def fake(a: Tensor, b: Tensor) -> Tensor:
        return a.new_empty(_batch(a, b, tail), dtype=dtype or a.dtype)

    return fake


def _cuda_box_pairs(*, mask: bool) -> Fn:
    def run(a: Tensor, b: Tensor) -> Tensor | None:
        triton = _triton() if a.dtype in (torch.float32, torch.float64) else None
        if triton is None:
            return None
        batch = _batch(a, b)
        out: Tensor = triton.box_pairs(a.expand(*batch, 5), b.expand(*batch, 5), mask=mask)
        return out

    return run


def _cuda_box_grads(a: Tensor, b: Tensor, grad: Tensor) -> tuple[Tensor, Tensor] | None:
    triton = _triton() if a.dtype in (torch.float32, torch.float64) else None
    if triton is None:
        return None
    batch = _batch(a, b)
    grad_a, grad_b = triton.box_separation_backward(
        a.expand(*batch, 5), b.expand(*batch, 5), grad.expand(batch)
    )
    return grad_a, grad_b


def _grads_fake(tails: tuple[int, int] = (1, 1)) -> Fn:
    def fake(a: Tensor, b: Tensor, grad: Tensor) -> tuple[Tensor, Tensor]:
        batch = _batch(a, b, tails[0])
        return (
            a.new_empty((*batch, *a.shape[a.dim() - tails[0] :])),
            a.new_empty((*batch, *b.shape[b.dim() - tails[1] :])),
        )

    return fake


def _box_backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, Tensor | None]:
    a, b = ctx.saved_tensors
    ga, gb = OP["box_separation_grads"](a, b, grad)
    need_a, need_b = ctx.needs_input_grad
    return (
        ga.sum_to_size(a.shape) if need_a else None,
        gb.sum_to_size(b.shape) if need_b else None,
    )


def _stacked_grads(a: Tensor, b: Tensor, grad: Tensor) -> Tensor:
    """The previous release's gradient op: ``box_separation_grads`` stacked, (2, *batch, 5).

    Kept for the compiled graphs that call it from a warm cache (see the schema note).
    """
    return torch.stack(OP["box_separation_grads"](a, b, grad))


# --------------------------------------------------------------------------- polygons


def _poly_backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, Tensor | None]:
    a, b = ctx.saved_tensors
    ga, gb = OP["poly_separation_grads"](a, b, grad)
    need_a, need_b = ctx.needs_input_grad
    return (
        ga.sum_to_size(a.shape) if need_a else None,
        gb.sum_to_size(b.shape) if need_b else None,
    )


# --------------------------------------------------------------------------- NTPS


def _cpu_trajectory(*args: Any) -> Tensor | None:
    *tensors, min_step = args
    return _cpu.trajectory_overlap(*tensors, min_step=min_step)


def _cuda_trajectory(*args: Any) -> Tensor | None:
    *tensors, min_step = args
    triton = _triton() if tensors[0].dtype == torch.float32 else None
    if triton is None:
        return None
    out: Tensor = triton.trajectory_overlap(*(t.contiguous() for t in tensors), min_step)
    return out


def _top1_fake(agents: Tensor, scores: Tensor) -> Tensor:
    batch, num_agents, _, steps, _ = agents.shape
    return agents.new_empty((2, steps, batch, num_agents))


def _top1_setup(ctx: Any, inputs: tuple[Tensor, Tensor], output: Tensor) -> None:
    ctx.save_for_backward(inputs[1])
    ctx.agents_shape = inputs[0].shape


def _top1_backward(ctx: Any, grad: Tensor) -> tuple[Tensor, None]:
    """The gradient of the selection: each step's gradient goes to the chosen mode."""
    (scores,) = ctx.saved_tensors
    batch, num_agents, modes, steps, _ = ctx.agents_shape
    best = scores.argmax(dim=-1)  # the op's rule: first maximum, NaN the largest
    index = best[:, :, None, None, None].expand(batch, num_agents, 1, steps, 2)
    picked = grad.permute(2, 3, 1, 0).unsqueeze(2)  # (B, A, 1, T, 2)
    zeros = grad.new_zeros((batch, num_agents, modes, steps, 2))
    return zeros.scatter(2, index, picked), None


def _hinge_fake(*args: Tensor) -> Tensor:
    return args[0].new_empty(args[0].shape[1])


def _hinge_grads_fake(*args: Tensor) -> list[Tensor]:
    return [args[i].new_empty(args[i].shape) for i in (0, 1, 2, 3, 6)]  # contiguous


def _hinge_backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, ...]:
    saved = ctx.saved_tensors
    g_ax, g_ay, g_ex, g_ey, g_w = OP["ntps_hinge_sum_backward"](*saved, grad.contiguous())
    need = ctx.needs_input_grad
    grads = (g_ax, g_ay, g_ex, g_ey, None, None, g_w)
    return tuple(g if n and g is not None else None for g, n in zip(grads, need, strict=True))


# --------------------------------------------------------------------------- lanes


def _lane_nearest_fake(
    pts: Tensor, point_mask: Tensor | None, lane_mask: Tensor | None, ego: Tensor
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    batch, lanes, points, _ = pts.shape
    return (
        pts.new_empty((batch, lanes, points), dtype=torch.bool),
        pts.new_empty((batch, lanes)),
        pts.new_empty((batch, lanes), dtype=torch.long),
        pts.new_empty((2, batch, lanes)),
    )


def _lane_slots_fake(pts: Tensor, *args: Any) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    batch, _, points, _ = pts.shape
    return (
        pts.new_empty((batch, 3), dtype=torch.long),
        pts.new_empty((batch, 3), dtype=torch.bool),
        pts.new_empty((batch, 3)),
        pts.new_empty((batch, 3, points, 2)),
        pts.new_empty((batch, 3, points), dtype=torch.bool),
    )


def _polyline_fake(query: Tensor, poly: Tensor, poly_mask: Tensor, segments: bool) -> Any:
    return query.new_empty(query.shape[:2]), query.new_empty(query.shape)


# --------------------------------------------------------------------------- trajectory sets


def _cuda_first_collision(
    ego: Tensor, agents: Tensor, ego_mask: Tensor | None, agent_mask: Tensor | None
) -> tuple[Tensor, Tensor]:
    """Blocks of candidates through the ``box_overlap`` op (Triton), reduced on the device."""
    return _reference.first_collision(
        ego, agents, ego_mask, agent_mask, overlap=OP["box_overlap"], block=_CUDA_BLOCK
    )


def _first_collision_fake(ego: Tensor, *args: Any) -> tuple[Tensor, Tensor]:
    shape = ego.shape[:2]
    return ego.new_empty(shape, dtype=torch.long), ego.new_empty(shape, dtype=torch.long)


# --------------------------------------------------------------------------- the table

_TRAJ = ("T B M A", "T B M A", "T B", "T B")  # agent x, y; ego x, y (time-major)
_HINGE = (*_TRAJ, "bool T B M A", "B A", "B M A")  # ... overlap, beta, weight

#: Every op of the package, one entry each (registered by the loop below).
OPS: tuple[Op, ...] = (
    Op(
        "box_separation",
        "(Tensor a, Tensor b) -> Tensor",
        args=("... 5", "... 5"),
        reference=_reference.box_separation,
        fake=_pairs_fake(None),
        vmap=_pairs_vmap((1, 1), 0),
        cpu=functools.partial(_cpu.box_pairs, mask=False),
        cuda=_cuda_box_pairs(mask=False),
        autograd=(_save_inputs, _box_backward),
        differentiable=_reference.box_sep_fields,
    ),
    Op(
        "box_overlap",
        "(Tensor a, Tensor b) -> Tensor",
        args=("... 5", "... 5"),
        reference=_reference.box_overlap,
        fake=_pairs_fake(torch.bool),
        vmap=_pairs_vmap((1, 1), 0),
        cpu=functools.partial(_cpu.box_pairs, mask=True),
        cuda=_cuda_box_pairs(mask=True),
    ),
    Op(
        "box_separation_grads",
        "(Tensor a, Tensor b, Tensor grad) -> (Tensor, Tensor)",
        args=("... 5", "... 5", "..."),
        reference=_reference.box_separation_backward,
        fake=_grads_fake(),
        vmap=_pairs_vmap((1, 1, 0), (0, 0)),
        cpu=_cpu.box_grad,
        cuda=_cuda_box_grads,
        check=_grad_fits,
    ),
    Op(
        "box_separation_backward",
        "(Tensor a, Tensor b, Tensor grad) -> Tensor",
        args=("... 5", "... 5", "..."),
        reference=_stacked_grads,
        fake=lambda a, b, grad: a.new_empty((2, *_batch(a, b), 5)),
        vmap=_pairs_vmap((1, 1, 0), 1),
        check=_grad_fits,
    ),
    Op(
        "trajectory_overlap",
        "(Tensor ax, Tensor ay, Tensor ex, Tensor ey, Tensor a_start, Tensor e_start, "
        "Tensor a_size, Tensor e_size, float min_step) -> Tensor",
        args=(*_TRAJ, "3 B M A", "3 B", "2 B A", "2 B", None),
        reference=_reference.trajectory_overlap,
        fake=lambda ax, *args: ax.new_empty(ax.shape, dtype=torch.bool),
        vmap=_fold_vmap((1, 1, 1, 1, 1, 1, 1, 1, None), 1),
        cpu=_cpu_trajectory,
        cuda=_cuda_trajectory,
    ),
    Op(
        "top1_modes",
        "(Tensor agents, Tensor scores) -> Tensor",
        args=("B A K T 2", "B A K"),
        reference=_reference.top1_modes,
        fake=_top1_fake,
        vmap=_fold_vmap((0, 0), 2),
        cpu=_cpu.top1_modes,
        autograd=(_top1_setup, _top1_backward),
        differentiable=_reference.top1_modes,
        check=_some_modes,
    ),
    Op(
        "lane_nearest",
        "(Tensor pts, Tensor? point_mask, Tensor? lane_mask, Tensor ego) "
        "-> (Tensor, Tensor, Tensor, Tensor)",
        args=("B L P 2", "bool B L P", "bool B L", "B 2"),
        reference=_reference.lane_nearest,
        fake=_lane_nearest_fake,
        vmap=_fold_vmap((0, 0, 0, 0), (0, 0, 0, 1)),
        cpu=_cpu.lane_nearest,
    ),
    Op(
        "lane_slots",
        "(Tensor pts, Tensor? point_mask, Tensor? lane_mask, Tensor? candidate, "
        "Tensor ego, Tensor cos_h, Tensor sin_h, Tensor half_w) "
        "-> (Tensor, Tensor, Tensor, Tensor, Tensor)",
        args=("B L P 2", "bool B L P", "bool B L", "bool B L", "B 2", "B", "B", "B"),
        reference=_reference.lane_slots,
        fake=_lane_slots_fake,
        vmap=_fold_vmap((0,) * 8, (0,) * 5),
        cpu=_cpu.lane_slots,
    ),
    Op(
        "polyline_nearest",
        "(Tensor query, Tensor poly, Tensor poly_mask, bool segments) -> (Tensor, Tensor)",
        args=("N Q 2", "N P 2", "bool N P", None),
        reference=_reference.polyline_nearest,
        fake=_polyline_fake,
        vmap=_fold_vmap((0, 0, 0, None), (0, 0)),
        cpu=_cpu.polyline_nearest,
    ),
    Op(
        "ntps_hinge_sum",
        "(Tensor ax, Tensor ay, Tensor ex, Tensor ey, Tensor overlap, Tensor beta, "
        "Tensor weight) -> Tensor",
        args=_HINGE,
        reference=_reference.ntps_hinge_sum,
        fake=_hinge_fake,
        vmap=_fold_vmap((1, 1, 1, 1, 1, 0, 0), 0),
        cpu=_cpu.ntps_hinge,
        autograd=(_save_inputs, _hinge_backward),
        differentiable=_reference.ntps_hinge_sum,
    ),
    Op(
        "ntps_hinge_sum_backward",
        "(Tensor ax, Tensor ay, Tensor ex, Tensor ey, Tensor overlap, Tensor beta, "
        "Tensor weight, Tensor grad) -> Tensor[]",
        args=(*_HINGE, "B"),
        reference=_reference.ntps_hinge_sum_backward,
        fake=_hinge_grads_fake,
        vmap=_fold_vmap((1, 1, 1, 1, 1, 0, 0, 0), [1, 1, 1, 1, 0]),
        cpu=_cpu.ntps_hinge_grad,
    ),
    Op(
        "poly_separation",
        "(Tensor a, Tensor b) -> Tensor",
        args=("... N 2", "... M 2"),
        reference=functools.partial(_reference.poly_pairs, mask=False),
        fake=_pairs_fake(None, 2),
        vmap=_pairs_vmap((2, 2), 0),
        cpu=functools.partial(_cpu.poly_pairs, mask=False),
        autograd=(_save_inputs, _poly_backward),
        differentiable=_reference.poly_sep_vertices,
        check=_polygon_sizes,
    ),
    Op(
        "poly_overlap",
        "(Tensor a, Tensor b) -> Tensor",
        args=("... N 2", "... M 2"),
        reference=functools.partial(_reference.poly_pairs, mask=True),
        fake=_pairs_fake(torch.bool, 2),
        vmap=_pairs_vmap((2, 2), 0),
        cpu=functools.partial(_cpu.poly_pairs, mask=True),
        check=_polygon_sizes,
    ),
    Op(
        "poly_separation_grads",
        "(Tensor a, Tensor b, Tensor grad) -> (Tensor, Tensor)",
        args=("... N 2", "... M 2", "..."),
        reference=_reference.poly_separation_backward,
        fake=_grads_fake((2, 2)),
        vmap=_pairs_vmap((2, 2, 0), (0, 0)),
        check=_polygon_grads,
    ),
    Op(
        "first_collision",
        "(Tensor ego, Tensor agents, Tensor? ego_mask, Tensor? agent_mask) -> (Tensor, Tensor)",
        args=("B N T 5", "B A T 5", "bool B N T", "bool B A T"),
        reference=_reference.first_collision,
        fake=_first_collision_fake,
        vmap=_fold_vmap((0, 0, 0, 0), (0, 0)),
        cpu=_cpu.first_collision,
        cuda=_cuda_first_collision,
    ),
)
#: The entries by name: what callers call (``OP["box_overlap"](a, b)``).
OP: dict[str, Op] = {op.name: op for op in OPS}

# Registered with the low-level torch.library API: ``torch.library.custom_op`` wraps every
# kernel in a ``torch._dynamo.disable`` that imports dynamo on the first call (~1-3 s).
_LIB = torch.library.Library(_NAMESPACE, "DEF")
_OVERLOADS: dict[str, Any] = {}
_RULES: dict[str, tuple[_Rule | None, ...]] = {}
for _op in OPS:
    _LIB.define(_op.name + _op.schema)
    _overload = getattr(getattr(torch.ops, _NAMESPACE), _op.name).default
    _OVERLOADS[_op.name] = _overload
    _RULES[_op.name] = _parse(_op, [a.name for a in _overload._schema.arguments])
    _LIB.impl(_op.name, _kernel(_op, None), "CompositeExplicitAutograd")  # other devices
    for _key, _fast in (("CPU", _op.cpu), ("CUDA", _op.cuda)):
        if _fast is not None:
            _LIB.impl(_op.name, _kernel(_op, _fast), _key)
    torch.library.register_fake(f"{_NAMESPACE}::{_op.name}", _checked_fake(_op), lib=_LIB)
    torch.library.register_vmap(f"{_NAMESPACE}::{_op.name}", _op.vmap(_overload), lib=_LIB)
    if _op.autograd is not None:
        _setup, _backward = _op.autograd
        torch.library.register_autograd(
            f"{_NAMESPACE}::{_op.name}", _backward, setup_context=_setup, lib=_LIB
        )
