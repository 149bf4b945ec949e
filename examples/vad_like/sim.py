"""highway-env glue: building scenario environments and reading perception from them.

Frames. highway-env draws its world with y pointing *down* (a positive lateral offset is
to the right of travel, headings turn clockwise on screen). Everything this example hands
to the model and to :mod:`pgs_supervision` is in the library's right-handed **ego frame**,
and exactly one function converts, :func:`world_to_ego`::

        y (left)
        ^
        |      ego at the origin, heading 0 along +x
        +-----> x (forward)

Typical use::

    env = make_env(scenario_by_name("highway"), seed=0)      # IDM expert ego
    sample = observe(env)                                    # model inputs, no futures
    env.unwrapped.step(None)                                 # +0.5 s (2 Hz frames)

``make_env(..., for_control=True)`` keeps the environment's own ego under a
``ContinuousAction`` (normalised [acceleration, steering]) for a closed-loop runner; the
same :func:`observe` builds its model inputs.

Note: creating ``intersection-v0`` rewrites class attributes of ``IDMVehicle`` for the
whole process; :func:`make_env` restores the defaults before building any environment, so
environments made one after another behave as if each had its own process (do not step
two environments of different kinds in an interleaved way in one process).

:func:`make_env` also installs :mod:`examples.vad_like.fast_highway` (exact, faster copies
of highway-env's hottest small-vector functions: the same episodes, bit for bit, in about
half the time).
"""

from __future__ import annotations

import copy
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import gymnasium as gym
import highway_env  # noqa: F401  (registers the environments)
import numpy as np
from highway_env.road.lane import AbstractLane, StraightLane
from highway_env.road.road import RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from . import fast_highway
from .dataset import COMMANDS, MAX_AGENTS, MAX_LANES, POINTS
from .scenarios import ExpertNoise, Scenario, executed_offset, noise_phase

__all__ = [
    "COMMANDS",
    "EXPERT_RANGE",
    "GOAL_DISTANCE",
    "MAX_AGENTS",
    "MAX_LANES",
    "POINTS",
    "ExpertIDM",
    "PerceivedLanes",
    "Perception",
    "StartPerturbation",
    "drive_copy",
    "ego_vehicle",
    "expert_branch",
    "heading_to_ego",
    "lane_chains",
    "make_env",
    "observe",
    "perceivable",
    "perceive_lanes",
    "restore_idm_defaults",
    "route_goal",
    "vector_to_ego",
    "world_to_ego",
]

EXPERT_RANGE = 80.0
"""How far the expert ego sees other vehicles and objects, metres (= the agent range of
:class:`Perception`, so every decision of the expert has its cause among the inputs)."""

GOAL_DISTANCE = 40.0
"""Goal point distance along the route ahead of the ego, metres."""

LaneIndex = tuple[str, str, int]

# Snapshot of IDMVehicle's class-level parameters before any environment rewrites them.
_IDM_DEFAULTS = {k: v for k, v in vars(IDMVehicle).items() if k.isupper()}


def restore_idm_defaults() -> None:
    """Resets ``IDMVehicle``'s class attributes to their import-time values."""
    for key, value in _IDM_DEFAULTS.items():
        setattr(IDMVehicle, key, value)


# ----------------------------------------------------------------------------- frames
def world_to_ego(xy: np.ndarray, ego_xy: np.ndarray, ego_heading: float) -> np.ndarray:
    """Converts highway-env world points to the right-handed ego frame.

    Flips y (highway-env is y-down), then translates to the ego centre and rotates so the
    ego heading is 0: x forward, y left.

    Args:
        xy: (..., 2) world points (highway-env frame), metres.
        ego_xy: (2,) ego centre in the world frame.
        ego_heading: ego heading in highway-env's convention (clockwise on screen), rad.

    Returns:
        (..., 2) float64 points in the ego frame.
    """
    d = np.asarray(xy, dtype=np.float64) - np.asarray(ego_xy, dtype=np.float64)
    return vector_to_ego(d, ego_heading)


