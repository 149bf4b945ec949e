"""Driving data for the reference VAD-like planner: highway-env episodes cut into samples.

Each episode (one scenario, one seed) is simulated once with an IDM/MOBIL expert ego
(:func:`examples.vad_like.sim.make_env`); every 0.5 s (2 Hz) the perception of the
frame is read with :func:`examples.vad_like.sim.observe` and all vehicles are logged; the
future labels are cut from the log afterwards (no extra simulation). Frames whose
future would include an ego collision are dropped.

Sample format (one dict of tensors per frame; :func:`collate` stacks them along a new
first dimension B; all coordinates in the **ego frame at the sample time**: x forward,
y left, origin at the ego centre, ego heading 0, metres; float32 unless noted):

========================  =====================  ===============================================
key                       shape                  meaning
========================  =====================  ===============================================
``centerlines``           (MAX_LANES, POINTS, 2)  perceived lane centerlines, nearest lane first,
                                                  each cropped 10 m behind .. 60 m ahead of the
                                                  ego's projection; zeros where masked
``lane_mask``             (MAX_LANES,) bool       lane slot holds a perceived lane
``point_mask``            (MAX_LANES, POINTS) bool point valid (within 70 m of the ego)
``agent_states``          (MAX_AGENTS, 7)         (x, y, heading, length, width, vx, vy) of the
                                                  other vehicles within 60 m, nearest first;
                                                  heading in rad (counter-clockwise), velocity
                                                  in m/s in the ego frame (not relative)
``agent_mask``            (MAX_AGENTS,) bool      agent slot valid
``agent_future``          (MAX_AGENTS, T, 2)      true future centres at +0.5 s .. +3 s
``agent_future_mask``     (MAX_AGENTS, T) bool    future step known (the vehicle still exists)
``ego_future``            (T, 2)                  expert future WITH the configured
                                                  :class:`~examples.vad_like.scenarios.ExpertNoise`
``ego_future_clean``      (T, 2)                  the logged future with the commanded noise
                                                  offset taken out at every step
``ego_future_expert``     (T, 2)                  only with ``relabel=True``: the *clean*
                                                  expert's future from this frame's state (a
                                                  branch rollout, see below)
``ego_future_mask``       (T,) bool               future step valid
``ego_state``             (4,)                    (speed m/s, yaw rate rad/s counter-clockwise,
                                                  acceleration m/s^2, current lane width m)
``ego_size``              (2,)                    (length, width), metres
``command``               () long                 index into :data:`COMMANDS`: follow (highway,
                                                  overtake, merge) or left/right/straight (route
                                                  of roundabout and intersection)
``goal``                  (2,)                    point GOAL_DISTANCE (40 m) ahead along the
                                                  route (along the road without a route)
``scenario``              () long                 index into ``scenarios.SCENARIOS``
``seed``                  () long                 episode seed
``frame``                 () long                 frame index in the episode (2 Hz)
========================  =====================  ===============================================

``relabel=True`` (:func:`generate_episode`, :func:`generate`) adds DART-style labels: at
every sample frame the simulator is copied (``copy.deepcopy`` of the environment, its random
state included), the copy's expert has its noise switched off, and the copy runs ``T``
steps; the clean expert's positions are ``ego_future_expert``. Other vehicles react to
the branch as they would have. The noisy expert's states then carry the labels of the
expert the data is meant to teach. Frames whose branch crashes are dropped (the clean
expert could not recover from them). A branch costs about six simulator steps.

Constants: ``T = 6`` future steps of ``DT = 0.5`` s, ``MAX_LANES = 16``, ``POINTS = 20``,
``MAX_AGENTS = 16``, ``COMMANDS = ("follow", "left", "right", "straight")``.

:func:`generate` runs episodes in a process pool, shows tqdm progress bars and caches the
stacked result as a ``.pt`` file under ``$PGS_DATA_DIR`` (default
``~/.cache/pgs_supervision/vad_like``), keyed by :data:`VERSION` and a hash of the whole
configuration. :class:`DrivingDataset` wraps the stacked dict for a ``DataLoader``.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import multiprocessing as mp
import os
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .scenarios import (
    DEFAULT_NOISE,
    SCENARIOS,
    ExpertNoise,
    Scenario,
    scenario_index,
)

__all__ = [
    "COMMANDS",
    "DT",
    "KEYS",
    "MAX_AGENTS",
    "MAX_LANES",
    "POINTS",
    "VERSION",
    "DrivingDataset",
    "T",
    "cache_dir",
    "cache_path",
    "collate",
    "concat_episodes",
    "generate",
    "generate_episode",
    "generate_policy_episode",
    "keys",
    "save_data",
    "to_tensors",
]

T = 6
DT = 0.5
MAX_LANES = 16
POINTS = 20
MAX_AGENTS = 16
COMMANDS = ("follow", "left", "right", "straight")
VERSION = "vad_like-data-2"
"""Bump whenever the generator's output changes: it keys the cache."""

