"""The kernel layer: torch ops with one fast kernel per device and the eager reference.

Registered with ``torch.library`` (namespace ``pgs_supervision``), each with a fake (meta)
implementation, so ``torch.compile(fullgraph=True)``, ``torch.export``, FakeTensor and
``vmap`` see the op and keep its fast kernel instead of tracing the reference:

======================================  ==================  =========================
op                                      CPU (float32)       CUDA (float32, float64)
======================================  ==================  =========================
``box_separation(a, b)``                C (``_cpu``)        Triton (``_triton``)
``box_separation_grads(a, b, g)``       C                   Triton
``box_overlap(a, b)``                   C                   Triton
``trajectory_overlap(..., min_step)``   C                   Triton
``top1_modes(agents, scores)``          C                   (reference)
``lane_nearest(pts, masks, ego)``       C                   (reference)
``lane_slots(pts, masks, ego, ...)``    C                   (reference)
``polyline_nearest(q, poly, mask, s)``  C                   (reference)
``ntps_hinge_sum(...)`` + backward      C                   (reference)
``poly_separation``, ``poly_overlap``   C (<= 16 vertices)  (reference)
``first_collision(ego, agents, ...)``   C                   blocks of ``box_overlap``
======================================  ==================  =========================

Every other device and dtype (float64 on CPU, MPS, CUDA without Triton) runs the chunked
eager reference (``_reference``), which is also the tests' oracle. ``box_separation`` has
a registered autograd formula (its backward is the ``box_separation_grads`` op; the
gradient is first order only). The environment variable ``PGS_KERNELS=reference`` makes
every op run the reference (read at each call).
"""

from __future__ import annotations

import os
import warnings
from types import ModuleType
from typing import Any

import torch
from torch import Tensor

from . import _cpu, _reference

_MODES = ("auto", "reference")

# Registered with the low-level torch.library API: ``torch.library.custom_op`` wraps every
# kernel in a ``torch._dynamo.disable`` that imports dynamo on the first call (~1-3 s).
_LIB = torch.library.Library("pgs_supervision", "DEF")
_LIB.define("box_separation(Tensor a, Tensor b) -> Tensor")
_LIB.define("box_overlap(Tensor a, Tensor b) -> Tensor")
_LIB.define("box_separation_grads(Tensor a, Tensor b, Tensor grad) -> (Tensor, Tensor)")
# The schema of a released op never changes: inductor's caches key a compiled graph on its
# forward graph only, so a warm cache of an earlier version would call a changed op with
# the old outputs (a TypeError). A changed signature is a new op; the old one stays.
_LIB.define("box_separation_backward(Tensor a, Tensor b, Tensor grad) -> Tensor")
_LIB.define(
    "trajectory_overlap(Tensor ax, Tensor ay, Tensor ex, Tensor ey, Tensor a_start, "
    "Tensor e_start, Tensor a_size, Tensor e_size, float min_step) -> Tensor"
)
_LIB.define("top1_modes(Tensor agents, Tensor scores) -> Tensor")
_LIB.define(
    "lane_nearest(Tensor pts, Tensor? point_mask, Tensor? lane_mask, Tensor ego) "
    "-> (Tensor, Tensor, Tensor, Tensor)"
)
_LIB.define(
    "lane_slots(Tensor pts, Tensor? point_mask, Tensor? lane_mask, Tensor? candidate, "
    "Tensor ego, Tensor cos_h, Tensor sin_h, Tensor half_w) "
    "-> (Tensor, Tensor, Tensor, Tensor, Tensor)"
)
_LIB.define(
    "polyline_nearest(Tensor query, Tensor poly, Tensor poly_mask, bool segments) "
    "-> (Tensor, Tensor)"
)
_LIB.define(
    "ntps_hinge_sum(Tensor ax, Tensor ay, Tensor ex, Tensor ey, Tensor overlap, Tensor beta, "
    "Tensor weight) -> Tensor"
)
_LIB.define(
    "ntps_hinge_sum_backward(Tensor ax, Tensor ay, Tensor ex, Tensor ey, Tensor overlap, "
    "Tensor beta, Tensor weight, Tensor grad) -> Tensor[]"
)
_LIB.define("poly_separation(Tensor a, Tensor b) -> Tensor")
_LIB.define("poly_overlap(Tensor a, Tensor b) -> Tensor")
_OPS = torch.ops.pgs_supervision
box_separation = _OPS.box_separation.default
box_overlap = _OPS.box_overlap.default
box_separation_grads = _OPS.box_separation_grads.default
box_separation_backward = _OPS.box_separation_backward.default
trajectory_overlap = _OPS.trajectory_overlap.default
top1_modes = _OPS.top1_modes.default
lane_nearest = _OPS.lane_nearest.default
polyline_nearest = _OPS.polyline_nearest.default
lane_slots = _OPS.lane_slots.default
ntps_hinge_sum = _OPS.ntps_hinge_sum.default
poly_separation = _OPS.poly_separation.default
poly_overlap = _OPS.poly_overlap.default
ntps_hinge_sum_backward = _OPS.ntps_hinge_sum_backward.default
_ANY = "CompositeExplicitAutograd"  # every device without its own kernel: the reference


