"""The CPU kernels: a C library built when the package was installed, called with ctypes.

``_cpu_kernels.c`` is compiled by ``setup.py`` into ``_cpu_kernels<EXT_SUFFIX>`` inside the
package (plain C, so it does not depend on torch's C++ ABI). This module only *loads* it
from the package directory: nothing is compiled, written or cached at run time. If the
build was skipped at install time (no C compiler), :func:`library` returns ``None``, a
warning is emitted once, and the ops of :mod:`pgs_supervision._ops` run the eager
reference instead.

Threads: a call uses up to ``torch.get_num_threads()`` threads, one per
``_PAIRS_PER_THREAD`` outputs; the kernel starts and joins them within the call.
"""

from __future__ import annotations

import ctypes
import importlib.machinery
import warnings
from pathlib import Path

import torch
from torch import Tensor

#: The calling convention this module speaks (``PGS_ABI_VERSION`` of the C source).
_ABI_VERSION = 5
#: Outputs per thread below which a call stays on one thread (a thread start costs
#: ~20-50 us; 2**15 box pairs take ~80 us).
_PAIRS_PER_THREAD = 1 << 15
_MAX_DIMS = 8  # MAX_DIMS of the C source

_Grid = tuple[tuple[int, ...], tuple[int, ...], tuple[int, ...], tuple[int, ...]]
_P = ctypes.c_void_p
_I32, _I64 = ctypes.c_int32, ctypes.c_int64
_SIGNATURES = {
    "pgs_abi_version": (ctypes.c_int, []),
    "pgs_cpu_dispatch": (ctypes.c_int, []),
    "pgs_box_pairs": (ctypes.c_int, [_P, _P, _P, _I32, _P, _P, _P, _I32, _I32]),
    "pgs_box_grad": (ctypes.c_int, [_P, _P, _P, _P, _P, _I32, _P, _P, _P, _P, _I32]),
    "pgs_trajectory_overlap": (
        ctypes.c_int,
        [_P] * 9 + [_I64] * 4 + [ctypes.c_float, _I32],
    ),
    "pgs_top1_modes": (ctypes.c_int, [_P, _P, _P, _I64, _I64, _I64, _I64, _I32]),
    "pgs_lane_nearest": (ctypes.c_int, [_P] * 8 + [_I64] * 3 + [_I32]),
    "pgs_ntps_hinge": (ctypes.c_int, [_P] * 8 + [_I64] * 4 + [_I32]),
    "pgs_ntps_hinge_grad": (ctypes.c_int, [_P] * 13 + [_I64] * 4 + [_I32]),
}


class _State:
    loaded = False
    library: ctypes.CDLL | None = None
    reason = ""
    warned = False


def _find() -> Path | None:
    here = Path(__file__).resolve().parent
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        path = here / f"_cpu_kernels{suffix}"
        if path.is_file():
            return path
    return None


def _load() -> ctypes.CDLL:
    path = _find()
    if path is None:
        raise OSError("the package was installed without its C kernels (no C compiler then?)")
    lib = ctypes.CDLL(str(path))
    for name, (restype, argtypes) in _SIGNATURES.items():
        fn = getattr(lib, name)  # AttributeError: not our library
        fn.restype, fn.argtypes = restype, argtypes
    version = lib.pgs_abi_version()
    if version != _ABI_VERSION:
        raise OSError(
            f"{path.name} speaks ABI {version}, this module {_ABI_VERSION}: a stale build; "
            "reinstall the package"
        )
    return lib


def available() -> bool:
    """Whether the C kernels load (no warning)."""
    if not _State.loaded:
        _State.loaded = True
        try:
            _State.library = _load()
        except (OSError, AttributeError) as err:
            _State.reason = str(err)
    return _State.library is not None


def library() -> ctypes.CDLL | None:
    """The loaded C kernels, or ``None`` (with one warning per process) if unavailable."""
    if not available() and not _State.warned:
        _State.warned = True
        warnings.warn(
            f"pgs_supervision: the CPU kernels are not available ({_State.reason}); the eager "
            "reference runs instead (same results, slower). Reinstall the package where a C "
            "compiler is present to build them.",
            RuntimeWarning,
            stacklevel=4,
        )
    return _State.library