KEYS = (
    "centerlines",
    "lane_mask",
    "point_mask",
    "agent_states",
    "agent_mask",
    "agent_future",
    "agent_future_mask",
    "ego_future",
    "ego_future_clean",
    "ego_future_mask",
    "decision",
    "ego_state",
    "ego_size",
    "command",
    "goal",
    "scenario",
    "seed",
    "frame",
)


def _perception_default() -> Any:
    from .sim import Perception

    return Perception()


def generate_episode(
    scenario: Scenario,
    seed: int,
    *,
    noise: ExpertNoise = DEFAULT_NOISE,
    perception: Any = None,
    perturb: Any = None,
    relabel: bool = False,
) -> dict[str, np.ndarray]:
    """Simulates one episode and returns its samples stacked along a first axis (numpy).

    Args:
        scenario: the scenario.
        seed: the episode seed.
        noise: expert noise, executed by the expert in the simulator.
        perception: a :class:`~examples.vad_like.sim.Perception` (default: mild errors).
        perturb: a :class:`~examples.vad_like.sim.StartPerturbation` (recovery data) or None.
        relabel: add ``ego_future_expert``, the clean expert's future from every sample
            frame's state (a branch rollout per frame; see the module docstring).

    Returns:
        dict over :func:`keys` of arrays with a leading frame axis N (N may be 0).
    """
    from . import sim

    if perception is None:
        perception = sim.Perception()
    env = sim.make_env(scenario, seed, noise=noise, perturb=perturb)
    u: Any = env.unwrapped
    n_samples = round(scenario.duration / DT)
    n_frames = n_samples + T
    obs: list[dict[str, np.ndarray]] = []
    agent_ids: list[list[int]] = []
    ego_xy = np.zeros((n_frames, 2))
    ego_h = np.zeros(n_frames)
    crashed = np.zeros(n_frames, dtype=bool)
    offset = np.zeros(n_frames)
    lane_id = np.zeros(n_frames, dtype=np.int64)
    changing = np.zeros(n_frames, dtype=bool)
    branch_xy = np.zeros((n_samples, T, 2))
    branch_crashed = np.zeros(n_samples, dtype=bool)
    world: list[dict[int, np.ndarray]] = []
    for k in range(n_frames):
        ego = u.vehicle
        ego_xy[k], ego_h[k], crashed[k] = ego.position, ego.heading, ego.crashed
        offset[k] = ego.noise_offset() if hasattr(ego, "noise_offset") else 0.0
        lane_id[k] = hash(ego.lane_index) if ego.lane_index is not None else 0
        changing[k] = ego.lane_index is not None and ego.target_lane_index != ego.lane_index
        world.append({id(v): v.position.copy() for v in sim.perceivable(u.road, ego)})
        if k < n_samples:
            rng = np.random.default_rng([int(seed), k, 0x9E7])
            sample, ids, _ = sim._observe(env, perception, rng)
            obs.append(sample)
            agent_ids.append(ids)
            if relabel:
                branch_xy[k], branch_crashed[k] = _clean_branch(u)
        if k < n_frames - 1:
            u.step(None)
    env.close()

    crash_frames = np.flatnonzero(crashed)
    first_crash = int(crash_frames[0]) if len(crash_frames) else n_frames
    names = keys(relabel)
    out: dict[str, list[np.ndarray]] = {key: [] for key in names}
    sid = scenario_index(scenario)
    for k in range(n_samples):
        if k + T >= first_crash:
            break
        if relabel and branch_crashed[k]:
            continue
        sample = obs[k]
        fut = np.arange(k + 1, k + 1 + T)
        clean = sim.world_to_ego(ego_xy[fut], ego_xy[k], ego_h[k]).astype(np.float32)
        dheading = sim.heading_to_ego(ego_h[fut], ego_h[k])
        # The logged future is what the (noisy) expert drove; the clean reference removes
        # the commanded offset at every future point (along the left normal there).
        normal = np.stack([-np.sin(dheading), np.cos(dheading)], axis=-1)
        noisy = clean
        clean = (noisy - offset[fut, None] * normal).astype(np.float32)
        # A decision frame: a lane change under way now or started within the horizon,
        # or the lane id changing within it (merging, exits).
        window = np.arange(k, k + T + 1)
        decision = bool(changing[window].any() or len(set(lane_id[window].tolist())) > 1)
        a_future, a_mask = _agent_futures(
            agent_ids[k], [world[f] for f in fut], ego_xy[k], ego_h[k]
        )
        full = {
            **sample,
            "agent_future": a_future,
            "agent_future_mask": a_mask,
            "ego_future": noisy,
            "ego_future_clean": clean,
            "ego_future_expert": (
                sim.world_to_ego(branch_xy[k], ego_xy[k], ego_h[k]).astype(np.float32)
                if relabel
                else None
            ),
            "ego_future_mask": np.ones((T,), dtype=bool),
            "decision": np.array(decision),
            "scenario": np.array(sid, dtype=np.int64),
            "seed": np.array(seed, dtype=np.int64),
            "frame": np.array(k, dtype=np.int64),
        }
        for key in names:
            out[key].append(full[key])
    return {key: _stack(key, vals) for key, vals in out.items()}


