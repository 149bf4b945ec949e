"""Tests of the PGS targets: lane filter, labels, class weights, STPS snapping."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import assume, given
from hypothesis import strategies as st

from pgs_supervision import (
    IGNORE_INDEX,
    LaneClassCounter,
    LaneSlot,
    filter_relevant_lanes,
    gather_lane_features,
    inverse_frequency_weights,
    label_target_lane,
    snap_to_centerline,
    stps_targets,
)

W = 3.5


def straight(ys: list[float], p: int = 20, x0: float = -10.0, x1: float = 40.0) -> torch.Tensor:
    """(1, L, P, 2) straight lanes along +x at the given lateral offsets."""
    xs = torch.linspace(x0, x1, p, dtype=torch.float64)
    if not ys:
        return torch.zeros(1, 0, p, 2, dtype=torch.float64)
    return torch.stack([torch.stack([xs, torch.full_like(xs, y)], -1) for y in ys])[None]


def rotate(xy: torch.Tensor, theta: float, shift: tuple[float, float]) -> torch.Tensor:
    c, s = math.cos(theta), math.sin(theta)
    rot = torch.tensor([[c, -s], [s, c]], dtype=xy.dtype)
    return xy @ rot.T + torch.tensor(shift, dtype=xy.dtype)


# --------------------------------------------------------------------------- oracle


def oracle_filter(
    lanes: np.ndarray,
    valid: np.ndarray,
    ego: np.ndarray,
    heading: float,
    width: float,
) -> tuple[list[int], list[float], list[float], list[float]]:
    """Per-lane Python loop of the paper's rule: returns slot indices and d/phi per lane."""
    best = [(-1, math.inf)] * 3
    ds, phis = [], []
    for j in range(lanes.shape[0]):
        d, pstar = math.inf, None
        for k in range(lanes.shape[1]):
            if not valid[j, k]:
                continue
            dist = math.hypot(lanes[j, k, 0] - ego[0], lanes[j, k, 1] - ego[1])
            if dist < d:
                d, pstar = dist, lanes[j, k]
        if pstar is None:
            ds.append(math.inf)
            phis.append(0.0)
            continue
        phi = (pstar[0] - ego[0]) * math.sin(heading) - (pstar[1] - ego[1]) * math.cos(heading)
        ds.append(d)
        phis.append(phi)
        if d <= 0.5 * width:
            slot = 0
        elif d <= 1.5 * width and phi < 0:
            slot = 1
        elif d <= 1.5 * width and phi > 0:
            slot = 2
        else:
            continue
        if d < best[slot][1]:
            best[slot] = (j, d)
    return [b[0] for b in best], [b[1] for b in best], ds, phis


@st.composite
def scenes(draw: st.DrawFn, max_lanes: int = 6, points: int = 8) -> dict[str, torch.Tensor]:
    """Random scenes of gently curved polylines around the ego (float64)."""
    num = draw(st.integers(0, max_lanes))
    seed = draw(st.integers(0, 2**31 - 1))
    g = torch.Generator().manual_seed(seed)
    offsets = (torch.rand(num, generator=g, dtype=torch.float64) - 0.5) * 16.0
    heading = (torch.rand(num, generator=g, dtype=torch.float64) - 0.5) * 0.6
    curv = (torch.rand(num, generator=g, dtype=torch.float64) - 0.5) * 0.02
    s = torch.linspace(-15.0, 35.0, points, dtype=torch.float64)
    x = s[None] * torch.cos(heading[:, None])
    y = offsets[:, None] + s[None] * torch.sin(heading[:, None]) + curv[:, None] * s[None] ** 2
    lanes = torch.stack([x, y], -1)[None]  # (1, L, P, 2)
    pmask = torch.rand(1, num, points, generator=g) > 0.15
    return {"lanes": lanes, "pmask": pmask}


def margin_ok(ds: list[float], phis: list[float], width: float, tol: float = 1e-3) -> bool:
    """True when no lane sits on a decision boundary or ties with another."""
    finite = [d for d in ds if math.isfinite(d)]
    for d, phi in zip(ds, phis, strict=True):
        if not math.isfinite(d):
            continue
        if abs(d - 0.5 * width) < tol or abs(d - 1.5 * width) < tol:
            return False
        if abs(phi) < tol and 0.5 * width < d <= 1.5 * width + tol:
            return False
    srt = sorted(finite)
    return all(b - a > tol for a, b in itertools.pairwise(srt))


# --------------------------------------------------------------------------- hand cases


