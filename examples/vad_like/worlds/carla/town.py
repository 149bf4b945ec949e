"""A CARLA town as the CARLA world sees it: lanelets, topology, lanes, signals, drivable area.

The seven towns of Bench2Drive ship with torchdrivesim's wheel as Lanelet2 maps in
CARLA's **left-handed** world frame (x forward, y right, z up; a yaw turns from +x
towards +y, clockwise seen from above), with the stop lines of their traffic lights, stop
and yield signs and the state machines of the lights. :func:`load_town` reads one with
lanelet2 (as torchdrivesim does: a UTM projector at the map's origin) into plain arrays,
once per process. The two facts ``tests/carla_towns.py`` established about these maps are
used here:

* a lanelet drives along its stored centerline; its bounds run the other way, so
  lanelet2's ``following`` is the lanelet *before* it in driving direction: successors are
  ``RoutingGraph.previous``;
* neighbours duplicate their shared bound instead of sharing it, so the routing graph has
  no left/right relations: a lateral neighbour is found by geometry, as the lanelet that
  contains a point one lane width to the side and runs the same way
  (:meth:`Town.neighbour`).

Left of travel: for a heading ``yaw`` (CARLA), the left normal is ``(sin yaw, -cos yaw)``.

The drivable area is the union of the lanelets' polygons (left bound, then the right
bound backwards); :meth:`Town.on_road` tests a point against them through a shapely
``STRtree`` (torchdrivesim's own off-road check measures distances to its road mesh,
about 37 s per call on a CPU without pytorch3d).
"""

from __future__ import annotations

import functools
import importlib.metadata
import json
import math
import os
import pickle
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import lanelet2
import numpy as np
import shapely
from scipy.spatial import cKDTree

from ...samples import cache_dir

__all__ = [
    "TOWNS",
    "Stopline",
    "Town",
    "back_from",
    "gives_way",
    "left_normal",
    "load_town",
    "maps_dir",
    "merge_partners",
    "signed",
    "straight_on",
    "turn",
    "wrap",
]

TOWNS = ("Town01", "Town02", "Town03", "Town04", "Town06", "Town07", "Town10HD")
"""The towns in torchdrivesim's wheel (Bench2Drive's)."""

_STOPLINE_REACH = 3.0  # metres: a stop line this close to a lanelet's end belongs to it


def maps_dir() -> Path:
    """The CARLA maps shipped inside the torchdrivesim wheel."""
    return Path(str(resources.files("torchdrivesim"))) / "resources" / "maps"


def wrap(angle: Any) -> Any:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(angle) + math.pi) % (2.0 * math.pi) - math.pi


def left_normal(yaw: Any) -> np.ndarray:
    """(..., 2) unit vectors to the left of travel for CARLA yaws (radians)."""
    yaw = np.asarray(yaw, dtype=np.float64)
    return np.stack([np.sin(yaw), -np.cos(yaw)], axis=-1)


@dataclass(frozen=True)
class Stopline:
    """Where traffic stops for a light or a sign.

    Attributes:
        kind: ``"traffic_light"``, ``"stop_sign"`` or ``"yield_sign"``.
        actor_id: the light's id in the map's state machines (as a string).
        lanelet: the lanelet whose end it stands at (its traffic stops there).
        xy: (2,) position, CARLA frame.
    """

    kind: str
    actor_id: str
    lanelet: int
    xy: tuple[float, float]


def _xy(linestring: Any) -> np.ndarray:
    return np.array([(p.x, p.y) for p in linestring], dtype=np.float64)


def _resample(line: np.ndarray, step: float) -> np.ndarray:
    """Points every ``step`` metres along ``line`` (its ends kept)."""
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-6])
    line = line[keep]
    if len(line) < 2:
        return line
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    n = max(2, math.ceil(s[-1] / step) + 1)
    grid = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(grid, s, line[:, 0]), np.interp(grid, s, line[:, 1])], axis=-1)


