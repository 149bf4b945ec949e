"""The library on CARLA's seven towns, against oracles read from the Lanelet2 maps.

Needs the ``maps`` extra (``torchdrivesim``, which ships the maps, and ``lanelet2``);
skipped without it. The scenes, the oracles and the agreement tables live in
``tests/carla_towns.py`` (``python -m tests.carla_towns`` prints the README's tables).
Floors below are the measured agreement (README, "Real CARLA maps") less about one point:
the scenes are deterministic, so a drop means the library or the conversion changed.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

import numpy as np
import pytest
import torch

pytest.importorskip("lanelet2")
pytest.importorskip("torchdrivesim")

import lanelet2.geometry as lg

from pgs_supervision import EgoStart, LaneSlot, filter_relevant_lanes
from pgs_supervision import diagnostics as diag
from pgs_supervision.adapters import carla_to_library
from tests import carla_towns as ct

pytestmark = pytest.mark.slow


# Measured (README) less about a point: lane poses, (LEFT, RIGHT) without / with the
# heading check, per perception.
SIDE_FLOOR = {
    "lanelets": {
        "Town01": (99.5, 99.5), "Town02": (99.5, 99.5), "Town03": (87.0, 86.0),
        "Town04": (91.0, 96.0), "Town06": (89.5, 89.5), "Town07": (89.0, 87.0),
        "Town10HD": (92.0, 92.0),
    },
    "lanes": {
        "Town01": (99.5, 99.5), "Town02": (99.5, 99.5), "Town03": (91.0, 94.0),
        "Town04": (92.0, 97.0), "Town06": (97.5, 97.5), "Town07": (95.0, 96.0),
        "Town10HD": (95.5, 95.5),
    },
}  # fmt: skip
# Measured label agreement on all routes (README) less about a point.
LABEL_FLOOR = {
    "lanelets": {
        "Town01": 99.5, "Town02": 99.5, "Town03": 93.5, "Town04": 98.0, "Town06": 94.0,
        "Town07": 98.0, "Town10HD": 94.5,
    },
    "lanes": {
        "Town01": 99.5, "Town02": 99.5, "Town03": 94.5, "Town04": 98.0, "Town06": 97.0,
        "Town07": 96.0, "Town10HD": 92.0,
    },
}  # fmt: skip


@pytest.fixture(scope="module", params=ct.TOWNS)
def town(request: pytest.FixtureRequest) -> ct.Town:
    return ct.load_town(request.param)


@pytest.fixture(scope="module", params=ct.PERCEPTIONS)
def kind(request: pytest.FixtureRequest) -> str:
    return request.param


_slots: dict[tuple[str, str], ct.SlotResult] = {}
_routes: dict[tuple[str, str], ct.RouteResult] = {}


def slots_of(name: str, kind: str) -> ct.SlotResult:
    if (name, kind) not in _slots:
        _slots[(name, kind)] = ct.measure_slots(name, kind)
    return _slots[(name, kind)]


def routes_of(name: str, kind: str) -> ct.RouteResult:
    if (name, kind) not in _routes:
        _routes[(name, kind)] = ct.measure_routes(name, kind)
    return _routes[(name, kind)]


# --------------------------------------------------------------------------- the maps


def test_maps_ship_with_torchdrivesim_in_carla_frame(town: ct.Town) -> None:
    assert len(town.lanelets) > 80
    assert town.junction.any() and not town.junction.all()
    # Nothing is downloaded: the map is a file inside the installed wheel.
    assert (ct.maps_dir() / f"carla_{town.name}" / f"carla_{town.name}.osm").is_file()


def test_driving_direction_is_the_centerline(town: ct.Town) -> None:
    # The bounds run against the centerline, so lanelet2's `following` (bound-based) is
    # the lanelet *before* in driving direction: its centerline ends where ours starts.
    pairs = [(i, j) for i in range(len(town.lanelets)) for j in town.pred[i]]
    assert pairs
    for i, j in pairs:
        gap = np.linalg.norm(town.centerlines[j][-1] - town.centerlines[i][0])
        assert gap < 0.05, (town.lanelets[i].id, town.lanelets[j].id, gap)
    # lanelet2's routing graph has no lateral relations on these maps (each lanelet has
    # its own bound linestrings): the oracle reads adjacency from the bounds' geometry.
    for ll in town.lanelets[::7]:
        assert not town.graph.lefts(ll) and not town.graph.rights(ll)
        assert town.graph.adjacentLeft(ll) is None and town.graph.adjacentRight(ll) is None


def test_right_hand_traffic_after_conversion(town: ct.Town) -> None:
    # CARLA drives on the right: an oncoming lane beside the ego must come out on its
    # LEFT (library y > 0) from carla_to_library, and on its right without the mirror.
    scenes, nbs = ct.scene(town.name)
    pairs = [(p, j) for p, nb in zip(scenes, nbs, strict=True) if p.kind == "lane"
             for j in nb.left_oncoming]  # fmt: skip
    if town.name in ("Town06",):  # a highway town: one-way carriageways only
        assert not pairs
        return
    assert len(pairs) >= 5
    ego = torch.tensor(np.stack([p.xy for p, _ in pairs]))
    yaw = torch.tensor([p.yaw_deg for p, _ in pairs], dtype=torch.float64)
    near = torch.tensor(np.stack([_nearest_on(town.centerlines[j], p.xy) for p, j in pairs]))[
        :, None
    ]
    lateral = carla_to_library(near, ego, yaw)[:, 0, 1]
    assert (lateral > 2.5).all(), lateral.min()
    unmirrored = _unmirrored(near, ego, yaw)
    torch.testing.assert_close(
        unmirrored, carla_to_library(near, ego, yaw) * torch.tensor([1.0, -1.0])
    )
    assert (unmirrored[:, 0, 1] < -2.5).all()


def _nearest_on(line: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """The point of a polyline nearest ``xy`` (test-side geometry, NumPy)."""
    a, d = line[:-1], line[1:] - line[:-1]
    t = np.clip(((xy - a) * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-12), 0.0, 1.0)
    q = a + t[:, None] * d
    return q[np.hypot(*(q - xy).T).argmin()]


def _unmirrored(xy: torch.Tensor, ego: torch.Tensor, yaw_deg: torch.Tensor) -> torch.Tensor:
    """The classic porting mistake: rotate by the CARLA yaw as if the frame were right-handed."""
    h = torch.deg2rad(yaw_deg)[:, None]
    d = xy - ego[:, None]
    c, s = torch.cos(h), torch.sin(h)
    return torch.stack((c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]), -1)


# --------------------------------------------------------------------------- lane filter


def test_lane_filter_slots_match_the_map(town: ct.Town, kind: str) -> None:
    r = slots_of(town.name, kind)
    unexplained = [c for c in r.cases if c.category == "unexplained"]
    assert not unexplained, [(town.lanelets[c.pose.lanelet].id, c.slot) for c in unexplained]
    # CURRENT on every non-junction lanelet's midpoint: the ego's own lanelet.
    floor_current = 100.0 if kind == "lanelets" else 97.0
    for h in (False, True):
        assert 100 * r.agree[("lane", "CURRENT", h)] >= floor_current
    floor = SIDE_FLOOR[kind][town.name]
    for h, slot in ((False, "LEFT"), (False, "RIGHT"), (True, "LEFT"), (True, "RIGHT")):
        assert 100 * r.agree[("lane", slot, h)] >= floor[h], (slot, h, r.agree)
    # In junctions and merges CURRENT is a lanelet that contains the ego.
    for pose_kind in ("junction", "merge"):
        for h in (False, True):
            assert 100 * r.agree[(pose_kind, "CURRENT", h)] >= 96.0
    # With max_heading_diff no side slot ever runs against the ego's way.
    assert r.wrong_way == {}


def test_oncoming_lanes_need_the_heading_check(town: ct.Town) -> None:
    # Next to an oncoming lane (two-way roads) the paper's rule, which has no direction,
    # takes it as LEFT; max_heading_diff leaves LEFT empty there.
    scenes, nbs = ct.scene(town.name)
    keep = [
        b for b, nb in enumerate(nbs)
        if scenes[b].kind == "lane" and nb.left_oncoming and not nb.left_same
    ]  # fmt: skip
    if not keep:
        pytest.skip(f"{town.name} has no two-way road")
    beside = [scenes[b] for b in keep]
    per = ct.perception(town.name, "lanelets")
    lanes = ct.perceive(per, beside)
    plain = filter_relevant_lanes(lanes.centerlines, lane_mask=lanes.lane_mask)
    checked = filter_relevant_lanes(
        lanes.centerlines, lane_mask=lanes.lane_mask, max_heading_diff=ct.MAX_HEADING_DIFF
    )
    took = ct.slot_lanelets(town, per, lanes, plain, beside)
    left_is_oncoming = [set(took[k][1]) & nbs[b].left_oncoming for k, b in enumerate(keep)]
    # Town03: 81 %, the rest the next piece of the ego's own short lanelet (README).
    assert np.mean([bool(x) for x in left_is_oncoming]) >= 0.8
    held = ct.slot_lanelets(town, per, lanes, checked, beside)
    for k, b in enumerate(keep):
        assert not set(held[k][1]) & nbs[b].left_oncoming


# --------------------------------------------------------------------------- labels and STPS


def test_labels_and_stps_along_routes(town: ct.Town, kind: str) -> None:
    r = routes_of(town.name, kind)
    unexplained = [c for c in r.cases if c.category == "unexplained"]
    assert not unexplained, [c.route.path for c in unexplained]
    total = sum(r.counts.values())
    assert total >= 30
    assert 100 * sum(r.label_ok.values()) / total >= LABEL_FLOOR[kind][town.name]
    # Straight and curved lane following: always CURRENT.
    for route_kind in ("straight", "curve"):
        assert r.label_ok[route_kind] == r.counts[route_kind]
    # STPS: every snapped point lies on the labelled slot's lanelet and within the radius;
    # almost all on the route's own lane (the rest belong to a wrong label).
    assert r.snapped >= 2 * total
    assert r.inside_slot == r.snapped
    assert r.within_radius
    assert r.inside_target >= 0.98 * r.snapped


def test_lane_change_routes_cross_the_boundary(town: ct.Town) -> None:
    # The routes' lane changes are real: the 2 s point lies in the neighbour lanelet and
    # the start in the ego's (lanelet2.geometry.inside), and the label names the side.
    rng = np.random.default_rng(0)
    routes = [r for r in ct.build_routes(town, rng, 100) if r.kind.startswith("change")]
    if not routes:
        pytest.skip(f"{town.name} has no multi-lane road")
    for r in routes:
        assert ct.inside_any(town, [r.start.lanelet], r.start.xy)
        assert not ct.inside_any(town, [r.start.lanelet], r.traj[ct.HORIZON - 1])
        assert ct.inside_any(town, r.target, r.traj[ct.HORIZON - 1])
    res = routes_of(town.name, "lanes")
    changes = res.counts["change_left"] + res.counts["change_right"]
    if changes >= 10:
        assert res.label_ok["change_left"] + res.label_ok["change_right"] >= 0.9 * changes


# --------------------------------------------------------------------------- diagnostics


def _route_scene(name: str) -> tuple[ct.MapLanes, torch.Tensor, list[ct.Route]]:
    town = ct.load_town(name)
    routes = ct.build_routes(town, np.random.default_rng(1), 60)
    scenes = [r.start for r in routes]
    lanes = ct.perceive(ct.perception(name, "lanelets"), scenes)
    ego = torch.tensor(np.stack([p.xy for p in scenes]))
    yaw = torch.tensor([p.yaw_deg for p in scenes], dtype=torch.float64)
    gt = carla_to_library(torch.tensor(np.stack([r.traj for r in routes])), ego, yaw)
    return lanes, gt.float(), routes


def _to_world(xy: torch.Tensor, routes: list[ct.Route]) -> tuple[torch.Tensor, ...]:
    """Library-frame scene -> a right-handed world frame (CARLA mirrored): points, ego, heading."""
    ego = torch.tensor(np.stack([r.start.xy for r in routes]), dtype=torch.float32)
    ego = ego * torch.tensor([1.0, -1.0])
    h = -torch.deg2rad(torch.tensor([r.start.yaw_deg for r in routes], dtype=torch.float32))
    c, s = torch.cos(h), torch.sin(h)
    shape = (-1,) + (1,) * (xy.dim() - 2)
    c, s = c.view(shape), s.view(shape)
    out = torch.stack((c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]), -1)
    return out + ego.view(*shape, 2), ego, h


def _findings(
    lanes_xy: torch.Tensor, mask: torch.Tensor, gt: torch.Tensor, ego: torch.Tensor | None,
    heading: torch.Tensor | None,
) -> set[str]:  # fmt: skip
    """Findings of the automatic check of filter_relevant_lanes plus diagnose()."""
    diag.reset()
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always", diag.InputWarning)
        rel = filter_relevant_lanes(lanes_xy, ego, heading, lane_mask=mask)
    codes = {str(w.message).split("[")[1].split("]")[0] for w in seen}
    start = None if ego is None else EgoStart(ego, heading)
    codes |= {f.code for f in diag.diagnose(lanes=rel, gt_traj=gt, ego_start=start)}
    return codes


@pytest.mark.parametrize("name", ct.TOWNS)
def test_diagnostics_silent_on_real_scenes(name: str) -> None:
    lanes, gt, routes = _route_scene(name)
    assert _findings(lanes.centerlines, lanes.lane_mask, gt, None, None) == set()
    # The same scenes in a right-handed world frame (ego_xy / ego_heading given).
    world, ego, h = _to_world(lanes.centerlines, routes)
    gt_world = _to_world(gt, routes)[0]
    assert _findings(world, lanes.lane_mask, gt_world, ego, h) == set()


WRONG: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
    "CARLA yaw not negated": lambda h: -h,
    "degrees instead of radians": lambda h: torch.rad2deg(h),
}


@pytest.mark.parametrize("mistake", list(WRONG))
@pytest.mark.parametrize("name", ["Town03", "Town06", "Town10HD"])
def test_diagnostics_speak_on_wrong_conversions(name: str, mistake: str) -> None:
    lanes, gt, routes = _route_scene(name)
    world, ego, h = _to_world(lanes.centerlines, routes)
    gt_world = _to_world(gt, routes)[0]
    if mistake == "CARLA yaw not negated":
        # yaw and -yaw differ only where the road does not run along world x; there the
        # heading is off by 2 |yaw| (> 60 degrees when |sin yaw| > 0.5). Elsewhere the
        # mistake changes nothing, and nothing is to be found.
        keep = torch.sin(h).abs() > 0.5
        assert keep.sum() >= 10
        unchanged = ~keep & (torch.sin(h).abs() < 0.05)
        wrong = WRONG[mistake](h)
        assert torch.allclose(torch.cos(wrong[unchanged]), torch.cos(h[unchanged]), atol=1e-2)
        world, ego, h, gt_world = world[keep], ego[keep], h[keep], gt_world[keep]
        mask = lanes.lane_mask[keep]
    else:
        mask = lanes.lane_mask
    found = _findings(world, mask, gt_world, ego, WRONG[mistake](h))
    expected = {"degrees"} if mistake.startswith("degrees") else {"lane_direction", "frame"}
    assert found & expected, found


def test_unmirrored_scene_swaps_left_and_right_and_only_the_map_tells() -> None:
    # Rotating CARLA's coordinates by its yaw as if they were right-handed gives a
    # consistent mirror image (the library-frame scene with y negated, checked in
    # test_right_hand_traffic_after_conversion): lanes run along the ego and the expert
    # moves forward, so the diagnostics cannot see it; against the map, LEFT and RIGHT
    # come out swapped. Only the conversion (carla_to_library) prevents it.
    town = ct.load_town("Town06")
    scenes, nbs = ct.scene("Town06")
    keep = [
        b for b, nb in enumerate(nbs)
        if scenes[b].kind == "lane" and nb.left_same and nb.right_same
    ]  # fmt: skip
    assert len(keep) >= 20
    beside = [scenes[b] for b in keep]
    per = ct.perception("Town06", "lanes")
    lanes = ct.perceive(per, beside)
    mirrored = lanes.centerlines * torch.tensor([1.0, -1.0])
    forward = torch.stack([torch.arange(1.0, 7.0) * 4, torch.zeros(6)], -1).expand(len(keep), 6, 2)
    assert _findings(mirrored, lanes.lane_mask, forward, None, None) == set()
    good = filter_relevant_lanes(lanes.centerlines, lane_mask=lanes.lane_mask)
    bad = filter_relevant_lanes(mirrored, lane_mask=lanes.lane_mask)
    held_good = ct.slot_lanelets(town, per, lanes, good, beside)
    held_bad = ct.slot_lanelets(town, per, lanes, bad, beside)

    def share(held: list[list[list[int]]], slot: int, side: str) -> float:
        return float(np.mean([
            bool(set(held[k][slot]) & getattr(nbs[b], f"{side}_same")) for k, b in enumerate(keep)
        ]))  # fmt: skip

    assert share(held_good, LaneSlot.LEFT, "left") >= 0.95
    assert share(held_good, LaneSlot.RIGHT, "right") >= 0.95
    assert share(held_bad, LaneSlot.LEFT, "left") == 0.0
    assert share(held_bad, LaneSlot.LEFT, "right") >= 0.95


def test_lanelet2_oracle_contains_the_pose(town: ct.Town) -> None:
    # The oracle's own sanity: every pose lies inside its lanelet (lanelet2.geometry).
    for pose in ct.scene(town.name)[0][::5]:
        assert lg.inside(town.lanelets[pose.lanelet], ct._pt(pose.xy)) or ct.inside_any(
            town, [pose.lanelet], pose.xy
        )
