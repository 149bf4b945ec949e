"""One NaN rule, the reference's: the C kernels give NaN exactly where the eager reference does.

The reference (``PGS_KERNELS=reference``, the same ops) is the oracle. The C kernels are
built without multiply-add contraction (``-ffp-contract=off`` in ``setup.py``): a fused
``ca * sb - sa * cb`` is not 0 for equal headings, so an infinite width times that
"sine" gave a finite separation where the reference has ``inf * 0 = NaN``, and the
heading gradient of parallel boxes took a share through that sine. These tests run in
every CPU variant (``.ci/emulated-cpus`` runs them on emulated AVX2 and SSE4 CPUs).
"""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from pgs_supervision import _cpu

OPS = torch.ops.pgs_supervision
pytestmark = pytest.mark.skipif(not _cpu.available(), reason="no C kernels installed")

SPECIALS = [math.nan, math.inf, -math.inf, 0.0, -0.0]
#: Finite values or the specials: moderate magnitudes, so that no sum of finite terms
#: overflows (the kernels and the reference sum in different orders).
values = st.one_of(
    st.sampled_from(SPECIALS),
    st.floats(-40.0, 40.0, allow_nan=False, width=32),
    st.floats(-40.0, 40.0, allow_nan=False, width=32),
)


def reference(op: object, *args: object, monkeypatch: pytest.MonkeyPatch) -> object:
    """The same op with every kernel replaced by the eager reference."""
    with monkeypatch.context() as mp:
        mp.setenv("PGS_KERNELS", "reference")
        return op(*args)  # type: ignore[operator]


def assert_same_nans(got: torch.Tensor, want: torch.Tensor) -> None:
    assert got.shape == want.shape
    bad = (got.isnan() != want.isnan()).nonzero()
    assert not len(bad), f"NaN placement differs at {bad[:5].tolist()} (of {len(bad)})"


def tensor(
    draw: st.DrawFn, shape: tuple[int, ...], elements: st.SearchStrategy = values
) -> torch.Tensor:
    """A tensor of ``shape`` whose entries are drawn from a small drawn pool (fast to draw)."""
    pool = torch.tensor(draw(st.lists(elements, min_size=1, max_size=12)), dtype=torch.float32)
    g = torch.Generator().manual_seed(draw(st.integers(0, 2**16)))
    return pool[torch.randint(len(pool), shape, generator=g)]


# --------------------------------------------------------------------------- boxes


def test_an_infinite_width_of_parallel_boxes_gives_nan(monkeypatch: pytest.MonkeyPatch) -> None:
    """Equal headings: |sin| of the relative heading is exactly 0, and inf * 0 is NaN.

    Fused into a multiply-add the sine was ~1e-8, and the separation came out -2.63.
    """
    a = torch.tensor([[1.0, 2.0, 4.0, math.inf, 0.3]])
    b = torch.tensor([[3.0, 1.0, 4.5, 1.8, 0.3]])
    want = reference(OPS.box_separation, a, b, monkeypatch=monkeypatch)
    assert torch.isnan(want).all()
    assert torch.isnan(OPS.box_separation(a, b)).all()
    assert not OPS.box_overlap(a, b).any()  # NaN does not overlap
    ga, gb = OPS.box_separation_grads(a, b, torch.ones(1))
    ra, rb = reference(OPS.box_separation_grads, a, b, torch.ones(1), monkeypatch=monkeypatch)
    assert_same_nans(ga, ra)
    assert_same_nans(gb, rb)