@dataclass(eq=False)
class Town:
    """One town's lanelets as arrays (CARLA frame), its topology and signals.

    Attributes:
        name: e.g. ``"Town06"``.
        centerlines: per lanelet, (N_i, 2) centerline in driving direction, about 1 m
            between points.
        widths: per lanelet, (N_i,) lane width at each centerline point, metres.
        lengths: (L,) centerline lengths, metres.
        junction: (L,) bool, the lanelet lies in a junction (``is_intersection``).
        succ, pred: per lanelet, its successors / predecessors in driving direction.
        lanes: chains of lanelets where one is the other's only successor and only
            predecessor (the perceived lanes); ``lane_of[i]`` the chain of lanelet ``i``.
        stoplines: the stop lines of lights and signs.
        sign_lanelets: the lanelets with a yield or stop sign on them or at their end.
        light_groups: the map's traffic light state machines (torchdrivesim's JSON).
    """

    name: str
    centerlines: list[np.ndarray]
    widths: list[np.ndarray]
    lengths: np.ndarray
    junction: np.ndarray
    succ: list[list[int]]
    pred: list[list[int]]
    lanes: list[list[int]]
    lane_of: np.ndarray
    stoplines: list[Stopline]
    sign_lanelets: set[int]
    light_groups: list[list[dict[str, Any]]]
    polygons: list[Any] = field(repr=False)
    _tree: Any = field(repr=False)
    _points: cKDTree = field(repr=False)
    _point_lanelet: np.ndarray = field(repr=False)

    @property
    def lane_polylines(self) -> list[np.ndarray]:
        """One polyline per lane (consecutive lanelets joined), CARLA frame."""
        return _lane_polylines(self)

    def yaw_at(self, lanelet: int, index: Any) -> np.ndarray:
        """The lanelet's direction (CARLA yaw, rad) at centerline point(s) ``index``."""
        c = self.centerlines[lanelet]
        i = np.clip(np.asarray(index), 0, len(c) - 2)
        d = c[i + 1] - c[i]
        return np.arctan2(d[..., 1], d[..., 0])

    def containing(self, xy: Any) -> list[int]:
        """The lanelets whose polygon contains ``xy`` (sorted)."""
        hits = self._tree.query(shapely.Point(float(xy[0]), float(xy[1])), predicate="within")
        # `within` reversed: the tree's polygons that contain the point
        return sorted(int(i) for i in hits)

    def on_road(self, xy: Any, tolerance: float = 0.5) -> np.ndarray:
        """Whether each point is on a lanelet, or within ``tolerance`` metres of one.

        Bench2Drive's ``OutsideRouteLanesTest`` counts the vehicle outside the driving
        lanes when it is more than half a lane width plus 0.5 m from the nearest lane's
        centre: a point within 0.5 m of a lanelet polygon.

        Shape:
            xy (..., 2) -> (...,) bool
        """
        pts = np.asarray(xy, dtype=np.float64)
        flat = pts.reshape(-1, 2)
        hits = self._tree.query(shapely.points(flat), predicate="dwithin", distance=tolerance)
        out = np.zeros(len(flat), dtype=bool)
        out[np.unique(hits[0])] = True
        return out.reshape(pts.shape[:-1])

    def nearest_lanelet(self, xy: Any, yaw: float | None = None, max_angle: float = 0.8) -> int:
        """The lanelet whose centerline passes nearest ``xy``; -1 if none within 10 m.

        With ``yaw``, only lanelets running within ``max_angle`` rad of it count.
        """
        dist, idx = self._points.query(
            np.asarray(xy, dtype=np.float64), k=24, distance_upper_bound=10.0
        )
        best, best_d = -1, math.inf
        for d, i in zip(np.atleast_1d(dist), np.atleast_1d(idx), strict=True):
            if not math.isfinite(d):
                break
            lanelet, k = self._point_lanelet[i]
            if yaw is not None and abs(wrap(self.yaw_at(lanelet, k) - yaw)) > max_angle:
                continue
            if d < best_d:
                best, best_d = int(lanelet), float(d)
        return best

    def neighbour(self, lanelet: int, xy: Any, side: int) -> int:
        """The same-direction lanelet one lane to the left (``side=+1``) or right (-1).

        The lanelet containing the point ``xy`` projected on ``lanelet``'s centerline and
        moved one lane width (its width there) to that side, whose direction there is
        within 30 degrees of ``lanelet``'s; -1 where there is none.
        """
        c = self.centerlines[lanelet]
        k = int(np.argmin(np.linalg.norm(c - np.asarray(xy, dtype=np.float64), axis=1)))
        yaw = float(self.yaw_at(lanelet, k))
        probe = c[k] + side * float(self.widths[lanelet][k]) * left_normal(yaw)
        best, best_d = -1, math.inf
        for j in self.containing(probe):
            if j == lanelet:
                continue
            cj = self.centerlines[j]
            kj = int(np.argmin(np.linalg.norm(cj - probe, axis=1)))
            if abs(wrap(self.yaw_at(j, kj) - yaw)) > math.radians(30):
                continue
            d = float(np.linalg.norm(cj[kj] - probe))
            if d < best_d:
                best, best_d = j, d
        return best

    def width_at(self, lanelet: int, xy: Any) -> float:
        """The lane width of ``lanelet`` at its centerline point nearest ``xy``, metres."""
        c = self.centerlines[lanelet]
        k = int(np.argmin(np.linalg.norm(c - np.asarray(xy, dtype=np.float64), axis=1)))
        return float(self.widths[lanelet][k])


