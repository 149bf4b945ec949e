"""Adapters: tensors built by hand in each stack's convention, with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from pgs_supervision import LaneSlot, filter_relevant_lanes, label_target_lane
from pgs_supervision.adapters import (
    BENCH2DRIVE_EGO_SIZE,
    NUSCENES_EGO_SIZE,
    VAD_BEV_WINDOW,
    VAD_PC_RANGE,
    PGSInputs,
    carla_map_centerlines,
    carla_to_library,
    carla_yaw_to_library,
    convert_lidar_outputs,
    denormalize_points,
    from_bench2drive,
    from_sparsedrive,
    from_vad,
    library_heading_to_lidar,
    library_to_carla,
    library_to_lidar,
    lidar_heading_to_library,
    lidar_to_library,
    mmdet3d_yaw_to_heading,
    normalize_points,
)

LOGIT_HI = 6.0  # sigmoid ~ 0.998
LOGIT_LO = -6.0
T = 6
P = 20
LANE_W = 3.5

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)


# --------------------------------------------------------------------------- frames


def test_lidar_to_library_known_point() -> None:
    # 2 m right, 10 m ahead in VAD's LiDAR frame = 10 m forward, 2 m right (y = -2).
    out = lidar_to_library(torch.tensor([[2.0, 10.0], [-3.5, 0.0]]))
    torch.testing.assert_close(out, torch.tensor([[10.0, -2.0], [0.0, 3.5]]))


@given(st.lists(st.tuples(finite, finite), min_size=1, max_size=8))
def test_frame_round_trip(points: list[tuple[float, float]]) -> None:
    xy = torch.tensor(points, dtype=torch.float64)
    torch.testing.assert_close(library_to_lidar(lidar_to_library(xy)), xy)
    torch.testing.assert_close(lidar_to_library(library_to_lidar(xy)), xy)
    # A rotation: norms are kept.
    torch.testing.assert_close(lidar_to_library(xy).norm(dim=-1), xy.norm(dim=-1))


@given(st.lists(st.floats(-math.pi + 1e-6, math.pi), min_size=1, max_size=8))
def test_heading_round_trip(angles: list[float]) -> None:
    h = torch.tensor(angles, dtype=torch.float64)
    back = library_heading_to_lidar(lidar_heading_to_library(h))
    # Compare on the circle (pi and -pi are the same heading).
    torch.testing.assert_close(torch.cos(back - h), torch.ones_like(h))


def test_heading_known_values() -> None:
    # The ego's heading in the LiDAR frame (+pi/2, y forward) is 0 in the library frame;
    # LiDAR +x (right) is library -pi/2; LiDAR -x (left) is +pi/2.
    h = torch.tensor([math.pi / 2, 0.0, math.pi], dtype=torch.float64)
    expected = torch.tensor([0.0, -math.pi / 2, math.pi / 2], dtype=torch.float64)
    torch.testing.assert_close(lidar_heading_to_library(h), expected)


def test_heading_matches_point_conversion() -> None:
    # A unit vector at LiDAR heading h, converted as a point, has the library heading.
    h = torch.linspace(-3.0, 3.0, 13, dtype=torch.float64)
    v = lidar_to_library(torch.stack((torch.cos(h), torch.sin(h)), dim=-1))
    torch.testing.assert_close(torch.atan2(v[:, 1], v[:, 0]), lidar_heading_to_library(h))


def test_mmdet3d_yaw() -> None:
    # Converters store yaw = -heading - pi/2: an object facing LiDAR +y (forward) has
    # yaw -pi; facing +x (right) has yaw -pi/2.
    yaw = torch.tensor([-math.pi, -math.pi / 2], dtype=torch.float64)
    heading = mmdet3d_yaw_to_heading(yaw)
    torch.testing.assert_close(heading, torch.tensor([math.pi / 2, 0.0], dtype=torch.float64))


@given(st.lists(st.tuples(st.floats(0, 1), st.floats(0, 1)), min_size=1, max_size=8))
def test_pc_range_round_trip(points: list[tuple[float, float]]) -> None:
    uv = torch.tensor(points, dtype=torch.float64)
    torch.testing.assert_close(normalize_points(denormalize_points(uv)), uv)


def test_denormalize_known_values() -> None:
    uv = torch.tensor([[0.0, 0.0], [1.0, 1.0], [0.5, 0.5], [0.75, 0.25]])
    out = denormalize_points(uv, VAD_PC_RANGE)
    expected = torch.tensor([[-15.0, -30.0], [15.0, 30.0], [0.0, 0.0], [7.5, -15.0]])
    torch.testing.assert_close(out, expected)


def test_pc_range_errors() -> None:
    with pytest.raises(ValueError, match="pc_range"):
        denormalize_points(torch.zeros(2, 2), (0.0, 1.0))
    with pytest.raises(ValueError, match="x_max > x_min"):
        denormalize_points(torch.zeros(2, 2), (1.0, 0.0, 0.0, 0.0, 1.0, 1.0))
    with pytest.raises(ValueError, match=r"`points` must have shape \(\.\.\., 2\)"):
        denormalize_points(torch.zeros(2, 3))


def test_carla_to_library_known_points() -> None:
    # Ego at (10, 5) with CARLA yaw 90 deg faces world +y. CARLA is left-handed, so the
    # ego's left is world +x.
    ego = torch.tensor([[10.0, 5.0]])
    yaw = torch.tensor([90.0])
    pts = torch.tensor([[[10.0, 15.0], [20.0, 5.0], [10.0, 0.0]]])
    out = carla_to_library(pts, ego, yaw)
    expected = torch.tensor([[[10.0, 0.0], [0.0, 10.0], [-5.0, 0.0]]])
    torch.testing.assert_close(out, expected, atol=1e-5, rtol=0)
    # A car at CARLA yaw 180 deg faces world -x: the ego's right, heading -pi/2.
    rel = carla_yaw_to_library(torch.tensor([[180.0, 90.0]]), yaw)
    torch.testing.assert_close(rel, torch.tensor([[-math.pi / 2, 0.0]]))


def test_carla_yaw_zero_is_world_x() -> None:
    ego = torch.zeros(1, 2)
    pts = torch.tensor([[[1.0, 0.0], [0.0, 1.0]]])
    out = carla_to_library(pts, ego, torch.zeros(1))
    # CARLA +y is to the right of +x: library y = -1.
    torch.testing.assert_close(out, torch.tensor([[[1.0, 0.0], [0.0, -1.0]]]))


@given(
    st.lists(st.tuples(finite, finite), min_size=1, max_size=8),
    st.tuples(finite, finite),
    st.floats(-720.0, 720.0),
)
def test_library_to_carla_inverts_carla_to_library(
    points: list[tuple[float, float]], ego: tuple[float, float], yaw: float
) -> None:
    xy = torch.tensor([points], dtype=torch.float64)
    e = torch.tensor([ego], dtype=torch.float64)
    y = torch.tensor([yaw], dtype=torch.float64)
    torch.testing.assert_close(library_to_carla(carla_to_library(xy, e, y), e, y), xy)
    torch.testing.assert_close(carla_to_library(library_to_carla(xy, e, y), e, y), xy)


# --------------------------------------------------------------------------- CARLA maps


def test_carla_map_centerlines_left_handed_road() -> None:
    # Three lanes along world +y, the ego facing +y (yaw 90) on the middle one. CARLA is
    # left-handed: world +x is the ego's LEFT.
    lanes = [np.array([[x, -80.0], [x, 80.0]]) for x in (0.0, 3.5, -3.5)]
    out = carla_map_centerlines(lanes, torch.zeros(1, 2), torch.tensor([90.0]))
    assert out.centerlines.shape == (1, 3, 20, 2) and out.lane_mask.all()
    assert out.source.tolist() == [[0, 1, 2]]
    xs = torch.linspace(-30.0, 30.0, 20)
    for k, y in enumerate((0.0, 3.5, -3.5)):
        expected = torch.stack([xs, torch.full_like(xs, y)], -1)
        torch.testing.assert_close(out.centerlines[0, k], expected, atol=1e-5, rtol=0)
    rel = filter_relevant_lanes(out.centerlines, lane_mask=out.lane_mask)
    assert rel.index.tolist() == [[0, 1, 2]]


def test_carla_map_centerlines_pieces_and_padding() -> None:
    # A U-turn that leaves the window ahead and comes back beside the ego: two lanes;
    # a lane far away: none; a zero-length polyline: none; padding has source -1.
    u = np.array([[0.0, -10.0], [0.0, 100.0], [6.0, 100.0], [6.0, -10.0]])
    far = np.array([[500.0, 0.0], [600.0, 0.0]])
    dot = np.array([[1.0, 1.0], [1.0, 1.0]])
    ego = torch.tensor([[0.0, 0.0], [550.0, 0.0]])
    out = carla_map_centerlines([u, far, dot], ego, torch.tensor([90.0, 0.0]), num_points=5)
    assert out.centerlines.shape == (2, 2, 5, 2)
    assert out.source.tolist() == [[0, 0], [1, -1]]
    assert out.lane_mask.tolist() == [[True, True], [True, False]]
    torch.testing.assert_close(
        out.centerlines[0, 0, [0, -1]], torch.tensor([[-10.0, 0.0], [30.0, 0.0]])
    )
    torch.testing.assert_close(
        out.centerlines[0, 1, [0, -1]], torch.tensor([[30.0, 6.0], [-10.0, 6.0]])
    )
    assert (out.centerlines[1, 1] == 0).all()
    empty = carla_map_centerlines([], ego, torch.zeros(2))
    assert empty.centerlines.shape == (2, 1, 20, 2) and not empty.lane_mask.any()


def test_carla_map_centerlines_max_lanes_keeps_the_nearest() -> None:
    lanes = [np.array([[-50.0, y], [50.0, y]]) for y in (12.0, -3.0, 7.0, 0.5)]
    out = carla_map_centerlines(lanes, torch.zeros(1, 2), torch.zeros(1), max_lanes=2)
    assert out.source.tolist() == [[1, 3]]  # nearest two, in input order
    wide = carla_map_centerlines(lanes, torch.zeros(1, 2), torch.zeros(1), max_lanes=6)
    assert wide.source.tolist() == [[0, 1, 2, 3, -1, -1]]


def test_carla_map_centerlines_crop_matches_shapely() -> None:
    # Wavy, self-avoiding polylines through and around the window: every output lane lies
    # on shapely's intersection of the converted polyline with the window, starts and
    # ends at one of its parts' ends, and there are as many lanes as parts.
    shapely = pytest.importorskip("shapely")
    rng = np.random.default_rng(0)
    for _ in range(40):
        x = np.linspace(-80, 80, int(rng.integers(3, 60)))
        line = np.stack([x, 12 * np.sin(x / rng.uniform(4, 20)) + rng.uniform(-20, 20)], -1)
        ego = torch.tensor(rng.normal(0, 5, (1, 2)))
        yaw = torch.tensor([rng.uniform(-180, 180)], dtype=torch.float64)
        out = carla_map_centerlines([line], ego, yaw, num_points=12, dtype=torch.float64)
        local = carla_to_library(torch.tensor(line)[None], ego, yaw)[0].numpy()
        x0, x1, y0, y1 = VAD_BEV_WINDOW
        inter = shapely.LineString(local).intersection(shapely.box(x0, y0, x1, y1))
        parts = [g for g in getattr(inter, "geoms", [inter]) if g.length > 0]
        merged = shapely.line_merge(shapely.MultiLineString(parts)) if parts else None
        parts = list(getattr(merged, "geoms", [merged])) if merged is not None else []
        got = [out.centerlines[0, k].numpy() for k in range(out.lane_mask.shape[1])
               if out.lane_mask[0, k]]  # fmt: skip
        assert len(got) == len(parts)
        ends = [np.asarray(p.coords)[[0, -1]] for p in parts]
        for pts in got:
            assert shapely.distance(inter, shapely.points(pts)).max() < 1e-9
            assert any(np.allclose(pts[[0, -1]], e, atol=1e-9) for e in ends)


def test_carla_map_centerlines_errors() -> None:
    ego, yaw = torch.zeros(1, 2), torch.zeros(1)
    line = [np.array([[0.0, 0.0], [1.0, 0.0]])]
    with pytest.raises(ValueError, match=r"`polylines\[0\]` must have shape \(N, 2\)"):
        carla_map_centerlines([np.zeros((3, 3))], ego, yaw)
    with pytest.raises(ValueError, match="non-finite"):
        carla_map_centerlines([np.array([[0.0, 0.0], [np.nan, 1.0]])], ego, yaw)
    with pytest.raises(ValueError, match="num_points"):
        carla_map_centerlines(line, ego, yaw, num_points=1)
    with pytest.raises(ValueError, match="max_lanes"):
        carla_map_centerlines(line, ego, yaw, max_lanes=0)
    with pytest.raises(ValueError, match="contain the ego"):
        carla_map_centerlines(line, ego, yaw, window=(5.0, 30.0, -15.0, 15.0))
    with pytest.raises(ValueError, match=r"`ego_yaw_deg` must have shape \(B,\)"):
        carla_map_centerlines(line, ego, torch.zeros(2, 1))


# --------------------------------------------------------------------------- VAD scene


def _road_lib() -> torch.Tensor:
    """Three straight lanes in the library frame: current y=0, left y=+W, right y=-W."""
    x = torch.linspace(-10.0, 28.0, P)
    lanes = [torch.stack((x, torch.full_like(x, y)), dim=-1) for y in (0.0, LANE_W, -LANE_W)]
    return torch.stack(lanes)  # (3, P, 2)


def _vad_scene(lateral_step: float, *, batch_layers: bool = False) -> tuple[dict, dict]:
    """The three-lane road in VAD's conventions, built by hand (no library function).

    Map vectors (V = 6): 0 a divider, 1 the right lane, 2 the current lane, 3 a centerline
    with a low score, 4 the left lane, 5 a divider. LiDAR frame: x right, y forward; the
    left lane is at x = -W.
    """
    y = torch.linspace(-10.0, 28.0, P)

    def vec(x_lidar: float) -> torch.Tensor:
        pts = torch.stack((torch.full_like(y, x_lidar), y), dim=-1)
        u = (pts[:, 0] + 15.0) / 30.0
        v = (pts[:, 1] + 30.0) / 60.0
        return torch.stack((u, v), dim=-1)

    xs = [1.75, LANE_W, 0.0, 7.0, -LANE_W, -1.75]
    map_pts = torch.stack([vec(x) for x in xs])[None]  # (1, 6, P, 2)
    map_cls = torch.full((1, 6, 3), LOGIT_LO)  # 3 classes, centerline = 2 here
    map_cls[0, 0, 0] = LOGIT_HI
    map_cls[0, 5, 0] = LOGIT_HI
    for v in (1, 2, 4):
        map_cls[0, v, 2] = LOGIT_HI
    map_cls[0, 3, 2] = -1.0  # sigmoid 0.27 < 0.5

    # Ego: M = 3 modes (right, left, straight), per-step offsets in LiDAR.
    ego = torch.zeros(1, 3, T, 2)
    ego[0, 0, :, 0], ego[0, 0, :, 1] = 0.5, 2.0
    ego[0, 1, :, 0], ego[0, 1, :, 1] = -0.5, 2.0
    ego[0, 2, :, 1] = 2.0
    cmd = torch.tensor([[[[0.0, 0.0, 1.0]]]])  # (B, 1, 1, M) as VAD's pipeline gives it
    gt = torch.zeros(1, 1, T, 2)  # (B, 1, T, 2)
    gt[0, 0, :, 0] = lateral_step  # LiDAR x: + right, - left
    gt[0, 0, :, 1] = 2.0
    gt_mask = torch.ones(1, 1, 1, T)

    # Agents (A = 4, K = 2, C = 10 nuScenes classes).
    boxes = torch.zeros(1, 4, 10)
    cls = torch.full((1, 4, 10), LOGIT_LO)
    # Agent 0: a car 3.5 m right, 10 m ahead, facing forward (yaw = -pi), 4.5 x 1.8 m.
    boxes[0, 0, :2] = torch.tensor([LANE_W, 10.0])
    boxes[0, 0, 2], boxes[0, 0, 3] = math.log(1.8), math.log(4.5)
    boxes[0, 0, 6], boxes[0, 0, 7] = math.sin(-math.pi), math.cos(-math.pi)
    cls[0, 0, 0] = LOGIT_HI
    # Agent 1: a pedestrian 5 m left, 4 m ahead, facing right (yaw = -pi/2).
    boxes[0, 1, :2] = torch.tensor([-5.0, 4.0])
    boxes[0, 1, 2], boxes[0, 1, 3] = math.log(0.6), math.log(0.7)
    boxes[0, 1, 6], boxes[0, 1, 7] = -1.0, 0.0
    cls[0, 1, 8] = LOGIT_HI
    # Agent 2: a barrier (class 5): not an agent.
    boxes[0, 2, :2] = torch.tensor([0.0, 20.0])
    cls[0, 2, 5] = LOGIT_HI
    # Agent 3: a car with a low score.
    boxes[0, 3, :2] = torch.tensor([0.0, 5.0])
    cls[0, 3, 0] = -2.0
    traj = torch.zeros(1, 4, 2, T, 2)
    traj[0, 0, 0, :, 1] = 1.0  # mode 0: 1 m/step forward (LiDAR +y)
    traj[0, 0, 1, :, 0] = 0.5  # mode 1: drifting right
    traj[0, 1, :, :, 0] = 0.8  # walking right
    traj_cls = torch.tensor([[[2.0, -2.0], [0.0, 1.0], [0.0, 0.0], [0.0, 0.0]]])

    outs = {
        "ego_fut_preds": ego,
        "map_all_pts_preds": map_pts,
        "map_all_cls_scores": map_cls,
        "all_bbox_preds": boxes,
        "all_cls_scores": cls,
        "all_traj_preds": traj.reshape(1, 4, 2, T * 2),
        "all_traj_cls_scores": traj_cls,
    }
    if batch_layers:  # decoder layers stacked first, as VADHead.forward returns them
        layered = {}
        for k, v in outs.items():
            if k == "ego_fut_preds":
                layered[k] = v
            else:
                layered[k] = torch.stack((torch.full_like(v, 123.0), v))
        outs = layered
    gt_fields = {"ego_fut_trajs": gt, "ego_fut_masks": gt_mask, "ego_fut_cmd": cmd}
    return outs, gt_fields


def _library_scene(lateral_step: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The same road built directly in the library frame, same vector order."""
    road = _road_lib()
    x = road[0, :, 0]
    divider_r = torch.stack((x, torch.full_like(x, -1.75)), dim=-1)
    divider_l = torch.stack((x, torch.full_like(x, 1.75)), dim=-1)
    far = torch.stack((x, torch.full_like(x, -7.0)), dim=-1)
    centerlines = torch.stack((divider_r, road[2], road[0], far, road[1], divider_l))[None]
    lane_mask = torch.tensor([[False, True, True, False, True, False]])
    t = torch.arange(1, T + 1, dtype=torch.float32)
    gt = torch.stack((2.0 * t, -lateral_step * t), dim=-1)[None]
    return centerlines, lane_mask, gt