def _kernel(name: str, key: str) -> Any:
    def register(fn: Any) -> Any:
        _LIB.impl(name, fn, key)
        return fn

    return register


def _fake(name: str) -> Any:
    return torch.library.register_fake(f"pgs_supervision::{name}", lib=_LIB)


def _use_kernels() -> bool:
    mode = os.environ.get("PGS_KERNELS", "auto")
    if mode not in _MODES:
        raise ValueError(f"PGS_KERNELS must be one of {_MODES}, got {mode!r}")
    return mode == "auto"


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


def under_autodiff_transform() -> bool:
    """Whether a ``torch.func`` autodiff transform (grad, vjp, jvp, jacrev, ...) is active.

    Custom-op autograd formulas do not run under them, so ``sat.box_separation``
    differentiates the reference there instead (``vmap`` alone keeps the op).
    """
    if torch.compiler.is_compiling():
        return False  # dynamo traces the op itself
    stack = torch._C._functorch.get_interpreter_stack()
    vmap = torch._C._functorch.TransformType.Vmap
    return bool(stack) and any(i.key() != vmap for i in stack)


def _batch(a: Tensor, b: Tensor) -> tuple[int, ...]:
    return tuple(torch.broadcast_shapes(a.shape[:-1], b.shape[:-1]))


# --------------------------------------------------------------------------- box pairs


@_kernel("box_separation", _ANY)
def _(a: Tensor, b: Tensor) -> Tensor:
    """Signed separations of box pairs: (..., 5), (..., 5) -> broadcast(...); same dtype."""
    return _reference.box_separation(a, b)


@_kernel("box_overlap", _ANY)
def _(a: Tensor, b: Tensor) -> Tensor:
    """Overlap masks of box pairs: (..., 5), (..., 5) -> broadcast(...) bool."""
    return _reference.box_overlap(a, b)


@_kernel("box_separation_grads", _ANY)
def _(a: Tensor, b: Tensor, grad: Tensor) -> tuple[Tensor, Tensor]:
    """Per-pair input gradients of ``sum(grad * box_separation(a, b))``: 2 x (*batch, 5).

    Two tensors with their own storage (not halves of one buffer): each becomes ``.grad``
    as it is (autograd steals it), and an allocator can reuse a freed one of the same size
    where one twice as large is a fresh ``mmap`` (page faults) on every call.
    """
    return _reference.box_separation_backward(a, b, grad)


@_kernel("box_separation", "CPU")
def _(a: Tensor, b: Tensor) -> Tensor:
    out = _cpu.box_pairs(a, b, mask=False) if _use_kernels() else None
    return _reference.box_separation(a, b) if out is None else out


@_kernel("box_overlap", "CPU")
def _(a: Tensor, b: Tensor) -> Tensor:
    out = _cpu.box_pairs(a, b, mask=True) if _use_kernels() else None
    return _reference.box_overlap(a, b) if out is None else out


