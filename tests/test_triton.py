"""The Triton kernels (``pgs_supervision._triton``) against the eager reference.

On a machine without CUDA they run on CPU tensors under Triton's interpreter; the variable
``TRITON_INTERPRET=1`` must be set before the kernels are defined, so it is set here before
``triton`` is imported. If the module was already imported without it (by an earlier test
module in the same process), a private interpreted copy of it is loaded for these tests.
"""

from __future__ import annotations

import importlib.util
import math
import os
from collections.abc import Iterator
from types import ModuleType

import pytest
import torch

CUDA = torch.cuda.is_available()
if not CUDA:
    os.environ.setdefault("TRITON_INTERPRET", "1")
pytest.importorskip("triton")

from hypothesis import HealthCheck, assume, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from torch import Tensor  # noqa: E402

from pgs_supervision import _reference, sat  # noqa: E402
from pgs_supervision import _triton as _loaded  # noqa: E402


def _kernels() -> ModuleType:
    if CUDA or not _loaded._compiled(_loaded._box_pairs_kernel):
        return _loaded
    if os.environ.get("TRITON_INTERPRET") != "1":
        pytest.skip(
            "no CUDA and TRITON_INTERPRET is not 1: the Triton kernels cannot run here",
            allow_module_level=True,
        )
    spec = importlib.util.spec_from_file_location("_pgs_triton_interpreted", _loaded.__file__)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    if module._compiled(module._box_pairs_kernel):
        pytest.skip("the Triton interpreter could not be enabled", allow_module_level=True)
    return module


