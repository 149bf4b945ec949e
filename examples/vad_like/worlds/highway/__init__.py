"""highway-env as a world of the reference planner (:class:`examples.vad_like.worlds.World`).

Modules, one concern each:

* :mod:`.scenarios` -- the five scenarios (highway, overtake, merge, roundabout,
  intersection) and their Bench2Drive abilities;
* :mod:`.sim` -- environments per scenario, the executed-noise IDM/MOBIL expert, the
  expert's branches (DART / DAgger labels);
* :mod:`.fast_highway` -- exact, faster copies of highway-env's hottest functions;
* :mod:`.frames` -- highway-env's y-down world frame to the library's ego frame and back;
* :mod:`.perception` -- what the planner perceives (lanes, agents, ego state, goal);
* :mod:`.data` -- expert episodes cut into samples, DAgger episodes, the cache name;
* :mod:`.episode` -- closed-loop episodes (follower, log, termination, scoring), the
  clean expert's reference run, the lane-keeping baseline.

``python -m examples.vad_like.worlds.highway.compare_fast`` times :mod:`.fast_highway`
against stock highway-env.
"""

from __future__ import annotations

from typing import Any

from ...episodes import EpisodeConfig
from .data import data_file, generate_episode
from .episode import HighwayEpisode, LaneKeepPolicy, run_expert
from .perception import Perception
from .scenarios import ABILITY, SCENARIO_NAMES, Scenario

__all__ = [
    "ABILITY",
    "NAME",
    "SCENARIO_NAMES",
    "baseline",
    "data_file",
    "default_perception",
    "generate_episode",
    "open_episode",
    "run_expert",
    "scenario_name",
]

NAME = "highway"


def scenario_name(scenario: Scenario | str) -> str:
    """The name of a scenario given by name or as a :class:`.scenarios.Scenario`."""
    return scenario if isinstance(scenario, str) else scenario.name


def default_perception() -> Perception:
    """The training data's perception: mild errors (:class:`.perception.Perception`)."""
    return Perception()


def open_episode(
    scenario: Scenario | str,
    seed: int,
    cfg: EpisodeConfig,
    *,
    reference_distance: float,
    train_seed: int | None = None,
) -> HighwayEpisode:
    """A closed-loop episode (:class:`.episode.HighwayEpisode`).

    Route completion is measured against ``reference_distance``, the clean expert's
    progress on this seed.
    """
    return HighwayEpisode(scenario, seed, cfg, reference_distance, train_seed)


def baseline(kind: str) -> Any:
    """``"lane_keep"``: :class:`.episode.LaneKeepPolicy` (blind to traffic).

    Raises:
        ValueError: another kind.
    """
    if kind == "lane_keep":
        return LaneKeepPolicy()
    raise ValueError(f"unknown baseline {kind!r}; known: lane_keep")
