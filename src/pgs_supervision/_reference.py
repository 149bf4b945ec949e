"""The eager reference of every kernel: device-neutral PyTorch, chunked, the tests' oracle.

Each function here is the definition that the fast kernels (``_cpu_kernels.c`` on CPU,
``_triton.py`` on CUDA) implement; ``_ops`` runs it on devices and dtypes without a fast
kernel, and when ``PGS_KERNELS=reference`` is set. Work is split into blocks of at most
``_BLOCK`` outputs, so the temporaries of a call stay a small, fixed multiple of one block
(a few MB) instead of ~20 float temporaries per pair of the whole input.

The formulas (see :mod:`pgs_supervision.sat` for the conventions):

- box separation: the largest of the four interval gaps over the two rectangles' axes,
  from the centre offset, the unit heading vectors and the half extents (no corners);
  NaN if any gap is NaN. Its gradient, here by autograd, flows through the *first* axis
  attaining the maximum (the fast kernels use the same rule), and ``d|x|/dx = sign(x)``.
- headings of trajectory steps: each step's offset from the previous point (the first
  from the start position) when finite and at least ``min_step`` long, else the previous
  heading, from the start heading on.
"""

from __future__ import annotations

import contextlib
import itertools
import math
from collections.abc import Callable, Iterator, Sequence

import torch
from torch import Tensor

#: Outputs per block of the chunked reference (2**16: ~6 MB of float32 temporaries).
_BLOCK = 1 << 16


