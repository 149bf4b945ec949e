"""highway-env expert episodes cut into samples (:mod:`examples.vad_like.samples`).

Each episode (one scenario, one seed) is simulated once with an IDM/MOBIL expert ego
(:func:`.sim.make_env`); every 0.5 s (2 Hz) the perception of the frame is read with
:func:`.perception.observe_frame` and all vehicles are logged; the future labels are cut
from the log afterwards (no extra simulation). Frames whose future would include an ego
collision are dropped.

In this world: centerlines are cropped 10 m behind .. 60 m ahead of the ego's projection
and masked beyond 70 m; agents are the other vehicles *and* the static ``road.objects``
within 80 m; ``command`` is follow (highway, overtake, merge) or left/right/straight (the
route of roundabout and intersection); ``goal`` is 40 m ahead along the route;
``scenario`` indexes :data:`.scenarios.SCENARIOS`.

``relabel=True`` (:func:`generate_episode`) adds DART-style labels: at every sample frame
the simulator is copied (``copy.deepcopy`` of the environment, its random state
included), the copy's expert has its noise switched off, and the copy runs ``T`` steps;
the clean expert's positions are ``ego_future_expert``. Other vehicles react to the branch
as they would have. The noisy expert's states then carry the labels of the expert the
data is meant to teach. Frames whose branch crashes are dropped (the clean expert could
not recover from them). A branch costs about six simulator steps.

:func:`generate_policy_episode` is DAgger's data: the states a policy drives to in closed
loop, labelled by :func:`.sim.expert_branch`.

:func:`data_file` names the cache file of a configuration (:data:`VERSION` and a hash of
everything the data depend on) for :func:`examples.vad_like.data.generate`.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
from collections.abc import Sequence
from typing import Any

import numpy as np

from ...closed_loop import run_episode
from ...episodes import EpisodeConfig
from ...noise import DEFAULT_NOISE, ExpertNoise, StartPerturbation
from ...samples import COMMANDS, DT, MAX_AGENTS, MAX_LANES, POINTS, T, keys, labelled, stack
from . import perception as perc
from . import sim
from .frames import heading_to_ego, world_to_ego
from .scenarios import Scenario, scenario_by_name, scenario_index

__all__ = ["VERSION", "data_file", "generate_episode", "generate_policy_episode"]

VERSION = "vad_like-data-2"
"""Bump whenever the generator's output changes: it keys the cache."""


def _scenario(scenario: Scenario | str) -> Scenario:
    return scenario_by_name(scenario) if isinstance(scenario, str) else scenario


def generate_episode(
    scenario: Scenario | str,
    seed: int,
    *,
    noise: ExpertNoise = DEFAULT_NOISE,
    perception: perc.Perception | None = None,
    perturb: StartPerturbation | None = None,
    relabel: bool = False,
) -> dict[str, np.ndarray]:
    """Simulates one episode and returns its samples stacked along a first axis (numpy).

    Args:
        scenario: the scenario (or its name).
        seed: the episode seed.
        noise: expert noise, executed by the expert in the simulator.
        perception: a :class:`.perception.Perception` (default: mild errors).
        perturb: a start perturbation (recovery data) or None.
        relabel: add ``ego_future_expert``, the clean expert's future from every sample
            frame's state (a branch rollout per frame; see the module docstring).

    Returns:
        dict over :func:`examples.vad_like.samples.keys` of arrays with a leading frame
        axis N (N may be 0).
    """
    scenario = _scenario(scenario)
    if perception is None:
        perception = perc.Perception()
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
        world.append({id(v): v.position.copy() for v in perc.perceivable(u.road, ego)})
        if k < n_samples:
            rng = np.random.default_rng([int(seed), k, 0x9E7])
            sample, ids, _ = perc.observe_frame(env, perception, rng)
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
        clean = world_to_ego(ego_xy[fut], ego_xy[k], ego_h[k]).astype(np.float32)
        dheading = heading_to_ego(ego_h[fut], ego_h[k])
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
        full = labelled(
            sample,
            agent_future=a_future,
            agent_future_mask=a_mask,
            ego_future=noisy,
            ego_future_clean=clean,
            ego_future_expert=(
                world_to_ego(branch_xy[k], ego_xy[k], ego_h[k]).astype(np.float32)
                if relabel
                else None
            ),
            decision=decision,
            scenario=sid,
            seed=seed,
            frame=k,
        )
        for key in names:
            out[key].append(full[key])
    return {key: stack(key, vals) for key, vals in out.items()}


