"""Closed-loop episodes in a CARLA town: follower, per-step log, termination, scoring.

A policy drives the ego of an episode laid out by :func:`.scenarios.build_world`; every
episode is a deterministic function of ``(scenario, seed, policy)``. Loop::

    every 0.5 s   observe -> plan (T x 0.5 s, ego frame at the replan time) -> CARLA frame
    every 0.1 s   plan in the current ego frame -> follower -> (accel, steer)
                  -> the ego's control; traffic's drivers decide; one batched
                  bicycle-model step of every live episode (:func:`step_episodes`)

The follower (:class:`~examples.vad_like.control.TrajectoryFollower` or
:class:`~examples.vad_like.control.PurePursuitFollower`, by ``EpisodeConfig.controller``)
runs at the simulation rate; acceleration is clipped to [-5, 5] m/s^2 and steering to
+-pi/4 rad (highway-env's ``ContinuousAction`` ranges). Waypoints already passed
(x <= 0.1 m in the current frame) are dropped before the follower sees the plan.

:func:`step_episodes` advances any number of episodes by one 0.5 s frame together: each
simulation step, every episode still running computes its ego control, then their worlds
move in one call of :func:`.world.step_worlds`. An episode reads and changes only its own
world, so its result does not depend on the others (tested bit for bit).

An episode ends at its time limit (``EpisodeConfig.duration``, at least the scenario's
own duration, in which its route is laid out for the expert to finish), at the end of its
route (within ``route_end_margin``), 1 s (``crash_tail``) after a collision, or after
``offroad_limit`` seconds outside the lanes (Bench2Drive ends a route that deviates from
it). Scoring is Bench2Drive's (:mod:`.scoring`): route completion is the share of the
route's *length* driven (not of the expert's distance: ``reference_distance`` is not
used), times the infraction penalties; ``b2d_success`` is Bench2Drive's success (the
route's end reached without an infraction). ``EpisodeMetrics.success`` keeps its meaning
in every world: no collision, never off the lanes, not ended early.

Reference drivers: the clean expert (:func:`run_expert`, the data's own driver, whose
route distance is the reference row) and :class:`LaneKeepPolicy` (the route's lane at
the start speed, blind to traffic and lights).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from ...control import PurePursuitFollower, TrajectoryFollower
from ...episodes import EpisodeConfig, EpisodeResult
from ...metrics import EpisodeLog, EpisodeMetrics, count_events
from .driving import to_vehicle_frame
from .perception import Perception, observe
from .scenarios import CarlaScenario, build_world, scenario_by_name
from .scoring import route_score
from .town import left_normal
from .world import DT_SIM, CarlaWorld, step_worlds

__all__ = [
    "MAX_ACCEL",
    "MAX_STEER",
    "CarlaEpisode",
    "LaneKeepPolicy",
    "from_vehicle_frame",
    "run_expert",
    "step_episodes",
]

MAX_ACCEL = 5.0
"""The ego's acceleration and braking limit under a policy, m/s^2."""

MAX_STEER = math.pi / 4
"""The ego's front-wheel steering limit under a policy, rad."""

_STEPS = 5  # simulation steps per 0.5 s frame


def from_vehicle_frame(xy: np.ndarray, pos: np.ndarray, yaw: float) -> np.ndarray:
    """A vehicle's right-handed frame (x forward, y left) to CARLA points.

    The inverse of :func:`.driving.to_vehicle_frame` (the numpy form of
    :func:`pgs_supervision.adapters.library_to_carla`).

    Shape:
        xy (..., 2), pos (2,) -> (..., 2)
    """
    xy = np.asarray(xy, dtype=np.float64)
    h = -float(yaw)
    c, s = math.cos(h), math.sin(h)
    dx = c * xy[..., 0] - s * xy[..., 1]
    dy = s * xy[..., 0] + c * xy[..., 1]
    return np.stack([dx + pos[0], -dy + pos[1]], axis=-1)