def blocks(shape: tuple[int, ...], size: int = _BLOCK) -> Iterator[tuple[int | slice, ...]]:
    """Index tuples covering ``shape`` in row-major order, each at most ``size`` elements.

    Each index is a prefix of integers and one slice, so a block of an expanded
    (broadcast) view is a view too: nothing is copied to form it.
    """
    if math.prod(shape) <= size or not shape:
        yield (slice(None),) * len(shape)
        return
    j = len(shape)
    while j > 0 and math.prod(shape[j - 1 :]) <= size:
        j -= 1
    # shape[j:] fits in a block, shape[j - 1:] does not (j >= 1).
    rows = max(1, size // math.prod(shape[j:]))
    for prefix in itertools.product(*(range(n) for n in shape[: j - 1])):
        for r0 in range(0, shape[j - 1], rows):
            yield (*prefix, slice(r0, min(r0 + rows, shape[j - 1])))


# Every autograd dispatch key (one per backend) and ADInplaceOrView, which a dispatch mode's
# redispatch excludes (see :func:`vjp`).
_AUTOGRAD_KEYS = torch._C.DispatchKeySet(torch._C.DispatchKey.ADInplaceOrView)
for _name in dir(torch._C.DispatchKey):
    if _name.startswith("Autograd") and _name != "Autograd":  # "Autograd" is an alias
        _AUTOGRAD_KEYS = _AUTOGRAD_KEYS | torch._C.DispatchKeySet(
            getattr(torch._C.DispatchKey, _name)
        )


@contextlib.contextmanager
def _autograd_in_kernel() -> Iterator[None]:
    """Grad mode on and the autograd dispatch keys not excluded, inside an op's kernel.

    A kernel runs below autograd; where a ``TorchDispatchMode`` (``SchemaCheckMode``,
    ``FlopCounterMode``, ...) redispatched the op, every key above Python is excluded too,
    autograd's included (``torch.func.vjp`` fails there as well).
    """
    exclude = torch._C._dispatch_tls_local_exclude_set()
    include = torch._C._dispatch_tls_local_include_set()
    with torch._C._ForceDispatchKeyGuard(include, exclude - _AUTOGRAD_KEYS), torch.enable_grad():
        yield


def vjp(fn: Callable[..., Tensor], primals: Sequence[Tensor], cotangent: Tensor) -> list[Tensor]:
    """Gradients of ``sum(cotangent * fn(*primals))`` by autograd (usable inside a kernel).

    The reference's gradient ops differentiate their formula rather than a second,
    hand-derived one. A primal the value does not depend on gets zeros.
    """
    with _autograd_in_kernel():
        leaves = [p.detach().requires_grad_() for p in primals]  # views stay views
        grads = torch.autograd.grad(fn(*leaves), leaves, cotangent, allow_unused=True)
    return [torch.zeros_like(p) if g is None else g for p, g in zip(primals, grads, strict=True)]


# --------------------------------------------------------------------------- boxes


def box_sep_dirs(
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
    """Signed separation of rectangles from the centre offset ``b - a`` and unit axes.

    The half-extent of box b on a unit axis u is ``l_b/2 |u . dir_b| + w_b/2 |u . n_b|``;
    the dot products between the two boxes' axes are ``+-cos`` and ``+-sin`` of the
    relative heading, so no corner is formed. Broadcasting, elementwise.
    """
    c = (ca * cb + sa * sb).abs()  # |cos(hb - ha)|
    s = (ca * sb - sa * cb).abs()  # |sin(hb - ha)|
    la, wa, lb, wb = 0.5 * la, 0.5 * wa, 0.5 * lb, 0.5 * wb
    g1 = (dx * ca + dy * sa).abs() - la - lb * c - wb * s
    g2 = (dy * ca - dx * sa).abs() - wa - lb * s - wb * c
    g3 = (dx * cb + dy * sb).abs() - lb - la * c - wa * s
    g4 = (dy * cb - dx * sb).abs() - wb - la * s - wa * c
    top = torch.maximum(torch.maximum(g1, g2), torch.maximum(g3, g4))  # NaN if any is NaN
    # The same value, selected so that autograd takes the first maximal gap only
    # (torch.maximum would split a tie's gradient in halves).
    first = torch.where(g1 >= top, g1, torch.where(g2 >= top, g2, torch.where(g3 >= top, g3, g4)))
    return torch.where(torch.isnan(top), top, first)


def box_sep_fields(a: Tensor, b: Tensor) -> Tensor:
    """Signed separation of ``(x, y, length, width, heading)`` boxes, broadcasting, unchunked."""
    xa, ya, la, wa, ha = a.unbind(-1)
    xb, yb, lb, wb, hb = b.unbind(-1)
    return box_sep_dirs(
        xb - xa, yb - ya, la, wa, torch.cos(ha), torch.sin(ha), lb, wb, torch.cos(hb), torch.sin(hb)
    )


def _expanded(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor, tuple[int, ...]]:
    batch = tuple(torch.broadcast_shapes(a.shape[:-1], b.shape[:-1]))
    return a.expand(*batch, a.shape[-1]), b.expand(*batch, b.shape[-1]), batch


def box_separation(a: Tensor, b: Tensor) -> Tensor:
    """Separations of box pairs (no gradient), in blocks: (..., 5), (..., 5) -> broadcast(...)."""
    a, b, batch = _expanded(a, b)
    out = torch.empty(batch, dtype=a.dtype, device=a.device)
    with torch.no_grad():
        for index in blocks(batch):
            out[index] = box_sep_fields(a[index], b[index])
    return out


def box_overlap(a: Tensor, b: Tensor) -> Tensor:
    """``box_separation <= 0`` (touching overlaps; NaN does not), in blocks."""
    a, b, batch = _expanded(a, b)
    out = torch.empty(batch, dtype=torch.bool, device=a.device)
    with torch.no_grad():
        for index in blocks(batch):
            out[index] = box_sep_fields(a[index], b[index]) <= 0
    return out


def box_separation_backward(a: Tensor, b: Tensor, grad: Tensor) -> tuple[Tensor, Tensor]:
    """Gradients of ``sum(grad * box_separation(a, b))`` per pair, by autograd, in blocks.

    Autograd of :func:`box_sep_fields` (:func:`vjp`), so the reference has no second,
    hand-derived formula.

    Shape:
        a: (..., 5), b: (..., 5), grad: broadcast(...) -> 2 x (*broadcast(...), 5): the
        gradients of ``a`` and ``b`` per pair (two tensors); the caller sums over the dims
        that ``a`` and ``b`` were broadcast along.
    """
    a, b, batch = _expanded(a, b)
    grad = grad.expand(batch)
    out_a = torch.empty((*batch, 5), dtype=a.dtype, device=a.device)
    out_b = torch.empty((*batch, 5), dtype=a.dtype, device=a.device)
    for index in blocks(batch):
        ga, gb = vjp(box_sep_fields, (a[index], b[index]), grad[index])
        out_a[index] = ga
        out_b[index] = gb
    return out_a, out_b


# --------------------------------------------------------------------------- polygons


def edge_normals(x: Tensor, y: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Unit edge normals of closed polylines ``(..., N)``; zero-length edges are invalid."""
    ex = torch.roll(x, -1, dims=-1) - x
    ey = torch.roll(y, -1, dims=-1) - y
    len2 = ex * ex + ey * ey
    tiny = torch.finfo(x.dtype).tiny
    valid = len2 > tiny
    inv = torch.rsqrt(len2.clamp(min=tiny))  # safe: finite value and gradient at 0
    return ey * inv, -ex * inv, valid


def is_degenerate(x: Tensor, y: Tensor) -> Tensor:
    """Zero-area polygons (points, segments, collinear vertices), ``(..., N) -> (...)``."""
    x, y = x.detach(), y.detach()
    xn, yn = torch.roll(x, -1, dims=-1), torch.roll(y, -1, dims=-1)
    area2 = (x * yn - xn * y).sum(-1).abs()
    perimeter = ((xn - x).square() + (yn - y).square()).sqrt().sum(-1)
    tol = 64.0 * torch.finfo(x.dtype).eps
    return area2 <= tol * perimeter.square()


def poly_sep_core(ax: Tensor, ay: Tensor, bx: Tensor, by: Tensor) -> Tensor:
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
    nax, nay, va = edge_normals(ax, ay)
    nbx, nby, vb = edge_normals(bx, by)
    oax, oay = ax.mean(-1, keepdim=True), ay.mean(-1, keepdim=True)
    obx, oby = bx.mean(-1, keepdim=True), by.mean(-1, keepdim=True)
    degenerate = is_degenerate(ax - oax, ay - oay) | is_degenerate(bx - obx, by - oby)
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


def poly_pairs(a: Tensor, b: Tensor, *, mask: bool) -> Tensor:
    """The polygon ops' reference: :func:`poly_sep_core` in blocks of pairs, no gradient.

    Shape:
        a: (..., N, 2), b: (..., M, 2) -> broadcast(...).
    """
    batch = torch.broadcast_shapes(a.shape[:-2], b.shape[:-2])
    a = a.expand(*batch, *a.shape[-2:])
    b = b.expand(*batch, *b.shape[-2:])
    out = torch.empty(batch, dtype=torch.bool if mask else a.dtype, device=a.device)
    with torch.no_grad():
        for index in blocks(tuple(batch), _BLOCK // 8):
            sa, sb = a[index], b[index]
            sep = poly_sep_core(sa[..., 0], sa[..., 1], sb[..., 0], sb[..., 1])
            out[index] = sep <= 0 if mask else sep
    return out


def poly_sep_vertices(a: Tensor, b: Tensor) -> Tensor:
    """:func:`poly_sep_core` of ``(..., N, 2)`` and ``(..., M, 2)`` vertices (differentiable)."""
    return poly_sep_core(a[..., 0], a[..., 1], b[..., 0], b[..., 1])


def poly_separation_backward(a: Tensor, b: Tensor, grad: Tensor) -> tuple[Tensor, Tensor]:
    """Gradients of ``sum(grad * poly_pairs(a, b, mask=False))`` per pair, in blocks.

    Autograd of :func:`poly_sep_core` (:func:`vjp`), as :func:`box_separation_backward`
    does for boxes: the formula has one definition.

    Shape:
        a: (..., N, 2), b: (..., M, 2), grad: broadcast(...) -> (*broadcast(...), N, 2),
        (*broadcast(...), M, 2): the gradients of ``a`` and ``b`` per pair (the caller
        sums over the dims that ``a`` and ``b`` were broadcast along).
    """
    batch = tuple(torch.broadcast_shapes(a.shape[:-2], b.shape[:-2]))
    a = a.expand(*batch, *a.shape[-2:])
    b = b.expand(*batch, *b.shape[-2:])
    grad = grad.expand(batch)
    out_a = torch.empty(a.shape, dtype=a.dtype, device=a.device)
    out_b = torch.empty(b.shape, dtype=a.dtype, device=a.device)
    for index in blocks(batch, _BLOCK // 8):
        ga, gb = vjp(poly_sep_vertices, (a[index], b[index]), grad[index])
        out_a[index] = ga
        out_b[index] = gb
    return out_a, out_b


# --------------------------------------------------------------------------- trajectories


def shift_in(head: Tensor, x: Tensor, dim: int) -> Tensor:
    """``x`` moved ``k = head.shape[dim]`` steps later along ``dim``, ``head`` filling the start.

    ``[head_0, ..., head_{k-1}, x_0, ..., x_{T-k-1}]``: the same length as ``x`` when
    ``T >= k`` (just ``head`` otherwise, which broadcasts against an empty ``x``).
    """
    keep = max(x.shape[dim] - head.shape[dim], 0)
    return torch.cat([head, x.narrow(dim, 0, keep)], dim=dim)


def step_offsets(
    x: Tensor, y: Tensor, start_x: Tensor, start_y: Tensor, min_step: float, dim: int = -1
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Per-step offsets from coordinates (time on ``dim``) and the start: ``ox, oy, len2, valid``.

    ``valid`` marks the offsets that define a heading (finite, at least ``min_step`` long):
    the one heading rule of the library.
    """
    ox = x - shift_in(start_x.unsqueeze(dim), x, dim)
    oy = y - shift_in(start_y.unsqueeze(dim), y, dim)
    len2 = ox * ox + oy * oy
    valid = torch.isfinite(len2) & (len2 >= min_step * min_step) & (len2 > 0)
    return ox, oy, len2, valid


def last_valid_step(valid: Tensor, dim: int = -1) -> Tensor:
    """Index into ``[start, step 1, ..., step T]`` (along ``dim``) of the last valid step so far.

    A forward fill: 0 (the start) until the first valid step. An inclusive prefix maximum
    of ``t * valid_t`` by doubling (``ceil(log2 T)`` shift-and-max passes, no loop over
    the steps).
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
        last = torch.maximum(last, shift_in(last.new_zeros(pad), last, dim))
        shift *= 2
    return last


def trajectory_directions(
    x: Tensor,
    y: Tensor,
    start_x: Tensor,
    start_y: Tensor,
    start_heading: Tensor,
    min_step: float,
    dim: int = -1,
) -> tuple[Tensor, Tensor]:
    """Unit heading vectors ``(cos, sin)`` of each step (the heading rule above), no atan2."""
    ox, oy, len2, valid = step_offsets(x, y, start_x, start_y, min_step, dim)
    inv = torch.rsqrt(torch.where(valid, len2, 1.0))
    idx = last_valid_step(valid, dim)
    c = torch.cat([torch.cos(start_heading).unsqueeze(dim), torch.where(valid, ox * inv, 1.0)], dim)
    s = torch.cat([torch.sin(start_heading).unsqueeze(dim), torch.where(valid, oy * inv, 0.0)], dim)
    return torch.gather(c, dim, idx), torch.gather(s, dim, idx)


def _trajectory_overlap_block(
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
    agent_ok = torch.isfinite(ax) & torch.isfinite(ay)
    ego_ok = torch.isfinite(ex) & torch.isfinite(ey)
    ac, as_ = trajectory_directions(ax, ay, a_start[0], a_start[1], a_start[2], min_step, 0)
    ex0, ey0 = torch.nan_to_num(ex), torch.nan_to_num(ey)
    ec, es = trajectory_directions(ex0, ey0, e_start[0], e_start[1], e_start[2], min_step, 0)
    dx = torch.where(agent_ok, ax, 0.0) - ex0[:, :, None, None]
    dy = torch.where(agent_ok, ay, 0.0) - ey0[:, :, None, None]
    sep = box_sep_dirs(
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
    return (sep <= 0) & agent_ok & ego_ok[:, :, None, None]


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
        min_step: shortest offset (metres) that defines a heading.

    Returns:
        (T, B, M, A) bool: the step's boxes of :func:`~pgs_supervision.sat.trajectory_boxes`
        intersect. Computed in blocks of samples.
    """
    steps, batch, modes, agents = ax.shape
    operands = (ax, ay, ex, ey, a_start, e_start, a_size, e_size)  # the batch on dim 1
    out = torch.empty(ax.shape, dtype=torch.bool, device=ax.device)
    rows = max(1, _BLOCK // max(1, steps * modes * agents))
    with torch.no_grad():
        for b0 in range(0, batch, rows):
            s = slice(b0, min(b0 + rows, batch))
            x, y, ex_, ey_, a0, e0, asz, esz = (t[:, s] for t in operands)
            out[:, s] = _trajectory_overlap_block(x, y, ex_, ey_, a0, e0, asz, esz, min_step)
    return out


# --------------------------------------------------------------------------- NTPS modes


def top1_modes(agents: Tensor, scores: Tensor) -> Tensor:
    """Each agent's best-scoring mode, time-major (no gradient).

    The mode with the largest score wins, the first one on ties, and a NaN score counts as
    the largest (``torch.argmax``).

    Shape:
        agents: (B, A, K, T, 2), scores: (B, A, K) -> (2, T, B, A): x and y.
    """
    batch, num_agents, modes, steps, _ = agents.shape
    if modes == 0:
        raise ValueError(f"top1_modes needs K >= 1 modes, got agents {tuple(agents.shape)}")
    best = scores.argmax(dim=-1)  # (B, A)
    index = best[:, :, None, None, None].expand(batch, num_agents, 1, steps, 2)
    sel = agents.gather(2, index)[:, :, 0]  # (B, A, T, 2)
    return sel.permute(3, 2, 0, 1).contiguous()


# --------------------------------------------------------------------------- lane filter


def lane_nearest(
    pts: Tensor, point_mask: Tensor | None, lane_mask: Tensor | None, ego: Tensor
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The nearest valid point of every lane to its sample's ego (no gradient).

    A point is valid where its squared distance to the ego is finite and both masks hold.

    Returns:
        ``valid`` (B, L, P) bool; ``d2`` (B, L) the smallest squared distance, +inf where
        no point is valid; ``arg`` (B, L) its index (the first minimum, 0 if none);
        ``near`` (2, B, L) the offset ``point - ego`` at ``arg``.

    Shape:
        pts: (B, L, P, 2), point_mask: (B, L, P), lane_mask: (B, L), ego: (B, 2).
    """
    batch, lanes, points, _ = pts.shape
    # Separate x / y components: kernels on (..., 2)-last tensors run inner loops of length 2.
    rel_x = pts[..., 0] - ego[:, None, None, 0]  # (B, L, P)
    rel_y = pts[..., 1] - ego[:, None, None, 1]
    dist2 = rel_x * rel_x + rel_y * rel_y
    valid = torch.isfinite(dist2)  # non-finite exactly where a coordinate is (or overflows)
    if point_mask is not None:
        valid = valid & point_mask
    if lane_mask is not None:
        valid = valid & lane_mask.unsqueeze(-1)
    if points == 0:
        d2 = torch.full((batch, lanes), math.inf, dtype=pts.dtype, device=pts.device)
        arg = torch.zeros((batch, lanes), dtype=torch.long, device=pts.device)
        return valid, d2, arg, torch.zeros((2, batch, lanes), dtype=pts.dtype, device=pts.device)
    d2, arg = torch.where(valid, dist2, math.inf).min(dim=-1)
    near_x = rel_x.gather(2, arg.unsqueeze(-1)).squeeze(2)
    near_y = rel_y.gather(2, arg.unsqueeze(-1)).squeeze(2)
    return valid, d2, arg, torch.stack([near_x, near_y])


def lane_slots(
    pts: Tensor,
    point_mask: Tensor | None,
    lane_mask: Tensor | None,
    candidate: Tensor | None,
    ego: Tensor,
    cos_h: Tensor,
    sin_h: Tensor,
    half_w: Tensor,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """The CURRENT, LEFT and RIGHT slots of the lane filter (paper Eq. 9; no gradient).

    With ``d2_j`` the squared distance from the ego to lane ``j``'s nearest valid point
    (:func:`lane_nearest`) and ``phi_j = near_x sin h - near_y cos h`` its side, a lane
    with a valid point (and ``candidate`` where given) is CURRENT where
    ``d2_j <= half_w^2``, a side lane where ``half_w^2 < d2_j <= (3 half_w)^2``, LEFT for
    ``phi_j < 0`` and RIGHT for ``phi_j > 0``; each slot takes its nearest lane (the first
    one on ties). Squared distances throughout: the square root is left to the caller
    (torch's float32 ``sqrt`` need not round as C's does).

    Returns:
        ``index`` (B, 3) long, -1 for an empty slot; ``valid`` (B, 3) bool; ``d2``
        (B, 3), +inf for an empty slot; ``points`` (B, 3, P, 2), zeros where not valid;
        ``point_mask`` (B, 3, P) bool.

    Shape:
        pts: (B, L, P, 2); point_mask: (B, L, P); lane_mask, candidate: (B, L);
        ego: (B, 2); cos_h, sin_h, half_w: (B,).
    """
    batch, lanes, points, _ = pts.shape
    valid, d2, _, near = lane_nearest(pts, point_mask, lane_mask, ego)
    phi = near[0] * sin_h[:, None] - near[1] * cos_h[:, None]  # (B, L)
    ok = torch.isfinite(d2)
    if candidate is not None:
        ok = ok & candidate
    inner = (half_w * half_w)[:, None]
    outer_w = 3.0 * half_w
    outer = (outer_w * outer_w)[:, None]
    current = ok & (d2 <= inner)
    side = ok & (d2 > inner) & (d2 <= outer)
    masks = torch.stack([current, side & (phi < 0), side & (phi > 0)], dim=1)  # (B, 3, L)
    slot_valid = masks.any(dim=-1)
    if lanes == 0:
        shape = (batch, 3)
        return (
            torch.full(shape, -1, dtype=torch.long, device=pts.device),
            slot_valid,
            torch.full(shape, math.inf, dtype=pts.dtype, device=pts.device),
            pts.new_zeros((batch, 3, points, 2)),
            torch.zeros((batch, 3, points), dtype=torch.bool, device=pts.device),
        )
    slot_d2, slot_idx = torch.where(masks, d2.unsqueeze(1), math.inf).min(dim=-1)
    index = torch.where(slot_valid, slot_idx, -1)
    slot_pts = pts.gather(1, slot_idx[..., None, None].expand(batch, 3, points, 2))
    slot_pmask = valid.gather(1, slot_idx[..., None].expand(batch, 3, points))
    slot_pmask = slot_pmask & slot_valid.unsqueeze(-1)
    slot_pts = torch.where(slot_pmask.unsqueeze(-1), slot_pts, 0.0)
    return index, slot_valid, slot_d2, slot_pts, slot_pmask


def polyline_nearest(
    query: Tensor, poly: Tensor, poly_mask: Tensor, segments: bool
) -> tuple[Tensor, Tensor]:
    """The nearest location on a masked polyline for every query point (no gradient).

    ``segments``: the candidates are the segments ``(i, i + 1)`` with both ends valid, then
    every valid vertex (a degenerate segment, so an isolated point counts); otherwise the
    valid vertices only. Each candidate's nearest location is ``p_i + t (p_{i+1} - p_i)``
    with ``t = clamp(r . u / max(|u|^2, 1e-12), 0, 1)``, ``r = q - p_i``; the smallest
    squared distance wins (the first one on ties, NaN as ``torch.min``).

    Returns:
        ``dist2`` (N, Q): the squared distance to the winner, +inf where no candidate is
        valid (squared: the square root is left to torch, whose float32 ``sqrt`` need not
        round as C's does); ``loc`` (N, Q, 2): the winner's location, the query point
        itself where no candidate is valid.

    Shape:
        query: (N, Q, 2), poly: (N, P, 2), poly_mask: (N, P) bool.
    """
    # Separate x / y components: kernels on (..., 2)-last tensors run inner loops of length 2.
    px, py = poly[..., 0], poly[..., 1]  # (N, P)
    if segments:
        sx, sy = torch.cat([px[:, :-1], px], dim=-1), torch.cat([py[:, :-1], py], dim=-1)
        ux = torch.cat([px[:, 1:], px], dim=-1) - sx  # (N, S), S = 2P - 1; 0 at vertices
        uy = torch.cat([py[:, 1:], py], dim=-1) - sy
        valid = torch.cat([poly_mask[:, :-1] & poly_mask[:, 1:], poly_mask], dim=-1)
    else:
        sx, sy, ux, uy, valid = px, py, torch.zeros_like(px), torch.zeros_like(py), poly_mask
    qx, qy = query[..., 0:1], query[..., 1:2]  # (N, Q, 1)
    sx, sy, ux, uy = sx[:, None], sy[:, None], ux[:, None], uy[:, None]  # (N, 1, S)
    rx, ry = qx - sx, qy - sy  # (N, Q, S)
    if segments:
        len2 = (ux * ux + uy * uy).clamp(min=1e-12)
        t = ((rx * ux + ry * uy) / len2).clamp(0.0, 1.0)
        ex, ey = rx - t * ux, ry - t * uy
    else:
        t = torch.zeros_like(rx)
        ex, ey = rx, ry
    d2 = torch.where(valid[:, None], ex * ex + ey * ey, math.inf)
    if d2.shape[-1] == 0:
        return d2.new_full(d2.shape[:-1], math.inf), query.clone()
    best, arg = d2.min(dim=-1)
    pick = arg.unsqueeze(-1)  # (N, Q, 1)
    tp = t.gather(-1, pick)
    size = rx.shape
    loc_x = sx.expand(size).gather(-1, pick) + tp * ux.expand(size).gather(-1, pick)
    loc_y = sy.expand(size).gather(-1, pick) + tp * uy.expand(size).gather(-1, pick)
    found = valid.any(-1)[:, None, None]  # (N, 1, 1)
    return best, torch.where(found, torch.cat([loc_x, loc_y], dim=-1), query)


# --------------------------------------------------------------------------- NTPS hinge


def hinge(distance: Tensor, margin: Tensor | float, overlap: Tensor) -> Tensor:
    """``max(0, margin - distance)`` where ``overlap``, else 0 (the paper's Eq. 15 term)."""
    h = torch.relu(margin - distance)
    return torch.where(overlap, h, torch.zeros_like(h))


def safe_sqrt(sq: Tensor) -> Tensor:
    """``sqrt`` of a squared norm with a finite (zero) gradient at 0 (coinciding centres)."""
    nonzero = sq > 0
    return torch.where(nonzero, torch.sqrt(torch.where(nonzero, sq, torch.ones_like(sq))), sq)


def ntps_hinge_sum(
    ax: Tensor,
    ay: Tensor,
    ex: Tensor,
    ey: Tensor,
    overlap: Tensor,
    beta: Tensor,
    weight: Tensor,
) -> Tensor:
    """NTPS's per-sample hinge sums (Eq. 15), differentiable in ``ax, ay, ex, ey, weight``.

    ``sum over (t, m, a) with overlap of weight * max(0, beta - |agent - ego|)``, the
    agents' non-finite coordinates taken as 0 (they never overlap; zeroed so that the
    value and the gradient stay finite).

    Shape:
        ax, ay, overlap: (T, B, M, A); ex, ey: (T, B); beta: (B, A); weight: (B, M, A)
        -> (B,).
    """
    dx = torch.nan_to_num(ax, nan=0.0, posinf=0.0, neginf=0.0) - ex[:, :, None, None]
    dy = torch.nan_to_num(ay, nan=0.0, posinf=0.0, neginf=0.0) - ey[:, :, None, None]
    terms = hinge(safe_sqrt(dx * dx + dy * dy), beta[None, :, None, :], overlap)
    return (terms * weight[None]).sum(dim=(0, 2, 3))


def ntps_hinge_sum_backward(
    ax: Tensor,
    ay: Tensor,
    ex: Tensor,
    ey: Tensor,
    overlap: Tensor,
    beta: Tensor,
    weight: Tensor,
    grad: Tensor,
) -> list[Tensor]:
    """Gradients of ``sum(grad * ntps_hinge_sum(...))`` w.r.t. ``ax, ay, ex, ey, weight``.

    Contiguous, with the shapes of those inputs.
    """

    def value(ax: Tensor, ay: Tensor, ex: Tensor, ey: Tensor, weight: Tensor) -> Tensor:
        return ntps_hinge_sum(ax, ay, ex, ey, overlap, beta, weight)

    return [g.contiguous() for g in vjp(value, (ax, ay, ex, ey, weight), grad)]


# --------------------------------------------------------------------------- trajectory sets


def first_collision(
    ego: Tensor,
    agents: Tensor,
    ego_mask: Tensor | None,
    agent_mask: Tensor | None,
    *,
    overlap: Callable[[Tensor, Tensor], Tensor] | None = None,
    block: int = _BLOCK,
) -> tuple[Tensor, Tensor]:
    """First colliding step of each candidate trajectory and the agent it hits (no gradient).

    The definition: ``box_overlap(ego[:, :, None], agents[:, None])`` (box a = ego, box b
    = agent, touching overlaps, NaN does not), masked by both masks, then reduced: the
    smallest step with any colliding agent, and at that step the smallest agent index;
    ``-1`` for both where a candidate never collides. Computed in blocks of candidates
    (about ``block`` box pairs each), so the (N, A, T) mask is never formed for more than
    one block. ``overlap`` (default: the reference's ``box_sep_fields(a, b) <= 0``) is the
    pair test; the CUDA kernel passes the ``box_overlap`` op.

    Shape:
        ego: (B, N, T, 5), agents: (B, A, T, 5), ego_mask: (B, N, T) bool or ``None``,
        agent_mask: (B, A, T) bool or ``None`` -> step (B, N) long, agent (B, N) long.
    """
    batch, num, steps, _ = ego.shape
    num_agents = agents.shape[1]
    step = torch.full((batch, num), -1, dtype=torch.long, device=ego.device)
    agent = torch.full((batch, num), -1, dtype=torch.long, device=ego.device)
    if steps == 0 or num_agents == 0 or num == 0:
        return step, agent
    t_index = torch.arange(steps, device=ego.device)
    a_index = torch.arange(num_agents, device=ego.device)
    rows = max(1, block // (num_agents * steps))
    with torch.no_grad():
        for b in range(batch):
            for n0 in range(0, num, rows):
                s = slice(n0, min(n0 + rows, num))
                e, a = ego[b, s, None], agents[b, None]
                hit = box_sep_fields(e, a) <= 0 if overlap is None else overlap(e, a)  # (n, A, T)
                if ego_mask is not None:
                    hit &= ego_mask[b, s, None]
                if agent_mask is not None:
                    hit &= agent_mask[b, None]
                first = torch.where(hit.any(1), t_index, steps).amin(-1)  # (n,)
                found = first < steps
                index = first.clamp(max=steps - 1)[:, None, None].expand(-1, num_agents, 1)
                who = torch.where(hit.gather(2, index)[..., 0], a_index, num_agents).amin(-1)
                step[b, s] = torch.where(found, first, -1)
                agent[b, s] = torch.where(found, who, -1)
    return step, agent