K = _kernels()
# NumPy (the interpreter) warns where NaN/Inf inputs meet; the tests want exactly those.
pytestmark = pytest.mark.filterwarnings(
    "ignore:(invalid value|overflow) encountered:RuntimeWarning"
)
DEVICE = torch.device("cuda" if CUDA else "cpu")
SETTINGS = settings(
    max_examples=50,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


@pytest.fixture(autouse=True, scope="module")
def _small_blocks() -> Iterator[None]:
    """Small programs on CPU, so the small test inputs span several programs and tails."""
    saved = K.BLOCK_PAIRS, K.BLOCK_LANES
    if not CUDA:
        K.BLOCK_PAIRS, K.BLOCK_LANES = 64, 8
    yield
    K.BLOCK_PAIRS, K.BLOCK_LANES = saved


# --------------------------------------------------------------------------- helpers


def ref_sep(a: Tensor, b: Tensor) -> Tensor:
    return _reference.box_sep_fields(a, b)


def scale(a: Tensor, b: Tensor) -> Tensor:
    """Per pair: 1 + the largest finite coordinate or size (the scene extent)."""
    x = torch.cat(torch.broadcast_tensors(a[..., :4], b[..., :4]), -1).abs().double()
    x = torch.where(torch.isfinite(x), x, 0.0)
    return 1.0 + x.amax(-1)


def check_sep(a: Tensor, b: Tensor, rel: float | None = None) -> None:
    """box_pairs (both outputs) of ``a``, ``b`` (expanded to one shape) vs the reference."""
    ab = torch.broadcast_tensors(a, b)
    sep = K.box_pairs(*ab, mask=False)
    ovl = K.box_pairs(*ab, mask=True)
    ref = ref_sep(a, b)
    assert sep.shape == ovl.shape == ref.shape and sep.dtype == ref.dtype
    assert ovl.dtype == torch.bool and sep.is_contiguous()
    if rel is None:
        rel = 1e-5 if a.dtype == torch.float32 else 1e-10
    nan = torch.isnan(ref)
    assert torch.equal(torch.isnan(sep), nan)
    inf = torch.isinf(ref)
    assert torch.equal(sep[inf], ref[inf])
    tol = rel * scale(a, b)
    fin = ~nan & ~inf
    err = (sep.double() - ref.double()).abs()
    assert bool((err[fin] <= tol[fin]).all()), f"max error {err[fin].max()}"
    clear = (ref.double().abs() > tol) | nan | inf
    assert torch.equal(ovl[clear], (ref <= 0)[clear])


def rand_boxes(*shape: int, dtype: torch.dtype = torch.float32, seed: int = 0) -> Tensor:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(*shape, 5, generator=g, dtype=torch.float64)
    x[..., :2] *= 4.0
    x[..., 2:4] = 0.5 + 3.0 * x[..., 2:4].abs()
    x[..., 4] *= 3.0
    return x.to(dtype).to(DEVICE)


# --------------------------------------------------------------------------- box_pairs

coord = st.one_of(
    st.floats(-30, 30),
    st.sampled_from([0.0, 1.0, -1.0, 1e4, math.nan, math.inf, -math.inf]),
)
size = st.one_of(st.floats(0, 10, width=32), st.sampled_from([0.0, 2.0, math.nan, math.inf]))
heading = st.one_of(
    st.floats(-7, 7, width=32),
    st.sampled_from(
        [0.0, math.pi / 2, math.pi, 1e4, 1e8, -1e8, 1e30, -3e38, 3e38, math.nan, math.inf]
    ),
)
box = st.tuples(coord, coord, size, size, heading)


@st.composite
def box_pair_rows(draw: st.DrawFn) -> tuple[list[tuple[float, ...]], list[tuple[float, ...]]]:
    """Pairs of boxes, mixing random ones with touching, nested and identical pairs."""
    n = draw(st.integers(1, 90))
    rows_a, rows_b = [], []
    for _ in range(n):
        a = draw(box)
        kind = draw(st.sampled_from(["random", "touching", "nested", "same"]))
        if kind == "random":
            b = draw(box)
        elif kind == "touching":  # b next to a along a's axis, same heading
            h = a[4] if math.isfinite(a[4]) else 0.0
            d = (a[2] + 2.0) / 2.0
            b = (a[0] + d * math.cos(h), a[1] + d * math.sin(h), 2.0, a[3], h)
        elif kind == "nested":
            b = (a[0], a[1], a[2] / 2.0, a[3] / 2.0, draw(heading))
        else:
            b = a
        rows_a.append(a)
        rows_b.append(b)
    return rows_a, rows_b


@SETTINGS
@given(box_pair_rows(), st.sampled_from([torch.float32, torch.float64]))
def test_box_pairs_matches_reference(
    rows: tuple[list[tuple[float, ...]], list[tuple[float, ...]]], dtype: torch.dtype
) -> None:
    a = torch.tensor(rows[0], dtype=dtype, device=DEVICE)
    b = torch.tensor(rows[1], dtype=dtype, device=DEVICE)
    check_sep(a, b)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_huge_and_special_headings(dtype: torch.dtype) -> None:
    """Full range reduction: every finite heading agrees; NaN/Inf headings give NaN."""
    h = torch.tensor([0.0, 1.0, 1e4 + 0.5, 1e8, -1e8, 1e30, -3e38, 3e38, math.inf, math.nan])
    a = torch.zeros(len(h), 5, dtype=dtype)
    a[:, 2], a[:, 3], a[:, 4] = 4.0, 2.0, h.to(dtype)
    b = torch.tensor([[3.0, 1.0, 4.0, 2.0, 0.3]], dtype=dtype).expand(len(h), 5)
    a, b = a.to(DEVICE), b.to(DEVICE)
    check_sep(a, b, rel=1e-6 if dtype == torch.float32 else 1e-12)
    check_sep(b, a, rel=1e-6 if dtype == torch.float32 else 1e-12)
    sep = K.box_pairs(a, b.contiguous(), mask=False)
    assert torch.isfinite(sep[:-2]).all() and torch.isnan(sep[-2:]).all()
    assert not K.box_pairs(a, b, mask=True)[-2:].any()


def test_broadcast_layout_is_read_in_place() -> None:
    """(N, 1, T, 5) x (1, A, T, 5): stride-0 dims, no copy, merged to few dims."""
    a = rand_boxes(3, 1, 4, seed=1)
    b = rand_boxes(1, 5, 4, seed=2)
    ea, eb = torch.broadcast_tensors(a, b)
    assert ea.stride(1) == 0 and eb.stride(0) == 0
    ops, sizes, strides, idx64 = K._strided_layout(ea.shape[:-1], [ea, eb], [1, 1])
    assert ops[0] is ea and ops[1] is eb and not idx64
    assert sizes == [1, 3, 5, 4] and strides[0] == [0, 20, 0, 5]
    check_sep(a, b)


def test_noncontiguous_layouts() -> None:
    base = rand_boxes(6, 7, seed=3)
    check_sep(base.transpose(0, 1), base.flip(0).transpose(0, 1))  # transposed
    check_sep(base[::2, 1::3], base[1::2, 2::3])  # sliced
    fields = rand_boxes(9, seed=4).T.contiguous().T  # field stride 9, pair stride 1
    assert fields.stride() == (1, 9)
    check_sep(fields, rand_boxes(9, seed=5))
    check_sep(rand_boxes(5, seed=6)[:, None, :], fields[None, :, :])


def test_many_strided_dims_fall_back_to_a_copy() -> None:
    base = rand_boxes(2, 3, 2, 3, 2, seed=7).permute(0, 2, 4, 1, 3, 5)
    other = rand_boxes(1, 3, 1, 3, 1, seed=8).permute(0, 2, 4, 1, 3, 5)
    ea, eb = torch.broadcast_tensors(base, other)
    assert len(K._merge_dims(ea.shape[:-1], [ea.stride()[:-1], eb.stride()[:-1]])) > K.MAX_DIMS
    ops, _, _, _ = K._strided_layout(ea.shape[:-1], [ea, eb], [1, 1])
    assert ops[0].is_contiguous() and ops[1].is_contiguous()
    check_sep(base, other)


def test_zero_dim_and_empty_batches(monkeypatch: pytest.MonkeyPatch) -> None:
    check_sep(rand_boxes(seed=9), rand_boxes(seed=10))  # shape (5,)
    assert K.box_pairs(rand_boxes(), rand_boxes(), mask=True).shape == ()

    def no_launch(*args: object, **kwargs: object) -> None:
        raise AssertionError("launched on an empty batch")

    monkeypatch.setattr(K, "wrap_triton", no_launch)
    for shape in [(0,), (3, 0), (0, 4, 2)]:
        a = rand_boxes(*shape)
        assert K.box_pairs(a, a, mask=False).shape == shape
        assert K.box_pairs(a, a, mask=True).dtype == torch.bool
        ga, gb = K.box_separation_backward(a, a, torch.ones(shape, device=DEVICE))
        assert ga.shape == gb.shape == (*shape, 5)


def test_64_bit_offsets(monkeypatch: pytest.MonkeyPatch) -> None:
    """The int64 index path (taken beyond 2**31 elements) gives the same results."""
    monkeypatch.setattr(K, "_INT32_LIMIT", 100)
    a, b = rand_boxes(7, 1, seed=11), rand_boxes(1, 30, seed=12)
    assert K._strided_layout((7, 30), list(torch.broadcast_tensors(a, b)), [1, 1])[3]
    check_sep(a, b)
    grad = torch.randn(7, 30, generator=torch.Generator().manual_seed(0)).to(DEVICE)
    check_backward(a.expand(7, 30, 5), b.expand(7, 30, 5), grad, 1e-4)


# --------------------------------------------------------------------------- backward


def check_backward(a: Tensor, b: Tensor, grad: Tensor, tol: float) -> None:
    ar = a.detach().clone().requires_grad_()
    br = b.detach().clone().requires_grad_()
    (ref_sep(ar, br) * grad).sum().backward()
    assert ar.grad is not None and br.grad is not None
    ga, gb = K.box_separation_backward(a, b, grad)
    assert ga.is_contiguous() and gb.is_contiguous() and ga.dtype == a.dtype
    torch.testing.assert_close(ga, ar.grad, rtol=tol, atol=tol)
    torch.testing.assert_close(gb, br.grad, rtol=tol, atol=tol)


def well_separated(a: Tensor, b: Tensor) -> bool:
    """No ties between the gaps and no kinks (|x| at 0) near the inputs."""
    a, b = (t.double() for t in torch.broadcast_tensors(a, b))
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    ca, sa, cb, sb = a[..., 4].cos(), a[..., 4].sin(), b[..., 4].cos(), b[..., 4].sin()
    la, wa, lb, wb = a[..., 2] / 2, a[..., 3] / 2, b[..., 2] / 2, b[..., 3] / 2
    cs, ss = ca * cb + sa * sb, ca * sb - sa * cb
    c, s = cs.abs(), ss.abs()
    p = torch.stack([dx * ca + dy * sa, dy * ca - dx * sa, dx * cb + dy * sb, dy * cb - dx * sb])
    g = p.abs() - torch.stack(
        [la + lb * c + wb * s, wa + lb * s + wb * c, lb + la * c + wa * s, wb + la * s + wa * c]
    )
    top = g.topk(2, dim=0).values
    return bool(
        ((top[0] - top[1]) > 1e-3).all()
        and (p.abs() > 1e-3).all()
        and (c > 1e-3).all()
        and (s > 1e-3).all()
    )


@SETTINGS
@given(
    st.integers(0, 2**31 - 1),
    st.integers(1, 6),
    st.integers(1, 6),
    st.sampled_from([torch.float32, torch.float64]),
)
def test_backward_matches_autograd(seed: int, n: int, m: int, dtype: torch.dtype) -> None:
    a = rand_boxes(n, 1, dtype=dtype, seed=seed)
    b = rand_boxes(1, m, dtype=dtype, seed=seed + 1)
    assume(well_separated(a, b))
    g = torch.randn(n, m, generator=torch.Generator().manual_seed(seed), dtype=dtype)
    tol = 1e-4 if dtype == torch.float32 else 1e-9
    check_backward(a.expand(n, m, 5), b.expand(n, m, 5), g.to(DEVICE), tol)
    # A broadcast (stride 0) gradient and transposed boxes.
    g0 = torch.ones((), dtype=dtype, device=DEVICE).expand(m, n)
    check_backward(a.expand(n, m, 5).transpose(0, 1), b.expand(n, m, 5).transpose(0, 1), g0, tol)


def test_backward_hand_computed() -> None:
    """Axis-aligned boxes 5 m apart in y: gaps (-2, 3, -2, 3), the tie goes to g2."""
    a = torch.tensor([0.0, 0.0, 4.0, 2.0, 0.0], device=DEVICE)
    b = torch.tensor([1.0, 5.0, 2.0, 2.0, 0.0], device=DEVICE)
    assert K.box_pairs(a, b, mask=False).item() == 3.0
    touching = torch.tensor([2.0, 0.0, 2.0, 2.0, 0.0], device=DEVICE)  # shares a's front edge
    assert K.box_pairs(torch.tensor([0.0, 0.0, 2.0, 2.0, 0.0], device=DEVICE), touching, mask=True)
    ga, gb = K.box_separation_backward(a, b, torch.tensor(2.0, device=DEVICE))
    # g2 = |dy ca - dx sa| - wa/2 - lb/2 |sin(hb - ha)| - wb/2 |cos(hb - ha)|; d/d ha of
    # the offset's projection is -dx = -1, and |sin| has derivative 0 at 0.
    expect_a = torch.tensor([0.0, -1.0, 0.0, -0.5, -1.0], device=DEVICE)
    expect_b = torch.tensor([0.0, 1.0, 0.0, -0.5, 0.0], device=DEVICE)
    torch.testing.assert_close(ga, 2.0 * expect_a, rtol=0, atol=1e-6)
    torch.testing.assert_close(gb, 2.0 * expect_b, rtol=0, atol=1e-6)


def test_backward_all_gaps_tie() -> None:
    """Aligned squares offset diagonally: g1 = g2 = g3 = g4 = 1, and g1 carries the gradient."""
    a = torch.tensor([0.0, 0.0, 2.0, 2.0, 0.0], device=DEVICE)
    b = torch.tensor([3.0, 3.0, 2.0, 2.0, 0.0], device=DEVICE)
    ga, gb = K.box_separation_backward(a, b, torch.tensor(1.0, device=DEVICE))
    # g1 = |dx ca + dy sa| - la/2 - lb/2 c - wb/2 s: d/d ha = sign(p1) p2 = dy = 3.
    torch.testing.assert_close(ga, torch.tensor([-1.0, 0.0, -0.5, 0.0, 3.0], device=DEVICE))
    torch.testing.assert_close(gb, torch.tensor([1.0, 0.0, -0.5, 0.0, 0.0], device=DEVICE))


def test_backward_huge_headings_finite() -> None:
    a = rand_boxes(6, seed=13)
    a[:, 4] = torch.tensor([1e8, -1e8, 1e30, -3e38, 3e38, 1e4])
    b = rand_boxes(6, seed=14)
    ga, gb = K.box_separation_backward(a, b, torch.ones(6, device=DEVICE))
    assert torch.isfinite(ga).all() and torch.isfinite(gb).all()
    if well_separated(a, b):
        check_backward(a, b, torch.ones(6, device=DEVICE), 1e-4)


# --------------------------------------------------------------------------- trajectories


def traj_reference(
    args: tuple[Tensor, ...], min_step: float
) -> tuple[Tensor, Tensor, tuple[Tensor, ...]]:
    """The eager mask, with its separations and offset lengths (for the tolerances)."""
    ax, ay, ex, ey, a_start, e_start, a_size, e_size = args
    agent_ok = torch.isfinite(ax) & torch.isfinite(ay)
    ego_ok = torch.isfinite(ex) & torch.isfinite(ey)
    ac, as_ = _reference.trajectory_directions(
        ax, ay, a_start[0], a_start[1], a_start[2], min_step=min_step, dim=0
    )
    ex0, ey0 = torch.nan_to_num(ex), torch.nan_to_num(ey)
    ec, es = _reference.trajectory_directions(
        ex0, ey0, e_start[0], e_start[1], e_start[2], min_step=min_step, dim=0
    )
    sep = _reference.box_sep_dirs(
        torch.where(agent_ok, ax, 0.0) - ex0[:, :, None, None],
        torch.where(agent_ok, ay, 0.0) - ey0[:, :, None, None],
        e_size[0, None, :, None, None],
        e_size[1, None, :, None, None],
        ec[:, :, None, None],
        es[:, :, None, None],
        a_size[0, None, :, None],
        a_size[1, None, :, None],
        ac,
        as_,
    )
    mask = (sep <= 0) & agent_ok & ego_ok[:, :, None, None]
    lens = (
        _reference.step_offsets(ax, ay, a_start[0], a_start[1], min_step, dim=0)[2],
        _reference.step_offsets(ex0, ey0, e_start[0], e_start[1], min_step, dim=0)[2],
    )
    return mask, sep, lens


step = st.one_of(
    st.just(0.0),  # stationary
    st.floats(-0.03, 0.03),  # below min_step
    st.floats(0.2, 3.0),
    st.floats(-3.0, -0.2),
    st.sampled_from([math.nan, math.inf, -math.inf]),
)


@st.composite
def trajectories(draw: st.DrawFn) -> tuple[Tensor, ...]:
    t, b = draw(st.integers(1, 5)), draw(st.integers(1, 2))
    m, a = draw(st.integers(1, 2)), draw(st.integers(1, 5))

    def path(*shape: int) -> Tensor:
        n = math.prod(shape)
        steps = torch.tensor(draw(st.lists(step, min_size=2 * n, max_size=2 * n)))
        start = torch.tensor(draw(st.lists(st.floats(-4, 4), min_size=2, max_size=2)))
        xy = steps.view(2, *shape).nan_to_num(nan=0.0, posinf=0.0, neginf=0.0).cumsum(1)
        xy = xy + start.view(2, *([1] * len(shape)))
        bad = ~torch.isfinite(steps.view(2, *shape))  # a NaN/Inf step is a bad sample
        return torch.where(bad, steps.view(2, *shape), xy)

    axy = path(t, b, m, a)
    exy = path(t, b)
    heads = st.floats(-4, 4) | st.sampled_from([1e8, 1e30, math.nan])
    a_start = torch.tensor(draw(st.lists(st.floats(-4, 4), min_size=2, max_size=2)))
    a_start = torch.cat(
        [
            a_start[:, None].expand(2, b * m * a),
            torch.tensor(draw(st.lists(heads, min_size=b * m * a, max_size=b * m * a)))[None],
        ]
    ).view(3, b, m, a)
    e_start = torch.tensor(
        [[0.0] * b, [0.0] * b, draw(st.lists(heads, min_size=b, max_size=b))]
    ).view(3, b)
    sizes = st.floats(0.0, 5.0)
    a_size = torch.tensor(draw(st.lists(sizes, min_size=2 * b * a, max_size=2 * b * a)))
    e_size = torch.tensor(draw(st.lists(sizes, min_size=2 * b, max_size=2 * b)))
    args = (axy[0], axy[1], exy[0], exy[1], a_start, e_start, a_size.view(2, b, a))
    args = (*args, e_size.view(2, b))
    return tuple(x.float().contiguous().to(DEVICE) for x in args)


def check_trajectories(args: tuple[Tensor, ...], min_step: float) -> None:
    out = K.trajectory_overlap(*args, min_step)
    ref, sep, lens = traj_reference(args, min_step)
    assert out.dtype == torch.bool and out.shape == ref.shape
    # Offsets within float rounding of min_step may turn either way: such inputs are skipped.
    for len2 in lens:
        assume(not bool(((len2 - min_step**2).abs() <= 1e-5 * min_step**2).any()))
    extent = 1.0 + max(float(x.abs().nan_to_num(0.0, 0.0, 0.0).max()) for x in args)
    clear = ~(sep.abs() <= 1e-5 * extent)
    assert torch.equal(out[clear], ref[clear])


@SETTINGS
@given(trajectories())
def test_trajectory_overlap_matches_reference(args: tuple[Tensor, ...]) -> None:
    mask, _, _ = traj_reference(args, sat._DEFAULT_MIN_STEP)
    assert torch.equal(
        mask, _reference.trajectory_overlap(*args, sat._DEFAULT_MIN_STEP)
    )  # the oracle itself
    check_trajectories(args, sat._DEFAULT_MIN_STEP)


@settings(max_examples=8, deadline=None, derandomize=True)
@given(trajectories(), st.sampled_from([0.0, 0.5, 2.0]))
def test_trajectory_overlap_min_step(args: tuple[Tensor, ...], min_step: float) -> None:
    check_trajectories(args, min_step)


def test_trajectory_overlap_cases() -> None:
    """Stationary and creeping agents keep their start heading; NaN padding; T = 1."""
    t, b, m, a = 4, 2, 2, 3
    g = torch.Generator().manual_seed(0)
    ax = torch.randn(t, b, m, a, generator=g).cumsum(0) * 2.0
    ay = torch.randn(t, b, m, a, generator=g).cumsum(0) * 2.0
    ax[:, 0, 0, 0], ay[:, 0, 0, 0] = 1.0, 0.5  # stationary next to the ego
    ax[:, 0, 1, 0] = 1.0 + 0.01 * torch.arange(t)  # creeping: steps below min_step
    ay[:, 0, 1, 0] = 0.0
    ax[:, 1, :, 2] = math.nan  # a padded agent
    ax[2, 1, 0, 1] = math.nan  # one missing step
    ex = torch.linspace(0.0, 3.0, t)[:, None].repeat(1, b)
    ey = torch.zeros(t, b)
    ex[1, 1] = math.inf  # one bad ego step
    a_start = torch.stack([ax[0], ay[0], torch.full((b, m, a), 1.2)])
    e_start = torch.tensor([[-1.0, -1.0], [0.0, 0.0], [0.0, 0.0]])
    a_size = torch.tensor([4.5, 1.9]).view(2, 1, 1).repeat(1, b, a)
    e_size = torch.tensor([[4.0, 4.0], [2.0, 2.0]])
    args = (ax, ay, ex, ey, a_start, e_start, a_size, e_size)
    args = tuple(x.to(DEVICE) for x in args)
    out = K.trajectory_overlap(*args, sat._DEFAULT_MIN_STEP)
    ref = _reference.trajectory_overlap(*args, sat._DEFAULT_MIN_STEP)
    assert torch.equal(out, ref)
    assert out[:, 0, 0, 0].all() and not out[:, 1, :, 2].any() and not out[1, 1].any()
    one = tuple(x[:1] if x.dim() in (2, 4) and x.shape[0] == t else x for x in args)
    assert torch.equal(
        K.trajectory_overlap(*one, sat._DEFAULT_MIN_STEP),
        _reference.trajectory_overlap(*one, sat._DEFAULT_MIN_STEP),
    )
    empty = tuple(x[:0] if x.dim() in (2, 4) and x.shape[0] == t else x for x in args)
    assert K.trajectory_overlap(*empty, sat._DEFAULT_MIN_STEP).shape == (0, b, m, a)
    with pytest.raises(TypeError, match="float32"):
        K.trajectory_overlap(*(x.double() for x in args), sat._DEFAULT_MIN_STEP)


def test_trajectory_overlap_ego_rules() -> None:
    """The ego's start heading, its NaN step (no overlap, nan_to_num'ed for the next offset)."""
    ex = torch.tensor([0.0, 0.0, math.nan, 2.0])[:, None]
    ey = torch.tensor([0.0, 0.01, 0.0, 2.0])[:, None]
    e_start = torch.tensor([[0.0], [0.0], [math.pi / 2]])  # facing +y, standing still
    e_size = torch.tensor([[4.0], [0.2]])
    # Agent 0 lies on the ego's 45-degree heading of step 3 (from (0, 0) after the NaN);
    # agent 1 on its start heading.
    pos = torch.tensor([[3.2, 0.0], [3.2, 1.5]])  # (x, y) x agent
    ax = pos[0].view(1, 1, 1, 2).repeat(4, 1, 1, 1)
    ay = pos[1].view(1, 1, 1, 2).repeat(4, 1, 1, 1)
    a_start = torch.stack([ax[0], ay[0], torch.zeros(1, 1, 2)])
    a_size = torch.full((2, 1, 2), 0.5)
    args = tuple(x.to(DEVICE) for x in (ax, ay, ex, ey, a_start, e_start, a_size, e_size))
    out = K.trajectory_overlap(*args, sat._DEFAULT_MIN_STEP)
    expect = torch.tensor([[False, True], [False, True], [False, False], [True, False]])
    assert torch.equal(
        _reference.trajectory_overlap(*args, sat._DEFAULT_MIN_STEP)[:, 0, 0].cpu(), expect
    )
    assert torch.equal(out[:, 0, 0].cpu(), expect)