@pytest.mark.parametrize(
    ("lateral_step", "label"),
    [(0.0, LaneSlot.CURRENT), (-0.6, LaneSlot.LEFT), (0.6, LaneSlot.RIGHT)],
)
def test_vad_road_same_slots_and_label_as_library_frame(
    lateral_step: float, label: LaneSlot
) -> None:
    outs, gt = _vad_scene(lateral_step)
    inp = from_vad(outs, **gt, centerline_class=2)
    lanes_vad = filter_relevant_lanes(
        inp.centerlines, lane_width=LANE_W, lane_mask=inp.lane_mask, point_mask=inp.point_mask
    )
    labels_vad = label_target_lane(lanes_vad, inp.gt_traj, gt_mask=inp.gt_mask)

    centerlines, lane_mask, gt_lib = _library_scene(lateral_step)
    lanes_lib = filter_relevant_lanes(centerlines, lane_width=LANE_W, lane_mask=lane_mask)
    labels_lib = label_target_lane(lanes_lib, gt_lib)

    # Known answer: CURRENT = vector 2, LEFT = vector 4, RIGHT = vector 1.
    assert lanes_vad.index.tolist() == [[2, 4, 1]]
    assert lanes_lib.index.tolist() == [[2, 4, 1]]
    assert labels_vad.tolist() == [int(label)] == labels_lib.tolist()
    torch.testing.assert_close(inp.centerlines[inp.lane_mask], centerlines[lane_mask])
    torch.testing.assert_close(inp.gt_traj, gt_lib)
    torch.testing.assert_close(lanes_vad.points, lanes_lib.points)


