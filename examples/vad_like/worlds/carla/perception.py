"""What the planner perceives in a CARLA town: lane centerlines, agents, ego state, goal.

Everything leaves CARLA's left-handed world frame here, through the library's own
adapters: the lanes through :func:`pgs_supervision.adapters.carla_map_centerlines` (each
lane of the town, consecutive lanelets joined, clipped to a window around the ego and
resampled to :data:`~examples.vad_like.samples.POINTS` points), the agents and the goal
through :func:`.driving.to_vehicle_frame` (the numpy form of
:func:`pgs_supervision.adapters.carla_to_library`). The sample is the library's ego frame:
the ego at the origin heading +x, y to its left (:mod:`examples.vad_like.samples`).

:class:`Perception` errs as highway-env's perception does (the same fields): point jitter,
dropped lanes, spurious lanes (a perceived lane shifted sideways by 0.6-1.5 lane widths).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from pgs_supervision.adapters import carla_map_centerlines

from ...samples import MAX_AGENTS, MAX_LANES, POINTS
from .driving import to_vehicle_frame
from .town import Town, wrap

__all__ = ["COMMAND", "GOAL_DISTANCE", "LANE_WIDTH", "Perception", "observe"]

GOAL_DISTANCE = 40.0
"""Goal point distance along the route ahead of the ego, metres."""

LANE_WIDTH = 3.5
"""The lane width where the ego is on no lanelet, and the spurious lanes' unit, metres."""

COMMAND: dict[str, int] = {
    "merge": 0,
    "overtake": 0,
    "cut_in": 0,
    "give_way": 0,
    "traffic_light": 3,
}
"""Each scenario's route command (index into :data:`examples.vad_like.samples.COMMANDS`):
follow the lane, or straight on through the junction."""


@dataclass(frozen=True)
class Perception:
    """What the simulated perception sees and how it errs.

    Attributes:
        point_std: Gaussian jitter of every centerline point, metres.
        drop_prob: probability that a lane is not perceived.
        spurious_rate: mean number (Poisson) of spurious lanes per frame.
        lane_back: the lane window's extent behind the ego, metres.
        lane_ahead: the lane window's extent ahead of the ego, metres.
        lane_side: the lane window's half width, metres.
        agent_range: agents farther than this are not perceived, metres.
    """

    point_std: float = 0.1
    drop_prob: float = 0.05
    spurious_rate: float = 0.2
    lane_back: float = 10.0
    lane_ahead: float = 60.0
    lane_side: float = 25.0
    agent_range: float = 60.0

    @classmethod
    def exact(cls) -> Perception:
        """Perception without errors (same window and range)."""
        return cls(point_std=0.0, drop_prob=0.0, spurious_rate=0.0)


@functools.cache
def _lane_boxes(town: Town) -> np.ndarray:
    """(L, 4) bounding boxes (x_min, y_min, x_max, y_max) of the town's lanes."""
    return np.array([[*p.min(axis=0), *p.max(axis=0)] for p in town.lane_polylines])


def _nearby_lanes(town: Town, xy: np.ndarray, reach: float) -> list[int]:
    """The lanes whose bounding box comes within ``reach`` metres of ``xy``."""
    box = _lane_boxes(town)
    dx = np.maximum(np.maximum(box[:, 0] - xy[0], xy[0] - box[:, 2]), 0.0)
    dy = np.maximum(np.maximum(box[:, 1] - xy[1], xy[1] - box[:, 3]), 0.0)
    return [int(i) for i in np.flatnonzero(dx * dx + dy * dy <= reach * reach)]


