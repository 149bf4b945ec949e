"""What a closed-loop episode is, in any world: seed splits, its configuration, its result.

Every episode is a deterministic function of ``(world, scenario, seed, policy)``. The
seed splits are shared by every world and scenario (``reset(seed=s)`` of highway-env, the
route and traffic draw of the CARLA towns): ``train`` = 0..99 999, ``val`` =
100 000..100 999, ``test`` = 101 000..101 999.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .metrics import EpisodeLog, EpisodeMetrics

__all__ = ["CONTROLLERS", "SPLITS", "EpisodeConfig", "EpisodeResult", "split_seeds"]

SPLITS: dict[str, range] = {
    "train": range(0, 100_000),
    "val": range(100_000, 101_000),
    "test": range(101_000, 102_000),
}
"""Disjoint seed ranges per split, shared by all worlds and scenarios."""

CONTROLLERS = ("pid", "pure_pursuit")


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
class EpisodeConfig:
    """How one closed-loop episode runs.

    Attributes:
        duration: episode length, seconds (30-40 s; routes may end earlier).
        controller: ``"pid"`` (:class:`~examples.vad_like.control.TrajectoryFollower`, the
            paper's aim-point rule) or ``"pure_pursuit"`` (opt-in
            :class:`~examples.vad_like.control.PurePursuitFollower`).
        perception_exact: perceive without errors (default: the training data's errors).
        offroad_limit: seconds off the road that end the episode.
        crash_tail: seconds simulated after the first collision before the episode ends.
        route_end_margin: the route counts as finished within this distance of its end, m.
        record: keep 2 Hz snapshots of every vehicle and the plans (for figures).
        world: the world the episode runs in (:data:`examples.vad_like.worlds.WORLDS`).
    """

    duration: float = 30.0
    controller: str = "pid"
    perception_exact: bool = False
    offroad_limit: float = 2.0
    crash_tail: float = 1.0
    route_end_margin: float = 5.0
    record: bool = False
    world: str = "highway"

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLERS:
            raise ValueError(f"`controller` must be one of {CONTROLLERS}, got {self.controller!r}")
        if not self.duration > 0:
            raise ValueError(f"`duration` must be > 0, got {self.duration}")


@dataclass
class EpisodeResult:
    """One scored episode.

    Attributes:
        log: the per-step :class:`~examples.vad_like.metrics.EpisodeLog`.
        metrics: its :class:`~examples.vad_like.metrics.EpisodeMetrics`.
        b2d_success: the world's Bench2Drive-style success of the episode (each world's
            docstring says how it is defined there).
        progress: distance along the route, metres.
        policy: the policy's name.
        wall_s: seconds of wall time.
        snapshots: (when recorded) 2 Hz dicts with ``time``, ``ego`` (x, y, heading,
            length, width), ``others`` (M, 5) and ``plan`` (T, 2), all in the world's
            own frame.
        lanes: (when recorded) world polylines of the road's lanes.
        slots: (topology-head models) frames the policy chose CURRENT, LEFT, RIGHT, and
            frames without a valid slot; None otherwise.
        crash_with: what the first collision was with (``"vehicle"`` or ``"obstacle"``);
            None without a collision.
        infractions: (worlds that count them) infraction events per kind, e.g. the CARLA
            world's Bench2Drive infractions; None otherwise.
    """

    log: EpisodeLog
    metrics: EpisodeMetrics
    b2d_success: bool
    progress: float
    policy: str
    wall_s: float
    snapshots: list[dict[str, Any]] = field(default_factory=list)
    lanes: list[np.ndarray] = field(default_factory=list)
    slots: list[int] | None = None
    crash_with: str | None = None
    infractions: dict[str, float] | None = None

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly summary: metrics, b2d_success, policy, progress, wall time, slots.

        ``infractions`` is included only where the world counts them.
        """
        out = {
            **self.metrics.as_dict(),
            "b2d_success": self.b2d_success,
            "policy": self.policy,
            "progress": self.progress,
            "wall_s": self.wall_s,
            "slots": self.slots,
            "crash_with": self.crash_with,
        }
        if self.infractions is not None:
            out["infractions"] = dict(self.infractions)
        return out