class TestFilterHandCases:
    def test_straight_three_lane_road(self) -> None:
        out = filter_relevant_lanes(straight([0.0, 3.5, -3.5]))
        assert out.index.tolist() == [[0, 1, 2]]
        assert out.valid.tolist() == [[True, True, True]]
        # Nearest point to the origin on the lane at y = 0 is x = 0.526 (spacing 50/19).
        torch.testing.assert_close(
            out.distance[0, 0], torch.tensor(4 * 50 / 19 - 10.0, dtype=torch.float64)
        )
        assert out.points.shape == (1, 3, 20, 2)
        torch.testing.assert_close(out.points[0, 1], straight([3.5])[0, 0])

    def test_ego_between_lanes(self) -> None:
        lanes = straight([0.0, 3.5, -3.5], p=101, x0=-50, x1=50)  # a point at x = 0
        out = filter_relevant_lanes(lanes, torch.tensor([[0.0, 2.0]], dtype=torch.float64))
        # d = 2.0 / 1.5 / 5.5: lane 1 is current, lane 0 right, lane 2 beyond 1.5 W.
        assert out.index.tolist() == [[1, -1, 0]]
        torch.testing.assert_close(out.distance[0, [0, 2]], torch.tensor([1.5, 2.0]).double())

    def test_boundaries_are_inclusive(self) -> None:
        lanes = straight([1.75, -5.25], p=101, x0=-50, x1=50)
        out = filter_relevant_lanes(lanes)
        assert out.index.tolist() == [[0, -1, 1]]

    def test_no_lanes(self) -> None:
        out = filter_relevant_lanes(torch.zeros(2, 0, 20, 2))
        assert out.index.tolist() == [[-1, -1, -1]] * 2
        assert not out.valid.any()
        assert torch.isinf(out.distance).all()
        assert out.points.shape == (2, 3, 20, 2)
        assert (out.points == 0).all()

    def test_only_a_left_lane(self) -> None:
        out = filter_relevant_lanes(straight([3.0]))
        assert out.index.tolist() == [[-1, 0, -1]]

    def test_lanes_beyond_band(self) -> None:
        out = filter_relevant_lanes(straight([5.3, -6.0, 12.0]))
        assert out.index.tolist() == [[-1, -1, -1]]

    def test_several_candidates_per_slot(self) -> None:
        out = filter_relevant_lanes(straight([4.5, 3.6, -0.5, 0.3, -2.0, -4.0]))
        assert out.index.tolist() == [[3, 1, 4]]

    def test_padded_lanes_and_points(self) -> None:
        lanes = straight([0.0, 3.5, -3.5, 0.1])
        pmask = torch.ones(1, 4, 20, dtype=torch.bool)
        pmask[0, 0, 10:] = False
        lanes[0, 0, 10:] = 1e6  # garbage in padded points
        lmask = torch.tensor([[True, True, True, False]])
        out = filter_relevant_lanes(lanes, lane_mask=lmask, point_mask=pmask)
        assert out.index.tolist() == [[0, 1, 2]]
        assert out.point_mask[0, 0].tolist() == [True] * 10 + [False] * 10
        assert (out.points[0, 0, 10:] == 0).all()

    def test_non_finite_points_are_invalid(self) -> None:
        lanes = straight([0.0, 3.5]).float()
        lanes[0, 0, 9] = float("nan")
        lanes[0, 1, :] = float("inf")
        out = filter_relevant_lanes(lanes)
        assert out.index.tolist() == [[0, -1, -1]]
        assert torch.isfinite(out.points).all()
        assert not out.point_mask[0, 0, 9]

    def test_heading_check_rejects_oncoming_lane(self) -> None:
        lanes = torch.cat([straight([0.0]), straight([3.5]).flip(2)], dim=1)
        assert filter_relevant_lanes(lanes).index.tolist() == [[0, 1, -1]]
        out = filter_relevant_lanes(lanes, max_heading_diff=math.pi / 4)
        assert out.index.tolist() == [[0, -1, -1]]

    def test_lane_width_per_sample(self) -> None:
        lanes = straight([3.0]).expand(2, -1, -1, -1)
        out = filter_relevant_lanes(lanes, lane_width=torch.tensor([3.5, 7.0]).double())
        assert out.index.tolist() == [[-1, 0, -1], [0, -1, -1]]

    def test_half_precision_computed_in_float32(self) -> None:
        out = filter_relevant_lanes(straight([0.0, 3.5]).to(torch.bfloat16))
        assert out.distance.dtype == torch.float32
        assert out.index.tolist() == [[0, 1, -1]]

    def test_gather_lane_features(self) -> None:
        lanes = filter_relevant_lanes(straight([0.0, -3.5]))
        feats = torch.arange(6.0).reshape(1, 2, 3).requires_grad_()
        slot = gather_lane_features(feats, lanes)
        assert slot.tolist() == [[[0, 1, 2], [0, 0, 0], [3, 4, 5]]]
        slot.sum().backward()
        assert feats.grad is not None and (feats.grad == 1).all()

    def test_gather_lane_features_no_lanes_keeps_graph(self) -> None:
        lanes = filter_relevant_lanes(torch.zeros(2, 0, 5, 2))
        feats = torch.zeros(2, 0, 4, requires_grad=True)
        out = gather_lane_features(feats, lanes)
        assert out.shape == (2, 3, 4) and (out == 0).all()
        out.sum().backward()

    def test_gather_features_nan_in_unselected_lane(self) -> None:
        lanes = filter_relevant_lanes(straight([0.0, 9.0]))
        feats = torch.tensor([[[1.0], [float("nan")]]])
        assert torch.isfinite(gather_lane_features(feats, lanes)).all()