@functools.cache
def _lane_polylines(town: Town) -> list[np.ndarray]:
    out = []
    for chain in town.lanes:
        parts = [town.centerlines[chain[0]]] + [town.centerlines[i][1:] for i in chain[1:]]
        out.append(np.concatenate(parts))
    return out


def _chains(succ: list[list[int]], pred: list[list[int]]) -> list[list[int]]:
    n = len(succ)
    nxt = {
        i: succ[i][0]
        for i in range(n)
        if len(succ[i]) == 1 and pred[succ[i][0]] == [i] and succ[i][0] != i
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
    return chains


_FORMAT = 1  # bump when _read_map's output changes


def _read_map(name: str) -> dict[str, Any]:
    """The town's lanelets through lanelet2, as plain arrays (what :func:`load_town` caches)."""
    folder = maps_dir() / f"carla_{name}"
    meta = json.loads((folder / "metadata.json").read_text())
    if meta["left_handed_coordinates"] is not True:
        raise ValueError(f"{name}: expected a left-handed CARLA map")
    origin = lanelet2.io.Origin(*meta["lanelet_map_origin"])
    lmap = lanelet2.io.load(
        str(folder / meta["lanelet_path"]), lanelet2.projection.UtmProjector(origin)
    )
    rules = lanelet2.traffic_rules.create(
        lanelet2.traffic_rules.Locations.Germany, lanelet2.traffic_rules.Participants.Vehicle
    )
    graph = lanelet2.routing.RoutingGraph(lmap, rules)
    lanelets = sorted(lmap.laneletLayer, key=lambda ll: ll.id)
    index = {ll.id: i for i, ll in enumerate(lanelets)}
    lights = folder / f"carla_{name}_traffic_light_controller.json"
    stoplines = folder / f"carla_{name}_stoplines.json"
    return {
        "centerlines": [_resample(_xy(ll.centerline), 1.0) for ll in lanelets],
        "left": [_xy(ll.leftBound) for ll in lanelets],
        "right": [_xy(ll.rightBound) for ll in lanelets],
        "junction": np.array([ll.attributes["is_intersection"] == "yes" for ll in lanelets]),
        "succ": [[index[n.id] for n in graph.previous(ll)] for ll in lanelets],
        "pred": [[index[n.id] for n in graph.following(ll)] for ll in lanelets],
        "stoplines": json.loads(stoplines.read_text()) if stoplines.exists() else [],
        "light_groups": json.loads(lights.read_text()) if lights.exists() else [],
    }


def _cache_file(name: str) -> Path:
    version = importlib.metadata.version("torchdrivesim")
    return cache_dir() / "carla_towns" / f"{name}-torchdrivesim{version}-v{_FORMAT}.pkl"


@functools.cache
def load_town(name: str) -> Town:
    """Read a town's map, topology, stop lines and light state machines (cached).

    The arrays read through lanelet2 (several seconds per town) are kept in a pickle under
    :func:`examples.vad_like.samples.cache_dir` (``carla_towns/``), keyed by the town,
    torchdrivesim's version and this module's format; within a process the town is
    built once.

    Raises:
        ValueError: an unknown town.
    """
    if name not in TOWNS:
        raise ValueError(f"unknown town {name!r}; known: {', '.join(TOWNS)}")
    path = _cache_file(name)
    if path.exists():
        raw = pickle.loads(path.read_bytes())
    else:
        raw = _read_map(name)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        tmp.write_bytes(pickle.dumps(raw))
        os.replace(tmp, path)
    centerlines = raw["centerlines"]
    widths, polygons = [], []
    for c, left, right in zip(centerlines, raw["left"], raw["right"], strict=True):
        widths.append(np.clip(_bound_distance(c, left) + _bound_distance(c, right), 2.0, 6.0))
        ring = np.concatenate([left, right[::-1]])
        poly = shapely.Polygon(ring) if len(ring) >= 3 else shapely.Polygon()
        polygons.append(poly if poly.is_valid else poly.buffer(0))
    succ, pred = raw["succ"], raw["pred"]
    lengths = np.array(
        [float(np.linalg.norm(np.diff(c, axis=0), axis=1).sum()) for c in centerlines]
    )
    lanes = _chains(succ, pred)
    lane_of = np.zeros(len(centerlines), dtype=np.int64)
    for k, chain in enumerate(lanes):
        lane_of[chain] = k
    owner = np.concatenate(
        [
            np.stack([np.full(len(c), i), np.arange(len(c))], axis=-1)
            for i, c in enumerate(centerlines)
        ]
    )
    town = Town(
        name=name,
        centerlines=centerlines,
        widths=widths,
        lengths=lengths,
        junction=raw["junction"],
        succ=succ,
        pred=pred,
        lanes=lanes,
        lane_of=lane_of,
        stoplines=[],
        sign_lanelets=set(),
        light_groups=raw["light_groups"],
        polygons=polygons,
        _tree=shapely.STRtree(polygons),
        _points=cKDTree(np.concatenate(centerlines)),
        _point_lanelet=owner,
    )
    town.stoplines.extend(_stoplines(town, raw["stoplines"]))
    for item in raw["stoplines"]:
        if item["agent_type"] in ("yield_sign", "stop_sign", "yield", "stop-sign"):
            town.sign_lanelets.update(town.containing((item["x"], item["y"])))
    town.sign_lanelets.update(
        sl.lanelet for sl in town.stoplines if sl.kind in ("yield_sign", "stop_sign")
    )
    return town


def _bound_distance(points: np.ndarray, bound: np.ndarray) -> np.ndarray:
    """(N,) distance of each point to the polyline ``bound``."""
    if len(bound) < 2:
        return np.full(len(points), 1.75)
    return shapely.distance(shapely.points(points), shapely.LineString(bound))


def _stoplines(town: Town, raw: list[dict[str, Any]]) -> list[Stopline]:
    """Each stop line attached to the non-junction lanelet ending at it, heading its way."""
    kinds = {"traffic-light": "traffic_light", "stop-sign": "stop_sign", "yield": "yield_sign"}
    ends = np.array([c[-1] for c in town.centerlines])
    out = []
    for item in raw:
        kind = kinds.get(item["agent_type"], item["agent_type"])
        if kind not in ("traffic_light", "stop_sign", "yield_sign"):
            continue
        xy = np.array([item["x"], item["y"]], dtype=np.float64)
        d = np.linalg.norm(ends - xy, axis=1)
        for i in np.argsort(d)[:6]:
            if d[i] > _STOPLINE_REACH:
                break
            yaw = float(town.yaw_at(int(i), len(town.centerlines[i]) - 2))
            if not town.junction[i] and abs(wrap(yaw - float(item["orientation"]))) < 0.5:
                out.append(
                    Stopline(kind, str(item["actor_id"]), int(i), (float(xy[0]), float(xy[1])))
                )
                break
    return out


# --------------------------------------------------------------------------- topology
@functools.cache
def merge_partners(town: Town, lanelet: int) -> list[int]:
    """The lanelets merging with ``lanelet``: the same successor, ends within 20 degrees."""
    c = town.centerlines[lanelet]
    yaw = math.atan2(*(c[-1] - c[-2])[::-1])
    out = []
    for succ in town.succ[lanelet]:
        for j in town.pred[succ]:
            if j == lanelet:
                continue
            cj = town.centerlines[j]
            if abs(wrap(math.atan2(*(cj[-1] - cj[-2])[::-1]) - yaw)) < math.radians(20):
                out.append(j)
    return out


@functools.cache
def turn(town: Town, lanelet: int) -> float:
    """How much ``lanelet`` turns from start to end, rad (absolute; a stub: the one before)."""
    c = town.centerlines[lanelet]
    if len(c) < 3:
        # a stub: the turn of the lanelet before it
        return turn(town, town.pred[lanelet][0]) if town.pred[lanelet] else 0.0
    a, b = c[1] - c[0], c[-1] - c[-2]
    return abs(float(wrap(math.atan2(b[1], b[0]) - math.atan2(a[1], a[0]))))


@functools.cache
def signed(town: Town, lanelet: int) -> bool:
    """Whether a yield or stop sign stands on the lanelet or the one before it."""
    return any(k in town.sign_lanelets for k in (lanelet, *town.pred[lanelet]))


def gives_way(town: Town, mine: int, foe: int) -> bool:
    """Whether traffic on ``mine`` gives way to ``foe`` where they merge.

    The branch with a yield or stop sign gives way to one without; with signs on neither
    (or both), the branch turning more (by over 10 degrees) gives way; else a fixed
    order (the higher lanelet index), so exactly one of two branches gives way.
    """
    a, b = signed(town, mine), signed(town, foe)
    if a != b:
        return a
    ta, tb = turn(town, mine), turn(town, foe)
    if abs(ta - tb) > math.radians(10):
        return ta > tb
    return mine > foe  # a fixed order for symmetric merges


def straight_on(town: Town, start: int, length: float) -> list[int]:
    """Lanelets from ``start`` on, each time the successor turning least, for ``length`` m."""
    out = [start]
    total = float(town.lengths[start])
    while total < length and town.succ[out[-1]]:
        nxt = min(town.succ[out[-1]], key=lambda j: (turn(town, j), j))
        if nxt in out:
            break
        out.append(nxt)
        total += float(town.lengths[nxt])
    return out


def back_from(town: Town, lanelet: int, length: float) -> list[int]:
    """Lanelets leading to ``lanelet`` (each time the one turning least), ``length`` m."""
    out = [lanelet]
    total = 0.0
    while total < length and town.pred[out[0]]:
        prev = min(town.pred[out[0]], key=lambda j: (turn(town, j), j))
        if prev in out:
            break
        out.insert(0, prev)
        total += float(town.lengths[prev])
    return out