def test_vad_ego_plan_and_command() -> None:
    outs, gt = _vad_scene(0.0)
    outs["ego_fut_preds"] = outs["ego_fut_preds"].clone().requires_grad_(True)
    inp = from_vad(outs, **gt, centerline_class=2)
    t = torch.arange(1, T + 1, dtype=torch.float32)
    # Command "straight" (index 2): 2 m/step forward, no lateral motion.
    assert inp.command.tolist() == [2]
    torch.testing.assert_close(inp.ego_traj[0], torch.stack((2 * t, 0 * t), dim=-1))
    # Mode 0 ("turn right" in VAD): drifts to LiDAR +x = library -y.
    torch.testing.assert_close(inp.ego_traj_modes[0, 0], torch.stack((2 * t, -0.5 * t), dim=-1))
    assert inp.gt_mask is not None and inp.gt_mask.dtype == torch.bool and inp.gt_mask.all()
    # The plan keeps its gradient, only through the commanded mode.
    inp.ego_traj.sum().backward()
    grad = outs["ego_fut_preds"].grad
    assert grad is not None
    assert grad[0, 2].abs().sum() > 0
    assert grad[0, :2].abs().sum() == 0
    assert inp.ego_size == NUSCENES_EGO_SIZE


def test_vad_agents_cumulative_positions_sizes_headings() -> None:
    outs, gt = _vad_scene(0.0)
    inp = from_vad(outs, **gt, centerline_class=2)
    t = torch.arange(1, T + 1, dtype=torch.float32)
    # Agent 0: car at LiDAR (3.5, 10) -> library (10, -3.5), facing forward (heading 0).
    assert inp.agent_mask.tolist() == [[True, True, False, False]]
    torch.testing.assert_close(inp.agent_start_xy[0, 0], torch.tensor([10.0, -LANE_W]))
    torch.testing.assert_close(inp.agent_start_heading[0, :2], torch.tensor([0.0, -math.pi / 2]))
    torch.testing.assert_close(inp.agent_size[0, 0], torch.tensor([4.5, 1.8]))
    torch.testing.assert_close(inp.agent_size[0, 1], torch.tensor([0.7, 0.6]))
    # Offsets are cumulative: 1 m/step forward gives 11, 12, ... (not 11, 11, ...).
    torch.testing.assert_close(
        inp.agent_traj[0, 0, 0], torch.stack((10 + t, torch.full_like(t, -LANE_W)), dim=-1)
    )
    torch.testing.assert_close(
        inp.agent_traj[0, 0, 1], torch.stack((torch.full_like(t, 10.0), -LANE_W - 0.5 * t), -1)
    )
    torch.testing.assert_close(inp.agent_scores[0, 0], torch.sigmoid(torch.tensor([2.0, -2.0])))
    # Excluded agents are zeros, never NaN.
    assert inp.agent_traj[0, 2:].abs().sum() == 0
    assert inp.agent_size[0, 2:].abs().sum() == 0


