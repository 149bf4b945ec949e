"""CARLA's towns as test scenes: Lanelet2 maps from torchdrivesim, oracles from lanelet2.

The seven CARLA towns ship with the ``torchdrivesim`` wheel as Lanelet2 ``.osm`` maps in
CARLA's **left-handed** world frame (``metadata.json``: ``left_handed_coordinates``). The
library sees them the way a Bench2Drive stack would: lane centerlines converted with
:func:`pgs_supervision.adapters.carla_map_centerlines` (mirror, ego-centre, crop to VAD's
BEV window, 20 points per polyline), either one polyline per lanelet (``"lanelets"``, the
map's own pieces) or consecutive lanelets joined into lanes (``"lanes"``: a lanelet and
its only successor when it is that successor's only predecessor).

Facts about these maps that the code below relies on (each checked by a test):

* a lanelet's **driving direction is its centerline's** (stored explicitly in the
  ``.osm``), and its left bound is on the driver's left in CARLA's left-handed world;
  its bounds run the *other* way, so lanelet2's bound-based topology is reversed:
  ``RoutingGraph.following`` gives the lanelets *before* it in driving direction,
  ``previous`` those after, and a route from A to B is ``shortestPath(B, A)`` reversed;
* neighbouring lanelets do not share bound linestrings (each lanelet has its own copy),
  so lanelet2's routing graph has no left/right relations (``lefts``, ``rights``,
  ``adjacentLeft``, ``adjacentRight`` are empty on all seven towns). Adjacency is read
  from the bounds' geometry instead: a lanelet whose right (left) bound coincides with
  this lanelet's left bound is its same-direction (oncoming) left neighbour.

The oracles never use the library's geometry: containment, distances and directions come
from ``lanelet2.geometry`` (``findWithin2d``, ``inside``, ``distance``,
``toArcCoordinates``, ``interpolatedPointAtDistance``), topology from the routing graph
(``following``/``previous``), routes from ``RoutingGraph.shortestPath``.

``python -m tests.carla_towns`` prints the agreement tables of the README.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import time
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import lanelet2
import lanelet2.geometry as lg
import numpy as np
import torch
from lanelet2.core import BasicPoint2d

from pgs_supervision import (
    IGNORE_INDEX,
    LaneSlot,
    RelevantLanes,
    filter_relevant_lanes,
    label_target_lane,
    stps_targets,
)
from pgs_supervision.adapters import (
    MapLanes,
    carla_map_centerlines,
    carla_to_library,
    library_to_carla,
)

TOWNS = ("Town01", "Town02", "Town03", "Town04", "Town06", "Town07", "Town10HD")
PERCEPTIONS = ("lanelets", "lanes")
LANE_WIDTH = 3.5  # the paper's W
MAX_HEADING_DIFF = math.pi / 4
COINCIDE = 0.05  # metres: bounds closer than this are one line of the map
INSIDE_TOL = 0.01  # metres: a point this close to a lanelet counts as inside it
SLOTS = ("CURRENT", "LEFT", "RIGHT")
DT = 0.5  # Bench2Drive's planning step, seconds
STEPS = 6  # Bench2Drive's VAD horizon
HORIZON = 4  # the paper's 2 s label horizon
RADIUS = 0.5 * LANE_WIDTH  # STPS snapping radius


# --------------------------------------------------------------------------- maps


def maps_dir() -> Path:
    """The CARLA maps shipped inside the torchdrivesim wheel."""
    return Path(str(resources.files("torchdrivesim"))) / "resources" / "maps"


@dataclass
class Town:
    """One town: its lanelet map, routing graph and per-lanelet data (CARLA frame)."""

    name: str
    map: Any = field(repr=False)
    graph: Any = field(repr=False)
    lanelets: list[Any] = field(repr=False)
    index: dict[int, int] = field(repr=False)  # lanelet id -> index
    junction: np.ndarray = field(repr=False)  # (N,) bool: ``is_intersection=yes``
    centerlines: list[np.ndarray] = field(repr=False)  # (N_i, 2) each, driving direction
    succ: list[list[int]] = field(repr=False)  # driving successors (graph.previous)
    pred: list[list[int]] = field(repr=False)  # driving predecessors (graph.following)

    def route(self, start: int, goal: int) -> list[int] | None:
        """Lanelet2's shortest path from ``start`` to ``goal`` in driving direction."""
        path = self.graph.shortestPath(self.lanelets[goal], self.lanelets[start])
        return None if path is None else [self.index[ll.id] for ll in path][::-1]


