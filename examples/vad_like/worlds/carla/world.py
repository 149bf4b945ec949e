"""One CARLA-town episode's state, and the step that advances a batch of them at once.

A :class:`CarlaWorld` holds the vehicles of one episode as arrays (CARLA frame: position,
yaw in radians turning from +x towards +y, speed, length, width), a :class:`.driving.
Driver` per vehicle (vehicle 0 is the ego), the traffic lights' state machines
(torchdrivesim's :class:`~torchdrivesim.traffic_lights.TrafficLightController` with the
town's JSON, its phase drawn from the seed) and the ego's route. :func:`step_worlds`
advances any number of worlds by one simulation step (0.1 s) together: every driver
decides (in numpy, per world), then all vehicles of all worlds move in one call of
torchdrivesim's kinematic bicycle (``BicycleNoReversing`` with ``left_handed=True``: its
steering input turns left for a positive value, as in the library's frame; ``lr`` is
half the length, highway-env's slip model), then every world checks its ego for
collisions (:func:`pgs_supervision.sat.box_overlap`), red lights, leaving the lanes and
its route, and logs the step.

The ego is either the expert (its driver decides) or external: a closed-loop policy
sets :attr:`CarlaWorld.ego_control` (acceleration m/s^2, front-wheel steering rad,
positive left) before each step.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field

import numpy as np
import torch
from torchdrivesim.kinematic import BicycleNoReversing
from torchdrivesim.traffic_lights import TrafficLightController, TrafficLightState

from pgs_supervision.sat import box_overlap

from ...noise import ExpertNoise
from .driving import SENSING_RANGE, Driver, Path, idm_accel
from .town import Town, gives_way, maps_dir, merge_partners, straight_on, wrap

__all__ = [
    "DT_SIM",
    "CarlaWorld",
    "StepRecord",
    "arrival_time",
    "light_controller",
    "path_stops",
    "step_worlds",
]

DT_SIM = 0.1
"""Simulation step, s (10 Hz; frames are every 0.5 s)."""

_COMMIT = 2.0  # metres into a merge's branch after which a driver no longer stops for it


@dataclass
class StepRecord:
    """What happened to the ego in one step (for the log and the score).

    Attributes:
        collision: the ego's box overlaps another vehicle's.
        partner: the index of the vehicle it overlaps first (-1: none).
        partners: every vehicle it overlaps.
        red_light: the ego crossed a stop line whose light was red in this step.
        outside: the ego's centre is outside the driving lanes (more than 0.5 m from
            every lanelet) or in a lane running the other way.
        blocking: the ego holds up an emergency vehicle (it follows the ego at under 80 %
            of its desired speed).
    """

    collision: bool = False
    partner: int = -1
    red_light: bool = False
    outside: bool = False
    partners: tuple[int, ...] = ()
    blocking: bool = False


@dataclass
class CarlaWorld:
    """The state of one episode (see the module docstring).

    Attributes:
        town: the town.
        scenario: the scenario's name.
        seed: the episode seed.
        xy: (A, 2) positions; yaw: (A,) CARLA yaws, rad; v: (A,) speeds, m/s;
        size: (A, 2) (length, width), metres; static: (A,) bool, parked vehicles.
        drivers: one per vehicle.
        route: the ego's route (scored), a :class:`.driving.Path`; route_length: metres.
        lights: the traffic lights, or None.
        ego_external: the ego is driven by :attr:`ego_control`.
    """

    town: Town
    scenario: str
    seed: int
    xy: np.ndarray
    yaw: np.ndarray
    v: np.ndarray
    size: np.ndarray
    static: np.ndarray
    drivers: list[Driver]
    route: Path
    route_length: float
    lights: TrafficLightController | None = None
    ego_external: bool = False
    ego_control: tuple[float, float] = (0.0, 0.0)
    time: float = 0.0
    accel: np.ndarray = field(default_factory=lambda: np.zeros(0))
    yaw_rate: float = 0.0
    route_s: float = 0.0
    route_hint: int = 0
    records: list[StepRecord] = field(default_factory=list)

    def __post_init__(self) -> None:
        if len(self.accel) != len(self.v):
            self.accel = np.zeros(len(self.v))
        for i, d in enumerate(self.drivers):
            d.s, d.lat, d.hint = d.path.project(self.xy[i])
        self.route_s, _, self.route_hint = self.route.project(self.xy[0])
        self.route_s = max(self.route_s, 0.0)
        self.start_route_s = self.route_s

    @property
    def ego(self) -> Driver:
        """The ego's driver."""
        return self.drivers[0]

    def branch(self, *, clean: bool = True) -> CarlaWorld:
        """A copy to drive on without touching this world (DART labels).

        With ``clean`` the copy's ego drives without its noise.
        """
        other = copy.deepcopy(self, {id(self.town): self.town})  # the town is shared
        if clean:
            other.drivers[0].noise = ExpertNoise()
        return other

    # ---------------------------------------------------------------- signals
    def light(self, actor_id: str) -> TrafficLightState:
        """The state of a traffic light (``none`` when the town has no such light)."""
        if self.lights is None:
            return TrafficLightState.none
        return self.lights.current_state.get(actor_id, TrafficLightState.none)

    def path_stops(self, path: Path) -> list[tuple[float, str]]:
        """The traffic-light stop lines on ``path`` (:func:`path_stops`)."""
        return path_stops(self.town, path)

    # ---------------------------------------------------------------- decisions
    def _leader(self, i: int, path: Path, s: float) -> tuple[float, float, int]:
        """(gap m, speed along the path m/s, index) of the vehicle ahead in ``path``."""
        others = np.flatnonzero(np.arange(len(self.v)) != i)
        if len(others) == 0:
            return math.inf, 0.0, -1
        near = np.linalg.norm(self.xy[others] - self.xy[i], axis=1) < SENSING_RANGE
        others = others[near]
        if len(others) == 0:
            return math.inf, 0.0, -1
        sj, latj, pyaw = path.project_many(self.xy[others], s, SENSING_RANGE)
        dyaw = wrap(self.yaw[others] - pyaw)
        half = 0.5 * self.town.width_at(path.lanelet_at(s), self.xy[i])
        reach = half + 0.5 * self.size[others, 1] * np.abs(np.cos(dyaw)) - 0.3
        ahead = (sj > s) & (np.abs(latj) < reach)
        if not ahead.any():
            return math.inf, 0.0, -1
        gap = sj - s - 0.5 * (self.size[i, 0] + self.size[others, 0])
        gap = np.where(ahead, gap, np.inf)
        k = int(np.argmin(gap))
        return float(gap[k]), float(self.v[others[k]] * math.cos(dyaw[k])), int(others[k])

    def _stop_accel(self, i: int, d: Driver, v: float) -> float:
        """IDM towards the lights that stop this driver and the end of its path."""
        p = d.params
        acc = math.inf
        length = self.size[i, 0]
        end_gap = d.path.length - d.s - 0.5 * length
        if end_gap < 60.0:
            acc = min(acc, idm_accel(v, d.v0, end_gap, v, p))
        for s_stop, actor in self.path_stops(d.path):
            gap = s_stop - d.s - 0.5 * length
            if gap < -0.5 * length or gap > 80.0:
                continue
            state = self.light(actor)
            if state == TrafficLightState.red or (
                state == TrafficLightState.yellow and v * v / (2 * p.b_comf) < gap
            ):
                acc = min(acc, idm_accel(v, d.v0, max(gap, 0.1), v, p))
            break
        return acc

    def _merge_accel(self, i: int, d: Driver, v: float) -> float:
        """IDM behind the vehicles this driver gives way to at the merges ahead of it."""
        acc = math.inf
        for lanelet, foe_branch, s_merge in _merges_ahead(self.town, d.path, d.s):
            s_in = d.path.start_of(lanelet) or 0.0
            d_me = s_merge - d.s
            t_me = arrival_time(d_me, v, d.v0, d.params.a_max)
            for j in range(len(self.v)):
                if j == i:
                    continue
                fp = self.drivers[j].path
                end = fp.end_of(foe_branch)
                if end is None:
                    continue
                d_foe = end - self.drivers[j].s
                if d_foe < -0.5 * self.size[j, 0] or d_foe > SENSING_RANGE:
                    continue
                if np.linalg.norm(self.xy[j] - self.xy[i]) > SENSING_RANGE:
                    continue
                fd = self.drivers[j]
                if fd.leader == i:
                    continue  # it follows this driver (held up by it): no deadlock
                t_foe = arrival_time(d_foe, float(self.v[j]), fd.v0, fd.params.a_max)
                if t_foe > t_me + d.params.merge_gap:
                    continue
                virtual = d_me - d_foe - 0.5 * (self.size[i, 0] + self.size[j, 0])
                if virtual <= 0 and d.s < s_in + _COMMIT:
                    # the foe is beside or behind: wait at the start of the branch
                    stop = s_in - d.s - 0.5 * self.size[i, 0]
                    acc = min(acc, idm_accel(v, d.v0, max(stop, 0.1), v, d.params))
                elif virtual > 0:
                    acc = min(acc, idm_accel(v, d.v0, virtual, v - float(self.v[j]), d.params))
        return acc

    def _lane_change(self, i: int, d: Driver, gap: float, lead_v: float, lead: int) -> None:
        """Pass a slow leader on the left, or return home to the right after passing it.

        Both are lane changes with MOBIL's gap acceptance (:meth:`_try_change`).
        """
        if not d.lane_changes or self.time - d.changed_at < 3.0 or self.static[i]:
            return
        v = float(self.v[i])
        if d.home is not None:
            if d.yielding:  # back once the emergency vehicle is well ahead
                passed = d.passing < 0 or self._behind(d.passing, i, 8.0)
            else:
                passed = d.passing < 0 or self._behind(i, d.passing, 8.0)
            if passed:
                self._try_change(i, d, -1, home=True)
            return
        rescue = self._emergency_behind(i, d)
        if rescue >= 0:  # make way: to the left (the sites have a lane there)
            if self._try_change(i, d, +1, home=False, passing=rescue, need_gain=False):
                d.yielding = True
            return
        # a parked vehicle, or one that wants to drive slowly (not one held up by a light
        # or a queue: its own desired speed says which)
        slow = (
            lead >= 0
            and gap < 50.0
            and lead_v < d.params.slow * d.v0
            and (self.static[lead] or self.drivers[lead].v0 < d.params.slow * d.v0)
        )
        if slow and v < d.v0:  # pass on the left only (right-hand traffic)
            self._try_change(i, d, +1, home=False, passing=lead)

    def _emergency_behind(self, i: int, d: Driver) -> int:
        """An emergency vehicle coming up behind in this driver's lane within 60 m, or -1."""
        for j, other in enumerate(self.drivers):
            if j == i or not other.emergency or float(self.v[j]) <= float(self.v[i]):
                continue
            if np.linalg.norm(self.xy[j] - self.xy[i]) > SENSING_RANGE:
                continue
            sj, latj, _ = d.path.project_many(self.xy[j : j + 1], max(d.s - 60.0, 0.0), 60.0)
            half = 0.5 * self.town.width_at(d.path.lanelet_at(d.s), self.xy[i])
            if float(sj[0]) < d.s and abs(float(latj[0])) < half:
                return j
        return -1

    def _behind(self, i: int, j: int, margin: float) -> bool:
        """Whether vehicle ``j`` is more than ``margin`` metres behind ``i``."""
        fwd = np.array([math.cos(self.yaw[i]), math.sin(self.yaw[i])])
        return float(np.dot(self.xy[j] - self.xy[i], fwd)) < -(
            margin + 0.5 * (self.size[i, 0] + self.size[j, 0])
        )

    def _try_change(
        self,
        i: int,
        d: Driver,
        side: int,
        *,
        home: bool,
        passing: int = -1,
        need_gain: bool = True,
    ) -> bool:
        """Change lanes to ``side`` if the gaps allow it (MOBIL); True when it does.

        ``home``: back to the lane it left (no incentive needed); ``need_gain``: the new
        leader must let it accelerate by ``gain`` (passing), not when making way.
        """
        lanelet = d.path.lanelet_at(d.s)
        target = self.town.neighbour(lanelet, self.xy[i], side)
        if target < 0 or self.town.junction[target] != self.town.junction[lanelet]:
            return False
        path = Path(self.town, straight_on(self.town, target, max(d.path.length - d.s, 80.0)))
        s_new, _, _ = path.project(self.xy[i])
        v = float(self.v[i])
        p = d.params
        # new leader and follower on the target lane
        others = [j for j in range(len(self.v)) if j != i]
        if others:
            sj, latj, _ = path.project_many(self.xy[others], s_new - 40.0, 110.0)
            half = 0.5 * self.town.width_at(target, self.xy[i])
            inlane = np.abs(latj) < half + 0.5
            for j, sjj, ok in zip(others, sj, inlane, strict=True):
                if not ok:
                    continue
                gap = sjj - s_new - 0.5 * (self.size[i, 0] + self.size[j, 0])
                if sjj >= s_new:  # ahead: a safe gap, and a gain unless going home
                    if gap < max(p.s0, 0.6 * v):
                        return False
                    gain = idm_accel(v, d.v0, gap, v - float(self.v[j]), p)
                    if not home and need_gain and gain < p.gain:
                        return False
                else:  # behind: it must not have to brake harder than b_safe
                    rear = s_new - sjj - 0.5 * (self.size[i, 0] + self.size[j, 0])
                    vj = float(self.v[j])
                    fd = self.drivers[j]
                    if rear < p.s0 or idm_accel(vj, fd.v0, rear, vj - v, fd.params) < -p.b_safe:
                        return False
        d.home = None if home else d.path
        d.passing = passing
        d.yielding = False
        d.path = path
        d.s, d.lat, d.hint = path.project(self.xy[i])
        d.changed_at = self.time
        return True

    def decide(self) -> tuple[np.ndarray, np.ndarray]:
        """Every driver's (acceleration m/s^2, slip angle rad, positive left) now."""
        n = len(self.v)
        accel = np.zeros(n)
        beta = np.zeros(n)
        for i, d in enumerate(self.drivers):
            if self.static[i]:
                continue
            if i == 0 and self.ego_external:
                a, steer = self.ego_control
                accel[i] = a
                beta[i] = math.atan(0.5 * math.tan(steer))
                continue
            v = float(self.v[i])
            if d.cut_in is not None and self._ahead_of_ego(i) >= d.cut_in[0]:
                self._cut_in(i, d)
            gap, lead_v, lead = self._leader(i, d.path, d.s)
            d.leader = lead
            a = idm_accel(v, d.v0, gap, v - lead_v, d.params)
            if not d.emergency:  # an emergency vehicle runs lights
                a = min(a, self._stop_accel(i, d, v), self._merge_accel(i, d, v))
            if d.hard_brake and v > d.v0:  # a cut-in driver braking down to its speed
                a = min(a, -d.params.b_comf * 1.5)
            accel[i] = float(np.clip(a, -d.params.b_max, d.params.a_max))
            if round(self.time / DT_SIM) % 5 == 0:
                self._lane_change(i, d, gap, lead_v, lead)
            offset = d.offset(self.time, v)
            beta[i] = d.steer(self.xy[i], float(self.yaw[i]), v, 0.5 * self.size[i, 0], offset)
        return accel, beta

    def _ahead_of_ego(self, i: int) -> float:
        """Bumper gap from the ego's front to vehicle ``i``'s rear along the ego's heading."""
        fwd = np.array([math.cos(self.yaw[0]), math.sin(self.yaw[0])])
        return float(np.dot(self.xy[i] - self.xy[0], fwd)) - 0.5 * (
            self.size[0, 0] + self.size[i, 0]
        )

    def _cut_in(self, i: int, d: Driver) -> None:
        """A scripted cut-in: change lanes now, whatever the gap, then brake."""
        assert d.cut_in is not None
        _, side, target_speed = d.cut_in
        d.cut_in = None
        lanelet = d.path.lanelet_at(d.s)
        target = self.town.neighbour(lanelet, self.xy[i], side)
        if target >= 0:
            d.path = Path(self.town, straight_on(self.town, target, d.path.length - d.s + 40))
            d.s, d.lat, d.hint = d.path.project(self.xy[i])
        d.v0 = target_speed
        d.hard_brake = True
        d.lane_changes = False
        d.changed_at = self.time

    # ---------------------------------------------------------------- after a step
    def after_step(self, yaw_before: float) -> None:
        """Advance the clock and lights, re-project every driver, check and log the ego."""
        self.time = round(self.time + DT_SIM, 6)
        if self.lights is not None:
            self.lights.tick(DT_SIM)
        self.yaw_rate = -float(wrap(self.yaw[0] - yaw_before)) / DT_SIM  # counter-clockwise
        for i, d in enumerate(self.drivers):
            d.s, d.lat, d.hint = d.path.project(self.xy[i], d.hint)
            if d.path.length - d.s < 120.0 and not self.static[i]:
                _extend(self.town, d, self.xy[i])
        prev = self.route_s
        s, _, self.route_hint = self.route.project(self.xy[0], self.route_hint)
        self.route_s = max(self.route_s, min(s, self.route.length))
        partners = self._collision()
        self.records.append(
            StepRecord(
                collision=bool(partners),
                partner=partners[0] if partners else -1,
                red_light=self._ran_red(prev, self.route_s),
                outside=self._outside(),
                partners=partners,
                blocking=any(
                    d.emergency and d.leader == 0 and float(self.v[j]) < 0.8 * d.v0
                    for j, d in enumerate(self.drivers)
                ),
            )
        )

    def _collision(self) -> tuple[int, ...]:
        """The vehicles whose boxes overlap the ego's."""
        boxes = _boxes(self.xy, self.yaw, self.size)
        hit = box_overlap(boxes[:1], boxes[1:])
        return tuple(1 + int(k) for k in torch.nonzero(hit.reshape(-1)).reshape(-1))

    def _ran_red(self, before: float, after: float) -> bool:
        for s_stop, actor in self.path_stops(self.route):
            if before < s_stop <= after and self.light(actor) == TrafficLightState.red:
                return True
        return False

    def _outside(self) -> bool:
        xy = self.xy[0]
        if not bool(self.town.on_road(xy[None])[0]):
            return True
        inside = self.town.containing(xy)
        if not inside:
            return False
        # in a lane running the other way (Bench2Drive: more than 120 degrees off)
        yaws = [
            float(
                self.town.yaw_at(
                    j, int(np.argmin(np.linalg.norm(self.town.centerlines[j] - xy, axis=1)))
                )
            )
            for j in inside
        ]
        return all(abs(wrap(y - float(self.yaw[0]))) > math.radians(120) for y in yaws)

    def pair_collisions(self) -> np.ndarray:
        """(A, A) bool: which vehicles' boxes overlap now (diagonal False)."""
        boxes = _boxes(self.xy, self.yaw, self.size)
        hit = box_overlap(boxes[:, None], boxes[None, :]).numpy()
        np.fill_diagonal(hit, False)
        return hit