# --------------------------------------------------------------------------- properties


class TestFilterProperties:
    @given(scenes(), st.floats(-math.pi, math.pi), st.floats(-1e3, 1e3), st.floats(-1e3, 1e3))
    def test_agrees_with_loop_oracle_and_rigid_motion(
        self, scene: dict[str, torch.Tensor], theta: float, tx: float, ty: float
    ) -> None:
        lanes, pmask = scene["lanes"], scene["pmask"]
        idx, _, ds, phis = oracle_filter(lanes[0].numpy(), pmask[0].numpy(), np.zeros(2), 0.0, W)
        assume(margin_ok(ds, phis, W))
        out = filter_relevant_lanes(lanes, point_mask=pmask)
        assert out.index[0].tolist() == idx
        # Rigid motion of scene and ego together: same slots, transformed points.
        moved = rotate(lanes, theta, (tx, ty))
        ego = torch.tensor([[tx, ty]], dtype=torch.float64)
        out2 = filter_relevant_lanes(
            moved, ego, torch.tensor([theta], dtype=torch.float64), point_mask=pmask
        )
        assert out2.index.tolist() == out.index.tolist()
        torch.testing.assert_close(out2.distance, out.distance, atol=1e-9, rtol=1e-9)
        expect = torch.where(
            out.point_mask[..., None], rotate(out.points, theta, (tx, ty)), out.points * 0
        )
        torch.testing.assert_close(out2.points, expect, atol=1e-9, rtol=1e-9)

    @given(scenes())
    def test_mirror_swaps_left_and_right(self, scene: dict[str, torch.Tensor]) -> None:
        lanes, pmask = scene["lanes"], scene["pmask"]
        _, _, ds, phis = oracle_filter(lanes[0].numpy(), pmask[0].numpy(), np.zeros(2), 0.0, W)
        assume(margin_ok(ds, phis, W))
        out = filter_relevant_lanes(lanes, point_mask=pmask)
        mirrored = lanes * torch.tensor([1.0, -1.0], dtype=torch.float64)
        out_m = filter_relevant_lanes(mirrored, point_mask=pmask)
        assert out_m.index[0].tolist() == out.index[0, [0, 2, 1]].tolist()

    @given(scenes(), st.randoms(use_true_random=False))
    def test_permutation_of_lanes(self, scene: dict[str, torch.Tensor], rnd) -> None:  # type: ignore[no-untyped-def]
        lanes, pmask = scene["lanes"], scene["pmask"]
        _, _, ds, phis = oracle_filter(lanes[0].numpy(), pmask[0].numpy(), np.zeros(2), 0.0, W)
        assume(margin_ok(ds, phis, W))
        num = lanes.shape[1]
        perm = list(range(num))
        rnd.shuffle(perm)
        perm_t = torch.tensor(perm, dtype=torch.long)
        out = filter_relevant_lanes(lanes, point_mask=pmask)
        out_p = filter_relevant_lanes(lanes[:, perm_t], point_mask=pmask[:, perm_t])
        inv = torch.argsort(perm_t)
        expect = torch.where(out.valid, inv[out.index.clamp(min=0)] if num else out.index, -1)
        assert out_p.index.tolist() == expect.tolist()
        torch.testing.assert_close(out_p.points, out.points)
        torch.testing.assert_close(out_p.distance, out.distance)

    @given(scenes(), st.integers(0, 3), st.integers(0, 3), st.integers(0, 2**31 - 1))
    def test_padding_never_changes_results(
        self, scene: dict[str, torch.Tensor], extra_lanes: int, extra_points: int, seed: int
    ) -> None:
        lanes, pmask = scene["lanes"], scene["pmask"]
        g = torch.Generator().manual_seed(seed)
        _, num, pts, _ = lanes.shape
        big = torch.randn(1, num + extra_lanes, pts + extra_points, 2, generator=g).double()
        big[:, :num, :pts] = lanes
        big_mask = torch.zeros(1, num + extra_lanes, pts + extra_points, dtype=torch.bool)
        big_mask[:, :num, :pts] = pmask
        lmask = torch.zeros(1, num + extra_lanes, dtype=torch.bool)
        lmask[:, :num] = True
        # Random garbage in padded lanes, NaN in padded points.
        big[:, :num, pts:] = float("nan")
        ref = filter_relevant_lanes(lanes, point_mask=pmask)
        out = filter_relevant_lanes(big, lane_mask=lmask, point_mask=big_mask)
        assert out.index.tolist() == ref.index.tolist()
        torch.testing.assert_close(out.distance, ref.distance)
        torch.testing.assert_close(out.points[:, :, :pts], ref.points)
        assert (out.points[:, :, pts:] == 0).all()

    @given(scenes(max_lanes=4), st.floats(-math.pi, math.pi), st.floats(-100, 100))
    def test_labels_invariant_under_rigid_motion(
        self, scene: dict[str, torch.Tensor], theta: float, tx: float
    ) -> None:
        lanes, pmask = scene["lanes"], scene["pmask"]
        _, _, ds, phis = oracle_filter(lanes[0].numpy(), pmask[0].numpy(), np.zeros(2), 0.0, W)
        assume(margin_ok(ds, phis, W))
        gt = torch.stack(
            [torch.linspace(1, 25, 6), torch.linspace(0, 3.0, 6) * math.sin(theta * 3)], -1
        ).double()[None]
        rel = filter_relevant_lanes(lanes, point_mask=pmask)
        lab = label_target_lane(rel, gt, terminal=2)
        moved = filter_relevant_lanes(
            rotate(lanes, theta, (tx, -tx)),
            torch.tensor([[tx, -tx]]).double(),
            torch.tensor([theta]).double(),
            point_mask=pmask,
        )
        lab2 = label_target_lane(moved, rotate(gt, theta, (tx, -tx)), terminal=2)
        assert lab2.tolist() == lab.tolist()


