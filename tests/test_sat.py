from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import shapely
import torch
from hypothesis import assume, given
from hypothesis import strategies as st
from shapely.geometry import LineString, Point, Polygon
from torch import Tensor

from pgs_supervision.sat import (
    box_corners,
    box_overlap,
    box_separation,
    sat_overlap,
    sat_separation,
    trajectory_boxes,
    trajectory_headings,
)

ROOT = Path(__file__).resolve().parents[1]
NEAR = 1e-4  # decisions within this distance of touching are not compared


# ----------------------------------------------------------------------------- helpers


def _geom(poly: np.ndarray) -> shapely.Geometry:
    pts = [tuple(p) for p in poly]
    uniq = list(dict.fromkeys(pts))
    if len(uniq) == 1:
        return Point(uniq[0])
    if len(uniq) == 2 or Polygon(pts).area <= 1e-12:
        return LineString(uniq).convex_hull if len(uniq) > 2 else LineString(uniq)
    return Polygon(pts)


def _stable_intersects(ga: shapely.Geometry, gb: shapely.Geometry) -> bool | None:
    """Shapely's decision, or None when it flips within NEAR of touching."""
    lo = ga.buffer(-NEAR)
    hi = ga.buffer(NEAR)
    inside = (not lo.is_empty) and lo.intersects(gb)
    if inside != hi.intersects(gb):
        return None
    return bool(ga.intersects(gb))


def _brute_depth(pa: np.ndarray, pb: np.ndarray, n: int = 20000) -> float:
    """Minimum translation distance: min over directions of the projection overlap."""
    t = np.linspace(0.0, np.pi, n, endpoint=False)
    u = np.stack([np.cos(t), np.sin(t)], 1)
    prj_a, prj_b = pa @ u.T, pb @ u.T
    overlap = np.minimum(prj_a.max(0) - prj_b.min(0), prj_b.max(0) - prj_a.min(0))
    return float(overlap.min())


sizes = st.one_of(
    st.floats(0.5, 6.0), st.floats(1e-3, 0.05), st.floats(20.0, 200.0), st.floats(0.0, 0.0)
)
coords = st.floats(-8.0, 8.0)
angles = st.floats(-math.pi, math.pi)
box_st = st.tuples(coords, coords, sizes, sizes, angles)


def _boxes(*rows: tuple[float, ...], dtype: torch.dtype = torch.float64) -> torch.Tensor:
    return torch.tensor(rows, dtype=dtype)


@st.composite
def convex_polygons(draw: st.DrawFn) -> np.ndarray:
    n = draw(st.integers(3, 8))
    angles_ = sorted(draw(st.lists(st.floats(0, 2 * math.pi), min_size=n, max_size=n)))
    rx = draw(st.floats(0.05, 5.0))
    ry = draw(st.floats(0.05, 5.0))
    cx, cy = draw(coords), draw(coords)
    pts = np.array([[cx + rx * math.cos(a), cy + ry * math.sin(a)] for a in angles_])
    if draw(st.booleans()):
        pts = pts[::-1].copy()
    hull = Polygon(pts).convex_hull
    assume(isinstance(hull, Polygon) and hull.area > 1e-3)
    return pts


# ----------------------------------------------------------------------------- corners


def test_box_corners_literal() -> None:
    got = box_corners(torch.tensor([[0.0, 0, 4, 2, 0], [10, 5, 4, 2, math.pi / 2]]))
    want = torch.tensor(
        [[[2.0, 1], [-2, 1], [-2, -1], [2, -1]], [[9, 7], [9, 3], [11, 3], [11, 7]]]
    )
    torch.testing.assert_close(got, want, atol=1e-5, rtol=0)
    # counter-clockwise: positive shoelace area
    x, y = got[..., 0], got[..., 1]
    area = 0.5 * (x * y.roll(-1, -1) - x.roll(-1, -1) * y).sum(-1)
    torch.testing.assert_close(area, torch.tensor([8.0, 8.0]), atol=1e-4, rtol=0)


# ----------------------------------------------------------------------------- oracle