def vector_to_ego(v: np.ndarray, ego_heading: float) -> np.ndarray:
    """Converts world vectors (offsets, velocities) to the ego frame (no translation).

    Shape:
        v (..., 2) -> (..., 2).
    """
    v = np.asarray(v, dtype=np.float64)
    h = -ego_heading  # right-handed heading of the ego
    c, s = math.cos(h), math.sin(h)
    x, y = v[..., 0], -v[..., 1]
    return np.stack([c * x + s * y, -s * x + c * y], axis=-1)


def heading_to_ego(heading: np.ndarray | float, ego_heading: float) -> np.ndarray:
    """World headings (highway-env convention) to ego-frame headings, wrapped to [-pi, pi)."""
    h = -(np.asarray(heading, dtype=np.float64) - ego_heading)
    return (h + math.pi) % (2.0 * math.pi) - math.pi


# ------------------------------------------------------------------------ environments
def ego_vehicle(env: gym.Env) -> Vehicle:
    """The ego (first controlled) vehicle of ``env``."""
    u: Any = env.unwrapped
    return u.vehicle


def _base_config(scenario: Scenario, for_control: bool) -> dict[str, Any]:
    config: dict[str, Any] = {
        "simulation_frequency": scenario.sim_hz,
        "policy_frequency": 2,
        "observation": {"type": "Kinematics", "vehicles_count": 5},
        "duration": 1e6,  # episode length is the caller's business
        "offscreen_rendering": True,
    }
    if for_control:
        config["action"] = {"type": "ContinuousAction"}
    config.update(scenario.config)
    if scenario.destinations:
        config.pop("destination", None)
    return config


class _NoObservation:
    """An observation type that observes nothing.

    Every ``env.unwrapped.step`` asks the observation type for an observation; the
    planner's inputs come from :func:`observe` instead, and highway-env's ``Kinematics``
    observation (a pandas frame per step) cost about 15 % of a model's closed-loop
    episode and a quarter of data generation.
    It only reads the road, so leaving it out changes no episode (``tests/examples``
    checks an episode against the ``Kinematics`` one).
    """

    _EMPTY = np.zeros(0, dtype=np.float32)

    def space(self) -> gym.spaces.Box:
        return gym.spaces.Box(-np.inf, np.inf, shape=(0,), dtype=np.float32)

    def observe(self) -> np.ndarray:
        return self._EMPTY


def _seeded_choices(scenario: Scenario, seed: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), 0xE60])