def test_parallel_boxes_put_the_heading_gradient_on_one_box(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Equal headings: the maximal gap's box alone takes the heading gradient.

    The gradient of |sin| is sign(0) = 0 there, so the other box's heading gradient is 0
    (exactly in C, ~1e-9 in the reference). With a fused sine both boxes took a share in
    9,998 of 10,000 pairs. Which box takes it is a tie between the two boxes' length (or
    width) axes whenever their gaps are equal, decided by the last bit of |cos| of the
    relative heading; C's polynomial cos/sin round differently from torch's, so only the
    total is compared pair by pair.
    """
    g = torch.Generator().manual_seed(0)
    n = 10_000
    a = torch.rand(n, 5, generator=g) * 4 + 1
    b = torch.rand(n, 5, generator=g) * 4 + 1
    b[:, 4] = a[:, 4]
    grad = torch.rand(n, generator=g) + 0.5
    ga, gb = OPS.box_separation_grads(a, b, grad)
    ra, rb = reference(OPS.box_separation_grads, a, b, grad, monkeypatch=monkeypatch)
    assert ((ga[:, 4] == 0) | (gb[:, 4] == 0)).all()
    # The reference's autograd sums (g ca)(-sb) + (g sa) cb for that zero: ~1e-9, not 0.
    assert (torch.minimum(ra[:, 4].abs(), rb[:, 4].abs()) < 1e-6).all()
    torch.testing.assert_close(ga[:, 4] + gb[:, 4], ra[:, 4] + rb[:, 4], atol=2e-5, rtol=1e-5)
    torch.testing.assert_close(ga[:, :4], ra[:, :4], atol=2e-5, rtol=1e-5)
    torch.testing.assert_close(gb[:, :4], rb[:, :4], atol=2e-5, rtol=1e-5)
    same_box = (ga[:, 4] == 0) == (ra[:, 4].abs() < 1e-6)
    assert same_box.float().mean() > 0.8  # measured 0.93: the ties above


@pytest.mark.parametrize(
    ("a", "b", "grad"),
    [
        # Shrunk by hypothesis: a NaN separation, its gradient through all four gaps.
        ([math.nan] * 4 + [-0.0], [0.0, -math.inf, 16.271059, 0.0, -0.0], -math.inf),
        # An infinite gradient times the zero sine of a heading 0: NaN, not -inf.
        ([0.0, 0.0, 0.0, 0.0, 1.0], [1.0, 0.0, 1.0, -1.0, 0.0], math.inf),
    ],
)
def test_box_gradient_of_an_infinite_grad_as_the_reference(
    a: list[float], b: list[float], grad: float, monkeypatch: pytest.MonkeyPatch
) -> None:
    args = (torch.tensor([a]), torch.tensor([b]), torch.tensor([grad]))
    got = OPS.box_separation_grads(*args)
    want = reference(OPS.box_separation_grads, *args, monkeypatch=monkeypatch)
    for g, w in zip(got, want, strict=True):
        assert_same_nans(g, w)
        torch.testing.assert_close(g, w, equal_nan=True)


@st.composite
def box_pairs(draw: st.DrawFn) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    # Up to three tiles of 64 pairs: the vector tile path and the scalar tail.
    n = draw(st.integers(1, 200))
    a, b = tensor(draw, (n, 5)), tensor(draw, (n, 5))
    same = tensor(draw, (n,), st.sampled_from([0.0, 1.0])) > 0
    b[same, 4] = a[same, 4]  # parallel pairs, where the sine is exactly 0
    finite = st.floats(-40.0, 40.0, allow_nan=False, width=32)
    return a, b, tensor(draw, (n,), finite)


@given(box_pairs())
def test_box_kernels_put_nan_where_the_reference_does(
    pairs: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
) -> None:
    """Separations and gradients, NaN, +-inf and signed zeros among the boxes' fields.

    The upstream gradient is finite here. An infinite one times a zero weight is NaN, so
    where two gaps tie (parallel boxes: a length axis of each box), which gap the gradient
    takes decides where the NaN goes, and C's polynomial cos/sin break such ties
    differently from torch's (see the parallel-boxes test); the cases without a tie are
    the named ones above.
    """
    a, b, grad = pairs
    with pytest.MonkeyPatch.context() as mp:
        sep = OPS.box_separation(a, b)
        ga, gb = OPS.box_separation_grads(a, b, grad)
        mp.setenv("PGS_KERNELS", "reference")
        ref = OPS.box_separation(a, b)
        ra, rb = OPS.box_separation_grads(a, b, grad)
    assert_same_nans(sep, ref)
    torch.testing.assert_close(sep, ref, atol=1e-4, rtol=1e-5, equal_nan=True)
    assert_same_nans(ga, ra)
    assert_same_nans(gb, rb)


# --------------------------------------------------------------------------- NTPS hinge


def hinge_case(
    t: int, b: int, m: int, a: int, ov: list[bool], w_nan: tuple[int, ...], field: int
) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    args = [
        torch.randn(t, b, m, a, generator=g) * 3,
        torch.randn(t, b, m, a, generator=g) * 3,
        torch.randn(t, b, generator=g),
        torch.randn(t, b, generator=g),
        torch.tensor(ov).view(t, b, m, a),
        torch.rand(b, a, generator=g) * 6,
        torch.rand(b, m, a, generator=g),
    ]
    args[field][w_nan] = math.nan
    return args


@pytest.mark.parametrize(
    ("field", "where", "overlapping", "nan_sample"),
    [
        (2, (0, 0), True, True),  # a NaN ego x at an overlapping step
        (2, (0, 0), False, False),  # ... at a step without overlap: no term
        (5, (0, 1), True, True),  # a NaN beta where its agent overlaps
        (5, (0, 1), False, False),
        (6, (0, 0, 1), False, True),  # a NaN weight: 0 * NaN, with or without overlap
        (6, (0, 0, 1), True, True),
        (0, (0, 0, 0, 1), True, False),  # a NaN agent x is taken as 0
    ],
)
def test_hinge_with_a_nan_input_as_the_reference(
    field: int,
    where: tuple[int, ...],
    overlapping: bool,
    nan_sample: bool,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Sample 0's terms: NaN wherever the reference's (beta - |d|)+ * w is NaN, all of sample 0.

    The C kernel used to skip the pairs without overlap and to clamp a NaN distance to 0,
    so a NaN ego position, beta or weight gave a finite sum.
    """
    t, b, m, a = 2, 2, 1, 3
    ov = [overlapping] * (t * b * m * a)
    args = hinge_case(t, b, m, a, ov, where, field)
    out = OPS.ntps_hinge_sum(*args)
    ref = reference(OPS.ntps_hinge_sum, *args, monkeypatch=monkeypatch)
    assert_same_nans(out, ref)
    assert out[0].isnan().item() == nan_sample
    assert torch.isfinite(out[1])
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5, equal_nan=True)
    grad = torch.tensor([1.0, 0.5])
    grads = OPS.ntps_hinge_sum_backward(*args, grad)
    ref_grads = reference(OPS.ntps_hinge_sum_backward, *args, grad, monkeypatch=monkeypatch)
    for got, want in zip(grads, ref_grads, strict=True):
        assert_same_nans(got, want)
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5, equal_nan=True)