@given(box_st, box_st)
def test_box_overlap_matches_shapely(ba: tuple[float, ...], bb: tuple[float, ...]) -> None:
    boxes = _boxes(ba, bb)
    corners = box_corners(boxes).numpy()
    ga, gb = _geom(corners[0]), _geom(corners[1])
    want = _stable_intersects(ga, gb)
    sep = box_separation(boxes[0], boxes[1]).item()
    if want is not None:
        assert bool(box_overlap(boxes[0], boxes[1])) == want
        assert bool(sat_overlap(box_corners(boxes[0]), box_corners(boxes[1]))) == want
    if sep > 0:
        assert sep <= ga.distance(gb) + 1e-9
    # box path == polygon path on rectangles; on segments/points the two paths use different
    # (valid) axis sets: both are lower bounds of the distance
    psep = sat_separation(box_corners(boxes[0]), box_corners(boxes[1])).item()
    if min(ba[2] * ba[3], bb[2] * bb[3]) > 0:
        assert psep == pytest.approx(sep, abs=1e-9)
    else:
        if psep > 0:
            assert psep <= ga.distance(gb) + 1e-9


@given(convex_polygons(), convex_polygons())
def test_polygon_overlap_matches_shapely(pa: np.ndarray, pb: np.ndarray) -> None:
    ga, gb = Polygon(pa), Polygon(pb)
    ta, tb = torch.from_numpy(pa), torch.from_numpy(pb)
    sep = sat_separation(ta, tb).item()
    want = _stable_intersects(ga, gb)
    if want is not None:
        assert bool(sat_overlap(ta, tb)) == want
    if sep > 0:
        assert sep <= ga.distance(gb) + 1e-9
    assert sat_separation(tb, ta).item() == pytest.approx(sep, abs=1e-9)


def test_polygon_separation_symmetric_with_a_vanishing_edge() -> None:
    # Found by hypothesis: pb's first edge is 5.6e-17 long. Centred on pa's vertex mean it
    # vanished (its normal was dropped), centred on pb's own it did not: 1.48 vs 1.58.
    f64 = torch.float64
    pa = torch.tensor([[1.0, 0.0], [0.54030231, 0.78887905], [-0.41614684, 0.85246634]], dtype=f64)
    pb = torch.tensor(
        [[4.0, 0.0], [4.0, 5.55111512e-17], [3.54030231, 0.210367746], [2.58385316, 0.227324357]],
        dtype=f64,
    )
    forward, backward = sat_separation(pa, pb), sat_separation(pb, pa)
    assert forward.item() == pytest.approx(backward.item(), abs=1e-12)
    # the (1, 0) normal of the tiny edge gives the gap 2.5839 - 1 = 1.5839
    assert forward.item() == pytest.approx(2.58385316 - 1.0, abs=1e-6)


@given(convex_polygons(), st.floats(-3, 3), st.floats(-3, 3))
def test_penetration_depth_is_min_translation(pa: np.ndarray, dx: float, dy: float) -> None:
    pb = pa[::-1] * 0.7 + np.array([dx, dy])
    sep = sat_separation(torch.from_numpy(pa), torch.from_numpy(pb)).item()
    assume(sep < -1e-3)
    assert -sep == pytest.approx(_brute_depth(pa, pb), rel=2e-3, abs=1e-3)


def test_degenerate_shapes_match_shapely() -> None:
    seg = lambda p, q: np.array([p, q], dtype=float)  # noqa: E731
    cases = [
        (seg((0, 0), (2, 0)), seg((3, 0), (4, 0)), False),  # collinear, apart
        (seg((0, 0), (2, 0)), seg((2, 0), (4, 0)), True),  # collinear, touching
        (seg((0, 0), (2, 2)), seg((0, 2), (2, 0)), True),  # crossing
        (np.array([[3.0, 0.0]]), seg((0, 0), (2, 0)), False),  # point beyond the end
        (np.array([[1.0, 0.0]]), seg((0, 0), (2, 0)), True),  # point on the segment
        (np.array([[1.0, 1.0]]), np.array([[1.0, 1.0]]), True),  # the same point
        (np.array([[1.0, 1.0]]), np.array([[1.0, 2.0]]), False),
        (np.array([[0.0, 0], [0, 0], [2, 0], [2, 0]]), seg((2.5, 0), (4, 0)), False),
    ]
    for pa, pb, want in cases:
        assert _geom(pa).intersects(_geom(pb)) == want
        got = sat_overlap(torch.from_numpy(pa), torch.from_numpy(pb)).item()
        assert got == want, (pa, pb)
    # zero-width boxes are segments
    a = _boxes((0, 0, 2, 0, 0))
    assert not box_overlap(a, _boxes((3, 0, 1, 0, 0))).item()
    assert box_overlap(a, _boxes((1, 0, 2, 0, math.pi / 2))).item()