def make_env(
    scenario: Scenario,
    seed: int,
    *,
    for_control: bool = False,
    config: Mapping[str, Any] | None = None,
    noise: ExpertNoise | None = None,
    perturb: StartPerturbation | None = None,
    sensing_range: float | None = EXPERT_RANGE,
    env_observation: bool = False,
) -> gym.Env:
    """Builds and resets the environment of ``scenario`` for episode ``seed``.

    The episode is a deterministic function of ``(scenario, seed)``. By default the ego is
    replaced right after ``reset`` by an ``IDMVehicle`` (IDM + MOBIL) expert that follows
    the scenario's route. With ``for_control=True`` the ego is the environment's own
    vehicle under a ``ContinuousAction``, started in the same place, for a closed-loop
    runner to drive. Either way ``env.unwrapped`` carries ``pgs_route`` (the planned lane
    route, or None to follow the road), ``pgs_command`` (index into :data:`COMMANDS`) and
    ``pgs_scenario``; step it with ``env.unwrapped.step(action)`` (``None`` for the expert),
    one call = 0.5 s.

    Args:
        scenario: the scenario.
        seed: episode seed (``reset(seed=seed)``; the obstacle, ramp start and exit are
            drawn from it too).
        for_control: leave the ego to an external ``ContinuousAction`` controller.
        config: further highway-env configuration overrides.
        noise: expert noise the expert *executes* (:class:`ExpertIDM`; default clean).
        perturb: a random start offset of the ego (lateral, heading, speed) drawn from
            the seed, for recovery data (None: none). Applies to either kind of ego.
        sensing_range: the expert sees other vehicles and objects only within this
            distance (metres, default :data:`EXPERT_RANGE` = the perception's agent range);
            None: unlimited (highway-env's own IDM/MOBIL).
        env_observation: keep highway-env's own ``Kinematics`` observation, computed on
            every step (default False: nothing reads it; the planner's inputs come from
            :func:`observe`).
    """
    fast_highway.install()
    restore_idm_defaults()
    cfg = _base_config(scenario, for_control)
    rng = _seeded_choices(scenario, seed)
    destination = None
    if scenario.destinations:
        destination = scenario.destinations[int(rng.integers(len(scenario.destinations)))]
        if scenario.env_id.startswith("intersection"):
            cfg["destination"] = destination
    if config:
        cfg.update(config)
    env = (
        _control_class(scenario.env_id)(config=cfg)
        if for_control
        else gym.make(scenario.env_id, config=cfg)
    )
    env.reset(seed=int(seed))
    u: Any = env.unwrapped
    if not env_observation:
        u.observation_type = _NoObservation()
    road = u.road
    old = u.vehicle

    if scenario.ego_lane is not None:
        lane = road.network.get_lane(scenario.ego_lane)
        lo, hi = scenario.ego_longitudinal
        s = float(rng.uniform(lo, hi))
        position, heading, speed = lane.position(s, 0.0), lane.heading_at(s), scenario.ego_speed
        lane_index: LaneIndex | None = scenario.ego_lane
        # The environment's own ego becomes ordinary traffic; vehicles too close go.
        traffic = IDMVehicle(road, old.position.copy(), old.heading, old.speed)
        road.vehicles[road.vehicles.index(old)] = traffic
        road.vehicles = [
            v for v in road.vehicles if v is old or np.linalg.norm(v.position - position) > 15.0
        ]
    else:
        position, heading, speed = old.position.copy(), old.heading, old.speed
        lane_index = old.lane_index

    if scenario.extra_vehicles and scenario.extra_lanes:
        _add_traffic(road, scenario, rng, position)

    if perturb is not None and lane_index is not None:
        position, heading, speed = perturb.apply(road, lane_index, position, heading, speed, seed)
    if for_control:
        if scenario.ego_lane is None and perturb is None:
            ego = old
        else:
            ego = u.action_type.vehicle_class(road, np.array(position, dtype=float), heading, speed)
    else:
        ego = ExpertIDM(
            road,
            np.array(position, dtype=float),
            heading,
            speed,
            target_lane_index=lane_index,
            target_speed=speed,
        )
        ego.sensing_range = sensing_range
        ego.noise = noise if noise is not None else ExpertNoise()
        ego.noise_phase = noise_phase(seed)
    if ego is not old:
        if old in road.vehicles:
            road.vehicles[road.vehicles.index(old)] = ego
        else:
            road.vehicles.append(ego)
        u.controlled_vehicles = [ego]

    start_lane = road.network.get_closest_lane_index(ego.position, ego.heading)
    route: list[tuple[str, str, int | None]] | None = None
    if destination is not None:
        path = road.network.shortest_path(start_lane[1], destination)
        route = [start_lane] + [(path[i], path[i + 1], None) for i in range(len(path) - 1)]
        if isinstance(ego, IDMVehicle):
            ego.route = list(route)
    if scenario.obstacle is not None:
        _add_obstacle(road, scenario, rng, ego, start_lane)
    if isinstance(ego, IDMVehicle):
        ego.target_lane_index = start_lane
    u.pgs_route = route
    u.pgs_command = _route_command(road.network, start_lane, route)
    u.pgs_scenario = scenario
    return env