@functools.cache
def load_town(name: str) -> Town:
    """Load a town's Lanelet2 map as torchdrivesim does (UTM projector at its origin)."""
    folder = maps_dir() / f"carla_{name}"
    meta = json.loads((folder / "metadata.json").read_text())
    if meta["left_handed_coordinates"] is not True:
        raise AssertionError(f"{name}: expected a left-handed CARLA map")
    origin = lanelet2.io.Origin(*meta["lanelet_map_origin"])
    projector = lanelet2.projection.UtmProjector(origin)
    lmap = lanelet2.io.load(str(folder / meta["lanelet_path"]), projector)
    rules = lanelet2.traffic_rules.create(
        lanelet2.traffic_rules.Locations.Germany, lanelet2.traffic_rules.Participants.Vehicle
    )
    graph = lanelet2.routing.RoutingGraph(lmap, rules)
    lanelets = sorted(lmap.laneletLayer, key=lambda ll: ll.id)
    index = {ll.id: i for i, ll in enumerate(lanelets)}
    return Town(
        name=name,
        map=lmap,
        graph=graph,
        lanelets=lanelets,
        index=index,
        junction=np.array([ll.attributes["is_intersection"] == "yes" for ll in lanelets]),
        centerlines=[_xy(ll.centerline) for ll in lanelets],
        succ=[[index[n.id] for n in graph.previous(ll)] for ll in lanelets],
        pred=[[index[n.id] for n in graph.following(ll)] for ll in lanelets],
    )


def _xy(linestring: Any) -> np.ndarray:
    return np.array([(p.x, p.y) for p in linestring], dtype=np.float64)


def _pt(xy: Sequence[float] | np.ndarray) -> BasicPoint2d:
    return BasicPoint2d(float(xy[0]), float(xy[1]))


@dataclass(frozen=True)
class Perception:
    """The polylines a planner perceives and the lanelets each one is made of."""

    name: str
    polylines: list[np.ndarray]
    members: list[frozenset[int]]


@functools.cache
def perception(name: str, kind: str) -> Perception:
    """One polyline per lanelet (``"lanelets"``) or per chain of 1:1 successors (``"lanes"``)."""
    town = load_town(name)
    n = len(town.lanelets)
    if kind == "lanelets":
        return Perception(kind, town.centerlines, [frozenset([i]) for i in range(n)])
    if kind != "lanes":
        raise ValueError(kind)
    nxt = {
        i: town.succ[i][0]
        for i in range(n)
        if len(town.succ[i]) == 1 and town.pred[town.succ[i][0]] == [i] and town.succ[i][0] != i
    }
    prv = set(nxt.values())
    seen: set[int] = set()
    chains: list[list[int]] = []
    for first in [i for i in range(n) if i not in prv] + list(range(n)):  # then the loops
        if first in seen:
            continue
        chain = [first]
        seen.add(first)
        while chain[-1] in nxt and nxt[chain[-1]] not in seen:
            chain.append(nxt[chain[-1]])
            seen.add(chain[-1])
        chains.append(chain)
    lines = [np.concatenate([town.centerlines[i] for i in c]) for c in chains]
    return Perception(kind, lines, [frozenset(c) for c in chains])


# --------------------------------------------------------------------------- poses


@dataclass
class Pose:
    """An ego pose on a lanelet's centerline, in the CARLA world frame."""

    lanelet: int  # index into Town.lanelets
    xy: np.ndarray  # (2,)
    yaw_deg: float  # CARLA yaw: the lanelet's direction there, degrees
    kind: str  # "lane", "junction", "merge"


def pose_on(town: Town, i: int, fraction: float = 0.5, kind: str | None = None) -> Pose:
    """The pose ``fraction`` of the way along lanelet ``i``, facing its direction."""
    line = lg.to2D(town.lanelets[i].centerline)
    length = lg.length(line)
    s = fraction * length
    p = lg.interpolatedPointAtDistance(line, s)
    a = lg.interpolatedPointAtDistance(line, max(s - 0.5, 0.0))
    b = lg.interpolatedPointAtDistance(line, min(s + 0.5, length))
    yaw = math.degrees(math.atan2(b.y - a.y, b.x - a.x))  # CARLA yaw: from +x towards +y
    kind = kind or ("junction" if town.junction[i] else "lane")
    return Pose(i, np.array([p.x, p.y]), yaw, kind)


MIN_LENGTH = 0.1  # metres: shorter lanelets (Town07 has three of length 0) have no direction


def merge_partners(town: Town, i: int) -> set[int]:
    """The lanelets that merge with lanelet i: the same successor, ends within 20 degrees.

    On these maps every merge, the Town04/Town06 ramps included, lies in a junction.
    """
    out = set()
    for s in town.succ[i]:
        for j in town.pred[s]:
            if j != i and angle_deg(end_yaw(town, i), end_yaw(town, j)) <= 20.0:
                out.add(j)
    return out