class CarlaEpisode:
    """One episode in progress: its world, follower and per-step log.

    An :class:`examples.vad_like.worlds.Episode`; ``env`` is the
    :class:`.world.CarlaWorld` itself.

    Args:
        scenario: the scenario (or its name).
        seed: the episode seed.
        cfg: how the episode runs.
        train_seed: training seed of the model, stored in the log.
        expert: the ego is the clean expert (no plan is applied).
    """

    def __init__(
        self,
        scenario: CarlaScenario | str,
        seed: int,
        cfg: EpisodeConfig,
        train_seed: int | None = None,
        *,
        expert: bool = False,
    ) -> None:
        self.spec = scenario_by_name(scenario) if isinstance(scenario, str) else scenario
        self.scenario = self.spec.name
        self.seed = int(seed)
        self.cfg = cfg
        self.train_seed = train_seed
        self.t0 = time.perf_counter()
        self.world: CarlaWorld = build_world(self.spec, seed)
        self.world.ego_external = not expert
        self.env = self.world
        self.follower: Any = (
            TrajectoryFollower(control_dt=DT_SIM)
            if cfg.controller == "pid"
            else PurePursuitFollower(control_dt=DT_SIM)
        )
        self.follower.reset()
        self.limit = max(float(cfg.duration), float(self.spec.duration))
        self.frame = 0
        self.steps = 0
        self.plan_world: np.ndarray | None = None
        self.snapshots: list[dict[str, Any]] = []
        self.records: list[dict[str, Any]] = []
        self.crash_time: float | None = None
        self.offroad_time = 0.0
        self.outside_distance = 0.0
        self._record()

    # ------------------------------------------------------------------ protocol
    def observe(self, exact: bool, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """The planner's inputs now (:func:`.perception.observe`), as in training."""
        sample, _ = observe(self.world, Perception.exact() if exact else Perception(), rng)
        return sample

    def apply(self, plan: Any) -> None:
        """Drive the next 0.5 s along ``plan`` ((T, 2), the current ego frame)."""
        step_episodes([self], [plan])

    def done(self) -> bool:
        """Whether the episode has ended (time, route end, crash tail, off the lanes)."""
        return self.stop_reason() is not None

    def finish(self, policy: str) -> EpisodeResult:
        """Score the episode (:mod:`.scoring`)."""
        return self._result(policy)

    # ------------------------------------------------------------------ stepping
    def set_plan(self, plan: Any) -> None:
        """Take ``plan`` ((T, 2), current ego frame) as the path of the next 0.5 s."""
        plan = np.asarray(plan, dtype=np.float64)
        if plan.ndim != 2 or plan.shape[-1] != 2 or len(plan) < 1 or not np.isfinite(plan).all():
            plan = np.zeros((2, 2))  # a broken plan brakes
        w = self.world
        self.plan_world = from_vehicle_frame(plan, w.xy[0], float(w.yaw[0]))
        if self.cfg.record:
            self.snapshots.append(self._snapshot())

    def control(self) -> None:
        """The ego's control for the next step, from the plan (policy-driven egos)."""
        w = self.world
        if not w.ego_external or self.plan_world is None:
            return
        local = to_vehicle_frame(self.plan_world, w.xy[0], float(w.yaw[0]))
        ahead = local[local[:, 0] > 0.1]
        local = ahead if len(ahead) >= 2 else local[-2:]
        accel, steer = self.follower(local, float(w.v[0]))
        w.ego_control = (
            float(np.clip(accel, -MAX_ACCEL, MAX_ACCEL)),
            float(np.clip(steer, -MAX_STEER, MAX_STEER)),
        )

    def after_step(self) -> None:
        """Log the step just simulated."""
        self.steps += 1
        self._record()

    # ------------------------------------------------------------------ bookkeeping
    def _record(self) -> None:
        w = self.world
        xy = w.xy[0]
        yaw = float(w.yaw[0])
        rec = w.records[-1] if w.records else None
        lanelet = w.town.nearest_lanelet(xy, yaw)
        if lanelet >= 0:
            c = w.town.centerlines[lanelet]
            k = int(np.argmin(np.linalg.norm(c - xy, axis=1)))
            lateral = float(np.dot(xy - c[k], left_normal(w.town.yaw_at(lanelet, k))))
            width = float(w.town.widths[lanelet][k])
            lane_id = int(w.town.lane_of[lanelet])
        else:
            lateral, width, lane_id = 0.0, 3.5, -1
        outside = bool(rec.outside) if rec is not None else False
        if self.records:
            step = float(np.linalg.norm(xy - self.records[-1]["_xy"]))
            if outside:
                self.outside_distance += step
        self.offroad_time = self.offroad_time + DT_SIM if outside else 0.0
        collision = bool(rec.collision) if rec is not None else False
        if collision and self.crash_time is None:
            self.crash_time = w.time
        self.records.append(
            {
                "time": w.time,
                # right-handed world (CARLA's y mirrored), heading counter-clockwise
                "position": (float(xy[0]), -float(xy[1])),
                "heading": -yaw,
                "speed": float(w.v[0]),
                "lane_id": lane_id,
                "lateral_offset": lateral,
                "lane_width": width,
                "collision": collision,
                "on_road": not outside,
                "route_distance": float(w.route_s - w.start_route_s),
                "acceleration": float(w.accel[0]) if len(w.accel) else 0.0,
                "_xy": xy.copy(),
                "_partners": frozenset(rec.partners) if rec is not None else frozenset(),
                "_red": bool(rec.red_light) if rec is not None else False,
                "_blocking": bool(rec.blocking) if rec is not None else False,
            }
        )

    def route_done(self) -> bool:
        """Whether the ego reached the end of its route."""
        w = self.world
        return w.route_s >= w.route.length - self.cfg.route_end_margin

    def stop_reason(self) -> str | None:
        """Why the episode ended (None: it goes on)."""
        t = self.world.time
        if self.crash_time is not None and t >= self.crash_time + self.cfg.crash_tail - 1e-9:
            return "collision"
        if self.offroad_time >= self.cfg.offroad_limit - 1e-9:
            return "off_road"
        if self.route_done():
            return "route_end"
        if t >= self.limit - 1e-9:
            return "time_limit"
        return None

    def _snapshot(self) -> dict[str, Any]:
        w = self.world
        box = np.concatenate([w.xy, w.yaw[:, None], w.size], axis=1)
        return {
            "time": w.time,
            "ego": box[0].copy(),
            "others": box[1:].copy(),
            "plan": self.plan_world.copy() if self.plan_world is not None else np.zeros((0, 2)),
        }

    def _result(self, policy: str) -> EpisodeResult:
        reason = self.stop_reason() or "time_limit"
        w = self.world
        public = [{k: v for k, v in r.items() if not k.startswith("_")} for r in self.records]
        log = EpisodeLog.from_records(
            public,
            completed=reason in ("time_limit", "route_end"),
            ego_width=float(w.size[0, 1]),
            ego_length=float(w.size[0, 0]),
            scenario=self.scenario,
            seed=self.seed,
            train_seed=self.train_seed,
        )
        progress = float(w.route_s - w.start_route_s)
        score = route_score(
            route_length=max(w.route_length, 1e-6),
            progress=progress,
            completed=self.route_done(),
            partners=[r["_partners"] for r in self.records],
            red_light=[r["_red"] for r in self.records],
            outside_distance=self.outside_distance,
            blocked_s=DT_SIM * sum(r["_blocking"] for r in self.records),
        )
        n = len(log)
        dt = np.full(n, DT_SIM)
        collisions = int(score.infractions.get("collisions_vehicle", 0))
        jerk = np.diff(log.acceleration) / DT_SIM if n > 1 else np.zeros(0)
        metrics = EpisodeMetrics(
            scenario=self.scenario,
            seed=self.seed,
            train_seed=self.train_seed,
            success=bool(collisions == 0 and log.on_road.all() and log.completed and n > 0),
            collision=collisions > 0,
            num_collisions=collisions,
            off_road=bool((~log.on_road).any()),
            num_off_road=count_events(~log.on_road),
            lane_departure_time=float(dt[~log.on_road].sum()),
            route_progress=progress / max(w.route_length, 1e-6),
            route_completion=score.route_completion,
            mean_speed=float(log.speed.mean()) if n else 0.0,
            mean_abs_jerk=float(np.abs(jerk).mean()) if len(jerk) else 0.0,
            infraction_penalty=score.infraction_penalty,
            driving_score=score.driving_score,
            duration=float(log.time[-1] - log.time[0]) if n > 1 else 0.0,
        )
        return EpisodeResult(
            log=log,
            metrics=metrics,
            b2d_success=score.success,
            progress=progress,
            policy=policy,
            wall_s=time.perf_counter() - self.t0,
            snapshots=self.snapshots,
            lanes=list(w.town.lane_polylines) if self.cfg.record else [],
            crash_with="vehicle" if collisions else None,
            infractions=dict(score.infractions),
        )


def step_episodes(episodes: Sequence[CarlaEpisode], plans: Sequence[Any] | None = None) -> None:
    """Advance ``episodes`` by one 0.5 s frame together (one batched step per 0.1 s).

    Args:
        episodes: the episodes; those already done are left as they are.
        plans: one (T, 2) plan per episode (current ego frame), or None for expert egos.
    """
    if plans is not None:
        if len(plans) != len(episodes):
            raise ValueError(f"{len(plans)} plans for {len(episodes)} episodes")
        for e, plan in zip(episodes, plans, strict=True):
            if not e.done():
                e.set_plan(plan)
    for _ in range(_STEPS):
        live = [e for e in episodes if not e.done()]
        if not live:
            break
        for e in live:
            e.control()
        step_worlds([e.world for e in live])
        for e in live:
            e.after_step()
    for e in episodes:
        e.frame += 1


def run_expert(
    scenario: CarlaScenario | str, seed: int, cfg: EpisodeConfig | None = None
) -> EpisodeResult:
    """The clean expert (the data's driver) on one episode: the reference row."""
    cfg = cfg or EpisodeConfig(world="carla")
    episode = CarlaEpisode(scenario, seed, cfg, expert=True)
    while not episode.done():
        if cfg.record:
            episode.snapshots.append(episode._snapshot())
        step_episodes([episode])
    return episode.finish("expert")


class LaneKeepPolicy:
    """Trivial baseline: the route's lane at the start speed, blind to traffic and lights.

    The plan is ``T`` points of the ego's route (its lane continued through the site)
    spaced ``speed * dt`` apart from the ego's projection on it.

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

    def reset(self, env: CarlaWorld, seed: int) -> None:
        """Start an episode (fixes the target speed)."""
        self._speed = float(self.target_speed if self.target_speed is not None else env.v[0])

    def plan(self, env: CarlaWorld, frame: int) -> np.ndarray:
        """(T, 2) plan in the current ego frame."""
        speed = self._speed if self._speed is not None else float(env.v[0])
        steps = speed * self.dt * np.arange(1, self.horizon + 1)
        pts = np.stack([env.route.at(env.route_s + float(d))[0] for d in steps])
        return to_vehicle_frame(pts, env.xy[0], float(env.yaw[0]))