def test_cross_shaped_overlap_and_touching() -> None:
    a = _boxes((0, 0, 10, 1, 0))
    b = _boxes((0, 0, 10, 1, math.pi / 2))  # no corner inside the other
    assert box_overlap(a, b).item()
    # separating needs b moved by 5 + 0.5 along x (or y)
    assert box_separation(a, b).item() == pytest.approx(-5.5)
    touching = _boxes((4, 0, 4, 2, 0))  # shares the edge x = 2 with (0, 0, 4, 2, 0)
    base = _boxes((0, 0, 4, 2, 0))
    assert box_separation(base, touching).item() == pytest.approx(0.0, abs=1e-12)
    assert box_overlap(base, touching).item()
    apart = _boxes((4 + 1e-3, 0, 4, 2, 0))
    assert not box_overlap(base, apart).item()
    nested = _boxes((0.2, 0.1, 1, 0.5, 0.3))
    assert box_separation(base, nested).item() < 0


# ----------------------------------------------------------------------------- properties


@given(box_st, box_st, angles, coords, coords)
def test_symmetry_and_rigid_motion(
    ba: tuple[float, ...], bb: tuple[float, ...], rot: float, tx: float, ty: float
) -> None:
    a, b = _boxes(ba)[0], _boxes(bb)[0]
    sep = box_separation(a, b)
    torch.testing.assert_close(box_separation(b, a), sep)

    def move(box: torch.Tensor) -> torch.Tensor:
        x, y = box[0], box[1]
        c, s = math.cos(rot), math.sin(rot)
        return torch.stack([c * x - s * y + tx, s * x + c * y + ty, box[2], box[3], box[4] + rot])

    torch.testing.assert_close(box_separation(move(a), move(b)), sep, atol=1e-9, rtol=1e-9)
    assert box_overlap(a, a).item()
    radius = 0.5 * (math.hypot(ba[2], ba[3]) + math.hypot(bb[2], bb[3]))
    far = b.clone()
    far[0] = a[0] + (radius + 1e-3) * math.cos(rot)
    far[1] = a[1] + (radius + 1e-3) * math.sin(rot)
    assert not box_overlap(a, far).item()


def test_far_from_origin_float32() -> None:
    g = torch.Generator().manual_seed(3)
    boxes = torch.rand(2, 500, 5, generator=g, dtype=torch.float64)
    boxes[..., :2] = torch.round(boxes[..., :2] * 8 * 128) / 128  # exactly representable
    boxes[..., 2:4] = boxes[..., 2:4] * 4 + 0.5
    boxes[..., 4] *= 2 * math.pi
    near = box_separation(boxes[0].float(), boxes[1].float())
    shifted = boxes.clone()
    shifted[..., 0] += 1e5
    shifted[..., 1] -= 1e5
    far = box_separation(shifted[0].float(), shifted[1].float())
    torch.testing.assert_close(far, near, atol=1e-5, rtol=0)
    pnear = sat_separation(box_corners(boxes[0]).float(), box_corners(boxes[1]).float())
    pfar = sat_separation(box_corners(shifted[0]).float(), box_corners(shifted[1]).float())
    torch.testing.assert_close(pfar, pnear, atol=2e-2, rtol=0)  # corners quantised at 1e5
    assert torch.equal(far <= 0, near <= 0)


def test_broadcasting_equals_loop() -> None:
    g = torch.Generator().manual_seed(1)
    ego = torch.rand(2, 1, 1, 4, 5, generator=g, dtype=torch.float64) * 6
    agents = torch.rand(2, 3, 2, 4, 5, generator=g, dtype=torch.float64) * 6
    got = box_separation(ego, agents)
    assert got.shape == (2, 3, 2, 4)
    for idx in np.ndindex(2, 3, 2, 4):
        b, a_, k, t = idx
        want = box_separation(ego[b, 0, 0, t], agents[b, a_, k, t])
        assert got[idx].item() == pytest.approx(want.item(), abs=1e-12)
    pgot = sat_separation(box_corners(ego), box_corners(agents))
    torch.testing.assert_close(pgot, got, atol=1e-9, rtol=0)
    assert torch.equal(box_overlap(ego, agents), got <= 0)


