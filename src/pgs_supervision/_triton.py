# Triton ships no type information and a @triton.jit body cannot carry annotations.
# mypy: disable-error-code="no-untyped-def,import-untyped,import-not-found"
"""Triton kernels for the box tests and the NTPS step mask (the CUDA fast path).

Each function takes tensors on one device (CUDA in production; CPU tensors when the
kernels run under Triton's interpreter, ``TRITON_INTERPRET=1`` set before this module is
imported) and launches one kernel; the op registrations, the dispatch and the validation of
the public arguments live elsewhere. The maths is the eager reference's
(:func:`pgs_supervision.sat._box_sep_dirs`, :func:`pgs_supervision.sat._box_grad_rows`,
:func:`pgs_supervision.sat._trajectory_overlap_eager`):

- ``cos``/``sin`` of the headings come from libdevice (``__nv_cosf`` and friends: full
  range reduction, so every finite heading agrees with ``torch.cos``/``torch.sin``, and
  NaN/Inf give NaN). Triton's ``tl.cos``/``tl.sin`` may lower to the approximate PTX
  instructions on a GPU, so they are used only under the interpreter, where they are
  NumPy's (accurate) ``cos``/``sin`` and libdevice is not available.
- The maximum of the four axis gaps propagates NaN as ``torch.maximum`` does, so a NaN
  field gives a NaN separation and a ``False`` overlap.

Box pairs are read in place through up to :data:`MAX_DIMS` strided batch dims (after
merging the dims that step together), so a broadcast operand (stride 0) is never copied;
only layouts with more strided dims are copied to contiguous rows first.

The kernels use only Triton builtins (no ``@triton.jit`` helpers of ``triton.language``'s
standard library), so a copy of this module executed with ``TRITON_INTERPRET=1`` runs
interpreted even when ``triton`` itself was imported without it (see the tests).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Sequence

import torch
import triton
import triton.language as tl
from torch import Tensor
from torch.library import wrap_triton
from triton.language.extra import libdevice

__all__ = ["box_pairs", "box_separation_backward", "trajectory_overlap"]

#: Strided batch dims a box kernel indexes directly (more are copied to contiguous rows).
MAX_DIMS = 4
#: Pairs per program of the box kernels and warps per program (to be tuned on a GPU).
BLOCK_PAIRS = 1024
NUM_WARPS = 4
#: (batch, mode, agent) lanes per program of the trajectory kernel.
BLOCK_LANES = 512
TRAJ_WARPS = 4

_INT32_LIMIT = 2**31 - 1
_F32_MAX = tl.constexpr(3.4028234663852886e38)


# --------------------------------------------------------------------------- device helpers


@triton.jit
def _cos_sin(h, LIBDEVICE: tl.constexpr):
    """Accurate ``(cos h, sin h)``: libdevice when compiled, NumPy's under the interpreter."""
    if LIBDEVICE:
        c = libdevice.cos(h)
        s = libdevice.sin(h)
    else:
        c = tl.cos(h)
        s = tl.sin(h)
    return c, s


@triton.jit
def _nan_max(x, y):
    """``torch.maximum``: NaN if either operand is NaN."""
    return tl.where((x > y) | (x != x), x, y)


@triton.jit
def _sep_dirs(dx, dy, la, wa, ca, sa, lb, wb, cb, sb):
    """Signed separation from the centre offset ``b - a`` and the unit axes (``_box_sep_dirs``)."""
    c = tl.abs(ca * cb + sa * sb)
    s = tl.abs(ca * sb - sa * cb)
    la = 0.5 * la
    wa = 0.5 * wa
    lb = 0.5 * lb
    wb = 0.5 * wb
    g1 = tl.abs(dx * ca + dy * sa) - la - lb * c - wb * s
    g2 = tl.abs(dy * ca - dx * sa) - wa - lb * s - wb * c
    g3 = tl.abs(dx * cb + dy * sb) - lb - la * c - wa * s
    g4 = tl.abs(dy * cb - dx * sb) - wb - la * s - wa * c
    return _nan_max(_nan_max(g1, g2), _nan_max(g3, g4))


@triton.jit
def _sign(x):
    """``torch.sign`` for floats: -1, 0 or 1, and 0 at NaN (``abs``' gradient: ``g * sign``)."""
    return tl.where(x > 0, 1.0, tl.where(x < 0, -1.0, 0.0)).to(x.dtype)