# --------------------------------------------------------------------------- labels


class TestLabels:
    def lanes(self) -> torch.Tensor:
        return straight([0.0, 3.5, -3.5], p=51, x0=-10, x1=40)

    def test_lane_follow_change_left_right(self) -> None:
        rel = filter_relevant_lanes(self.lanes().expand(3, -1, -1, -1))
        t = torch.linspace(1, 20, 6, dtype=torch.float64)
        ys = torch.stack([t * 0, t / 20 * 3.4, -t / 20 * 3.3])
        gt = torch.stack([t.expand(3, 6), ys], -1)
        labels = label_target_lane(rel, gt)
        assert labels.tolist() == [LaneSlot.CURRENT, LaneSlot.LEFT, LaneSlot.RIGHT]

    def test_horizon_truncates(self) -> None:
        rel = filter_relevant_lanes(self.lanes())
        t = torch.arange(1, 7, dtype=torch.float64) * 3
        y = torch.tensor([0, 0, 0, 0, 3.5, 3.5], dtype=torch.float64)
        gt = torch.stack([t, y], -1)[None]
        assert label_target_lane(rel, gt).tolist() == [LaneSlot.LEFT]
        assert label_target_lane(rel, gt, horizon=4).tolist() == [LaneSlot.CURRENT]

    def test_terminal_averages_last_points(self) -> None:
        rel = filter_relevant_lanes(self.lanes())
        gt = torch.tensor([[[3.0, 0.0], [6.0, 0.0], [9.0, 1.0], [12.0, 2.2]]]).double()
        assert label_target_lane(rel, gt, terminal=1).tolist() == [LaneSlot.LEFT]
        # mean |y| over the last 3: 1.07 to CURRENT vs 2.43 to LEFT.
        assert label_target_lane(rel, gt, terminal=3).tolist() == [LaneSlot.CURRENT]

    def test_mask_picks_last_valid_steps(self) -> None:
        rel = filter_relevant_lanes(self.lanes())
        gt = torch.tensor([[[3.0, 0.0], [6.0, 0.0], [9.0, 3.5], [float("nan"), 0.0]]]).double()
        mask = torch.tensor([[True, True, False, True]])
        assert label_target_lane(rel, gt, gt_mask=mask).tolist() == [LaneSlot.CURRENT]
        assert label_target_lane(rel, gt).tolist() == [LaneSlot.LEFT]

    def test_ignore_when_no_slot_or_no_step(self) -> None:
        rel = filter_relevant_lanes(torch.zeros(1, 0, 5, 2))
        gt = torch.zeros(1, 4, 2)
        assert label_target_lane(rel, gt).tolist() == [IGNORE_INDEX]
        rel = filter_relevant_lanes(self.lanes())
        mask = torch.zeros(1, 4, dtype=torch.bool)
        assert label_target_lane(rel, gt.double(), gt_mask=mask).tolist() == [IGNORE_INDEX]
        assert label_target_lane(rel, gt[:, :0].double()).tolist() == [IGNORE_INDEX]

    def test_distance_to_polyline_not_points(self) -> None:
        # Coarse lanes: points every 25 m. The end point (12.5, 1.6) is 1.6 m from the
        # CURRENT polyline but 12.6 m from its nearest point; LEFT is 1.9 m away.
        lanes = straight([0.0, 3.5], p=3, x0=-25, x1=25)
        rel = filter_relevant_lanes(lanes, lane_width=torch.tensor([3.5]).double())
        gt = torch.tensor([[[12.5, 1.6]]]).double()
        assert label_target_lane(rel, gt).tolist() == [LaneSlot.CURRENT]


