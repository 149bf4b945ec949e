"""The C box kernels (``pgs_supervision._native``) against the eager reference."""

from __future__ import annotations

import ctypes
import math
import os
import shutil
import warnings
from pathlib import Path

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from pgs_supervision import _native, sat
from pgs_supervision.sat import box_overlap, box_separation


def _random_boxes(shape: tuple[int, ...], seed: int, spin: float = 1.0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(*shape, 5, generator=g, dtype=torch.float64)
    x[..., :2] *= 12
    x[..., 2] = 3 + 2 * x[..., 2]
    x[..., 3] = 1.5 + x[..., 3]
    x[..., 4] = (x[..., 4] - 0.5) * 2 * math.pi * spin
    return x.float()


@pytest.fixture
def native(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every box call of at least one pair takes the C kernels if they apply."""
    monkeypatch.setattr(sat._CONFIG, "compile", True)
    monkeypatch.setattr(sat._CONFIG, "native", True)
    monkeypatch.setattr(sat._CONFIG, "min_native_pairs", 1)
    assert _native.library() is not None, "the C kernels must build on the test machines"


def _reference(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    saved = sat._CONFIG.native, sat._CONFIG.min_pairs
    sat._CONFIG.native, sat._CONFIG.min_pairs = False, 1 << 62
    try:
        return box_separation(a, b)
    finally:
        sat._CONFIG.native, sat._CONFIG.min_pairs = saved


def _check(a: torch.Tensor, b: torch.Tensor) -> None:
    batch = torch.broadcast_shapes(a.shape[:-1], b.shape[:-1])
    sep = _native.box_pairs(a, b, batch, mask=False)
    mask = _native.box_pairs(a, b, batch, mask=True)
    assert sep is not None and mask is not None
    ref = _reference(a, b)
    assert sep.shape == mask.shape == ref.shape == batch
    assert sep.dtype == torch.float32 and mask.dtype == torch.bool
    torch.testing.assert_close(sep, ref, atol=1e-5, rtol=0)
    assert torch.equal(mask, sep <= 0)  # the same arithmetic
    clear = ref.abs() > 1e-5
    assert torch.equal(mask[clear], (ref <= 0)[clear])
    # the public functions route through the kernels
    assert torch.equal(box_separation(a, b), sep)
    assert torch.equal(box_overlap(a, b), mask)


def test_hand_computed_pairs(native: None) -> None:
    a = torch.tensor([[0.0, 0, 4, 2, 0]]).expand(4, 5)
    b = torch.tensor(
        [
            [3.0, 0, 4, 2, 0],  # 1 m of overlap along x
            [0.0, 4, 2, 2, math.pi / 2],  # 2 m above
            [0.0, 0, 4, 2, math.pi],  # the same box turned round
            [4.0, 0, 4, 2, 0],  # touching end to end
        ]
    )
    sep = box_separation(a, b)
    torch.testing.assert_close(sep, torch.tensor([-1.0, 2.0, -2.0, 0.0]), atol=1e-6, rtol=0)
    assert box_overlap(a, b).tolist() == [True, False, True, True]


@given(
    st.integers(0, 2**31 - 1),
    st.lists(st.integers(1, 70), min_size=1, max_size=3),
    st.lists(st.sampled_from(["full", "a1", "b1"]), min_size=3, max_size=3),
    st.sampled_from([1.0, 50.0]),
)
def test_layouts_equal_eager(seed: int, batch: list[int], bcast: list[str], spin: float) -> None:
    """Broadcasting, size-1 dims, tile tails (sizes around 64) and large headings."""
    a_shape = tuple(1 if bcast[i] == "a1" else n for i, n in enumerate(batch))
    b_shape = tuple(1 if bcast[i] == "b1" else n for i, n in enumerate(batch))
    a, b = _random_boxes(a_shape, seed, spin), _random_boxes(b_shape, seed + 1, spin)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sat._CONFIG, "min_native_pairs", 1)
        _check(a, b)


@pytest.mark.parametrize("n", [1, 63, 64, 65, 1000, 4099])
def test_contiguous_batches_equal_eager(native: None, n: int) -> None:
    """The register-transposition path (full tiles of contiguous pairs) and its tail."""
    _check(_random_boxes((n,), 1), _random_boxes((n,), 2))


def test_strided_views_equal_eager(native: None) -> None:
    base_a, base_b = _random_boxes((40, 30), 3), _random_boxes((30, 40), 4)
    _check(base_a, base_b.transpose(0, 1))  # b steps 40 boxes per pair along dim 1
    _check(base_a[::3, 1::2], base_b.transpose(0, 1)[::3, 1::2])  # steps and offsets
    _check(base_a[:, :1], base_b.transpose(0, 1))  # broadcast against a view
    wide = torch.cat([base_a, torch.zeros(40, 30, 3)], -1)[..., :5]  # boxes 8 floats apart
    _check(wide, base_b.transpose(0, 1))


def test_many_dims(native: None) -> None:
    """Up to eight strided dims run in the kernels; more fall back to the compiled path."""
    a = _random_boxes((2, 1, 2, 1, 2, 1, 2, 1), 5)
    b = _random_boxes((1, 2, 1, 2, 1, 2, 1, 2), 6)
    _check(a, b)  # every dim alternates between the operands: eight grid dims
    a9 = _random_boxes((2, 1, 2, 1, 2, 1, 2, 1, 2), 5)
    b9 = _random_boxes((1, 2, 1, 2, 1, 2, 1, 2, 1), 6)
    batch = torch.broadcast_shapes(a9.shape[:-1], b9.shape[:-1])
    assert _native.box_pairs(a9, b9, batch, mask=True) is None
    torch.testing.assert_close(box_separation(a9, b9), _reference(a9, b9), atol=1e-5, rtol=0)


def test_grid_merges_what_steps_as_one_dim() -> None:
    assert _native._grid((4, 6), (30, 5), (30, 5)) == ((24,), (5,), (5,))
    assert _native._grid((4, 1, 6), (0, 7, 5), (30, 30, 5)) == ((4, 6), (0, 5), (30, 5))
    assert _native._grid((4, 6), (5, 0), (0, 5)) == ((4, 6), (5, 0), (0, 5))
    assert _native._grid((4, 6), (5, 20), (30, 5)) == ((4, 6), (5, 20), (30, 5))
    assert _native._grid((1, 1), (5, 5), (5, 5)) == ((1,), (0,), (0,))
    assert _native._grid((3, 4, 6), (0, 0, 0), (120, 30, 5)) == ((72,), (0,), (5,))


def test_non_finite_boxes_match_eager(native: None) -> None:
    a = _random_boxes((70,), 7)
    b = _random_boxes((70,), 8)
    nan, inf = float("nan"), float("inf")
    for i, (field, value) in enumerate([(f, v) for f in range(5) for v in (nan, inf, -inf)]):
        a[i, field] = value
        b[30 + i, field] = value
    batch = torch.Size([70])
    sep = _native.box_pairs(a, b, batch, mask=False)
    mask = _native.box_pairs(a, b, batch, mask=True)
    assert sep is not None and mask is not None
    ref = _reference(a, b)
    # NaN where the reference is NaN, and the same infinities and finite values elsewhere
    torch.testing.assert_close(sep, ref, atol=1e-5, rtol=0, equal_nan=True)
    assert not mask[ref.isnan()].any()


def test_threads_give_the_same_answer(native: None) -> None:
    n = 3 * _native._PAIRS_PER_THREAD + 17
    a, b = _random_boxes((n,), 9), _random_boxes((n,), 10)
    traj = _trajectory_case(0, 6, 4, 1, 5000)  # 120,000 steps
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = box_separation(a, b)
        one_traj = _native.trajectory_overlap(*traj, min_step=0.05)
        torch.set_num_threads(3)
        three = box_separation(a, b)
        three_traj = _native.trajectory_overlap(*traj, min_step=0.05)
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(one, three)
    assert one_traj is not None and three_traj is not None
    assert torch.equal(one_traj, three_traj)


def test_other_dtypes_and_devices_do_not_apply() -> None:
    a = _random_boxes((100,), 13)
    batch = torch.Size([100])
    assert _native.box_pairs(a.double(), a.double(), batch, mask=True) is None
    assert _native.box_pairs(a, a.double(), batch, mask=True) is None
    meta = a.to("meta")
    assert _native.box_pairs(meta, meta, batch, mask=True) is None
    args = [t.to("meta") for t in _trajectory_case(0, 3, 2, 1, 5)]
    assert _native.trajectory_overlap(*args, min_step=0.05) is None


def test_another_default_device_does_not_matter(native: None) -> None:
    """Outputs and the self-check live on the inputs' device (CPU), not the default one."""
    a, b = _random_boxes((300,), 18), _random_boxes((300,), 19)
    traj = _trajectory_case(1, 4, 2, 1, 70)
    ref = _reference(a, b)
    ref_traj = sat._trajectory_overlap_eager(*traj)[0]
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(_native._State, "library", None)  # rebuilds (cached) and self-checks
        with torch.device("meta"):
            sep = box_separation(a, b)
            mask = _native.trajectory_overlap(*traj, min_step=sat._DEFAULT_MIN_STEP)
    assert sep.device.type == "cpu" and mask is not None and mask.device.type == "cpu"
    torch.testing.assert_close(sep, ref, atol=1e-5, rtol=0)
    assert torch.equal(mask, ref_traj)


def test_builds_into_the_cache_once(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("PGS_CACHE_DIR", str(tmp_path))
    lib = _native._load()
    built = sorted(tmp_path.iterdir())
    assert len(built) == 1 and built[0].suffix == ".so"  # no temporary left behind
    stamp = built[0].stat().st_mtime_ns
    again = _native._load()
    assert sorted(tmp_path.iterdir()) == built and built[0].stat().st_mtime_ns == stamp
    assert lib.pgs_vector_transpose() == again.pgs_vector_transpose()


def test_a_library_that_does_not_load_tries_the_next_flags(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setenv("PGS_CACHE_DIR", str(tmp_path))
    real, calls = ctypes.CDLL, []

    def flaky(path: str) -> ctypes.CDLL:
        calls.append(path)
        if len(calls) == 1:
            raise OSError("libgomp.so.1: cannot open shared object file")
        return real(path)

    monkeypatch.setattr(_native.ctypes, "CDLL", flaky)
    lib = _native._load()
    assert len(calls) == 2 and calls[0] != calls[1] and lib._name == calls[1]
    assert len(list(tmp_path.glob("*.so"))) == 2  # one library per flag set


def test_an_unwritable_cache_builds_in_a_temporary_directory(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    blocker = tmp_path / "not-a-directory"
    blocker.write_text("")
    monkeypatch.setenv("PGS_CACHE_DIR", str(blocker / "cache"))  # cannot be created
    lib = _native._load()
    built = Path(lib._name).parent
    try:
        assert built.name.startswith("pgs_supervision-") and built.parent != tmp_path
        assert lib.pgs_vector_transpose() in (0, 1)
    finally:
        shutil.rmtree(built)  # the loaded library stays mapped


def test_a_failing_build_warns_once_and_falls_back(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setenv("PGS_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("CC", os.path.join(str(tmp_path), "no-such-compiler"))
    monkeypatch.setattr(_native._State, "library", None)
    monkeypatch.setattr(_native._State, "failed", False)
    monkeypatch.setattr(sat._CONFIG, "min_native_pairs", 1)
    monkeypatch.setattr(sat._CONFIG, "min_pairs", 1 << 62)
    a, b = _random_boxes((300,), 14), _random_boxes((300,), 15)
    with pytest.warns(RuntimeWarning, match="could not build the C box kernels"):
        mask = box_overlap(a, b)
    assert torch.equal(mask, _reference(a, b) <= 0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        box_overlap(a, b)  # warns once only
    assert _native._State.failed


def test_switches(monkeypatch: pytest.MonkeyPatch) -> None:
    """``native = False`` or ``compile = False`` keep the kernels out."""
    a, b = _random_boxes((300,), 16), _random_boxes((300,), 17)
    calls = []
    real = _native.box_pairs

    def spy(*args: object, **kwargs: object) -> object:
        calls.append(1)
        return real(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(_native, "box_pairs", spy)
    monkeypatch.setattr(sat._CONFIG, "min_native_pairs", 1)
    monkeypatch.setattr(sat._CONFIG, "min_pairs", 1 << 62)
    box_overlap(a, b)
    assert calls == [1]
    for name in ("native", "compile"):
        with monkeypatch.context() as mp:
            mp.setattr(sat._CONFIG, name, False)
            box_overlap(a, b)
    assert calls == [1]


# ----------------------------------------------------------------------------- NTPS masks


def _trajectory_case(
    seed: int, steps: int, batch: int, modes: int, agents: int
) -> tuple[torch.Tensor, ...]:
    """Random time-major NTPS geometry with gaps, stationary steps and odd start headings."""
    g = torch.Generator().manual_seed(seed)
    shape = (steps, batch, modes, agents)
    ax = torch.cumsum(torch.randn(shape, generator=g) * 2, 0)
    ay = torch.cumsum(torch.randn(shape, generator=g) * 2, 0)
    ax = ax + torch.randn(1, batch, modes, agents, generator=g) * 6
    still = torch.rand(shape, generator=g) < 0.2  # stationary: keep the previous heading
    ax = torch.where(still, torch.roll(ax, 1, 0), ax)
    ay = torch.where(still, torch.roll(ay, 1, 0), ay)
    gaps = torch.rand(shape, generator=g)
    ax = torch.where(gaps < 0.04, float("nan"), ax)
    ay = torch.where(gaps > 0.98, float("inf"), ay)
    ex = torch.cumsum(torch.rand(steps, batch, generator=g) * 2, 0)
    ey = torch.randn(steps, batch, generator=g) * 0.5
    ex = torch.where(torch.rand(steps, batch, generator=g) < 0.05, float("nan"), ex)
    a_start = torch.stack(
        [
            ax[0].nan_to_num() - 1.0,
            ay[0].nan_to_num(posinf=0.0),
            (torch.rand(batch, modes, agents, generator=g) - 0.5) * 40,
        ]
    )
    e_start = torch.stack([torch.zeros(batch), torch.zeros(batch), torch.randn(batch, generator=g)])
    a_size = torch.rand(2, batch, agents, generator=g) * 3 + 1
    e_size = torch.rand(2, batch, generator=g) * 2 + torch.tensor([[3.5], [1.5]])
    return ax, ay, ex, ey, a_start, e_start, a_size, e_size


@given(
    st.integers(0, 2**31 - 1),
    st.integers(1, 8),
    st.integers(1, 3),
    st.integers(1, 3),
    st.integers(1, 140),
)
def test_trajectory_overlap_equals_eager(
    seed: int, steps: int, batch: int, modes: int, agents: int
) -> None:
    """The C NTPS mask kernel against ``sat._trajectory_overlap_eager``."""
    args = _trajectory_case(seed, steps, batch, modes, agents)
    out = _native.trajectory_overlap(*args, min_step=sat._DEFAULT_MIN_STEP)
    assert out is not None and out.dtype == torch.bool and out.shape == args[0].shape
    ref = sat._trajectory_overlap_eager(*args)[0]
    # Compare where the eager separation is clear of touching (1e-4 m).
    ax, ay, ex, ey, a_start, e_start, a_size, e_size = args
    ac, as_ = sat._trajectory_directions(ax, ay, a_start[0], a_start[1], a_start[2], dim=0)
    ex0, ey0 = ex.nan_to_num(), ey.nan_to_num()
    ec, es = sat._trajectory_directions(ex0, ey0, e_start[0], e_start[1], e_start[2], dim=0)
    sep = sat._box_sep_dirs(
        ax.nan_to_num() - ex0[:, :, None, None],
        ay.nan_to_num() - ey0[:, :, None, None],
        e_size[0, None, :, None, None],
        e_size[1, None, :, None, None],
        ec[:, :, None, None],
        es[:, :, None, None],
        a_size[0, None, :, None],
        a_size[1, None, :, None],
        ac,
        as_,
    )
    clear = sep.abs() > 1e-4
    assert torch.equal(out[clear], ref[clear])
    assert not out[~(ax.isfinite() & ay.isfinite())].any()


def test_trajectory_overlap_rules(native: None) -> None:
    """Hand-made: a stationary step keeps the heading, a gap never overlaps, min_step."""
    # Ego: 4 x 2 m, standing at the origin facing +x (start heading 0).
    ex = torch.zeros(3, 1)
    ey = torch.zeros(3, 1)
    e_start = torch.zeros(3, 1)
    e_size = torch.tensor([[4.0], [2.0]])
    # One agent, 4 x 1 m, heading +y from its start, then standing still (offsets 0).
    ax = torch.full((3, 1, 1, 1), 2.6)
    ay = torch.tensor([3.0, 3.0, float("nan")]).view(3, 1, 1, 1)
    a_start = torch.tensor([2.6, 0.0, 0.0]).view(3, 1, 1, 1)  # start heading 0, moves +y
    a_size = torch.tensor([[4.0], [1.0]]).view(2, 1, 1)
    args = (ax, ay, ex, ey, a_start, e_start, a_size, e_size)
    out = _native.trajectory_overlap(*args, min_step=0.05)
    assert out is not None
    # Pointing along +y at (2.6, 3), the agent spans y 1..5 and x 2.1..3.1: the ego's
    # x 2 m edge is clear by 0.1 m. Step 1 stands still and keeps +y; step 2 is a gap.
    assert out.view(-1).tolist() == [False, False, False]
    assert torch.equal(out, sat._trajectory_overlap_eager(*args)[0])
    # With min_step above the first offset (3 m) the start heading (+x) stays: the agent
    # spans x 0.6..4.6, y 2.5..3.5 and is clear of the ego (y up to 1) as well...
    assert not _native.trajectory_overlap(*args, min_step=5.0).any()
    # ... but 1.6 m lower it overlaps along +x and not along +y.
    low = (ax, ay - 1.6, ex, ey, a_start, e_start, a_size, e_size)
    assert _native.trajectory_overlap(*low, min_step=5.0).view(-1).tolist() == [True, True, False]
    assert _native.trajectory_overlap(*low, min_step=0.05).view(-1).tolist() == [
        False,
        False,
        False,
    ]


def test_trajectory_overlap_checks_shapes() -> None:
    args = list(_trajectory_case(0, 3, 2, 1, 5))
    args[6] = args[6][:, :, :4]  # a_size for 4 agents, not 5
    with pytest.raises(ValueError, match="shapes"):
        _native.trajectory_overlap(*args, min_step=0.05)
    assert (
        _native.trajectory_overlap(*(a.double() for a in args[:6]), *args[6:], min_step=0.05)
        is None
    )