def test_vad_decoder_layers_first_equals_last_layer() -> None:
    outs, gt = _vad_scene(-0.6)
    layered, _ = _vad_scene(-0.6, batch_layers=True)
    a = from_vad(outs, **gt, centerline_class=2)
    b = from_vad(layered, **gt, centerline_class=2)
    for name, x, y in zip(PGSInputs._fields, a, b, strict=True):
        if isinstance(x, torch.Tensor):
            torch.testing.assert_close(x, y, msg=name)


def test_vad_agent_classes_and_thresholds() -> None:
    outs, gt = _vad_scene(0.0)
    all_classes = from_vad(outs, **gt, centerline_class=2, agent_classes=None)
    assert all_classes.agent_mask.tolist() == [[True, True, True, False]]
    low = from_vad(outs, **gt, centerline_class=2, agent_classes=None, agent_score_thresh=0.1)
    assert low.agent_mask.tolist() == [[True, True, True, True]]
    cars = from_vad(outs, **gt, centerline_class=2, agent_classes=[0])
    assert cars.agent_mask.tolist() == [[True, False, False, False]]
    loose = from_vad(outs, **gt, centerline_class=2, map_score_thresh=0.2)
    assert loose.lane_mask.tolist() == [[False, True, True, True, True, False]]
    with pytest.raises(ValueError, match="agent_classes"):
        from_vad(outs, **gt, centerline_class=2, agent_classes=[10])
    with pytest.raises(ValueError, match="centerline_class"):
        from_vad(outs, **gt, centerline_class=3)
    with pytest.raises(ValueError, match="ego_fut_cmd"):
        from_vad(outs, gt["ego_fut_trajs"], centerline_class=2)


def test_topk_fixed_size_selection() -> None:
    outs, gt = _vad_scene(0.0)
    outs["map_all_cls_scores"][0, 1, 2] = 3.0  # right lane scores lower than the others
    inp = from_vad(outs, **gt, centerline_class=2, max_lanes=2, max_agents=3)
    assert inp.centerlines.shape == (1, 2, P, 2)
    assert inp.lane_mask.tolist() == [[True, True]]
    assert sorted(inp.lane_index[0].tolist()) == [2, 4]
    # Three agent slots, two valid: the tail is padding with a False mask.
    assert inp.agent_traj.shape == (1, 3, 2, T, 2)
    assert inp.agent_mask.sum().item() == 2
    assert set(inp.agent_index[0][inp.agent_mask[0]].tolist()) == {0, 1}
    # More slots than vectors: everything is kept in order.
    wide = from_vad(outs, **gt, centerline_class=2, max_lanes=50)
    assert wide.lane_index.tolist() == [list(range(6))]


