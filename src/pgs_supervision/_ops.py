"""The kernel layer: torch ops with one fast kernel per device and the eager reference.

Registered with ``torch.library`` (namespace ``pgs_supervision``), each with a fake (meta)
implementation, so ``torch.compile(fullgraph=True)``, ``torch.export``, FakeTensor and
``vmap`` see the op and keep its fast kernel instead of tracing the reference:

=====================================  ====================  =========================
op                                     CPU (float32)         CUDA (float32, float64)
=====================================  ====================  =========================
``box_separation(a, b)``               C (``_cpu``)          Triton (``_triton``)
``box_separation_backward(a, b, g)``   C                     Triton
``box_overlap(a, b)``                  C                     Triton
``trajectory_overlap(..., min_step)``  C                     Triton
=====================================  ====================  =========================

Every other device and dtype (float64 on CPU, MPS, CUDA without Triton) runs the chunked
eager reference (``_reference``), which is also the tests' oracle. ``box_separation`` has
a registered autograd formula (its backward is the ``box_separation_backward`` op; the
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


def _batch(a: Tensor, b: Tensor) -> tuple[int, ...]:
    return tuple(torch.broadcast_shapes(a.shape[:-1], b.shape[:-1]))


# --------------------------------------------------------------------------- box pairs


@torch.library.custom_op("pgs_supervision::box_separation", mutates_args=())
def box_separation(a: Tensor, b: Tensor) -> Tensor:
    """Signed separations of box pairs: (..., 5), (..., 5) -> broadcast(...); same dtype."""
    return _reference.box_separation(a, b)


@torch.library.custom_op("pgs_supervision::box_overlap", mutates_args=())
def box_overlap(a: Tensor, b: Tensor) -> Tensor:
    """Overlap masks of box pairs: (..., 5), (..., 5) -> broadcast(...) bool."""
    return _reference.box_overlap(a, b)


@torch.library.custom_op("pgs_supervision::box_separation_backward", mutates_args=())
def box_separation_backward(a: Tensor, b: Tensor, grad: Tensor) -> tuple[Tensor, Tensor]:
    """Per-pair input gradients of ``sum(grad * box_separation(a, b))``: 2 x (*batch, 5)."""
    return _reference.box_separation_backward(a, b, grad)


@box_separation.register_kernel("cpu")
def _(a: Tensor, b: Tensor) -> Tensor:
    out = _cpu.box_pairs(a, b, mask=False) if _use_kernels() else None
    return _reference.box_separation(a, b) if out is None else out


@box_overlap.register_kernel("cpu")
def _(a: Tensor, b: Tensor) -> Tensor:
    out = _cpu.box_pairs(a, b, mask=True) if _use_kernels() else None
    return _reference.box_overlap(a, b) if out is None else out


@box_separation_backward.register_kernel("cpu")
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


@box_separation.register_kernel("cuda")
def _(a: Tensor, b: Tensor) -> Tensor:
    out = _cuda_pairs(a, b, mask=False)
    return _reference.box_separation(a, b) if out is None else out


@box_overlap.register_kernel("cuda")
def _(a: Tensor, b: Tensor) -> Tensor:
    out = _cuda_pairs(a, b, mask=True)
    return _reference.box_overlap(a, b) if out is None else out


@box_separation_backward.register_kernel("cuda")
def _(a: Tensor, b: Tensor, grad: Tensor) -> tuple[Tensor, Tensor]:
    triton = _triton() if a.dtype in (torch.float32, torch.float64) and _use_kernels() else None
    if triton is None:
        return _reference.box_separation_backward(a, b, grad)
    batch = _batch(a, b)
    ga, gb = triton.box_separation_backward(
        a.expand(*batch, 5), b.expand(*batch, 5), grad.expand(batch)
    )
    return ga, gb


@box_separation.register_fake
def _(a: Tensor, b: Tensor) -> Tensor:
    return a.new_empty(_batch(a, b))


@box_overlap.register_fake
def _(a: Tensor, b: Tensor) -> Tensor:
    return a.new_empty(_batch(a, b), dtype=torch.bool)


@box_separation_backward.register_fake
def _(a: Tensor, b: Tensor, grad: Tensor) -> tuple[Tensor, Tensor]:
    batch = _batch(a, b)
    return a.new_empty((*batch, 5)), a.new_empty((*batch, 5))


def _setup_context(ctx: Any, inputs: tuple[Tensor, Tensor], output: Tensor) -> None:
    ctx.save_for_backward(*inputs)


def _backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, Tensor | None]:
    a, b = ctx.saved_tensors
    ga, gb = box_separation_backward(a, b, grad)
    need_a, need_b = ctx.needs_input_grad
    return (ga.sum_to_size(a.shape) if need_a else None, gb.sum_to_size(b.shape) if need_b else None)


box_separation.register_autograd(_backward, setup_context=_setup_context)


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
        return out, (0, 0) if isinstance(out, tuple) else 0

    return rule


for _op in (box_separation, box_overlap, box_separation_backward):
    torch.library.register_vmap(_op, _pair_vmap(_op))


# --------------------------------------------------------------------------- NTPS mask


@torch.library.custom_op("pgs_supervision::trajectory_overlap", mutates_args=())
def trajectory_overlap(
    ax: Tensor,
    ay: Tensor,
    ex: Tensor,
    ey: Tensor,
    a_start: Tensor,
    e_start: Tensor,
    a_size: Tensor,
    e_size: Tensor,
    min_step: float,
) -> Tensor:
    """NTPS step-wise box overlap mask, time-major (see ``_reference.trajectory_overlap``)."""
    return _reference.trajectory_overlap(
        ax, ay, ex, ey, a_start, e_start, a_size, e_size, min_step
    )


@trajectory_overlap.register_kernel("cpu")
def _(
    ax: Tensor,
    ay: Tensor,
    ex: Tensor,
    ey: Tensor,
    a_start: Tensor,
    e_start: Tensor,
    a_size: Tensor,
    e_size: Tensor,
    min_step: float,
) -> Tensor:
    args = (ax, ay, ex, ey, a_start, e_start, a_size, e_size)
    out = _cpu.trajectory_overlap(*args, min_step=min_step) if _use_kernels() else None
    return _reference.trajectory_overlap(*args, min_step) if out is None else out


@trajectory_overlap.register_kernel("cuda")
def _(
    ax: Tensor,
    ay: Tensor,
    ex: Tensor,
    ey: Tensor,
    a_start: Tensor,
    e_start: Tensor,
    a_size: Tensor,
    e_size: Tensor,
    min_step: float,
) -> Tensor:
    args = (ax, ay, ex, ey, a_start, e_start, a_size, e_size)
    triton = _triton() if ax.dtype == torch.float32 and _use_kernels() else None
    if triton is None:
        return _reference.trajectory_overlap(*args, min_step)
    out: Tensor = triton.trajectory_overlap(*(t.contiguous() for t in args), min_step)
    return out


@trajectory_overlap.register_fake
def _(
    ax: Tensor,
    ay: Tensor,
    ex: Tensor,
    ey: Tensor,
    a_start: Tensor,
    e_start: Tensor,
    a_size: Tensor,
    e_size: Tensor,
    min_step: float,
) -> Tensor:
    return ax.new_empty(ax.shape, dtype=torch.bool)


def _trajectory_vmap(
    info: Any, in_dims: tuple[int | None, ...], *args: Any
) -> tuple[Tensor, int]:
    """Every operand has the batch at dim 1: fold the vmapped dim into it."""
    size = info.batch_size
    folded = []
    for x, dim in zip(args[:8], in_dims[:8], strict=True):
        x = x.unsqueeze(0).expand(size, *x.shape) if dim is None else x.movedim(dim, 0)
        x = x.movedim(0, 1)  # (lead, V, B, ...)
        folded.append(x.reshape(x.shape[0], size * x.shape[2], *x.shape[3:]))
    out = trajectory_overlap(*folded, args[8])  # (T, V * B, M, A)
    return out.view(out.shape[0], size, -1, *out.shape[2:]), 1


torch.library.register_vmap(trajectory_overlap, _trajectory_vmap)
