"""What the planner perceives in highway-env: lane centerlines, agents, ego state, goal.

:func:`observe` builds the model inputs of the current frame of a live environment
(exactly what :func:`.data.generate_episode` stores for a frame, minus the future labels);
:class:`Perception` says how it errs. Lanes are highway-env's lane segments joined into
continuous lanes (:func:`lane_chains`), each cropped around the ego's projection
(:func:`perceive_lanes`). Agents are the other vehicles *and* the static ``road.objects``
(:func:`perceivable`). Everything is converted to the ego frame (:mod:`.frames`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from highway_env.road.lane import AbstractLane, StraightLane
from highway_env.road.road import RoadNetwork
from highway_env.vehicle.kinematics import Vehicle

from ...samples import MAX_AGENTS, MAX_LANES, POINTS
from .frames import heading_to_ego, vector_to_ego, world_to_ego

__all__ = [
    "GOAL_DISTANCE",
    "PerceivedLanes",
    "Perception",
    "lane_chains",
    "observe",
    "observe_frame",
    "perceivable",
    "perceive_lanes",
    "route_goal",
]

GOAL_DISTANCE = 40.0
"""Goal point distance along the route ahead of the ego, metres."""

LaneIndex = tuple[str, str, int]


def route_goal(env: gym.Env, distance: float = GOAL_DISTANCE) -> np.ndarray:
    """The point ``distance`` metres ahead along the ego's route, in the ego frame.

    Walks from the ego's projection on the nearest lane of ``pgs_route`` (the nearest lane
    of the network when there is no route) through the following lanes of the route (the
    road's own continuation without route); stops at the end of the last lane.

    Returns:
        (2,) float64 goal point in the ego frame.
    """
    u: Any = env.unwrapped
    network: RoadNetwork = u.road.network
    ego = u.vehicle
    route = getattr(u, "pgs_route", None)
    if route:
        candidates = []
        for step in route:
            ids = [step[2]] if step[2] is not None else range(len(network.graph[step[0]][step[1]]))
            candidates += [(step[0], step[1], i) for i in ids]
        current = min(candidates, key=lambda li: network.get_lane(li).distance(ego.position))
        pos = next(i for i, st in enumerate(route) if st[:2] == current[:2])
        remaining_route = list(route[pos + 1 :])
    else:
        current = network.get_closest_lane_index(ego.position, ego.heading)
        remaining_route = []
    lane = network.get_lane(current)
    s = float(np.clip(lane.local_coordinates(ego.position)[0], 0.0, lane.length))
    left = float(distance)
    for _ in range(64):
        if s + left <= lane.length:
            break
        left -= lane.length - s
        end = lane.position(lane.length, 0.0)
        nxt = network.next_lane(current, route=remaining_route, position=end)
        if nxt == current or nxt[:2] == current[:2]:
            left = 0.0
            s = lane.length
            break
        current, lane, s = nxt, network.get_lane(nxt), 0.0
    return world_to_ego(lane.position(s + left, 0.0), ego.position, ego.heading)


@dataclass(frozen=True)
class Perception:
    """What the simulated perception sees and how it errs.

    Attributes:
        point_std: Gaussian jitter of every centerline point, metres.
        drop_prob: probability that a lane is not perceived.
        spurious_rate: mean number (Poisson) of spurious lanes per frame: copies of a
            perceived lane shifted sideways by 0.6-1.5 lane widths.
        lane_back: centerline crop behind the ego's projection, metres.
        lane_ahead: centerline crop ahead of the ego's projection, metres.
        lane_range: centerline points farther than this from the ego are masked, metres.
        agent_range: agents farther than this are not perceived, metres.
    """

    point_std: float = 0.1
    drop_prob: float = 0.05
    spurious_rate: float = 0.2
    lane_back: float = 10.0
    lane_ahead: float = 60.0
    lane_range: float = 70.0
    agent_range: float = 80.0

    @classmethod
    def exact(cls) -> Perception:
        """Perception without errors (same crops and ranges)."""
        return cls(point_std=0.0, drop_prob=0.0, spurious_rate=0.0)


def _close(a: np.ndarray, b: np.ndarray, tol: float = 0.5) -> bool:
    return bool(np.linalg.norm(a - b) < tol)


def lane_chains(network: RoadNetwork) -> list[list[LaneIndex]]:
    """Groups lane segments into continuous lanes.

    Segment A continues into B when B starts where A ends with the same direction, B is
    A's only such successor and A is B's only such predecessor. Every segment belongs to
    exactly one chain. Cached on the network object.

    Returns:
        Chains of lane indices, each in driving order.
    """
    cached = getattr(network, "_pgs_chains", None)
    if cached is not None:
        return cached
    lanes = network.lanes_dict()
    ends = {k: (ln.position(ln.length, 0.0), ln.heading_at(ln.length)) for k, ln in lanes.items()}
    starts = {k: (ln.position(0.0, 0.0), ln.heading_at(0.0)) for k, ln in lanes.items()}

    def joins(a: LaneIndex, b: LaneIndex) -> bool:
        (pa, ha), (pb, hb) = ends[a], starts[b]
        return _close(pa, pb) and abs(float(heading_to_ego(hb, ha))) < math.radians(30)

    succ: dict[LaneIndex, list[LaneIndex]] = {k: [] for k in lanes}
    pred: dict[LaneIndex, list[LaneIndex]] = {k: [] for k in lanes}
    for a in lanes:
        for to, group in network.graph.get(a[1], {}).items():
            for i in range(len(group)):
                b = (a[1], to, i)
                if b != a and joins(a, b):
                    succ[a].append(b)
                    pred[b].append(a)
    link = {a: s[0] for a, s in succ.items() if len(s) == 1 and len(pred[s[0]]) == 1}
    linked_to = set(link.values())
    chains: list[list[LaneIndex]] = []
    seen: set[LaneIndex] = set()
    heads = [k for k in lanes if k not in linked_to] + list(lanes)  # then cycles
    for head in heads:
        if head in seen:
            continue
        chain = [head]
        seen.add(head)
        while chain[-1] in link and link[chain[-1]] not in seen:
            chain.append(link[chain[-1]])
            seen.add(chain[-1])
        chains.append(chain)
    network._pgs_chains = chains  # per-network cache (highway-env objects are untyped)
    return chains


def _crop_chain(
    network: RoadNetwork, chain: list[LaneIndex], xy: np.ndarray, back: float, ahead: float
) -> tuple[np.ndarray, float]:
    """POINTS world points of ``chain`` around the projection of ``xy``.

    From ``back`` metres behind to ``ahead`` metres past it, clipped to the chain; also the
    distance of ``xy`` to the chain (``lane.distance``).
    """
    segs = [network.get_lane(k) for k in chain]
    lengths = np.array([ln.length for ln in segs])
    offsets = np.concatenate([[0.0], np.cumsum(lengths)])
    dists = [ln.distance(xy) for ln in segs]
    j = int(np.argmin(dists))
    s_local = float(np.clip(segs[j].local_coordinates(xy)[0], 0.0, lengths[j]))
    s = offsets[j] + s_local
    total = offsets[-1]
    grid = np.linspace(max(0.0, s - back), min(total, s + ahead), POINTS)
    seg_of = np.clip(np.searchsorted(offsets, grid, side="right") - 1, 0, len(segs) - 1)
    pts = np.empty((POINTS, 2))
    for i in np.unique(seg_of):
        at = seg_of == i
        lane = segs[i]
        if type(lane) is StraightLane:
            # StraightLane.position(s, 0) for every point at once, the same float operations
            # (start + s * direction, then + 0 * direction_lateral) elementwise
            longitudinal = (grid[at] - offsets[i])[:, None]
            pts[at] = lane.start + longitudinal * lane.direction + 0.0 * lane.direction_lateral
        else:
            pts[at] = [lane.position(float(g - offsets[i]), 0.0) for g in grid[at]]
    return pts, float(dists[j])


@dataclass
class PerceivedLanes:
    """Centerlines of one frame in the ego frame, before padding.

    Attributes:
        points: (N, POINTS, 2) centerlines, ego frame.
        point_mask: (N, POINTS) points within the perception range.
        chains: (N,) the lane chain of each polyline (its segments' lane indices), None for
            a spurious lane.
    """

    points: np.ndarray
    point_mask: np.ndarray
    chains: list[list[LaneIndex] | None]


def perceive_lanes(
    env: gym.Env, perception: Perception, rng: np.random.Generator | None = None
) -> PerceivedLanes:
    """The (noisy) centerlines around the ego, nearest first, at most :data:`MAX_LANES`."""
    u: Any = env.unwrapped
    network: RoadNetwork = u.road.network
    ego = u.vehicle
    rng = rng if rng is not None else np.random.default_rng(0)
    items: list[tuple[float, np.ndarray, np.ndarray, list[LaneIndex] | None]] = []
    reach = perception.lane_range + perception.lane_back + perception.lane_ahead
    for chain in lane_chains(network):
        world, dist = _crop_chain(
            network, chain, ego.position, perception.lane_back, perception.lane_ahead
        )
        if dist > reach:
            continue
        pts = world_to_ego(world, ego.position, ego.heading)
        norm = np.linalg.norm(pts, axis=-1)
        mask = norm <= perception.lane_range
        if not mask.any():
            continue
        items.append((float(norm[mask].min()), pts, mask, chain))
    if perception.drop_prob > 0:
        items = [it for it in items if rng.uniform() >= perception.drop_prob]
    n_spurious = int(rng.poisson(perception.spurious_rate)) if perception.spurious_rate > 0 else 0
    for _ in range(n_spurious):
        if not items:
            break
        _, pts, mask, _ = items[int(rng.integers(len(items)))]
        direction = np.gradient(pts, axis=0)
        normal = np.stack([-direction[:, 1], direction[:, 0]], axis=-1)
        normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-6)
        shift = rng.choice([-1.0, 1.0]) * rng.uniform(0.6, 1.5) * AbstractLane.DEFAULT_WIDTH
        ghost = pts + shift * normal
        gmask = mask & (np.linalg.norm(ghost, axis=-1) <= perception.lane_range)
        if gmask.any():
            dmin = float(np.linalg.norm(ghost[gmask], axis=-1).min())
            items.append((dmin, ghost, gmask, None))
    items.sort(key=lambda it: it[0])
    items = items[:MAX_LANES]
    if items:
        points = np.stack([it[1] for it in items])
        point_mask = np.stack([it[2] for it in items])
    else:
        points = np.zeros((0, POINTS, 2))
        point_mask = np.zeros((0, POINTS), dtype=bool)
    if perception.point_std > 0 and len(items):
        points = points + rng.normal(0.0, perception.point_std, size=points.shape)
    return PerceivedLanes(points, point_mask, [it[3] for it in items])


def perceivable(road: Any, ego: Any) -> list[Any]:
    """What perception can see: the other vehicles, then the static ``road.objects``.

    highway-env keeps obstacles (the closed end of the merge ramp) in ``road.objects``,
    apart from ``road.vehicles``; both are agents to the planner (an object moves at 0 m/s).
    """
    objects = [o for o in getattr(road, "objects", []) if getattr(o, "collidable", True)]
    return [v for v in road.vehicles if v is not ego] + objects


def _velocity(v: Any) -> np.ndarray:
    vel = getattr(v, "velocity", None)
    if vel is None:
        vel = float(v.speed) * np.array([math.cos(v.heading), math.sin(v.heading)])
    return np.asarray(vel, dtype=float)


def _ego_kinematics(vehicle: Vehicle) -> tuple[float, float, float]:
    """(speed, yaw rate counter-clockwise, acceleration) from the bicycle model's action."""
    action = getattr(vehicle, "action", None) or {}
    steering = float(action.get("steering", 0.0))
    beta = math.atan(0.5 * math.tan(steering))
    yaw_rate_world = vehicle.speed * math.sin(beta) / (vehicle.LENGTH / 2)
    return float(vehicle.speed), -yaw_rate_world, float(action.get("acceleration", 0.0))


def observe_frame(
    env: gym.Env, perception: Perception, rng: np.random.Generator | None
) -> tuple[dict[str, np.ndarray], list[int], PerceivedLanes]:
    """:func:`observe`, with the ``id`` of each perceived agent (slot order) and the lanes.

    The ids let the data generator cut each agent's future from the log.
    """
    u: Any = env.unwrapped
    ego = u.vehicle
    lanes = perceive_lanes(env, perception, rng)
    n = len(lanes.chains)
    centerlines = np.zeros((MAX_LANES, POINTS, 2), dtype=np.float32)
    point_mask = np.zeros((MAX_LANES, POINTS), dtype=bool)
    centerlines[:n] = lanes.points
    point_mask[:n] = lanes.point_mask
    centerlines[~point_mask] = 0.0

    others = perceivable(u.road, ego)
    agent_states = np.zeros((MAX_AGENTS, 7), dtype=np.float32)
    agent_mask = np.zeros((MAX_AGENTS,), dtype=bool)
    ids: list[int] = []
    if others:
        # Every agent at once, elementwise, with the float operations of the one-agent
        # conversions (np.linalg.norm of a 2-vector is sqrt(dx * dx + dy * dy)).
        offset = np.array([v.position for v in others], dtype=np.float64) - ego.position
        dist = np.sqrt(offset[:, 0] * offset[:, 0] + offset[:, 1] * offset[:, 1])
        order = [i for i in np.argsort(dist, kind="stable") if dist[i] <= perception.agent_range]
        order = order[:MAX_AGENTS]
        if order:
            seen = [others[i] for i in order]
            n = len(seen)
            xy = vector_to_ego(offset[order], ego.heading)
            vel = vector_to_ego(np.array([_velocity(v) for v in seen]), ego.heading)
            h = heading_to_ego(np.array([v.heading for v in seen], dtype=np.float64), ego.heading)
            size = np.array([(v.LENGTH, v.WIDTH) for v in seen], dtype=np.float64)
            agent_states[:n] = np.stack(
                [xy[:, 0], xy[:, 1], h, size[:, 0], size[:, 1], vel[:, 0], vel[:, 1]], axis=-1
            )
            agent_mask[:n] = True
            ids = [id(v) for v in seen]

    speed, yaw_rate, acc = _ego_kinematics(ego)
    lane = ego.lane
    s = lane.local_coordinates(ego.position)[0] if lane is not None else 0.0
    width = float(lane.width_at(s)) if lane is not None else AbstractLane.DEFAULT_WIDTH
    sample: dict[str, np.ndarray] = {
        "centerlines": centerlines,
        "lane_mask": np.asarray(point_mask.any(axis=1)),
        "point_mask": point_mask,
        "agent_states": agent_states,
        "agent_mask": agent_mask,
        "ego_state": np.array([speed, yaw_rate, acc, width], dtype=np.float32),
        "ego_size": np.array([ego.LENGTH, ego.WIDTH], dtype=np.float32),
        "command": np.array(getattr(u, "pgs_command", 0), dtype=np.int64),
        "goal": route_goal(env).astype(np.float32),
    }
    return sample, ids, lanes


def observe(
    env: gym.Env,
    perception: Perception | None = None,
    rng: np.random.Generator | None = None,
) -> dict[str, np.ndarray]:
    """The model inputs of the current frame of a live environment (no futures).

    Exactly what :func:`.data.generate_episode` stores for a frame, minus the future
    labels and bookkeeping (``ego_future*``, ``agent_future*``, ``scenario``, ``seed``,
    ``frame``). numpy arrays; :func:`examples.vad_like.samples.to_tensors` makes tensors.

    Args:
        env: an environment from :func:`make_env`.
        perception: perception errors and ranges (default: :class:`Perception` ()).
        rng: randomness of the perception errors (default: a fixed generator).

    Returns:
        dict with ``centerlines`` (MAX_LANES, POINTS, 2), ``lane_mask`` (MAX_LANES,),
        ``point_mask`` (MAX_LANES, POINTS), ``agent_states`` (MAX_AGENTS, 7),
        ``agent_mask`` (MAX_AGENTS,), ``ego_state`` (4,), ``ego_size`` (2,),
        ``command`` (), ``goal`` (2,).
    """
    return observe_frame(env, perception if perception is not None else Perception(), rng)[0]