def generate_policy_episode(
    policy: Any,
    scenario: Scenario | str,
    seed: int,
    *,
    perception: perc.Perception | None = None,
    episode: EpisodeConfig | None = None,
) -> dict[str, np.ndarray]:
    """DAgger data: the states ``policy`` drives to in closed loop, labelled by the expert.

    ``policy`` drives the episode through :func:`examples.vad_like.closed_loop.run_episode`
    (until it ends, crashes or leaves the road). At every 2 Hz frame, before the policy
    plans, the frame is perceived as in :func:`generate_episode` (the same perception
    random stream) and labelled by :func:`.sim.expert_branch`: the clean
    expert's next ``T`` steps from the ego's state, with the episode's expert target
    speed. Frames whose branch crashes are dropped.

    Args:
        policy: a closed-loop policy (``name``, ``reset(env, seed)``, ``plan(env, frame)``,
            or ``plan_batch(episodes)``).
        scenario: the scenario (or its name).
        seed: the episode seed.
        perception: a :class:`.perception.Perception` (default: mild errors).
        episode: an :class:`examples.vad_like.episodes.EpisodeConfig` (default: the
            scenario's duration, pure pursuit, this world).

    Returns:
        dict over :func:`examples.vad_like.samples.keys` ``(relabel=True)`` of arrays with
        a leading frame axis;
        ``ego_future``, ``ego_future_clean`` and ``ego_future_expert`` all hold the
        expert's label. ``agent_future_mask`` is False for steps past the episode's end.
    """
    scenario = _scenario(scenario)
    if perception is None:
        perception = perc.Perception()
    episode = episode or EpisodeConfig(
        duration=scenario.duration, controller="pure_pursuit", world="highway"
    )
    expert_env: Any = sim.make_env(scenario, seed)
    target_speed = float(expert_env.unwrapped.vehicle.target_speed)
    expert_env.close()
    frames: list[dict[str, Any]] = []

    def record(env: Any, k: int) -> None:
        u = env.unwrapped
        ego = u.vehicle
        rng = np.random.default_rng([int(seed), k, 0x9E7])
        sample, ids, _ = perc.observe_frame(env, perception, rng)
        xy, crashed = sim.expert_branch(env, T, target_speed=target_speed)
        lane_now = ego.lane_index
        lane_end = u.road.network.get_closest_lane_index(xy[-1])
        frames.append(
            {
                "sample": sample,
                "ids": ids,
                "ego_xy": np.array(ego.position, dtype=float),
                "ego_h": float(ego.heading),
                "world": {id(v): v.position.copy() for v in perc.perceivable(u.road, ego)},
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
        label = world_to_ego(fr["branch"], fr["ego_xy"], fr["ego_h"]).astype(np.float32)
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
    return {key: stack(key, vals) for key, vals in out.items()}


def _agent_futures(
    ids: Sequence[int], worlds: Sequence[dict[int, np.ndarray]], ego_xy: Any, ego_h: float
) -> tuple[np.ndarray, np.ndarray]:
    """(MAX_AGENTS, T, 2) futures in the ego frame and their (MAX_AGENTS, T) mask.

    ``worlds[j]`` maps a vehicle id to its world position at future step ``j``; fewer
    than ``T`` worlds (the episode ended) leave the remaining steps masked.
    """
    a_future = np.zeros((MAX_AGENTS, T, 2), dtype=np.float32)
    a_mask = np.zeros((MAX_AGENTS, T), dtype=bool)
    for slot, vid in enumerate(ids):
        for j, world in enumerate(worlds[:T]):
            xy = world.get(vid)
            if xy is not None:
                a_future[slot, j] = world_to_ego(xy, ego_xy, ego_h)
                a_mask[slot, j] = True
    return a_future, a_mask


def _clean_branch(env: Any) -> tuple[np.ndarray, bool]:
    """The clean expert's next ``T`` steps from ``env``'s state, ``env`` left untouched.

    Returns:
        (T, 2) world positions of the branch's ego, and whether it crashed.
    """
    branch = copy.deepcopy(env)
    if hasattr(branch.vehicle, "noise"):
        branch.vehicle.noise = ExpertNoise()
    return sim.drive_copy(branch, T)


def _config_key(
    scenarios: Sequence[Scenario],
    seeds: Sequence[int],
    noise: ExpertNoise,
    perception: perc.Perception,
    perturb: StartPerturbation | None = None,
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


def data_file(
    scenarios: Sequence[Scenario | str],
    seeds: Sequence[int],
    *,
    noise: ExpertNoise = DEFAULT_NOISE,
    perception: perc.Perception | None = None,
    perturb: StartPerturbation | None = None,
    relabel: bool = False,
) -> str:
    """The cache file name of this configuration: ``<VERSION>-<hash>.pt``.

    The hash covers the scenarios (their whole description), the seeds, the noise, the
    perception, the start perturbation, the branch labels and the sample constants.
    """
    key = _config_key(
        [_scenario(s) for s in scenarios],
        seeds,
        noise,
        perception if perception is not None else perc.Perception(),
        perturb,
        relabel,
    )
    return f"{VERSION}-{key}.pt"
