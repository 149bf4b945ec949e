"""Example arguments and agreement rules of every op in ``pgs_supervision._ops.OPS``.

Shared by the tests generated from the op table (``test_ops.py``) and the hostile suite
(``test_op_hostile.py``). Every op of the table needs an entry in :data:`EXAMPLES` and in
:data:`AGREEMENT` (``test_ops.py`` fails otherwise); the examples are small, seeded and
contiguous, with every optional mask given, and hold overlapping and separated pairs.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from pgs_supervision import _reference


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def boxes(shape: tuple[int, ...], seed: int, dtype: torch.dtype = torch.float32) -> Tensor:
    """Random boxes in a 12 m square, 3-5 m long, 1.5-2.5 m wide: ~30 % of pairs overlap."""
    x = torch.rand(*shape, 5, generator=_gen(seed), dtype=torch.float64)
    x[..., :2] *= 12
    x[..., 2] = 3 + 2 * x[..., 2]
    x[..., 3] = 1.5 + x[..., 3]
    x[..., 4] = (x[..., 4] - 0.5) * 2 * math.pi
    return x.to(dtype)


def _pairs(dtype: torch.dtype, seed: int) -> list[Any]:
    return [boxes((4, 1, 3), seed, dtype), boxes((1, 5, 3), seed + 1, dtype)]


def _pair_grads(dtype: torch.dtype, seed: int) -> list[Any]:
    return [*_pairs(dtype, seed), torch.randn(4, 5, 3, generator=_gen(seed), dtype=dtype)]


def _trajectories(dtype: torch.dtype, seed: int) -> list[Any]:
    """Agents (T, B, M, A) crossing the ego's path, so about a third of the steps overlap."""
    g = _gen(seed)
    t, b, m, a = 5, 2, 2, 7
    steps = torch.arange(1, t + 1, dtype=torch.float64)
    vel = torch.randn(b, m, a, 2, generator=g, dtype=torch.float64) * 2
    start = torch.rand(b, m, a, 2, generator=g, dtype=torch.float64) * 16 - 4
    pos = start[None] + steps[:, None, None, None, None] * vel[None]
    ex = steps[:, None] * 3 + torch.randn(t, b, generator=g, dtype=torch.float64) * 0.5
    ey = torch.randn(t, b, generator=g, dtype=torch.float64) * 0.5
    heading = torch.randn(1, b, m, a, generator=g, dtype=torch.float64)
    a_start = torch.cat([start.permute(3, 0, 1, 2), heading])
    e_start = torch.zeros(3, b, dtype=torch.float64)
    a_size = torch.stack([torch.full((b, a), 4.5), torch.full((b, a), 1.9)]).double()
    e_size = torch.tensor([[4.8], [2.0]], dtype=torch.float64).expand(2, b)
    tensors = [pos[..., 0], pos[..., 1], ex, ey, a_start, e_start, a_size, e_size]
    return [x.to(dtype).contiguous() for x in tensors] + [0.05]


def _top1(dtype: torch.dtype, seed: int) -> list[Any]:
    g = _gen(seed)
    return [
        torch.randn(2, 7, 3, 4, 2, generator=g, dtype=dtype),
        torch.randn(2, 7, 3, generator=g, dtype=dtype),
    ]


def _lanes(dtype: torch.dtype, seed: int) -> tuple[Tensor, ...]:
    """Lanes (B, L, P, 2) at lateral offsets of -2 to +2 lane widths around the ego."""
    g = _gen(seed)
    b, lanes, points = 2, 6, 5
    offsets = (torch.rand(b, lanes, 1, generator=g) - 0.5) * 14
    xs = torch.linspace(-10, 10, points).expand(b, lanes, points)
    pts = torch.stack([xs, offsets.expand(b, lanes, points)], -1)
    pts = pts + torch.randn(b, lanes, points, 2, generator=g) * 0.3
    point_mask = torch.rand(b, lanes, points, generator=g) > 0.2
    lane_mask = torch.rand(b, lanes, generator=g) > 0.2
    candidate = torch.rand(b, lanes, generator=g) > 0.2
    ego = torch.randn(b, 2, generator=g)
    heading = (torch.rand(b, generator=g) - 0.5) * 0.6
    return pts.to(dtype), point_mask, lane_mask, candidate, ego.to(dtype), heading.to(dtype)


def _lane_nearest(dtype: torch.dtype, seed: int) -> list[Any]:
    pts, point_mask, lane_mask, _, ego, _ = _lanes(dtype, seed)
    return [pts, point_mask, lane_mask, ego]


def _lane_slots(dtype: torch.dtype, seed: int) -> list[Any]:
    pts, point_mask, lane_mask, candidate, ego, h = _lanes(dtype, seed)
    half_w = torch.full((2,), 1.75, dtype=dtype)
    return [pts, point_mask, lane_mask, candidate, ego, h.cos(), h.sin(), half_w]


def _polyline(dtype: torch.dtype, seed: int) -> list[Any]:
    g = _gen(seed)
    poly = torch.randn(3, 6, 2, generator=g, dtype=dtype) * 5
    query = torch.randn(3, 4, 2, generator=g, dtype=dtype) * 6
    return [query, poly, torch.rand(3, 6, generator=g) > 0.25, True]


def _hinge(dtype: torch.dtype, seed: int) -> list[Any]:
    g = _gen(seed)
    t, b, m, a = 3, 2, 2, 5
    return [
        torch.randn(t, b, m, a, generator=g, dtype=dtype) * 3,
        torch.randn(t, b, m, a, generator=g, dtype=dtype) * 3,
        torch.randn(t, b, generator=g, dtype=dtype),
        torch.randn(t, b, generator=g, dtype=dtype),
        torch.rand(t, b, m, a, generator=g) > 0.4,
        torch.rand(b, a, generator=g, dtype=dtype) * 6,
        torch.rand(b, m, a, generator=g, dtype=dtype),
    ]