def generate_policy_episode(
    policy: Any,
    scenario: Scenario,
    seed: int,
    *,
    perception: Any = None,
    episode: Any = None,
) -> dict[str, np.ndarray]:
    """DAgger data: the states ``policy`` drives to in closed loop, labelled by the expert.

    ``policy`` drives the episode through :func:`examples.vad_like.closed_loop.run_episode`
    (until it ends, crashes or leaves the road). At every 2 Hz frame, before the policy
    plans, the frame is perceived as in :func:`generate_episode` (the same perception
    random stream) and labelled by :func:`examples.vad_like.sim.expert_branch`: the clean
    expert's next ``T`` steps from the ego's state, with the episode's expert target
    speed. Frames whose branch crashes are dropped.

    Args:
        policy: a closed-loop policy (``name``, ``reset(env, seed)``, ``plan(env, frame)``).
        scenario: the scenario.
        seed: the episode seed.
        perception: a :class:`~examples.vad_like.sim.Perception` (default: mild errors).
        episode: a :class:`~examples.vad_like.closed_loop.EpisodeConfig` (default: the
            scenario's duration, pure pursuit).

    Returns:
        dict over :func:`keys` ``(relabel=True)`` of arrays with a leading frame axis;
        ``ego_future``, ``ego_future_clean`` and ``ego_future_expert`` all hold the
        expert's label. ``agent_future_mask`` is False for steps past the episode's end.
    """
    from . import sim
    from .closed_loop import EpisodeConfig, run_episode

    if perception is None:
        perception = sim.Perception()
    episode = episode or EpisodeConfig(duration=scenario.duration, controller="pure_pursuit")
    expert_env: Any = sim.make_env(scenario, seed)
    target_speed = float(expert_env.unwrapped.vehicle.target_speed)
    expert_env.close()
    frames: list[dict[str, Any]] = []

    def record(env: Any, k: int) -> None:
        u = env.unwrapped
        ego = u.vehicle
        rng = np.random.default_rng([int(seed), k, 0x9E7])
        sample, ids, _ = sim._observe(env, perception, rng)
        xy, crashed = sim.expert_branch(env, T, target_speed=target_speed)
        lane_now = ego.lane_index
        lane_end = u.road.network.get_closest_lane_index(xy[-1])
        frames.append(
            {
                "sample": sample,
                "ids": ids,
                "ego_xy": np.array(ego.position, dtype=float),
                "ego_h": float(ego.heading),
                "world": {id(v): v.position.copy() for v in sim.perceivable(u.road, ego)},
                "branch": xy,
                "crashed": crashed,
                "decision": lane_now is not None and lane_end != lane_now,
            }
        )

    run_episode(policy, scenario, seed, episode, reference_distance=1.0, on_frame=record)
    names = keys(relabel=True)
    out: dict[str, list[np.ndarray]] = {key: [] for key in names}
    sid = scenario_index(scenario)
    for k, fr in enumerate(frames):
        if fr["crashed"]:
            continue
        label = sim.world_to_ego(fr["branch"], fr["ego_xy"], fr["ego_h"]).astype(np.float32)
        later = [f["world"] for f in frames[k + 1 : k + 1 + T]]
        a_future, a_mask = _agent_futures(fr["ids"], later, fr["ego_xy"], fr["ego_h"])
        full = {
            **fr["sample"],
            "agent_future": a_future,
            "agent_future_mask": a_mask,
            "ego_future": label,
            "ego_future_clean": label,
            "ego_future_expert": label,
            "ego_future_mask": np.ones((T,), dtype=bool),
            "decision": np.array(fr["decision"]),
            "scenario": np.array(sid, dtype=np.int64),
            "seed": np.array(seed, dtype=np.int64),
            "frame": np.array(k, dtype=np.int64),
        }
        for key in names:
            out[key].append(full[key])
    return {key: _stack(key, vals) for key, vals in out.items()}