@_kernel("box_separation_grads", "CPU")
def _(a: Tensor, b: Tensor, grad: Tensor) -> tuple[Tensor, Tensor]:
    out = _cpu.box_grad(a, b, grad) if _use_kernels() else None
    return _reference.box_separation_backward(a, b, grad) if out is None else out


def _cuda_pairs(a: Tensor, b: Tensor, *, mask: bool) -> Tensor | None:
    if a.dtype not in (torch.float32, torch.float64) or not _use_kernels():
        return None
    triton = _triton()
    if triton is None:
        return None
    batch = _batch(a, b)
    out: Tensor = triton.box_pairs(a.expand(*batch, 5), b.expand(*batch, 5), mask=mask)
    return out


@_kernel("box_separation", "CUDA")
def _(a: Tensor, b: Tensor) -> Tensor:
    out = _cuda_pairs(a, b, mask=False)
    return _reference.box_separation(a, b) if out is None else out


@_kernel("box_overlap", "CUDA")
def _(a: Tensor, b: Tensor) -> Tensor:
    out = _cuda_pairs(a, b, mask=True)
    return _reference.box_overlap(a, b) if out is None else out


@_kernel("box_separation_grads", "CUDA")
def _(a: Tensor, b: Tensor, grad: Tensor) -> tuple[Tensor, Tensor]:
    triton = _triton() if a.dtype in (torch.float32, torch.float64) and _use_kernels() else None
    if triton is None:
        return _reference.box_separation_backward(a, b, grad)
    batch = _batch(a, b)
    grad_a, grad_b = triton.box_separation_backward(
        a.expand(*batch, 5), b.expand(*batch, 5), grad.expand(batch)
    )
    return grad_a, grad_b


@_fake("box_separation")
def _(a: Tensor, b: Tensor) -> Tensor:
    return a.new_empty(_batch(a, b))


@_fake("box_overlap")
def _(a: Tensor, b: Tensor) -> Tensor:
    return a.new_empty(_batch(a, b), dtype=torch.bool)


@_fake("box_separation_grads")
def _(a: Tensor, b: Tensor, grad: Tensor) -> tuple[Tensor, Tensor]:
    shape = (*_batch(a, b), 5)
    return a.new_empty(shape), a.new_empty(shape)


@_kernel("box_separation_backward", _ANY)
def _(a: Tensor, b: Tensor, grad: Tensor) -> Tensor:
    """The previous release's gradient op: ``box_separation_grads`` stacked, (2, *batch, 5).

    Kept for the compiled graphs that call it from a warm cache (see the schema note).
    """
    return torch.stack(box_separation_grads(a, b, grad))


@_fake("box_separation_backward")
def _(a: Tensor, b: Tensor, grad: Tensor) -> Tensor:
    return a.new_empty((2, *_batch(a, b), 5))


def _setup_context(ctx: Any, inputs: tuple[Tensor, Tensor], output: Tensor) -> None:
    ctx.save_for_backward(*inputs)


def _backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, Tensor | None]:
    a, b = ctx.saved_tensors
    ga, gb = box_separation_grads(a, b, grad)
    need_a, need_b = ctx.needs_input_grad
    grad_a = ga.sum_to_size(a.shape) if need_a else None
    grad_b = gb.sum_to_size(b.shape) if need_b else None
    return grad_a, grad_b


torch.library.register_autograd(
    "pgs_supervision::box_separation", _backward, setup_context=_setup_context, lib=_LIB
)


# --------------------------------------------------------------------------- vmap


def _front(x: Tensor, dim: int | None, lead: int, tail: int) -> Tensor:
    """``x`` with its vmap dim first (size 1 if unbatched) and ``lead`` leading dims after it.

    Broadcasting aligns dims from the right, so the logical leading dims are padded with
    size-1 dims to a common count before the vmapped dim is put in front of them.
    """
    x = x.unsqueeze(0) if dim is None else x.movedim(dim, 0)
    missing = lead - (x.dim() - 1 - tail)
    return x.reshape(x.shape[0], *([1] * missing), *x.shape[1:])


