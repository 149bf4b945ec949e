"""The sample the planner reads and trains on, the same in every world.

One dict of arrays per 2 Hz frame; :func:`collate` stacks them along a new first dimension
B. All coordinates are in the library's right-handed **ego frame at the sample time**: x
forward, y left, origin at the ego centre, ego heading 0, metres; float32 unless noted::

        y (left)
        ^
        |      ego at the origin, heading 0 along +x
        +-----> x (forward)

========================  =====================  ===============================================
key                       shape                  meaning
========================  =====================  ===============================================
``centerlines``           (MAX_LANES, POINTS, 2)  perceived lane centerlines, nearest lane first;
                                                  zeros where masked
``lane_mask``             (MAX_LANES,) bool       lane slot holds a perceived lane
``point_mask``            (MAX_LANES, POINTS) bool point valid (within the perception range)
``agent_states``          (MAX_AGENTS, 7)         (x, y, heading, length, width, vx, vy) of the
                                                  perceived agents, nearest first; heading in
                                                  rad (counter-clockwise), velocity in m/s in
                                                  the ego frame (not relative)
``agent_mask``            (MAX_AGENTS,) bool      agent slot valid
``agent_future``          (MAX_AGENTS, T, 2)      true future centres at +0.5 s .. +3 s
``agent_future_mask``     (MAX_AGENTS, T) bool    future step known (the agent still exists)
``ego_future``            (T, 2)                  the logged expert future, WITH the noise the
                                                  expert executed (:mod:`.noise`)
``ego_future_clean``      (T, 2)                  the logged future with the commanded noise
                                                  offset taken out at every step
``ego_future_expert``     (T, 2)                  only in relabelled data: the *clean* expert's
                                                  future from this frame's state (DART labels)
``ego_future_mask``       (T,) bool               future step valid
``decision``              () bool                 a lane change or a lane-id change under way or
                                                  within the horizon
``ego_state``             (4,)                    (speed m/s, yaw rate rad/s counter-clockwise,
                                                  acceleration m/s^2, current lane width m)
``ego_size``              (2,)                    (length, width), metres
``command``               () long                 index into :data:`COMMANDS`
``goal``                  (2,)                    a point ahead along the route
``scenario``              () long                 index into the world's scenario names
``seed``                  () long                 episode seed
``frame``                 () long                 frame index in the episode (2 Hz)
========================  =====================  ===============================================

Constants: ``T = 6`` future steps of ``DT = 0.5`` s, ``MAX_LANES = 16``, ``POINTS = 20``,
``MAX_AGENTS = 16``, ``COMMANDS = ("follow", "left", "right", "straight")``. A world fills
these keys (:mod:`examples.vad_like.worlds`); everything downstream (training, the
open-loop metrics, the closed-loop runner) reads only them.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "COMMANDS",
    "DT",
    "KEYS",
    "MAX_AGENTS",
    "MAX_LANES",
    "POINTS",
    "SHAPES",
    "DrivingDataset",
    "T",
    "cache_dir",
    "collate",
    "concat_episodes",
    "keys",
    "labelled",
    "load_data",
    "save_data",
    "stack",
    "to_tensors",
]

T = 6
DT = 0.5
MAX_LANES = 16
POINTS = 20
MAX_AGENTS = 16
COMMANDS = ("follow", "left", "right", "straight")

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
"""The keys of every sample (relabelled data add ``ego_future_expert``)."""

SHAPES: dict[str, tuple[tuple[int, ...], Any]] = {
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
"""Per-sample shape and dtype of every key."""


def keys(relabel: bool = False) -> tuple[str, ...]:
    """The sample keys: :data:`KEYS`, plus ``ego_future_expert`` with ``relabel``."""
    return (*KEYS, "ego_future_expert") if relabel else KEYS


def labelled(
    observation: dict[str, Any],
    *,
    agent_future: np.ndarray,
    agent_future_mask: np.ndarray,
    ego_future: np.ndarray,
    ego_future_clean: np.ndarray,
    ego_future_expert: np.ndarray | None,
    decision: bool,
    scenario: int,
    seed: int,
    frame: int,
) -> dict[str, Any]:
    """One sample: a world's perceived ``observation`` and the frame's labels.

    Every world builds its samples here, so the label keys and their dtypes are declared
    once (``ego_future_expert`` is None unless the data are relabelled).
    """
    return {
        **observation,
        "agent_future": agent_future,
        "agent_future_mask": agent_future_mask,
        "ego_future": ego_future,
        "ego_future_clean": ego_future_clean,
        "ego_future_expert": ego_future_expert,
        "ego_future_mask": np.ones((T,), dtype=bool),
        "decision": np.array(decision),
        "scenario": np.array(scenario, dtype=np.int64),
        "seed": np.array(seed, dtype=np.int64),
        "frame": np.array(frame, dtype=np.int64),
    }


def stack(key: str, values: list[np.ndarray]) -> np.ndarray:
    """Frames' values of ``key`` stacked along a first axis, in the key's dtype.

    No frame gives an empty (0, ...) array of the right shape.
    """
    shape, dtype = SHAPES[key]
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


def concat_episodes(episodes: Sequence[dict[str, np.ndarray]]) -> dict[str, Tensor]:
    """Episodes' samples (numpy, one dict per episode, the same keys) as one tensor dict.

    Raises:
        ValueError: ``episodes`` is empty.
    """
    if not episodes:
        raise ValueError("`episodes` is empty")
    return {k: torch.from_numpy(np.concatenate([d[k] for d in episodes])) for k in episodes[0]}


def cache_dir() -> Path:
    """``$PGS_DATA_DIR`` or ``~/.cache/pgs_supervision/vad_like``."""
    env = os.environ.get("PGS_DATA_DIR")
    return Path(env) if env else Path.home() / ".cache" / "pgs_supervision" / "vad_like"


def save_data(data: dict[str, Tensor], path: str | os.PathLike[str]) -> None:
    """``torch.save`` to ``path`` through a temporary file, so readers never see half of it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    torch.save(data, tmp)
    os.replace(tmp, path)


def load_data(path: str | os.PathLike[str]) -> dict[str, Tensor]:
    """Load a dataset dict saved with ``torch.save`` (e.g. a generated cache file)."""
    data = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(data, dict) or "centerlines" not in data:
        raise ValueError(f"{path} does not hold a dataset dict with `centerlines`")
    return data


class DrivingDataset(torch.utils.data.Dataset):
    """A map-style dataset over a dict of stacked samples.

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