def _agent_futures(
    ids: Sequence[int], worlds: Sequence[dict[int, np.ndarray]], ego_xy: Any, ego_h: float
) -> tuple[np.ndarray, np.ndarray]:
    """(MAX_AGENTS, T, 2) futures in the ego frame and their (MAX_AGENTS, T) mask.

    ``worlds[j]`` maps a vehicle id to its world position at future step ``j``; fewer
    than ``T`` worlds (the episode ended) leave the remaining steps masked.
    """
    from .sim import world_to_ego

    a_future = np.zeros((MAX_AGENTS, T, 2), dtype=np.float32)
    a_mask = np.zeros((MAX_AGENTS, T), dtype=bool)
    for slot, vid in enumerate(ids):
        for j, world in enumerate(worlds[:T]):
            xy = world.get(vid)
            if xy is not None:
                a_future[slot, j] = world_to_ego(xy, ego_xy, ego_h)
                a_mask[slot, j] = True
    return a_future, a_mask


def keys(relabel: bool = False) -> tuple[str, ...]:
    """The sample keys: :data:`KEYS`, plus ``ego_future_expert`` with ``relabel``."""
    return (*KEYS, "ego_future_expert") if relabel else KEYS


def _clean_branch(env: Any) -> tuple[np.ndarray, bool]:
    """The clean expert's next ``T`` steps from ``env``'s state, ``env`` left untouched.

    Returns:
        (T, 2) world positions of the branch's ego, and whether it crashed.
    """
    from .sim import drive_copy

    branch = copy.deepcopy(env)
    if hasattr(branch.vehicle, "noise"):
        branch.vehicle.noise = ExpertNoise()
    return drive_copy(branch, T)


_SHAPES: dict[str, tuple[tuple[int, ...], Any]] = {
    "centerlines": ((MAX_LANES, POINTS, 2), np.float32),
    "lane_mask": ((MAX_LANES,), bool),
    "point_mask": ((MAX_LANES, POINTS), bool),
    "agent_states": ((MAX_AGENTS, 7), np.float32),
    "agent_mask": ((MAX_AGENTS,), bool),
    "agent_future": ((MAX_AGENTS, T, 2), np.float32),
    "agent_future_mask": ((MAX_AGENTS, T), bool),
    "ego_future": ((T, 2), np.float32),
    "ego_future_clean": ((T, 2), np.float32),
    "ego_future_expert": ((T, 2), np.float32),
    "ego_future_mask": ((T,), bool),
    "decision": ((), bool),
    "ego_state": ((4,), np.float32),
    "ego_size": ((2,), np.float32),
    "command": ((), np.int64),
    "goal": ((2,), np.float32),
    "scenario": ((), np.int64),
    "seed": ((), np.int64),
    "frame": ((), np.int64),
}