def _pair_vmap(op: Any) -> Any:
    def rule(info: Any, in_dims: tuple[int | None, ...], *args: Tensor) -> tuple[Any, Any]:
        a, b = args[0], args[1]
        la = a.dim() - 1 - (in_dims[0] is not None)
        lb = b.dim() - 1 - (in_dims[1] is not None)
        lead = max(la, lb)
        moved = [_front(a, in_dims[0], lead, 1), _front(b, in_dims[1], lead, 1)]
        if len(args) == 3:  # the backward's grad: logical shape broadcast(a, b)
            moved.append(_front(args[2], in_dims[2], lead, 0))
        out = op(*moved)
        return out, (0, 0) if len(args) == 3 else 0  # the gradients: two (V, ..., 5)

    return rule


for _op in (box_separation, box_overlap, box_separation_grads):
    torch.library.register_vmap(_op.name(), _pair_vmap(_op), lib=_LIB)


# --------------------------------------------------------------------------- NTPS mask


# Operands: ax, ay (T, B, M, A); ex, ey (T, B); a_start (3, B, M, A); e_start (3, B);
# a_size (2, B, A); e_size (2, B) tensors, then min_step (float).


@_kernel("trajectory_overlap", _ANY)
def _(*args: Any) -> Tensor:
    """NTPS step-wise box overlap mask, time-major (see ``_reference.trajectory_overlap``)."""
    return _reference.trajectory_overlap(*args)


@_kernel("trajectory_overlap", "CPU")
def _(*args: Any) -> Tensor:
    *tensors, min_step = args
    out = _cpu.trajectory_overlap(*tensors, min_step=min_step) if _use_kernels() else None
    return _reference.trajectory_overlap(*args) if out is None else out


@_kernel("trajectory_overlap", "CUDA")
def _(*args: Any) -> Tensor:
    *tensors, min_step = args
    triton = _triton() if tensors[0].dtype == torch.float32 and _use_kernels() else None
    if triton is None:
        return _reference.trajectory_overlap(*args)
    out: Tensor = triton.trajectory_overlap(*(t.contiguous() for t in tensors), min_step)
    return out


@_fake("trajectory_overlap")
def _(*args: Any) -> Tensor:
    return args[0].new_empty(args[0].shape, dtype=torch.bool)


def _trajectory_vmap(info: Any, in_dims: tuple[int | None, ...], *args: Any) -> tuple[Tensor, int]:
    """Every operand has the batch at dim 1: fold the vmapped dim into it."""
    size = info.batch_size
    folded = []
    for x, dim in zip(args[:8], in_dims[:8], strict=True):
        x = x.unsqueeze(0).expand(size, *x.shape) if dim is None else x.movedim(dim, 0)
        x = x.movedim(0, 1)  # (lead, V, B, ...)
        folded.append(x.reshape(x.shape[0], size * x.shape[2], *x.shape[3:]))
    out = trajectory_overlap(*folded, args[8])  # (T, V * B, M, A)
    return out.view(out.shape[0], size, -1, *out.shape[2:]), 1


torch.library.register_vmap("pgs_supervision::trajectory_overlap", _trajectory_vmap, lib=_LIB)


# --------------------------------------------------------------------------- NTPS modes


@_kernel("top1_modes", _ANY)
def _(agents: Tensor, scores: Tensor) -> Tensor:
    """Best-scoring mode per agent, time-major: (B, A, K, T, 2), (B, A, K) -> (2, T, B, A)."""
    return _reference.top1_modes(agents, scores)


@_kernel("top1_modes", "CPU")
def _(agents: Tensor, scores: Tensor) -> Tensor:
    out = _cpu.top1_modes(agents, scores) if _use_kernels() else None
    return _reference.top1_modes(agents, scores) if out is None else out


@_fake("top1_modes")
def _(agents: Tensor, scores: Tensor) -> Tensor:
    batch, num_agents, _, steps, _ = agents.shape
    return agents.new_empty((2, steps, batch, num_agents))