class TestClassWeights:
    def test_paper_weights(self) -> None:
        w = inverse_frequency_weights(torch.tensor([93.1, 3.08, 3.77]))
        torch.testing.assert_close(w, torch.tensor([1.074, 32.468, 26.525]), atol=6e-3, rtol=1e-3)
        assert w.dtype == torch.float32

    def test_unseen_class(self) -> None:
        assert inverse_frequency_weights(torch.tensor([10, 0, 5])).tolist() == [1.5, 15.0, 3.0]

    def test_counter_streaming_and_state(self) -> None:
        c = LaneClassCounter()
        c.update(torch.tensor([0, 0, 1, IGNORE_INDEX])).update(torch.tensor([[2, 0], [7, -1]]))
        assert c.counts.tolist() == [3, 1, 1]
        torch.testing.assert_close(c.weights(), torch.tensor([5 / 3, 5.0, 5.0]))
        torch.testing.assert_close(c.frequencies(), torch.tensor([0.6, 0.2, 0.2]))
        d = LaneClassCounter()
        d.load_state_dict(c.state_dict())
        assert d.counts.tolist() == [3, 1, 1]
        assert c.all_reduce() is c and c.counts.tolist() == [3, 1, 1]  # no-op undistributed
        c.reset()
        assert c.counts.tolist() == [0, 0, 0]

    def test_counter_rejects_float_labels(self) -> None:
        with pytest.raises(TypeError, match="`labels`"):
            LaneClassCounter().update(torch.zeros(3))

    def test_counter_without_labels_has_no_weights(self) -> None:
        with pytest.raises(ValueError, match="no label was counted"):
            LaneClassCounter().weights()
        only_ignored = LaneClassCounter().update(torch.tensor([IGNORE_INDEX]))
        with pytest.raises(ValueError, match="no label was counted"):
            only_ignored.weights()

    @pytest.mark.parametrize(
        ("counts", "error"),
        [
            (torch.tensor([3.0, -1.0, 2.0]), ValueError),
            (torch.tensor([3.0, float("nan"), 2.0]), ValueError),
            (torch.tensor([3.0, float("inf"), 2.0]), ValueError),
            (torch.tensor([0, 0, 0]), ValueError),
            (torch.tensor([True, False, True]), TypeError),
        ],
        ids=["negative", "nan", "inf", "zero", "bool"],
    )
    def test_bad_counts(self, counts: torch.Tensor, error: type[Exception]) -> None:
        with pytest.raises(error, match="`counts`"):
            inverse_frequency_weights(counts)

    def test_old_state_dict_loads(self) -> None:
        c = LaneClassCounter()
        c.load_state_dict({"counts": torch.tensor([4, 1, 2])})  # saved by 0.1.0
        assert c.local_counts.tolist() == [4, 1, 2]
        assert c.all_reduce().counts.tolist() == [4, 1, 2]


def _all_reduce_worker(rank: int, world: int, init_file: str, out_dir: str) -> None:
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        c = LaneClassCounter()
        c.update(torch.tensor([0] * (rank + 1) + [1, 2]))  # rank 0: 0,1,2; rank 1: 0,0,1,2
        first = c.all_reduce().counts.tolist()
        second = c.all_reduce().counts.tolist()
        weights = c.weights().tolist()
        c.update(torch.tensor([1]))  # counted after a sync: local now, global at the next
        after = c.all_reduce().counts.tolist()
        torch.save(
            {"first": first, "second": second, "weights": weights, "after": after,
             "local": c.local_counts.tolist()},
            f"{out_dir}/rank{rank}.pt",
        )  # fmt: skip
    finally:
        dist.destroy_process_group()


@pytest.mark.slow
def test_counter_all_reduce_is_idempotent_across_two_gloo_processes(tmp_path: Path) -> None:
    import torch.distributed as dist
    import torch.multiprocessing as mp

    if not dist.is_available():
        pytest.skip("torch.distributed is not available")
    init = tmp_path / "init"
    mp.spawn(_all_reduce_worker, args=(2, str(init), str(tmp_path)), nprocs=2, join=True)
    for rank in (0, 1):
        res = torch.load(tmp_path / f"rank{rank}.pt")
        assert res["first"] == [3, 2, 2]
        assert res["second"] == [3, 2, 2]  # a second call does not add the others again
        torch.testing.assert_close(torch.tensor(res["weights"]), torch.tensor([7 / 3, 3.5, 3.5]))
        assert res["after"] == [3, 4, 2]
        assert res["local"] == [rank + 1, 2, 1]


# --------------------------------------------------------------------------- snapping


def brute_segment_nearest(
    q: np.ndarray, line: np.ndarray, valid: np.ndarray
) -> tuple[float, np.ndarray]:
    best, loc = math.inf, q
    pts = [i for i in range(len(line)) if valid[i]]
    for i in pts:
        d = float(np.hypot(*(q - line[i])))
        if d < best:
            best, loc = d, line[i]
    for i in range(len(line) - 1):
        if not (valid[i] and valid[i + 1]):
            continue
        a, b = line[i], line[i + 1]
        ab = b - a
        t = np.clip(np.dot(q - a, ab) / max(np.dot(ab, ab), 1e-300), 0, 1)
        p = a + t * ab
        d = float(np.hypot(*(q - p)))
        if d < best:
            best, loc = d, p
    return best, loc