def _stack(key: str, values: list[np.ndarray]) -> np.ndarray:
    shape, dtype = _SHAPES[key]
    if not values:
        return np.zeros((0, *shape), dtype=dtype)
    return np.stack(values).astype(dtype, copy=False)


def to_tensors(sample: dict[str, np.ndarray]) -> dict[str, Tensor]:
    """Converts a numpy sample (or stacked samples) to tensors, dtypes and shapes kept.

    ``np.array(order="C")`` rather than ``np.ascontiguousarray``, which turns the 0-d
    entries (``command``, ``scenario``, ...) into shape (1,).
    """
    return {k: torch.from_numpy(np.array(v, order="C")) for k, v in sample.items()}


def collate(samples: Sequence[dict[str, Tensor]]) -> dict[str, Tensor]:
    """Stacks per-sample dicts along a new first dimension (``torch.stack`` per key)."""
    if not samples:
        raise ValueError("collate needs at least one sample")
    return {k: torch.stack([s[k] for s in samples]) for k in samples[0]}


# -------------------------------------------------------------------------- generation
def cache_dir() -> Path:
    """``$PGS_DATA_DIR`` or ``~/.cache/pgs_supervision/vad_like``."""
    env = os.environ.get("PGS_DATA_DIR")
    return Path(env) if env else Path.home() / ".cache" / "pgs_supervision" / "vad_like"


def _config_key(
    scenarios: Sequence[Scenario],
    seeds: Sequence[int],
    noise: ExpertNoise,
    perception: Any,
    perturb: Any = None,
    relabel: bool = False,
) -> str:
    payload: dict[str, Any] = {
        "version": VERSION,
        "scenarios": [dataclasses.asdict(s) for s in scenarios],
        "seeds": [int(s) for s in seeds],
        "noise": dataclasses.asdict(noise),
        "perception": dataclasses.asdict(perception),
        "perturb": dataclasses.asdict(perturb) if perturb is not None else None,
        "constants": [T, DT, MAX_LANES, POINTS, MAX_AGENTS, list(COMMANDS)],
    }
    if relabel:  # only then: the keys of data without branch labels stay as they were
        payload["relabel"] = True
    blob = json.dumps(payload, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:20]


def cache_path(
    scenarios: Sequence[Scenario],
    seeds: Sequence[int],
    *,
    noise: ExpertNoise = DEFAULT_NOISE,
    perception: Any = None,
    perturb: Any = None,
    relabel: bool = False,
    directory: str | os.PathLike[str] | None = None,
) -> Path:
    """The cache file :func:`generate` reads or writes for this configuration."""
    perception = perception if perception is not None else _perception_default()
    key = _config_key(scenarios, seeds, noise, perception, perturb, relabel)
    folder = Path(directory) if directory is not None else cache_dir()
    return folder / f"{VERSION}-{key}.pt"


def _job(
    args: tuple[Scenario, int, ExpertNoise, Any, Any, bool],
) -> tuple[str, int, dict, float]:
    scenario, seed, noise, perception, perturb, relabel = args
    t0 = time.perf_counter()
    data = generate_episode(
        scenario, seed, noise=noise, perception=perception, perturb=perturb, relabel=relabel
    )
    return scenario.name, seed, data, time.perf_counter() - t0


def _init_worker() -> None:
    torch.set_num_threads(1)


