"""highway-env's driving scenarios of the reference VAD-like planner.

A :class:`Scenario` is a small frozen description of one kind of episode in
`highway-env <https://github.com/Farama-Foundation/HighwayEnv>`_: the environment id, the
configuration overrides, how long frames are sampled, and the few extras the example adds
on top of the stock environments (a slow or stopped obstacle in the ego lane, the ego on
the merge ramp, the exit the ego takes). :mod:`.sim` turns one into a live environment with
:func:`~.sim.make_env`.

Scenarios (index = position in :data:`SCENARIOS`, stored as ``sample["scenario"]``):

====  ============  ================  ==========================================================
id    name          env               what the expert (an IDM/MOBIL ego) does
====  ============  ================  ==========================================================
0     highway       highway-v0        lane following in dense traffic (25 vehicles, 4 lanes)
1     overtake      highway-v0        a stopped or slow vehicle 80-150 m ahead in the ego lane
2     merge         merge-v0          the ego starts on the on-ramp and merges into the highway
                                      (an obstacle closes the ramp's end)
3     roundabout    roundabout-v0     enters, leaves by a seeded exit (left/straight/right)
4     intersection  intersection-v0   the ego turns left or right or goes straight (seeded)
====  ============  ================  ==========================================================

Seeds come from the splits of :mod:`examples.vad_like.episodes` (``reset(seed=s)`` is
deterministic); the expert executes :class:`examples.vad_like.noise.ExpertNoise`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "ABILITY",
    "SCENARIOS",
    "SCENARIO_NAMES",
    "Obstacle",
    "Scenario",
    "scenario_by_name",
    "scenario_index",
]


@dataclass(frozen=True)
class Obstacle:
    """A slow or stopped vehicle inserted in the ego lane ahead (the overtaking scenario).

    Attributes:
        distance: (min, max) distance ahead of the ego along its lane, metres.
        speed: (min, max) constant speed, m/s.
        stopped_prob: probability that the obstacle is stopped (speed 0) instead.
    """

    distance: tuple[float, float] = (80.0, 150.0)
    speed: tuple[float, float] = (3.0, 8.0)
    stopped_prob: float = 0.5


@dataclass(frozen=True)
class Scenario:
    """One kind of episode.

    Attributes:
        name: short unique name (see the module table).
        env_id: the highway-env environment id.
        config: highway-env configuration overrides (merged over the environment's defaults).
        duration: seconds of sampled frames per episode (2 Hz frames).
        vehicles: other vehicles requested from the environment (``vehicles_count`` or
            ``initial_vehicle_count``; informative where the environment fixes its traffic).
        sim_hz: simulation frequency, Hz.
        obstacle: a slow/stopped vehicle inserted ahead of the ego, or None.
        ego_lane: start the ego on this lane (``(from, to, id)``) instead of the
            environment's choice, or None.
        ego_longitudinal: (min, max) start position along ``ego_lane``, metres.
        ego_speed: start speed on ``ego_lane``, m/s.
        destinations: route destinations (network node names) the ego picks from by seed;
            empty = follow the road.
        extra_vehicles: IDM vehicles added on ``extra_lanes`` (random positions, >= 15 m apart).
        extra_lanes: lane indices ``(from, to, id)`` the extra vehicles start on.
    """

    name: str
    env_id: str
    config: dict[str, Any] = field(default_factory=dict)
    duration: float = 15.0
    vehicles: int = 0
    sim_hz: int = 10
    obstacle: Obstacle | None = None
    ego_lane: tuple[str, str, int] | None = None
    ego_longitudinal: tuple[float, float] = (0.0, 0.0)
    ego_speed: float = 20.0
    destinations: tuple[str, ...] = ()
    extra_vehicles: int = 0
    extra_lanes: tuple[tuple[str, str, int], ...] = ()


SCENARIOS: tuple[Scenario, ...] = (
    Scenario(
        name="highway",
        env_id="highway-v0",
        config={"lanes_count": 4, "vehicles_count": 25, "vehicles_density": 1.0},
        duration=15.0,
        vehicles=25,
    ),
    Scenario(
        name="overtake",
        env_id="highway-v0",
        config={"lanes_count": 3, "vehicles_count": 12, "vehicles_density": 0.7},
        duration=20.0,
        vehicles=12,
        obstacle=Obstacle(),
    ),
    Scenario(
        name="merge",
        env_id="merge-v0",
        config={},
        duration=20.0,
        vehicles=14,
        ego_lane=("j", "k", 0),
        ego_longitudinal=(60.0, 110.0),
        ego_speed=22.0,
        extra_vehicles=10,
        extra_lanes=(("a", "b", 0), ("a", "b", 1)),
    ),
    Scenario(
        name="roundabout",
        env_id="roundabout-v0",
        config={},
        duration=12.0,
        vehicles=4,
        destinations=("exr", "nxr", "wxr"),
    ),
    Scenario(
        name="intersection",
        env_id="intersection-v0",
        config={"initial_vehicle_count": 10, "spawn_probability": 0.6},
        duration=12.0,
        vehicles=10,
        destinations=("o1", "o2", "o3"),
    ),
)
"""The scenario list; ``sample["scenario"]`` indexes it."""

SCENARIO_NAMES: tuple[str, ...] = tuple(s.name for s in SCENARIOS)

ABILITY: dict[str, str | None] = {
    "highway": None,
    "overtake": "Overtaking",
    "merge": "Merging",
    "roundabout": None,
    "intersection": "Give Way",
}
"""Bench2Drive ability column of each scenario (None: no counterpart). There is no
braking-lead-vehicle scenario here, so no Emergency Brake column."""


def scenario_by_name(name: str) -> Scenario:
    """The scenario called ``name``; ValueError names the known ones otherwise."""
    for s in SCENARIOS:
        if s.name == name:
            return s
    raise ValueError(f"unknown scenario {name!r}; known: {', '.join(SCENARIO_NAMES)}")


def scenario_index(scenario: Scenario | str) -> int:
    """Index of ``scenario`` (or of its name) in :data:`SCENARIOS`."""
    name = scenario if isinstance(scenario, str) else scenario.name
    scenario_by_name(name)
    return SCENARIO_NAMES.index(name)
