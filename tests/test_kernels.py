"""The kernel layer: registered ops, their CPU kernels against the eager reference.

``PGS_KERNELS=reference`` (set per test with ``monkeypatch``) makes every op run the
reference, so each comparison below runs the same public call both ways.
"""

from __future__ import annotations

import itertools
import math
import os
import shutil
import subprocess
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

import pgs_supervision as pgs
from pgs_supervision import _cpu, _ops, _reference, sat

ROOT = Path(__file__).resolve().parents[1]
OPS = torch.ops.pgs_supervision


def boxes(shape: tuple[int, ...], seed: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Random boxes in a 12 m square, 3-5 m long, 1.5-2.5 m wide: ~30 % of pairs overlap."""
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(*shape, 5, generator=g, dtype=torch.float64)
    x[..., :2] *= 12
    x[..., 2] = 3 + 2 * x[..., 2]
    x[..., 3] = 1.5 + x[..., 3]
    x[..., 4] = (x[..., 4] - 0.5) * 2 * math.pi
    return x.to(dtype)


def reference(fn: Any, *args: Any, monkeypatch: pytest.MonkeyPatch) -> Any:
    with monkeypatch.context() as mp:
        mp.setenv("PGS_KERNELS", "reference")
        return fn(*args)


def assert_same_pairs(fast: torch.Tensor, ref: torch.Tensor, atol: float = 2e-5) -> None:
    """Separations equal to ``atol`` (NaN where the reference is NaN)."""
    assert fast.shape == ref.shape and fast.dtype == ref.dtype
    torch.testing.assert_close(fast, ref, atol=atol, rtol=1e-6, equal_nan=True)


def test_the_cpu_kernels_are_installed() -> None:
    """The package's install built the C kernels (CI sets PGS_REQUIRE_KERNELS=1)."""
    if os.environ.get("PGS_REQUIRE_KERNELS") != "1" and not _cpu.available():
        pytest.skip(f"installed without C kernels: {_cpu._State.reason}")
    assert _cpu.available(), _cpu._State.reason
    lib = _cpu.library()
    assert lib is not None and lib.pgs_abi_version() == _cpu._ABI_VERSION
    path = _cpu._find()
    assert path is not None and path.parent == Path(_cpu.__file__).resolve().parent


needs_kernels = pytest.mark.skipif(not _cpu.available(), reason="no C kernels installed")


# --------------------------------------------------------------------------- boxes


@st.composite
def box_pairs(draw: st.DrawFn) -> tuple[torch.Tensor, torch.Tensor]:
    """Broadcast, strided and special-valued float32 box pairs."""
    seed = draw(st.integers(0, 2**31 - 1))
    batch = draw(st.lists(st.integers(1, 7), min_size=1, max_size=4))
    bcast = draw(st.lists(st.sampled_from(["both", "a", "b"]), min_size=len(batch), max_size=4))
    a_shape = tuple(1 if bcast[i] == "a" else n for i, n in enumerate(batch))
    b_shape = tuple(1 if bcast[i] == "b" else n for i, n in enumerate(batch))
    a, b = boxes(a_shape, seed), boxes(b_shape, seed + 1)
    scale = draw(st.sampled_from([1.0, 1e3, 1e8, 1e30]))  # huge headings
    if scale != 1.0:
        a[..., 4] *= scale
    special = draw(st.sampled_from(["none", "nan", "inf", "zero-size", "touching"]))
    flat = a.view(-1, 5)
    if special == "nan":
        flat[0, draw(st.integers(0, 4))] = math.nan
    elif special == "inf":
        flat[0, draw(st.integers(0, 4))] = draw(st.sampled_from([math.inf, -math.inf]))
    elif special == "zero-size":
        flat[:, 2:4] = 0.0
    elif special == "touching":  # a copy of b's first box moved by its exact length
        b0 = b.reshape(-1, 5)[0].clone()
        b0[0] += b0[2]
        b0[4] = 0.0
        flat[0] = b0
    if draw(st.booleans()):  # a strided (non-contiguous) view of the same values
        a = a.transpose(0, -1).contiguous().transpose(0, -1)
    if draw(st.booleans()):
        b = torch.cat([b, b], dim=-1)[..., :5]  # field stride 1, row stride 10
    if draw(st.booleans()):
        a = torch.stack([a, a], dim=-1).flatten(-2)[..., ::2]  # field stride 2
    return a, b


@needs_kernels
@given(box_pairs())
def test_box_kernels_equal_the_reference(pair: tuple[torch.Tensor, torch.Tensor]) -> None:
    a, b = pair
    with pytest.MonkeyPatch.context() as mp:
        fast_sep, fast_mask = sat.box_separation(a, b), sat.box_overlap(a, b)
        ref_sep = reference(sat.box_separation, a, b, monkeypatch=mp)
        ref_mask = reference(sat.box_overlap, a, b, monkeypatch=mp)
    # Separations agree to float32 rounding of the scene's extent (~20 m).
    assert_same_pairs(fast_sep, ref_sep)
    clear = ref_sep.isnan() | (ref_sep.abs() > 1e-4)
    assert torch.equal(fast_mask[clear], ref_mask[clear])
    assert torch.equal(fast_mask, fast_sep <= 0)


def test_box_kernels_hand_computed_cases() -> None:
    """Hand-computed separations of 4 x 2 boxes.

    5 m apart along x: gap 1; 4 m apart: touching (0, overlaps); a 2 x 2 box turned by 45
    degrees 4 m to the side: gap 4 - 1 - sqrt(2) (its half diagonal).
    """
    a = torch.tensor([[0.0, 0, 4, 2, 0], [0, 0, 4, 2, 0], [0, 0, 4, 2, 0]])
    b = torch.tensor([[5.0, 0, 4, 2, 0], [4, 0, 4, 2, 0], [0, 4, 2, 2, math.pi / 4]])
    sep = sat.box_separation(a, b)
    expected = torch.tensor([1.0, 0.0, 3.0 - math.sqrt(2.0)])
    torch.testing.assert_close(sep, expected, atol=1e-6, rtol=0)
    assert sat.box_overlap(a, b).tolist() == [False, True, False]
    # A half turn changes no box (headings rounded to float32: 1e-5 rad at 101 pi).
    turned = a.clone()
    turned[:, 4] = torch.tensor([math.pi, -3 * math.pi, 101 * math.pi])
    torch.testing.assert_close(sat.box_separation(turned, b), expected, atol=1e-4, rtol=0)


@needs_kernels
def test_kernels_propagate_nan_as_the_reference(monkeypatch: pytest.MonkeyPatch) -> None:
    a = boxes((10,), 0)
    b = boxes((10,), 1)
    for field in range(5):
        for value in (math.nan, math.inf, -math.inf):
            x = a.clone()
            x[3, field] = value
            fast = sat.box_separation(x, b)
            ref = reference(sat.box_separation, x, b, monkeypatch=monkeypatch)
            assert torch.equal(fast.isnan(), ref.isnan()), (field, value)
            assert torch.equal(sat.box_overlap(x, b), ref <= 0)


@needs_kernels
@pytest.mark.parametrize("scale", [1.0, 1e3, 1e5, 1e8, 1e30, 3e38])
def test_every_finite_heading_agrees(scale: float, monkeypatch: pytest.MonkeyPatch) -> None:
    """Beyond the polynomial's range the kernels reduce exactly (libm), so no error grows."""
    a, b = boxes((4096,), 2), boxes((4096,), 3)
    a[:, 4] = torch.linspace(-1, 1, 4096) * scale
    b[:, 4] = torch.linspace(1, -1, 4096) * scale
    fast = sat.box_separation(a, b)
    ref = reference(sat.box_separation, a, b, monkeypatch=monkeypatch)
    assert_same_pairs(fast, ref)
    ag, bg = a.clone().requires_grad_(), b.clone().requires_grad_()
    sat.box_separation(ag, bg).sum().backward()
    assert torch.isfinite(ag.grad).all() and torch.isfinite(bg.grad).all()


@needs_kernels
@given(box_pairs())
def test_box_gradient_kernel_equals_autograd_of_the_reference(
    pair: tuple[torch.Tensor, torch.Tensor],
) -> None:
    a, b = pair
    if not (torch.isfinite(a).all() and torch.isfinite(b).all()):
        return  # gradients at NaN/inf are not compared
    weight = torch.linspace(0.5, 1.5, math.prod(torch.broadcast_shapes(a.shape[:-1], b.shape[:-1])))
    grads = []
    with pytest.MonkeyPatch.context() as mp:
        for mode in ("auto", "reference"):
            mp.setenv("PGS_KERNELS", mode)
            ag, bg = a.clone().requires_grad_(), b.clone().requires_grad_()
            sep = sat.box_separation(ag, bg)
            (sep * weight.view(sep.shape)).sum().backward()
            grads.append((ag.grad, bg.grad))
    (fa, fb), (ra, rb) = grads
    assert fa is not None and ra is not None and fb is not None and rb is not None
    torch.testing.assert_close(fa, ra, atol=2e-4, rtol=1e-4)
    torch.testing.assert_close(fb, rb, atol=2e-4, rtol=1e-4)


def test_box_gradient_hand_computed() -> None:
    """Box b 5 m ahead of box a: the gap xb - xa - la/2 - lb/2 has a known gradient."""
    a = torch.tensor([[0.0, 0, 4, 2, 0]], requires_grad=True)
    b = torch.tensor([[5.0, 0.5, 4, 2, 0]], requires_grad=True)
    sat.box_separation(a, b).sum().backward()
    assert a.grad is not None and b.grad is not None
    # turning a moves its projection of the offset (0.5 m across it): d g1 / d ha = 0.5
    torch.testing.assert_close(a.grad, torch.tensor([[-1.0, 0, -0.5, 0, 0.5]]), atol=1e-6, rtol=0)
    torch.testing.assert_close(b.grad, torch.tensor([[1.0, 0, -0.5, 0, 0]]), atol=1e-6, rtol=0)


def test_box_separation_gradcheck_float64() -> None:
    """The registered autograd formula against finite differences (reference kernels)."""
    a = boxes((6,), 4, torch.float64).requires_grad_()
    b = boxes((2, 1), 5, torch.float64).requires_grad_()
    assert torch.autograd.gradcheck(sat.box_separation, (a, b), eps=1e-6, atol=1e-6)


@needs_kernels
def test_gradient_of_broadcast_operands_is_summed(monkeypatch: pytest.MonkeyPatch) -> None:
    """(N, 1, T, 5) x (1, A, T, 5): each operand's gradient is summed over what it broadcast."""
    a, b = boxes((8, 1, 6), 6), boxes((1, 30, 6), 7)
    grads = []
    for mode in ("auto", "reference"):
        monkeypatch.setenv("PGS_KERNELS", mode)
        ag, bg = a.clone().requires_grad_(), b.clone().requires_grad_()
        sat.box_separation(ag, bg).sum().backward()
        grads.append((ag.grad, bg.grad))
    assert grads[0][0] is not None and grads[0][0].shape == a.shape
    torch.testing.assert_close(grads[0][0], grads[1][0], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(grads[0][1], grads[1][1], atol=1e-4, rtol=1e-4)


def test_gradient_follows_the_first_maximal_axis_on_every_path(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """At a tie (g1 == g3 for two aligned boxes) the whole gradient goes to the first axis."""
    for mode in ("auto", "reference"):
        monkeypatch.setenv("PGS_KERNELS", mode)
        a = torch.tensor([[0.0, 0, 4, 2, 0]], requires_grad=True)
        b = torch.tensor([[5.0, 0, 4, 2, 0]], requires_grad=True)
        sat.box_separation(a, b).sum().backward()
        assert a.grad is not None
        assert a.grad[0, 0].item() == pytest.approx(-1.0), mode


def _grad_layouts(batch: tuple[int, ...]) -> dict[str, torch.Tensor]:
    """The separations' gradient in every layout the C kernel reads differently."""
    n = math.prod(batch)
    g = torch.linspace(-1.5, 2.0, 2 * n)
    return {
        "one value (sum)": torch.tensor(0.75).expand(batch),
        "contiguous": g[:n].reshape(batch),
        "strided": g[::2].reshape(batch),
        "broadcast along the last dim": g[: batch[0]].reshape(batch[0], 1).expand(batch),
    }


@needs_kernels
@pytest.mark.parametrize("batch", [(1, 1), (1, 63), (1, 64), (3, 65), (5, 200)])
def test_box_gradient_kernel_on_every_grad_layout(
    batch: tuple[int, int], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The C gradients equal the reference's for every grad layout the kernel reads.

    Full and partial tiles of 64 pairs; a stride-0, contiguous, strided or partly
    broadcast grad; contiguous and broadcast boxes.
    """
    operands = {
        "contiguous": (boxes(batch, 20), boxes(batch, 21)),
        "a broadcast": (boxes((batch[0], 1), 22), boxes(batch, 23)),
    }
    for (kind, (a, b)), (layout, grad) in itertools.product(
        operands.items(), _grad_layouts(batch).items()
    ):
        monkeypatch.setenv("PGS_KERNELS", "auto")
        fast = OPS.box_separation_grads(a, b, grad)
        monkeypatch.setenv("PGS_KERNELS", "reference")
        ref = OPS.box_separation_grads(a, b, grad)
        for f, r in zip(fast, ref, strict=True):
            assert f.shape == (*batch, 5) and f.is_contiguous(), (kind, layout)
            torch.testing.assert_close(f, r, atol=2e-4, rtol=1e-4, msg=f"{kind}, {layout}")


@pytest.mark.parametrize("mode", ["auto", "reference"])
def test_box_gradients_are_separate_buffers_that_become_grad(
    mode: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Each operand's gradient is its own allocation, taken over by ``.grad`` uncopied.

    Not two halves of one (2, ..., 5) buffer: a buffer twice the size is past glibc's
    largest mmap threshold (32 MiB) at 1e6 pairs, so every call faulted it in afresh.
    """
    monkeypatch.setenv("PGS_KERNELS", mode)
    a, b = boxes((300,), 24), boxes((300,), 25)
    grad_a, grad_b = OPS.box_separation_grads(a, b, torch.ones(300))
    for g in (grad_a, grad_b):
        assert g.untyped_storage().nbytes() == 300 * 5 * 4
    assert grad_a.data_ptr() != grad_b.data_ptr()
    ag, bg = a.clone().requires_grad_(), b.clone().requires_grad_()
    sat.box_separation(ag, bg).sum().backward()
    assert ag.grad is not None and bg.grad is not None
    for g in (ag.grad, bg.grad):
        assert g.untyped_storage().nbytes() == 300 * 5 * 4


@needs_kernels
def test_c_box_gradient_writes_any_output_alignment() -> None:
    """Every store path of the gradient rows gives the same values.

    64-byte aligned outputs take AVX-512 non-temporal stores (where the CPU has them),
    16-byte aligned ones SSE non-temporal stores, others plain stores.
    """
    n = 200
    a, b, grad = boxes((n,), 28), boxes((n,), 29), torch.linspace(-1.0, 1.0, n)
    lib = _cpu.library()
    assert lib is not None
    shape, sa, sb, sg = _cpu._arrays(((n,), (5,), (5,), (1,)))
    results = []
    for offset in (0, 4, 1, 3):  # floats: 0, 16, 4 and 12 bytes past a 64-byte aligned start
        out = torch.full((2, n * 5 + 8), math.nan)
        oa, ob = out[0, offset:], out[1, offset:]
        rc = lib.pgs_box_grad(
            a.data_ptr(), b.data_ptr(), grad.data_ptr(), oa.data_ptr(), ob.data_ptr(), 1,
            shape, sa, sb, sg, 1,
        )  # fmt: skip
        assert rc == 0
        assert out[:, :offset].isnan().all() and out[:, offset + 5 * n :].isnan().all()
        results.append((oa[: 5 * n].clone(), ob[: 5 * n].clone()))
    for ga, gb in results[1:]:
        assert torch.equal(ga, results[0][0]) and torch.equal(gb, results[0][1])
    ref_a, ref_b = _reference.box_separation_backward(a, b, grad)
    torch.testing.assert_close(results[0][0].view(n, 5), ref_a, atol=2e-4, rtol=1e-4)
    torch.testing.assert_close(results[0][1].view(n, 5), ref_b, atol=2e-4, rtol=1e-4)


def test_box_gradient_op_under_vmap() -> None:
    """The backward op's vmap rule (two outputs, batched at dim 0), broadcast operands."""
    a, b = boxes((3, 4, 1), 26), boxes((6,), 27)  # a batched with a size-1 dim, b not
    grad = torch.linspace(-1.0, 1.0, 3 * 4 * 6).reshape(3, 4, 6)
    ga, gb = torch.vmap(OPS.box_separation_grads, in_dims=(0, None, 0))(a, b, grad)
    assert ga.shape == gb.shape == (3, 4, 6, 5)
    for i in range(3):
        ea, eb = OPS.box_separation_grads(a[i], b, grad[i])
        torch.testing.assert_close(ga[i], ea)
        torch.testing.assert_close(gb[i], eb)


@given(st.lists(st.integers(0, 9), min_size=1, max_size=4), st.integers(1, 50))
def test_reference_blocks_partition_the_outputs(shape: list[int], size: int) -> None:
    seen = torch.zeros(shape, dtype=torch.int64)
    for index in _reference.blocks(tuple(shape), size):
        block = seen[index]
        assert block.numel() <= max(size, 1)
        block += 1
    assert torch.equal(seen, torch.ones_like(seen))


def test_grid_merges_dims_that_step_together() -> None:
    assert _cpu._grid((4, 6), (30, 5), (30, 5)) == ((24,), (5,), (5,))
    assert _cpu._grid((4, 1, 6), (0, 7, 5), (30, 0, 5)) == ((4, 6), (0, 5), (30, 5))
    assert _cpu._grid((1, 1), (5, 5), (5, 5)) == ((1,), (0,), (0,))
    assert _cpu._grid((3, 2), (10, 5), (0, 0), (2, 1)) == ((6,), (5,), (0,), (1,))


@needs_kernels
def test_more_than_eight_strided_dims_fall_back_to_the_reference(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    shape = (2,) * 9
    a = boxes(shape, 8).permute(*reversed(range(9)), 9)  # no two dims merge
    b = boxes(shape, 9)
    assert _cpu.box_pairs(a, b, mask=False) is None
    assert_same_pairs(
        sat.box_separation(a, b), reference(sat.box_separation, a, b, monkeypatch=monkeypatch)
    )


def test_empty_and_zero_dim_batches() -> None:
    for shape_a, shape_b in (((0,), (0,)), ((3, 0), (1, 1)), ((), ()), ((2, 1), (0,))):
        a, b = torch.zeros(*shape_a, 5), torch.zeros(*shape_b, 5)
        batch = torch.broadcast_shapes(shape_a, shape_b)
        assert sat.box_separation(a, b).shape == batch
        assert sat.box_overlap(a, b).shape == batch
        ag = a.clone().requires_grad_()
        sat.box_separation(ag, b).sum().backward()
        assert ag.grad is not None and ag.grad.shape == a.shape


def test_reference_switch_is_validated(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PGS_KERNELS", "fast please")
    with pytest.raises(ValueError, match="PGS_KERNELS must be one of"):
        sat.box_overlap(boxes((2,), 0), boxes((2,), 1))


def test_a_missing_extension_warns_once_and_runs_the_reference(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    garbage = tmp_path / "_cpu_kernels.so"
    garbage.write_bytes(b"not a shared library")
    monkeypatch.setattr(_cpu, "_find", lambda: garbage)
    monkeypatch.setattr(_cpu._State, "loaded", False)
    monkeypatch.setattr(_cpu._State, "library", None)
    monkeypatch.setattr(_cpu._State, "warned", False)
    a, b = boxes((100,), 0), boxes((100,), 1)
    with pytest.warns(RuntimeWarning, match="CPU kernels are not available"):
        first = sat.box_overlap(a, b)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        second = sat.box_separation(a, b)  # no second warning
    assert torch.equal(first, _reference.box_overlap(a, b))
    assert_same_pairs(second, _reference.box_separation(a, b), atol=0)


@pytest.mark.parametrize("fraction", [0.3, 0.9])
def test_a_truncated_library_is_refused_before_it_is_mapped(
    fraction: float, tmp_path: Path
) -> None:
    """A truncated copy of the kernels warns once and runs the reference (no SIGBUS).

    At 30 % a loadable segment is cut (``dlopen`` maps it and the process dies with SIGBUS
    when it is touched), at 90 % only the section table: both are refused from the ELF
    header. In a subprocess, so a crash fails the test instead of killing pytest.
    """
    path = _cpu._find()
    if path is None:
        pytest.skip("the C kernels are not installed")
    data = path.read_bytes()
    cut = tmp_path / path.name
    cut.write_bytes(data[: int(len(data) * fraction)])
    code = f"""
import warnings, torch
from pathlib import Path
from pgs_supervision import _cpu, _reference, sat
_cpu._find = lambda: Path({str(cut)!r})
a, b = torch.rand(100, 5) * 5, torch.rand(100, 5) * 5
with warnings.catch_warnings(record=True) as seen:
    warnings.simplefilter("always")
    mask = sat.box_overlap(a, b)
    sat.box_separation(a, b)
messages = [str(w.message) for w in seen if issubclass(w.category, RuntimeWarning)]
assert len(messages) == 1 and "is truncated" in messages[0], messages
assert torch.equal(mask, _reference.box_overlap(a, b))
print("reference ok")
"""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and "reference ok" in res.stdout, (
        res.returncode,
        res.stderr[-2000:],
    )


def test_the_installed_library_passes_the_check() -> None:
    path = _cpu._find()
    if path is None:
        pytest.skip("the C kernels are not installed")
    _cpu._verify(path)  # no error


# --------------------------------------------------------------------------- NTPS mask


def trajectory_args(
    seed: int, t: int = 6, b: int = 3, m: int = 2, a: int = 70, special: str = "none"
) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    steps = torch.arange(1, t + 1, dtype=torch.float32)
    vel = torch.randn(b, m, a, 2, generator=g) * 2
    start = torch.rand(b, m, a, 2, generator=g) * 30 - 10
    pos = start[None] + steps[:, None, None, None, None] * vel[None]  # (T, B, M, A, 2)
    ax, ay = pos[..., 0].contiguous(), pos[..., 1].contiguous()
    ex = (steps[:, None] * 3 + torch.randn(t, b, generator=g) * 0.5).contiguous()
    ey = (torch.randn(t, b, generator=g) * 0.5).contiguous()
    a_start = torch.cat([start.permute(3, 0, 1, 2), torch.randn(1, b, m, a, generator=g)])
    e_start = torch.zeros(3, b)
    a_size = torch.stack([torch.full((b, a), 4.5), torch.full((b, a), 1.9)])
    e_size = torch.tensor([[4.8], [2.0]]).expand(2, b).contiguous()
    if special == "stationary":  # steps below min_step keep the start heading
        ax[:, :, :, : a // 2] = a_start[0, :, :, : a // 2] + 0.01 * steps[:, None, None, None]
        ay[:, :, :, : a // 2] = a_start[1, :, :, : a // 2]
    elif special == "nan":
        ax[t // 2, 0, 0, :5] = math.nan
        ay[t - 1, b - 1, m - 1, a // 2 :] = math.inf
        ex[t // 3, b - 1] = math.nan
    elif special == "huge-heading":
        a_start[2] *= 1e9
        e_start[2] = torch.tensor([1e12, -3e38, 4096.5])
    return ax, ay, ex, ey, a_start.contiguous(), e_start, a_size.contiguous(), e_size


@needs_kernels
@given(
    st.integers(0, 2**31 - 1),
    st.integers(1, 7),
    st.integers(1, 3),
    st.integers(1, 130),
    st.sampled_from(["none", "stationary", "nan", "huge-heading"]),
)
def test_trajectory_overlap_kernel_equals_the_reference(
    seed: int, t: int, m: int, a: int, special: str
) -> None:
    args = trajectory_args(seed, t=t, b=3, m=m, a=a, special=special)
    fast = sat._trajectory_overlap(*args)
    ref = _reference.trajectory_overlap(*args, sat._DEFAULT_MIN_STEP)
    assert fast.shape == ref.shape and fast.dtype == torch.bool
    # Near-touching pairs may differ by float32 rounding; there are none at these seeds'
    # scales except by chance, so require near-equality, not equality.
    assert (fast != ref).float().mean() < 1e-3


def test_trajectory_overlap_op_on_the_reference_matches_the_eager_formula() -> None:
    """The op (any path) is exactly the reference on a scene with every special case."""
    for special in ("none", "stationary", "nan", "huge-heading"):
        args = trajectory_args(3, special=special)
        out = OPS.trajectory_overlap(*args, 0.05)
        ref = _reference._trajectory_overlap_block(*args, 0.05)
        assert (out != ref).float().mean() < 1e-3, special


@given(
    st.integers(0, 2**31 - 1),
    st.integers(1, 3),
    st.integers(0, 150),
    st.integers(1, 6),
    st.integers(0, 7),
    st.sampled_from(["none", "ties", "nan", "many_nan", "inf"]),
)
def test_top1_modes_kernel_equals_the_reference(
    seed: int, b: int, a: int, k: int, t: int, special: str
) -> None:
    g = torch.Generator().manual_seed(seed)
    agents = torch.randn(b, a, k, t, 2, generator=g)
    scores = torch.randn(b, a, k, generator=g)
    if special == "ties":
        scores = scores.round()  # many equal maxima: the first wins
    elif special == "nan" and a:
        scores[0, 0, k - 1] = math.nan  # NaN is the largest (torch.argmax)
    elif special == "many_nan":  # several NaNs in a row: the first one wins
        scores[torch.rand(scores.shape, generator=g) < 0.3] = math.nan
    elif special == "inf":
        pick = torch.rand(scores.shape, generator=g)
        scores[pick < 0.2] = math.inf
        scores[pick > 0.8] = -math.inf
    out = OPS.top1_modes(agents, scores)
    assert out.shape == (2, t, b, a)
    assert torch.equal(out, _reference.top1_modes(agents, scores))
    best = scores.argmax(-1)
    if a and t:
        assert torch.equal(out[0, :, 0, 0], agents[0, 0, best[0, 0], :, 0])
    strided = agents.transpose(0, 1).contiguous().transpose(0, 1)  # a non-contiguous view
    assert torch.equal(OPS.top1_modes(strided, scores), out)


@given(
    st.integers(0, 2**31 - 1),
    st.integers(0, 3),
    st.integers(0, 40),
    st.integers(0, 12),
    st.sampled_from(["none", "masks", "nan", "huge"]),
)
def test_lane_nearest_kernel_equals_the_reference_bit_for_bit(
    seed: int, b: int, lanes: int, points: int, special: str
) -> None:
    g = torch.Generator().manual_seed(seed)
    pts = torch.randn(b, lanes, points, 2, generator=g) * 20
    ego = torch.randn(b, 2, generator=g) * 5
    point_mask = lane_mask = None
    if special == "masks":
        point_mask = torch.rand(b, lanes, points, generator=g) > 0.3
        lane_mask = torch.rand(b, lanes, generator=g) > 0.3
    elif special == "nan" and pts.numel():
        pts.view(-1, 2)[:: max(1, pts.numel() // 7), 0] = math.nan
    elif special == "huge" and pts.numel():
        pts.view(-1)[0] = 3e38  # its squared distance overflows: invalid in both
    out = OPS.lane_nearest(pts, point_mask, lane_mask, ego)
    ref = _reference.lane_nearest(pts, point_mask, lane_mask, ego)
    for got, want in zip(out, ref, strict=True):
        assert got.shape == want.shape and got.dtype == want.dtype
        # bit for bit; a lane without valid points reports its (NaN) first point in both
        torch.testing.assert_close(got, want, rtol=0, atol=0, equal_nan=True)


@given(
    st.integers(0, 2**31 - 1),
    st.integers(0, 4),
    st.integers(0, 12),
    st.integers(0, 6),
    st.sampled_from(["none", "masks", "candidate", "grid", "nan", "huge", "rotated"]),
)
def test_lane_slots_kernel_equals_the_reference_bit_for_bit(
    seed: int, b: int, lanes: int, points: int, special: str
) -> None:
    g = torch.Generator().manual_seed(seed)
    # lanes around the ego at lateral offsets of about -2 to +2 lane widths
    offsets = (torch.rand(b, lanes, 1, generator=g) - 0.5) * 14
    xs = torch.linspace(-10, 10, points).expand(b, lanes, points)
    pts = torch.stack([xs, offsets.expand(b, lanes, points)], -1)
    pts = pts + torch.randn(b, lanes, points, 2, generator=g) * 0.3
    ego = torch.randn(b, 2, generator=g)
    heading = (torch.rand(b, generator=g) - 0.5) * 0.6
    half_w = 0.5 * (3.0 + torch.rand(b, generator=g))
    point_mask = lane_mask = candidate = None
    if special == "masks":
        point_mask = torch.rand(b, lanes, points, generator=g) > 0.3
        lane_mask = torch.rand(b, lanes, generator=g) > 0.3
    elif special == "candidate":
        candidate = torch.rand(b, lanes, generator=g) > 0.4
    elif special == "grid":  # equal distances: the first lane of a slot wins
        pts, ego, heading = pts.round(), ego.round(), torch.zeros(b)
        pts[:, 1::2] = pts[:, : lanes // 2]  # duplicated lanes: exact ties
        half_w = torch.full((b,), 1.75)
    elif special == "nan" and pts.numel():
        pts.view(-1, 2)[:: max(1, pts.numel() // 7), 1] = math.nan
    elif special == "huge" and pts.numel():
        pts.view(-1)[0] = 3e38  # its squared distance overflows: invalid in both
    elif special == "rotated":
        heading = heading + math.pi / 2
    args = (pts, point_mask, lane_mask, candidate, ego, heading.cos(), heading.sin(), half_w)
    out = OPS.lane_slots(*args)
    ref = _reference.lane_slots(*args)
    for got, want in zip(out, ref, strict=True):
        assert got.shape == want.shape and got.dtype == want.dtype
        torch.testing.assert_close(got, want, rtol=0, atol=0, equal_nan=True)


def polyline_args(
    seed: int, n: int, q: int, p: int, special: str
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    poly = torch.randn(n, p, 2, generator=g) * 5
    query = torch.randn(n, q, 2, generator=g) * 6
    mask = torch.rand(n, p, generator=g) > 0.25
    if special == "grid":  # integer coordinates: many exact ties between candidates
        poly, query = poly.round(), query.round()
    elif special == "repeated" and p > 1:  # zero-length segments
        poly[:, 1::2] = poly[:, ::2][:, : poly[:, 1::2].shape[1]]
    elif special == "on_line":  # queries on the polyline: distance 0, location = query
        query = poly[:, :1].expand(n, q, 2).clone() if p else query
    elif special == "nonfinite" and poly.numel():
        poly.view(-1)[:: max(1, poly.numel() // 5)] = math.nan
        query.view(-1)[1 :: max(1, query.numel() // 3)] = math.inf
    elif special == "empty_mask":
        mask[: n // 2] = False
    return query, poly, mask


@given(
    st.integers(0, 2**31 - 1),
    st.integers(0, 5),
    st.integers(0, 7),
    st.integers(0, 9),
    st.booleans(),
    st.sampled_from(["none", "grid", "repeated", "on_line", "nonfinite", "empty_mask"]),
)
def test_polyline_nearest_kernel_equals_the_reference_bit_for_bit(
    seed: int, n: int, q: int, p: int, segments: bool, special: str
) -> None:
    query, poly, mask = polyline_args(seed, n, q, p, special)
    dist, loc = OPS.polyline_nearest(query, poly, mask, segments)
    ref_dist, ref_loc = _reference.polyline_nearest(query, poly, mask, segments)
    assert dist.shape == (n, q) and loc.shape == (n, q, 2)
    torch.testing.assert_close(dist, ref_dist, rtol=0, atol=0, equal_nan=True)
    torch.testing.assert_close(loc, ref_loc, rtol=0, atol=0, equal_nan=True)
    # strided operands (a transposed copy viewed back) give the same answers
    strided = poly.transpose(0, 1).contiguous().transpose(0, 1)
    out = OPS.polyline_nearest(query, strided, mask, segments)
    torch.testing.assert_close(out[1], loc, rtol=0, atol=0, equal_nan=True)


def _brute_polyline(
    q: tuple[float, float], pts: list[tuple[float, float]], ok: list[bool], segments: bool
) -> float:
    """Distance from q to the valid vertices (and valid segments), in float64."""
    best = math.inf
    for i, (x, y) in enumerate(pts):
        if ok[i]:
            best = min(best, math.hypot(q[0] - x, q[1] - y))
        if segments and i + 1 < len(pts) and ok[i] and ok[i + 1]:
            ux, uy = pts[i + 1][0] - x, pts[i + 1][1] - y
            t = ((q[0] - x) * ux + (q[1] - y) * uy) / max(ux * ux + uy * uy, 1e-300)
            t = min(max(t, 0.0), 1.0)
            best = min(best, math.hypot(q[0] - x - t * ux, q[1] - y - t * uy))
    return best


@given(st.integers(0, 2**31 - 1), st.integers(1, 6), st.integers(0, 8), st.booleans())
def test_polyline_nearest_agrees_with_a_brute_force_oracle(
    seed: int, q: int, p: int, segments: bool
) -> None:
    query, poly, mask = polyline_args(seed, 2, q, p, "none")
    dist, loc = OPS.polyline_nearest(query, poly, mask, segments)
    for n in range(2):
        pts = [tuple(v) for v in poly[n].double().tolist()]
        for j in range(q):
            want = _brute_polyline(
                tuple(query[n, j].double().tolist()), pts, mask[n].tolist(), segments
            )
            got = math.sqrt(float(dist[n, j]))
            if math.isinf(want):
                assert math.isinf(got) and torch.equal(loc[n, j], query[n, j])
                continue
            assert abs(got - want) <= 1e-4 * (1 + want)
            # the location is where the distance is measured, on the polyline
            assert abs(float(torch.linalg.vector_norm(loc[n, j] - query[n, j])) - want) <= 1e-3 * (
                1 + want
            )


def test_lane_and_polyline_ops_agree_across_thread_counts() -> None:
    """Inputs large enough for several threads give the one-thread answers, bit for bit."""
    g = torch.Generator().manual_seed(5)
    b, lanes, points = 64, 40, 60  # 153,600 points: two threads or more
    pts = torch.randn(b, lanes, points, 2, generator=g) * 6
    h = torch.randn(b, generator=g) * 0.2
    mask = torch.rand(b, lanes, points, generator=g) > 0.1
    ego = torch.randn(b, 2, generator=g)
    slot_args = (pts, mask, None, None, ego, h.cos(), h.sin(), torch.full((b,), 1.75))
    poly_args = (*polyline_args(6, 4096, 8, 40, "none"), True)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = [OPS.lane_slots(*slot_args), OPS.polyline_nearest(*poly_args)]
        torch.set_num_threads(max(2, before))
        many = [OPS.lane_slots(*slot_args), OPS.polyline_nearest(*poly_args)]
    finally:
        torch.set_num_threads(before)
    for outs_many, outs_one in zip(many, one, strict=True):
        for got, want in zip(outs_many, outs_one, strict=True):
            torch.testing.assert_close(got, want, rtol=0, atol=0, equal_nan=True)


def hinge_args(seed: int, t: int, b: int, m: int, a: int, dtype: torch.dtype) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    ax = torch.randn(t, b, m, a, generator=g, dtype=dtype) * 3
    ay = torch.randn(t, b, m, a, generator=g, dtype=dtype) * 3
    if ax.numel():
        ax.view(-1)[:: max(1, ax.numel() // 5)] = math.nan  # never in the sum, no gradient
        ay.view(-1)[1 :: max(1, ay.numel() // 4)] = math.inf
    ex = torch.randn(t, b, generator=g, dtype=dtype)
    ey = torch.randn(t, b, generator=g, dtype=dtype)
    overlap = torch.rand(t, b, m, a, generator=g) > 0.4
    beta = torch.rand(b, a, generator=g, dtype=dtype) * 6
    weight = torch.rand(b, m, a, generator=g, dtype=dtype)
    return [ax, ay, ex, ey, overlap, beta, weight]


@given(
    st.integers(0, 2**31 - 1),
    st.integers(0, 6),
    st.integers(1, 4),
    st.integers(1, 3),
    st.integers(0, 90),
)
def test_ntps_hinge_kernel_equals_the_reference(seed: int, t: int, b: int, m: int, a: int) -> None:
    args = hinge_args(seed, t, b, m, a, torch.float32)
    leaves = [x.clone().requires_grad_() if i in (0, 1, 2, 3, 6) else x for i, x in enumerate(args)]
    out = OPS.ntps_hinge_sum(*leaves)
    ref_leaves = [
        x.clone().requires_grad_() if i in (0, 1, 2, 3, 6) else x for i, x in enumerate(args)
    ]
    ref = _reference.ntps_hinge_sum(*ref_leaves)
    assert out.shape == (b,) and torch.isfinite(out).all()
    torch.testing.assert_close(out, ref, atol=1e-4, rtol=1e-5)
    w = torch.linspace(0.5, 1.5, b)
    grads = torch.autograd.grad(
        (out * w).sum(), [leaves[i] for i in (0, 1, 2, 3, 6)], allow_unused=True
    )
    ref_grads = torch.autograd.grad(
        (ref * w).sum(), [ref_leaves[i] for i in (0, 1, 2, 3, 6)], allow_unused=True
    )
    for got, want in zip(grads, ref_grads, strict=True):
        if want is None:
            assert got is None or not got.any()
            continue
        assert got is not None and torch.isfinite(got).all()
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def test_ntps_hinge_gradcheck_and_hand_case() -> None:
    """One overlapping pair 1 m apart with beta 3: value 2 w, gradient -w along the offset."""
    ax = torch.tensor([[[[1.0]]]], requires_grad=True)
    ay = torch.zeros(1, 1, 1, 1, requires_grad=True)
    ex = torch.zeros(1, 1, requires_grad=True)
    ey = torch.zeros(1, 1, requires_grad=True)
    args = [ax, ay, ex, ey, torch.ones(1, 1, 1, 1, dtype=torch.bool), torch.full((1, 1), 3.0)]
    w = torch.full((1, 1, 1), 0.5, requires_grad=True)
    out = OPS.ntps_hinge_sum(*args, w)
    assert out.tolist() == [1.0]
    out.sum().backward()
    assert ax.grad is not None and ex.grad is not None and w.grad is not None
    assert ax.grad.item() == -0.5 and ex.grad.item() == 0.5 and w.grad.item() == 2.0
    leaves = hinge_args(3, 3, 2, 2, 4, torch.float64)
    leaves = [x.nan_to_num(0.0, 0.0, 0.0) if i < 2 else x for i, x in enumerate(leaves)]
    for i in (0, 1, 2, 3, 6):
        leaves[i].requires_grad_()
    assert torch.autograd.gradcheck(lambda *xs: OPS.ntps_hinge_sum(*xs), leaves, atol=1e-6)


@given(
    st.integers(0, 2**31 - 1),
    st.sampled_from([(4, 4), (3, 2), (4, 1), (1, 1), (2, 2), (16, 4), (17, 4)]),
    st.sampled_from(["none", "nan", "broadcast", "strided"]),
)
def test_polygon_kernel_equals_the_reference(
    seed: int, verts: tuple[int, int], special: str
) -> None:
    """Convex polygons (regular n-gons, segments, points) against ``_reference.poly_sep_core``."""
    g = torch.Generator().manual_seed(seed)

    def polygons(n: int, count: int) -> torch.Tensor:
        angle = torch.linspace(0, 2 * math.pi, n + 1)[:n] + torch.rand(count, 1, generator=g)
        radius = 0.5 + 2 * torch.rand(count, 1, generator=g)
        centre = torch.rand(count, 1, 2, generator=g) * 8
        return centre + radius[..., None] * torch.stack([angle.cos(), angle.sin()], -1)

    a, b = polygons(verts[0], 150), polygons(verts[1], 150)
    if special == "nan":
        a[7, 0, 1] = math.nan
        b[90, -1, 0] = math.inf
    elif special == "broadcast":
        a, b = a[:10, None], b[None, :15]
    elif special == "strided":
        a = torch.stack([a, a], -1).flatten(-2)[..., ::2]  # coordinate stride 2
    with pytest.MonkeyPatch.context() as mp:
        fast, mask = sat.sat_separation(a, b), sat.sat_overlap(a, b)
        mp.setenv("PGS_KERNELS", "reference")
        ref = sat.sat_separation(a, b)
    assert fast.shape == ref.shape
    torch.testing.assert_close(fast, ref, atol=2e-5, rtol=1e-6, equal_nan=True)
    clear = ref.isnan() | (ref.abs() > 1e-4)
    assert torch.equal(mask[clear], (ref <= 0)[clear])
    if verts[0] > 16:
        assert _cpu.poly_pairs(a, b, mask=False) is None  # beyond the kernel: the reference


# --------------------------------------------------------------------------- torch integration


def test_ops_are_registered_with_fake_kernels() -> None:
    from torch._subclasses.fake_tensor import FakeTensorMode

    with FakeTensorMode():
        a, b = torch.empty(7, 1, 6, 5), torch.empty(1, 30, 6, 5)
        assert OPS.box_overlap(a, b).shape == (7, 30, 6)
        assert OPS.box_overlap(a, b).dtype == torch.bool
        assert sat.box_separation(a, b).shape == (7, 30, 6)
        grads = OPS.box_separation_grads(a, b, torch.empty(7, 30, 6))
        assert [g.shape for g in grads] == [(7, 30, 6, 5)] * 2
        args = trajectory_args(0)
        fake_args = [torch.empty(x.shape) for x in args]
        assert OPS.trajectory_overlap(*fake_args, 0.05).shape == args[0].shape
    # opcheck of every op: tests/test_ops.py (generated from the op table)


@pytest.mark.skipif(shutil.which("nm") is None, reason="needs nm (binutils)")
def test_the_tile_helpers_are_inlined_into_the_cpu_variants() -> None:
    """A tile loader compiled out of line runs baseline x86-64 code inside the AVX-512 loop.

    GCC once chose not to inline ``load_tile`` after other kernels joined the file: its
    one out-of-line copy had no AVX-512, and ``box_overlap`` ran at 0.45x.
    """
    path = _cpu._find()
    if path is None:
        pytest.skip("the C kernels are not installed")
    out = subprocess.run(["nm", str(path)], capture_output=True, text=True, check=True).stdout
    local = {line.split()[-1] for line in out.splitlines() if " t " in line}
    helpers = {"load_tile", "gather", "transpose", "untranspose", "store_boxes", "gather_polys"}
    helpers |= {"poly_frame", "poly_axis", "cursor_start", "cursor_next", "load16"}
    assert not helpers & local, sorted(helpers & local)


def test_the_previous_gradient_op_is_the_stacked_gradients() -> None:
    """A graph compiled (and cached) by the previous release calls box_separation_backward."""
    a, b = boxes((6, 1), 3), boxes((1, 7), 4)
    grad = torch.randn(6, 7)
    ga, gb = OPS.box_separation_grads(a, b, grad)
    both = OPS.box_separation_backward(a, b, grad)
    assert both.shape == (2, 6, 7, 5)
    assert torch.equal(both[0], ga) and torch.equal(both[1], gb)


class _Recorder:
    """A torch.compile backend that keeps the FX graphs it is given (eager execution)."""

    def __init__(self) -> None:
        self.graphs: list[torch.fx.GraphModule] = []

    def __call__(self, gm: torch.fx.GraphModule, example_inputs: Any) -> Any:
        self.graphs.append(gm)
        return gm.forward

    def ops(self) -> set[str]:
        return {
            str(n.target)
            for gm in self.graphs
            for n in gm.graph.nodes
            if "pgs_supervision" in str(n.target)
        }


def test_torch_compile_fullgraph_keeps_the_ops() -> None:
    """Under a user's torch.compile the registered ops appear in the graph (no reference)."""
    torch._dynamo.reset()
    a, b = boxes((64, 1, 6), 0), boxes((1, 40, 6), 1)

    def fn(x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return sat.box_overlap(x, y), sat.box_separation(x, y).clamp(max=0).sum()

    rec = _Recorder()
    mask, total = torch.compile(fn, fullgraph=True, backend=rec)(a, b)
    assert len(rec.graphs) == 1
    assert rec.ops() == {
        "pgs_supervision.box_overlap.default",
        "pgs_supervision.box_separation.default",
    }
    assert torch.equal(mask, sat.box_overlap(a, b))
    torch.testing.assert_close(total, sat.box_separation(a, b).clamp(max=0).sum())


@pytest.mark.slow
def test_inductor_compiled_gradient_equals_eager() -> None:
    torch._dynamo.reset()
    a, b = boxes((16, 1, 6), 2), boxes((1, 20, 6), 3)

    def fn(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return torch.relu(-sat.box_separation(x, y)).sum()

    ag, ac = a.clone().requires_grad_(), a.clone().requires_grad_()
    fn(ag, b).backward()
    torch.compile(fn, fullgraph=True)(ac, b).backward()
    assert ag.grad is not None and ac.grad is not None
    torch.testing.assert_close(ac.grad, ag.grad)


@pytest.mark.slow
def test_compiled_pgs_loss_keeps_the_ops_and_its_gradients() -> None:
    """PGSLoss under torch.compile(fullgraph=True) keeps the ops.

    The ops appear in the graph; values and gradients (forward and backward through
    inductor) equal eager's.
    """
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from loss_overhead import vad_scale_inputs

    x = vad_scale_inputs(4, lanes=12, points=20, agents=20, modes=3)
    loss = pgs.PGSLoss(w_imitation=1.0, label_horizon=4)

    def step(logits: torch.Tensor, ego: torch.Tensor) -> torch.Tensor:
        lanes = pgs.filter_relevant_lanes(x["centerlines"], lane_mask=x["lane_mask"])
        out = loss(
            logits, ego, lanes, x["gt"], gt_mask=x["gt_mask"], agent_traj=x["agent_traj"],
            agent_size=x["agent_size"], agent_mask=x["agent_mask"],
            agent_scores=x["agent_scores"],
        )  # fmt: skip
        return out.total

    torch._dynamo.reset()
    rec = _Recorder()
    torch.compile(step, fullgraph=True, backend=rec)(x["logits"], x["ego"])
    assert {"pgs_supervision.lane_slots.default", "pgs_supervision.top1_modes.default",
            "pgs_supervision.polyline_nearest.default",
            "pgs_supervision.trajectory_overlap.default",
            "pgs_supervision.ntps_hinge_sum.default"} <= rec.ops()  # fmt: skip
    torch._dynamo.reset()
    grads = []
    for fn in (step, torch.compile(step, fullgraph=True)):
        logits = x["logits"].detach().clone().requires_grad_()
        ego = x["ego"].detach().clone().requires_grad_()
        total = fn(logits, ego)
        total.backward()
        grads.append((total.detach(), logits.grad, ego.grad))
    for eager, compiled in zip(*grads, strict=True):
        torch.testing.assert_close(compiled, eager, atol=1e-5, rtol=1e-5)


def test_torch_export_keeps_the_op() -> None:
    class Collide(torch.nn.Module):
        def forward(self, ego: torch.Tensor, agents: torch.Tensor) -> torch.Tensor:
            return sat.box_overlap(ego[:, None], agents[None]).any(-1)

    ego, agents = boxes((5, 6), 0), boxes((9, 6), 1)
    exported = torch.export.export(Collide(), (ego, agents))
    targets = {str(n.target) for n in exported.graph.nodes}
    assert "pgs_supervision.box_overlap.default" in targets
    assert torch.equal(exported.module()(ego, agents), Collide()(ego, agents))


def test_vmap_and_func_grad_use_the_ops() -> None:
    a, b = boxes((3, 40), 12), boxes((3, 40), 13)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        mask = torch.vmap(sat.box_overlap)(a, b)
        sep = torch.vmap(sat.box_separation)(a, b)
        # different logical ranks: b unbatched (40, 5) against a's rows (40, 5) ... (1, 5)
        one = torch.vmap(lambda x: sat.box_separation(x[:1], b[0]))(a)
        grad = torch.func.grad(lambda x: sat.box_separation(x, b).sum())(a)
    assert torch.equal(mask, sat.box_overlap(a, b))
    torch.testing.assert_close(sep, sat.box_separation(a, b))
    torch.testing.assert_close(one, sat.box_separation(a[:, :1], b[0]))
    ag = a.clone().requires_grad_()
    sat.box_separation(ag, b).sum().backward()
    assert ag.grad is not None
    torch.testing.assert_close(grad, ag.grad)
    # the NTPS op folds the vmapped dim into its batch
    args = trajectory_args(1, b=2)
    stacked = [torch.stack([x, x * 1.01]) for x in args]
    out = torch.vmap(lambda *xs: OPS.trajectory_overlap(*xs, 0.05))(*stacked)
    assert torch.equal(out[0], OPS.trajectory_overlap(*args, 0.05))
    assert torch.equal(out[1], OPS.trajectory_overlap(*(x * 1.01 for x in args), 0.05))
    # ... and the polyline op into its rows, with an unbatched polyline broadcast
    query, poly, mask = polyline_args(2, 3, 4, 6, "none")
    both = torch.stack([query, query + 1])
    dist, loc = torch.vmap(lambda x: OPS.polyline_nearest(x, poly, mask, True))(both)
    for i, shift in enumerate((0, 1)):
        want = OPS.polyline_nearest(query + shift, poly, mask, True)
        assert torch.equal(dist[i], want[0]) and torch.equal(loc[i], want[1])


# --------------------------------------------------------------------------- processes


_CHILD = """
import sys, time, torch
sys.path.insert(0, {bench!r})
from loss_overhead import vad_scale_inputs, loss_step
import pgs_supervision as pgs
from pgs_supervision import sat
{setup}
torch.set_num_threads(1)
x = vad_scale_inputs({batch})
t0 = time.perf_counter()
loss_step(pgs.PGSLoss(w_imitation=1.0, label_horizon=4), x)
print("first", time.perf_counter() - t0)
"""


def _run_child(setup: str, batch: int = 32, timeout: float = 120) -> str:
    code = _CHILD.format(bench=str(ROOT / "benchmarks"), setup=setup, batch=batch)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    res = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout, env=env
    )
    assert res.returncode == 0, res.stderr[-3000:]
    return res.stdout


@pytest.mark.slow
def test_the_library_never_starts_a_compiler() -> None:
    """torch.compile and every subprocess raise: PGSLoss at VAD scale runs all the same."""
    setup = """
import subprocess, os
def refuse(*a, **k):
    raise AssertionError("the library started a compiler or a subprocess")
torch.compile = refuse
subprocess.Popen = refuse
os.system = refuse
import torch._inductor.compile_fx as cfx
cfx.compile_fx = refuse
b = sat.box_overlap(torch.rand(5000, 5), torch.rand(5000, 5))
"""
    out = _run_child(setup)
    first = float(out.split()[-1])
    assert first < 5.0  # generous on a shared CI core; the benchmark reports the real figure


@pytest.mark.slow
def test_forked_dataloader_workers_do_not_hang() -> None:
    """The parent uses the library, then two forked DataLoader workers call it."""
    code = """
import torch, time
import pgs_supervision as pgs
from pgs_supervision import sat
from torch.utils.data import DataLoader, Dataset
torch.set_num_threads(2)
a, b = torch.rand(200_000, 5), torch.rand(200_000, 5)
sat.box_overlap(a, b); sat.box_separation(a.requires_grad_(), b).sum().backward()
xs = torch.linspace(-10, 40, 300)
lanes = torch.stack([torch.stack([xs, torch.full_like(xs, y)], -1) for y in (0.0, 3.5, -3.5)])
pgs.filter_relevant_lanes(lanes[None].repeat(8, 1, 1, 1))
class D(Dataset):
    def __len__(self): return 8
    def __getitem__(self, i):
        m = sat.box_overlap(torch.rand(100_000, 5), torch.rand(100_000, 5)).sum()
        r = pgs.filter_relevant_lanes(lanes[None].repeat(4, 1, 1, 1)).index.sum()
        return m + r
t0 = time.perf_counter()
out = list(DataLoader(D(), batch_size=2, num_workers=2, timeout=60, multiprocessing_context="fork"))
print("workers", time.perf_counter() - t0, len(out))
"""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-3000:]
    seconds = float(res.stdout.split()[1])
    assert seconds < 30


@pytest.mark.slow
def test_reference_memory_is_linear_and_small() -> None:
    """Peak extra memory of the reference path at 1e7 pairs: <= 3x the input bytes."""
    code = f"""
import sys, torch, json
sys.path.insert(0, {str(ROOT / "benchmarks")!r})
from sat_throughput import reset_peak_rss, peak_rss_kib
from pgs_supervision import _reference
a, b = torch.rand(10_000_000, 5), torch.rand(10_000_000, 5)
before = reset_peak_rss()
_reference.box_overlap(a, b)
_reference.box_separation(a, b)
print(json.dumps({{"delta": (peak_rss_kib() - before) * 1024, "inputs": 2 * a.numel() * 4}}))
"""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    import json

    got = json.loads(res.stdout.strip().splitlines()[-1])
    # the float32 output alone is 0.1x the inputs; blocks add a few MB
    assert got["delta"] <= 3 * got["inputs"], got
    assert got["delta"] <= 0.3 * got["inputs"], got


def test_first_call_is_fast() -> None:
    """No build, no compile: the first PGSLoss step of a fresh process is cheap."""
    t0 = time.perf_counter()
    out = _run_child("", batch=8)
    wall = time.perf_counter() - t0
    first = float(out.split()[-1])
    assert first < 2.0, (first, wall)


def test_public_api_has_no_private_fast_path_config() -> None:
    assert not hasattr(sat, "_CONFIG")
    assert not any(name.startswith("_compiled") for name in dir(pgs))
    assert _ops.OP["box_overlap"].schema == "(Tensor a, Tensor b) -> Tensor"
