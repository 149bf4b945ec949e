"""Closed-loop episodes in highway-env: follower, per-frame log, termination, scoring.

A policy drives the ego of a held-out (``test`` split) episode; every episode is a
deterministic function of ``(scenario, seed, policy)``. Loop (one environment step =
0.5 s, the data's 2 Hz frame rate, so traffic, vehicle spawning and perception are exactly
those of the training data)::

    every 0.5 s   observe(env) -> model -> plan (6 x 0.5 s, ego frame at the replan time)
    every frame   plan re-expressed in the current ego frame -> follower -> (accel, steer)
                  -> ContinuousAction [-1, 1]^2 -> one simulation frame (scenario.sim_hz)

The controller runs at the simulation rate (10 Hz): the ego vehicle's ``act`` (called by
``road.act()`` once per frame) is wrapped so that each frame feeds the follower's output
through the environment's ``ContinuousAction``. Waypoints the ego has already passed (x
<= 0.1 m in the current frame) are dropped before the follower sees the plan.

Besides the planner (:class:`examples.vad_like.closed_loop.ModelPolicy`, whose inputs
:meth:`HighwayEpisode.observe` builds with :func:`.perception.observe` exactly as training
samples), two reference drivers: :class:`LaneKeepPolicy`, a trivial baseline (the centre of
the current lane, continued along the route, at a constant target speed, blind to
traffic), and the clean IDM/MOBIL expert (:func:`run_expert`), the data's own driver: the
reference row and the reference distance of route progress.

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

import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from highway_env.vehicle.kinematics import Vehicle

from ...control import PurePursuitFollower, TrajectoryFollower, to_env_action
from ...episodes import EpisodeConfig, EpisodeResult
from ...metrics import EpisodeLog, episode_metrics
from .frames import ego_to_world, world_to_ego
from .perception import Perception, observe
from .scenarios import Scenario, scenario_by_name
from .sim import make_env

__all__ = ["ARRIVAL", "HighwayEpisode", "LaneKeepPolicy", "run_expert"]

ARRIVAL = 80.0
"""Route completion (percent of the expert's distance) needed for ``b2d_success``."""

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


class HighwayEpisode:
    """One closed-loop episode in progress: its environment, follower and bookkeeping.

    An :class:`examples.vad_like.worlds.Episode`: :func:`examples.vad_like.closed_loop.
    run_episodes` steps several of these in lockstep (one 2 Hz frame each per round); an
    episode only ever touches its own environment, so the results do not depend on which
    episodes share a round.

    Args:
        scenario: the scenario (or its name).
        seed: the episode seed.
        cfg: how the episode runs.
        reference_distance: the clean expert's progress on this seed, metres.
        train_seed: training seed of the model, stored in the log.
    """

    def __init__(
        self,
        scenario: Scenario | str,
        seed: int,
        cfg: EpisodeConfig,
        reference_distance: float,
        train_seed: int | None,
    ) -> None:
        spec = scenario_by_name(scenario) if isinstance(scenario, str) else scenario
        self.spec = spec
        self.scenario = spec.name
        self.seed = int(seed)
        self.cfg = cfg
        self.reference = reference_distance
        self.train_seed = train_seed
        self.t0 = time.perf_counter()
        self.env = make_env(spec, seed, for_control=True)
        u: Any = self.env.unwrapped
        self.u = u
        dt = 1.0 / spec.sim_hz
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
        _hook_frames(u, self.tracker, self._control)

    def observe(self, exact: bool, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """The planner's inputs now (:func:`.perception.observe`), as in training."""
        perception = Perception.exact() if exact else Perception()
        return observe(self.env, perception, rng)

    def _control(self) -> None:
        ego = self.u.vehicle
        plan = world_to_ego(self.plan_world, ego.position, ego.heading)
        ahead = plan[plan[:, 0] > 0.1]
        plan = ahead if len(ahead) >= 2 else plan[-2:]
        accel, steer = self.follower(plan, float(ego.speed))
        # The follower steers counter-clockwise-positive in the right-handed ego frame;
        # highway-env's heading (y-down world) turns the other way.
        self.u.action_type.act(to_env_action(accel, -steer))

    def done(self) -> bool:
        """Whether the episode has ended (time, route end, crash tail, off-road)."""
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
        """Close the environment and score the episode."""
        self.env.close()
        return _finish(
            self.tracker,
            self.spec,
            self.seed,
            self.reference,
            policy,
            self.t0,
            self.train_seed,
            self.snapshots,
            self.lanes,
        )