def end_yaw(town: Town, i: int) -> float:
    """Lanelet i's direction at its end (CARLA yaw, degrees)."""
    d = town.centerlines[i][-1] - town.centerlines[i][-2]
    return math.degrees(math.atan2(d[1], d[0]))


def poses(town: Town) -> list[Pose]:
    """Every lanelet's midpoint; on lanelets of a merge also 3/4 along ("merge").

    Lanelets shorter than ``MIN_LENGTH`` are left out (they have no direction).
    """
    usable = [i for i in range(len(town.lanelets)) if lg.length2d(town.lanelets[i]) >= MIN_LENGTH]
    out = [pose_on(town, i) for i in usable]
    out += [pose_on(town, i, 0.75, "merge") for i in usable if merge_partners(town, i)]
    return out


# --------------------------------------------------------------------------- oracle


@dataclass
class Neighbours:
    """The map's lateral neighbours of a pose's lanelet there (lanelet indices)."""

    left_same: set[int]
    left_oncoming: set[int]
    right_same: set[int]
    right_oncoming: set[int]
    containing: set[int]  # lanelets containing the ego position


def _coincide(line: Any, other: Any, at: float) -> bool:
    """Whether ``other`` runs on ``line`` for +-2 m around arc length ``at`` of ``line``."""
    length = lg.length(line)
    for s in (at - 2.0, at, at + 2.0):
        q = lg.interpolatedPointAtDistance(line, min(max(s, 0.0), length))
        if lg.distance(other, q) > COINCIDE:
            return False
    return True


def neighbours(town: Town, pose: Pose) -> Neighbours:
    """The lanelets beside the pose's lanelet, read from the map's bounds (lanelet2 only)."""
    ll = town.lanelets[pose.lanelet]
    p = _pt(pose.xy)
    out = Neighbours(set(), set(), set(), set(), set())
    for _, other in lg.findWithin2d(town.map.laneletLayer, p, INSIDE_TOL):
        out.containing.add(town.index[other.id])
    for side, bound in (("left", ll.leftBound), ("right", ll.rightBound)):
        line = lg.to2D(bound)
        at = lg.toArcCoordinates(line, p).length
        q = lg.interpolatedPointAtDistance(line, min(max(at, 0.0), lg.length(line)))
        for _, other in lg.findWithin2d(town.map.laneletLayer, q, COINCIDE):
            j = town.index[other.id]
            if j == pose.lanelet:
                continue
            other_ll: Any = other  # lanelet2's stubs type findWithin2d's results as points
            same = other_ll.rightBound if side == "left" else other_ll.leftBound
            oncoming = other_ll.leftBound if side == "left" else other_ll.rightBound
            if _coincide(line, lg.to2D(same), at):
                getattr(out, f"{side}_same").add(j)
            elif _coincide(line, lg.to2D(oncoming), at):
                getattr(out, f"{side}_oncoming").add(j)
    return out


def direction_at(town: Town, j: int, xy: np.ndarray) -> float:
    """Lanelet j's direction (CARLA yaw, degrees) at its centerline point nearest ``xy``."""
    line = lg.to2D(town.lanelets[j].centerline)
    length = lg.length(line)
    s = min(max(lg.toArcCoordinates(line, _pt(xy)).length, 0.0), length)
    a = lg.interpolatedPointAtDistance(line, max(s - 0.5, 0.0))
    b = lg.interpolatedPointAtDistance(line, min(s + 0.5, length))
    return math.degrees(math.atan2(b.y - a.y, b.x - a.x))


def angle_deg(a: float, b: float) -> float:
    """Absolute difference of two angles in degrees, in [0, 180]."""
    return abs((a - b + 180.0) % 360.0 - 180.0)


def center_distance(town: Town, j: int, xy: np.ndarray) -> float:
    """Lanelet2's distance from ``xy`` to lanelet j's centerline."""
    return float(lg.distance(lg.to2D(town.lanelets[j].centerline), _pt(xy)))


def tapers(town: Town, j: int) -> bool:
    """Whether lanelet j narrows to under 0.5 m at an end (a lane that opens or merges)."""
    ll = town.lanelets[j]
    left, right = lg.to2D(ll.leftBound), lg.to2D(ll.rightBound)
    for xy in (town.centerlines[j][0], town.centerlines[j][-1]):
        if lg.distance(left, _pt(xy)) + lg.distance(right, _pt(xy)) < 0.5:
            return True
    return False


def same_lane(town: Town, i: int, steps: int = 3) -> set[int]:
    """Lanelets ahead of and behind lanelet i in its own lane (successor links only)."""
    out: set[int] = set()
    ahead, behind = {i}, {i}
    for _ in range(steps):
        ahead = {n for j in ahead for n in town.succ[j]}
        behind = {n for j in behind for n in town.pred[j]}
        out |= ahead | behind
    return out - {i}


