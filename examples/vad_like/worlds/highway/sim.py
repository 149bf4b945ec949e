"""highway-env environments per scenario, the executed-noise IDM/MOBIL expert, branches.

Typical use::

    env = make_env(scenario_by_name("highway"), seed=0)      # IDM expert ego
    sample = perception.observe(env)                         # model inputs, no futures
    env.unwrapped.step(None)                                 # +0.5 s (2 Hz frames)

``make_env(..., for_control=True)`` keeps the environment's own ego under a
``ContinuousAction`` (normalised [acceleration, steering]) for a closed-loop runner; the
same :func:`.perception.observe` builds its model inputs.

Note: creating ``intersection-v0`` rewrites class attributes of ``IDMVehicle`` for the
whole process; :func:`make_env` restores the defaults before building any environment, so
environments made one after another behave as if each had its own process (do not step
two environments of different kinds in an interleaved way in one process).

:func:`make_env` also installs :mod:`.fast_highway` (exact, faster copies of highway-env's
hottest small-vector functions: the same episodes, bit for bit, in about half the time).
"""

from __future__ import annotations

import copy
import math
import os
from collections.abc import Mapping, Sequence
from typing import Any

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import gymnasium as gym
import highway_env  # noqa: F401  (registers the environments)
import numpy as np
from gymnasium.envs.registration import load_env_creator
from highway_env.road.road import RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from ...noise import ExpertNoise, StartPerturbation, executed_offset, noise_phase
from ...samples import COMMANDS
from . import fast_highway
from .frames import heading_to_ego
from .scenarios import Scenario

__all__ = [
    "EXPERT_RANGE",
    "ExpertIDM",
    "drive_copy",
    "ego_vehicle",
    "expert_branch",
    "make_env",
    "perturb_start",
    "restore_idm_defaults",
]

EXPERT_RANGE = 80.0
"""How far the expert ego sees other vehicles and objects, metres (= the agent range of
:class:`.perception.Perception`, so every decision of the expert has its cause among the
inputs)."""

LaneIndex = tuple[str, str, int]

# Snapshot of IDMVehicle's class-level parameters before any environment rewrites them.
_IDM_DEFAULTS = {k: v for k, v in vars(IDMVehicle).items() if k.isupper()}


def restore_idm_defaults() -> None:
    """Resets ``IDMVehicle``'s class attributes to their import-time values."""
    for key, value in _IDM_DEFAULTS.items():
        setattr(IDMVehicle, key, value)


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
    planner's inputs come from :func:`.perception.observe` instead, and highway-env's ``Kinematics``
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
            :func:`.perception.observe`).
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
        position, heading, speed = perturb_start(
            perturb, road, lane_index, position, heading, speed, seed
        )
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
    :func:`.data.generate_episode` (``relabel=True``) instead.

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
      :func:`.perception.observe` perceives agents, so the expert never reacts to what the model
      cannot see.
    * ``noise`` (:class:`~examples.vad_like.noise.ExpertNoise`): the lateral
      controller tracks the lane centre shifted by the noise offset
      (:func:`~examples.vad_like.noise.executed_offset`): a lateral oscillation and a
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


def perturb_start(
    perturb: StartPerturbation,
    road: Any,
    lane_index: Any,
    position: Any,
    heading: float,
    speed: float,
    seed: int,
) -> tuple[np.ndarray, float, float]:
    """The ego's start (position, heading, speed) offset by ``perturb``'s draw for ``seed``.

    The lateral offset is along highway-env's lateral coordinate of ``lane_index``
    (positive = right of travel), the heading offset in highway-env's convention.
    """
    d_lateral, d_heading, factor = perturb.draw(seed)
    lane = road.network.get_lane(lane_index)
    s, lat = lane.local_coordinates(np.asarray(position, dtype=float))
    lat = float(lat) + d_lateral
    new_pos = lane.position(float(s), lat)
    return np.asarray(new_pos, dtype=float), float(heading) + d_heading, float(speed) * factor


_CONTROL_CLASSES: dict[str, type] = {}


def _control_class(env_id: str) -> type:
    """The environment class of ``env_id`` with rewards that accept continuous actions.

    merge-v0 and roundabout-v0 compute a lane-change reward with ``action in [0, 2]``,
    which fails for a ``ContinuousAction`` array; rewards are not used here, so the
    subclass hands them a discrete no-op instead.
    """
    if env_id not in _CONTROL_CLASSES:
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
