r"""Closed-loop evaluation of the reference planner, in any world.

A policy drives the ego of held-out (``test`` split) episodes of a world
(:mod:`examples.vad_like.worlds`); every episode is a deterministic function of
``(world, scenario, seed, policy)``::

    python -m examples.vad_like.closed_loop --policy lane_keep --episodes 4
    python -m examples.vad_like.closed_loop --checkpoint outputs/runs/all/checkpoint.pt \
        --scenarios merge,overtake --episodes 20 --duration 30 --workers 2

The runner knows nothing of the world: it opens episodes
(:meth:`~examples.vad_like.worlds.World.open_episode`), asks the policy for a (T, 2) plan
in the current ego frame every 0.5 s, hands it to the episode (``Episode.apply``) until
``Episode.done()``, and keeps the world's scored result (``Episode.finish()``).

Policies:

* :class:`ModelPolicy` -- a trained checkpoint (or any :class:`VADLikePlanner`), inputs
  from ``Episode.observe`` exactly as training samples (same perception errors, seeded
  per episode and frame), a batch of episodes in one forward pass;
* the world's baselines (:meth:`~examples.vad_like.worlds.World.baseline`, e.g.
  ``lane_keep``) and its clean expert (:meth:`~examples.vad_like.worlds.World.run_expert`),
  the data's own driver: the reference row (and, in highway-env, the reference distance of
  route progress).

Each world documents how it scores an episode and how its ``b2d_success`` is defined.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from .episodes import CONTROLLERS, EpisodeConfig, EpisodeResult, split_seeds
from .metrics import aggregate
from .model import VADLikePlanner, load_checkpoint, model_inputs
from .worlds import Episode, get_world

__all__ = [
    "ModelPolicy",
    "PolicySpec",
    "evaluate",
    "main",
    "run_episode",
    "run_episodes",
    "run_expert",
]


class ModelPolicy:
    """A trained planner: inputs from ``Episode.observe``, as in training.

    Plans a batch of episodes in one forward pass (:meth:`plan_batch`, used by
    :func:`run_episodes` and :func:`run_episode`). For a topology head it counts, per
    ``(scenario name, episode seed)``, how often it chose each lane slot (``slot_counts``:
    CURRENT, LEFT, RIGHT, and frames with no valid slot), which the study keeps with the
    episode's results; ``stage_s`` sums the seconds spent perceiving (``observe``, building
    the batch) and in the planner's forward pass (``forward``).

    Args:
        model: a :class:`~examples.vad_like.model.VADLikePlanner` (put in eval mode).
        name: the policy's name in results.
        perception_exact: perceive without errors.
    """

    def __init__(
        self, model: VADLikePlanner, name: str = "model", *, perception_exact: bool = False
    ):
        model.eval()
        self.model = model
        self.name = name
        self.perception_exact = perception_exact
        self.slot_counts: dict[tuple[str, int], list[int]] = {}
        self.stage_s = {"observe": 0.0, "forward": 0.0}

    @classmethod
    def from_checkpoint(cls, path: str | Path, **kwargs: Any) -> ModelPolicy:
        """Load a ``train.py`` checkpoint."""
        model, ckpt = load_checkpoint(path)
        kwargs.setdefault("name", str(ckpt.get("variant", "model")))
        return cls(model, **kwargs)

    def plan_batch(self, episodes: Sequence[Episode]) -> list[np.ndarray]:
        """(T, 2) plans, each in its episode's current ego frame, from one forward pass.

        Each episode's perception errors are drawn from ``(seed, frame)`` alone, so a plan
        does not depend on the other episodes of the batch (up to the float rounding of a
        batched forward pass).
        """
        exact = self.perception_exact
        t0 = time.perf_counter()
        samples = [
            e.observe(exact, np.random.default_rng([int(e.seed), int(e.frame), 0xC105ED]))
            for e in episodes
        ]
        batch = {k: torch.from_numpy(np.stack([s[k] for s in samples])) for k in samples[0]}
        t1 = time.perf_counter()
        with torch.no_grad():
            out = self.model(**model_inputs(batch))
        self.stage_s["observe"] += t1 - t0
        self.stage_s["forward"] += time.perf_counter() - t1
        if out.ego_modes.shape[1] == 3:
            valid = out.lanes.valid.any(dim=1)
            chosen = torch.where(valid, out.lane_logits.argmax(dim=1), 3).tolist()
            for e, k in zip(episodes, chosen, strict=True):
                self.slot_counts.setdefault((str(e.scenario), int(e.seed)), [0, 0, 0, 0])[k] += 1
        return list(out.ego_traj.double().numpy())


def run_expert(scenario: Any, seed: int, cfg: EpisodeConfig | None = None) -> EpisodeResult:
    """The clean expert of ``cfg.world`` on one episode (the reference row)."""
    cfg = cfg or EpisodeConfig()
    return get_world(cfg.world).run_expert(scenario, seed, cfg)


def run_episode(
    policy: Any,
    scenario: Any,
    seed: int,
    cfg: EpisodeConfig | None = None,
    *,
    reference_distance: float | None = None,
    train_seed: int | None = None,
    on_frame: Callable[[Any, int], None] | None = None,
) -> EpisodeResult:
    """Run one closed-loop episode of ``policy`` and score it.

    Args:
        policy: an object with ``name`` and either ``plan_batch(episodes)`` (e.g.
            :class:`ModelPolicy`) or ``reset(env, seed)`` and ``plan(env, frame) -> (T,
            2)`` (ego frame; ``env`` is the world's handle, e.g. a world's baseline).
        scenario: the scenario (its name, or the world's own description).
        seed: the episode seed (use ``split_seeds("test", n)`` for held-out episodes).
        cfg: the :class:`~examples.vad_like.episodes.EpisodeConfig` (its ``world``).
        reference_distance: the clean expert's progress on this seed (metres); None runs
            :func:`run_expert` first.
        train_seed: training seed of the model, stored in the log for the hierarchical
            bootstrap.
        on_frame: called as ``on_frame(env, frame)`` at every 2 Hz frame, before the
            policy plans (e.g. to log the state and label it, DAgger); it must leave the
            world as it found it.

    Returns:
        :class:`~examples.vad_like.episodes.EpisodeResult`.
    """
    cfg = cfg or EpisodeConfig()
    world = get_world(cfg.world)
    if reference_distance is None:
        reference_distance = world.run_expert(scenario, seed, cfg).progress
    episode = world.open_episode(
        scenario, seed, cfg, reference_distance=reference_distance, train_seed=train_seed
    )
    batched = hasattr(policy, "plan_batch")
    if not batched:
        policy.reset(episode.env, seed)
    while not episode.done():
        if on_frame is not None:
            on_frame(episode.env, episode.frame)
        plan = (
            policy.plan_batch([episode])[0] if batched else policy.plan(episode.env, episode.frame)
        )
        episode.apply(plan)
    return episode.finish(policy.name)


def run_episodes(
    policy: Any,
    scenario: Any,
    seeds: Sequence[int],
    cfg: EpisodeConfig | None = None,
    *,
    reference_distances: Sequence[float] | None = None,
    train_seed: int | None = None,
    stage_s: dict[str, float] | None = None,
) -> list[EpisodeResult]:
    """Run several episodes of one scenario in lockstep, the policy planning for all at once.

    Every round, each episode still running contributes its current frame, the policy
    plans them in one batch (:meth:`ModelPolicy.plan_batch`: one forward pass of the
    planner instead of one per episode), and each episode drives its plan for 0.5 s. An
    episode reads and changes only its own state, and its perception errors are seeded by
    its own seed and frame, so its result is :func:`run_episode`'s up to the float rounding
    of a batched forward pass (a batch of one is bit-identical; tested). A world with
    ``apply_batch`` drives the round's plans in one batched simulation. One scenario per
    call (highway-env's ``intersection`` environment rewrites class attributes that other
    scenarios read).

    Args:
        policy: with ``name`` and ``plan_batch(episodes) -> list of (T, 2)`` (or, without
            ``plan_batch``, ``reset`` and ``plan`` as for :func:`run_episode`, called per
            episode).
        scenario: the scenario (its name, or the world's own description).
        seeds: the episode seeds.
        cfg: the :class:`~examples.vad_like.episodes.EpisodeConfig` (its ``world``).
        reference_distances: the clean expert's progress per seed (None: :func:`run_expert`).
        train_seed: training seed of the model, stored in every log.
        stage_s: if given, ``stage_s["simulate"]`` is increased by the seconds spent
            driving the plans (control, simulation, scoring).

    Returns:
        One :class:`~examples.vad_like.episodes.EpisodeResult` per seed, in order.
    """
    cfg = cfg or EpisodeConfig()
    world = get_world(cfg.world)
    refs = (
        list(reference_distances)
        if reference_distances is not None
        else [world.run_expert(scenario, s, cfg).progress for s in seeds]
    )
    if len(refs) != len(seeds):
        raise ValueError(f"`reference_distances` has {len(refs)} entries for {len(seeds)} `seeds`")
    episodes = [
        world.open_episode(scenario, s, cfg, reference_distance=r, train_seed=train_seed)
        for s, r in zip(seeds, refs, strict=True)
    ]
    batched = hasattr(policy, "plan_batch")
    apply_batch = getattr(world, "apply_batch", None)
    if not batched:
        if len(episodes) != 1:
            raise ValueError(
                f"policy {policy.name!r} has no `plan_batch`; run its episodes one at a time"
            )
        policy.reset(episodes[0].env, episodes[0].seed)
    results: list[EpisodeResult | None] = [None] * len(episodes)
    running = list(range(len(episodes)))
    while running:
        live = [episodes[i] for i in running]
        plans = policy.plan_batch(live) if batched else [policy.plan(live[0].env, live[0].frame)]
        t0 = time.perf_counter()
        if apply_batch is not None:
            apply_batch(live, plans)
        else:
            for episode, plan in zip(live, plans, strict=True):
                episode.apply(plan)
        if stage_s is not None:
            stage_s["simulate"] = stage_s.get("simulate", 0.0) + time.perf_counter() - t0
        still = []
        for i in running:
            if episodes[i].done():
                results[i] = episodes[i].finish(policy.name)
            else:
                still.append(i)
        running = still
    return [r for r in results if r is not None]


# ------------------------------------------------------------------------------ batches
@dataclass(frozen=True)
class PolicySpec:
    """A picklable description of a policy for worker processes.

    Attributes:
        kind: ``"model"``, ``"expert"`` or one of the world's baselines (``"lane_keep"``).
        checkpoint: checkpoint path (``kind == "model"``).
        name: name in results (default: the kind, or the checkpoint's variant).
        train_seed: training seed of the checkpoint (hierarchical bootstrap group).
    """

    kind: str
    checkpoint: str | None = None
    name: str | None = None
    train_seed: int | None = None


_MODELS: dict[str, Any] = {}


def _make_policy(spec: PolicySpec, cfg: EpisodeConfig) -> Any:
    if spec.kind == "model":
        if spec.checkpoint is None:
            raise ValueError("a `model` PolicySpec needs `checkpoint`")
        if spec.checkpoint not in _MODELS:
            _MODELS[spec.checkpoint] = load_checkpoint(spec.checkpoint)
        model, ckpt = _MODELS[spec.checkpoint]
        return ModelPolicy(
            model,
            spec.name or str(ckpt.get("variant", "model")),
            perception_exact=cfg.perception_exact,
        )
    return get_world(cfg.world).baseline(spec.kind)


def _group_job(
    args: tuple[PolicySpec, str, list[int], EpisodeConfig, list[float | None]],
) -> tuple[list[EpisodeResult], dict[str, float]]:
    spec, scenario, seeds, cfg, references = args
    world = get_world(cfg.world)
    stages: dict[str, float] = {}
    if spec.kind == "expert":
        results = [world.run_expert(scenario, s, cfg) for s in seeds]
    else:
        policy = _make_policy(spec, cfg)
        refs = [
            r if r is not None else world.run_expert(scenario, s, cfg).progress
            for s, r in zip(seeds, references, strict=True)
        ]
        if hasattr(policy, "plan_batch"):
            results = run_episodes(
                policy,
                scenario,
                seeds,
                cfg,
                reference_distances=refs,
                train_seed=spec.train_seed,
                stage_s=stages,
            )
            stages.update(policy.stage_s)
        else:
            results = [
                run_episode(
                    policy, scenario, s, cfg, reference_distance=r, train_seed=spec.train_seed
                )
                for s, r in zip(seeds, refs, strict=True)
            ]
        counts = getattr(policy, "slot_counts", {})
        for r in results:
            r.slots = counts.get((r.metrics.scenario, int(r.metrics.seed)))
    for r in results:
        if spec.name:
            r.policy = spec.name
    return results, stages


def _init_worker() -> None:
    torch.set_num_threads(1)


def evaluate(
    spec: PolicySpec,
    episodes: Sequence[tuple[str, int]],
    cfg: EpisodeConfig | None = None,
    *,
    references: dict[tuple[str, int], float] | None = None,
    workers: int = 2,
    batch: int = 16,
    progress: bool = False,
    stage_s: dict[str, float] | None = None,
) -> list[EpisodeResult]:
    """Run ``spec`` on ``(scenario name, seed)`` episodes, in lockstep groups, in a pool.

    Consecutive episodes of one scenario form groups of up to ``batch``, which a model
    policy drives in lockstep with one batched forward pass per frame
    (:func:`run_episodes`); the expert and the baselines run one episode at a time. Groups
    are the pool's jobs.

    Args:
        spec: the policy.
        episodes: the episodes.
        cfg: the :class:`~examples.vad_like.episodes.EpisodeConfig` (its ``world``).
        references: expert progress per episode (missing ones are computed in the job).
        workers: processes (``fork``); 0 or 1 runs in this process.
        batch: the most episodes of a lockstep group (1: one episode at a time).
        progress: show a tqdm bar (per group).
        stage_s: if given, receives the seconds of a model's closed-loop stages summed
            over the groups: ``observe`` (perception and batching), ``forward`` (the
            planner) and ``simulate`` (control, simulation, scoring).

    Returns:
        Results in the order of ``episodes``.
    """
    if batch < 1:
        raise ValueError(f"`batch` must be >= 1, got {batch}")
    cfg = cfg or EpisodeConfig()
    refs = references or {}
    groups: list[tuple[PolicySpec, str, list[int], EpisodeConfig, list[float | None]]] = []
    for sc, s in episodes:
        if groups and groups[-1][1] == sc and len(groups[-1][2]) < batch:
            groups[-1][2].append(int(s))
            groups[-1][4].append(refs.get((sc, int(s))))
        else:
            groups.append((spec, sc, [int(s)], cfg, [refs.get((sc, int(s)))]))
    if workers > 1 and len(groups) > 1:
        with mp.get_context("fork").Pool(workers, _init_worker) as pool:
            it = pool.imap(_group_job, groups)
            done = list(_bar(it, len(groups), spec, progress))
    else:
        done = list(_bar(map(_group_job, groups), len(groups), spec, progress))
    if stage_s is not None:
        for _, stages in done:
            for k, v in stages.items():
                stage_s[k] = stage_s.get(k, 0.0) + v
    return [r for group, _ in done for r in group]


def _bar(it: Any, total: int, spec: PolicySpec, enabled: bool) -> Any:
    if not enabled:
        return it
    return tqdm(it, total=total, desc=spec.name or spec.kind, leave=False)


# ------------------------------------------------------------------------------ CLI
def main(argv: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """Command line: evaluate one policy on test-split episodes, print a per-scenario table."""
    p = argparse.ArgumentParser(description="Closed-loop evaluation")
    p.add_argument("--world", default="highway", help="a world of examples.vad_like.worlds")
    p.add_argument("--policy", choices=("model", "lane_keep", "expert"), default=None)
    p.add_argument("--checkpoint", default=None, help="train.py checkpoint (implies model)")
    p.add_argument("--scenarios", default=None, help="comma-separated (default: all)")
    p.add_argument("--episodes", type=int, default=20, help="test-split episodes per scenario")
    p.add_argument("--start", type=int, default=0, help="first test seed offset")
    p.add_argument("--duration", type=float, default=30.0)
    p.add_argument("--controller", choices=CONTROLLERS, default="pid")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--json", default=None, help="write per-episode results here")
    args = p.parse_args(argv)
    world = get_world(args.world)
    kind = args.policy or ("model" if args.checkpoint else "lane_keep")
    spec = PolicySpec(kind, checkpoint=args.checkpoint)
    cfg = EpisodeConfig(duration=args.duration, controller=args.controller, world=args.world)
    names = [s for s in (args.scenarios or ",".join(world.SCENARIO_NAMES)).split(",") if s]
    seeds = split_seeds("test", args.episodes, start=args.start)
    episodes = [(n, s) for n in names for s in seeds]
    refs: dict[tuple[str, int], float] = {}
    if kind != "expert":
        for r, (n, s) in zip(
            evaluate(PolicySpec("expert"), episodes, cfg, workers=args.workers),
            episodes,
            strict=True,
        ):
            refs[(n, s)] = r.progress
    results = evaluate(spec, episodes, cfg, references=refs, workers=args.workers, progress=True)
    rows = [r.as_dict() for r in results]
    table = aggregate([r.metrics for r in results])
    print("| scenario | episodes | success % | DS | route completion % | collision % |")
    print("|---|---|---|---|---|---|")
    for sc, cells in table.items():
        b2d = [r.b2d_success for r in results if r.metrics.scenario == sc]
        print(
            f"| {sc} | {cells['success'].n_values} | {100 * np.mean(b2d):.1f} "
            f"| {cells['driving_score'].mean:.1f} | {cells['route_completion'].mean:.1f} "
            f"| {100 * cells['collision'].mean:.1f} |"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return rows


if __name__ == "__main__":
    main()