@triton.jit
def _pair_index(
    n,
    s1,
    s2,
    s3,
    IDX64: tl.constexpr,
    BLOCK: tl.constexpr,
):
    """This program's linear pair indices, their in-range mask and 4-d batch indices."""
    pid = tl.program_id(0)
    if IDX64:
        i = pid.to(tl.int64) * BLOCK + tl.arange(0, BLOCK)
    else:
        i = pid * BLOCK + tl.arange(0, BLOCK)
    valid = i < n
    i3 = i % s3
    r = i // s3
    i2 = r % s2
    r = r // s2
    i1 = r % s1
    i0 = r // s1
    return i, valid, i0, i1, i2, i3


@triton.jit
def _load_box(ptr, off, fs, valid):
    """The five fields of the boxes at element offsets ``off`` (field stride ``fs``)."""
    x = tl.load(ptr + off, mask=valid, other=0.0)
    y = tl.load(ptr + off + fs, mask=valid, other=0.0)
    length = tl.load(ptr + off + 2 * fs, mask=valid, other=0.0)
    width = tl.load(ptr + off + 3 * fs, mask=valid, other=0.0)
    heading = tl.load(ptr + off + 4 * fs, mask=valid, other=0.0)
    return x, y, length, width, heading


# --------------------------------------------------------------------------- kernels


@triton.jit
def _box_pairs_kernel(
    a_ptr,
    b_ptr,
    out_ptr,
    n,
    s1,
    s2,
    s3,
    a0,
    a1,
    a2,
    a3,
    af,
    b0,
    b1,
    b2,
    b3,
    bf,
    MASK: tl.constexpr,
    LIBDEVICE: tl.constexpr,
    IDX64: tl.constexpr,
    BLOCK: tl.constexpr,
):
    """Separation (or overlap) of ``n`` box pairs read through 4 strided batch dims."""
    i, valid, i0, i1, i2, i3 = _pair_index(n, s1, s2, s3, IDX64, BLOCK)
    oa = i0 * a0 + i1 * a1 + i2 * a2 + i3 * a3
    ob = i0 * b0 + i1 * b1 + i2 * b2 + i3 * b3
    xa, ya, la, wa, ha = _load_box(a_ptr, oa, af, valid)
    xb, yb, lb, wb, hb = _load_box(b_ptr, ob, bf, valid)
    ca, sa = _cos_sin(ha, LIBDEVICE)
    cb, sb = _cos_sin(hb, LIBDEVICE)
    sep = _sep_dirs(xb - xa, yb - ya, la, wa, ca, sa, lb, wb, cb, sb)
    if MASK:
        tl.store(out_ptr + i, sep <= 0.0, mask=valid)
    else:
        tl.store(out_ptr + i, sep, mask=valid)


