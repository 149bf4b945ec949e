"""What the study is: its models, its data and evaluation, and its declared contrasts.

Everything a result depends on is in :class:`StudyConfig` (written to ``config.json``;
a resumed study refuses another configuration), and every claim the report makes is a
:class:`Contrast` declared here *before* the runs, with its role: the one ``primary``, the
declared ``secondary`` ones, and any ``post-hoc`` one added after results were seen
(labelled so in every table).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

from ..noise import DEFAULT_NOISE, ExpertNoise

__all__ = [
    "ABILITY",
    "CARLA_ABILITY",
    "CARLA_CONTRASTS",
    "CARLA_FULL",
    "CARLA_OUTCOMES",
    "CARLA_PRIMARY",
    "CARLA_QUICK",
    "CARLA_RUNS",
    "CONTRASTS",
    "FULL",
    "METRICS",
    "NAMES",
    "NOISE_LEVELS",
    "OUTCOMES",
    "PERCENT_METRICS",
    "PRIMARY",
    "QUICK",
    "ROLES",
    "RUNS",
    "Contrast",
    "RunSpec",
    "StudyConfig",
    "outcomes_of",
]

NOISE_LEVELS: dict[str, ExpertNoise] = {
    "clean": ExpertNoise(),
    "moderate": DEFAULT_NOISE,
    "strong": ExpertNoise(amplitude=1.0, period=4.0, turn_drift=2.5),
}
"""Executed expert noise levels; every run of this study trains on ``moderate``."""

ABILITY = ("merge", "overtake")
"""The scenarios of the Merging+Overtaking mean (Bench2Drive's two abilities here)."""

METRICS = (
    "b2d_success",
    "success",
    "driving_score",
    "route_completion",
    "collision",
    "off_road",
    "lane_departure_time",
    "mean_speed",
)
"""Per-episode metrics kept in the compact results."""

PERCENT_METRICS = ("route_completion", "driving_score")
"""Metrics that are percentages per episode (the others are 0/1 or seconds)."""

OUTCOMES: dict[str, str] = {
    "b2d_success": "success (Bench2Drive-style: no collision, never off-road, not ended "
    "early, route completion >= 80 % of the clean expert's distance)",
    "success": "success without the distance threshold",
    "collision": "collision rate",
    "off_road": "off-road rate",
    "route_completion": "route completion (% of the clean expert's distance, capped at 100)",
}
"""The outcome set reported for every model, each with its intervals. The primary
outcome of this study (declared before running) is ``b2d_success``; the others are
declared secondaries."""

ROLES = ("primary", "secondary", "post-hoc")


@dataclass(frozen=True)
class RunSpec:
    """One model of the study, trained at ``seeds`` training seeds (0 .. seeds - 1).

    Attributes:
        name: its key in the results (``base``, ``all_ego``, ...).
        variant: the :data:`examples.vad_like.train.VARIANTS` key it trains.
        model: :class:`~examples.vad_like.model.PlannerConfig` overrides, e.g.
            ``{"mask_ego_dynamics": False}`` (the ego's executed yaw rate and acceleration
            as inputs: the copycat channel).
        seeds: training seeds.
        tier: priority (lower trains first).
    """

    name: str
    variant: str
    model: dict[str, Any] = field(default_factory=dict)
    seeds: int = 10
    tier: int = 1


@dataclass(frozen=True)
class Contrast:
    """A declared linear contrast of the models' mean outcomes, on the same episodes.

    ``value = sum_k weight_k * mean(run_k)``: ``(("all", 1), ("base", -1))`` is All minus
    Base; ``(("all_ego", 1), ("base_ego", -1), ("all", -1), ("base", 1))`` is the
    interaction (All - Base | unmasked) - (All - Base | masked).

    Attributes:
        name: key in the results.
        label: what it measures, in words.
        terms: ``(run name, weight)`` pairs.
        metric: the per-episode outcome (:data:`METRICS`).
        scenarios: the episodes it averages over.
        role: ``primary``, ``secondary`` (declared before the runs) or ``post-hoc``
            (added after results were seen).
    """

    name: str
    label: str
    terms: tuple[tuple[str, float], ...]
    metric: str = "b2d_success"
    scenarios: tuple[str, ...] = ABILITY
    role: str = "secondary"

    def __post_init__(self) -> None:
        if self.role not in ROLES:
            raise ValueError(f"`role` of {self.name!r} must be one of {ROLES}, got {self.role!r}")
        if self.metric not in METRICS:
            raise ValueError(f"`metric` of {self.name!r} must be one of {METRICS}")
        if not self.terms:
            raise ValueError(f"contrast {self.name!r} has no terms")


RUNS: tuple[RunSpec, ...] = (
    # tier 1: the causal-confusion 2 x 2 (primary contrast): {Base, All} x {ego dynamics
    # masked, unmasked}
    RunSpec("base", "base"),
    RunSpec("all", "all"),
    RunSpec("base_ego", "base", {"mask_ego_dynamics": False}),
    RunSpec("all_ego", "all", {"mask_ego_dynamics": False}),
    # tier 2: the same 2 x 2 for the best-performing variant of the earlier study
    # (+STPS+MTPS with unweighted cross-entropy), a declared secondary (with Base's arms)
    RunSpec("unw", "stps_mtps_unw", seeds=5, tier=2),
    RunSpec("unw_ego", "stps_mtps_unw", {"mask_ego_dynamics": False}, seeds=5, tier=2),
    # tier 3: why All collides: All with unweighted cross-entropy (the class weights'
    # part), All without NTPS (+STPS+MTPS, weighted; NTPS's part)
    RunSpec("all_unw", "all_unw", seeds=3, tier=3),
    RunSpec("stps_mtps", "stps_mtps", seeds=3, tier=3),
)
"""Every model of the full study, in priority order (all at moderate executed noise)."""

NAMES: dict[str, str] = {
    "expert": "clean expert",
    "lane_keep_pure_pursuit": "lane keeping (pure pursuit)",
    "base": "PGS_Base",
    "all": "PGS_All",
    "base_ego": "PGS_Base + ego dynamics",
    "all_ego": "PGS_All + ego dynamics",
    "unw": "+STPS+MTPS, unweighted CE",
    "unw_ego": "+STPS+MTPS, unweighted CE + ego dynamics",
    "all_unw": "PGS_All, unweighted CE",
    "stps_mtps": "PGS_Base+STPS+MTPS (weighted CE, no NTPS)",
}
"""Display names of the policies."""

_I = (("all_ego", 1.0), ("base_ego", -1.0), ("all", -1.0), ("base", 1.0))
_I_UNW = (("unw_ego", 1.0), ("base_ego", -1.0), ("unw", -1.0), ("base", 1.0))

PRIMARY = Contrast(
    "interaction",
    "causal-confusion interaction: (All - Base | ego dynamics unmasked) - (All - Base | "
    "masked); > 0: PGS removes (part of) the copycat loss",
    _I,
    role="primary",
)
"""The primary contrast, declared before the study ran."""

CONTRASTS: tuple[Contrast, ...] = (
    PRIMARY,
    Contrast(
        "copycat_base",
        "copycat loss of Base: Base unmasked - masked",
        (("base_ego", 1.0), ("base", -1.0)),
    ),
    Contrast(
        "copycat_all",
        "copycat loss of All: All unmasked - masked",
        (("all_ego", 1.0), ("all", -1.0)),
    ),
    Contrast(
        "all_base",
        "All - Base, ego dynamics masked (the earlier primary)",
        (("all", 1.0), ("base", -1.0)),
    ),
    Contrast(
        "all_base_ego", "All - Base, ego dynamics unmasked", (("all_ego", 1.0), ("base_ego", -1.0))
    ),
    Contrast(
        "interaction_collision",
        "the interaction on the collision rate (< 0: PGS removes collisions the copycat adds)",
        _I,
        metric="collision",
    ),
    Contrast(
        "interaction_success",
        "the interaction on success without the distance threshold",
        _I,
        metric="success",
    ),
    Contrast("interaction_unw", "the interaction for +STPS+MTPS with unweighted CE", _I_UNW),
    Contrast(
        "unw_base",
        "+STPS+MTPS unweighted CE - Base, masked (the earlier lead)",
        (("unw", 1.0), ("base", -1.0)),
    ),
    Contrast(
        "copycat_unw", "copycat loss of +STPS+MTPS unweighted CE", (("unw_ego", 1.0), ("unw", -1.0))
    ),
    Contrast(
        "all_base_highway",
        "All - Base on highway, masked",
        (("all", 1.0), ("base", -1.0)),
        scenarios=("highway",),
    ),
    Contrast(
        "all_base_collision_merge",
        "All - Base, collision rate on merge, masked",
        (("all", 1.0), ("base", -1.0)),
        metric="collision",
        scenarios=("merge",),
    ),
    Contrast(
        "class_weights_all",
        "class weights in All: All - All with unweighted CE",
        (("all", 1.0), ("all_unw", -1.0)),
    ),
    Contrast(
        "class_weights_all_collision",
        "class weights in All, collision rate on merge + overtake",
        (("all", 1.0), ("all_unw", -1.0)),
        metric="collision",
    ),
    Contrast(
        "class_weights_all_highway",
        "class weights in All, on highway",
        (("all", 1.0), ("all_unw", -1.0)),
        scenarios=("highway",),
    ),
    Contrast(
        "ntps_weighted",
        "NTPS on top of weighted +STPS+MTPS: All - +STPS+MTPS",
        (("all", 1.0), ("stps_mtps", -1.0)),
    ),
    Contrast(
        "ntps_weighted_collision",
        "NTPS on top of weighted +STPS+MTPS, collision rate",
        (("all", 1.0), ("stps_mtps", -1.0)),
        metric="collision",
    ),
)
"""Every contrast the report computes (declared before the runs unless ``post-hoc``)."""


@dataclass(frozen=True)
class StudyConfig:
    """Everything the study's results depend on (written to ``config.json``).

    Attributes:
        world: the world every run trains and drives in (:mod:`examples.vad_like.worlds`).
        train_episodes: ``(scenario, episodes)`` of the training data (``train`` seeds).
        val_episodes: validation episodes per training scenario (early stopping, L2).
        test_episodes: ``(scenario, episodes)`` of the held-out closed-loop test set,
            shared by every model (``test`` seeds).
        noise: the executed expert noise of the data (:data:`NOISE_LEVELS`).
        duration: closed-loop episode length, s.
        controller: trajectory follower (``pure_pursuit`` or ``pid``).
        epochs: the most epochs; patience: early-stopping patience (validation loss);
        min_delta: the relative drop of the validation loss that counts as an improvement.
        balance: the class-balanced sampler's mix (:func:`examples.vad_like.train.
            balanced_indices`), the common data rule of every run.
        batch_size, lr, d_model, num_modes, max_steps: training budget, equal for all.
        mask_ego_dynamics: the default of every run (``RunSpec.model`` overrides it).
        perturb: start perturbations of the training and validation episodes.
        lockstep: episodes a model drives in lockstep (one batched planner pass per frame).
        runs: the models (:data:`RUNS`); seeds: a cap on each run's seeds (None: its own).
        contrasts: the declared contrasts (:data:`CONTRASTS`).
        bootstrap: bootstrap replicates.
        ability: the scenarios of the report's pooled group (the primary's episodes):
            Merging+Overtaking in highway-env, the five abilities on the CARLA towns.
    """

    world: str = "highway"
    train_episodes: tuple[tuple[str, int], ...] = (
        ("highway", 20),
        ("overtake", 100),
        ("merge", 100),
        ("roundabout", 30),
    )
    val_episodes: int = 10
    test_episodes: tuple[tuple[str, int], ...] = (
        ("highway", 100),
        ("merge", 300),
        ("overtake", 300),
    )
    noise: str = "moderate"
    duration: float = 20.0
    controller: str = "pure_pursuit"
    epochs: int = 16
    patience: int = 3
    min_delta: float = 0.005
    balance: float = 0.75
    batch_size: int = 128
    lr: float = 1e-3
    d_model: int = 64
    num_modes: int = 3
    max_steps: int | None = None
    mask_ego_dynamics: bool = True
    perturb: bool = True
    lockstep: int = 20
    runs: tuple[RunSpec, ...] = RUNS
    seeds: int | None = None
    contrasts: tuple[Contrast, ...] = CONTRASTS
    bootstrap: int = 4000
    ability: tuple[str, ...] = ABILITY

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly copy."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    def seeds_of(self, spec: RunSpec) -> int:
        """How many training seeds ``spec`` gets under this configuration."""
        return min(spec.seeds, self.seeds or spec.seeds)

    @property
    def primary(self) -> Contrast:
        """The one contrast of role ``primary``."""
        return next(c for c in self.contrasts if c.role == "primary")


FULL = StudyConfig()
QUICK = StudyConfig(
    train_episodes=(("highway", 2), ("overtake", 3), ("merge", 3), ("roundabout", 2)),
    val_episodes=1,
    test_episodes=(("highway", 2), ("merge", 3), ("overtake", 3)),
    duration=12.0,
    epochs=2,
    patience=1,
    max_steps=8,
    d_model=32,
    runs=tuple(r for r in RUNS if r.tier == 1),
    seeds=2,
    bootstrap=500,
)


# ----------------------------------------------------------------------------- CARLA towns
CARLA_OUTCOMES: dict[str, str] = {
    "b2d_success": "success (Bench2Drive: the route's end reached with no infraction)",
    "driving_score": "Driving Score (Bench2Drive: route completion x infraction penalties)",
    "success": "success without infraction penalties (no collision, never off the lanes, "
    "not ended early)",
    "collision": "collision rate",
    "off_road": "off-road rate (outside the lanes or against their direction)",
    "route_completion": "route completion (% of the route's length, Bench2Drive)",
}
"""The outcome set of the CARLA study (Bench2Drive's definitions); the primary outcome,
declared before it ran, is ``b2d_success``, the others are declared secondaries."""


def outcomes_of(world: str) -> dict[str, str]:
    """The outcome set reported for a study in ``world``."""
    return CARLA_OUTCOMES if world == "carla" else OUTCOMES


CARLA_ABILITY = ("merge", "overtake", "cut_in", "give_way", "traffic_light")
"""The CARLA world's scenarios, one per Bench2Drive ability (Merging, Overtaking,
Emergency_Brake, Give_Way, Traffic_Signs): the pooled group of the CARLA study."""

CARLA_RUNS: tuple[RunSpec, ...] = (
    RunSpec("base", "base", seeds=5),
    RunSpec("all", "all", seeds=5),
    # the best-performing variant of the highway-env studies, as the control
    RunSpec("unw", "stps_mtps_unw", seeds=5),
)
"""The CARLA study's models: PGS_Base, PGS_All and the best control, ego dynamics masked."""

CARLA_PRIMARY = Contrast(
    "all_base",
    "All - Base on the mean success over the five abilities (> 0: PGS helps)",
    (("all", 1.0), ("base", -1.0)),
    scenarios=CARLA_ABILITY,
    role="primary",
)
"""The CARLA study's primary contrast, declared before it ran."""

CARLA_CONTRASTS: tuple[Contrast, ...] = (
    CARLA_PRIMARY,
    Contrast(
        "unw_base",
        "+STPS+MTPS unweighted CE - Base, the five abilities",
        (("unw", 1.0), ("base", -1.0)),
        scenarios=CARLA_ABILITY,
    ),
    Contrast(
        "all_unw",
        "All - +STPS+MTPS unweighted CE, the five abilities",
        (("all", 1.0), ("unw", -1.0)),
        scenarios=CARLA_ABILITY,
    ),
    Contrast(
        "all_base_collision",
        "All - Base, collision rate, the five abilities",
        (("all", 1.0), ("base", -1.0)),
        metric="collision",
        scenarios=CARLA_ABILITY,
    ),
    Contrast(
        "all_base_driving_score",
        "All - Base, Driving Score, the five abilities",
        (("all", 1.0), ("base", -1.0)),
        metric="driving_score",
        scenarios=CARLA_ABILITY,
    ),
    *(
        Contrast(
            f"all_base_{sc}",
            f"All - Base on {sc}",
            (("all", 1.0), ("base", -1.0)),
            scenarios=(sc,),
        )
        for sc in CARLA_ABILITY
    ),
)
"""Every contrast of the CARLA study (declared before it ran)."""

CARLA_FULL = StudyConfig(
    world="carla",
    train_episodes=tuple((sc, 40) for sc in CARLA_ABILITY),
    val_episodes=6,
    test_episodes=tuple((sc, 60) for sc in CARLA_ABILITY),
    duration=10.0,  # below every scenario's own time limit (16-28 s), which applies
    runs=CARLA_RUNS,
    contrasts=CARLA_CONTRASTS,
    ability=CARLA_ABILITY,
)
"""The CARLA study: Base, All and the best control on Town06, 5 seeds each, one shared
held-out test set of 60 episodes per ability."""

CARLA_QUICK = dataclasses.replace(
    CARLA_FULL,
    train_episodes=tuple((sc, 2) for sc in CARLA_ABILITY),
    val_episodes=1,
    test_episodes=tuple((sc, 2) for sc in CARLA_ABILITY),
    epochs=2,
    patience=1,
    max_steps=8,
    d_model=32,
    seeds=2,
    bootstrap=500,
    runs=CARLA_RUNS[:2],
)
"""A smoke-sized CARLA study (a few minutes)."""