def test_gradcheck_float64() -> None:
    a = torch.tensor([[0.0, 0.0, 4.0, 2.0, 0.3], [1.0, -2.0, 3.0, 1.5, 1.0]], dtype=torch.float64)
    b = torch.tensor([[1.5, 0.7, 4.5, 1.8, -0.4], [6.0, 1.0, 2.0, 1.0, 2.0]], dtype=torch.float64)
    assert torch.autograd.gradcheck(
        box_separation, (a.requires_grad_(), b.requires_grad_()), eps=1e-6, atol=1e-6
    )
    pa = box_corners(a.detach()).requires_grad_()
    pb = (box_corners(b.detach()) + 0.01 * torch.arange(8.0).view(4, 2)).requires_grad_()
    assert torch.autograd.gradcheck(sat_separation, (pa, pb), eps=1e-6, atol=1e-6)


def test_gradients_finite_at_kinks() -> None:
    a = torch.zeros(2, 5, dtype=torch.float64)
    a[:, 2:4] = torch.tensor([[4.0, 2.0], [0.0, 0.0]])
    a.requires_grad_()
    b = a.detach().clone().requires_grad_()  # identical boxes: abs(0) everywhere
    box_separation(a, b).sum().backward()
    assert torch.isfinite(a.grad).all() and torch.isfinite(b.grad).all()
    p = torch.tensor([[1.0, 1.0], [1.0, 1.0], [2.0, 1.0]], dtype=torch.float64).requires_grad_()
    q = torch.tensor([[1.0, 1.0]], dtype=torch.float64).requires_grad_()
    sat_separation(p, q).backward()
    assert torch.isfinite(p.grad).all() and torch.isfinite(q.grad).all()


# ----------------------------------------------------------------------------- headings


def test_trajectory_headings_cases() -> None:
    zero2, zero = torch.zeros(2), torch.tensor(0.3)
    straight = torch.stack([torch.arange(1.0, 6.0), torch.arange(1.0, 6.0)], -1)
    torch.testing.assert_close(
        trajectory_headings(straight, zero2, zero), torch.full((5,), math.pi / 4)
    )
    turn = torch.tensor([[1.0, 0.0], [2.0, 0.0], [2.0, 1.0], [1.0, 1.0]])
    want = torch.tensor([0.0, 0.0, math.pi / 2, math.pi])
    torch.testing.assert_close(trajectory_headings(turn, zero2, zero), want)
    reverse = torch.tensor([[-1.0, 0.0], [-2.0, 0.0]])
    torch.testing.assert_close(trajectory_headings(reverse, zero2, zero), torch.full((2,), math.pi))
    parked = torch.zeros(6, 2)
    torch.testing.assert_close(trajectory_headings(parked, zero2, zero), torch.full((6,), 0.3))
    g = torch.Generator().manual_seed(0)
    jitter = 0.01 * (torch.rand(6, 2, generator=g) - 0.5)
    torch.testing.assert_close(trajectory_headings(jitter, zero2, zero), torch.full((6,), 0.3))
    # a stop in the middle keeps the last heading; NaN offsets keep it too
    stop = torch.tensor([[1.0, 0.0], [1.0, 1.0], [1.0, 1.0], [float("nan"), 0.0], [1.0, 2.0]])
    got = trajectory_headings(stop, zero2, zero)
    want = torch.tensor([0.0, math.pi / 2, math.pi / 2, math.pi / 2, math.pi / 2])
    torch.testing.assert_close(got, want)
    t = stop.clone().requires_grad_()
    trajectory_headings(t, zero2, zero).sum().backward()
    assert torch.isfinite(t.grad).all()