@triton.jit
def _box_grad_kernel(
    a_ptr,
    b_ptr,
    g_ptr,
    ga_ptr,
    gb_ptr,
    n,
    s1,
    s2,
    s3,
    a0,
    a1,
    a2,
    a3,
    af,
    b0,
    b1,
    b2,
    b3,
    bf,
    g0,
    g1,
    g2,
    g3,
    LIBDEVICE: tl.constexpr,
    IDX64: tl.constexpr,
    BLOCK: tl.constexpr,
):
    """Gradient of ``sum(grad * sep)`` per pair (``_box_grad_rows``), rows of 5 out."""
    i, valid, i0, i1, i2, i3 = _pair_index(n, s1, s2, s3, IDX64, BLOCK)
    oa = i0 * a0 + i1 * a1 + i2 * a2 + i3 * a3
    ob = i0 * b0 + i1 * b1 + i2 * b2 + i3 * b3
    og = i0 * g0 + i1 * g1 + i2 * g2 + i3 * g3
    xa, ya, la_, wa_, ha = _load_box(a_ptr, oa, af, valid)
    xb, yb, lb_, wb_, hb = _load_box(b_ptr, ob, bf, valid)
    grad = tl.load(g_ptr + og, mask=valid, other=0.0)
    ca, sa = _cos_sin(ha, LIBDEVICE)
    cb, sb = _cos_sin(hb, LIBDEVICE)
    dx = xb - xa
    dy = yb - ya
    cs = ca * cb + sa * sb  # cos(hb - ha)
    ss = ca * sb - sa * cb  # sin(hb - ha)
    c = tl.abs(cs)
    s = tl.abs(ss)
    la = 0.5 * la_
    wa = 0.5 * wa_
    lb = 0.5 * lb_
    wb = 0.5 * wb_
    p1 = dx * ca + dy * sa
    p2 = dy * ca - dx * sa
    p3 = dx * cb + dy * sb
    p4 = dy * cb - dx * sb
    e1 = tl.abs(p1) - la - lb * c - wb * s
    e2 = tl.abs(p2) - wa - lb * s - wb * c
    e3 = tl.abs(p3) - lb - la * c - wa * s
    e4 = tl.abs(p4) - wb - la * s - wa * c
    # The first axis attaining the maximum carries the gradient. Where a gap is NaN (the
    # separation is NaN) the reference's autograd flows through max(max(e1, e2), max(e3,
    # e4)) instead, each node as torch.maximum's backward: the larger side g, both g / 2 on
    # a tie, both g where a side is NaN (no comparison holds; the C kernels' max_grads).
    t1 = (e1 >= e2) & (e1 >= e3) & (e1 >= e4)
    t2 = ~t1 & (e2 >= e3) & (e2 >= e4)
    t3 = ~t1 & ~t2 & (e3 >= e4)
    t4 = ~t1 & ~t2 & ~t3
    nan = (e1 != e1) | (e2 != e2) | (e3 != e3) | (e4 != e4)
    tie12 = tl.where(e1 == e2, 0.5 * grad, grad)
    tie34 = tl.where(e3 == e4, 0.5 * grad, grad)
    w1 = tl.where(nan, tl.where(e1 < e2, 0.0, tie12), tl.where(t1, grad, 0.0))
    w2 = tl.where(nan, tl.where(e1 > e2, 0.0, tie12), tl.where(t2, grad, 0.0))
    w3 = tl.where(nan, tl.where(e3 < e4, 0.0, tie34), tl.where(t3, grad, 0.0))
    w4 = tl.where(nan, tl.where(e3 > e4, 0.0, tie34), tl.where(t4, grad, 0.0))
    q1 = w1 * _sign(p1)
    q2 = w2 * _sign(p2)
    q3 = w3 * _sign(p3)
    q4 = w4 * _sign(p4)
    gdx = q1 * ca - q2 * sa + q3 * cb - q4 * sb
    gdy = q1 * sa + q2 * ca + q3 * sb + q4 * cb
    g_c = -(w1 * lb + w2 * wb + w3 * la + w4 * wa)
    g_s = -(w1 * wb + w2 * lb + w3 * wa + w4 * la)
    g_cs = g_c * _sign(cs)
    g_ss = g_s * _sign(ss)
    g_phi = -g_cs * ss + g_ss * cs  # d/d(hb - ha)
    gha = q1 * p2 - q2 * p1 - g_phi
    ghb = q3 * p4 - q4 * p3 + g_phi
    # Where a gap is NaN or grad is not finite, the reference's chain through cos and sin
    # of each heading (its products with zero signs and weights are NaN there; the
    # simplified form above is the same value for finite ones).
    exact = nan | ((grad - grad) != 0.0)
    g_ca = q1 * dx + q2 * dy + g_cs * cb + g_ss * sb
    g_sa = q1 * dy - q2 * dx + g_cs * sb - g_ss * cb
    g_cb = q3 * dx + q4 * dy + g_cs * ca - g_ss * sa
    g_sb = q3 * dy - q4 * dx + g_cs * sa + g_ss * ca
    gha = tl.where(exact, g_ca * -sa + g_sa * ca, gha)
    ghb = tl.where(exact, g_cb * -sb + g_sb * cb, ghb)
    gla = -0.5 * (w1 + w3 * c + w4 * s)
    gwa = -0.5 * (w2 + w3 * s + w4 * c)
    glb = -0.5 * (w1 * c + w2 * s + w3)
    gwb = -0.5 * (w1 * s + w2 * c + w4)
    row = i * 5
    tl.store(ga_ptr + row, -gdx, mask=valid)
    tl.store(ga_ptr + row + 1, -gdy, mask=valid)
    tl.store(ga_ptr + row + 2, gla, mask=valid)
    tl.store(ga_ptr + row + 3, gwa, mask=valid)
    tl.store(ga_ptr + row + 4, gha, mask=valid)
    tl.store(gb_ptr + row, gdx, mask=valid)
    tl.store(gb_ptr + row + 1, gdy, mask=valid)
    tl.store(gb_ptr + row + 2, glb, mask=valid)
    tl.store(gb_ptr + row + 3, gwb, mask=valid)
    tl.store(gb_ptr + row + 4, ghb, mask=valid)