def test_perception_outputs_are_detached() -> None:
    outs, gt = _vad_scene(0.0)
    for k in outs:
        outs[k] = outs[k].clone().requires_grad_(True)
    inp = from_vad(outs, **gt, centerline_class=2)
    for name in (
        "centerlines",
        "lane_scores",
        "agent_traj",
        "agent_size",
        "agent_scores",
        "agent_start_xy",
        "agent_start_heading",
    ):
        assert not getattr(inp, name).requires_grad, name
    assert inp.ego_traj.requires_grad


def test_non_finite_perception_is_invalid_and_zero() -> None:
    outs, gt = _vad_scene(0.0)
    outs["all_bbox_preds"][0, 0, 0] = float("nan")
    outs["map_all_pts_preds"][0, 2, 15, 0] = float("inf")  # a far point
    inp = from_vad(outs, **gt, centerline_class=2)
    assert inp.agent_mask.tolist() == [[False, True, False, False]]
    assert not inp.point_mask[0, 2, 15]
    assert inp.point_mask[0, 2].sum() == P - 1
    for x in inp:
        if isinstance(x, torch.Tensor) and x.is_floating_point():
            assert torch.isfinite(x).all()
    lanes = filter_relevant_lanes(
        inp.centerlines, lane_width=LANE_W, lane_mask=inp.lane_mask, point_mask=inp.point_mask
    )
    assert lanes.index.tolist() == [[2, 4, 1]]


def test_gt_optional_at_inference() -> None:
    outs, gt = _vad_scene(0.0)
    inp = from_vad(outs, ego_fut_cmd=gt["ego_fut_cmd"], centerline_class=2)
    assert inp.gt_traj is None and inp.gt_mask is None


def test_masked_gt_steps() -> None:
    outs, gt = _vad_scene(0.0)
    gt["ego_fut_masks"] = torch.tensor([[[[1.0, 1.0, 1.0, 1.0, 0.0, 0.0]]]])
    inp = from_vad(outs, **gt, centerline_class=2)
    assert inp.gt_mask is not None
    assert inp.gt_mask.tolist() == [[True, True, True, True, False, False]]


# --------------------------------------------------------------------------- Bench2Drive


def test_bench2drive_defaults() -> None:
    outs, gt = _vad_scene(-0.6)
    # Six map classes with centerlines at index 3 ('Center'), six commands.
    map_cls = torch.full((1, 6, 6), LOGIT_LO)
    map_cls[..., 3] = outs["map_all_cls_scores"][..., 2]
    outs["map_all_cls_scores"] = map_cls
    ego = torch.zeros(1, 6, T, 2)
    ego[0, 3, :, 1] = 2.0  # LANEFOLLOW (RoadOption 4 -> index 3)
    ego[0, 4, :, 0], ego[0, 4, :, 1] = -0.6, 2.0  # CHANGELANELEFT (5 -> 4)
    outs["ego_fut_preds"] = ego
    # Bench2Drive classes: pedestrian is index 7; make agent 1 a pedestrian.
    cls = torch.full((1, 4, 9), LOGIT_LO)
    cls[0, 0, 0] = LOGIT_HI  # car
    cls[0, 1, 7] = LOGIT_HI  # pedestrian
    cls[0, 2, 4] = LOGIT_HI  # traffic_sign: not an agent
    outs["all_cls_scores"] = cls
    gt["ego_fut_cmd"] = torch.tensor([[0.0, 0.0, 0.0, 0.0, 1.0, 0.0]])
    inp = from_bench2drive(outs, **gt)
    assert inp.command.tolist() == [4]
    t = torch.arange(1, T + 1, dtype=torch.float32)
    torch.testing.assert_close(inp.ego_traj[0], torch.stack((2 * t, 0.6 * t), dim=-1))
    assert inp.agent_mask.tolist() == [[True, True, False, False]]
    assert inp.ego_size == BENCH2DRIVE_EGO_SIZE
    lanes = filter_relevant_lanes(
        inp.centerlines, lane_width=LANE_W, lane_mask=inp.lane_mask, point_mask=inp.point_mask
    )
    assert lanes.index.tolist() == [[2, 4, 1]]
    assert label_target_lane(lanes, inp.gt_traj, gt_mask=inp.gt_mask).tolist() == [LaneSlot.LEFT]


# --------------------------------------------------------------------------- SparseDrive


def _sparsedrive_scene() -> tuple[dict, dict, dict, dict, dict]:
    y = torch.linspace(-10.0, 28.0, P)

    def vec(x: float) -> torch.Tensor:  # metres, LiDAR frame, flattened (P*2,)
        return torch.stack((torch.full_like(y, x), y), dim=-1).reshape(-1)

    map_pred = torch.stack([vec(x) for x in (1.75, LANE_W, 0.0, -LANE_W)])[None]
    map_cls = torch.full((1, 4, 4), LOGIT_LO)
    map_cls[0, 0, 1] = LOGIT_HI
    map_cls[0, 1:, 3] = LOGIT_HI  # centerline class 3 in this (hypothetical) head
    det_box = torch.zeros(1, 2, 11)
    det_box[0, 0, :2] = torch.tensor([LANE_W, 10.0])
    det_box[0, 0, 3], det_box[0, 0, 4] = math.log(4.5), math.log(1.8)  # length first
    det_box[0, 0, 6], det_box[0, 0, 7] = 1.0, 0.0  # plain heading +pi/2: forward
    det_box[0, 1, :2] = torch.tensor([-5.0, 0.0])
    det_cls = torch.full((1, 2, 10), LOGIT_LO)
    det_cls[0, 0, 0] = LOGIT_HI
    det_cls[0, 1, 5] = LOGIT_HI  # barrier
    mot_reg = torch.zeros(1, 2, 6, 12, 2)  # 12 motion steps, 6 ego steps
    mot_reg[0, 0, :, :, 1] = 1.0
    mot_cls = torch.zeros(1, 2, 6)
    m = 6
    plan_reg = torch.zeros(1, 1, 3 * m, T, 2)
    plan_cls = torch.zeros(1, 1, 3 * m)
    # Command 1 (left) group = modes 6..11; best mode 8 drifts left.
    plan_reg[0, 0, 8, :, 0], plan_reg[0, 0, 8, :, 1] = -0.5, 2.0
    plan_cls[0, 0, 8] = 3.0
    plan_cls[0, 0, 0] = 9.0  # a better score in another command's group: ignored
    det = {"classification": [det_cls], "prediction": [det_box]}
    mp = {"classification": [map_cls], "prediction": [map_pred]}
    mot = {"classification": [mot_cls], "prediction": [mot_reg]}
    plan = {"classification": [plan_cls], "prediction": [plan_reg]}
    gt = {
        "gt_ego_fut_trajs": plan_reg[0, :, 8],
        "gt_ego_fut_masks": torch.ones(1, T),
        "gt_ego_fut_cmd": torch.tensor([[0.0, 1.0, 0.0]]),
    }
    return det, mp, mot, plan, gt


