"""Training data from any world: expert episodes in a process pool, stacked, cached.

:func:`generate` asks the world (:func:`examples.vad_like.worlds.get_world`) for one
expert episode's samples per ``(scenario, seed)`` (:meth:`~.worlds.World.generate_episode`),
runs the episodes in a process pool with tqdm progress bars, and caches the stacked result
as a ``.pt`` file under ``$PGS_DATA_DIR`` (default ``~/.cache/pgs_supervision/vad_like``,
:func:`examples.vad_like.samples.cache_dir`), named by the world
(:meth:`~.worlds.World.data_file`: its data version and a hash of the whole configuration).
The samples are those of :mod:`examples.vad_like.samples`, in every world.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor
from tqdm.auto import tqdm

from .episodes import split_seeds
from .noise import DEFAULT_NOISE, ExpertNoise, StartPerturbation
from .samples import cache_dir, concat_episodes, save_data
from .worlds import get_world

__all__ = ["cache_path", "generate", "simulate_split"]


def cache_path(
    world: str,
    scenarios: Sequence[Any],
    seeds: Sequence[int],
    *,
    noise: ExpertNoise = DEFAULT_NOISE,
    perception: Any = None,
    perturb: StartPerturbation | None = None,
    relabel: bool = False,
    directory: str | os.PathLike[str] | None = None,
) -> Path:
    """The cache file :func:`generate` reads or writes for this configuration."""
    w = get_world(world)
    name = w.data_file(
        scenarios,
        [int(s) for s in seeds],
        noise=noise,
        perception=perception if perception is not None else w.default_perception(),
        perturb=perturb,
        relabel=relabel,
    )
    folder = Path(directory) if directory is not None else cache_dir()
    return folder / name


def _job(
    args: tuple[str, Any, int, ExpertNoise, Any, StartPerturbation | None, bool],
) -> tuple[str, int, dict[str, np.ndarray], float]:
    world, scenario, seed, noise, perception, perturb, relabel = args
    w = get_world(world)
    t0 = time.perf_counter()
    data = w.generate_episode(
        scenario, seed, noise=noise, perception=perception, perturb=perturb, relabel=relabel
    )
    return w.scenario_name(scenario), seed, data, time.perf_counter() - t0


def _init_worker() -> None:
    torch.set_num_threads(1)


def generate(
    world: str,
    scenarios: Iterable[Any],
    seeds: Iterable[int] = range(20),
    *,
    noise: ExpertNoise = DEFAULT_NOISE,
    perception: Any = None,
    perturb: StartPerturbation | None = None,
    relabel: bool = False,
    workers: int = 2,
    progress: bool = True,
    cache: bool = True,
    directory: str | os.PathLike[str] | None = None,
    stats: dict[str, Any] | None = None,
) -> dict[str, Tensor]:
    """All samples of every (scenario, seed) episode of ``world``, stacked.

    Args:
        world: the world's name (:data:`examples.vad_like.worlds.WORLDS`).
        scenarios: the scenarios, by name or by the world's own description.
        seeds: episode seeds, used for every scenario (see
            :func:`examples.vad_like.episodes.split_seeds`).
        noise: expert noise, executed by the expert (``ExpertNoise()`` for a clean expert).
        perception: the world's perception errors (default: its training perception).
        perturb: start perturbations for recovery data (None: none).
        relabel: add the clean expert's branch labels ``ego_future_expert``.
        workers: processes; 0 or 1 generates in this process.
        progress: show a tqdm bar per scenario.
        cache: read/write the ``.pt`` cache.
        directory: the cache file's directory (default
            :func:`examples.vad_like.samples.cache_dir`).
        stats: if given, filled with per-scenario ``{"samples", "seconds", "episodes"}``
            (episode-time seconds summed over workers) when generation runs.

    Returns:
        dict over :func:`examples.vad_like.samples.keys` of stacked tensors with leading
        dimension N, ordered by scenario, then seed, then frame.
    """
    w = get_world(world)
    scenarios = list(scenarios)
    seeds = [int(s) for s in seeds]
    perception = perception if perception is not None else w.default_perception()
    path = cache_path(
        world,
        scenarios,
        seeds,
        noise=noise,
        perception=perception,
        perturb=perturb,
        relabel=relabel,
        directory=directory,
    )
    if cache and path.exists():
        return torch.load(path, weights_only=True)

    results: dict[tuple[str, int], dict[str, np.ndarray]] = {}
    timing: dict[str, Any] = {}
    jobs_by_scenario = [
        [(world, sc, s, noise, perception, perturb, relabel) for s in seeds] for sc in scenarios
    ]
    pool = mp.get_context("fork").Pool(workers, _init_worker) if workers > 1 else None
    try:
        for sc, jobs in zip(scenarios, jobs_by_scenario, strict=True):
            it = pool.imap_unordered(_job, jobs) if pool is not None else map(_job, jobs)
            name = w.scenario_name(sc)
            bar = tqdm(it, total=len(jobs), desc=f"{name:>12}", disable=not progress)
            entry = timing.setdefault(name, {"samples": 0, "seconds": 0.0, "episodes": 0})
            for got, seed, data, seconds in bar:
                results[(got, seed)] = data
                entry["samples"] += len(data["frame"])
                entry["seconds"] += seconds
                entry["episodes"] += 1
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    stacked = concat_episodes(
        [results[(w.scenario_name(sc), s)] for sc in scenarios for s in seeds]
    )
    if stats is not None:
        stats.update(timing)
    if cache:
        save_data(stacked, path)
    return stacked


def simulate_split(
    split: str,
    episodes: int,
    *,
    world: str = "highway",
    workers: int = 2,
    progress: bool = True,
) -> dict[str, Tensor]:
    """``episodes`` expert episodes per scenario of ``world`` from a seed split (cached).

    See :func:`generate`; the cache makes a second call with the same arguments (in this
    or another process) a file read.
    """
    return generate(
        world,
        get_world(world).SCENARIO_NAMES,
        split_seeds(split, episodes),
        workers=workers,
        progress=progress,
    )