@triton.jit
def _finite(x):
    """``torch.isfinite`` for float32."""
    return tl.abs(x) <= _F32_MAX


@triton.jit
def _step_direction(x, y, px, py, c, s, min_step2):
    """The direction after moving from ``(px, py)`` to ``(x, y)``, else the previous one."""
    ox = x - px
    oy = y - py
    len2 = ox * ox + oy * oy
    ok = _finite(len2) & (len2 >= min_step2) & (len2 > 0.0)
    inv = tl.div_rn(1.0, tl.sqrt_rn(tl.where(ok, len2, 1.0)))
    return tl.where(ok, ox * inv, c), tl.where(ok, oy * inv, s)


@triton.jit
def _trajectory_kernel(
    ax_ptr,
    ay_ptr,
    ex_ptr,
    ey_ptr,
    as_ptr,
    es_ptr,
    asz_ptr,
    esz_ptr,
    out_ptr,
    steps,
    lanes,
    batch,
    modes_agents,
    agents,
    min_step2,
    LIBDEVICE: tl.constexpr,
    BLOCK: tl.constexpr,
):
    """Step-wise ego/agent overlap for ``BLOCK`` (b, m, a) lanes, looping over the steps."""
    i = tl.program_id(0) * BLOCK + tl.arange(0, BLOCK)
    valid = i < lanes
    b = tl.where(valid, i // modes_agents, 0)
    ba = b * agents + i % agents  # index into (B, A)
    # Agent: start position and direction, size.
    apx = tl.load(as_ptr + i, mask=valid, other=0.0)
    apy = tl.load(as_ptr + lanes + i, mask=valid, other=0.0)
    ac, asn = _cos_sin(tl.load(as_ptr + 2 * lanes + i, mask=valid, other=0.0), LIBDEVICE)
    al = tl.load(asz_ptr + ba, mask=valid, other=0.0)
    aw = tl.load(asz_ptr + batch * agents + ba, mask=valid, other=0.0)
    # Ego (per lane: the loads of one batch row hit the same cache lines).
    epx = tl.load(es_ptr + b, mask=valid, other=0.0)
    epy = tl.load(es_ptr + batch + b, mask=valid, other=0.0)
    ec, esn = _cos_sin(tl.load(es_ptr + 2 * batch + b, mask=valid, other=0.0), LIBDEVICE)
    el = tl.load(esz_ptr + b, mask=valid, other=0.0)
    ew = tl.load(esz_ptr + batch + b, mask=valid, other=0.0)
    pax = ax_ptr + i
    pay = ay_ptr + i
    pex = ex_ptr + b
    pey = ey_ptr + b
    pout = out_ptr + i
    for _ in range(steps):
        x = tl.load(pax, mask=valid, other=0.0)
        y = tl.load(pay, mask=valid, other=0.0)
        ex = tl.load(pex, mask=valid, other=0.0)
        ey = tl.load(pey, mask=valid, other=0.0)
        agent_ok = _finite(x) & _finite(y)
        ego_ok = _finite(ex) & _finite(ey)
        # The ego's positions are nan_to_num'ed before their offsets (as the reference).
        ex = tl.where(ex != ex, 0.0, tl.minimum(tl.maximum(ex, -_F32_MAX), _F32_MAX))
        ey = tl.where(ey != ey, 0.0, tl.minimum(tl.maximum(ey, -_F32_MAX), _F32_MAX))
        ac, asn = _step_direction(x, y, apx, apy, ac, asn, min_step2)
        ec, esn = _step_direction(ex, ey, epx, epy, ec, esn, min_step2)
        apx = x
        apy = y
        epx = ex
        epy = ey
        dx = tl.where(agent_ok, x, 0.0) - ex
        dy = tl.where(agent_ok, y, 0.0) - ey
        sep = _sep_dirs(dx, dy, el, ew, ec, esn, al, aw, ac, asn)
        tl.store(pout, (sep <= 0.0) & agent_ok & ego_ok, mask=valid)
        pax += lanes
        pay += lanes
        pex += batch
        pey += batch
        pout += lanes


# --------------------------------------------------------------------------- launchers


def _compiled(kernel: object) -> bool:
    """Whether ``kernel`` is compiled for a device (libdevice) rather than interpreted."""
    return isinstance(kernel, triton.runtime.jit.JITFunction)


def _device_guard(x: Tensor) -> contextlib.AbstractContextManager[object]:
    """Make ``x``'s CUDA device the current one for the launch (no-op elsewhere)."""
    if x.device.type == "cuda" and x.device.index not in (None, torch.cuda.current_device()):
        return torch.cuda.device(x.device)
    return contextlib.nullcontext()


def _merge_dims(shape: Sequence[int], strides: Sequence[Sequence[int]]) -> list[list[int]]:
    """Batch dims as ``[size, stride_0, stride_1, ...]`` rows, outermost first.

    Size-1 dims are dropped and adjacent dims that step together in every operand merged.
    """
    dims: list[list[int]] = []
    for d, size in enumerate(shape):
        if size == 1:
            continue
        row = [size, *(st[d] for st in strides)]
        if dims and all(p == q * size for p, q in zip(dims[-1][1:], row[1:], strict=True)):
            dims[-1] = [dims[-1][0] * size, *row[1:]]
        else:
            dims.append(row)
    return dims


def _strided_layout(
    batch: torch.Size, operands: list[Tensor], n_fields: Sequence[int]
) -> tuple[list[Tensor], list[int], list[list[int]], bool]:
    """Batch sizes and per-operand strides padded to :data:`MAX_DIMS` dims.

    ``operands[k]`` has the batch dims followed by ``n_fields[k]`` (0 or 1) field dims.
    Returns the operands (contiguous copies only beyond :data:`MAX_DIMS` strided dims), the
    4 sizes, each operand's 4 strides and whether element offsets need 64 bits.
    """
    nb = len(batch)
    dims = _merge_dims(batch, [x.stride()[:nb] for x in operands])
    if len(dims) > MAX_DIMS:
        operands = [x.contiguous() for x in operands]
        dims = _merge_dims(batch, [x.stride()[:nb] for x in operands])
    dims = [[1] + [0] * len(operands)] * (MAX_DIMS - len(dims)) + dims
    sizes = [row[0] for row in dims]
    strides = [[row[k + 1] for row in dims] for k in range(len(operands))]
    n = math.prod(sizes)
    span = max(
        sum((sz - 1) * st for sz, st in zip(sizes, strides[k], strict=True))
        + (4 * x.stride(-1) if n_fields[k] else 0)
        for k, x in enumerate(operands)
    )
    idx64 = max(n * 5 + BLOCK_PAIRS, span) > _INT32_LIMIT
    return operands, sizes, strides, idx64


def box_pairs(a: Tensor, b: Tensor, *, mask: bool) -> Tensor:
    """Signed SAT separation (or overlap) of box pairs, read in place.

    Args:
        a: ``(x, y, length, width, heading)`` boxes, float32 or float64, any strides
            (broadcast dims have stride 0).
        b: boxes of the same shape and dtype on the same device.
        mask: return ``separation <= 0`` (bool; NaN gives ``False``) instead of the
            separations.

    Returns:
        The separations (the input dtype; NaN where any field is NaN, or a heading is
        infinite) or the overlap mask, contiguous.

    Shape:
        a: (*batch, 5), b: (*batch, 5) -> (*batch).
    """
    batch = a.shape[:-1]
    out = torch.empty(batch, dtype=torch.bool if mask else a.dtype, device=a.device)
    if out.numel() == 0:
        return out
    (a, b), sizes, (sa, sb), idx64 = _strided_layout(batch, [a, b], [1, 1])
    n = out.numel()
    grid = (triton.cdiv(n, BLOCK_PAIRS),)
    with _device_guard(a):
        wrap_triton(_box_pairs_kernel)[grid](
            a,
            b,
            out,
            n,
            sizes[1],
            sizes[2],
            sizes[3],
            *sa,
            a.stride(-1),
            *sb,
            b.stride(-1),
            MASK=mask,
            LIBDEVICE=_compiled(_box_pairs_kernel),
            IDX64=idx64,
            BLOCK=BLOCK_PAIRS,
            num_warps=NUM_WARPS,
        )
    return out


def box_separation_backward(a: Tensor, b: Tensor, grad: Tensor) -> tuple[Tensor, Tensor]:
    """Input gradients of ``sum(grad * box_pairs(a, b, mask=False))``.

    The gradient flows through the first axis attaining the maximum gap (the order of
    ``_box_sep_dirs``: ties go to the earlier axis); ``|x|`` has the derivative
    ``sign(x)`` (0 at 0), as torch autograd of the eager reference gives off ties.

    Args:
        a: boxes as in :func:`box_pairs` (any strides).
        b: boxes of the same shape and dtype.
        grad: the gradient of the separations (any strides; cast to the boxes' dtype).

    Returns:
        ``grad_a`` and ``grad_b``, two contiguous tensors (the op's outputs, so nothing is
        copied after the kernel), in the boxes' dtype; broadcast dims are not reduced.

    Shape:
        a: (*batch, 5), b: (*batch, 5), grad: (*batch) -> 2 x (*batch, 5).
    """
    batch = a.shape[:-1]
    grad_a = torch.empty(a.shape, dtype=a.dtype, device=a.device)
    grad_b = torch.empty(a.shape, dtype=a.dtype, device=a.device)
    if grad_a.numel() == 0:
        return grad_a, grad_b
    grad = grad.to(a.dtype).expand(batch)
    (a, b, grad), sizes, (sa, sb, sg), idx64 = _strided_layout(batch, [a, b, grad], [1, 1, 0])
    n = math.prod(batch)
    grid = (triton.cdiv(n, BLOCK_PAIRS),)
    with _device_guard(a):
        wrap_triton(_box_grad_kernel)[grid](
            a,
            b,
            grad,
            grad_a,
            grad_b,
            n,
            sizes[1],
            sizes[2],
            sizes[3],
            *sa,
            a.stride(-1),
            *sb,
            b.stride(-1),
            *sg,
            LIBDEVICE=_compiled(_box_grad_kernel),
            IDX64=idx64,
            BLOCK=BLOCK_PAIRS,
            num_warps=NUM_WARPS,
        )
    return grad_a, grad_b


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
    """Step-wise overlap of the ego's and the agents' trajectory boxes, time-major.

    :func:`pgs_supervision.sat._trajectory_overlap_eager` in one pass: one program per
    block of (batch, mode, agent) lanes walks the steps in order, carrying both headings in
    registers. A step's direction is its offset from the previous position (the first from
    the start) when that offset is finite and at least ``min_step`` long, else the
    previous direction, starting from the start heading. Non-finite agent or ego steps
    never overlap; the ego's positions are ``nan_to_num``'ed before their offsets.

    Args:
        ax: agent centres, x, float32 (all arguments contiguous, on one device).
        ay: agent centres, y.
        ex: ego centres, x.
        ey: ego centres, y.
        a_start: agent start ``x, y, heading``.
        e_start: ego start ``x, y, heading``.
        a_size: agent ``length, width``.
        e_size: ego ``length, width``.
        min_step: shortest offset (metres) that defines a heading.

    Returns:
        The overlap mask, bool.

    Shape:
        ax, ay: (T, B, M, A), ex, ey: (T, B), a_start: (3, B, M, A), e_start: (3, B),
        a_size: (2, B, A), e_size: (2, B) -> (T, B, M, A).

    Raises:
        TypeError: if an argument is not float32.
    """
    args = (ax, ay, ex, ey, a_start, e_start, a_size, e_size)
    if any(t.dtype != torch.float32 for t in args):
        raise TypeError("trajectory_overlap takes float32 tensors")
    steps, batch, modes, agents = ax.shape
    out = torch.empty(ax.shape, dtype=torch.bool, device=ax.device)
    lanes = batch * modes * agents
    if out.numel() == 0:
        return out
    ax, ay, ex, ey, a_start, e_start, a_size, e_size = (t.contiguous() for t in args)
    grid = (triton.cdiv(lanes, BLOCK_LANES),)
    with _device_guard(ax):
        wrap_triton(_trajectory_kernel)[grid](
            ax,
            ay,
            ex,
            ey,
            a_start,
            e_start,
            a_size,
            e_size,
            out,
            steps,
            lanes,
            batch,
            modes * agents,
            agents,
            float(min_step) * float(min_step),
            LIBDEVICE=_compiled(_trajectory_kernel),
            BLOCK=BLOCK_LANES,
            num_warps=TRAJ_WARPS,
        )
    return out