def test_sparsedrive_conventions() -> None:
    det, mp, mot, plan, gt = _sparsedrive_scene()
    inp = from_sparsedrive(det, mp, mot, plan, **gt, centerline_class=3)
    t = torch.arange(1, T + 1, dtype=torch.float32)
    assert inp.command.tolist() == [2]  # mode 8 is the third of the left group
    torch.testing.assert_close(inp.ego_traj[0], torch.stack((2 * t, 0.5 * t), dim=-1))
    assert inp.ego_traj_modes.shape == (1, 6, T, 2)
    assert inp.agent_mask.tolist() == [[True, False]]
    torch.testing.assert_close(inp.agent_size[0, 0], torch.tensor([4.5, 1.8]))
    torch.testing.assert_close(inp.agent_start_heading[0, 0], torch.tensor(0.0))
    assert inp.agent_traj.shape == (1, 2, 6, T, 2)  # motion horizon cut to the ego's
    torch.testing.assert_close(inp.agent_traj[0, 0, 0, :, 0], 10.0 + t)
    lanes = filter_relevant_lanes(
        inp.centerlines, lane_width=LANE_W, lane_mask=inp.lane_mask, point_mask=inp.point_mask
    )
    assert lanes.index.tolist() == [[2, 3, 1]]
    assert label_target_lane(lanes, inp.gt_traj, gt_mask=inp.gt_mask).tolist() == [LaneSlot.LEFT]


# --------------------------------------------------------------------------- generic


def test_convert_shape_errors() -> None:
    kwargs = {
        "ego_offsets": torch.zeros(2, 3, T, 2),
        "command": torch.zeros(2, 3),
        "map_points": torch.zeros(2, 5, P, 2),
        "lane_scores": torch.zeros(2, 5),
        "agent_xy": torch.zeros(2, 4, 2),
        "agent_heading": torch.zeros(2, 4),
        "agent_size": torch.ones(2, 4, 2),
        "agent_class_scores": torch.zeros(2, 4, 10),
        "agent_offsets": torch.zeros(2, 4, 2, T, 2),
        "agent_mode_scores": torch.zeros(2, 4, 2),
    }
    out = convert_lidar_outputs(**kwargs)
    assert out.agent_mask.shape == (2, 4) and not out.agent_mask.any()
    bad = dict(kwargs, agent_offsets=torch.zeros(2, 4, 2, T + 1, 2))
    with pytest.raises(ValueError, match=r"`agent_offsets` must have shape \(B, A, K, T, 2\)"):
        convert_lidar_outputs(**bad)
    bad = dict(kwargs, command=torch.zeros(3, 3))
    with pytest.raises(ValueError, match="`command`"):
        convert_lidar_outputs(**bad)


def test_empty_sets() -> None:
    out = convert_lidar_outputs(
        ego_offsets=torch.zeros(2, 3, T, 2),
        command=torch.zeros(2, 3),
        map_points=torch.zeros(2, 0, P, 2),
        lane_scores=torch.zeros(2, 0),
        agent_xy=torch.zeros(2, 0, 2),
        agent_heading=torch.zeros(2, 0),
        agent_size=torch.ones(2, 0, 2),
        agent_class_scores=torch.zeros(2, 0, 10),
        agent_offsets=torch.zeros(2, 0, 2, T, 2),
        agent_mode_scores=torch.zeros(2, 0, 2),
        max_lanes=4,
    )
    assert out.centerlines.shape == (2, 0, P, 2)
    assert out.agent_traj.shape == (2, 0, 2, T, 2)
    lanes = filter_relevant_lanes(out.centerlines, lane_mask=out.lane_mask)
    assert not lanes.valid.any()


@pytest.mark.slow
def test_from_vad_compiles_fullgraph() -> None:
    outs, gt = _vad_scene(-0.6)

    def f(o: dict, g: dict) -> tuple[torch.Tensor, ...]:
        r = from_vad(o, **g, centerline_class=2, max_lanes=4, max_agents=3)
        return r.centerlines, r.lane_mask, r.agent_traj, r.agent_mask, r.ego_traj

    compiled = torch.compile(f, fullgraph=True, backend="eager")
    for a, b in zip(compiled(outs, gt), f(outs, gt), strict=True):
        torch.testing.assert_close(a, b)


def test_end_to_end_pgs_loss_on_adapter_outputs() -> None:
    from pgs_supervision.losses import PGSLoss

    outs, gt = _vad_scene(-0.6)
    # A car 8 m ahead in the ego lane, standing still: the straight plan runs into it.
    outs["all_bbox_preds"][0, 3, :2] = torch.tensor([0.0, 8.0])
    outs["all_bbox_preds"][0, 3, 2], outs["all_bbox_preds"][0, 3, 3] = math.log(1.8), math.log(4.5)
    outs["all_bbox_preds"][0, 3, 6], outs["all_bbox_preds"][0, 3, 7] = 0.0, -1.0
    outs["all_cls_scores"][0, 3, 0] = LOGIT_HI
    ego = outs["ego_fut_preds"].clone().requires_grad_(True)
    outs["ego_fut_preds"] = ego
    for k in ("all_bbox_preds", "all_traj_preds", "map_all_pts_preds"):
        outs[k] = outs[k].clone().requires_grad_(True)
    inp = from_vad(outs, **gt, centerline_class=2)
    lanes = filter_relevant_lanes(
        inp.centerlines, lane_width=LANE_W, lane_mask=inp.lane_mask, point_mask=inp.point_mask
    )
    loss = PGSLoss(ego_size=inp.ego_size)
    out = loss(
        torch.zeros(1, 3, requires_grad=True),
        inp.ego_traj,
        lanes,
        inp.gt_traj,
        gt_mask=inp.gt_mask,
        agent_traj=inp.agent_traj,
        agent_size=inp.agent_size,
        agent_mask=inp.agent_mask,
        agent_scores=inp.agent_scores,
        agent_score_type=inp.agent_score_type,  # unpacked by hand: say what they are
        agent_start_xy=inp.agent_start_xy,
        agent_start_heading=inp.agent_start_heading,
    )
    assert out.target_lane.tolist() == [LaneSlot.LEFT]
    assert out.collisions[0, 3].any()  # the parked car ahead
    assert not out.collisions[0, :3].any()
    assert torch.isfinite(out.total) and out.ntps > 0
    out.total.backward()
    assert ego.grad is not None and ego.grad.abs().sum() > 0
    for k in ("all_bbox_preds", "all_traj_preds", "map_all_pts_preds"):
        assert outs[k].grad is None, k