def path_stops(town: Town, path: Path) -> list[tuple[float, str]]:
    """The traffic-light stop lines on ``path``: (arc length, light id), found once.

    Only those at the end of a lanelet the path runs to its end (a trimmed route may
    stop short of one).
    """
    if "stops" not in path.cache:
        stops = []
        for sl in town.stoplines:
            hit = np.flatnonzero(path.lanelet == sl.lanelet)
            if sl.kind != "traffic_light" or not len(hit):
                continue
            last = int(hit[-1])
            end = town.centerlines[sl.lanelet][-1]
            if np.linalg.norm(path.xy[min(last + 1, len(path.xy) - 1)] - end) < 1.5:
                stops.append((path.end_of(sl.lanelet) or 0.0, sl.actor_id))
        path.cache["stops"] = sorted(stops)
    return path.cache["stops"]


def arrival_time(distance: float, v: float, v0: float, a: float) -> float:
    """Seconds to cover ``distance`` from speed ``v``, accelerating at ``a`` up to ``v0``."""
    if distance <= 0:
        return 0.0
    v, v0 = max(v, 0.0), max(v0, 0.5)
    if v >= v0:
        return distance / v
    t_up = (v0 - v) / a
    d_up = v * t_up + 0.5 * a * t_up * t_up
    if d_up >= distance:
        return (-v + math.sqrt(v * v + 2 * a * distance)) / a
    return t_up + (distance - d_up) / v0