def _threads(n: int) -> int:
    return max(1, min(torch.get_num_threads(), n // _PAIRS_PER_THREAD))


def _grid(shape: tuple[int, ...], *strides: tuple[int, ...]) -> tuple[tuple[int, ...], ...]:
    """The grid with the fewest dims: size-1 dims dropped, neighbours merged.

    Two neighbouring dims merge where every operand steps through them as through one dim
    (``stride[d] == stride[d + 1] * shape[d + 1]``), so a contiguous batch is one dim and
    broadcasting keeps only the dims where a stride changes. Returns ``(shape, *strides)``.
    """
    dims: list[tuple[int, ...]] = []
    for n, *ss in zip(shape, *strides, strict=True):
        if n == 1:
            continue
        if dims and all(m == s * n for m, s in zip(dims[-1][1:], ss, strict=True)):
            dims[-1] = (dims[-1][0] * n, *ss)
            continue
        dims.append((n, *ss))
    if not dims:
        dims.append((1,) + (0,) * len(strides))
    return tuple(zip(*dims, strict=True))


def _arrays(grid: tuple[tuple[int, ...], ...]) -> list[ctypes.Array[ctypes.c_int64]]:
    return [(ctypes.c_int64 * len(v))(*v) for v in grid]


def _operands(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor, tuple[int, ...]] | None:
    """Broadcast views of float32 CPU boxes with a unit field stride, or ``None``."""
    if a.dtype != torch.float32 or b.dtype != torch.float32:
        return None
    if a.device.type != "cpu" or b.device.type != "cpu":
        return None  # the kernels take raw host pointers
    batch = tuple(torch.broadcast_shapes(a.shape[:-1], b.shape[:-1]))
    # A strided field dim is copied before broadcasting, so a copy never grows to the batch.
    a = a if a.stride(-1) == 1 else a.contiguous()
    b = b if b.stride(-1) == 1 else b.contiguous()
    return a.expand(*batch, 5), b.expand(*batch, 5), batch


def box_pairs(a: Tensor, b: Tensor, *, mask: bool) -> Tensor | None:
    """Separations (float32) or overlap masks (bool) of float32 CPU boxes.

    Returns ``None`` where the kernels do not apply (another dtype or device, more than
    eight strided dims after merging) or are not installed.

    Shape:
        a: (..., 5), b: (..., 5) -> broadcast(...).
    """
    ops = _operands(a, b)
    if ops is None:
        return None
    a, b, batch = ops
    grid = _grid(batch, a.stride()[:-1], b.stride()[:-1])
    if len(grid[0]) > _MAX_DIMS:
        return None
    lib = library()
    if lib is None:
        return None
    out = torch.empty(batch, dtype=torch.bool if mask else torch.float32)
    n = out.numel()
    if n:
        shape, sa, sb = _arrays(grid)  # alive through the call
        rc = lib.pgs_box_pairs(
            a.data_ptr(), b.data_ptr(), out.data_ptr(), len(grid[0]), shape, sa, sb,
            int(mask), _threads(n),
        )  # fmt: skip
        if rc != 0:
            raise RuntimeError(f"pgs_box_pairs failed on the grid {grid}")
    return out


def box_grad(a: Tensor, b: Tensor, grad: Tensor) -> Tensor | None:
    """Per-pair gradients of ``sum(grad * separation)``: (2, *broadcast(...), 5), or ``None``."""
    ops = _operands(a, b)
    if ops is None or grad.dtype != torch.float32 or grad.device.type != "cpu":
        return None
    a, b, batch = ops
    g = grad.expand(batch)
    grid = _grid(batch, a.stride()[:-1], b.stride()[:-1], g.stride())
    if len(grid[0]) > _MAX_DIMS:
        return None
    lib = library()
    if lib is None:
        return None
    out = torch.empty((2, *batch, 5), dtype=torch.float32)
    grad_a, grad_b = out[0], out[1]
    n = g.numel()
    if n:
        shape, sa, sb, sg = _arrays(grid)
        rc = lib.pgs_box_grad(
            a.data_ptr(), b.data_ptr(), g.data_ptr(), grad_a.data_ptr(), grad_b.data_ptr(),
            len(grid[0]), shape, sa, sb, sg, _threads(n),
        )  # fmt: skip
        if rc != 0:
            raise RuntimeError(f"pgs_box_grad failed on the grid {grid}")
    return out


def trajectory_overlap(*args: Tensor, min_step: float) -> Tensor | None:
    """``_reference.trajectory_overlap`` (same arguments, float32 on CPU) in one C pass.

    Returns ``None`` where the kernel does not apply (another dtype or device) or is not
    installed. The shapes are checked by the caller (``_ops``).

    Shape:
        ax, ay: (T, B, M, A); ex, ey: (T, B); a_start: (3, B, M, A); e_start: (3, B);
        a_size: (2, B, A); e_size: (2, B) -> (T, B, M, A) bool.
    """
    if any(t.dtype != torch.float32 or t.device.type != "cpu" for t in args):
        return None
    lib = library()
    if lib is None:
        return None
    dense = [t.contiguous() for t in args]
    out = torch.empty(args[0].shape, dtype=torch.bool)
    n = out.numel()
    if n:
        lib.pgs_trajectory_overlap(
            *(t.data_ptr() for t in dense), out.data_ptr(), *args[0].shape, min_step,
            _threads(n),
        )  # fmt: skip
    return out


def top1_modes(agents: Tensor, scores: Tensor) -> Tensor | None:
    """``_reference.top1_modes`` (float32 on CPU) in one C pass, or ``None``.

    Shape:
        agents: (B, A, K, T, 2), scores: (B, A, K) -> (2, T, B, A).
    """
    if any(t.dtype != torch.float32 or t.device.type != "cpu" for t in (agents, scores)):
        return None
    batch, num_agents, modes, steps, _ = agents.shape
    if modes == 0:
        return None
    lib = library()
    if lib is None:
        return None
    agents, scores = agents.contiguous(), scores.contiguous()
    out = torch.empty((2, steps, batch, num_agents), dtype=torch.float32)
    rows = batch * num_agents
    if rows and steps:
        lib.pgs_top1_modes(
            agents.data_ptr(), scores.data_ptr(), out.data_ptr(), batch, num_agents, modes,
            steps, _threads(rows * modes * steps),
        )  # fmt: skip
    return out


def lane_nearest(
    pts: Tensor, point_mask: Tensor | None, lane_mask: Tensor | None, ego: Tensor
) -> tuple[Tensor, Tensor, Tensor, Tensor] | None:
    """``_reference.lane_nearest`` (float32 on CPU) in one C pass, or ``None``.

    Shape:
        pts: (B, L, P, 2), point_mask: (B, L, P), lane_mask: (B, L), ego: (B, 2)
        -> valid (B, L, P) bool, d2 (B, L), arg (B, L) long, near (2, B, L).
    """
    if any(t.dtype != torch.float32 or t.device.type != "cpu" for t in (pts, ego)):
        return None
    lib = library()
    if lib is None:
        return None
    batch, lanes, points, _ = pts.shape
    pts, ego = pts.contiguous(), ego.contiguous()
    pm = None if point_mask is None else point_mask.contiguous()
    lm = None if lane_mask is None else lane_mask.contiguous()
    valid = torch.empty((batch, lanes, points), dtype=torch.bool)
    d2 = torch.empty((batch, lanes), dtype=torch.float32)
    arg = torch.empty((batch, lanes), dtype=torch.int64)
    near = torch.empty((2, batch, lanes), dtype=torch.float32)
    if batch * lanes:
        lib.pgs_lane_nearest(
            pts.data_ptr(), None if pm is None else pm.data_ptr(),
            None if lm is None else lm.data_ptr(), ego.data_ptr(), valid.data_ptr(),
            d2.data_ptr(), arg.data_ptr(), near.data_ptr(), batch, lanes, points,
            _threads(batch * lanes * points),
        )  # fmt: skip
    return valid, d2, arg, near


def _hinge_operands(*args: Tensor) -> list[Tensor] | None:
    """The NTPS hinge's operands, contiguous, if all are float32 on CPU (the mask bool)."""
    floats = [t for i, t in enumerate(args) if i != 4]  # 4: the overlap mask
    if any(t.dtype != torch.float32 or t.device.type != "cpu" for t in floats):
        return None
    if args[4].dtype != torch.bool or library() is None:
        return None
    return [t.contiguous() for t in args]


def ntps_hinge(*args: Tensor) -> Tensor | None:
    """``_reference.ntps_hinge_sum`` (same arguments, float32 on CPU) in one C pass."""
    dense = _hinge_operands(*args)
    lib = library()
    if dense is None or lib is None:
        return None
    steps, batch, modes, agents = dense[0].shape
    out = torch.empty(batch, dtype=torch.float32)
    lib.pgs_ntps_hinge(
        *(t.data_ptr() for t in dense), out.data_ptr(), steps, batch, modes, agents,
        _threads(dense[0].numel()),
    )  # fmt: skip
    return out


def ntps_hinge_grad(*args: Tensor) -> list[Tensor] | None:
    """``_reference.ntps_hinge_sum_backward`` (same arguments, float32 on CPU) in one pass."""
    dense = _hinge_operands(*args)
    lib = library()
    if dense is None or lib is None:
        return None
    steps, batch, modes, agents = dense[0].shape
    grads = [
        torch.empty_like(dense[0]),
        torch.empty_like(dense[1]),
        torch.empty_like(dense[2]),
        torch.empty_like(dense[3]),
        torch.empty_like(dense[6]),
    ]
    lib.pgs_ntps_hinge_grad(
        *(t.data_ptr() for t in dense), *(g.data_ptr() for g in grads), steps, batch, modes,
        agents, _threads(dense[0].numel()),
    )  # fmt: skip
    return grads