def _top1_vmap(info: Any, in_dims: tuple[int | None, ...], agents: Tensor, scores: Tensor) -> Any:
    """Fold the vmapped dim into the batch (dim 0 of both operands)."""
    size = info.batch_size
    moved = [
        x.unsqueeze(0).expand(size, *x.shape) if d is None else x.movedim(d, 0)
        for x, d in ((agents, in_dims[0]), (scores, in_dims[1]))
    ]
    out = top1_modes(*(x.reshape(-1, *x.shape[2:]) for x in moved))  # (2, T, V * B, A)
    return out.view(*out.shape[:2], size, -1, out.shape[-1]), 2


torch.library.register_vmap("pgs_supervision::top1_modes", _top1_vmap, lib=_LIB)


# --------------------------------------------------------------------------- lane filter

_Nearest = tuple[Tensor, Tensor, Tensor, Tensor]


@_kernel("lane_nearest", _ANY)
def _(pts: Tensor, point_mask: Tensor | None, lane_mask: Tensor | None, ego: Tensor) -> _Nearest:
    """Nearest valid point per lane: see ``_reference.lane_nearest``."""
    return _reference.lane_nearest(pts, point_mask, lane_mask, ego)


@_kernel("lane_nearest", "CPU")
def _(pts: Tensor, point_mask: Tensor | None, lane_mask: Tensor | None, ego: Tensor) -> _Nearest:
    out = _cpu.lane_nearest(pts, point_mask, lane_mask, ego) if _use_kernels() else None
    return _reference.lane_nearest(pts, point_mask, lane_mask, ego) if out is None else out


@_fake("lane_nearest")
def _(pts: Tensor, point_mask: Tensor | None, lane_mask: Tensor | None, ego: Tensor) -> _Nearest:
    batch, lanes, points, _ = pts.shape
    return (
        pts.new_empty((batch, lanes, points), dtype=torch.bool),
        pts.new_empty((batch, lanes)),
        pts.new_empty((batch, lanes), dtype=torch.long),
        pts.new_empty((2, batch, lanes)),
    )


_Slots = tuple[Tensor, Tensor, Tensor, Tensor, Tensor]


@_kernel("lane_slots", _ANY)
def _(
    pts: Tensor, point_mask: Tensor | None, lane_mask: Tensor | None,
    candidate: Tensor | None, ego: Tensor, cos_h: Tensor, sin_h: Tensor, half_w: Tensor,
) -> _Slots:  # fmt: skip
    """The lane filter's slots: see ``_reference.lane_slots``."""
    return _reference.lane_slots(pts, point_mask, lane_mask, candidate, ego, cos_h, sin_h, half_w)


@_kernel("lane_slots", "CPU")
def _(*args: Any) -> _Slots:
    out = _cpu.lane_slots(*args) if _use_kernels() else None
    return _reference.lane_slots(*args) if out is None else out


@_fake("lane_slots")
def _(pts: Tensor, *args: Any) -> _Slots:
    batch, _, points, _ = pts.shape
    return (
        pts.new_empty((batch, 3), dtype=torch.long),
        pts.new_empty((batch, 3), dtype=torch.bool),
        pts.new_empty((batch, 3)),
        pts.new_empty((batch, 3, points, 2)),
        pts.new_empty((batch, 3, points), dtype=torch.bool),
    )


# --------------------------------------------------------------------------- lane targets

_Located = tuple[Tensor, Tensor]


@_kernel("polyline_nearest", _ANY)
def _(query: Tensor, poly: Tensor, poly_mask: Tensor, segments: bool) -> _Located:
    """Nearest location on a masked polyline: see ``_reference.polyline_nearest``."""
    return _reference.polyline_nearest(query, poly, poly_mask, segments)


@_kernel("polyline_nearest", "CPU")
def _(query: Tensor, poly: Tensor, poly_mask: Tensor, segments: bool) -> _Located:
    out = _cpu.polyline_nearest(query, poly, poly_mask, segments) if _use_kernels() else None
    return _reference.polyline_nearest(query, poly, poly_mask, segments) if out is None else out


@_fake("polyline_nearest")
def _(query: Tensor, poly: Tensor, poly_mask: Tensor, segments: bool) -> _Located:
    return query.new_empty(query.shape[:2]), query.new_empty(query.shape)


