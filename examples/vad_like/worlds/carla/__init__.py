"""CARLA's towns as a world of the reference planner (:class:`examples.vad_like.worlds.World`).

No CARLA server: the Lanelet2 maps of Bench2Drive's towns that ship with torchdrivesim,
torchdrivesim's batched kinematic bicycle and traffic-light state machines, and an
expert/traffic driver of this package. Modules, one concern each:

* :mod:`.town` -- a town's lanelets (CARLA's left-handed frame), topology, stop lines,
  merges, drivable area (lanelet polygons; torchdrivesim's mesh-based off-road check is
  not used: ~37 s per call without pytorch3d);
* :mod:`.driving` -- paths along lanelets and the driver (IDM car following, stopping at
  lights, giving way at merges, MOBIL lane changes with gap acceptance, pure pursuit
  with the executed :class:`~examples.vad_like.noise.ExpertNoise`);
* :mod:`.world` -- one episode's state and :func:`.world.step_worlds`, which steps many
  episodes in one batched bicycle-model call, with collisions
  (:func:`pgs_supervision.sat.box_overlap`), red lights and leaving the lanes;
* :mod:`.scenarios` -- the scenarios (merge, overtake, cut-in, give way, traffic light
  on Town06),
  their sites in the lanelet graph and their layout per seed;
* :mod:`.perception` -- the planner's inputs in the library's ego frame (through
  :func:`pgs_supervision.adapters.carla_map_centerlines`);
* :mod:`.data` -- expert episodes cut into samples, the cache name;
* :mod:`.scoring` -- Bench2Drive's Driving Score and success;
* :mod:`.episode` -- closed-loop episodes, batched stepping, the expert's reference run,
  the lane-keeping baseline.
"""

from __future__ import annotations

from typing import Any

from ...episodes import EpisodeConfig
from .data import data_file, generate_episode
from .episode import CarlaEpisode, LaneKeepPolicy, run_expert, step_episodes
from .perception import Perception
from .scenarios import ABILITY, SCENARIO_NAMES, CarlaScenario

__all__ = [
    "ABILITY",
    "NAME",
    "SCENARIO_NAMES",
    "apply_batch",
    "baseline",
    "data_file",
    "default_perception",
    "generate_episode",
    "open_episode",
    "run_expert",
    "scenario_name",
]

NAME = "carla"

apply_batch = step_episodes
"""Drive several episodes' plans for 0.5 s together (one batched simulation step each
0.1 s; :func:`.episode.step_episodes`)."""


def scenario_name(scenario: CarlaScenario | str) -> str:
    """The name of a scenario given by name or as a :class:`.scenarios.CarlaScenario`."""
    return scenario if isinstance(scenario, str) else scenario.name


def default_perception() -> Perception:
    """The training data's perception: mild errors (:class:`.perception.Perception`)."""
    return Perception()


def open_episode(
    scenario: CarlaScenario | str,
    seed: int,
    cfg: EpisodeConfig,
    *,
    reference_distance: float,
    train_seed: int | None = None,
) -> CarlaEpisode:
    """A closed-loop episode (:class:`.episode.CarlaEpisode`).

    Route completion is Bench2Drive's, against the route's length:
    ``reference_distance`` is accepted for the protocol and not used.
    """
    return CarlaEpisode(scenario, seed, cfg, train_seed)


def baseline(kind: str) -> Any:
    """``"lane_keep"``: :class:`.episode.LaneKeepPolicy` (blind to traffic and lights).

    Raises:
        ValueError: another kind.
    """
    if kind == "lane_keep":
        return LaneKeepPolicy()
    raise ValueError(f"unknown baseline {kind!r}; known: lane_keep")