def _boxes(xy: np.ndarray, yaw: np.ndarray, size: np.ndarray) -> torch.Tensor:
    """(A, 5) boxes (x, y, length, width, heading) in the right-handed mirror of CARLA."""
    return torch.from_numpy(
        np.stack([xy[:, 0], -xy[:, 1], size[:, 0], size[:, 1], -yaw], axis=-1)
    ).float()


def _merges_ahead(town: Town, path: Path, s: float) -> list[tuple[int, int, float]]:
    """The merges this path gives way at within 80 m ahead: (its branch, the other, s).

    A branch is a lanelet that ends in a successor shared with another lanelet heading
    within 20 degrees of it at the end (:func:`.town.merge_partners`); who gives way is
    :func:`.town.gives_way`. The path's merges are found once.
    """
    if "merges" not in path.cache:
        merges = []
        for lanelet in dict.fromkeys(path.lanelets):
            end = path.end_of(lanelet)
            for foe in merge_partners(town, lanelet):
                if end is not None and gives_way(town, lanelet, foe):
                    merges.append((lanelet, foe, end))
        path.cache["merges"] = merges
    return [m for m in path.cache["merges"] if s <= m[2] <= s + 80.0]


def _extend(town: Town, d: Driver, xy: np.ndarray) -> None:
    """Lengthen a driver's path by the straightest successors (traffic drives on)."""
    more = straight_on(town, d.path.lanelets[-1], 150.0)[1:]
    if not more:
        return
    d.path = Path(town, d.path.lanelets + more)
    d.s, d.lat, d.hint = d.path.project(xy, d.hint)