def _polyline_vmap(
    info: Any, in_dims: tuple[int | None, ...], query: Tensor, poly: Tensor,
    poly_mask: Tensor, segments: bool,
) -> tuple[_Located, tuple[int, int]]:  # fmt: skip
    """Fold the vmapped dim into the rows (dim 0 of every operand)."""
    size = info.batch_size
    moved = [
        x.unsqueeze(0).expand(size, *x.shape) if d is None else x.movedim(d, 0)
        for x, d in zip((query, poly, poly_mask), in_dims[:3], strict=True)
    ]
    dist, loc = polyline_nearest(*(x.reshape(-1, *x.shape[2:]) for x in moved), segments)
    return (dist.view(size, -1, dist.shape[-1]), loc.view(size, -1, *loc.shape[-2:])), (0, 0)


torch.library.register_vmap("pgs_supervision::polyline_nearest", _polyline_vmap, lib=_LIB)


# --------------------------------------------------------------------------- NTPS hinge


@_kernel("ntps_hinge_sum", _ANY)
def _(*args: Tensor) -> Tensor:
    """NTPS's hinge sums per sample: see ``_reference.ntps_hinge_sum``."""
    return _reference.ntps_hinge_sum(*args)


@_kernel("ntps_hinge_sum", "CPU")
def _(*args: Tensor) -> Tensor:
    out = _cpu.ntps_hinge(*args) if _use_kernels() else None
    return _reference.ntps_hinge_sum(*args) if out is None else out


@_kernel("ntps_hinge_sum_backward", _ANY)
def _(*args: Tensor) -> list[Tensor]:
    return _reference.ntps_hinge_sum_backward(*args)


@_kernel("ntps_hinge_sum_backward", "CPU")
def _(*args: Tensor) -> list[Tensor]:
    out = _cpu.ntps_hinge_grad(*args) if _use_kernels() else None
    return _reference.ntps_hinge_sum_backward(*args) if out is None else out


@_fake("ntps_hinge_sum")
def _(*args: Tensor) -> Tensor:
    return args[0].new_empty(args[0].shape[1])


@_fake("ntps_hinge_sum_backward")
def _(*args: Tensor) -> list[Tensor]:
    return [args[i].new_empty(args[i].shape) for i in (0, 1, 2, 3, 6)]  # contiguous


def _hinge_setup(ctx: Any, inputs: tuple[Tensor, ...], output: Tensor) -> None:
    ctx.save_for_backward(*inputs)


def _hinge_backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, ...]:
    saved = ctx.saved_tensors
    g_ax, g_ay, g_ex, g_ey, g_w = ntps_hinge_sum_backward(*saved, grad.contiguous())
    need = ctx.needs_input_grad
    grads = (g_ax, g_ay, g_ex, g_ey, None, None, g_w)
    return tuple(g if n and g is not None else None for g, n in zip(grads, need, strict=True))


torch.library.register_autograd(
    "pgs_supervision::ntps_hinge_sum", _hinge_backward, setup_context=_hinge_setup, lib=_LIB
)


# --------------------------------------------------------------------------- trajectory sets

_LIB.define(
    "first_collision(Tensor ego, Tensor agents, Tensor? ego_mask, Tensor? agent_mask) "
    "-> (Tensor, Tensor)"
)
first_collision = _OPS.first_collision.default
#: Box pairs per block of the CUDA path (its (n, A, T) mask block: 16 MB of bool).
_CUDA_BLOCK = 1 << 24


@_kernel("first_collision", _ANY)
def _(
    ego: Tensor, agents: Tensor, ego_mask: Tensor | None, agent_mask: Tensor | None
) -> tuple[Tensor, Tensor]:
    """First collision per candidate: (B, N, T, 5), (B, A, T, 5) -> 2 x (B, N) long."""
    return _reference.first_collision(ego, agents, ego_mask, agent_mask)


@_kernel("first_collision", "CPU")
def _(
    ego: Tensor, agents: Tensor, ego_mask: Tensor | None, agent_mask: Tensor | None
) -> tuple[Tensor, Tensor]:
    out = _cpu.first_collision(ego, agents, ego_mask, agent_mask) if _use_kernels() else None
    return _reference.first_collision(ego, agents, ego_mask, agent_mask) if out is None else out


