r"""Closed-loop evaluation of the reference planner in highway-env.

A policy drives the ego of a held-out (``test`` split) episode; every episode is a
deterministic function of ``(scenario, seed, policy)``::

    python -m examples.vad_like.closed_loop --policy lane_keep --episodes 4
    python -m examples.vad_like.closed_loop --checkpoint outputs/runs/all/checkpoint.pt \
        --scenarios merge,overtake --episodes 20 --duration 30 --workers 2

Loop (one environment step = 0.5 s, the data's 2 Hz frame rate, so traffic, vehicle
spawning and perception are exactly those of the training data)::

    every 0.5 s   observe(env) -> model -> plan (6 x 0.5 s, ego frame at the replan time)
    every frame   plan re-expressed in the current ego frame -> follower -> (accel, steer)
                  -> ContinuousAction [-1, 1]^2 -> one simulation frame (scenario.sim_hz)

The controller runs at the simulation rate (10 Hz): the ego vehicle's ``act`` (called by
``road.act()`` once per frame) is wrapped so that each frame feeds the follower's output
through the environment's ``ContinuousAction``. Waypoints the ego has already passed (x
<= 0.1 m in the current frame) are dropped before the follower sees the plan.

Policies:

* :class:`ModelPolicy` -- a trained checkpoint (or any :class:`VADLikePlanner`), inputs
  built by :func:`examples.vad_like.sim.observe` exactly as training samples (same
  perception errors, seeded per episode and frame);
* :class:`LaneKeepPolicy` -- a trivial baseline: the centre of the current lane (continued
  along the route) at a constant target speed (the ego's start speed), blind to traffic;
* the clean IDM/MOBIL expert (:func:`run_expert`), the data's own driver: the reference
  row and the reference distance of route progress.

Scoring (:func:`examples.vad_like.metrics.episode_metrics`): route progress is the
distance along the route (displacement projected on the tangent of the nearest route
lane, 0 off the route) relative to the clean expert on the same seed over the same time.
An episode ends at the time limit, at the end of the route (route end reached within
5 m), after a collision (1 s later, the crash stays in the log) or after 2 s off the road.
Besides :class:`~examples.vad_like.metrics.EpisodeMetrics`' ``success`` (no collision,
never off-road, not terminated early), :data:`ARRIVAL` defines the Bench2Drive-style
``b2d_success``: success *and* a route completion of at least 80 % of the expert's
distance (a planner that stops and waits out the clock is not successful in Bench2Drive).
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .control import PurePursuitFollower, TrajectoryFollower, to_env_action
from .metrics import EpisodeLog, EpisodeMetrics, episode_metrics
from .scenarios import SCENARIO_NAMES, Scenario, scenario_by_name, split_seeds

__all__ = [
    "ABILITY",
    "ARRIVAL",
    "CONTROLLERS",
    "EpisodeConfig",
    "EpisodeResult",
    "LaneKeepPolicy",
    "ModelPolicy",
    "PolicySpec",
    "ego_to_world",
    "evaluate",
    "main",
    "run_episode",
    "run_episodes",
    "run_expert",
]

CONTROLLERS = ("pid", "pure_pursuit")
ARRIVAL = 80.0
"""Route completion (percent of the expert's distance) needed for ``b2d_success``."""

ABILITY: dict[str, str | None] = {
    "highway": None,
    "overtake": "Overtaking",
    "merge": "Merging",
    "roundabout": None,
    "intersection": "Give Way",
}
"""Bench2Drive ability column of each scenario (None: no counterpart). There is no
braking-lead-vehicle scenario in :mod:`examples.vad_like.scenarios`, so no Emergency
Brake column."""


@dataclass(frozen=True)
class EpisodeConfig:
    """How one closed-loop episode runs.

    Attributes:
        duration: episode length, seconds (30-40 s; routes may end earlier).
        controller: ``"pid"`` (:class:`TrajectoryFollower`, the paper's aim-point rule) or
            ``"pure_pursuit"`` (opt-in :class:`PurePursuitFollower`).
        perception_exact: perceive without errors (default: the training data's errors).
        offroad_limit: seconds off the road that end the episode.
        crash_tail: seconds simulated after the first collision before the episode ends.
        route_end_margin: the route counts as finished within this distance of its end, m.
        record: keep 2 Hz snapshots of every vehicle and the plans (for figures).
    """

    duration: float = 30.0
    controller: str = "pid"
    perception_exact: bool = False
    offroad_limit: float = 2.0
    crash_tail: float = 1.0
    route_end_margin: float = 5.0
    record: bool = False

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLERS:
            raise ValueError(f"`controller` must be one of {CONTROLLERS}, got {self.controller!r}")
        if not self.duration > 0:
            raise ValueError(f"`duration` must be > 0, got {self.duration}")


@dataclass
class EpisodeResult:
    """One scored episode.

    Attributes:
        log: the per-frame :class:`EpisodeLog`.
        metrics: its :class:`EpisodeMetrics`.
        b2d_success: ``metrics.success`` and route completion >= :data:`ARRIVAL`.
        progress: distance along the route, metres.
        policy: the policy's name.
        wall_s: seconds of wall time.
        snapshots: (when recorded) 2 Hz dicts with ``time``, ``ego`` (x, y, heading,
            length, width), ``others`` (M, 5) and ``plan`` (T, 2), all world frame
            (highway-env's y-down coordinates).
        lanes: (when recorded) world polylines of the road's lane chains.
        slots: (topology-head models) frames the policy chose CURRENT, LEFT, RIGHT, and
            frames without a valid slot; None otherwise.
        crash_with: what the first collision was with (``"vehicle"`` or ``"obstacle"``);
            None without a collision.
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

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly summary: metrics, b2d_success, policy, progress, wall time, slots."""
        return {
            **self.metrics.as_dict(),
            "b2d_success": self.b2d_success,
            "policy": self.policy,
            "progress": self.progress,
            "wall_s": self.wall_s,
            "slots": self.slots,
            "crash_with": self.crash_with,
        }


# ------------------------------------------------------------------------------ frames
def ego_to_world(xy: np.ndarray, ego_xy: np.ndarray, ego_heading: float) -> np.ndarray:
    """The inverse of :func:`examples.vad_like.sim.world_to_ego`.

    Args:
        xy: (..., 2) points in the ego frame (x forward, y left), metres.
        ego_xy: (2,) ego centre, highway-env world frame.
        ego_heading: ego heading, highway-env convention, rad.

    Returns:
        (..., 2) float64 points in highway-env's (y-down) world frame.
    """
    p = np.asarray(xy, dtype=np.float64)
    h = -float(ego_heading)  # right-handed heading
    c, s = math.cos(h), math.sin(h)
    x = c * p[..., 0] - s * p[..., 1]
    y = s * p[..., 0] + c * p[..., 1]
    return np.stack([x, -y], axis=-1) + np.asarray(ego_xy, dtype=np.float64)


# ------------------------------------------------------------------------------ routes
LaneIndex = tuple[str, str, int]


def _route_candidates(u: Any) -> list[LaneIndex] | None:
    """Every lane of the route's edges, or None (the ego follows the road)."""
    route = getattr(u, "pgs_route", None)
    if not route:
        return None
    graph = u.road.network.graph
    out: list[LaneIndex] = []
    for a, b, i in route:
        ids = [i] if i is not None else range(len(graph[a][b]))
        out += [(a, b, int(k)) for k in ids]
    return out


def _nearest_lane(u: Any, xy: np.ndarray, candidates: list[LaneIndex] | None) -> LaneIndex:
    network = u.road.network
    if candidates is None:
        return network.get_closest_lane_index(xy, u.vehicle.heading)
    return min(candidates, key=lambda li: network.get_lane(li).distance(xy))


def _walk(
    u: Any, start: LaneIndex, s0: float, distances: np.ndarray, route: list[Any] | None
) -> np.ndarray:
    """World points at arc lengths ``distances`` ahead of ``s0`` on ``start``, along the route.

    Lanes continue by ``network.next_lane`` (the route's next edge where there is one, the
    road's own continuation otherwise); past the end of the road the last lane is
    extrapolated along its end heading.
    """
    network = u.road.network
    remaining = list(route) if route else []
    if remaining:
        pos = next((i for i, st in enumerate(remaining) if st[:2] == start[:2]), None)
        remaining = remaining[pos + 1 :] if pos is not None else []
    # Parts of the path: (lane, arc length where the part begins, gap start point or None,
    # gap length, first s on the lane). Lanes need not start where the previous one ends
    # (highway-env's roundabout entries end a few metres off the ring): such a gap is
    # bridged by a straight segment to the projection of the previous end.
    lane = network.get_lane(start)
    parts: list[tuple[Any, float, np.ndarray | None, float, float]] = [(lane, 0.0, None, 0.0, s0)]
    reach = lane.length - s0
    total = float(np.max(distances)) if len(distances) else 0.0
    current = start
    for _ in range(32):
        if reach >= total:
            break
        end = lane.position(lane.length, 0.0)
        nxt = network.next_lane(current, route=list(remaining), position=end, np_random=_NoRandom())
        if nxt == current or nxt[:2] == current[:2] or nxt[1] not in network.graph.get(nxt[0], {}):
            break
        if remaining and remaining[0][:2] == nxt[:2]:
            remaining = remaining[1:]
        lane = network.get_lane(nxt)
        s_first = float(np.clip(lane.local_coordinates(end)[0], 0.0, lane.length))
        gap = float(np.linalg.norm(lane.position(s_first, 0.0) - end))
        parts.append((lane, reach, end, gap, s_first))
        reach += gap + lane.length - s_first
        current = nxt
    pts = np.zeros((len(distances), 2))
    for k, d in enumerate(distances):
        ln, begin, gap_start, gap, s_first = next(p for p in reversed(parts) if p[1] <= d)
        u_ = float(d) - begin
        if gap_start is not None and u_ < gap:
            join = ln.position(s_first, 0.0)
            pts[k] = gap_start + (u_ / gap) * (join - gap_start)
            continue
        s = s_first + u_ - gap
        if s <= ln.length:
            pts[k] = ln.position(s, 0.0)
        else:
            h = ln.heading_at(ln.length)
            pts[k] = ln.position(ln.length, 0.0) + (s - ln.length) * np.array(
                [math.cos(h), math.sin(h)]
            )
    return pts


class _NoRandom:
    """``np_random`` for ``next_lane`` without a route: always the first next road."""

    def choice(self, seq: Sequence[Any]) -> Any:
        return sorted(seq)[0] if len(seq) else None


# ------------------------------------------------------------------------------ policies
class LaneKeepPolicy:
    """Trivial baseline: follow the current lane's centre at a constant speed.

    The plan is ``T`` points of the current lane's centerline (the nearest lane of the
    route, continued along the route) spaced ``target_speed * dt`` apart: no reaction to
    traffic, no lane change.

    Args:
        target_speed: m/s; None: the ego's speed at the start of the episode.
        horizon: number of waypoints ``T``.
        dt: waypoint spacing in time, s.
    """

    name = "lane_keep"

    def __init__(self, target_speed: float | None = None, horizon: int = 6, dt: float = 0.5):
        self.target_speed = target_speed
        self.horizon = int(horizon)
        self.dt = float(dt)
        self._speed: float | None = None

    def reset(self, env: Any, seed: int) -> None:
        """Start an episode (fixes the target speed)."""
        ego = env.unwrapped.vehicle
        self._speed = float(self.target_speed if self.target_speed is not None else ego.speed)

    def plan(self, env: Any, frame: int) -> np.ndarray:
        """(T, 2) plan in the current ego frame."""
        from .sim import world_to_ego

        u = env.unwrapped
        ego = u.vehicle
        candidates = _route_candidates(u)
        lane_index = _nearest_lane(u, ego.position, candidates)
        lane = u.road.network.get_lane(lane_index)
        s0 = float(lane.local_coordinates(ego.position)[0])
        speed = self._speed if self._speed is not None else float(ego.speed)
        dist = speed * self.dt * np.arange(1, self.horizon + 1)
        world = _walk(u, lane_index, s0, dist, getattr(u, "pgs_route", None))
        return world_to_ego(world, ego.position, ego.heading)


class ModelPolicy:
    """A trained planner: inputs from :func:`examples.vad_like.sim.observe`, as in training.

    Plans one episode (:meth:`plan`) or a batch of episodes in one forward pass
    (:meth:`plan_batch`, used by :func:`run_episodes`). For a topology head it counts, per
    ``(scenario name, episode seed)``, how often it chose each lane slot (``slot_counts``:
    CURRENT, LEFT, RIGHT, and frames with no valid slot), which the study keeps with the
    episode's results; ``stage_s`` sums the seconds spent perceiving (``observe``, building
    the batch) and in the planner's forward pass (``forward``).

    Args:
        model: a :class:`~examples.vad_like.model.VADLikePlanner` (put in eval mode).
        name: the policy's name in results.
        perception_exact: perceive without errors.
    """

    def __init__(self, model: Any, name: str = "model", *, perception_exact: bool = False):
        model.eval()
        self.model = model
        self.name = name
        self.perception_exact = perception_exact
        self._seed = 0
        self.slot_counts: dict[tuple[str, int], list[int]] = {}
        self.stage_s = {"observe": 0.0, "forward": 0.0}

    @classmethod
    def from_checkpoint(cls, path: str | Path, **kwargs: Any) -> ModelPolicy:
        """Load a ``train.py`` checkpoint."""
        from .train import load_checkpoint

        model, ckpt = load_checkpoint(path)
        kwargs.setdefault("name", str(ckpt.get("variant", "model")))
        return cls(model, **kwargs)

    def reset(self, env: Any, seed: int) -> None:
        """Start an episode (seeds the perception errors)."""
        self._seed = int(seed)

    def plan(self, env: Any, frame: int) -> np.ndarray:
        """(T, 2) plan in the current ego frame."""
        return self.plan_batch([env], [self._seed], [frame])[0]

    def plan_batch(
        self, envs: Sequence[Any], seeds: Sequence[int], frames: Sequence[int]
    ) -> list[np.ndarray]:
        """(T, 2) plans, current ego frames, for episodes ``seeds`` at ``frames``, one batch.

        Each episode's perception errors are drawn from ``(seed, frame)`` alone, so a plan
        does not depend on the other episodes of the batch (up to the float rounding of a
        batched forward pass).
        """
        import torch

        from .model import model_inputs
        from .sim import Perception, observe

        perception = Perception.exact() if self.perception_exact else Perception()
        t0 = time.perf_counter()
        samples = [
            observe(env, perception, np.random.default_rng([int(seed), int(frame), 0xC105ED]))
            for env, seed, frame in zip(envs, seeds, frames, strict=True)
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
            for env, seed, k in zip(envs, seeds, chosen, strict=True):
                key = (str(env.unwrapped.pgs_scenario.name), int(seed))
                self.slot_counts.setdefault(key, [0, 0, 0, 0])[k] += 1
        return list(out.ego_traj.double().numpy())


# ------------------------------------------------------------------------------ episodes
class _Tracker:
    """Per-frame log, route progress and termination bookkeeping."""

    def __init__(self, env: Any, cfg: EpisodeConfig, dt: float) -> None:
        u = env.unwrapped
        self.u = u
        self.cfg = cfg
        self.dt = dt
        self.candidates = _route_candidates(u)
        self.records: list[dict[str, Any]] = []
        self.progress = 0.0
        self.prev_xy = np.array(u.vehicle.position, dtype=float)
        self.offroad_time = 0.0
        self.crash_time: float | None = None
        self.crash_with: str | None = None
        self.route_done = False
        self.time = 0.0
        self.record()

    def _route_lane(self, xy: np.ndarray) -> tuple[LaneIndex, Any, float, float]:
        idx = _nearest_lane(self.u, xy, self.candidates)
        lane = self.u.road.network.get_lane(idx)
        s, lat = lane.local_coordinates(xy)
        return idx, lane, float(s), float(lat)

    def record(self) -> None:
        ego = self.u.vehicle
        xy = np.array(ego.position, dtype=float)
        idx, lane, s, lat = self._route_lane(xy)
        width = float(lane.width_at(s))
        on_route = abs(lat) <= 1.5 * width
        d = xy - self.prev_xy
        if self.records and on_route:
            h = lane.heading_at(float(np.clip(s, 0.0, lane.length)))
            self.progress += float(d[0] * math.cos(h) + d[1] * math.sin(h))
        self.prev_xy = xy
        own = ego.lane_index if ego.lane_index is not None else idx
        own_lane = self.u.road.network.get_lane(own)
        os_, olat = own_lane.local_coordinates(xy)
        on_road = bool(ego.on_road)
        self.records.append(
            {
                "time": self.time,
                # right-handed world (highway-env's y flipped), heading counter-clockwise
                "position": (float(xy[0]), -float(xy[1])),
                "heading": -float(ego.heading),
                "speed": float(ego.speed),
                "lane_id": int(own[2]),
                "lateral_offset": float(olat),
                "lane_width": float(own_lane.width_at(float(os_))),
                "collision": bool(ego.crashed),
                "on_road": on_road,
                "route_distance": self.progress,
                "acceleration": float((getattr(ego, "action", None) or {}).get("acceleration", 0)),
            }
        )
        self.offroad_time = 0.0 if on_road else self.offroad_time + self.dt
        if ego.crashed and self.crash_time is None:
            self.crash_time = self.time
            self.crash_with = _crash_partner(self.u)
        last = self.candidates[-1] if self.candidates else None
        if last is not None:
            end_lane = self.u.road.network.get_lane(last)
            es = float(end_lane.local_coordinates(xy)[0])
            near = end_lane.distance(xy) < 1.5 * float(end_lane.width_at(es))
            if idx[:2] == last[:2] and near and es >= end_lane.length - self.cfg.route_end_margin:
                self.route_done = True
        else:
            nxt = self.u.road.network.graph.get(idx[1], {})
            if not nxt and s >= lane.length - self.cfg.route_end_margin:
                self.route_done = True

    def advance(self) -> None:
        self.time = round(self.time + self.dt, 6)
        self.record()

    def stop_reason(self) -> str | None:
        if self.crash_time is not None and self.time >= self.crash_time + self.cfg.crash_tail:
            return "collision"
        if self.offroad_time >= self.cfg.offroad_limit:
            return "off_road"
        if self.route_done:
            return "route_end"
        if self.time >= self.cfg.duration - 1e-9:
            return "time_limit"
        return None


def _crash_partner(u: Any) -> str:
    """What the ego hit: ``"obstacle"`` or ``"vehicle"``.

    The nearest centre among the road's objects and vehicles; a static road object is an
    obstacle (e.g. the merge ramp's closed end).
    """
    from highway_env.vehicle.kinematics import Vehicle

    ego = u.vehicle
    others = [v for v in (*u.road.vehicles, *u.road.objects) if v is not ego]
    if not others:
        return "vehicle"
    nearest = min(others, key=lambda v: float(np.hypot(*(v.position - ego.position))))
    return "vehicle" if isinstance(nearest, Vehicle) else "obstacle"


def _snapshot(u: Any, t: float, plan_world: np.ndarray | None) -> dict[str, Any]:
    ego = u.vehicle
    others = np.array(
        [
            (v.position[0], v.position[1], v.heading, v.LENGTH, v.WIDTH)
            for v in u.road.vehicles
            if v is not ego
        ],
        dtype=float,
    ).reshape(-1, 5)
    return {
        "time": t,
        "ego": np.array([*ego.position, ego.heading, ego.LENGTH, ego.WIDTH], dtype=float),
        "others": others,
        "plan": plan_world if plan_world is not None else np.zeros((0, 2)),
    }


def _lane_polylines(u: Any) -> list[np.ndarray]:
    network = u.road.network
    out = []
    for lane in network.lanes_list():
        s = np.linspace(0.0, lane.length, max(2, int(lane.length / 2.0)))
        out.append(np.array([lane.position(float(x), 0.0) for x in s]))
    return out


def _finish(
    tracker: _Tracker,
    scenario: Scenario,
    seed: int,
    reference: float | None,
    policy: str,
    t0: float,
    train_seed: int | None,
    snapshots: list[dict[str, Any]],
    lanes: list[np.ndarray],
) -> EpisodeResult:
    reason = tracker.stop_reason() or "time_limit"
    log = EpisodeLog.from_records(
        tracker.records,
        completed=reason in ("time_limit", "route_end"),
        scenario=scenario.name,
        seed=int(seed),
        train_seed=train_seed,
    )
    ref = float(reference) if reference is not None else max(tracker.progress, 1.0)
    m = episode_metrics(log, max(ref, 1.0))
    return EpisodeResult(
        log=log,
        metrics=m,
        b2d_success=bool(m.success and m.route_completion >= ARRIVAL),
        progress=float(tracker.progress),
        policy=policy,
        wall_s=time.perf_counter() - t0,
        snapshots=snapshots,
        lanes=lanes,
        crash_with=tracker.crash_with,
    )


def run_expert(
    scenario: Scenario | str, seed: int, cfg: EpisodeConfig | None = None
) -> EpisodeResult:
    """The clean IDM/MOBIL expert (the data's driver) on one episode.

    Its progress is the reference distance of every policy on this seed; it scores
    itself against its own progress (route completion 100 % unless it crashes or leaves
    the road).
    """
    from .sim import make_env

    cfg = cfg or EpisodeConfig()
    sc = scenario_by_name(scenario) if isinstance(scenario, str) else scenario
    t0 = time.perf_counter()
    env = make_env(sc, seed)
    u: Any = env.unwrapped
    tracker = _Tracker(env, cfg, 1.0 / sc.sim_hz)
    _hook_frames(u, tracker, None)
    snapshots: list[dict[str, Any]] = []
    lanes = _lane_polylines(u) if cfg.record else []
    while tracker.stop_reason() is None:
        if cfg.record:
            snapshots.append(_snapshot(u, tracker.time, None))
        u.step(None)
    env.close()
    return _finish(tracker, sc, seed, None, "expert", t0, None, snapshots, lanes)


def _hook_frames(u: Any, tracker: _Tracker, on_frame: Callable[[], None] | None) -> None:
    """Log after every simulation frame; call ``on_frame`` before each (ego control)."""
    road = u.road
    original_step = road.step

    def step(dt: float) -> None:
        if tracker.stop_reason() is not None:
            return  # the episode is over: freeze the rest of this 0.5 s step
        if on_frame is not None:
            on_frame()
        original_step(dt)
        tracker.advance()

    road.step = step


class _Episode:
    """One closed-loop episode in progress: its environment, follower and bookkeeping.

    :func:`run_episodes` steps several of these in lockstep (one 2 Hz frame each per
    round); an episode only ever touches its own environment, so the results do not
    depend on which episodes share a round.
    """

    def __init__(
        self,
        scenario: Scenario,
        seed: int,
        cfg: EpisodeConfig,
        reference_distance: float,
        train_seed: int | None,
    ) -> None:
        from .sim import make_env

        self.scenario = scenario
        self.seed = int(seed)
        self.cfg = cfg
        self.reference = reference_distance
        self.train_seed = train_seed
        self.t0 = time.perf_counter()
        self.env = make_env(scenario, seed, for_control=True)
        u: Any = self.env.unwrapped
        self.u = u
        dt = 1.0 / scenario.sim_hz
        self.follower: Any = (
            TrajectoryFollower(control_dt=dt)
            if cfg.controller == "pid"
            else PurePursuitFollower(control_dt=dt)
        )
        self.follower.reset()
        self.tracker = _Tracker(self.env, cfg, dt)
        self.plan_world: np.ndarray | None = None
        self.snapshots: list[dict[str, Any]] = []
        self.lanes = _lane_polylines(u) if cfg.record else []
        self.frame = 0
        self.cpu_s = 0.0
        _hook_frames(u, self.tracker, self._control)

    def _control(self) -> None:
        from .sim import world_to_ego

        ego = self.u.vehicle
        plan = world_to_ego(self.plan_world, ego.position, ego.heading)
        ahead = plan[plan[:, 0] > 0.1]
        plan = ahead if len(ahead) >= 2 else plan[-2:]
        accel, steer = self.follower(plan, float(ego.speed))
        # The follower steers counter-clockwise-positive in the right-handed ego frame;
        # highway-env's heading (y-down world) turns the other way.
        self.u.action_type.act(to_env_action(accel, -steer))

    def done(self) -> bool:
        return self.tracker.stop_reason() is not None

    def apply(self, plan: Any) -> None:
        """Drive the next 0.5 s along ``plan`` ((T, 2), the current ego frame)."""
        plan = np.asarray(plan, dtype=np.float64)
        if plan.ndim != 2 or plan.shape[-1] != 2 or not np.isfinite(plan).all():
            plan = np.zeros((2, 2))  # a broken plan brakes
        ego = self.u.vehicle
        self.plan_world = ego_to_world(plan, ego.position, ego.heading)
        if self.cfg.record:
            self.snapshots.append(_snapshot(self.u, self.tracker.time, self.plan_world))
        self.u.step(np.zeros(2, dtype=np.float32))  # the real actions come from `_control`
        self.frame += 1

    def finish(self, policy: str) -> EpisodeResult:
        self.env.close()
        return _finish(
            self.tracker,
            self.scenario,
            self.seed,
            self.reference,
            policy,
            self.t0,
            self.train_seed,
            self.snapshots,
            self.lanes,
        )


def run_episode(
    policy: Any,
    scenario: Scenario | str,
    seed: int,
    cfg: EpisodeConfig | None = None,
    *,
    reference_distance: float | None = None,
    train_seed: int | None = None,
    on_frame: Callable[[Any, int], None] | None = None,
) -> EpisodeResult:
    """Run one closed-loop episode of ``policy`` and score it.

    Args:
        policy: an object with ``name``, ``reset(env, seed)`` and ``plan(env, frame) ->
            (T, 2)`` (ego frame), e.g. :class:`ModelPolicy` or :class:`LaneKeepPolicy`.
        scenario: the scenario or its name.
        seed: the episode seed (use ``split_seeds("test", n)`` for held-out episodes).
        cfg: the :class:`EpisodeConfig`.
        reference_distance: the clean expert's progress on this seed (metres); None runs
            :func:`run_expert` first.
        train_seed: training seed of the model, stored in the log for the hierarchical
            bootstrap.
        on_frame: called as ``on_frame(env, frame)`` at every 2 Hz frame, before the
            policy plans (e.g. to log the state and label it, DAgger); it must leave the
            environment as it found it (:func:`examples.vad_like.sim.expert_branch` does).

    Returns:
        :class:`EpisodeResult`.
    """
    cfg = cfg or EpisodeConfig()
    sc = scenario_by_name(scenario) if isinstance(scenario, str) else scenario
    if reference_distance is None:
        reference_distance = run_expert(sc, seed, cfg).progress
    episode = _Episode(sc, seed, cfg, reference_distance, train_seed)
    policy.reset(episode.env, seed)
    while not episode.done():
        if on_frame is not None:
            on_frame(episode.env, episode.frame)
        episode.apply(policy.plan(episode.env, episode.frame))
    return episode.finish(policy.name)


def run_episodes(
    policy: Any,
    scenario: Scenario | str,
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
    episode reads and changes only its own environment, and its perception errors are
    seeded by its own seed and frame, so its result is :func:`run_episode`'s up to the
    float rounding of a batched forward pass (a batch of one is bit-identical; tested).
    One scenario per call: highway-env's ``intersection`` environment rewrites class
    attributes that other scenarios read (:func:`examples.vad_like.sim.make_env`).

    Args:
        policy: with ``name`` and ``plan_batch(envs, seeds, frames) -> list of (T, 2)``
            (or, without ``plan_batch``, ``reset`` and ``plan`` as for :func:`run_episode`,
            called per episode).
        scenario: the scenario or its name.
        seeds: the episode seeds.
        cfg: the :class:`EpisodeConfig`.
        reference_distances: the clean expert's progress per seed (None: :func:`run_expert`).
        train_seed: training seed of the model, stored in every log.
        stage_s: if given, ``stage_s["simulate"]`` is increased by the seconds spent
            driving the plans (control, simulation, scoring).

    Returns:
        One :class:`EpisodeResult` per seed, in order.
    """
    cfg = cfg or EpisodeConfig()
    sc = scenario_by_name(scenario) if isinstance(scenario, str) else scenario
    refs = (
        list(reference_distances)
        if reference_distances is not None
        else [run_expert(sc, s, cfg).progress for s in seeds]
    )
    if len(refs) != len(seeds):
        raise ValueError(f"`reference_distances` has {len(refs)} entries for {len(seeds)} `seeds`")
    episodes = [_Episode(sc, s, cfg, r, train_seed) for s, r in zip(seeds, refs, strict=True)]
    batched = hasattr(policy, "plan_batch")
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
        if batched:
            plans = policy.plan_batch(
                [e.env for e in live], [e.seed for e in live], [e.frame for e in live]
            )
        else:
            plans = [policy.plan(live[0].env, live[0].frame)]
        t0 = time.perf_counter()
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
        kind: ``"model"``, ``"lane_keep"`` or ``"expert"``.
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
    if spec.kind == "lane_keep":
        return LaneKeepPolicy()
    if spec.kind == "model":
        if spec.checkpoint is None:
            raise ValueError("a `model` PolicySpec needs `checkpoint`")
        if spec.checkpoint not in _MODELS:
            from .train import load_checkpoint

            _MODELS[spec.checkpoint] = load_checkpoint(spec.checkpoint)
        model, ckpt = _MODELS[spec.checkpoint]
        return ModelPolicy(
            model,
            spec.name or str(ckpt.get("variant", "model")),
            perception_exact=cfg.perception_exact,
        )
    raise ValueError(f"unknown policy kind {spec.kind!r}")


def _group_job(
    args: tuple[PolicySpec, str, list[int], EpisodeConfig, list[float | None]],
) -> tuple[list[EpisodeResult], dict[str, float]]:
    spec, scenario, seeds, cfg, references = args
    stages: dict[str, float] = {}
    if spec.kind == "expert":
        results = [run_expert(scenario, s, cfg) for s in seeds]
    else:
        policy = _make_policy(spec, cfg)
        refs = [
            r if r is not None else run_expert(scenario, s, cfg).progress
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
    import torch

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
    (:func:`run_episodes`); the expert and the lane-keeping baseline run one episode at a
    time. Groups are the pool's jobs.

    Args:
        spec: the policy.
        episodes: the episodes.
        cfg: the :class:`EpisodeConfig`.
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
    from tqdm.auto import tqdm

    return tqdm(it, total=total, desc=spec.name or spec.kind, leave=False)


# ------------------------------------------------------------------------------ CLI
def main(argv: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """Command line: evaluate one policy on test-split episodes, print a per-scenario table."""
    from .metrics import aggregate

    p = argparse.ArgumentParser(description="Closed-loop evaluation in highway-env")
    p.add_argument("--policy", choices=("model", "lane_keep", "expert"), default=None)
    p.add_argument("--checkpoint", default=None, help="train.py checkpoint (implies model)")
    p.add_argument("--scenarios", default=",".join(SCENARIO_NAMES))
    p.add_argument("--episodes", type=int, default=20, help="test-split episodes per scenario")
    p.add_argument("--start", type=int, default=0, help="first test seed offset")
    p.add_argument("--duration", type=float, default=30.0)
    p.add_argument("--controller", choices=CONTROLLERS, default="pid")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--json", default=None, help="write per-episode results here")
    args = p.parse_args(argv)
    kind = args.policy or ("model" if args.checkpoint else "lane_keep")
    spec = PolicySpec(kind, checkpoint=args.checkpoint)
    cfg = EpisodeConfig(duration=args.duration, controller=args.controller)
    names = [s for s in args.scenarios.split(",") if s]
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