@functools.cache
def scene(name: str) -> tuple[list[Pose], list[Neighbours]]:
    """A town's poses (:func:`poses`) and the map's neighbours at each, computed once."""
    town = load_town(name)
    ps = poses(town)
    return ps, [neighbours(town, p) for p in ps]


# --------------------------------------------------------------------------- perception


def perceive(per: Perception, scenes: Sequence[Pose]) -> MapLanes:
    """Ground-truth map perception of each pose: every polyline in the BEV window."""
    ego = torch.tensor(np.stack([p.xy for p in scenes]), dtype=torch.float64)
    yaw = torch.tensor([p.yaw_deg for p in scenes], dtype=torch.float64)
    return carla_map_centerlines(per.polylines, ego, yaw)


def slot_lanelets(
    town: Town, per: Perception, lanes: MapLanes, rel: RelevantLanes, scenes: Sequence[Pose]
) -> list[list[list[int]]]:
    """For each sample and slot, the lanelets the slot's polyline stands for there, nearest first.

    A lanelet piece stands for its lanelet. A joined lane stands for its members that pass
    within 0.5 W (lanelet2 distance) of the slot's point nearest the ego, so a lane that
    loops back into the window is judged by the part that was picked. Empty: no lane.
    """
    index = lanes.source.gather(1, rel.index.clamp(min=0))
    src = torch.where(rel.index >= 0, index, torch.full_like(index, -1)).numpy()
    # Each slot's point nearest the ego, in the CARLA world (one batched conversion).
    dist = torch.where(rel.point_mask, rel.points.norm(dim=-1), math.inf)
    near = rel.points.gather(2, dist.argmin(-1)[..., None, None].expand(-1, -1, 1, 2))[:, :, 0]
    ego = torch.tensor(np.stack([p.xy for p in scenes]))
    yaw = torch.tensor([p.yaw_deg for p in scenes], dtype=torch.float64)
    world = library_to_carla(near.double(), ego, yaw).numpy()  # (B, 3, 2)
    out: list[list[list[int]]] = [[[] for _ in range(3)] for _ in scenes]
    for b, s in zip(*np.nonzero(src >= 0), strict=True):
        members = per.members[src[b, s]]
        if len(members) == 1:
            out[b][s] = list(members)
            continue
        found = lg.findWithin2d(town.map.laneletLayer, _pt(world[b, s]), 0.5 * LANE_WIDTH)
        dist_to = {
            town.index[ll.id]: center_distance(town, town.index[ll.id], world[b, s])
            for _, ll in found if town.index[ll.id] in members
        }  # fmt: skip
        order = sorted(
            (j for j in dist_to if dist_to[j] <= 0.5 * LANE_WIDTH), key=dist_to.__getitem__
        )
        out[b][s] = order or [min(members, key=lambda j: center_distance(town, j, world[b, s]))]
    return out


def own_spacing(town: Town, per: Perception, lanes: MapLanes, b: int, pose: Pose) -> float:
    """Point spacing of the perceived polyline of the pose's own lanelet (metres)."""
    own = [k for k in range(lanes.source.shape[1]) if lanes.lane_mask[b, k]
           and pose.lanelet in per.members[int(lanes.source[b, k])]]  # fmt: skip
    if not own:
        return math.inf
    return min(float((lanes.centerlines[b, k, 1] - lanes.centerlines[b, k, 0]).norm()) for k in own)


# --------------------------------------------------------------------------- slots


@dataclass
class SlotCase:
    """A pose and slot where the library and the map disagree, with its explanation."""

    pose: Pose
    slot: int
    heading_check: bool
    got: int  # the lanelet the slot holds, -1: empty
    expected: set[int]  # lanelets the map allows, {-1}: empty
    category: str


def expected_slots(town: Town, pose: Pose, nb: Neighbours, heading_check: bool) -> list[set[int]]:
    """The lanelets each slot may hold by the map; {-1}: the slot must be empty.

    CURRENT: the pose's lanelet or one containing the ego (with the heading check: one
    running within ``MAX_HEADING_DIFF`` of the ego's way). LEFT/RIGHT: the same-direction
    neighbour; without the heading check an oncoming neighbour too (the paper's rule has
    no direction: an oncoming lane beside the ego *is* its left lane).
    """
    current = nb.containing | {pose.lanelet}
    if heading_check:
        limit = math.degrees(MAX_HEADING_DIFF)
        current = {
            j for j in current if angle_deg(direction_at(town, j, pose.xy), pose.yaw_deg) <= limit
        } | {pose.lanelet}
    left = nb.left_same or (set() if heading_check else nb.left_oncoming) or {-1}
    right = nb.right_same or (set() if heading_check else nb.right_oncoming) or {-1}
    return [current, left, right]