@st.composite
def snap_cases(draw: st.DrawFn) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, float]:
    seed = draw(st.integers(0, 2**31 - 1))
    g = torch.Generator().manual_seed(seed)
    num_pts = draw(st.integers(1, 12))
    steps = draw(st.integers(1, 8))
    s = torch.sort(torch.rand(num_pts, generator=g, dtype=torch.float64) * 40).values
    line = torch.stack(
        [s, 0.02 * (s - 20) ** 2 + torch.randn(num_pts, generator=g).double() * 0.3], -1
    )
    traj = torch.stack(
        [
            torch.rand(steps, generator=g, dtype=torch.float64) * 45 - 2,
            torch.randn(steps, generator=g, dtype=torch.float64) * 3 + 4,
        ],
        -1,
    )
    pmask = torch.rand(num_pts, generator=g) > 0.2
    radius = draw(st.floats(0.0, 6.0))
    return traj[None], line[None], pmask[None], radius


class TestSnapping:
    def test_paper_point_mode_hand_case(self) -> None:
        line = torch.tensor([[[0.0, 0.0], [5.0, 0.0], [10.0, 0.0]]])
        traj = torch.tensor([[[1.0, 0.5], [4.0, -1.0], [7.5, 3.0]]])
        out = snap_to_centerline(traj, line, 1.5)
        assert out.snapped.tolist() == [[True, True, False]]
        torch.testing.assert_close(out.points, torch.tensor([[[0.0, 0.0], [5.0, 0.0], [7.5, 3.0]]]))

    def test_segment_mode_hand_case(self) -> None:
        line = torch.tensor([[[0.0, 0.0], [5.0, 0.0], [10.0, 0.0]]])
        traj = torch.tensor([[[1.0, 0.5], [4.0, -1.0], [7.5, 3.0]]])
        out = snap_to_centerline(traj, line, 1.5, mode="segment")
        torch.testing.assert_close(out.points, torch.tensor([[[1.0, 0.0], [4.0, 0.0], [7.5, 3.0]]]))

    @given(snap_cases(), st.sampled_from(["point", "segment"]))
    def test_snapping_properties(self, case, mode: str) -> None:  # type: ignore[no-untyped-def]
        traj, line, pmask, radius = case
        out = snap_to_centerline(traj, line, radius, point_mask=pmask, mode=mode)
        moved = torch.linalg.vector_norm(out.points - traj, dim=-1)
        # moves at most `radius`; points farther than radius are unchanged
        assert (moved <= radius + 1e-9).all()
        assert (out.points[~out.snapped] == traj[~out.snapped]).all()
        for t in range(traj.shape[1]):
            q = traj[0, t].numpy()
            d_seg, loc_seg = brute_segment_nearest(q, line[0].numpy(), pmask[0].numpy())
            valid_pts = line[0][pmask[0]]
            d_pt = (
                float(torch.linalg.vector_norm(valid_pts - traj[0, t], dim=-1).min())
                if len(valid_pts)
                else math.inf
            )
            d = d_pt if mode == "point" else d_seg
            assert d_seg <= d_pt + 1e-9  # segment distance never larger than point distance
            if abs(d - radius) > 1e-9:
                assert bool(out.snapped[0, t]) == (d <= radius)
            if out.snapped[0, t]:
                p = out.points[0, t]
                if mode == "point":  # a point of the centerline
                    assert (torch.linalg.vector_norm(valid_pts - p, dim=-1).min() == 0).item()
                else:  # on a segment of the centerline
                    d_on, _ = brute_segment_nearest(p.numpy(), line[0].numpy(), pmask[0].numpy())
                    assert d_on < 1e-9
                    np.testing.assert_allclose(p.numpy(), loc_seg, atol=1e-9)
        # idempotent
        again = snap_to_centerline(out.points, line, radius, point_mask=pmask, mode=mode)
        torch.testing.assert_close(again.points, out.points, atol=1e-9, rtol=0)

    @given(snap_cases(), st.floats(-math.pi, math.pi), st.floats(-1e3, 1e3))
    def test_snapped_points_transform_with_the_scene(self, case, theta: float, t: float) -> None:  # type: ignore[no-untyped-def]
        traj, line, pmask, radius = case
        out = snap_to_centerline(traj, line, radius, point_mask=pmask, mode="segment")
        d_all = [
            brute_segment_nearest(q.numpy(), line[0].numpy(), pmask[0].numpy())[0] for q in traj[0]
        ]
        assume(all(abs(d - radius) > 1e-6 for d in d_all))
        moved = snap_to_centerline(
            rotate(traj, theta, (t, 2 * t)),
            rotate(line, theta, (t, 2 * t)),
            radius,
            point_mask=pmask,
            mode="segment",
        )
        assert moved.snapped.tolist() == out.snapped.tolist()
        torch.testing.assert_close(moved.points, rotate(out.points, theta, (t, 2 * t)))

    def test_masks_and_non_finite(self) -> None:
        line = torch.tensor([[[0.0, 0.0], [float("nan"), 0.0], [10.0, 0.0]]])
        traj = torch.tensor([[[0.5, 0.5], [10.2, 0.1], [float("nan"), 0.0]]])
        out = snap_to_centerline(traj, line, 1.0, traj_mask=torch.tensor([[False, True, True]]))
        assert out.snapped.tolist() == [[False, True, False]]
        assert out.points[0, 1].tolist() == [10.0, 0.0]

    def test_radius_per_sample_and_empty_line(self) -> None:
        line = torch.tensor([[[0.0, 0.0]], [[0.0, 0.0]]])
        traj = torch.tensor([[[1.0, 0.0]], [[1.0, 0.0]]])
        out = snap_to_centerline(traj, line, torch.tensor([0.5, 2.0]))
        assert out.snapped.tolist() == [[False], [True]]
        empty = snap_to_centerline(traj, line[:, :0], 2.0, mode="segment")
        assert not empty.snapped.any() and (empty.points == traj).all()

    def test_stps_targets(self) -> None:
        lanes = filter_relevant_lanes(
            straight([0.0, 3.5], p=51, x0=-10, x1=40).expand(2, -1, -1, -1)
        )
        gt = torch.tensor([[[2.0, 0.3], [4.0, 2.5], [6.0, 3.3]]]).double().expand(2, -1, -1)
        target = torch.tensor([LaneSlot.LEFT, IGNORE_INDEX])
        out = stps_targets(lanes, target, gt, 1.75)
        assert out.snapped.tolist() == [[False, True, True], [False, False, False]]
        torch.testing.assert_close(
            out.points[0, 1:], torch.tensor([[4.0, 3.5], [6.0, 3.5]]).double()
        )
        torch.testing.assert_close(out.points[1], gt[1])

    def test_targets_carry_no_gradient(self) -> None:
        lanes_t = straight([0.0, 3.5]).requires_grad_()
        rel = filter_relevant_lanes(lanes_t)
        gt = torch.tensor([[[2.0, 0.3]]], dtype=torch.float64, requires_grad=True)
        out = stps_targets(rel, label_target_lane(rel, gt), gt, 1.0)
        assert not rel.points.requires_grad and not out.points.requires_grad