def step_worlds(worlds: list[CarlaWorld]) -> None:
    """Advance every world by :data:`DT_SIM` together (one batched bicycle-model call)."""
    if not worlds:
        return
    width = max(len(w.v) for w in worlds)
    state = np.zeros((len(worlds), width, 4))
    action = np.zeros((len(worlds), width, 2))
    lr = np.ones((len(worlds), width))
    before = []
    for b, w in enumerate(worlds):
        a, beta = w.decide()
        n = len(w.v)
        state[b, :n] = np.stack([w.xy[:, 0], w.xy[:, 1], w.yaw, w.v], axis=-1)
        action[b, :n] = np.stack([a, beta], axis=-1)
        lr[b, :n] = 0.5 * w.size[:, 0]
        w.accel = a
        before.append(float(w.yaw[0]))
    model = BicycleNoReversing(max_acceleration=1.0, max_steering=1.0, dt=DT_SIM, left_handed=True)
    model.set_params(lr=torch.from_numpy(lr))
    model.set_state(torch.from_numpy(state))
    model.step(torch.from_numpy(action))
    new = model.get_state().numpy()
    for b, w in enumerate(worlds):
        n = len(w.v)
        moving = ~w.static
        w.xy[moving] = new[b, :n, :2][moving]
        w.yaw[moving] = new[b, :n, 2][moving]
        w.v[moving] = new[b, :n, 3][moving]
        w.after_step(before[b])


def light_controller(town: Town, rng: np.random.Generator) -> TrafficLightController | None:
    """The town's lights, each state machine at a phase and time drawn from ``rng``."""
    path = maps_dir() / f"carla_{town.name}" / f"carla_{town.name}_traffic_light_controller.json"
    if not path.exists():
        return None
    ctl = TrafficLightController.from_json(str(path))
    states = []
    for fsm in ctl.traffic_fsms:
        k = int(rng.integers(len(fsm.states)))
        states.append([k, float(rng.uniform(0.0, fsm.states[k].duration))])
    ctl.set_to(states)
    return ctl