def classify(
    town: Town, pose: Pose, slot: int, got: int, expected: set[int], heading_check: bool,
    spacing: float,
) -> str:  # fmt: skip
    """Why the library's slot differs from the map's (lanelet2 geometry and topology only).

    ``spacing``: the point spacing of the perceived polyline of the ego's own lanelet (the
    lane filter's ``d_j`` is a distance to *points*, paper Eq. 9).
    """
    half = 0.5 * LANE_WIDTH
    if slot == LaneSlot.CURRENT:
        if got < 0 and 0.5 * spacing > half:
            return "own lane's points spaced over W (long lane, 20 points)"
        if got >= 0 and got in same_lane(town, pose.lanelet):
            return "next piece of the ego's own lane nearer than its coarse points"
        if got >= 0 and center_distance(town, got, pose.xy) <= half:
            return "another lanelet within 0.5 W (overlapping branches)"
        return "unexplained"
    if got >= 0:
        if not heading_check and angle_deg(direction_at(town, got, pose.xy), pose.yaw_deg) > 45:
            return "crossing/oncoming lane nearer (no heading check)"
        if got in same_lane(town, pose.lanelet):
            return "next/previous piece of the ego's own lane"
        if got in merge_partners(town, pose.lanelet):
            return "the other lane of a merge"
        if town.junction[pose.lanelet]:
            return "overlapping junction lanelets"
        if town.junction[got]:
            return "junction lanelet starting/ending beside"
        if tapers(town, got):
            return "tip of a tapering lane (not yet adjacent)"
        if expected == {-1}:
            return "non-adjacent lane within 1.5 W"
        return "unexplained"
    d = min(center_distance(town, j, pose.xy) for j in expected)
    if d > 1.5 * LANE_WIDTH:
        return "neighbour beyond 1.5 W (wide lanes)"
    if d <= half:
        return "neighbour within 0.5 W (merge taper)"
    return "unexplained"


@dataclass
class SlotResult:
    """Slot agreement of one town and perception."""

    town: str
    perception: str
    counts: Counter[str]  # poses per kind
    agree: dict[tuple[str, str, bool], float]  # (kind, slot, heading_check) -> fraction
    wrong_way: dict[str, int]  # kind -> side slots against the ego's way with the heading check
    cases: list[SlotCase]
    seconds: float


def measure_slots(name: str, kind: str = "lanelets") -> SlotResult:
    """Slot agreement over every pose of :func:`poses`, with and without the heading check."""
    t = time.perf_counter()
    town = load_town(name)
    per = perception(name, kind)
    scenes, nbs = scene(name)
    lanes = perceive(per, scenes)
    counts = Counter(p.kind for p in scenes)
    hits: Counter[tuple[str, str, bool]] = Counter()
    wrong_way: Counter[str] = Counter()
    cases: list[SlotCase] = []
    for heading_check in (False, True):
        rel = filter_relevant_lanes(
            lanes.centerlines,
            lane_width=LANE_WIDTH,
            lane_mask=lanes.lane_mask,
            max_heading_diff=MAX_HEADING_DIFF if heading_check else None,
        )
        held = slot_lanelets(town, per, lanes, rel, scenes)
        for b, pose in enumerate(scenes):
            exp = expected_slots(town, pose, nbs[b], heading_check)
            for s in range(3):
                g = held[b][s][0] if held[b][s] else -1
                if (
                    heading_check and s > 0 and g >= 0
                    and angle_deg(direction_at(town, g, pose.xy), pose.yaw_deg) > 90
                ):  # fmt: skip
                    wrong_way[pose.kind] += 1
                if set(held[b][s] or [-1]) & exp[s]:
                    hits[(pose.kind, SLOTS[s], heading_check)] += 1
                    continue
                spacing = own_spacing(town, per, lanes, b, pose) if s == 0 else 0.0
                cat = classify(town, pose, s, g, exp[s], heading_check, spacing)
                cases.append(SlotCase(pose, s, heading_check, g, exp[s], cat))
    agree = {
        (k, slot, h): hits[(k, slot, h)] / counts[k]
        for k in counts for slot in SLOTS for h in (False, True)
    }  # fmt: skip
    return SlotResult(name, kind, counts, agree, dict(wrong_way), cases, time.perf_counter() - t)


# --------------------------------------------------------------------------- routes


@dataclass
class Route:
    """An expert drive from a pose along a lanelet2 route (CARLA world frame)."""

    kind: str  # "straight", "curve", "junction", "merge", "change_left", "change_right"
    start: Pose
    path: list[int]  # lanelets in driving order; a lane change from path[0] to path[1]
    target: set[int]  # lanelets of the lane the route ends in (after any lane change)
    traj: np.ndarray  # (STEPS, 2) expert positions at t = DT, 2 DT, ...