# --------------------------------------------------------------------------- bad input


class TestBadInput:
    def test_filter_shapes(self) -> None:
        with pytest.raises(
            ValueError, match=r"`centerlines` must have shape \(B, L, P, 2\), got \(2, 5, 2\)"
        ):
            filter_relevant_lanes(torch.zeros(2, 5, 2))
        with pytest.raises(
            ValueError, match=r"`ego_xy` must have shape \(B, 2\) = \(2, 2\), got \(3, 2\)"
        ):
            filter_relevant_lanes(torch.zeros(2, 4, 5, 2), torch.zeros(3, 2))
        with pytest.raises(ValueError, match="`ego_heading`"):
            filter_relevant_lanes(torch.zeros(2, 4, 5, 2), ego_heading=torch.zeros(2, 1))
        with pytest.raises(ValueError, match="`lane_mask`"):
            filter_relevant_lanes(
                torch.zeros(2, 4, 5, 2), lane_mask=torch.ones(2, 5, dtype=torch.bool)
            )
        with pytest.raises(ValueError, match="`point_mask`"):
            filter_relevant_lanes(
                torch.zeros(2, 4, 5, 2), point_mask=torch.ones(2, 4, dtype=torch.bool)
            )
        with pytest.raises(ValueError, match="`lane_width`"):
            filter_relevant_lanes(torch.zeros(2, 4, 5, 2), lane_width=torch.ones(3))
        with pytest.raises(ValueError, match="`lane_width`"):
            filter_relevant_lanes(torch.zeros(2, 4, 5, 2), lane_width=-1.0)

    def test_filter_dtypes(self) -> None:
        with pytest.raises(TypeError, match="`centerlines` must be a floating-point tensor"):
            filter_relevant_lanes(torch.zeros(2, 4, 5, 2, dtype=torch.long))
        with pytest.raises(TypeError, match="`lane_mask` must be a bool tensor"):
            filter_relevant_lanes(torch.zeros(2, 4, 5, 2), lane_mask=torch.ones(2, 4))
        with pytest.raises(TypeError, match=r"`centerlines` must be a torch\.Tensor"):
            filter_relevant_lanes(np.zeros((2, 4, 5, 2)))  # type: ignore[arg-type]

    def test_label_and_snap_shapes(self) -> None:
        rel = filter_relevant_lanes(torch.zeros(2, 4, 5, 2))
        with pytest.raises(
            ValueError,
            match=r"`gt_traj` must have shape \(B, T, 2\) = \(2, T, 2\), got \(3, 6, 2\)",
        ):
            label_target_lane(rel, torch.zeros(3, 6, 2))
        with pytest.raises(ValueError, match="`gt_mask`"):
            label_target_lane(rel, torch.zeros(2, 6, 2), gt_mask=torch.ones(2, 5, dtype=torch.bool))
        with pytest.raises(ValueError, match="`horizon`"):
            label_target_lane(rel, torch.zeros(2, 6, 2), horizon=0)
        with pytest.raises(ValueError, match="`terminal`"):
            label_target_lane(rel, torch.zeros(2, 6, 2), terminal=0)
        with pytest.raises(
            ValueError, match=r"`centerline` must have shape \(B, P, 2\) = \(2, P, 2\)"
        ):
            snap_to_centerline(torch.zeros(2, 6, 2), torch.zeros(1, 5, 2), 1.0)
        with pytest.raises(ValueError, match="`mode`"):
            snap_to_centerline(torch.zeros(2, 6, 2), torch.zeros(2, 5, 2), 1.0, mode="nearest")
        with pytest.raises(TypeError, match="`target_lane` must be an integer tensor"):
            stps_targets(rel, torch.zeros(2), torch.zeros(2, 6, 2), 1.0)
        with pytest.raises(ValueError, match="`features`"):
            gather_lane_features(torch.zeros(3, 4, 8), rel)
        with pytest.raises(ValueError, match="`counts`"):
            inverse_frequency_weights(torch.ones(2, 3))