def test_trajectory_boxes_broadcast() -> None:
    traj = torch.zeros(2, 3, 4, 2)
    traj[..., 0] = torch.arange(1.0, 5.0)
    boxes = trajectory_boxes(traj, torch.tensor([4.5, 1.9]), torch.zeros(2, 3, 2), torch.zeros(()))
    assert boxes.shape == (2, 3, 4, 5)
    torch.testing.assert_close(boxes[..., 2], torch.full((2, 3, 4), 4.5))
    torch.testing.assert_close(boxes[..., 4], torch.zeros(2, 3, 4))
    assert trajectory_boxes(traj[:, :0], torch.ones(2), torch.zeros(2), torch.zeros(())).shape == (
        2,
        0,
        4,
        5,
    )


# ----------------------------------------------------------------------------- validation


def test_bad_inputs_raise() -> None:
    good = torch.zeros(3, 5)
    with pytest.raises(ValueError, match="boxes_a"):
        box_separation(torch.zeros(3, 4), good)
    with pytest.raises(TypeError, match="boxes_b"):
        box_overlap(good, torch.zeros(3, 5, dtype=torch.long))
    with pytest.raises(ValueError, match="do not broadcast"):
        box_overlap(good, torch.zeros(2, 5))
    with pytest.raises(ValueError, match="poly_b"):
        sat_overlap(torch.zeros(3, 4, 2), torch.zeros(3, 4, 3))
    with pytest.raises(ValueError, match="poly_a"):
        sat_separation(torch.zeros(3, 0, 2), torch.zeros(3, 4, 2))
    with pytest.raises(ValueError, match="start_xy"):
        trajectory_headings(torch.zeros(4, 2), torch.zeros(3), torch.zeros(()))
    with pytest.raises(ValueError, match="min_step"):
        trajectory_headings(torch.zeros(4, 2), torch.zeros(2), torch.zeros(()), min_step=-1.0)
    with pytest.raises(TypeError, match="boxes"):
        box_corners([1.0, 2.0, 3.0, 4.0, 5.0])  # type: ignore[arg-type]  # deliberate misuse
    if torch.cuda.is_available():
        with pytest.raises(ValueError, match="device"):
            box_overlap(good, good.cuda())


def test_empty_and_dtypes() -> None:
    e = torch.zeros(0, 5)
    assert box_overlap(e, e).shape == (0,)
    assert box_separation(e, torch.zeros(2, 1, 5)).shape == (2, 0)
    assert sat_overlap(torch.zeros(0, 4, 2), torch.zeros(0, 3, 2)).shape == (0,)
    h = torch.tensor([[0.0, 0, 4, 2, 0]], dtype=torch.float16)
    assert box_separation(h, h).dtype == torch.float32
    assert box_separation(h, h.double()).dtype == torch.float64
    assert box_overlap(h, h).dtype == torch.bool