def expert_branch(
    env: Any,
    steps: int,
    *,
    target_speed: float,
    sensing_range: float | None = EXPERT_RANGE,
) -> tuple[np.ndarray, bool]:
    """The clean expert's next ``steps`` policy steps (0.5 s each) from ``env``'s ego state.

    The whole simulator is copied (``copy.deepcopy``, its random state included); in the
    copy the ego, whatever drives it (a closed-loop controller, a noisy expert), becomes a
    clean :class:`ExpertIDM` at the same position, heading and speed, heading for the
    nearest lane's centre and, when the episode has a route (``pgs_route``), its
    destination. ``env`` itself is not touched. This is the labelling step of DAgger:
    the expert's answer in a state the model drove to. A fresh expert has no lane change
    under way (it heads for the nearest lane); to keep a noisy expert's own intentions
    and only switch its noise off, use the DART branch of
    :func:`examples.vad_like.dataset.generate_episode` (``relabel=True``) instead.

    Args:
        env: a :func:`make_env` environment (either kind), at any point of its episode.
        steps: policy steps to drive.
        target_speed: the expert's desired speed (its episode's, m/s).
        sensing_range: the expert's sensing range (:func:`make_env`'s).

    Returns:
        (steps, 2) world positions of the branch's ego after each step, and whether it
        crashed.
    """
    branch: Any = copy.deepcopy(env.unwrapped)
    # A closed-loop runner hooks its controller into ``road.step`` as an instance
    # attribute, a closure over the *original* road: drop it, or the branch would drive
    # the real episode.
    branch.road.__dict__.pop("step", None)
    road = branch.road
    old = branch.vehicle
    lane_index = road.network.get_closest_lane_index(old.position, old.heading)
    ego = ExpertIDM(
        road,
        np.array(old.position, dtype=float),
        float(old.heading),
        float(old.speed),
        target_lane_index=lane_index,
        target_speed=float(target_speed),
    )
    ego.sensing_range = sensing_range
    route = getattr(branch, "pgs_route", None)
    if route:
        path = road.network.shortest_path(lane_index[1], route[-1][1])
        ego.route = [lane_index] + [(path[i], path[i + 1], None) for i in range(len(path) - 1)]
    road.vehicles[road.vehicles.index(old)] = ego
    branch.controlled_vehicles = [ego]
    return drive_copy(branch, steps)


def drive_copy(branch: Any, steps: int) -> tuple[np.ndarray, bool]:
    """Step a copied environment ``steps`` policy steps with no action; close it.

    Returns:
        (steps, 2) world positions of its ego after each step, and whether it crashed.
    """
    ego = branch.vehicle
    xy = np.zeros((steps, 2))
    crashed = False
    for j in range(steps):
        branch.step(None)
        xy[j] = ego.position
        crashed = crashed or bool(ego.crashed)
    branch.close()
    return xy, crashed


class _SensingRoad:
    """A view of a road whose ``neighbour_vehicles`` drops what is beyond ``reach``."""

    def __init__(self, road: Any, reach: float) -> None:
        self._road = road
        self._reach = float(reach)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._road, name)

    def neighbour_vehicles(self, vehicle: Any, lane_index: Any = None) -> tuple[Any, Any]:
        front, rear = self._road.neighbour_vehicles(vehicle, lane_index)
        far = self._reach

        def seen(v: Any) -> Any:
            if v is None or np.linalg.norm(v.position - vehicle.position) > far:
                return None
            return v

        return seen(front), seen(rear)