def test_device_matches_cpu_without_sync(device: torch.device) -> None:
    outs, gt = _vad_scene(-0.6)
    ref = from_vad(outs, **gt, centerline_class=2, max_lanes=4, max_agents=3)
    outs_d = {k: v.to(device) for k, v in outs.items()}
    gt_d = {k: v.to(device) for k, v in gt.items()}
    if device.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.set_sync_debug_mode("error")
    try:
        got = from_vad(outs_d, **gt_d, centerline_class=2, max_lanes=4, max_agents=3)
    finally:
        if device.type == "cuda":
            torch.cuda.set_sync_debug_mode("default")
    for name, a, b in zip(PGSInputs._fields, got, ref, strict=True):
        if isinstance(a, torch.Tensor):
            assert a.device.type == device.type, name
            torch.testing.assert_close(a.cpu(), b, msg=name)


def test_topk_argument_checked() -> None:
    outs, gt = _vad_scene(0.0)
    with pytest.raises(ValueError, match="max_lanes"):
        from_vad(outs, **gt, centerline_class=2, max_lanes=-1)
    none = from_vad(outs, **gt, centerline_class=2, max_agents=0)
    assert none.agent_traj.shape == (1, 0, 2, T, 2)


# --------------------------------------------------------------------------- batches (issue 14)


def _negate_x(x: torch.Tensor, interleaved: bool = False) -> torch.Tensor:
    """Mirror LiDAR x (right) to -x on (..., 2) points or interleaved (..., N*2) vectors."""
    y = x.clone()
    if interleaved:
        y[..., 0::2] = -y[..., 0::2]
    else:
        y[..., 0] = -y[..., 0]
    return y


def _mirror_vad(outs: dict, gt: dict) -> tuple[dict, dict]:
    """The VAD scene mirrored left-right (LiDAR x -> -x), modes right/left swapped."""
    m = dict(outs)
    m["map_all_pts_preds"] = outs["map_all_pts_preds"].clone()
    m["map_all_pts_preds"][..., 0] = 1.0 - outs["map_all_pts_preds"][..., 0]  # symmetric range
    boxes = outs["all_bbox_preds"].clone()
    boxes[..., 0] = -boxes[..., 0]
    boxes[..., 6] = -boxes[..., 6]  # mmdet3d yaw -> -yaw
    boxes[..., 8] = -boxes[..., 8]
    m["all_bbox_preds"] = boxes
    m["all_traj_preds"] = _negate_x(outs["all_traj_preds"], interleaved=True)
    m["ego_fut_preds"] = _negate_x(outs["ego_fut_preds"])[:, [1, 0, 2]]
    g = {
        "ego_fut_trajs": _negate_x(gt["ego_fut_trajs"]),
        "ego_fut_masks": gt["ego_fut_masks"],
        "ego_fut_cmd": gt["ego_fut_cmd"][..., [1, 0, 2]],
    }
    return m, g


def _cat(a: object, b: object) -> object:
    """Concatenate two batches of nested dict/list/tensor outputs along the batch dim."""
    if isinstance(a, dict):
        return {k: _cat(a[k], b[k]) for k in a}  # type: ignore[index]
    if isinstance(a, list):
        return [_cat(x, y) for x, y in zip(a, b, strict=True)]  # type: ignore[call-overload]
    return torch.cat([a, b])  # type: ignore[list-item]


def _assert_sample_equal(batched: PGSInputs, i: int, single: PGSInputs) -> None:
    for name, got in batched._asdict().items():
        want = getattr(single, name)
        if isinstance(got, torch.Tensor):
            torch.testing.assert_close(got[i : i + 1], want, msg=name)
        else:
            assert got == want, name


def test_vad_batch_of_two_with_a_mirrored_sample() -> None:
    outs, gt = _vad_scene(-0.6)  # drifts left
    m_outs, m_gt = _mirror_vad(outs, gt)
    batch = from_vad(_cat(outs, m_outs), **_cat(gt, m_gt), centerline_class=2)  # type: ignore[arg-type]
    _assert_sample_equal(batch, 0, from_vad(outs, **gt, centerline_class=2))
    _assert_sample_equal(batch, 1, from_vad(m_outs, **m_gt, centerline_class=2))
    flip = torch.tensor([1.0, -1.0])
    torch.testing.assert_close(batch.ego_traj[1], batch.ego_traj[0] * flip)
    torch.testing.assert_close(batch.agent_traj[1], batch.agent_traj[0] * flip)
    torch.testing.assert_close(batch.agent_start_heading[1], -batch.agent_start_heading[0])
    lanes = filter_relevant_lanes(
        batch.centerlines, lane_width=LANE_W, lane_mask=batch.lane_mask, point_mask=batch.point_mask
    )
    labels = label_target_lane(lanes, batch.gt_traj, gt_mask=batch.gt_mask)
    assert labels.tolist() == [LaneSlot.LEFT, LaneSlot.RIGHT]


