"""Closed-loop metrics for the reference planner: per episode, per scenario, with CIs.

An :class:`EpisodeLog` holds per-step arrays at the simulation rate; :func:`episode_metrics`
scores it against a reference distance (the clean IDM expert on the same seed) and
returns :class:`EpisodeMetrics`; :func:`aggregate` groups episodes per scenario and gives
the mean with a 95 % bootstrap confidence interval of every metric
(:func:`bootstrap_ci`, or :func:`hierarchical_bootstrap_ci` over training seeds and
episodes).

Lane geometry (lateral offset d from the current lane centre, lane width W, ego width w)::

      ---------------------------  lane line,  y = +W/2
               ____
      - - - - |ego | - - - - - -   lane centre, the ego's centre at offset d
              |____|
      ---------------------------  lane line,  y = -W/2

  The body straddles a lane line when ``|d| + w/2 > W/2``. That is a *lane departure*
  unless a lane change is in progress (the lane id changed within ``lane_change_window``
  seconds of the step).

Driving Score, in the spirit of Bench2Drive / the CARLA leaderboard::

    DS = route completion (%) x product of infraction penalties

with route completion ``100 * min(1, progress / reference_distance)`` and the penalties
(:class:`PenaltyFactors`):

- collision with a vehicle: x 0.60 per collision event (CARLA leaderboard
  ``PENALTY_COLLISION_VEHICLE = 0.60``; pedestrians 0.50, static layout 0.65, red light
  0.70, stop sign 0.80 in the leaderboard's ``statistics_manager.py``);
- off-road: x 0.65 per excursion (highway-env has no static objects: leaving the road is
  the nearest thing to CARLA's collision with the layout, 0.65);
- lane departure: x 0.98 per second of departure. CARLA scores driving outside the route
  lanes by ``x (1 - percentage of the route outside lanes / 100)``; a per-second factor is
  the time-based analogue for a simulator without route lanes.

An event is a rising edge of the per-step flag (the collision flag going from False to
True), so a crash that stays in contact counts once.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any, NamedTuple

import numpy as np

__all__ = [
    "ConfidenceInterval",
    "EpisodeLog",
    "EpisodeMetrics",
    "PenaltyFactors",
    "aggregate",
    "bootstrap_ci",
    "count_events",
    "episode_metrics",
    "hierarchical_bootstrap_ci",
    "lane_change_mask",
    "lane_departure_mask",
    "step_durations",
]


def _array(x: Any, name: str, dtype: Any = np.float64) -> np.ndarray:
    if hasattr(x, "detach"):  # torch.Tensor, without importing torch
        x = x.detach().cpu().numpy()
    try:
        return np.asarray(x, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"`{name}` must be array-like, got {type(x).__name__}") from exc


@dataclass
class EpisodeLog:
    """Per-step record of one closed-loop episode (N steps at the simulation rate).

    Positions are world-frame metres, headings radians counter-clockwise, speeds m/s.
    Array-likes (lists, numpy, torch) are converted to numpy on construction; scalars for
    ``lane_width`` are broadcast.

    Attributes:
        time: (N,) s, increasing.
        position: (N, 2) ego centre, metres.
        heading: (N,) rad.
        speed: (N,) m/s.
        lane_id: (N,) int, index of the lane the ego centre is in.
        lateral_offset: (N,) signed offset of the ego centre from that lane's centre, m.
        lane_width: (N,) width of that lane, m (a float is broadcast).
        collision: (N,) bool, the ego is in collision at the step.
        on_road: (N,) bool, the ego is on the drivable road.
        route_distance: (N,) distance travelled along the route so far, metres
            (longitudinal lane coordinate relative to the start, not the odometer).
        acceleration: (N,) longitudinal acceleration, m/s^2; None: differentiated from
            ``speed``.
        lane_change: (N,) bool, a lane change in progress; None: derived from ``lane_id``
            by :func:`lane_change_mask` with ``lane_change_window``.
        completed: the episode ran to its end (time limit or route end) rather than being
            terminated early (crash, off-road, error).
        ego_width: ego body width, metres (highway-env ``Vehicle.WIDTH`` = 2.0).
        ego_length: ego body length, metres (highway-env ``Vehicle.LENGTH`` = 5.0).
        lane_change_window: seconds either side of a lane-id change that count as a lane
            change in progress (used when ``lane_change`` is None).
        scenario: scenario name, for aggregation.
        seed: environment seed.
        train_seed: training seed of the evaluated model (None for the expert).

    Shape:
        all arrays (N,) except ``position`` (N, 2).
    """

    time: Any
    position: Any
    heading: Any
    speed: Any
    lane_id: Any
    lateral_offset: Any
    lane_width: Any
    collision: Any
    on_road: Any
    route_distance: Any
    acceleration: Any = None
    lane_change: Any = None
    completed: bool = True
    ego_width: float = 2.0
    ego_length: float = 5.0
    lane_change_window: float = 2.0
    scenario: str = ""
    seed: int = 0
    train_seed: int | None = None

    def __post_init__(self) -> None:
        self.time = _array(self.time, "time")
        if self.time.ndim != 1:
            raise ValueError(f"`time` must have shape (N,), got {tuple(self.time.shape)}")
        n = self.time.shape[0]
        self.position = _array(self.position, "position")
        if self.position.shape != (n, 2):
            raise ValueError(
                f"`position` must have shape ({n}, 2), got {tuple(self.position.shape)}"
            )
        self.lane_width = np.broadcast_to(_array(self.lane_width, "lane_width"), (n,)).copy()
        specs: list[tuple[str, Any]] = [
            ("heading", np.float64),
            ("speed", np.float64),
            ("lane_id", np.int64),
            ("lateral_offset", np.float64),
            ("collision", bool),
            ("on_road", bool),
            ("route_distance", np.float64),
        ]
        if self.acceleration is not None:
            specs.append(("acceleration", np.float64))
        if self.lane_change is not None:
            specs.append(("lane_change", bool))
        for name, dtype in specs:
            arr = _array(getattr(self, name), name, dtype)
            if arr.shape != (n,):
                raise ValueError(f"`{name}` must have shape ({n},), got {tuple(arr.shape)}")
            setattr(self, name, arr)
        if n > 1 and not (np.diff(self.time) > 0).all():
            raise ValueError("`time` must be strictly increasing")
        if self.acceleration is None:
            self.acceleration = _acceleration_from_speed(self.time, self.speed)
        if self.lane_change is None:
            self.lane_change = lane_change_mask(self.lane_id, self.time, self.lane_change_window)

    def __len__(self) -> int:
        return int(self.time.shape[0])

    @classmethod
    def from_records(cls, records: Sequence[Mapping[str, Any]], **meta: Any) -> EpisodeLog:
        """Build a log from a list of per-step dicts with the array fields as keys.

        Example:
            >>> steps = [dict(time=0.1 * i, position=(i, 0.0), heading=0.0, speed=10.0,
            ...               lane_id=1, lateral_offset=0.0, lane_width=4.0,
            ...               collision=False, on_road=True, route_distance=float(i))
            ...          for i in range(5)]
            >>> log = EpisodeLog.from_records(steps, scenario="cut_in", seed=3)
        """
        keys = [
            "time",
            "position",
            "heading",
            "speed",
            "lane_id",
            "lateral_offset",
            "lane_width",
            "collision",
            "on_road",
            "route_distance",
        ]
        optional = [k for k in ("acceleration", "lane_change") if records and k in records[0]]
        cols: dict[str, Any] = {}
        for k in keys + optional:
            try:
                cols[k] = [r[k] for r in records]
            except KeyError as exc:
                raise ValueError(f"every record needs the key `{k}`") from exc
        if not records:
            cols["position"] = np.zeros((0, 2))
        return cls(**cols, **meta)


def _acceleration_from_speed(time: np.ndarray, speed: np.ndarray) -> np.ndarray:
    if time.shape[0] < 2:
        return np.zeros_like(speed)
    acc = np.diff(speed) / np.diff(time)
    return np.concatenate([acc[:1], acc])


def step_durations(time: Any) -> np.ndarray:
    """Time attributed to each step: ``time[i+1] - time[i]``, the last repeating the previous.

    Shape:
        (N,) -> (N,); a single step has duration 0.
    """
    t = _array(time, "time")
    if t.shape[0] < 2:
        return np.zeros_like(t)
    d = np.diff(t)
    return np.concatenate([d, d[-1:]])


def lane_change_mask(lane_id: Any, time: Any, window: float = 2.0) -> np.ndarray:
    """Steps within ``window`` seconds of a lane-id change (a lane change in progress).

    A change happens between steps ``i - 1`` and ``i`` when ``lane_id[i] != lane_id[i-1]``;
    its time is ``time[i]``. Step ``j`` is marked when ``|time[j] - time[i]| <= window`` for
    some change ``i``.

    Shape:
        (N,), (N,) -> (N,) bool
    """
    ids = _array(lane_id, "lane_id", np.int64)
    t = _array(time, "time")
    if ids.shape != t.shape or ids.ndim != 1:
        raise ValueError(
            f"`lane_id` and `time` must have the same shape (N,), got {tuple(ids.shape)} "
            f"and {tuple(t.shape)}"
        )
    if ids.shape[0] < 2:
        return np.zeros(ids.shape, dtype=bool)
    change_t = t[1:][ids[1:] != ids[:-1]]
    if change_t.size == 0:
        return np.zeros(ids.shape, dtype=bool)
    return (np.abs(t[:, None] - change_t[None, :]) <= window + 1e-9).any(axis=1)


def lane_departure_mask(log: EpisodeLog) -> np.ndarray:
    """Steps where the body straddles a lane line while not changing lanes.

    ``|lateral_offset| + ego_width / 2 > lane_width / 2`` and not ``lane_change`` (and on
    the road: leaving the road is scored as off-road, not as a lane departure).

    Shape:
        -> (N,) bool
    """
    straddle = np.abs(log.lateral_offset) + 0.5 * log.ego_width > 0.5 * log.lane_width
    return straddle & ~np.asarray(log.lane_change, dtype=bool) & log.on_road


def count_events(flag: Any) -> int:
    """Number of rising edges of a boolean per-step flag (a True first step counts)."""
    f = _array(flag, "flag", bool).reshape(-1)
    if f.size == 0:
        return 0
    return int(f[0]) + int((f[1:] & ~f[:-1]).sum())


@dataclass(frozen=True)
class PenaltyFactors:
    """Multiplicative Driving-Score penalties (see the module docstring for the sources).

    Attributes:
        collision: per vehicle-collision event (CARLA leaderboard: 0.60).
        off_road: per off-road excursion (0.65, CARLA's collision with the layout).
        lane_departure_per_s: per second of lane departure (0.98).
    """

    collision: float = 0.60
    off_road: float = 0.65
    lane_departure_per_s: float = 0.98


@dataclass
class EpisodeMetrics:
    """Scores of one episode (returned by :func:`episode_metrics`).

    Attributes:
        scenario, seed, train_seed: copied from the log.
        success: no collision, never off-road, and the episode completed.
        collision: any collision.
        num_collisions: collision events (rising edges).
        off_road: ever off the road.
        num_off_road: off-road excursions.
        lane_departure_time: seconds of lane departure.
        route_progress: distance along the route / reference distance (unclipped).
        route_completion: ``100 * min(1, route_progress)``, percent.
        mean_speed: time-weighted mean speed, m/s.
        mean_abs_jerk: mean |d acceleration / dt|, m/s^3 (comfort; lower is better).
        infraction_penalty: product of the penalty factors, in (0, 1].
        driving_score: ``route_completion * infraction_penalty``, in [0, 100].
        duration: episode length, s.
    """

    scenario: str
    seed: int
    train_seed: int | None
    success: bool
    collision: bool
    num_collisions: int
    off_road: bool
    num_off_road: int
    lane_departure_time: float
    route_progress: float
    route_completion: float
    mean_speed: float
    mean_abs_jerk: float
    infraction_penalty: float
    driving_score: float
    duration: float = field(default=0.0)

    def as_dict(self) -> dict[str, Any]:
        """All fields as a plain dict (JSON-friendly)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


#: Numeric fields of :class:`EpisodeMetrics` aggregated by :func:`aggregate` (bools as rates).
METRIC_FIELDS: tuple[str, ...] = (
    "success",
    "collision",
    "num_collisions",
    "off_road",
    "num_off_road",
    "lane_departure_time",
    "route_progress",
    "route_completion",
    "mean_speed",
    "mean_abs_jerk",
    "infraction_penalty",
    "driving_score",
    "duration",
)


def episode_metrics(
    log: EpisodeLog,
    reference_distance: float,
    *,
    penalties: PenaltyFactors | None = None,
) -> EpisodeMetrics:
    """Score one episode.

    Args:
        log: the episode.
        reference_distance: distance along the route the clean IDM expert covers on the
            same seed in the same time, metres (> 0).
        penalties: Driving-Score factors (default :class:`PenaltyFactors`).

    Returns:
        :class:`EpisodeMetrics`. An empty log scores zeros (no progress, no infraction).
    """
    if not math.isfinite(reference_distance) or reference_distance <= 0:
        raise ValueError(f"`reference_distance` must be finite and > 0, got {reference_distance}")
    p = penalties or PenaltyFactors()
    n = len(log)
    dt = step_durations(log.time)
    duration = float(log.time[-1] - log.time[0]) if n > 1 else 0.0

    num_collisions = count_events(log.collision)
    num_off_road = count_events(~log.on_road)
    departure_time = float((dt * lane_departure_mask(log)).sum())

    progress = float(log.route_distance[-1] - log.route_distance[0]) if n > 0 else 0.0
    route_progress = progress / float(reference_distance)
    route_completion = 100.0 * min(1.0, max(0.0, route_progress))

    weights = dt.sum()
    if n == 0:
        mean_speed = 0.0
    elif weights > 0:
        mean_speed = float((log.speed * dt).sum() / weights)
    else:
        mean_speed = float(log.speed.mean())
    if n > 1:
        jerk = np.diff(log.acceleration) / np.diff(log.time)
        mean_abs_jerk = float(np.abs(jerk).mean())
    else:
        mean_abs_jerk = 0.0

    penalty = (
        p.collision**num_collisions
        * p.off_road**num_off_road
        * p.lane_departure_per_s**departure_time
    )
    collided = num_collisions > 0
    off_road = num_off_road > 0
    return EpisodeMetrics(
        scenario=log.scenario,
        seed=int(log.seed),
        train_seed=log.train_seed,
        success=bool(not collided and not off_road and log.completed and n > 0),
        collision=collided,
        num_collisions=num_collisions,
        off_road=off_road,
        num_off_road=num_off_road,
        lane_departure_time=departure_time,
        route_progress=route_progress,
        route_completion=route_completion,
        mean_speed=mean_speed,
        mean_abs_jerk=mean_abs_jerk,
        infraction_penalty=float(penalty),
        driving_score=float(route_completion * penalty),
        duration=duration,
    )


class ConfidenceInterval(NamedTuple):
    """A point estimate with a percentile-bootstrap interval.

    Attributes:
        mean: the estimate on the data (mean, or mean of group means).
        low, high: the interval bounds.
        n_values: number of values (episodes) it was computed from; 0 gives zeros.
    """

    mean: float
    low: float
    high: float
    n_values: int


def _percentiles(stats: np.ndarray, level: float) -> tuple[float, float]:
    alpha = (1.0 - level) / 2.0
    lo, hi = np.quantile(stats, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def _check_level(level: float, n: int) -> None:
    if not 0.0 < level < 1.0:
        raise ValueError(f"`level` must be in (0, 1), got {level}")
    if n < 1:
        raise ValueError(f"`n` must be >= 1, got {n}")


def bootstrap_ci(
    values: Any, n: int = 2000, seed: int = 0, *, level: float = 0.95
) -> ConfidenceInterval:
    """Mean and percentile-bootstrap confidence interval of ``values``.

    Draws ``n`` resamples of the values with replacement (numpy ``default_rng(seed)``),
    takes the mean of each, and reports the ``(1 - level) / 2`` and ``(1 + level) / 2``
    quantiles. Deterministic for a given seed; one value gives a zero-width interval; no
    value gives zeros (``n_values = 0``). Should the percentile interval miss the sample mean
    (possible for tiny, very skewed samples) it is widened to include it.

    Shape:
        values (M,) -> ConfidenceInterval
    """
    x = _array(values, "values").reshape(-1)
    _check_level(level, n)
    m = x.shape[0]
    if m == 0:
        return ConfidenceInterval(0.0, 0.0, 0.0, 0)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, m, size=(n, m))
    stats = x[idx].mean(axis=1)
    lo, hi = _percentiles(stats, level)
    mean = float(x.mean())
    return ConfidenceInterval(mean, min(lo, mean), max(hi, mean), m)


def hierarchical_bootstrap_ci(
    groups: Sequence[Any], n: int = 2000, seed: int = 0, *, level: float = 0.95
) -> ConfidenceInterval:
    """Two-level bootstrap: resample groups (training seeds), then values within each.

    The statistic is the mean of group means (every training seed weighs the same,
    whatever its number of episodes). Each replicate draws ``G`` groups with replacement
    and, inside each drawn group, as many values as it has, with replacement. This
    accounts for the variance between training runs as well as between episodes, which a
    flat bootstrap over all episodes underestimates. Empty groups are dropped.

    Args:
        groups: a sequence of 1-D array-likes, one per training seed.
        n: bootstrap replicates.
        seed: seed of numpy's ``default_rng``.
        level: confidence level.

    Shape:
        G groups of (M_g,) -> ConfidenceInterval (n_values = sum of M_g)
    """
    _check_level(level, n)
    arrays = [_array(g, "groups").reshape(-1) for g in groups]
    arrays = [a for a in arrays if a.size > 0]
    if not arrays:
        return ConfidenceInterval(0.0, 0.0, 0.0, 0)
    g = len(arrays)
    sizes = np.array([a.size for a in arrays])
    width = int(sizes.max())
    table = np.zeros((g, width))
    for i, a in enumerate(arrays):
        table[i, : a.size] = a
    rng = np.random.default_rng(seed)
    pick = rng.integers(0, g, size=(n, g))  # which groups each replicate draws
    size = sizes[pick]  # (n, g)
    u = rng.random((n, g, width))
    inner = np.minimum((u * size[..., None]).astype(np.int64), size[..., None] - 1)
    valid = np.arange(width)[None, None, :] < size[..., None]
    drawn = table[pick[..., None], inner]
    group_means = np.where(valid, drawn, 0.0).sum(-1) / size
    stats = group_means.mean(axis=1)
    mean = float(np.mean([a.mean() for a in arrays]))
    lo, hi = _percentiles(stats, level)
    return ConfidenceInterval(mean, min(lo, mean), max(hi, mean), int(sizes.sum()))


def _pool_all(_: EpisodeMetrics) -> Hashable:
    return "all"


def aggregate(
    metrics: Sequence[EpisodeMetrics],
    *,
    by: str | Callable[[EpisodeMetrics], Hashable] = "scenario",
    hierarchical: bool = False,
    n: int = 2000,
    seed: int = 0,
    level: float = 0.95,
    metric_names: Sequence[str] = METRIC_FIELDS,
) -> dict[Hashable, dict[str, ConfidenceInterval]]:
    """Per-group mean and bootstrap CI of every metric.

    Args:
        metrics: episode scores.
        by: attribute name of :class:`EpisodeMetrics` (default the scenario) or a key
            function; ``"all"`` pools every episode in one group.
        hierarchical: resample training seeds, then episodes
            (:func:`hierarchical_bootstrap_ci` grouped by ``train_seed``) instead of a flat
            bootstrap over episodes.
        n: bootstrap replicates.
        seed: seed of numpy's ``default_rng`` (the same for every cell, so results are
            reproducible and the metrics of one group share their resamples).
        level: confidence level.
        metric_names: which metrics to aggregate (booleans become rates in [0, 1]).

    Returns:
        ``{group: {metric: ConfidenceInterval}}``, groups in first-seen order.
    """
    key: Callable[[EpisodeMetrics], Hashable]
    if by == "all":
        key = _pool_all
    elif isinstance(by, str):
        key = operator.attrgetter(by)
    else:
        key = by
    grouped: dict[Hashable, list[EpisodeMetrics]] = {}
    for m in metrics:
        grouped.setdefault(key(m), []).append(m)
    out: dict[Hashable, dict[str, ConfidenceInterval]] = {}
    for group, items in grouped.items():
        cells: dict[str, ConfidenceInterval] = {}
        for name in metric_names:
            values = np.array([float(getattr(m, name)) for m in items])
            if hierarchical:
                seeds: dict[Hashable, list[float]] = {}
                for m, v in zip(items, values, strict=True):
                    seeds.setdefault(m.train_seed, []).append(float(v))
                cells[name] = hierarchical_bootstrap_ci(
                    list(seeds.values()), n=n, seed=seed, level=level
                )
            else:
                cells[name] = bootstrap_ci(values, n=n, seed=seed, level=level)
        out[group] = cells
    return out
