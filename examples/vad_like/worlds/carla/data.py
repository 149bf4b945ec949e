"""CARLA-town expert episodes cut into samples (:mod:`examples.vad_like.samples`).

Each episode (one scenario, one seed) is laid out by :func:`.scenarios.build_world` with
the expert as the ego's driver, executing the episode's :class:`~examples.vad_like.noise.
ExpertNoise`, and simulated once; every 0.5 s (five 0.1 s steps) the frame is perceived
(:func:`.perception.observe`) and every vehicle is logged; the future labels are cut from
the log afterwards. Frames whose future would include an ego collision are dropped.

``ego_future_clean`` takes the commanded noise offset out of the logged future (along the
left normal at each future point), as in highway-env; while the ego stands (at a light,
in a queue, giving way) the offset taken out is the one it stopped with, since the
commanded wobble cannot move a standing vehicle (taking it out would give the clean
label sideways jumps of up to the wobble's amplitude while standing).

``decision`` marks frames with a lane change under way or started within the horizon
(the driver's last lane change less than 3 s before a frame of the window), or the ego's
lane (a chain of lanelets) changing within it (merging, junctions). ``relabel=True`` adds
``ego_future_expert``: at every sample frame the world is copied
(:meth:`.world.CarlaWorld.branch`), the copy's ego drives without noise for ``T`` frames
and its positions are the labels; frames whose branch collides are dropped.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Sequence
from typing import Any

import numpy as np

from ...noise import DEFAULT_NOISE, ExpertNoise, StartPerturbation
from ...samples import COMMANDS, DT, MAX_AGENTS, MAX_LANES, POINTS, T, keys, labelled, stack
from .driving import to_vehicle_frame
from .perception import Perception, observe
from .scenarios import SCENARIO_NAMES, CarlaScenario, build_world, scenario_by_name
from .town import wrap
from .world import DT_SIM, CarlaWorld, step_worlds

__all__ = ["STANDING", "STEPS_PER_FRAME", "VERSION", "data_file", "generate_episode"]

VERSION = "vad_like-carla-data-2"
"""Bump whenever the generator's output changes: it keys the cache."""

STEPS_PER_FRAME = round(DT / DT_SIM)
"""Simulation steps per 2 Hz frame."""

STANDING = 0.5
"""Below this speed (m/s) the ego's noise offset is frozen for the clean labels."""


def _scenario(scenario: CarlaScenario | str) -> CarlaScenario:
    return scenario_by_name(scenario) if isinstance(scenario, str) else scenario


def advance(worlds: list[CarlaWorld], frames: int = 1) -> None:
    """Step ``worlds`` together by ``frames`` 2 Hz frames."""
    for _ in range(frames * STEPS_PER_FRAME):
        step_worlds(worlds)


def _clean_branch(world: CarlaWorld) -> tuple[np.ndarray, bool]:
    """The clean expert's next ``T`` frames from ``world``'s state (``world`` untouched).

    Returns:
        (T, 2) CARLA positions of the branch's ego, and whether it collided.
    """
    branch = world.branch(clean=True)
    out = np.zeros((T, 2))
    start = len(branch.records)
    for j in range(T):
        advance([branch])
        out[j] = branch.xy[0]
    return out, any(r.collision for r in branch.records[start:])