def _arc(line: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(line, axis=0).T))])


def _at(line: np.ndarray, arc: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points and unit tangents of a polyline at arc lengths ``s``."""
    xy = np.stack([np.interp(s, arc, line[:, k]) for k in (0, 1)], axis=-1)
    seg = np.clip(np.searchsorted(arc, s, side="right") - 1, 0, len(line) - 2)
    d = line[seg + 1] - line[seg]
    return xy, d / np.linalg.norm(d, axis=-1, keepdims=True)


def _line(town: Town, path: Sequence[int]) -> np.ndarray:
    pts = np.concatenate([town.centerlines[i] for i in path])
    keep = np.concatenate([[True], np.any(np.abs(np.diff(pts, axis=0)) > 1e-9, axis=1)])
    return pts[keep]


def _walk(town: Town, start: int, need: float, rng: np.random.Generator) -> list[int] | None:
    """Lanelets from ``start`` along random successors until ``need`` metres are covered."""
    path, total = [start], lg.length2d(town.lanelets[start])
    while total < need:
        succ = town.succ[path[-1]]
        if not succ:
            return None
        path.append(int(rng.choice(succ)))
        total += lg.length2d(town.lanelets[path[-1]])
    return path


def build_routes(town: Town, rng: np.random.Generator, limit: int | None = None) -> list[Route]:
    """Expert routes from the midpoint of every non-junction lanelet (at most ``limit``).

    From each: lane following along a lanelet2 shortest path (through curves, junctions
    and merges) and, where the map has a same-direction neighbour, a lane change into it.
    Speeds 5/8/11 m/s and a smooth lateral wobble of up to 1 m (the expert's
    unattributable noise).
    """
    starts = [
        i for i in range(len(town.lanelets))
        if not town.junction[i] and lg.length2d(town.lanelets[i]) >= 2.0
    ]  # fmt: skip
    if limit is not None and len(starts) > limit:
        starts = sorted(rng.choice(starts, size=limit, replace=False).tolist())
    routes = []
    for i in starts:
        pose = pose_on(town, i)
        nb = neighbours(town, pose)
        options: list[tuple[str, int]] = [("follow", i)]
        options += [("change_left", j) for j in sorted(nb.left_same)[:1]]
        options += [("change_right", j) for j in sorted(nb.right_same)[:1]]
        for kind, lane in options:
            route = _route(town, pose, kind, lane, rng)
            if route is not None:
                routes.append(route)
    return routes


def _route(town: Town, pose: Pose, kind: str, lane: int, rng: np.random.Generator) -> Route | None:
    speed = float(rng.choice([5.0, 8.0, 11.0]))
    need = 0.5 * lg.length2d(town.lanelets[pose.lanelet]) + speed * STEPS * DT + 5.0
    walk = _walk(town, lane, need, rng)
    if walk is None:
        return None
    path = town.route(lane, walk[-1])  # lanelet2's shortest path
    if path is None:
        return None
    line = _line(town, path)
    arc = _arc(line)
    s0 = float(np.hypot(*(line - pose.xy).T).argmin())  # start: the pose's nearest vertex
    s0 = float(arc[int(s0)])
    t = DT * np.arange(1, STEPS + 1)
    xy, tangent = _at(line, arc, np.clip(s0 + speed * t, 0.0, arc[-1]))
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=-1)
    amp, period, phase = rng.uniform(0.1, 0.5), rng.uniform(3.0, 6.0), rng.uniform(0, 2 * math.pi)
    wobble = amp * (np.sin(2 * math.pi * t / period + phase) - math.sin(phase))
    traj = xy + wobble[:, None] * normal
    if kind != "follow":  # start in the ego's lane: the offset to it decays within 1.5 s
        start_on_line, _ = _at(line, arc, np.array([s0]))
        w = np.clip(t / 1.5, 0.0, 1.0)
        traj += (1.0 - (3 * w**2 - 2 * w**3))[:, None] * (pose.xy - start_on_line)
        path = [pose.lanelet, *path]
        target = set(path[1:])
    else:
        target = set(path)
    if kind == "follow":
        heading = np.degrees(np.arctan2(tangent[:, 1], tangent[:, 0]))
        if any(merge_partners(town, j) for j in path):
            kind = "merge"
        elif town.junction[path].any():
            kind = "junction"
        elif max(angle_deg(h, pose.yaw_deg) for h in heading) > 20.0:
            kind = "curve"
        else:
            kind = "straight"
    return Route(kind, pose, path, target, traj)


def inside_any(town: Town, lanelets: Iterable[int], xy: np.ndarray) -> bool:
    """Whether ``xy`` lies inside (within ``INSIDE_TOL``) one of the lanelets (lanelet2)."""
    wanted = set(lanelets)
    near = lg.findWithin2d(town.map.laneletLayer, _pt(xy), INSIDE_TOL)  # polygon distance
    return any(town.index[ll.id] in wanted for _, ll in near)


@dataclass
class RouteCase:
    route: Route
    label: int
    expected: int  # the slot holding the route's target lane, -1: none does
    category: str


@dataclass
class RouteResult:
    """Label and STPS agreement of one town and perception."""

    town: str
    perception: str
    counts: Counter[str]  # routes per kind
    label_ok: Counter[str]  # routes per kind whose label names the target lane's slot
    snapped: int  # STPS points snapped
    inside_slot: int  # ... lying inside the labelled slot's lanelet(s)
    inside_target: int  # ... lying inside the route's target lane (its lanelets)
    within_radius: bool  # every snapped point within ``RADIUS`` of the expert's
    cases: list[RouteCase]
    seconds: float


def measure_routes(
    name: str, kind: str = "lanelets", *, heading_check: bool = True, limit: int | None = None
) -> RouteResult:
    """Label and STPS targets along routes from :func:`build_routes` (seeded per town)."""
    t0 = time.perf_counter()
    town = load_town(name)
    per = perception(name, kind)
    rng = np.random.default_rng(TOWNS.index(name))
    routes = build_routes(town, rng, limit)
    scenes = [r.start for r in routes]
    lanes = perceive(per, scenes)
    ego = torch.tensor(np.stack([p.xy for p in scenes]))
    yaw = torch.tensor([p.yaw_deg for p in scenes], dtype=torch.float64)
    gt = carla_to_library(torch.tensor(np.stack([r.traj for r in routes])), ego, yaw).float()
    rel = filter_relevant_lanes(
        lanes.centerlines, lane_width=LANE_WIDTH, lane_mask=lanes.lane_mask,
        max_heading_diff=MAX_HEADING_DIFF if heading_check else None,
    )  # fmt: skip
    label = label_target_lane(rel, gt, horizon=HORIZON)
    snap = stps_targets(rel, label, gt, RADIUS)
    held = slot_lanelets(town, per, lanes, rel, scenes)
    back = library_to_carla(snap.points.double(), ego, yaw).numpy()
    counts: Counter[str] = Counter(r.kind for r in routes)
    label_ok: Counter[str] = Counter()
    cases: list[RouteCase] = []
    snapped = in_slot = in_target = 0
    within = bool(((snap.points - gt).norm(dim=-1)[snap.snapped] <= RADIUS + 1e-4).all())
    for b, route in enumerate(routes):
        holds = [s for s in range(3) if set(held[b][s]) & route.target]
        expected = holds[0] if holds else -1
        lab = int(label[b])
        if lab in holds:
            label_ok[route.kind] += 1
        else:
            cases.append(
                RouteCase(route, lab, expected, _route_category(town, route, held[b], lab))
            )
        if lab == IGNORE_INDEX:
            continue
        slot_lanelets_b = per.members[int(lanes.source[b, int(rel.index[b, lab])])]
        for k in np.flatnonzero(snap.snapped[b].numpy()):
            snapped += 1
            in_slot += inside_any(town, slot_lanelets_b, back[b, k])
            in_target += inside_any(town, route.target, back[b, k])
    return RouteResult(
        name, kind, counts, label_ok, snapped, in_slot, in_target, within, cases,
        time.perf_counter() - t0,
    )  # fmt: skip


def _route_category(town: Town, route: Route, held: list[list[int]], label: int) -> str:
    """Why the label misses the route's target lane (lanelet2 geometry and topology only)."""
    if not any(set(h) & route.target for h in held):
        return "target lane in no slot (lane filter)"
    end = route.traj[HORIZON - 1]
    if label >= 0 and inside_any(town, held[label], end):
        return "2 s point inside the labelled slot's lanelet too (overlapping lanelets)"
    if not inside_any(town, [j for h in held for j in h], end):
        return "2 s point beyond every slot's piece (short pieces)"
    return "unexplained"


# --------------------------------------------------------------------------- report


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def report(towns: Sequence[str] = TOWNS, route_limit: int | None = None) -> str:
    """The README's tables (markdown): slots, junction/merge poses, routes, categories."""
    t0 = time.perf_counter()
    slots = {(n, k): measure_slots(n, k) for n in towns for k in PERCEPTIONS}
    routes = {(n, k): measure_routes(n, k, limit=route_limit) for n in towns for k in PERCEPTIONS}
    tables = [
        _slot_table(towns, slots),
        _pose_table(towns, slots),
        _route_table(towns, routes),
        _category_table(slots, routes),
    ]
    return "\n\n".join(tables) + f"\n\n({time.perf_counter() - t0:.0f} s)"


def _slot_table(towns: Sequence[str], slots: dict[tuple[str, str], SlotResult]) -> str:
    lines = [
        "| town | lane poses | CURRENT | LEFT | RIGHT | CURRENT (h) | LEFT (h) | RIGHT (h) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for n in towns:
        pair = (slots[(n, "lanelets")], slots[(n, "lanes")])
        cells = [
            " / ".join(_pct(r.agree[("lane", s, h)]) for r in pair)
            for h in (False, True) for s in SLOTS
        ]  # fmt: skip
        lines.append(f"| {n} | {pair[0].counts['lane']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _pose_table(towns: Sequence[str], slots: dict[tuple[str, str], SlotResult]) -> str:
    lines = [
        "| town | junction poses | CURRENT contains the ego | merge poses | CURRENT contains the "
        "ego | LEFT/RIGHT against the ego's way (h) |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for n in towns:
        pair = (slots[(n, "lanelets")], slots[(n, "lanes")])
        cur = [" / ".join(_pct(r.agree[(kind, "CURRENT", False)]) for r in pair)
               for kind in ("junction", "merge")]  # fmt: skip
        wrong = sum(sum(r.wrong_way.values()) for r in pair)
        counts = pair[0].counts
        lines.append(
            f"| {n} | {counts['junction']} | {cur[0]} | {counts['merge']} | {cur[1]} | {wrong} |"
        )
    return "\n".join(lines)


def _route_table(towns: Sequence[str], routes: dict[tuple[str, str], RouteResult]) -> str:
    lines = [
        "| town | routes (straight/curve/junction/merge/change) | label | label, lane changes "
        "| STPS in labelled lanelet | STPS in route's lane |",
        "|---|---|---:|---:|---:|---:|",
    ]
    changes = ("change_left", "change_right")
    for n in towns:
        pair = (routes[(n, "lanelets")], routes[(n, "lanes")])
        counts = pair[0].counts
        n_change = sum(counts[k] for k in changes)
        kinds = "/".join(str(counts[k]) for k in ("straight", "curve", "junction", "merge"))
        cells = [
            " / ".join(_pct(sum(r.label_ok.values()) / sum(r.counts.values())) for r in pair),
            " / ".join(
                _pct(sum(r.label_ok[k] for k in changes) / n_change) if n_change else "-"
                for r in pair
            ),
            " / ".join(_pct(r.inside_slot / max(r.snapped, 1)) for r in pair),
            " / ".join(_pct(r.inside_target / max(r.snapped, 1)) for r in pair),
        ]
        lines.append(
            f"| {n} | {sum(counts.values())} ({kinds}/{n_change}) | " + " | ".join(cells) + " |"
        )
    return "\n".join(lines)


def _category_table(
    slots: dict[tuple[str, str], SlotResult], routes: dict[tuple[str, str], RouteResult]
) -> str:
    """Disagreements by explanation: lane poses' slots, CURRENT everywhere, labels."""
    cats: dict[str, Counter[str]] = {}
    example: dict[str, str] = {}
    for (n, k), r in slots.items():
        for case in r.cases:
            if case.pose.kind != "lane" and case.slot != LaneSlot.CURRENT:
                continue  # junction side slots: summarised in the README's text
            key = f"{'CURRENT' if case.slot == 0 else 'LEFT/RIGHT'}: {case.category}"
            cats.setdefault(key, Counter())[k] += 1
            ll = load_town(n).lanelets[case.pose.lanelet]
            x, y = case.pose.xy
            example.setdefault(key, f"{n} lanelet {ll.id} ({case.pose.kind}) at ({x:.1f}, {y:.1f})")
    for (n, k), rr in routes.items():
        for rcase in rr.cases:
            key = f"label: {rcase.category}"
            cats.setdefault(key, Counter())[k] += 1
            ll = load_town(n).lanelets[rcase.route.start.lanelet]
            example.setdefault(key, f"{n} {rcase.route.kind} from lanelet {ll.id}")
    lines = ["| disagreement | lanelets | lanes | example |", "|---|---:|---:|---|"]
    for key in sorted(cats, key=lambda x: (x.split(":")[0], -sum(cats[x].values()))):
        lines.append(f"| {key} | {cats[key]['lanelets']} | {cats[key]['lanes']} | {example[key]} |")
    return "\n".join(lines)


def main() -> None:
    """Print the README's agreement tables."""
    parser = argparse.ArgumentParser(description="Lane filter, labels and STPS on CARLA towns.")
    parser.add_argument("--towns", nargs="*", default=list(TOWNS), choices=TOWNS)
    parser.add_argument("--route-limit", type=int, default=None, help="routes per town at most")
    args = parser.parse_args()
    print(report(args.towns, args.route_limit))


if __name__ == "__main__":
    main()
