r"""Oriented boxes and the separating axis theorem (SAT), batched.

Box format: ``(..., 5) = (x, y, length, width, heading)`` in metres and radians
(counter-clockwise from +x); ``length`` is measured along the heading, ``width`` across it.
Corners come counter-clockwise starting at the front-left corner::

                 left (+y when heading = 0)
                  ^
     1 rear-left  |                  0 front-left
        +---------|------------------+
        |         |                  |   ^
        |         c ---------------> |   | width
        |              heading       |   v
        +----------------------------+
     2 rear-right                    3 front-right
        <---------- length ---------->

Example: the box ``(0, 0, 4, 2, 0)`` (4 m long, 2 m wide, facing +x) has the corners
``[[2, 1], [-2, 1], [-2, -1], [2, -1]]``; the box ``(10, 5, 4, 2, pi / 2)`` has
``[[9, 7], [9, 3], [11, 3], [11, 7]]``.

Signed separation (``sat_separation``, ``box_separation``): the largest interval gap of the
two shapes' projections over the unit edge normals of both shapes. ``> 0``: separated, and
the value is a lower bound of their Euclidean distance; ``<= 0``: overlapping, and
``-value`` is the penetration depth (the length of the minimum translation that separates
them). ``*_overlap`` is ``separation <= 0``: touching counts as overlapping, as in
``shapely.intersects``.

Fast paths (CPU, outside ``torch.compile`` tracing and ``torch.func`` transforms):

- float32 ``box_overlap`` and ``box_separation`` (its forward; with gradients, from
  ``_CONFIG.min_pairs`` pairs) run in C kernels (``_box_kernels.c``, built once per
  machine with the system C compiler and loaded with ctypes, see
  ``pgs_supervision._native``): per tile of 64 pairs the interleaved boxes are transposed
  in registers and the separations computed in one vectorised loop, so memory streams
  while the arithmetic runs (65-88 % of the machine's streaming-read bound at 1e6-1e7
  pairs on one core). Any broadcasting layout of up to eight strided dims runs without
  copies; the result is written once.
- otherwise (float64, more dims, no C compiler, and the backward), from
  ``_CONFIG.min_pairs`` pairs (``_CONFIG.min_poly_pairs`` for polygons) the tests run in
  chunks of ``_CONFIG.chunk`` pairs (``_CONFIG.poly_chunk``), one call per chunk to a
  kernel that ``torch.compile`` builds once for that static chunk size: a tiled
  transposition of the interleaved chunk to field-major rows, then one vectorised loop
  over the pairs (for float32 boxes with its own pointwise ``sin``/``cos``, see
  ``_box_axis``). ``box_separation`` with gradients goes through a closed-form autograd
  Function chunked the same way.

Memory stays linear in the number of pairs. The eager path is the reference: both fast
paths give the same masks and separations to 1e-7 relative to the scene's extent
(polynomial ``sin``/``cos``, fused multiply-adds; the C kernels use the same polynomial).
If building or compiling fails, a warning is emitted once and the next path runs. Set the
environment variable ``PGS_SAT_COMPILE=0`` (or ``pgs_supervision.sat._CONFIG.compile =
False``) to disable every compiled kernel, ``PGS_SAT_NATIVE=0`` (``_CONFIG.native``) for
the C kernels only. The switches also cover the fused kernels of NTPS: the step-wise
trajectory overlap mask (float32: a C kernel; otherwise compiled from
``_CONFIG.min_fused`` steps) and the top-1 mode selection (compiled).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator
from typing import Any

import torch
from torch import Tensor

from . import _native
from ._compiled import _AUTO_DYNAMIC, _CONFIG, _KERNELS, _fused, _kernel, _use_fast_path
from ._validation import Dims, check_floating, check_same_device, compute_dtype

__all__ = [
    "box_corners",
    "box_overlap",
    "box_separation",
    "sat_overlap",
    "sat_separation",
    "trajectory_boxes",
    "trajectory_headings",
]


# --------------------------------------------------------------------------- validation


def _check_boxes(dims: Dims, name: str, boxes: object) -> Tensor:
    x = dims.check(name, boxes, "... 5")
    check_floating(name, x)
    return x


def _broadcast(name_a: str, a_shape: torch.Size, name_b: str, b_shape: torch.Size) -> torch.Size:
    try:
        return torch.broadcast_shapes(a_shape, b_shape)
    except RuntimeError:
        raise ValueError(
            f"leading dimensions of `{name_a}` {tuple(a_shape)} and `{name_b}` "
            f"{tuple(b_shape)} do not broadcast"
        ) from None


# --------------------------------------------------------------------------- boxes


def box_corners(boxes: Tensor) -> Tensor:
    """Corners of oriented boxes, counter-clockwise from front-left.

    Args:
        boxes: ``(x, y, length, width, heading)`` boxes, metres and radians.

    Returns:
        Corners front-left, rear-left, rear-right, front-right (see the module diagram),
        in the compute dtype (float16/bfloat16 give float32).

    Shape:
        boxes: (..., 5) -> (..., 4, 2).
    """
    boxes = _check_boxes(Dims(), "boxes", boxes)
    boxes = boxes.to(compute_dtype(boxes))
    x, y, length, width, heading = boxes.unbind(-1)
    c, s = torch.cos(heading), torch.sin(heading)
    hl, hw = 0.5 * length, 0.5 * width
    fx, fy = hl * c, hl * s  # centre -> front
    lx, ly = -hw * s, hw * c  # centre -> left side
    cx = torch.stack([x + fx + lx, x - fx + lx, x - fx - lx, x + fx - lx], dim=-1)
    cy = torch.stack([y + fy + ly, y - fy + ly, y - fy - ly, y + fy - ly], dim=-1)
    return torch.stack([cx, cy], dim=-1)


def _box_sep_fields(
    xa: Tensor,
    ya: Tensor,
    la: Tensor,
    wa: Tensor,
    ha: Tensor,
    xb: Tensor,
    yb: Tensor,
    lb: Tensor,
    wb: Tensor,
    hb: Tensor,
) -> Tensor:
    """Closed-form signed SAT separation of two rectangles, per element (broadcasting).

    The half-extent of box b on a unit axis u is ``l_b/2 |u . dir_b| + w_b/2 |u . n_b|``;
    with the relative heading ``phi = h_b - h_a`` the four dot products between the axes
    are ``+-cos(phi)`` and ``+-sin(phi)``, so no corner is ever formed. The centre offset is
    taken first, so far-from-origin boxes lose no precision.
    """
    return _box_sep_dirs(
        xb - xa, yb - ya, la, wa, torch.cos(ha), torch.sin(ha), lb, wb, torch.cos(hb), torch.sin(hb)
    )


def _box_sep_dirs(
    dx: Tensor,
    dy: Tensor,
    la: Tensor,
    wa: Tensor,
    ca: Tensor,
    sa: Tensor,
    lb: Tensor,
    wb: Tensor,
    cb: Tensor,
    sb: Tensor,
) -> Tensor:
    """:func:`_box_sep_fields` from the centre offset ``b - a`` and unit heading vectors.

    The NTPS path gets ``(cos, sin)`` of each step straight from the normalised offsets
    (:func:`_trajectory_directions`), skipping ``atan2``, ``cos`` and ``sin`` per step.
    """
    c = (ca * cb + sa * sb).abs()  # |cos(hb - ha)|
    s = (ca * sb - sa * cb).abs()  # |sin(hb - ha)|
    la, wa, lb, wb = 0.5 * la, 0.5 * wa, 0.5 * lb, 0.5 * wb
    g1 = (dx * ca + dy * sa).abs() - la - lb * c - wb * s
    g2 = (dy * ca - dx * sa).abs() - wa - lb * s - wb * c
    g3 = (dx * cb + dy * sb).abs() - lb - la * c - wa * s
    g4 = (dy * cb - dx * sb).abs() - wb - la * s - wa * c
    return torch.maximum(torch.maximum(g1, g2), torch.maximum(g3, g4))


#: Cody-Waite split of pi / 2 (float32; the first two parts have trailing zero bits, so
#: ``k * part`` is exact for ``|k| < 2**12``) and the minimax coefficients of sin and cos on
#: ``[-pi/4, pi/4]`` (Cephes ``sinf``/``cosf``).
_PIO2 = (1.5703125, 4.837512969970703125e-4, 7.54978995489188216e-8)
_SIN = (-1.6666654611e-1, 8.3321608736e-3, -1.9515295891e-4)
_COS = (4.166664568298827e-2, -1.388731625493765e-3, 2.443315711809948e-5)


def _box_axis(heading: Tensor) -> tuple[Tensor, Tensor]:
    """``(cos h, sin h)`` up to a common sign, for the compiled float32 kernels.

    A box is unchanged by a half turn and every formula of the box kernels (separation and
    gradient) is even in the sign of a box's axis, so only ``h mod pi`` matters: reduce by
    ``k = round(2 h / pi)`` quarter turns (Cody-Waite, three parts) and evaluate the two
    polynomials once; an odd ``k`` swaps them, ``(cos, sin) -> (-sin r, cos r)``. Pure
    pointwise arithmetic, so the compiler vectorises it with the rest of the kernel (the
    library sin/cos are two separate calls, ~1.5x slower here). Max error 1e-7 (1.5 ulp)
    for ``|h| <= 1e4`` rad, 1e-6 at 1e5. Other dtypes use ``torch.cos``/``torch.sin``.
    """
    if heading.dtype != torch.float32:
        return torch.cos(heading), torch.sin(heading)
    k = torch.round(heading * (2.0 / math.pi))
    r = heading - k * _PIO2[0] - k * _PIO2[1] - k * _PIO2[2]
    r2 = r * r
    sin_r = r + r * r2 * (_SIN[0] + r2 * (_SIN[1] + r2 * _SIN[2]))
    cos_r = 1.0 - 0.5 * r2 + r2 * r2 * (_COS[0] + r2 * (_COS[1] + r2 * _COS[2]))
    odd = (k - 2.0 * torch.floor(0.5 * k)) != 0
    return torch.where(odd, -sin_r, cos_r), torch.where(odd, cos_r, sin_r)


def _box_sep_rows(ar: Tensor, br: Tensor) -> Tensor:
    """Kernel on field-major rows: ``ar``, ``br`` (5, ...) -> (...)."""
    xa, ya, la, wa, ha = ar.unbind(0)
    xb, yb, lb, wb, hb = br.unbind(0)
    ca, sa = _box_axis(ha)
    cb, sb = _box_axis(hb)
    return _box_sep_dirs(xb - xa, yb - ya, la, wa, ca, sa, lb, wb, cb, sb)


def _box_grad_rows(ar: Tensor, br: Tensor, grad: Tensor) -> tuple[Tensor, Tensor]:
    """Closed-form gradient of ``_box_sep_rows``: (5, ...), (5, ...), (...) -> 2 x (5, ...).

    The gradient flows through the first axis attaining the maximum gap; ``|x|`` has the
    derivative ``sign(x)`` (0 at 0, as in torch's ``abs``). Every term is even in the sign
    of each box's axis ``(ca, sa)``, ``(cb, sb)``, as :func:`_box_axis` requires.
    """
    xa, ya, la_, wa_, ha = ar.unbind(0)
    xb, yb, lb_, wb_, hb = br.unbind(0)
    dx, dy = xb - xa, yb - ya
    ca, sa = _box_axis(ha)
    cb, sb = _box_axis(hb)
    cs = ca * cb + sa * sb
    ss = ca * sb - sa * cb
    c, s = cs.abs(), ss.abs()
    la, wa, lb, wb = 0.5 * la_, 0.5 * wa_, 0.5 * lb_, 0.5 * wb_
    p1 = dx * ca + dy * sa
    p2 = dy * ca - dx * sa
    p3 = dx * cb + dy * sb
    p4 = dy * cb - dx * sb
    g1 = p1.abs() - la - lb * c - wb * s
    g2 = p2.abs() - wa - lb * s - wb * c
    g3 = p3.abs() - lb - la * c - wa * s
    g4 = p4.abs() - wb - la * s - wa * c
    s1 = (g1 >= g2) & (g1 >= g3) & (g1 >= g4)
    s2 = ~s1 & (g2 >= g3) & (g2 >= g4)
    s3 = ~s1 & ~s2 & (g3 >= g4)
    s4 = ~(s1 | s2 | s3)
    zero = torch.zeros_like(grad)
    w1 = torch.where(s1, grad, zero)
    w2 = torch.where(s2, grad, zero)
    w3 = torch.where(s3, grad, zero)
    w4 = torch.where(s4, grad, zero)
    q1, q2, q3, q4 = w1 * p1.sign(), w2 * p2.sign(), w3 * p3.sign(), w4 * p4.sign()
    gdx = q1 * ca - q2 * sa + q3 * cb - q4 * sb
    gdy = q1 * sa + q2 * ca + q3 * sb + q4 * cb
    g_c = -(w1 * lb + w2 * wb + w3 * la + w4 * wa)
    g_s = -(w1 * wb + w2 * lb + w3 * wa + w4 * la)
    g_phi = -g_c * cs.sign() * ss + g_s * ss.sign() * cs  # d/d(hb - ha)
    gha = q1 * p2 - q2 * p1 - g_phi
    ghb = q3 * p4 - q4 * p3 + g_phi
    gla = -0.5 * (w1 + w3 * c + w4 * s)
    gwa = -0.5 * (w2 + w3 * s + w4 * c)
    glb = -0.5 * (w1 * c + w2 * s + w3)
    gwb = -0.5 * (w1 * s + w2 * c + w4)
    grad_a = torch.stack([-gdx, -gdy, gla, gwa, gha])
    grad_b = torch.stack([gdx, gdy, glb, gwb, ghb])
    return grad_a, grad_b


# --------------------------------------------------------------------------- polygons


def _edge_normals(x: Tensor, y: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Unit edge normals of closed polylines ``(..., N)``; zero-length edges are invalid."""
    ex = torch.roll(x, -1, dims=-1) - x
    ey = torch.roll(y, -1, dims=-1) - y
    len2 = ex * ex + ey * ey
    tiny = torch.finfo(x.dtype).tiny
    valid = len2 > tiny
    inv = torch.rsqrt(len2.clamp(min=tiny))  # safe: finite value and gradient at 0
    return ey * inv, -ex * inv, valid


def _is_degenerate(x: Tensor, y: Tensor) -> Tensor:
    """Zero-area polygons (points, segments, collinear vertices), ``(..., N) -> (...)``."""
    x, y = x.detach(), y.detach()
    xn, yn = torch.roll(x, -1, dims=-1), torch.roll(y, -1, dims=-1)
    area2 = (x * yn - xn * y).sum(-1).abs()
    perimeter = ((xn - x).square() + (yn - y).square()).sqrt().sum(-1)
    tol = 64.0 * torch.finfo(x.dtype).eps
    return area2 <= tol * perimeter.square()


def _poly_sep_core(ax: Tensor, ay: Tensor, bx: Tensor, by: Tensor) -> Tensor:
    """Signed SAT separation of convex polygons, vertices on the last dim, ``(..., N)``.

    Axes: the unit edge normals of both polygons; where either polygon has zero area
    (points, segments), also the direction between the vertex means, which the edge normals
    of a point or a segment lack (collinear segments, a point beyond a segment's end).
    Extra axes never change an overlap's depth (the minimum over all directions is attained
    at an edge normal) and only tighten a separation's lower bound.
    """
    # Normals and degeneracy of each polygon from its own vertices only, so the axis set
    # does not depend on the argument order (a 1e-17 edge must not survive one centring and
    # vanish in the other).
    nax, nay, va = _edge_normals(ax, ay)
    nbx, nby, vb = _edge_normals(bx, by)
    oax, oay = ax.mean(-1, keepdim=True), ay.mean(-1, keepdim=True)
    obx, oby = bx.mean(-1, keepdim=True), by.mean(-1, keepdim=True)
    degenerate = _is_degenerate(ax - oax, ay - oay) | _is_degenerate(bx - obx, by - oby)
    degenerate = degenerate.unsqueeze(-1)
    ax, ay, bx, by = ax - oax, ay - oay, bx - oax, by - oay
    dx, dy = obx - oax, oby - oay
    d2 = dx * dx + dy * dy
    tiny = torch.finfo(ax.dtype).tiny
    inv = torch.rsqrt(d2.clamp(min=tiny))
    vd = degenerate & (d2 > tiny)
    shape = torch.broadcast_shapes(nax.shape[:-1], nbx.shape[:-1], vd.shape[:-1])
    ux = torch.cat([t.expand(*shape, -1) for t in (nax, nbx, dx * inv)], dim=-1)
    uy = torch.cat([t.expand(*shape, -1) for t in (nay, nby, dy * inv)], dim=-1)
    valid = torch.cat([t.expand(*shape, -1) for t in (va, vb, vd)], dim=-1)
    ux, uy = ux.unsqueeze(-1), uy.unsqueeze(-1)  # (..., K, 1)
    pa = ux * ax.unsqueeze(-2) + uy * ay.unsqueeze(-2)  # (..., K, N)
    pb = ux * bx.unsqueeze(-2) + uy * by.unsqueeze(-2)  # (..., K, M)
    gap = torch.maximum(pb.amin(-1) - pa.amax(-1), pa.amin(-1) - pb.amax(-1))
    gap = torch.where(valid, gap, torch.full_like(gap, -math.inf))
    sep = gap.amax(-1)
    # No axis at all: two coincident points (or vertex means), which touch.
    return torch.where(torch.isneginf(sep), torch.zeros_like(sep), sep)


def _poly_sep_rows(ar: Tensor, br: Tensor) -> Tensor:
    """Kernel on vertex-major rows: ``ar`` (2N, ...), ``br`` (2M, ...) -> (...).

    The same computation as :func:`_poly_sep_core`, unrolled over the (static) vertices so
    that the compiler emits one vectorised pointwise loop over the pairs.
    """
    rows_a, rows_b = ar.unbind(0), br.unbind(0)
    tiny = torch.finfo(ar.dtype).tiny
    tol = 64.0 * torch.finfo(ar.dtype).eps

    def normals(
        x: list[Tensor], y: list[Tensor]
    ) -> tuple[list[tuple[Tensor, Tensor, Tensor]], Tensor, Tensor, Tensor]:
        # From the polygon's own vertices only, as in _poly_sep_core.
        out = []
        mx, my = sum(x[1:], x[0]) / len(x), sum(y[1:], y[0]) / len(y)
        area2 = torch.zeros_like(x[0])
        perimeter = torch.zeros_like(x[0])
        for i in range(len(x)):
            j = (i + 1) % len(x)
            ex, ey = x[j] - x[i], y[j] - y[i]
            len2 = ex * ex + ey * ey
            inv = torch.rsqrt(len2.clamp(min=tiny))
            out.append((ey * inv, -ex * inv, len2 > tiny))
            area2 = area2 + ((x[i] - mx) * (y[j] - my) - (x[j] - mx) * (y[i] - my))
            perimeter = perimeter + len2.sqrt()
        return out, area2.abs() <= tol * perimeter * perimeter, mx, my

    axes_a, degenerate_a, ox, oy = normals(list(rows_a[0::2]), list(rows_a[1::2]))
    axes_b, degenerate_b, mbx, mby = normals(list(rows_b[0::2]), list(rows_b[1::2]))
    ax = [r - ox for r in rows_a[0::2]]
    ay = [r - oy for r in rows_a[1::2]]
    bx = [r - ox for r in rows_b[0::2]]
    by = [r - oy for r in rows_b[1::2]]
    dx, dy = mbx - ox, mby - oy
    d2 = dx * dx + dy * dy
    inv = torch.rsqrt(d2.clamp(min=tiny))
    axes = [*axes_a, *axes_b, (dx * inv, dy * inv, (degenerate_a | degenerate_b) & (d2 > tiny))]
    sep = torch.full_like(ox, -math.inf)
    for ux, uy, valid in axes:
        pa = [ux * x + uy * y for x, y in zip(ax, ay, strict=True)]
        pb = [ux * x + uy * y for x, y in zip(bx, by, strict=True)]
        min_a, max_a, min_b, max_b = pa[0], pa[0], pb[0], pb[0]
        for p in pa[1:]:
            min_a, max_a = torch.minimum(min_a, p), torch.maximum(max_a, p)
        for p in pb[1:]:
            min_b, max_b = torch.minimum(min_b, p), torch.maximum(max_b, p)
        gap = torch.maximum(min_b - max_a, min_a - max_b)
        sep = torch.where(valid, torch.maximum(sep, gap), sep)
    return torch.where(torch.isneginf(sep), torch.zeros_like(sep), sep)


# --------------------------------------------------------------------------- fast path
#
# (The float32 box forward runs in the C kernels of ``_native`` where they apply; what
# follows is the compiled chunk path for everything else.)
#
# Each kernel takes one chunk of ``_CONFIG.chunk`` pairs in the caller's interleaved
# layout and is compiled once for that static size (per dtype and vertex count), so a
# chunk costs one compiled call. Inside, the compiler transposes the chunk to field-major
# rows with 16 x 16 register transposes and then runs one vectorised loop over the pairs.
# The rows are also returned, only so that they are materialised: inlined into the loop,
# the interleaved loads become per-lane gathers, 2.5x slower (measured). Blocks of
# broadcast operands and the short last blocks of multi-dimensional batches are copied into
# a zero-initialised staging chunk; a 1-D batch ends with its last full window instead.
#
# The box separation and mask kernels transpose tile by tile, ``(C, 5) -> (C / T, 5, T)``
# with ``T = _TILE`` pairs, so the five rows of a tile lie next to each other. Whole-chunk
# rows ``(5, C)`` start 256 KB apart, in the same cache sets, and the ten input streams of
# the pair loop evict each other: the tiled kernels are 1.2-1.3x faster from memory
# (paired A/B in one process, 1e6 float32 pairs, one thread). The gradient and polygon
# kernels were slower tiled (0.8x and 0.86x), so they keep whole rows.

_TILE = 64


def _tiles(x: Tensor) -> tuple[Tensor, Tensor]:
    """A chunk ``(C, F)`` as contiguous tiles ``(C / T, F, T)`` and their rows ``(F, C / T, T)``.

    ``T = gcd(C, _TILE)``: ``_TILE`` for the configured chunks (tests also use odd ones).
    """
    c, f = x.shape
    t = math.gcd(c, _TILE)
    tiles = x.view(c // t, t, f).transpose(1, 2).contiguous()
    return tiles, tiles.transpose(0, 1)


def _box_sep_chunk(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Signed separation of one chunk: ``a``, ``b`` (C, 5) -> (C,), plus the tiles."""
    (at, ar), (bt, br) = _tiles(a), _tiles(b)
    return _box_sep_rows(ar, br).flatten(), at, bt


def _mask_bytes(sep: Tensor) -> Tensor:
    """``sep <= 0`` as uint8 0/1 (a bool store is ~3x slower in the compiled kernels)."""
    return torch.where(sep <= 0, 1, 0).to(torch.uint8)


def _box_mask_chunk(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``_box_sep_chunk <= 0`` as uint8 (C,)."""
    sep, at, bt = _box_sep_chunk(a, b)
    return _mask_bytes(sep), at, bt


def _box_grad_chunk(a: Tensor, b: Tensor, grad: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Input gradients of one chunk, interleaved like the inputs: (C, 5) each, plus rows."""
    ar, br = a.t().contiguous(), b.t().contiguous()
    ga, gb = _box_grad_rows(ar, br, grad)
    return torch.stack(ga.unbind(0), -1), torch.stack(gb.unbind(0), -1), ar, br


def _poly_sep_chunk(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Polygon separation of one chunk: ``a`` (C, N, 2), ``b`` (C, M, 2) -> (C,), rows."""
    ar, br = a.flatten(1).t().contiguous(), b.flatten(1).t().contiguous()
    return _poly_sep_rows(ar, br), ar, br


def _poly_mask_chunk(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``_poly_sep_chunk <= 0`` as uint8 (C,)."""
    sep, ar, br = _poly_sep_chunk(a, b)
    return _mask_bytes(sep), ar, br


_KERNELS.update(
    box_grad=_box_grad_chunk,
    box_mask=_box_mask_chunk,
    box_sep=_box_sep_chunk,
    poly_mask=_poly_mask_chunk,
    poly_sep=_poly_sep_chunk,
)


def _blocks(shape: tuple[int, ...], chunk: int) -> Iterator[tuple[tuple[int | slice, ...], int]]:
    """``(index, skip)`` pairs covering ``shape`` in row-major order, each <= ``chunk`` elements.

    Each index is a prefix of integers and one slice, so a block of an expanded view is a
    view (copied only into the staging chunk). The first ``skip`` elements of a block were
    covered by the previous one: a 1-D ``shape`` of at least ``chunk`` elements ends with
    the last full ``chunk`` window instead of a short block, so no pair needs staging.
    """
    numel = math.prod(shape)
    if numel <= chunk or not shape:
        yield (), 0
        return
    if len(shape) == 1:
        for r0 in range(0, numel, chunk):
            start = min(r0, numel - chunk)
            yield (slice(start, start + chunk),), r0 - start
        return
    j = len(shape)
    while j > 0 and math.prod(shape[j - 1 :]) <= chunk:
        j -= 1
    # shape[j:] fits in a chunk, shape[j - 1:] does not (j >= 1).
    inner = math.prod(shape[j:])
    rows = max(1, chunk // inner)
    for prefix in itertools.product(*(range(n) for n in shape[: j - 1])):
        for r0 in range(0, shape[j - 1], rows):
            yield (*prefix, slice(r0, min(r0 + rows, shape[j - 1]))), 0


def _flat_operands(
    a: Tensor, b: Tensor, batch: torch.Size, tail_a: int, tail_b: int
) -> tuple[Tensor, Tensor, tuple[int, ...]]:
    """Expanded operands; flattened to one pair dim when neither needs broadcasting."""
    a = a.expand(*batch, *a.shape[a.dim() - tail_a :])
    b = b.expand(*batch, *b.shape[b.dim() - tail_b :])
    full = all(s != 0 for s in a.stride()[: len(batch)]) and all(
        s != 0 for s in b.stride()[: len(batch)]
    )
    if full and len(batch) != 1:
        n = math.prod(batch)
        a = a.reshape(n, *a.shape[len(batch) :])
        b = b.reshape(n, *b.shape[len(batch) :])
        return a, b, (n,)
    return a, b, tuple(batch)


class _Stage:
    """Presents blocks of ``x`` (``(..., *tail)``) as static ``(chunk, *tail)`` chunks."""

    def __init__(self, x: Tensor, tail: int, size: int) -> None:
        self.x = x.detach()  # a tensor that requires grad would be a second compiled graph
        self.tail = tuple(x.shape[x.dim() - tail :])
        self.size = size
        self.buffer: Tensor | None = None

    def chunk(self, index: tuple[int | slice, ...], n: int) -> Tensor:
        block = self.x[index]
        size = self.size
        if n == size and block.is_contiguous():
            return block.view(size, *self.tail)
        if self.buffer is None:  # zeros: the padding rows are computed, then dropped
            self.buffer = self.x.new_zeros((size, *self.tail))
        self.buffer[:n].view(block.shape).copy_(block)
        return self.buffer


def _chunked_pairs(
    kernel: str, a: Tensor, b: Tensor, batch: torch.Size, tail_a: int, tail_b: int
) -> Tensor:
    """Run a pair kernel over static chunks of the broadcast batch; ``batch``-shaped output.

    ``*_mask`` kernels give a bool result, the others one in the operands' dtype.
    """
    a, b, shape = _flat_operands(a, b, batch, tail_a, tail_b)
    mask = kernel.endswith("_mask")
    out = torch.empty(shape, dtype=torch.bool if mask else a.dtype, device=a.device)
    target = out.view(torch.uint8) if mask else out
    size = _CONFIG.poly_chunk if kernel.startswith("poly") else _CONFIG.chunk
    stage_a, stage_b = _Stage(a, tail_a, size), _Stage(b, tail_b, size)
    for index, skip in _blocks(shape, size):
        dst = target[index]
        n = dst.numel()
        if n == 0:
            continue
        result = _kernel(kernel, stage_a.chunk(index, n), stage_b.chunk(index, n))[0]
        dst.view(-1)[skip:].copy_(result[skip:n])
    return out.view(batch)


class _BoxSeparationFn(torch.autograd.Function):
    """Chunked box separation with a closed-form, chunked backward."""

    @staticmethod
    def forward(ctx: Any, a: Tensor, b: Tensor) -> Tensor:
        batch = torch.broadcast_shapes(a.shape[:-1], b.shape[:-1])
        ctx.save_for_backward(a, b)
        with torch.no_grad():
            out = _fast_box_pairs(a, b, batch, mask=False)
        assert out is not None  # applied only where the fast path runs
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, Tensor | None]:
        a, b = ctx.saved_tensors
        need_a, need_b = ctx.needs_input_grad
        batch = grad.shape
        ea, eb, shape = _flat_operands(a, b, batch, 1, 1)
        g = grad.reshape(shape)
        grad_a = torch.empty((*shape, 5), dtype=a.dtype, device=a.device)
        grad_b = torch.empty((*shape, 5), dtype=a.dtype, device=a.device)
        size = _CONFIG.chunk
        stage_a, stage_b, stage_g = _Stage(ea, 1, size), _Stage(eb, 1, size), _Stage(g, 0, size)
        for index, skip in _blocks(shape, size):
            dst_a, dst_b = grad_a[index], grad_b[index]
            n = dst_a.numel() // 5
            if n == 0:
                continue
            chunks = (stage_a.chunk(index, n), stage_b.chunk(index, n), stage_g.chunk(index, n))
            ga, gb = _kernel("box_grad", *chunks)[:2]
            dst_a.view(n, 5)[skip:].copy_(ga[skip:n])
            dst_b.view(n, 5)[skip:].copy_(gb[skip:n])
        out_a = grad_a.view(*batch, 5).sum_to_size(a.shape) if need_a else None
        out_b = grad_b.view(*batch, 5).sum_to_size(b.shape) if need_b else None
        return out_a, out_b


def _fast_box_pairs(a: Tensor, b: Tensor, batch: torch.Size, *, mask: bool) -> Tensor | None:
    """Separations or masks by the fastest path that applies; ``None``: use the reference.

    The C kernels (float32, layouts of up to eight strided dims, from
    ``min_native_pairs``), else the compiled chunk kernels (from ``min_pairs``).
    """
    n = math.prod(batch)
    if _use_fast_path(n, a.device, kind="native"):
        out = _native.box_pairs(a, b, batch, mask=mask)
        if out is not None:
            return out
    if _use_fast_path(n, a.device):
        return _chunked_pairs("box_mask" if mask else "box_sep", a, b, batch, 1, 1)
    return None


def _prepare_boxes(boxes_a: Tensor, boxes_b: Tensor) -> tuple[Tensor, Tensor, torch.Size]:
    dims = Dims()
    _check_boxes(dims, "boxes_a", boxes_a)
    _check_boxes(dims, "boxes_b", boxes_b)
    check_same_device("boxes_a", boxes_a, boxes_b=boxes_b)
    batch = _broadcast("boxes_a", boxes_a.shape[:-1], "boxes_b", boxes_b.shape[:-1])
    dtype = compute_dtype(boxes_a, boxes_b)
    return boxes_a.to(dtype), boxes_b.to(dtype), batch


def box_separation(boxes_a: Tensor, boxes_b: Tensor) -> Tensor:
    """Signed SAT separation of two sets of oriented boxes (closed form, 2 + 2 axes).

    The half-extent of box b on a unit axis u is ``l_b/2 |u . dir_b| + w_b/2 |u . n_b|``,
    so no corner is formed. Zero length or width boxes behave as segments (or points).
    Lengths and widths are expected non-negative (not checked: that would need a sync).

    Args:
        boxes_a: ``(x, y, length, width, heading)`` boxes.
        boxes_b: boxes, broadcast against ``boxes_a`` over the leading dims.

    Returns:
        The largest interval gap over the four box axes: ``> 0`` separated (a lower bound
        of the distance, metres), ``<= 0`` overlapping with ``-value`` the penetration
        depth. Differentiable with respect to every box parameter (finite gradients
        everywhere). float16/bfloat16 are computed and returned in float32.

    Shape:
        boxes_a: (..., 5), boxes_b: (..., 5) -> broadcast(...).
    """
    a, b, batch = _prepare_boxes(boxes_a, boxes_b)
    if torch.is_grad_enabled() and (a.requires_grad or b.requires_grad):
        if _use_fast_path(math.prod(batch), a.device):
            out = _BoxSeparationFn.apply(a, b)
            assert isinstance(out, Tensor)
            return out
    else:
        with torch.no_grad():
            fast = _fast_box_pairs(a, b, batch, mask=False)
        if fast is not None:
            return fast
    return _box_sep_fields(*a.unbind(-1), *b.unbind(-1)).expand(batch)


def box_overlap(boxes_a: Tensor, boxes_b: Tensor) -> Tensor:
    """Whether oriented boxes overlap: ``box_separation(...) <= 0`` (touching overlaps).

    Args:
        boxes_a: ``(x, y, length, width, heading)`` boxes.
        boxes_b: boxes, broadcast against ``boxes_a`` over the leading dims.

    Returns:
        Bool tensor, True where the boxes intersect (as ``shapely.intersects``); computed
        without gradient.

    Shape:
        boxes_a: (..., 5), boxes_b: (..., 5) -> broadcast(...).
    """
    a, b, batch = _prepare_boxes(boxes_a, boxes_b)
    with torch.no_grad():
        fast = _fast_box_pairs(a, b, batch, mask=True)
        if fast is not None:
            return fast
        return _box_sep_fields(*a.unbind(-1), *b.unbind(-1)).expand(batch) <= 0


def _prepare_polygons(poly_a: Tensor, poly_b: Tensor) -> tuple[Tensor, Tensor, torch.Size]:
    dims = Dims()
    dims.check("poly_a", poly_a, "... N 2")
    dims.check("poly_b", poly_b, "... M 2")
    for name, p in (("poly_a", poly_a), ("poly_b", poly_b)):
        check_floating(name, p)
        if p.shape[-2] == 0:
            raise ValueError(f"`{name}` must have at least one vertex, got {tuple(p.shape)}")
    check_same_device("poly_a", poly_a, poly_b=poly_b)
    batch = _broadcast("poly_a", poly_a.shape[:-2], "poly_b", poly_b.shape[:-2])
    dtype = compute_dtype(poly_a, poly_b)
    return poly_a.to(dtype), poly_b.to(dtype), batch


def sat_separation(poly_a: Tensor, poly_b: Tensor) -> Tensor:
    """Signed SAT separation of convex polygons (any vertex count, either winding).

    Args:
        poly_a: convex polygons, vertices in order (clockwise or counter-clockwise);
            repeated vertices (zero-length edges) are ignored, so points (N = 1) and
            segments (N = 2) are accepted.
        poly_b: convex polygons, broadcast against ``poly_a`` over the leading dims.

    Returns:
        The largest interval gap over the unit edge normals of both polygons: ``> 0``
        separated (a lower bound of the distance), ``<= 0`` overlapping with ``-value`` the
        penetration depth. Differentiable with respect to every vertex (finite gradients).
        Centres are made relative to ``poly_a``'s vertex mean before projecting.

    Note:
        Non-convex polygons are undefined input: projections of a concave polygon are
        those of its convex hull and the hull's bridging edges give no axis, so a box
        inside an L-shape's notch reads as overlapping, and shapes whose hulls are apart
        can too. Convexity is not checked (that would need a data-dependent test, i.e. a
        host sync); split concave shapes into convex parts and take the minimum.

    Shape:
        poly_a: (..., N, 2), poly_b: (..., M, 2) -> broadcast(...).
    """
    a, b, batch = _prepare_polygons(poly_a, poly_b)
    needs_grad = torch.is_grad_enabled() and (a.requires_grad or b.requires_grad)
    if not needs_grad and _use_fast_path(math.prod(batch), a.device, kind="poly"):
        with torch.no_grad():
            return _chunked_pairs("poly_sep", a, b, batch, 2, 2)
    sep = _poly_sep_core(a[..., 0], a[..., 1], b[..., 0], b[..., 1])
    return sep.expand(batch)


def sat_overlap(poly_a: Tensor, poly_b: Tensor) -> Tensor:
    """Whether convex polygons overlap: ``sat_separation(...) <= 0`` (touching overlaps).

    Args:
        poly_a: convex polygons (see :func:`sat_separation`).
        poly_b: convex polygons, broadcast against ``poly_a`` over the leading dims.

    Returns:
        Bool tensor, True where the polygons intersect; computed without gradient.

    Shape:
        poly_a: (..., N, 2), poly_b: (..., M, 2) -> broadcast(...).
    """
    a, b, batch = _prepare_polygons(poly_a, poly_b)
    with torch.no_grad():
        if _use_fast_path(math.prod(batch), a.device, kind="poly"):
            return _chunked_pairs("poly_mask", a, b, batch, 2, 2)
        return _poly_sep_core(a[..., 0], a[..., 1], b[..., 0], b[..., 1]).expand(batch) <= 0


# --------------------------------------------------------------------------- trajectories

#: Default ``min_step``: 5 cm. Planners emit waypoints every 0.1-0.5 s, so this is a speed
#: of 0.1-0.5 m/s; below it, centimetre regression/tracking jitter dominates the offset
#: (1 cm of noise on a 5 cm step already tilts the heading by ~11 degrees), and a parked
#: or creeping car should keep its yaw.
_DEFAULT_MIN_STEP = 0.05


def trajectory_headings(
    traj: Tensor,
    start_xy: Tensor,
    start_heading: Tensor,
    *,
    min_step: float = _DEFAULT_MIN_STEP,
) -> Tensor:
    """Heading of every step of a trajectory from its offset to the previous point.

    The first step's offset is taken from ``start_xy``. Offsets shorter than ``min_step``
    (or non-finite) keep the previous heading, starting from ``start_heading``, so a
    stationary car keeps its yaw (a forward fill through ``cummax``, no loop over T).
    Reversing gives the heading of the motion (a car backing up is seen turned around).

    Args:
        traj: future positions, metres.
        start_xy: position before the first step (e.g. the current position).
        start_heading: current heading, radians.
        min_step: shortest offset (metres) that defines a heading; default 5 cm.

    Returns:
        Headings in radians, in ``(-pi, pi]`` where computed from offsets, in the compute
        dtype. Differentiable with respect to ``traj``, ``start_xy`` and
        ``start_heading`` (finite gradients).

    Shape:
        traj: (..., T, 2), start_xy: (..., 2), start_heading: (...) -> (..., T), leading
        dims broadcast.
    """
    dims = Dims()
    dims.check("traj", traj, "... T 2")
    dims.check("start_xy", start_xy, "... 2")
    if not isinstance(start_heading, Tensor):
        raise TypeError(
            f"`start_heading` must be a torch.Tensor, got {type(start_heading).__name__}"
        )
    for name, t in (("traj", traj), ("start_xy", start_xy), ("start_heading", start_heading)):
        check_floating(name, t)
    check_same_device("traj", traj, start_xy=start_xy, start_heading=start_heading)
    if not (isinstance(min_step, (int, float)) and min_step >= 0):
        raise ValueError(f"`min_step` must be a non-negative number, got {min_step!r}")
    batch = _broadcast("traj", traj.shape[:-2], "start_xy", start_xy.shape[:-1])
    batch = _broadcast("traj", batch, "start_heading", start_heading.shape)
    dtype = compute_dtype(traj, start_xy, start_heading)
    steps = traj.shape[-2]
    traj = traj.to(dtype).expand(*batch, steps, 2)
    start_xy = start_xy.to(dtype).expand(*batch, 2)
    start_heading = start_heading.to(dtype).expand(batch)
    ox, oy, _, valid = _step_offsets(
        traj[..., 0], traj[..., 1], start_xy[..., 0], start_xy[..., 1], min_step
    )
    raw = torch.atan2(torch.where(valid, oy, 0.0), torch.where(valid, ox, 1.0))
    candidates = torch.cat([start_heading.unsqueeze(-1), raw], dim=-1)  # (..., T + 1)
    return torch.gather(candidates, -1, _last_valid_step(valid))


def _shift_in(head: Tensor, x: Tensor, dim: int) -> Tensor:
    """``x`` moved ``k = head.shape[dim]`` steps later along ``dim``, ``head`` filling the start.

    ``[head_0, ..., head_{k-1}, x_0, ..., x_{T-k-1}]``: the same length as ``x`` when
    ``T >= k`` (just ``head`` otherwise, which broadcasts against an empty ``x``).
    """
    keep = max(x.shape[dim] - head.shape[dim], 0)
    return torch.cat([head, x.narrow(dim, 0, keep)], dim=dim)


def _step_offsets(
    x: Tensor, y: Tensor, start_x: Tensor, start_y: Tensor, min_step: float, dim: int = -1
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Per-step offsets from coordinates (time on ``dim``) and the start: ``ox, oy, len2, valid``.

    ``valid`` marks offsets that define a heading (finite, at least ``min_step`` long).
    The outputs are contiguous: elementwise transcendental kernels run ~10x slower on
    strided views such as ``off[..., 0]`` than on contiguous tensors.
    """
    ox = x - _shift_in(start_x.unsqueeze(dim), x, dim)
    oy = y - _shift_in(start_y.unsqueeze(dim), y, dim)
    len2 = ox * ox + oy * oy
    valid = torch.isfinite(len2) & (len2 >= min_step * min_step) & (len2 > 0)
    return ox, oy, len2, valid


def _last_valid_step(valid: Tensor, dim: int = -1) -> Tensor:
    """Index into ``[start, step 1, ..., step T]`` (along ``dim``) of the last valid step so far.

    A forward fill: 0 (the start) until the first valid step. Computed as an inclusive
    prefix maximum of ``t * valid_t`` by doubling (Hillis-Steele: ``ceil(log2 T)``
    shift-and-max passes over the whole tensor, no loop over the steps); on a time-major
    layout each pass is one contiguous kernel, 3x faster than ``torch.cummax`` there.
    """
    steps = valid.shape[dim]
    shape = [1] * valid.dim()
    shape[dim] = steps
    step_index = torch.arange(1, steps + 1, device=valid.device).view(shape)
    last = torch.where(valid, step_index, 0)
    shift = 1
    while shift < steps:
        pad = list(last.shape)
        pad[dim] = shift
        last = torch.maximum(last, _shift_in(last.new_zeros(pad), last, dim))
        shift *= 2
    return last


def _trajectory_directions(
    x: Tensor,
    y: Tensor,
    start_x: Tensor,
    start_y: Tensor,
    start_heading: Tensor,
    min_step: float = _DEFAULT_MIN_STEP,
    dim: int = -1,
) -> tuple[Tensor, Tensor]:
    """Unit heading vectors ``(cos, sin)`` of :func:`trajectory_headings`, no atan2.

    Same rule from coordinates ``x, y`` (time on ``dim``) and the start (the other dims):
    each step's direction is its normalised offset; short or non-finite offsets keep the
    previous direction, starting from ``start_heading``. Used for masks (no gradient
    needed).
    """
    ox, oy, len2, valid = _step_offsets(x, y, start_x, start_y, min_step, dim)
    inv = torch.rsqrt(torch.where(valid, len2, 1.0))
    idx = _last_valid_step(valid, dim)
    c = torch.cat([torch.cos(start_heading).unsqueeze(dim), torch.where(valid, ox * inv, 1.0)], dim)
    s = torch.cat([torch.sin(start_heading).unsqueeze(dim), torch.where(valid, oy * inv, 0.0)], dim)
    return torch.gather(c, dim, idx), torch.gather(s, dim, idx)


def _trajectory_overlap_eager(
    ax: Tensor,
    ay: Tensor,
    ex: Tensor,
    ey: Tensor,
    a_start: Tensor,
    e_start: Tensor,
    a_size: Tensor,
    e_size: Tensor,
) -> tuple[Tensor]:
    """Step-wise overlap of the ego's and the agents' trajectory boxes, time-major.

    Args:
        ax: (T, B, M, A) agent centres, x (non-finite steps never overlap; the steps
            after them keep the last good heading).
        ay: (T, B, M, A) agent centres, y.
        ex: (T, B) ego centres, x (non-finite steps never overlap).
        ey: (T, B) ego centres, y.
        a_start: (3, B, M, A) agent start ``x, y, heading``.
        e_start: (3, B) ego start ``x, y, heading``.
        a_size: (2, B, A) agent ``length, width`` (finite, non-negative).
        e_size: (2, B) ego ``length, width``.

    Returns:
        ``(overlap,)``, (T, B, M, A) bool: the boxes of :func:`trajectory_boxes` intersect.
    """
    agent_ok = torch.isfinite(ax) & torch.isfinite(ay)
    ego_ok = torch.isfinite(ex) & torch.isfinite(ey)
    ac, as_ = _trajectory_directions(ax, ay, a_start[0], a_start[1], a_start[2], dim=0)
    ex0, ey0 = torch.nan_to_num(ex), torch.nan_to_num(ey)
    ec, es = _trajectory_directions(ex0, ey0, e_start[0], e_start[1], e_start[2], dim=0)
    dx = torch.where(agent_ok, ax, 0.0) - ex0[:, :, None, None]
    dy = torch.where(agent_ok, ay, 0.0) - ey0[:, :, None, None]
    sep = _box_sep_dirs(
        dx,
        dy,
        e_size[0, None, :, None, None],  # (1, B, 1, 1)
        e_size[1, None, :, None, None],
        ec[:, :, None, None],  # (T, B, 1, 1)
        es[:, :, None, None],
        a_size[0, None, :, None],  # (1, B, 1, A)
        a_size[1, None, :, None],
        ac,
        as_,
    )
    return ((sep <= 0) & agent_ok & ego_ok[:, :, None, None],)


_KERNELS["trajectory_overlap"] = _trajectory_overlap_eager
_AUTO_DYNAMIC.add("trajectory_overlap")


def _trajectory_overlap(*args: Tensor) -> Tensor:
    """:func:`_trajectory_overlap_eager` (same arguments), fused for CPU inputs.

    At VAD scale (57,600 box pairs) the eager version is ~40 small kernels, each bound by
    reading and writing its operands. float32 runs in one C pass (``_native``: agents in
    tiles of 64, their headings carried from step to step in registers); otherwise, for
    large inputs, in one loop compiled by ``torch.compile`` (measured 2.3-2.5 ms -> 0.6
    ms, one thread), specialised to the first shape and made dynamic on the first other
    shape (automatic dynamic shapes).
    """
    ax = args[0]
    if _use_fast_path(ax.numel(), ax.device, kind="native"):
        out = _native.trajectory_overlap(*args, min_step=_DEFAULT_MIN_STEP)
        if out is not None:
            return out
    return _fused("trajectory_overlap", ax.numel(), ax.device, *args)[0]


def trajectory_boxes(
    traj: Tensor,
    size: Tensor,
    start_xy: Tensor,
    start_heading: Tensor,
    *,
    min_step: float = _DEFAULT_MIN_STEP,
) -> Tensor:
    """Oriented boxes along a trajectory, headings from :func:`trajectory_headings`.

    Args:
        traj: future positions (box centres), metres.
        size: ``(length, width)`` of the object, metres.
        start_xy: position before the first step.
        start_heading: current heading, radians.
        min_step: shortest offset (metres) that defines a heading.

    Returns:
        ``(x, y, length, width, heading)`` boxes per step, in the compute dtype.

    Shape:
        traj: (..., T, 2), size: (..., 2), start_xy: (..., 2), start_heading: (...)
        -> (..., T, 5), leading dims broadcast.
    """
    Dims().check("size", size, "... 2")
    check_floating("size", size)
    check_same_device("traj", traj, size=size)
    heading = trajectory_headings(traj, start_xy, start_heading, min_step=min_step)
    batch = _broadcast("traj", heading.shape[:-1], "size", size.shape[:-1])
    steps = traj.shape[-2]
    xy = traj.to(heading.dtype).expand(*batch, steps, 2)
    wl = size.to(heading.dtype).unsqueeze(-2).expand(*batch, steps, 2)
    return torch.cat([xy, wl, heading.expand(*batch, steps).unsqueeze(-1)], dim=-1)