def generate_episode(
    scenario: CarlaScenario | str,
    seed: int,
    *,
    noise: ExpertNoise = DEFAULT_NOISE,
    perception: Perception | None = None,
    perturb: StartPerturbation | None = None,
    relabel: bool = False,
) -> dict[str, np.ndarray]:
    """Simulates one expert episode and returns its samples stacked along a first axis.

    Args:
        scenario: the scenario (or its name).
        seed: the episode seed.
        noise: the noise the expert executes.
        perception: a :class:`.perception.Perception` (default: mild errors).
        perturb: a start perturbation (recovery data) or None.
        relabel: add ``ego_future_expert`` (see the module docstring).

    Returns:
        dict over :func:`examples.vad_like.samples.keys` of arrays with a leading frame
        axis N (N may be 0).
    """
    sc = _scenario(scenario)
    perception = perception if perception is not None else Perception()
    world = build_world(sc, seed, noise=noise, perturb=perturb)
    n_samples = round(sc.duration / DT)
    n_frames = n_samples + T
    ego_xy = np.zeros((n_frames, 2))
    ego_yaw = np.zeros(n_frames)
    crashed = np.zeros(n_frames, dtype=bool)
    offset = np.zeros(n_frames)
    lane = np.zeros(n_frames, dtype=np.int64)
    changing = np.zeros(n_frames, dtype=bool)
    positions: list[np.ndarray] = []
    obs: list[dict[str, np.ndarray]] = []
    agent_ids: list[list[int]] = []
    branch_xy = np.zeros((n_samples, T, 2))
    branch_crashed = np.zeros(n_samples, dtype=bool)
    town = world.town
    for k in range(n_frames):
        ego = world.ego
        ego_xy[k], ego_yaw[k] = world.xy[0], world.yaw[0]
        crashed[k] = bool(world.records) and world.records[-1].collision
        # a standing vehicle cannot move sideways: while the ego stands (under
        # STANDING m/s) the offset it drives with is the one it stopped with
        standing = k > 0 and float(world.v[0]) < STANDING
        offset[k] = offset[k - 1] if standing else ego.offset(world.time, float(world.v[0]))
        lane[k] = int(town.lane_of[ego.path.lanelet_at(ego.s)])
        changing[k] = world.time - ego.changed_at < 3.0
        positions.append(world.xy.copy())
        if k < n_samples:
            rng = np.random.default_rng([int(seed), k, 0x9E7])
            sample, ids = observe(world, perception, rng)
            obs.append(sample)
            agent_ids.append(ids)
            if relabel:
                branch_xy[k], branch_crashed[k] = _clean_branch(world)
        if k < n_frames - 1:
            advance([world])
            crashed[k] |= any(r.collision for r in world.records[-STEPS_PER_FRAME:])

    hits = np.flatnonzero(crashed)
    first_crash = int(hits[0]) + 1 if len(hits) else n_frames
    names = keys(relabel)
    out: dict[str, list[np.ndarray]] = {key: [] for key in names}
    sid = SCENARIO_NAMES.index(sc.name)
    for k in range(n_samples):
        if k + T >= first_crash:
            break
        if relabel and branch_crashed[k]:
            continue
        fut = np.arange(k + 1, k + 1 + T)
        noisy = to_vehicle_frame(ego_xy[fut], ego_xy[k], ego_yaw[k]).astype(np.float32)
        dheading = -wrap(ego_yaw[fut] - ego_yaw[k])  # counter-clockwise, ego frame
        normal = np.stack([-np.sin(dheading), np.cos(dheading)], axis=-1)
        clean = (noisy - offset[fut, None] * normal).astype(np.float32)
        window = np.arange(k, k + T + 1)
        decision = bool(changing[window].any() or len(set(lane[window].tolist())) > 1)
        a_future = np.zeros((MAX_AGENTS, T, 2), dtype=np.float32)
        a_mask = np.zeros((MAX_AGENTS, T), dtype=bool)
        for slot, vid in enumerate(agent_ids[k]):
            track = np.stack([positions[f][vid] for f in fut])
            a_future[slot] = to_vehicle_frame(track, ego_xy[k], ego_yaw[k])
            a_mask[slot] = True
        full = labelled(
            obs[k],
            agent_future=a_future,
            agent_future_mask=a_mask,
            ego_future=noisy,
            ego_future_clean=clean,
            ego_future_expert=(
                to_vehicle_frame(branch_xy[k], ego_xy[k], ego_yaw[k]).astype(np.float32)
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


def data_file(
    scenarios: Sequence[CarlaScenario | str],
    seeds: Sequence[int],
    *,
    noise: ExpertNoise = DEFAULT_NOISE,
    perception: Perception | None = None,
    perturb: StartPerturbation | None = None,
    relabel: bool = False,
) -> str:
    """The cache file name of this configuration: ``<VERSION>-<hash>.pt``.

    The hash covers the scenarios (their whole description), the seeds, the noise, the
    perception, the start perturbation, the branch labels and the sample constants.
    """
    payload: dict[str, Any] = {
        "version": VERSION,
        "scenarios": [dataclasses.asdict(_scenario(s)) for s in scenarios],
        "seeds": [int(s) for s in seeds],
        "noise": dataclasses.asdict(noise),
        "perception": dataclasses.asdict(perception if perception is not None else Perception()),
        "perturb": dataclasses.asdict(perturb) if perturb is not None else None,
        "relabel": bool(relabel),
        "constants": [T, DT, MAX_LANES, POINTS, MAX_AGENTS, list(COMMANDS)],
    }
    blob = json.dumps(payload, sort_keys=True, default=str).encode()
    return f"{VERSION}-{hashlib.sha256(blob).hexdigest()[:20]}.pt"