class ExpertIDM(IDMVehicle):
    """The expert ego: IDM + MOBIL with a limited sensing range and executed noise.

    * ``sensing_range`` (metres, None = unlimited): IDM and MOBIL see the preceding and
      following vehicles / objects only within this distance, the range within which
      :func:`observe` perceives agents, so the expert never reacts to what the model
      cannot see.
    * ``noise`` (:class:`~examples.vad_like.scenarios.ExpertNoise`): the lateral
      controller tracks the lane centre shifted by the noise offset
      (:func:`~examples.vad_like.scenarios.executed_offset`): a lateral oscillation and a
      drift to the outside of curves. The offset is *driven*, so it shows up in the
      inputs of later frames (lateral position relative to the lanes, heading), not only
      in the logged future.
    """

    sensing_range: float | None = None
    noise: ExpertNoise = ExpertNoise()
    noise_phase: float = 0.0
    clock: float = 0.0

    def act(self, action: Any = None) -> None:
        """IDM/MOBIL on a road view limited to ``sensing_range``."""
        if self.sensing_range is None:
            super().act(action)
            return
        road = self.road
        self.road = _SensingRoad(road, self.sensing_range)
        try:
            super().act(action)
        finally:
            self.road = road

    def step(self, dt: float) -> None:
        """Advance the noise clock, then the vehicle."""
        self.clock += dt
        super().step(dt)

    def noise_offset(self) -> float:
        """The commanded lateral offset now, metres, positive = left of travel."""
        if self.noise.clean:
            return 0.0
        lane = self.road.network.get_lane(self.target_lane_index)
        s = float(lane.local_coordinates(self.position)[0])
        ahead = s + max(float(self.speed), 1.0) * self.noise.drift_lookahead
        # counter-clockwise heading change of the lane over the look-ahead
        dheading = float(heading_to_ego(lane.heading_at(ahead), lane.heading_at(s)))
        return executed_offset(self.noise, self.clock, self.noise_phase, dheading)

    def steering_control(self, target_lane_index: Any) -> float:
        """highway-env's lane-centre controller, around the centre shifted by the noise."""
        if self.noise.clean:
            return float(super().steering_control(target_lane_index))
        target_lane = self.road.network.get_lane(target_lane_index)
        s, lat = target_lane.local_coordinates(self.position)
        # highway-env's lateral coordinate is positive to the right of travel (y down).
        lat = float(lat) + self.noise_offset()
        heading_next = target_lane.heading_at(s + self.speed * self.TAU_PURSUIT)
        speed = max(abs(float(self.speed)), 1e-2)
        heading_command = math.asin(float(np.clip(-self.KP_LATERAL * lat / speed, -1, 1)))
        heading_ref = heading_next + float(np.clip(heading_command, -math.pi / 4, math.pi / 4))
        error = (heading_ref - self.heading + math.pi) % (2 * math.pi) - math.pi
        rate = self.KP_HEADING * error
        slip = math.asin(float(np.clip(self.LENGTH / 2 / speed * rate, -1, 1)))
        steering = math.atan(2 * math.tan(slip))
        return float(np.clip(steering, -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE))


@dataclass(frozen=True)
class StartPerturbation:
    """A seeded start offset of the ego, so the data holds recovery manoeuvres (DART-style).

    The expert starts off the lane centre, turned and at another speed, and drives back;
    its future labels are those corrections, the states a learner drifts into in closed
    loop (an alternative to DAgger that needs no model in the loop).

    Attributes:
        lateral: (max abs) lateral offset from the lane centre, metres.
        heading: (max abs) heading offset, rad.
        speed: (min, max) speed factor.
    """

    lateral: float = 1.0
    heading: float = 0.08
    speed: tuple[float, float] = (0.85, 1.1)

    def apply(
        self, road: Any, lane_index: Any, position: Any, heading: float, speed: float, seed: int
    ) -> tuple[np.ndarray, float, float]:
        """The perturbed (position, heading, speed), drawn from ``seed``."""
        rng = np.random.default_rng([int(seed), 0xDA27])
        lane = road.network.get_lane(lane_index)
        s, lat = lane.local_coordinates(np.asarray(position, dtype=float))
        lat = float(lat) + float(rng.uniform(-self.lateral, self.lateral))
        new_pos = lane.position(float(s), lat)
        new_heading = float(heading) + float(rng.uniform(-self.heading, self.heading))
        new_speed = float(speed) * float(rng.uniform(*self.speed))
        return np.asarray(new_pos, dtype=float), new_heading, new_speed


_CONTROL_CLASSES: dict[str, type] = {}