def _hinge_grads(dtype: torch.dtype, seed: int) -> list[Any]:
    return [*_hinge(dtype, seed), torch.linspace(0.5, 1.5, 2, dtype=dtype)]


def _ngons(n: int, shape: tuple[int, ...], seed: int, dtype: torch.dtype) -> Tensor:
    """Regular n-gons, randomly turned, 0.5-2.5 m in radius, in an 8 m square: (*shape, n, 2).

    Odd n: no two edges are parallel, so no two axes tie (a tie is a kink of the separation
    where finite differences and the gradient disagree).
    """
    g = _gen(seed)
    angle = torch.linspace(0, 2 * math.pi, n + 1, dtype=torch.float64)[:n]
    angle = angle + torch.rand(*shape, 1, generator=g, dtype=torch.float64) * 2 * math.pi
    radius = 0.5 + 2 * torch.rand(*shape, 1, 1, generator=g, dtype=torch.float64)
    centre = torch.rand(*shape, 1, 2, generator=g, dtype=torch.float64) * 8
    return (centre + radius * torch.stack([angle.cos(), angle.sin()], -1)).to(dtype)


def _polygons(dtype: torch.dtype, seed: int) -> list[Any]:
    """Pentagons (3, 1, 5, 2) against triangles (1, 4, 3, 2)."""
    return [_ngons(5, (3, 1), seed, dtype), _ngons(3, (1, 4), seed + 1, dtype)]


def _polygon_grads(dtype: torch.dtype, seed: int) -> list[Any]:
    return [*_polygons(dtype, seed), torch.randn(3, 4, generator=_gen(seed), dtype=dtype)]


def _first_collision(dtype: torch.dtype, seed: int) -> list[Any]:
    g = _gen(seed)
    return [
        boxes((2, 6, 4), seed, dtype),
        boxes((2, 5, 4), seed + 1, dtype),
        torch.rand(2, 6, 4, generator=g) > 0.2,
        torch.rand(2, 5, 4, generator=g) > 0.2,
    ]


#: ``EXAMPLES[name](dtype, seed)``: arguments of the op, in schema order.
EXAMPLES: dict[str, Callable[[torch.dtype, int], list[Any]]] = {
    "box_separation": _pairs,
    "box_overlap": _pairs,
    "box_separation_grads": _pair_grads,
    "box_separation_backward": _pair_grads,
    "trajectory_overlap": _trajectories,
    "top1_modes": _top1,
    "lane_nearest": _lane_nearest,
    "lane_slots": _lane_slots,
    "polyline_nearest": _polyline,
    "ntps_hinge_sum": _hinge,
    "ntps_hinge_sum_backward": _hinge_grads,
    "poly_separation": _polygons,
    "poly_overlap": _polygons,
    "poly_separation_grads": _polygon_grads,
    "first_collision": _first_collision,
}

#: The arguments each differentiable op has a gradient for (its autograd formula's).
GRAD_ARGS: dict[str, tuple[int, ...]] = {
    "box_separation": (0, 1),
    "top1_modes": (0,),
    "ntps_hinge_sum": (0, 1, 2, 3, 6),
    "poly_separation": (0, 1),
}


# --------------------------------------------------------------------------- agreement


def _outputs(x: Any) -> list[Tensor]:
    return list(x) if isinstance(x, (tuple, list)) else [x]


def _close(atol: float, rtol: float) -> Callable[[Any, Any, list[Any]], None]:
    def check(fast: Any, ref: Any, args: list[Any]) -> None:
        for f, r in zip(_outputs(fast), _outputs(ref), strict=True):
            assert f.shape == r.shape and f.dtype == r.dtype, (f.shape, r.shape, f.dtype, r.dtype)
            torch.testing.assert_close(f, r, atol=atol, rtol=rtol, equal_nan=True)

    return check


_exact = _close(0.0, 0.0)


def _masks(separation: Callable[..., Tensor]) -> Callable[[Any, Any, list[Any]], None]:
    """Overlap masks equal wherever the reference separation is not within 1e-4 of 0."""

    def check(fast: Any, ref: Any, args: list[Any]) -> None:
        assert fast.shape == ref.shape and fast.dtype == ref.dtype == torch.bool
        sep = separation(args[0], args[1])
        clear = sep.isnan() | (sep.abs() > 1e-4)
        assert torch.equal(fast[clear], ref[clear])

    return check


#: ``AGREEMENT[name](fast, reference, args)`` raises AssertionError where a kernel's answer
#: is not the reference's: bit for bit where the kernels promise it, else to float32
#: rounding of the scene's extent; NaN where the reference has NaN.
AGREEMENT: dict[str, Callable[[Any, Any, list[Any]], None]] = {
    "box_separation": _close(2e-5, 1e-6),
    "box_overlap": _masks(_reference.box_separation),
    "box_separation_grads": _close(2e-4, 1e-4),
    "box_separation_backward": _close(2e-4, 1e-4),
    "trajectory_overlap": _exact,
    "top1_modes": _exact,
    "lane_nearest": _exact,
    "lane_slots": _exact,
    "polyline_nearest": _exact,
    "ntps_hinge_sum": _close(1e-4, 1e-5),
    "ntps_hinge_sum_backward": _close(1e-5, 1e-5),
    "poly_separation": _close(2e-5, 1e-6),
    "poly_overlap": _masks(lambda a, b: _reference.poly_pairs(a, b, mask=False)),
    "poly_separation_grads": _close(2e-4, 1e-4),
    "first_collision": _exact,
}