# --------------------------------------------------------------------------- compile


@pytest.mark.slow
def test_compile_fullgraph_matches_eager() -> None:
    torch._dynamo.reset()
    lanes = straight([0.0, 3.5, -3.5, 7.0]).float().expand(4, -1, -1, -1).contiguous()
    ego = torch.tensor([[0.0, 0.2], [1.0, 1.9], [0.0, -2.0], [3.0, 0.0]])
    gt = torch.stack([torch.linspace(1, 20, 6), torch.linspace(0, 3, 6)], -1).expand(4, -1, -1)

    def pipeline(c: torch.Tensor, e: torch.Tensor, g: torch.Tensor):  # type: ignore[no-untyped-def]
        rel = filter_relevant_lanes(c, e, max_heading_diff=1.0)
        lab = label_target_lane(rel, g, horizon=4)
        snap = snap_to_centerline(
            g, rel.points[:, 0], 1.0, point_mask=rel.point_mask[:, 0], mode="segment"
        )
        return rel.index, rel.distance, lab, snap.points

    eager = pipeline(lanes, ego, gt)
    compiled = torch.compile(pipeline, fullgraph=True, dynamic=False)(lanes, ego, gt)
    for a, b in zip(eager, compiled, strict=True):
        torch.testing.assert_close(a, b)


def test_targets_never_start_torch_compile(monkeypatch: pytest.MonkeyPatch) -> None:
    """Large CPU inputs run the eager code: no hidden ``torch.compile`` (issue 13)."""

    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError("torch.compile was called")

    monkeypatch.setattr(torch, "compile", refuse)
    g = torch.Generator().manual_seed(3)
    lines = torch.randn(4, 30, 10, 2, generator=g) * 8
    mask = torch.rand(4, 30, generator=g) > 0.2
    lanes = filter_relevant_lanes(lines, lane_mask=mask)
    gt = torch.cumsum(torch.rand(4, 6, 2, generator=g), 1)
    label = label_target_lane(lanes, gt)
    stps_targets(lanes, label, gt, 1.75)
    with pytest.raises(ValueError, match="lane_width"):
        filter_relevant_lanes(lines, lane_mask=mask, lane_width=-1.0)


# --------------------------------------------------------------------------- wrong units / shapes


@pytest.mark.parametrize("value", [45.0, 90, 3.2])
def test_max_heading_diff_in_degrees_raises(value: float) -> None:
    with pytest.raises(ValueError, match=r"`max_heading_diff` is an angle in radians in \[0, pi\]"):
        filter_relevant_lanes(straight([0.0, W]), max_heading_diff=value)
    out = filter_relevant_lanes(straight([0.0, W]), max_heading_diff=math.pi)  # the largest
    assert out.index.tolist() == [[0, 1, -1]]


def test_gather_lane_features_with_too_few_lanes_names_the_shapes() -> None:
    lanes = filter_relevant_lanes(straight([0.0, W, -W, 2 * W]))  # slots 0, 1, 2
    with pytest.raises(ValueError, match=r"selects lane 2 but `features` has L = 2 lanes.*"
                       r"got features \(1, 2, 8\) for lanes.index \(1, 3\)"):  # fmt: skip
        gather_lane_features(torch.randn(1, 2, 8), lanes)
    assert gather_lane_features(torch.randn(1, 4, 8), lanes).shape == (1, 3, 8)