def _mirror_sparsedrive(
    det: dict, mp: dict, mot: dict, plan: dict, gt: dict
) -> tuple[dict, dict, dict, dict, dict]:
    box = det["prediction"][-1].clone()
    box[..., 0] = -box[..., 0]
    box[..., 7] = -box[..., 7]  # plain heading h -> pi - h: cos -> -cos
    box[..., 8] = -box[..., 8]
    batch, _, n = plan["classification"][-1].shape
    groups = [1, 0, 2]  # commands (right, left, straight): right <-> left
    reg = _negate_x(plan["prediction"][-1]).reshape(batch, 1, 3, n // 3, T, 2)[:, :, groups]
    cls = plan["classification"][-1].reshape(batch, 1, 3, n // 3)[:, :, groups]
    return (
        {"classification": det["classification"], "prediction": [box]},
        {"classification": mp["classification"],
         "prediction": [_negate_x(mp["prediction"][-1], interleaved=True)]},
        {"classification": mot["classification"], "prediction": [_negate_x(mot["prediction"][-1])]},
        {"classification": [cls.reshape(batch, 1, n)],
         "prediction": [reg.reshape(batch, 1, n, T, 2)]},
        {"gt_ego_fut_trajs": _negate_x(gt["gt_ego_fut_trajs"]),
         "gt_ego_fut_masks": gt["gt_ego_fut_masks"],
         "gt_ego_fut_cmd": gt["gt_ego_fut_cmd"][:, groups]},
    )  # fmt: skip


@pytest.mark.parametrize("stacked", [False, True], ids=["layer-lists", "stacked-layers"])
def test_sparsedrive_batch_of_two_with_a_mirrored_sample(stacked: bool) -> None:
    scene = _sparsedrive_scene()
    mirrored = _mirror_sparsedrive(*scene)
    both = [_cat(a, b) for a, b in zip(scene, mirrored, strict=True)]
    if stacked:  # decoder layers stacked in one tensor (n_layers, B, ...) instead of a list
        for head in both[:4]:
            for key, layers in head.items():  # type: ignore[union-attr]
                head[key] = torch.stack([torch.full_like(layers[0], 77.0), layers[0]])  # type: ignore[index]
    batch = from_sparsedrive(*both[:4], **both[4], centerline_class=3)  # type: ignore[arg-type]
    _assert_sample_equal(batch, 0, from_sparsedrive(*scene[:4], **scene[4], centerline_class=3))
    _assert_sample_equal(
        batch, 1, from_sparsedrive(*mirrored[:4], **mirrored[4], centerline_class=3)
    )
    assert batch.ego_traj_modes.shape == (2, 6, T, 2)  # all M = 6 modes of the group
    assert batch.command.tolist() == [2, 2]
    torch.testing.assert_close(batch.ego_traj[1], batch.ego_traj[0] * torch.tensor([1.0, -1.0]))
    lanes = filter_relevant_lanes(
        batch.centerlines, lane_width=LANE_W, lane_mask=batch.lane_mask, point_mask=batch.point_mask
    )
    labels = label_target_lane(lanes, batch.gt_traj, gt_mask=batch.gt_mask)
    assert labels.tolist() == [LaneSlot.LEFT, LaneSlot.RIGHT]


def test_adapter_scores_are_probabilities_and_weight_modes_by_them() -> None:
    from pgs_supervision import ntps_loss

    outs, gt = _vad_scene(0.0)
    inp = from_vad(outs, **gt, centerline_class=2)
    assert inp.agent_score_type == "probabilities"
    assert inp.agents.score_type == "probabilities"
    probs = torch.sigmoid(outs["all_traj_cls_scores"])
    torch.testing.assert_close(inp.agent_scores, probs * inp.agent_mask[..., None])
    ego = torch.tensor([12.0, -3.5]).expand(1, T, 2)  # stopped in the car's lane, ahead of it
    got = ntps_loss(ego, inp, agent_modes="weighted")
    # Reference: per-mode losses weighted by p_k / sum_k p_k, from explicit tensors.
    per_mode = torch.stack([
        ntps_loss(ego, inp.agent_traj[:, :, k], inp.agent_size, agent_mask=inp.agent_mask,
                  agent_start_xy=inp.agent_start_xy,
                  agent_start_heading=inp.agent_start_heading, ego_size=inp.ego_size,
                  reduction="none")
        for k in range(inp.agent_traj.shape[2])
    ])  # fmt: skip
    assert per_mode.sum() > 0  # the scene has collisions
    share = inp.agent_scores / inp.agent_scores.sum(-1, keepdim=True).clamp(min=1e-30)
    want = sum(
        ntps_loss(ego, inp.agent_traj[:, a : a + 1, k], inp.agent_size[:, a : a + 1],
                  agent_mask=inp.agent_mask[:, a : a + 1],
                  agent_start_xy=inp.agent_start_xy[:, a : a + 1],
                  agent_start_heading=inp.agent_start_heading[:, a : a + 1],
                  ego_size=inp.ego_size) * share[0, a, k]
        for a in range(inp.agent_traj.shape[1]) for k in range(inp.agent_traj.shape[2])
    )  # fmt: skip
    torch.testing.assert_close(got, want)


def test_pgs_loss_takes_adapter_inputs_and_their_ego_size() -> None:
    from pgs_supervision import PGSLoss, pgs_loss

    outs, gt = _vad_scene(-0.6)
    outs["all_bbox_preds"][0, 3, :2] = torch.tensor([0.0, 8.0])  # a parked car ahead
    outs["all_bbox_preds"][0, 3, 2:4] = torch.tensor([math.log(1.8), math.log(4.5)])
    outs["all_cls_scores"][0, 3, 0] = LOGIT_HI
    inp = from_vad(outs, **gt, centerline_class=2)
    lanes = filter_relevant_lanes(
        inp.centerlines, lane_width=LANE_W, lane_mask=inp.lane_mask, point_mask=inp.point_mask
    )
    logits = torch.zeros(1, 3)
    direct = PGSLoss()(logits, inp, lanes)
    explicit = pgs_loss(
        logits, inp.ego_traj, lanes, inp.gt_traj, gt_mask=inp.gt_mask, agent_traj=inp.agents,
        ego_size=NUSCENES_EGO_SIZE,
    )  # fmt: skip
    for a, b in zip(direct, explicit, strict=True):
        torch.testing.assert_close(a, b)
    assert direct.ntps > 0
    with pytest.raises(ValueError, match="disagrees with the inputs' ego_size"):
        PGSLoss(ego_size=BENCH2DRIVE_EGO_SIZE)(logits, inp, lanes)
    with pytest.raises(ValueError, match="do not also pass"):
        pgs_loss(logits, inp, lanes, inp.gt_traj)


def test_huge_log_size_gives_a_finite_loss() -> None:
    from pgs_supervision import PGSLoss

    outs, gt = _vad_scene(-0.6)
    outs["all_bbox_preds"][0, 0, 2:4] = 50.0  # an untrained head's log-size
    inp = from_vad(outs, **gt, centerline_class=2)
    assert torch.isfinite(inp.agent_size).all() and inp.agent_size.max() <= 50.001
    lanes = filter_relevant_lanes(
        inp.centerlines, lane_width=LANE_W, lane_mask=inp.lane_mask, point_mask=inp.point_mask
    )
    plan = inp.ego_traj.detach().clone().requires_grad_()
    out = PGSLoss()(torch.zeros(1, 3), inp._replace(ego_traj=plan), lanes)
    out.total.backward()
    assert torch.isfinite(out.total) and plan.grad is not None and torch.isfinite(plan.grad).all()