def _lanes(world: Any, p: Perception, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(MAX_LANES, POINTS, 2) centerlines in the ego frame, nearest first, and the mask."""
    town = world.town
    xy, yaw = world.xy[0], float(world.yaw[0])
    reach = math.hypot(max(p.lane_back, p.lane_ahead), p.lane_side)
    near = _nearby_lanes(town, xy, reach)
    polylines = [town.lane_polylines[i] for i in near]
    items: list[tuple[float, np.ndarray]] = []
    if polylines:
        lanes = carla_map_centerlines(
            polylines,
            torch.from_numpy(xy[None].astype(np.float64)),
            torch.tensor([math.degrees(yaw)], dtype=torch.float64),
            window=(-p.lane_back, p.lane_ahead, -p.lane_side, p.lane_side),
            num_points=POINTS,
            dtype=torch.float64,
        )
        pts = lanes.centerlines[0][lanes.lane_mask[0]].numpy()
        items = [(float(np.linalg.norm(line, axis=-1).min()), line) for line in pts]
    if p.drop_prob > 0:
        items = [it for it in items if rng.uniform() >= p.drop_prob]
    n_spurious = int(rng.poisson(p.spurious_rate)) if p.spurious_rate > 0 else 0
    for _ in range(n_spurious):
        if not items:
            break
        _, line = items[int(rng.integers(len(items)))]
        direction = np.gradient(line, axis=0)
        normal = np.stack([-direction[:, 1], direction[:, 0]], axis=-1)
        normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-6)
        shift = rng.choice([-1.0, 1.0]) * rng.uniform(0.6, 1.5) * LANE_WIDTH
        ghost = line + shift * normal
        items.append((float(np.linalg.norm(ghost, axis=-1).min()), ghost))
    items.sort(key=lambda it: it[0])
    items = items[:MAX_LANES]
    centerlines = np.zeros((MAX_LANES, POINTS, 2), dtype=np.float32)
    mask = np.zeros((MAX_LANES, POINTS), dtype=bool)
    if items:
        stacked = np.stack([it[1] for it in items])
        if p.point_std > 0:
            stacked = stacked + rng.normal(0.0, p.point_std, size=stacked.shape)
        centerlines[: len(items)] = stacked
        mask[: len(items)] = True
    return centerlines, mask


def _agents(world: Any, p: Perception) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """(MAX_AGENTS, 7) agent states in the ego frame, the mask, the vehicle indices."""
    xy, yaw = world.xy[0], float(world.yaw[0])
    states = np.zeros((MAX_AGENTS, 7), dtype=np.float32)
    mask = np.zeros((MAX_AGENTS,), dtype=bool)
    others = np.arange(1, len(world.v))
    if not len(others):
        return states, mask, []
    dist = np.linalg.norm(world.xy[others] - xy, axis=1)
    order = others[np.argsort(dist, kind="stable")]
    ids = [int(i) for i in order if dist[i - 1] <= p.agent_range][:MAX_AGENTS]
    if ids:
        local = to_vehicle_frame(world.xy[ids], xy, yaw)
        heading = -wrap(world.yaw[ids] - yaw)  # counter-clockwise, relative to the ego
        speed = world.v[ids]
        states[: len(ids)] = np.stack(
            [
                local[:, 0],
                local[:, 1],
                heading,
                world.size[ids, 0],
                world.size[ids, 1],
                speed * np.cos(heading),
                speed * np.sin(heading),
            ],
            axis=-1,
        )
        mask[: len(ids)] = True
    return states, mask, ids


def observe(
    world: Any, perception: Perception, rng: np.random.Generator
) -> tuple[dict[str, np.ndarray], list[int]]:
    """The planner's inputs of the world's current state, and the perceived vehicles.

    Args:
        world: a :class:`.world.CarlaWorld`.
        perception: the perception's errors and ranges.
        rng: the errors' random stream.

    Returns:
        The sample (:mod:`examples.vad_like.samples`, without the future labels) and the
        world's vehicle index of each agent slot.
    """
    centerlines, point_mask = _lanes(world, perception, rng)
    agents, agent_mask, ids = _agents(world, perception)
    xy, yaw = world.xy[0], float(world.yaw[0])
    lanelet = world.town.nearest_lanelet(xy, yaw)
    width = world.town.width_at(lanelet, xy) if lanelet >= 0 else LANE_WIDTH
    goal_xy, _ = world.route.at(world.route_s + GOAL_DISTANCE)
    accel = float(world.accel[0]) if len(world.accel) else 0.0
    sample = {
        "centerlines": centerlines,
        "lane_mask": point_mask.any(axis=1),
        "point_mask": point_mask,
        "agent_states": agents,
        "agent_mask": agent_mask,
        "ego_state": np.array([world.v[0], world.yaw_rate, accel, width], dtype=np.float32),
        "ego_size": world.size[0].astype(np.float32),
        "command": np.array(COMMAND.get(world.scenario, 0), dtype=np.int64),
        "goal": to_vehicle_frame(goal_xy, xy, yaw).astype(np.float32),
    }
    return sample, ids