@_kernel("first_collision", "CUDA")
def _(
    ego: Tensor, agents: Tensor, ego_mask: Tensor | None, agent_mask: Tensor | None
) -> tuple[Tensor, Tensor]:
    """Blocks of candidates through the ``box_overlap`` op (Triton), reduced on the device."""
    return _reference.first_collision(
        ego, agents, ego_mask, agent_mask, overlap=box_overlap, block=_CUDA_BLOCK
    )


@_fake("first_collision")
def _(
    ego: Tensor, agents: Tensor, ego_mask: Tensor | None, agent_mask: Tensor | None
) -> tuple[Tensor, Tensor]:
    shape = ego.shape[:2]
    return ego.new_empty(shape, dtype=torch.long), ego.new_empty(shape, dtype=torch.long)


def _first_collision_vmap(
    info: Any,
    in_dims: tuple[int | None, ...],
    ego: Tensor,
    agents: Tensor,
    ego_mask: Tensor | None,
    agent_mask: Tensor | None,
) -> tuple[tuple[Tensor, Tensor], tuple[int, int]]:
    """Fold the vmapped dim into the batch (dim 0 of every operand)."""
    size = info.batch_size

    def fold(x: Tensor, dim: int | None) -> Tensor:
        x = x.unsqueeze(0).expand(size, *x.shape) if dim is None else x.movedim(dim, 0)
        return x.reshape(size * x.shape[1], *x.shape[2:])

    em = None if ego_mask is None else fold(ego_mask, in_dims[2])
    am = None if agent_mask is None else fold(agent_mask, in_dims[3])
    step, agent = first_collision(fold(ego, in_dims[0]), fold(agents, in_dims[1]), em, am)
    return (step.view(size, -1, step.shape[-1]), agent.view(size, -1, agent.shape[-1])), (0, 0)


torch.library.register_vmap("pgs_supervision::first_collision", _first_collision_vmap, lib=_LIB)


# --------------------------------------------------------------------------- polygons


@_kernel("poly_separation", _ANY)
def _(a: Tensor, b: Tensor) -> Tensor:
    """Signed SAT separations of convex polygons: (..., N, 2), (..., M, 2) -> broadcast(...)."""
    return _reference.poly_pairs(a, b, mask=False)


@_kernel("poly_overlap", _ANY)
def _(a: Tensor, b: Tensor) -> Tensor:
    """Overlap masks of convex polygons: (..., N, 2), (..., M, 2) -> broadcast(...) bool."""
    return _reference.poly_pairs(a, b, mask=True)


@_kernel("poly_separation", "CPU")
def _(a: Tensor, b: Tensor) -> Tensor:
    out = _cpu.poly_pairs(a, b, mask=False) if _use_kernels() else None
    return _reference.poly_pairs(a, b, mask=False) if out is None else out


@_kernel("poly_overlap", "CPU")
def _(a: Tensor, b: Tensor) -> Tensor:
    out = _cpu.poly_pairs(a, b, mask=True) if _use_kernels() else None
    return _reference.poly_pairs(a, b, mask=True) if out is None else out


@_fake("poly_separation")
def _(a: Tensor, b: Tensor) -> Tensor:
    return a.new_empty(torch.broadcast_shapes(a.shape[:-2], b.shape[:-2]))


@_fake("poly_overlap")
def _(a: Tensor, b: Tensor) -> Tensor:
    return a.new_empty(torch.broadcast_shapes(a.shape[:-2], b.shape[:-2]), dtype=torch.bool)


def _poly_vmap(op: Any) -> Any:
    def rule(info: Any, in_dims: tuple[int | None, ...], a: Tensor, b: Tensor) -> Any:
        lead = max(a.dim() - 2 - (in_dims[0] is not None), b.dim() - 2 - (in_dims[1] is not None))
        return op(_front(a, in_dims[0], lead, 2), _front(b, in_dims[1], lead, 2)), 0

    return rule


for _op in (poly_separation, poly_overlap):
    torch.library.register_vmap(_op.name(), _poly_vmap(_op), lib=_LIB)
