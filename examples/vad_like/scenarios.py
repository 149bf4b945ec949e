"""Driving scenarios of the reference VAD-like planner, their seed splits and expert noise.

A :class:`Scenario` is a small frozen description of one kind of episode in
`highway-env <https://github.com/Farama-Foundation/HighwayEnv>`_: the environment id, the
configuration overrides, how long frames are sampled, and the few extras the example adds
on top of the stock environments (a slow or stopped obstacle in the ego lane, the ego on
the merge ramp, the exit the ego takes). :mod:`examples.vad_like.sim` turns one into a
live environment with :func:`~examples.vad_like.sim.make_env`.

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

Seed splits (disjoint, the same for every scenario; ``reset(seed=s)`` is deterministic):
``train`` = 0..99 999, ``val`` = 100 000..100 999, ``test`` = 101 000..101 999.

Expert noise. The paper's point is that expert trajectories carry variation that
perception does not explain ("unattributable" noise), which plain imitation learns as
if it were signal. :class:`ExpertNoise` describes it, deterministically per seed; the
expert ego (:class:`examples.vad_like.sim.ExpertIDM`) *executes* it: its lateral
controller tracks the lane centre shifted by::

    offset(t) = amplitude * sin(2 pi t / period + phase(seed))   # lateral wobble, m
              - turn_drift * dheading(t)                         # swing wide on turns, m

(:func:`executed_offset`; positive = left of travel), where ``t`` is the episode time and
``dheading`` the lane's heading change (rad, counter-clockwise positive) over the next
``drift_lookahead`` seconds of travel. Because it is driven, the noise is in the inputs of
later frames (the ego's offset and heading relative to the perceived lanes), which is what
lets an imitator copy it. All parameters 0 gives the clean expert.
:func:`apply_expert_noise` is the older label-only form (the offset added to a logged
future), kept for tests and comparisons.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "DEFAULT_NOISE",
    "SCENARIOS",
    "SCENARIO_NAMES",
    "SPLITS",
    "ExpertNoise",
    "Obstacle",
    "Scenario",
    "apply_expert_noise",
    "executed_offset",
    "noise_phase",
    "scenario_by_name",
    "scenario_index",
    "split_seeds",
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

SPLITS: dict[str, range] = {
    "train": range(0, 100_000),
    "val": range(100_000, 101_000),
    "test": range(101_000, 102_000),
}
"""Disjoint seed ranges per split, shared by all scenarios."""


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


def split_seeds(split: str, count: int, *, start: int = 0) -> list[int]:
    """The seeds ``start .. start + count - 1`` of ``split`` ("train", "val" or "test").

    Raises:
        ValueError: unknown split or more seeds than the split holds.
    """
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; known: {', '.join(SPLITS)}")
    seeds = SPLITS[split]
    if start < 0 or count < 0 or start + count > len(seeds):
        raise ValueError(
            f"split {split!r} holds {len(seeds)} seeds, asked for {start}..{start + count - 1}"
        )
    return list(seeds[start : start + count])


@dataclass(frozen=True)
class ExpertNoise:
    """Unattributable noise added to the expert label (see the module docstring).

    Attributes:
        amplitude: lateral oscillation amplitude around the logged path, metres (0 = none).
        period: oscillation period, seconds.
        turn_drift: lateral drift to the outside of turns per radian of heading change,
            metres/rad (negative cuts corners; 0 = none).
        drift_lookahead: seconds of travel over which the executed drift reads the lane's
            heading change.
    """

    amplitude: float = 0.0
    period: float = 4.0
    turn_drift: float = 0.0
    drift_lookahead: float = 1.0

    @property
    def clean(self) -> bool:
        """True when the noise leaves labels unchanged."""
        return self.amplitude == 0.0 and self.turn_drift == 0.0


DEFAULT_NOISE = ExpertNoise(amplitude=0.4, period=4.0, turn_drift=1.0)
"""The noise used by default when generating data: 0.4 m wobble, 1 m per rad on turns."""


def executed_offset(noise: ExpertNoise, time: float, phase: float, dheading: float) -> float:
    """The lateral offset (metres, positive = left) the noisy expert steers for at ``time``.

    Args:
        noise: the noise parameters.
        time: episode time, seconds.
        phase: oscillation phase (:func:`noise_phase` of the episode seed).
        dheading: the lane's counter-clockwise heading change ahead, rad.
    """
    if noise.clean:
        return 0.0
    wobble = noise.amplitude * math.sin(2.0 * math.pi * time / noise.period + phase)
    return float(wobble - noise.turn_drift * dheading)


def noise_phase(seed: int) -> float:
    """The seeded oscillation phase of episode ``seed``, radians in [0, 2 pi)."""
    return float(np.random.default_rng([int(seed), 0x5EED]).uniform(0.0, 2.0 * math.pi))


def apply_expert_noise(
    future: np.ndarray,
    heading_change: np.ndarray,
    times: np.ndarray,
    noise: ExpertNoise,
    phase: float,
) -> np.ndarray:
    """Adds :class:`ExpertNoise` to an expert future in the ego frame.

    Args:
        future: (T, 2) clean expert future, ego frame (x forward, y left), metres.
        heading_change: (T,) expert heading at each future point minus the heading at the
            sample time, radians, counter-clockwise positive.
        times: (T,) absolute episode time of each future point, seconds.
        noise: the noise parameters.
        phase: oscillation phase, radians (:func:`noise_phase` of the episode seed).

    Returns:
        (T, 2) noisy future (a new array; ``future`` itself when the noise is clean).

    Shape:
        future (T, 2), heading_change (T,), times (T,) -> (T, 2).
    """
    if noise.clean:
        return future
    offset = -noise.turn_drift * heading_change
    if noise.amplitude != 0.0:
        offset = offset + noise.amplitude * np.sin(2.0 * math.pi * times / noise.period + phase)
    normal = np.stack([-np.sin(heading_change), np.cos(heading_change)], axis=-1)
    return (future + offset[:, None] * normal).astype(future.dtype)