def generate(
    scenarios: Iterable[Scenario] = SCENARIOS,
    seeds: Iterable[int] = range(20),
    *,
    noise: ExpertNoise = DEFAULT_NOISE,
    perception: Any = None,
    perturb: Any = None,
    relabel: bool = False,
    workers: int = 2,
    progress: bool = True,
    cache: bool = True,
    directory: str | os.PathLike[str] | None = None,
    stats: dict[str, Any] | None = None,
) -> dict[str, Tensor]:
    """All samples of every (scenario, seed) episode, stacked (see the module docstring).

    Args:
        scenarios: the scenarios (default: all of :data:`scenarios.SCENARIOS`).
        seeds: episode seeds, used for every scenario (see ``scenarios.split_seeds``).
        noise: expert noise, executed by the expert (``ExpertNoise()`` for a clean expert).
        perception: a :class:`~examples.vad_like.sim.Perception` (default: mild errors).
        perturb: a :class:`~examples.vad_like.sim.StartPerturbation` for recovery data.
        relabel: add the clean expert's branch labels ``ego_future_expert``.
        workers: processes; 0 or 1 generates in this process.
        progress: show a tqdm bar per scenario.
        cache: read/write the ``.pt`` cache.
        directory: the cache file's directory (default :func:`cache_dir`).
        stats: if given, filled with per-scenario ``{"samples", "seconds", "episodes"}``
            (episode-time seconds summed over workers) when generation runs.

    Returns:
        dict over :func:`keys` of stacked tensors with leading dimension N, ordered by
        scenario, then seed, then frame.
    """
    from tqdm.auto import tqdm

    scenarios = list(scenarios)
    seeds = [int(s) for s in seeds]
    perception = perception if perception is not None else _perception_default()
    path = cache_path(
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
        [(sc, s, noise, perception, perturb, relabel) for s in seeds] for sc in scenarios
    ]
    pool = mp.get_context("fork").Pool(workers, _init_worker) if workers > 1 else None
    try:
        for sc, jobs in zip(scenarios, jobs_by_scenario, strict=True):
            it = pool.imap_unordered(_job, jobs) if pool is not None else map(_job, jobs)
            bar = tqdm(it, total=len(jobs), desc=f"{sc.name:>12}", disable=not progress)
            entry = timing.setdefault(sc.name, {"samples": 0, "seconds": 0.0, "episodes": 0})
            for name, seed, data, seconds in bar:
                results[(name, seed)] = data
                entry["samples"] += len(data["frame"])
                entry["seconds"] += seconds
                entry["episodes"] += 1
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    stacked = concat_episodes([results[(sc.name, s)] for sc in scenarios for s in seeds])
    if stats is not None:
        stats.update(timing)
    if cache:
        save_data(stacked, path)
    return stacked


def concat_episodes(episodes: Sequence[dict[str, np.ndarray]]) -> dict[str, Tensor]:
    """Episodes' samples (numpy, one dict per episode, the same keys) as one tensor dict.

    Raises:
        ValueError: ``episodes`` is empty.
    """
    if not episodes:
        raise ValueError("`episodes` is empty")
    return {k: torch.from_numpy(np.concatenate([d[k] for d in episodes])) for k in episodes[0]}


def save_data(data: dict[str, Tensor], path: str | os.PathLike[str]) -> None:
    """``torch.save`` to ``path`` through a temporary file, so readers never see half of it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    torch.save(data, tmp)
    os.replace(tmp, path)


class DrivingDataset(torch.utils.data.Dataset):
    """A map-style dataset over the stacked dict of :func:`generate`.

    Args:
        data: dict of tensors sharing the leading dimension N.

    Shape:
        ``dataset[i]`` is a dict of per-sample tensors (see the module docstring); use
        :func:`collate` (or the default collate) in a ``DataLoader``.
    """

    def __init__(self, data: dict[str, Tensor]) -> None:
        lengths = {k: len(v) for k, v in data.items()}
        if len(set(lengths.values())) > 1:
            raise ValueError(f"`data` tensors must share their first dimension, got {lengths}")
        self.data = data
        self._len = next(iter(lengths.values())) if lengths else 0

    def __len__(self) -> int:
        return self._len

    def __getitem__(self, index: int) -> dict[str, Tensor]:
        return {k: v[index] for k, v in self.data.items()}
