"""The boundary between the planner's code and the worlds it drives in.

The planner (:mod:`..model`), training (:mod:`..train`), the closed-loop runner
(:mod:`..closed_loop`), the metrics and the study read only the sample dict
(:mod:`..samples`) and the two protocols below; a *world* supplies everything else::

                 samples (the planner's inputs and labels, ego frame)
    world  ─────────────────────────────────────────────────────────►  train.py
      │      generate_episode(scenario, seed) -> one expert episode's samples
      │
      │      open_episode(scenario, seed, cfg) -> Episode        ┌──────────────┐
      └────► Episode.observe() -> sample (no labels)  ─────────► │ closed_loop  │
             Episode.apply(plan (T, 2), ego frame) = 0.5 s ◄──── │ (any policy) │
             Episode.done() / finish() -> EpisodeResult          └──────────────┘

A world is a module that satisfies :class:`World` (its functions are the protocol's
methods without ``self``); :data:`WORLDS` names them and :func:`get_world` imports one.
The import is lazy on purpose: each world needs its own optional packages and code that
drives one world must not need another's.

Worlds:

* ``highway`` (:mod:`.highway`): highway-env's roads (highway, overtake, merge,
  roundabout, intersection) and its IDM/MOBIL expert.
* ``carla`` (:mod:`.carla`): CARLA's Town06 from the Lanelet2 maps shipped with
  torchdrivesim (merge, overtake, cut-in, give way, traffic light), an IDM/MOBIL expert with
  merges and lights, torchdrivesim's batched bicycle model, Bench2Drive's scoring.

A world may also supply ``apply_batch(episodes, plans)``: drive several of its episodes'
plans for 0.5 s together (one batched simulation per step), with each episode's result
what :meth:`Episode.apply` alone gives; :func:`..closed_loop.run_episodes` uses it where
it exists.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping, Sequence
from typing import Any, Protocol

import numpy as np

from ..episodes import EpisodeConfig, EpisodeResult
from ..noise import ExpertNoise, StartPerturbation

__all__ = ["WORLDS", "Episode", "World", "get_world"]


class Episode(Protocol):
    """One closed-loop episode in progress, driven 0.5 s at a time by a plan.

    Attributes:
        scenario: the scenario's name.
        seed: the episode seed.
        frame: 2 Hz frames driven so far.
        env: the world's own handle on the episode, handed to policies that are not the
            planner (``policy.reset(env, seed)``, ``policy.plan(env, frame)``).
    """

    scenario: str
    seed: int
    frame: int
    env: Any

    def observe(self, exact: bool, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """The planner's inputs now: a sample (:mod:`..samples`) without the labels.

        Args:
            exact: perceive without errors (else the training data's errors).
            rng: the perception errors' random stream.
        """
        ...

    def apply(self, plan: np.ndarray) -> None:
        """Drive the next 0.5 s along ``plan``, (T, 2) in the current ego frame."""
        ...

    def done(self) -> bool:
        """Whether the episode has ended (time limit, route end, crash, leaving the road)."""
        ...

    def finish(self, policy: str) -> EpisodeResult:
        """Close the episode and score its per-step log."""
        ...


class World(Protocol):
    """What a world supplies (a module; its functions are these methods without ``self``).

    Attributes:
        NAME: the world's key in :data:`WORLDS`.
        SCENARIO_NAMES: its scenarios; ``sample["scenario"]`` indexes this tuple.
        ABILITY: the Bench2Drive ability of each scenario (None: no counterpart).
    """

    NAME: str
    SCENARIO_NAMES: tuple[str, ...]
    ABILITY: Mapping[str, str | None]

    def scenario_name(self, scenario: Any) -> str:
        """The name of a scenario given by name or by the world's own description."""
        ...

    def default_perception(self) -> Any:
        """The perception (errors and ranges) of the training data."""
        ...

    def generate_episode(
        self,
        scenario: Any,
        seed: int,
        *,
        noise: ExpertNoise,
        perception: Any = None,
        perturb: StartPerturbation | None = None,
        relabel: bool = False,
    ) -> dict[str, np.ndarray]:
        """One expert episode's samples, stacked along a first axis (numpy).

        The expert executes ``noise``; ``perturb`` offsets its start; ``relabel`` adds
        ``ego_future_expert`` (the clean expert's future from every frame's state).
        """
        ...

    def data_file(
        self,
        scenarios: Sequence[Any],
        seeds: Sequence[int],
        *,
        noise: ExpertNoise,
        perception: Any,
        perturb: StartPerturbation | None,
        relabel: bool,
    ) -> str:
        """The cache file name of a generated dataset: its version and configuration hash."""
        ...

    def open_episode(
        self,
        scenario: Any,
        seed: int,
        cfg: EpisodeConfig,
        *,
        reference_distance: float,
        train_seed: int | None = None,
    ) -> Episode:
        """Start a closed-loop episode of ``scenario`` (deterministic by ``seed``).

        ``reference_distance``: the clean expert's progress on this episode (metres),
        for worlds that score route completion against the expert.
        """
        ...

    def run_expert(self, scenario: Any, seed: int, cfg: EpisodeConfig) -> EpisodeResult:
        """The clean expert (the data's driver) on one episode: the reference row."""
        ...

    def baseline(self, kind: str) -> Any:
        """A reference policy by name (``"lane_keep"``), with ``name``, ``reset``, ``plan``."""
        ...


WORLDS: dict[str, str] = {
    "highway": "examples.vad_like.worlds.highway",
    "carla": "examples.vad_like.worlds.carla",
}
"""World name -> the module that implements :class:`World`."""


def get_world(name: str) -> World:
    """The world module called ``name`` (imported on first use).

    Raises:
        ValueError: no such world.
    """
    if name not in WORLDS:
        raise ValueError(f"unknown world {name!r}; known: {', '.join(WORLDS)}")
    module: Any = importlib.import_module(WORLDS[name])
    return module