@pytest.mark.parametrize("value", [math.nan, math.inf])
@pytest.mark.parametrize("kernels", ["auto", "reference"])
def test_one_polygon_pair_with_a_non_finite_vertex_is_nan(
    value: float, kernels: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """One (N, 2) pair gives what the same pair in a batch gives (it raised IndexError)."""
    monkeypatch.setenv("PGS_KERNELS", kernels)
    a = torch.tensor([[0.0, 0], [1, 0], [1, 1], [value, 1]])
    b = torch.tensor([[0.5, 0.5], [2, 0.5], [2, 2]])
    sep, mask = sat_separation(a, b), sat_overlap(a, b)
    assert sep.shape == mask.shape == ()
    assert sep.isnan() and sat_separation(a[None], b[None])[0].isnan()
    assert mask == sat_overlap(a[None], b[None])[0]
    assert not mask  # NaN never overlaps


def test_benchmark_quick_smoke(tmp_path: Path) -> None:
    cmd = [sys.executable, str(ROOT / "benchmarks" / "sat_throughput.py"), "--smoke"]
    res = subprocess.run(
        [*cmd, "--out", str(tmp_path)], capture_output=True, text=True, timeout=120
    )
    assert res.returncode == 0, res.stderr[-2000:]
    assert (tmp_path / "sat_throughput.json").exists()
    assert (tmp_path / "sat_throughput.md").read_text().count("|") > 10


@given(st.lists(st.lists(st.sampled_from([0, 1, 2, 3]), max_size=4), min_size=1, max_size=3))
def test_broadcast_shapes_is_torchs(shapes: list[list[int]]) -> None:
    """The plain-Python broadcast of the box paths gives torch's result, or torch's error."""
    from pgs_supervision._validation import broadcast_shapes

    try:
        want = torch.broadcast_shapes(*shapes)
    except RuntimeError as e:
        with pytest.raises(RuntimeError, match=str(e).split(":")[0][:30]):
            broadcast_shapes(*shapes)
        return
    got = broadcast_shapes(*shapes)
    assert type(got) is torch.Size and got == want


@pytest.mark.parametrize(
    ("shape_a", "shape_b", "dtype_a", "dtype_b"),
    [
        ((7, 5), (7, 5), torch.float32, torch.float32),  # the fast path
        ((2, 3, 5), (2, 3, 5), torch.float64, torch.float64),  # the fast path
        ((5,), (5,), torch.float32, torch.float32),  # the fast path, no batch
        ((0, 5), (0, 5), torch.float32, torch.float32),  # the fast path, empty
        ((7, 5), (1, 5), torch.float32, torch.float32),  # broadcast
        ((3, 1, 5), (4, 5), torch.float32, torch.float32),  # broadcast
        ((7, 5), (7, 5), torch.float16, torch.float16),  # half: computed in float32
        ((7, 5), (7, 5), torch.float32, torch.float64),  # mixed: float64
    ],
)
def test_box_paths_agree_on_every_operand_layout(
    shape_a: tuple[int, ...], shape_b: tuple[int, ...], dtype_a: torch.dtype, dtype_b: torch.dtype
) -> None:
    """The box entry's shortcut for one shape and one dtype matches the checked path.

    Same tensors, batch and values (as the reference); every other call takes the checked
    path, so half precision, mixed dtypes and broadcasting still convert.
    """
    from pgs_supervision import _reference
    from pgs_supervision.sat import _prepare_boxes

    g = torch.Generator().manual_seed(3)
    a = (torch.rand(shape_a, generator=g, dtype=torch.float64) * 4).to(dtype_a)
    b = (torch.rand(shape_b, generator=g, dtype=torch.float64) * 4).to(dtype_b)
    pa, pb, batch = _prepare_boxes(a, b)
    assert batch == torch.broadcast_shapes(shape_a[:-1], shape_b[:-1])
    want_dtype = torch.float64 if torch.float64 in (dtype_a, dtype_b) else torch.float32
    assert pa.dtype == pb.dtype == want_dtype
    if shape_a == shape_b and dtype_a == dtype_b and dtype_a in (torch.float32, torch.float64):
        assert pa is a and pb is b  # no copy, no view
    ref = _reference.box_separation(pa, pb)
    far = ref.abs() > NEAR
    torch.testing.assert_close(box_separation(a, b), ref, atol=1e-5, rtol=1e-5)
    assert torch.equal(box_overlap(a, b)[far], (ref <= 0)[far])
    # an operand of the same shape but strided fields takes the checked path's copy
    wide = torch.zeros(*pa.shape[:-1], 10, dtype=pa.dtype)
    wide[..., ::2] = pa
    strided = wide[..., ::2]
    torch.testing.assert_close(box_separation(strided, pb), ref, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize(
    ("a", "b", "err", "match"),
    [
        (torch.zeros(3, 4), torch.zeros(3, 4), ValueError, r"`boxes_a` must have shape"),
        (torch.zeros(3, 5, dtype=torch.int64), torch.zeros(3, 5), TypeError, r"`boxes_a`"),
        (torch.zeros(3, 5), torch.zeros(3, 5, dtype=torch.int32), TypeError, r"`boxes_b`"),
        (torch.zeros(()), torch.zeros(()), ValueError, r"`boxes_a` must have shape"),
        (torch.zeros(3, 5), torch.zeros(4, 5), ValueError, r"`boxes_a` \(3,\) and `boxes_b`"),
    ],
)
def test_box_entry_names_bad_operands_of_one_shape(
    a: Tensor, b: Tensor, err: type[Exception], match: str
) -> None:
    with pytest.raises(err, match=match):
        box_overlap(a, b)
    with pytest.raises(err, match=match):
        box_separation(a, b)