@st.composite
def hinge_inputs(draw: st.DrawFn) -> list[torch.Tensor]:
    t, b = draw(st.integers(0, 3)), draw(st.integers(1, 3))
    m, a = draw(st.integers(1, 2)), draw(st.integers(1, 40))
    overlap = tensor(draw, (t, b, m, a), st.sampled_from([0.0, 1.0])) > 0
    return [
        tensor(draw, (t, b, m, a)),
        tensor(draw, (t, b, m, a)),
        tensor(draw, (t, b)),
        tensor(draw, (t, b)),
        overlap,
        tensor(draw, (b, a)),
        tensor(draw, (b, m, a)),
        tensor(draw, (b,)),
    ]


@given(hinge_inputs())
def test_hinge_kernels_put_nan_where_the_reference_does(args: list[torch.Tensor]) -> None:
    """Forward and backward, every input with NaN, +-inf and signed zeros among its values."""
    *inputs, grad = args
    with pytest.MonkeyPatch.context() as mp:
        out = OPS.ntps_hinge_sum(*inputs)
        grads = OPS.ntps_hinge_sum_backward(*inputs, grad)
        mp.setenv("PGS_KERNELS", "reference")
        ref = OPS.ntps_hinge_sum(*inputs)
        ref_grads = OPS.ntps_hinge_sum_backward(*inputs, grad)
    assert_same_nans(out, ref)
    torch.testing.assert_close(out, ref, atol=1e-3, rtol=1e-5, equal_nan=True)
    for got, want in zip(grads, ref_grads, strict=True):
        assert_same_nans(got, want)
        torch.testing.assert_close(got, want, atol=1e-3, rtol=1e-5, equal_nan=True)