def _control_class(env_id: str) -> type:
    """The environment class of ``env_id`` with rewards that accept continuous actions.

    merge-v0 and roundabout-v0 compute a lane-change reward with ``action in [0, 2]``,
    which fails for a ``ContinuousAction`` array; rewards are not used here, so the
    subclass hands them a discrete no-op instead.
    """
    if env_id not in _CONTROL_CLASSES:
        from gymnasium.envs.registration import load_env_creator

        base: Any = load_env_creator(str(gym.spec(env_id).entry_point))

        def _rewards(self: Any, action: Any) -> Any:
            return base._rewards(self, 1 if isinstance(action, np.ndarray) else action)

        _CONTROL_CLASSES[env_id] = type(f"{base.__name__}Control", (base,), {"_rewards": _rewards})
    return _CONTROL_CLASSES[env_id]


def _add_traffic(road: Any, scenario: Scenario, rng: np.random.Generator, ego_xy: Any) -> None:
    occupied = [np.asarray(ego_xy, dtype=float)] + [v.position for v in road.vehicles]
    for _ in range(scenario.extra_vehicles):
        for _try in range(10):
            lane_index = scenario.extra_lanes[int(rng.integers(len(scenario.extra_lanes)))]
            lane = road.network.get_lane(lane_index)
            s = float(rng.uniform(0.0, lane.length * 0.8))
            xy = lane.position(s, 0.0)
            if all(np.linalg.norm(xy - p) > 15.0 for p in occupied):
                v = IDMVehicle(
                    road,
                    xy,
                    lane.heading_at(s),
                    float(rng.uniform(23.0, 29.0)),
                    target_lane_index=lane_index,
                )
                v.randomize_behavior()
                road.vehicles.append(v)
                occupied.append(xy)
                break


def _add_obstacle(
    road: Any, scenario: Scenario, rng: np.random.Generator, ego: Vehicle, lane_index: LaneIndex
) -> None:
    spec = scenario.obstacle
    assert spec is not None
    lane = road.network.get_lane(lane_index)
    s0 = lane.local_coordinates(ego.position)[0]
    s = s0 + float(rng.uniform(*spec.distance))
    stopped = bool(rng.uniform() < spec.stopped_prob)
    speed = 0.0 if stopped else float(rng.uniform(*spec.speed))
    xy = lane.position(s, 0.0)
    road.vehicles = [v for v in road.vehicles if v is ego or np.linalg.norm(v.position - xy) > 12.0]
    road.vehicles.append(Vehicle(road, xy, lane.heading_at(s), speed))


def _route_command(
    network: RoadNetwork,
    start: LaneIndex,
    route: Sequence[tuple[str, str, int | None]] | None,
) -> int:
    """Left / right / straight from the route's net heading change; follow without route."""
    if not route:
        return COMMANDS.index("follow")
    last = route[-1]
    end_lane = network.get_lane((last[0], last[1], last[2] if last[2] is not None else 0))
    start_lane = network.get_lane(start)
    h0 = start_lane.heading_at(start_lane.length)
    h1 = end_lane.heading_at(end_lane.length)
    turn = float(heading_to_ego(h1, h0))  # counter-clockwise positive = left
    if turn > math.radians(45):
        return COMMANDS.index("left")
    if turn < -math.radians(45):
        return COMMANDS.index("right")
    return COMMANDS.index("straight")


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


# -------------------------------------------------------------------------- perception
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


def _observe(
    env: gym.Env, perception: Perception, rng: np.random.Generator | None
) -> tuple[dict[str, np.ndarray], list[int], PerceivedLanes]:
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

    Exactly what :func:`examples.vad_like.dataset.generate` stores for a frame, minus the
    future labels and bookkeeping (``ego_future*``, ``agent_future*``, ``scenario``,
    ``seed``, ``frame``). numpy arrays; :func:`examples.vad_like.dataset.to_tensors` makes
    tensors.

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
    return _observe(env, perception if perception is not None else Perception(), rng)[0]
