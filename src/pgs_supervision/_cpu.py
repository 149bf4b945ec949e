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
import math
import struct
import sys
import warnings
from pathlib import Path

import torch
from torch import Tensor

from . import _reference
from ._validation import broadcast_shapes

#: The calling convention this module speaks (``PGS_ABI_VERSION`` of the C source).
_ABI_VERSION = 8
#: Outputs per thread below which a call stays on one thread (a thread start costs
#: ~20-50 us; 2**15 box pairs take ~80 us).
_PAIRS_PER_THREAD = 1 << 15
_MAX_DIMS = 8  # MAX_DIMS of the C source
#: Candidate-agent-step pairs of ``first_collision`` that cost about one box pair of
#: ``box_pairs`` (most are rejected by a bounding-circle test), for the thread count.
_SCORE_PAIRS_PER_PAIR = 4

_Grid = tuple[tuple[int, ...], tuple[int, ...], tuple[int, ...], tuple[int, ...]]
_P = ctypes.c_void_p
_I32, _I64 = ctypes.c_int32, ctypes.c_int64
_SIGNATURES = {
    "pgs_abi_version": (ctypes.c_int, []),
    "pgs_cpu_dispatch": (ctypes.c_int, []),
    "pgs_cpu_variant": (ctypes.c_char_p, []),
    "pgs_box_pairs": (ctypes.c_int, [_P, _P, _P, _I32, _P, _P, _P, _I32, _I32]),
    "pgs_box_grad": (ctypes.c_int, [_P, _P, _P, _P, _P, _I32, _P, _P, _P, _P, _I32]),
    "pgs_trajectory_overlap": (
        ctypes.c_int,
        [_P] * 9 + [_I64] * 4 + [ctypes.c_float, _I32],
    ),
    "pgs_top1_modes": (ctypes.c_int, [_P, _P, _P, _I64, _I64, _I64, _I64, _I32]),
    "pgs_lane_nearest": (ctypes.c_int, [_P] * 8 + [_I64] * 3 + [_I32]),
    "pgs_lane_slots": (ctypes.c_int, [_P] * 13 + [_I64] * 3 + [_I32]),
    "pgs_polyline_nearest": (ctypes.c_int, [_P] * 5 + [_I64] * 3 + [_I32, _I32]),
    "pgs_ntps_hinge": (ctypes.c_int, [_P] * 8 + [_I64] * 4 + [_I32]),
    "pgs_ntps_hinge_grad": (ctypes.c_int, [_P] * 13 + [_I64] * 4 + [_I32]),
    "pgs_poly_pairs": (ctypes.c_int, [_P, _P, _P, _I64, _I64, _I32, _P, _P, _P, _I32, _I32]),
    "pgs_first_collision": (ctypes.c_int, [_P] * 6 + [_I64] * 8 + [_I32]),
    "pgs_box_outer": (ctypes.c_int, [_P] * 3 + [_I64] * 10 + [_I32]),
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


#: ELF header fields: (offset, struct format) of e_phoff/e_shoff and of e_phentsize..e_shnum,
#: and the (struct format) of a program header's p_type, p_offset and p_filesz, per class.
_ELF = {
    1: ((28, "II"), (42, "HHHH"), "II8xI"),  # ELFCLASS32: 52-byte header
    2: ((32, "QQ"), (54, "HHHH"), "I4xQ16xQ"),  # ELFCLASS64
}
_PT_LOAD = 1


def _verify(path: Path) -> None:
    """Raise OSError unless ``path`` is a whole ELF file (checked before ``dlopen`` maps it).

    A truncated library (an interrupted copy or install) maps without an error and kills
    the process with SIGBUS when a page past its end is touched. From the header alone: the
    program headers, every loadable segment and the section header table (written last,
    at the end of the file) must lie within the file. Non-ELF files are refused on Linux;
    elsewhere (Mach-O) they are left to the loader.
    """
    size = path.stat().st_size
    with path.open("rb") as f:
        head = f.read(64)
        if head[:4] != b"\x7fELF":
            if sys.platform.startswith("linux"):
                raise OSError(f"{path.name} is not an ELF shared library ({size} bytes)")
            return
        layout = _ELF.get(head[4])
        if layout is None or len(head) < 52 + 12 * (head[4] == 2) or head[5] not in (1, 2):
            raise OSError(f"{path.name} has a malformed ELF header ({size} bytes)")
        order = "<" if head[5] == 1 else ">"
        (offsets_at, offsets), (sizes_at, sizes), segment = layout
        phoff, shoff = struct.unpack_from(order + offsets, head, offsets_at)
        phentsize, phnum, shentsize, shnum = struct.unpack_from(order + sizes, head, sizes_at)
        ends = {"the section header table": shoff + shentsize * shnum}
        ends["the program headers"] = phoff + phentsize * phnum
        if ends["the program headers"] <= size:
            f.seek(phoff)
            table = f.read(phentsize * phnum)
            for i in range(phnum):
                kind, offset, filesz = struct.unpack_from(order + segment, table, i * phentsize)
                if kind == _PT_LOAD:
                    ends[f"loadable segment {i}"] = offset + filesz
    for what, end in ends.items():
        if end > size:
            raise OSError(
                f"{path.name} is truncated: {what} ends at byte {end}, the file has {size}; "
                "reinstall the package"
            )


def _load() -> ctypes.CDLL:
    path = _find()
    if path is None:
        raise OSError("the package was installed without its C kernels (no C compiler then?)")
    _verify(path)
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
    if a.shape == b.shape and a.is_contiguous() and b.is_contiguous():
        return a, b, tuple(a.shape[:-1])  # nothing to broadcast or copy
    batch = tuple(broadcast_shapes(a.shape[:-1], b.shape[:-1]))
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
    if mask:  # trajectory sets: a[:, None] against b[None] (see box_outer)
        outer = _outer_grid(grid)
        if outer is not None:
            return box_outer(a, b, batch, outer)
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


def box_grad(a: Tensor, b: Tensor, grad: Tensor) -> tuple[Tensor, Tensor] | None:
    """Per-pair gradients of ``sum(grad * separation)``: 2 x (*broadcast(...), 5), or ``None``.

    Two tensors with their own storage (see ``_ops``' ``box_separation_backward``).
    """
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
    grad_a = torch.empty((*batch, 5), dtype=torch.float32)
    grad_b = torch.empty((*batch, 5), dtype=torch.float32)
    n = g.numel()
    if n:
        shape, sa, sb, sg = _arrays(grid)
        rc = lib.pgs_box_grad(
            a.data_ptr(), b.data_ptr(), g.data_ptr(), grad_a.data_ptr(), grad_b.data_ptr(),
            len(grid[0]), shape, sa, sb, sg, _threads(n),
        )  # fmt: skip
        if rc != 0:
            raise RuntimeError(f"pgs_box_grad failed on the grid {grid}")
    return grad_a, grad_b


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


def lane_slots(
    pts: Tensor,
    point_mask: Tensor | None,
    lane_mask: Tensor | None,
    candidate: Tensor | None,
    ego: Tensor,
    cos_h: Tensor,
    sin_h: Tensor,
    half_w: Tensor,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor] | None:
    """``_reference.lane_slots`` (float32 on CPU) in one C pass, or ``None``.

    Shape:
        pts: (B, L, P, 2), point_mask: (B, L, P), lane_mask / candidate: (B, L), ego:
        (B, 2), cos_h / sin_h / half_w: (B,) -> index, valid, d2 (B, 3), points
        (B, 3, P, 2), point_mask (B, 3, P).
    """
    floats = (pts, ego, cos_h, sin_h, half_w)
    if any(t.dtype != torch.float32 or t.device.type != "cpu" for t in floats):
        return None
    lib = library()
    if lib is None:
        return None
    batch, _, points, _ = pts.shape
    pts, ego, cos_h, sin_h, half_w = (t.contiguous() for t in floats)
    masks = [None if m is None else m.contiguous() for m in (point_mask, lane_mask, candidate)]
    index = torch.empty((batch, 3), dtype=torch.int64)
    valid = torch.empty((batch, 3), dtype=torch.bool)
    d2 = torch.empty((batch, 3), dtype=torch.float32)
    slot_pts = torch.empty((batch, 3, points, 2), dtype=torch.float32)
    slot_pmask = torch.empty((batch, 3, points), dtype=torch.bool)
    if batch:
        lib.pgs_lane_slots(
            pts.data_ptr(), *(None if m is None else m.data_ptr() for m in masks),
            ego.data_ptr(), cos_h.data_ptr(), sin_h.data_ptr(), half_w.data_ptr(),
            index.data_ptr(), valid.data_ptr(), d2.data_ptr(), slot_pts.data_ptr(),
            slot_pmask.data_ptr(), *pts.shape[:3], _threads(pts.numel() // 2),
        )  # fmt: skip
    return index, valid, d2, slot_pts, slot_pmask


def polyline_nearest(
    query: Tensor, poly: Tensor, poly_mask: Tensor, segments: bool
) -> tuple[Tensor, Tensor] | None:
    """``_reference.polyline_nearest`` (float32 on CPU) in one C pass, or ``None``.

    Shape:
        query: (N, Q, 2), poly: (N, P, 2), poly_mask: (N, P) bool -> (N, Q), (N, Q, 2).
    """
    if any(t.dtype != torch.float32 or t.device.type != "cpu" for t in (query, poly)):
        return None
    lib = library()
    if lib is None:
        return None
    rows, queries, _ = query.shape
    points = poly.shape[1]
    query, poly, mask = query.contiguous(), poly.contiguous(), poly_mask.contiguous()
    dist2 = torch.empty((rows, queries), dtype=torch.float32)
    loc = torch.empty((rows, queries, 2), dtype=torch.float32)
    if rows * queries:
        lib.pgs_polyline_nearest(
            query.data_ptr(), poly.data_ptr(), mask.data_ptr(), dist2.data_ptr(),
            loc.data_ptr(), rows, queries, points, int(segments),
            _threads(rows * queries * max(points, 1) * 2),
        )  # fmt: skip
    return dist2, loc


def _hinge_operands(*args: Tensor) -> tuple[ctypes.CDLL, list[Tensor]] | None:
    """The library and the NTPS hinge's operands, contiguous, if all are float32 on CPU."""
    floats = [t for i, t in enumerate(args) if i != 4]  # 4: the overlap mask
    if any(t.dtype != torch.float32 or t.device.type != "cpu" for t in floats):
        return None
    lib = library() if args[4].dtype == torch.bool else None
    return None if lib is None else (lib, [t.contiguous() for t in args])


def ntps_hinge(*args: Tensor) -> Tensor | None:
    """``_reference.ntps_hinge_sum`` (same arguments, float32 on CPU) in one C pass."""
    ops = _hinge_operands(*args)
    if ops is None:
        return None
    lib, dense = ops
    steps, batch, modes, agents = dense[0].shape
    out = torch.empty(batch, dtype=torch.float32)
    lib.pgs_ntps_hinge(
        *(t.data_ptr() for t in dense), out.data_ptr(), steps, batch, modes, agents,
        _threads(dense[0].numel()),
    )  # fmt: skip
    return out


def ntps_hinge_grad(*args: Tensor) -> list[Tensor] | None:
    """``_reference.ntps_hinge_sum_backward`` (same arguments, float32 on CPU) in one pass."""
    ops = _hinge_operands(*args)
    if ops is None:
        return None
    lib, dense = ops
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


def _batched(x: Tensor, inner: int) -> tuple[Tensor, int]:
    """``x`` with its last ``inner`` dims contiguous, and its dim-0 stride (0: one block)."""
    if x.shape[0] > 1 and x.stride(0) == 0 and x[0].is_contiguous():
        return x, 0
    if x.shape[0] == 1 and x[0].is_contiguous():
        return x, 0
    x = x.contiguous()
    return x, math.prod(x.shape[1:])


def first_collision(
    ego: Tensor, agents: Tensor, ego_mask: Tensor | None, agent_mask: Tensor | None
) -> tuple[Tensor, Tensor] | None:
    """``_reference.first_collision`` (float32 boxes on CPU) in one C pass, or ``None``.

    Per-box quantities (axes, bounding radii) are computed once per box; a bounding-circle
    test (with a relative safety margin) skips the steps where no agent can touch the
    candidate, and the separating-axis test of the other steps is that of
    :func:`box_pairs`, operand for operand, so the answers are those of ``box_overlap``.

    Shape:
        ego: (B, N, T, 5), agents: (B, A, T, 5), ego_mask: (B, N, T) bool or ``None``,
        agent_mask: (B, A, T) bool or ``None`` -> step, agent: (B, N) long.
    """
    tensors = [t for t in (ego, agents, ego_mask, agent_mask) if t is not None]
    if any(t.device.type != "cpu" for t in tensors):
        return None
    if ego.dtype != torch.float32 or agents.dtype != torch.float32:
        return None
    lib = library()
    if lib is None:
        return None
    batch, num, steps, _ = ego.shape
    num_agents = agents.shape[1]
    step = torch.empty((batch, num), dtype=torch.long)
    agent = torch.empty((batch, num), dtype=torch.long)
    ego, ego_bs = _batched(ego, 3)
    agents, agents_bs = _batched(agents, 3)
    em, em_bs = _batched(ego_mask, 2) if ego_mask is not None else (None, 0)
    am, am_bs = _batched(agent_mask, 2) if agent_mask is not None else (None, 0)
    pairs = batch * num * num_agents * steps
    rc = lib.pgs_first_collision(
        ego.data_ptr(), agents.data_ptr(), None if em is None else em.data_ptr(),
        None if am is None else am.data_ptr(), step.data_ptr(), agent.data_ptr(),
        batch, num, num_agents, steps, ego_bs, agents_bs, em_bs, am_bs,
        _threads(pairs // _SCORE_PAIRS_PER_PAIR),
    )  # fmt: skip
    if rc == -2:
        raise MemoryError("pgs_first_collision could not allocate its per-agent tables")
    if rc != 0:
        raise RuntimeError(f"pgs_first_collision failed ({rc})")
    return step, agent


#: Rows of a below which box_outer's table of b (32 bytes per box) is not worth building.
_OUTER_MIN_ROWS = 32


def _outer_grid(grid: tuple[tuple[int, ...], ...]) -> tuple[int, ...] | None:
    """Where the pair grid is an outer product, ``(B, P, Q, R, *a strides, *b strides)``.

    The merged grid has dims ``[B,] P, Q [, R]`` with ``a`` constant along Q and ``b``
    along P (``box_overlap(a[:, None], b[None])``); the strides are those of B, P or Q,
    and R. ``None`` for any other grid, or fewer than ``_OUTER_MIN_ROWS`` rows.
    """
    shape, sa, sb = grid
    for p in range(len(shape) - 1):
        q = p + 1
        if not (sb[p] == 0 and sa[q] == 0 and sa[p] != 0 and sb[q] != 0):
            continue
        if p > 1 or len(shape) - q - 1 > 1 or shape[p] < _OUTER_MIN_ROWS:
            return None
        n, a_b, b_b = (shape[0], sa[0], sb[0]) if p == 1 else (1, 0, 0)
        r, a_r, b_r = (shape[q + 1], sa[q + 1], sb[q + 1]) if q + 1 < len(shape) else (1, 0, 0)
        return (n, shape[p], shape[q], r, a_b, sa[p], a_r, b_b, sb[q], b_r)
    return None


def box_outer(a: Tensor, b: Tensor, batch: tuple[int, ...], outer: tuple[int, ...]) -> Tensor:
    """Overlap masks of an outer product of boxes (:func:`_outer_grid`) in one C pass.

    The answers are :func:`box_pairs`' (the same pair test, operand for operand); the boxes
    of ``b`` get their axes and bounding radii once, each box of ``a`` its axes once, and a
    bounding-circle test (with a safety margin) skips the rows of ``b`` far from a box.

    Shape:
        a, b: broadcast views of (..., 5) boxes -> batch bool.
    """
    lib = library()
    assert lib is not None
    out = torch.empty(batch, dtype=torch.bool)
    rows, cols, steps = outer[1:4]
    rc = lib.pgs_box_outer(
        a.data_ptr(), b.data_ptr(), out.data_ptr(), outer[0], rows, cols, steps, *outer[4:],
        _threads(out.numel() // _SCORE_PAIRS_PER_PAIR),
    )  # fmt: skip
    if rc == -2:
        raise MemoryError("pgs_box_outer could not allocate its table of boxes")
    if rc != 0:
        raise RuntimeError(f"pgs_box_outer failed ({rc})")
    return out


_MAX_VERTS = 16  # MAX_VERTS of the C source


def poly_pairs(a: Tensor, b: Tensor, *, mask: bool) -> Tensor | None:
    """Separations (float32) or overlap masks (bool) of float32 convex polygons on CPU.

    ``_reference.poly_pairs``' values; pairs in a tile with a non-finite coordinate
    are recomputed by the reference (they are rare; the C pass leaves them marked).
    Returns ``None`` where the kernel does not apply (another dtype or device, more than
    16 vertices, more than eight strided dims) or is not installed.

    Shape:
        a: (..., N, 2), b: (..., M, 2) -> broadcast(...).
    """
    if a.dtype != torch.float32 or b.dtype != torch.float32:
        return None
    if a.device.type != "cpu" or b.device.type != "cpu":
        return None
    na, nb = a.shape[-2], b.shape[-2]
    if not (1 <= na <= _MAX_VERTS and 1 <= nb <= _MAX_VERTS):
        return None
    if a.dim() == 2 and b.dim() == 2:  # one pair: as a batch of one (the fix-up indexes it)
        one = poly_pairs(a[None], b[None], mask=mask)
        return None if one is None else one[0]
    batch = tuple(broadcast_shapes(a.shape[:-2], b.shape[:-2]))
    # Each polygon's vertices contiguous; copied before broadcasting (never to the batch).
    a = a if a.stride()[-2:] == (2, 1) else a.contiguous()
    b = b if b.stride()[-2:] == (2, 1) else b.contiguous()
    a, b = a.expand(*batch, na, 2), b.expand(*batch, nb, 2)
    grid = _grid(batch, a.stride()[:-2], b.stride()[:-2])
    lib = library()
    if len(grid[0]) > _MAX_DIMS or lib is None:
        return None
    out = torch.empty(batch, dtype=torch.uint8 if mask else torch.float32)
    n = out.numel()
    if n:
        shape, sa, sb = _arrays(grid)
        rc = lib.pgs_poly_pairs(
            a.data_ptr(), b.data_ptr(), out.data_ptr(), na, nb, len(grid[0]), shape, sa, sb,
            int(mask), _threads(n * (na + nb)),
        )  # fmt: skip
        if rc != 0:
            raise RuntimeError(f"pgs_poly_pairs failed on the grid {grid}")
        # Host-side fix-up of the tiles the C pass left (a CPU op: no device sync).
        redo = (out == 2) if mask else torch.isnan(out)
        if redo.any():
            where = redo.nonzero(as_tuple=True)
            aw, bw = a[where], b[where]
            sep = _reference.poly_sep_core(aw[..., 0], aw[..., 1], bw[..., 0], bw[..., 1])
            out[where] = (sep <= 0).to(out.dtype) if mask else sep
    return out.view(torch.bool) if mask else out
