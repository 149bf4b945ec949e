"""The CARLA world's scenarios: Bench2Drive abilities on Town06, laid out from the map.

Each scenario finds its *sites* in the town's lanelet graph once (deterministically, in
lanelet order) and lays an episode out from the seed: which site, where the ego starts
(and its start perturbation), its desired speed, the traffic, the special actors, the
traffic lights' phases. The ego's route (what Bench2Drive scores) is the lane it starts
in, followed through the site.

====  =============  ===============  =========================================================
id    name           ability          the episode
====  =============  ===============  =========================================================
0     merge          Merging          the ego comes from a ramp or a turn lane onto a road
                                      whose traffic has right of way (a merge of two lanelets
                                      into one, the ego's branch yielding: a yield sign, or
                                      the branch that turns more) and must fit into a gap
1     overtake       Overtaking       a parked (stopped) or slow vehicle 45-75 m ahead in the
                                      ego's lane of a multi-lane road; traffic in the lane
                                      beside; the ego passes when the gap allows and returns
2     cut_in         Emergency_Brake  a faster vehicle in the lane beside overtakes the ego
                                      and cuts in 6-12 m ahead of it, then brakes
3     give_way       Give_Way         an emergency vehicle (6-9 m/s faster, it runs lights)
                                      comes up behind in the ego's lane; the ego makes way to
                                      the lane on its left and returns once it has passed
                                      (Bench2Drive's YieldToEmergencyVehicle)
4     traffic_light  Traffic_Signs    the ego drives straight through a signalised junction;
                                      its light's phase is drawn from the seed
====  =============  ===============  =========================================================

Not here (yet): give way at unsignalised junctions and unprotected turns, Bench2Drive's
other Give_Way scenario (InvadingTurn; the driver does not resolve crossing conflicts
inside junctions, only merges), two-way roads with
oncoming traffic for overtaking, pedestrians, stop signs (their sites are left out).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ...noise import ExpertNoise, StartPerturbation, noise_phase
from .driving import Driver, DriverParams, Path
from .town import (
    Town,
    back_from,
    gives_way,
    left_normal,
    load_town,
    merge_partners,
    straight_on,
    turn,
)
from .world import CarlaWorld, light_controller, path_stops

__all__ = [
    "ABILITY",
    "SCENARIOS",
    "SCENARIO_NAMES",
    "CarlaScenario",
    "build_world",
    "scenario_by_name",
    "sites",
]

EGO_SIZE = (4.9, 2.1)
"""The ego's (length, width), metres: Bench2Drive's Lincoln MKZ 2020."""


@dataclass(frozen=True)
class CarlaScenario:
    """One kind of episode.

    Attributes:
        name: unique name (see the module table).
        ability: its Bench2Drive ability.
        town: the CARLA town.
        duration: seconds of sampled frames in an expert episode (2 Hz).
        route: length of the ego's route, metres (the expert completes it in
            ``duration``).
        speed: (min, max) of the ego's desired speed, m/s.
        traffic: vehicles besides the scenario's own actors.
    """

    name: str
    ability: str
    town: str
    duration: float
    route: float
    speed: tuple[float, float]
    traffic: int


SCENARIOS: tuple[CarlaScenario, ...] = (
    CarlaScenario("merge", "Merging", "Town06", 24.0, 120.0, (9.0, 11.0), 5),
    CarlaScenario("overtake", "Overtaking", "Town06", 20.0, 170.0, (11.0, 13.0), 4),
    CarlaScenario("cut_in", "Emergency_Brake", "Town06", 16.0, 150.0, (11.0, 13.0), 3),
    CarlaScenario("give_way", "Give_Way", "Town06", 20.0, 170.0, (10.0, 12.0), 3),
    CarlaScenario("traffic_light", "Traffic_Signs", "Town06", 28.0, 110.0, (8.0, 10.0), 4),
)
"""The scenario list; ``sample["scenario"]`` indexes it."""

SCENARIO_NAMES: tuple[str, ...] = tuple(s.name for s in SCENARIOS)

ABILITY: dict[str, str | None] = {s.name: s.ability for s in SCENARIOS}
"""Bench2Drive ability of each scenario."""


def scenario_by_name(name: str) -> CarlaScenario:
    """The scenario called ``name``; ValueError names the known ones otherwise."""
    for s in SCENARIOS:
        if s.name == name:
            return s
    raise ValueError(f"unknown scenario {name!r}; known: {', '.join(SCENARIO_NAMES)}")


# --------------------------------------------------------------------------- sites
@dataclass(frozen=True)
class Site:
    """Where an episode can take place.

    Attributes:
        lanelets: the ego's lane through the site, in driving order.
        key: the arc length (on that lane) of the site's point: where the merging branch
            begins, the stop line, or the lane's start.
        other: the other branch of a merge, or the stop line's light id (as a string),
            or -1.
    """

    lanelets: tuple[int, ...]
    key: float
    other: int | str = -1


def _has_left_lane(town: Town, path: Path, start: float, end: float) -> bool:
    """Whether a same-direction lane runs beside ``path`` on the left over [start, end]."""
    for s in np.arange(start, end, 10.0):
        xy, _ = path.at(float(s))
        if town.neighbour(path.lanelet_at(float(s)), xy, +1) < 0:
            return False
    return True


@functools.cache
def sites(town_name: str, kind: str) -> tuple[Site, ...]:
    """Every site of a kind of scenario in a town (deterministic, in lanelet order)."""
    town = load_town(town_name)
    return tuple(_FINDERS[kind](town))


def _merge_sites(town: Town) -> list[Site]:
    out = []
    for branch in range(len(town.centerlines)):
        for foe in merge_partners(town, branch):
            if not gives_way(town, branch, foe):
                continue
            before = back_from(town, branch, 60.0)
            after = straight_on(town, town.succ[branch][0], 100.0)
            # no stop sign (the driver does not stop at them) and no light on either
            # approach or after the merge (traffic held at a light would block the merge)
            near = {*before, *after, *back_from(town, foe, 120.0)}
            if any(
                sl.lanelet in near and sl.kind in ("stop_sign", "traffic_light")
                for sl in town.stoplines
            ):
                continue
            lanes = before + after
            path = Path(town, lanes)
            key = path.start_of(branch)
            if key is None or key < 45.0 or path.length - key < 110.0:
                continue
            if len(back_from(town, foe, 60.0)) < 2 and town.lengths[foe] < 60:
                continue
            out.append(Site(tuple(lanes), key, foe))
    return out


def _lane_sites(town: Town) -> list[Site]:
    """Starts of 200 m of a lane with a same-direction lane on its left all along.

    The lane crosses no junction and passes no traffic light or sign.
    """
    signals = {sl.lanelet for sl in town.stoplines}
    out = []
    for start in range(len(town.centerlines)):
        if town.junction[start] or town.lengths[start] < 25.0:
            continue
        lanes = straight_on(town, start, 230.0)
        path = Path(town, lanes)
        if path.length < 220.0 or any(turn(town, i) > math.radians(15) for i in lanes):
            continue
        if any(town.junction[i] or i in signals for i in lanes):
            continue
        if _has_left_lane(town, path, 0.0, 200.0):
            out.append(Site(tuple(lanes), 0.0))
    return out


def _light_sites(town: Town) -> list[Site]:
    out = []
    for sl in town.stoplines:
        if sl.kind != "traffic_light":
            continue
        through = [j for j in town.succ[sl.lanelet] if turn(town, j) < math.radians(10)]
        if not through:
            continue
        before = back_from(town, sl.lanelet, 50.0)
        after = straight_on(town, through[0], 70.0)
        path = Path(town, before + after)
        key = path.end_of(sl.lanelet)
        if key is None or key < 45.0 or path.length - key < 65.0:
            continue
        out.append(Site(tuple(before + after), key, sl.actor_id))
    return out


_FINDERS: dict[str, Callable[[Town], list[Site]]] = {
    "merge": _merge_sites,
    "overtake": _lane_sites,
    "cut_in": _lane_sites,
    "give_way": _lane_sites,
    "traffic_light": _light_sites,
}


# --------------------------------------------------------------------------- episodes
def _vehicle_size(rng: np.random.Generator) -> tuple[float, float]:
    return float(rng.uniform(4.2, 5.0)), float(rng.uniform(1.8, 2.1))


class _Layout:
    """Vehicles being placed: positions, yaws, speeds, sizes, drivers."""

    def __init__(self, town: Town) -> None:
        self.town = town
        self.xy: list[np.ndarray] = []
        self.yaw: list[float] = []
        self.v: list[float] = []
        self.size: list[tuple[float, float]] = []
        self.static: list[bool] = []
        self.drivers: list[Driver] = []

    def free(self, xy: np.ndarray, clearance: float) -> bool:
        return all(np.linalg.norm(xy - p) > clearance for p in self.xy)

    def add(
        self,
        path: Path,
        s: float,
        v: float,
        driver: Driver,
        size: tuple[float, float],
        *,
        lateral: float = 0.0,
        dyaw: float = 0.0,
        static: bool = False,
    ) -> None:
        xy, yaw = path.at(s)
        self.xy.append(xy + lateral * left_normal(yaw))
        self.yaw.append(yaw - dyaw)  # a counter-clockwise offset is a smaller CARLA yaw
        self.v.append(v)
        self.size.append(size)
        self.static.append(static)
        self.drivers.append(driver)

    def traffic(
        self,
        lanes: list[int],
        count: int,
        rng: np.random.Generator,
        around: np.ndarray,
        speed: float,
        spread: tuple[float, float] = (-60.0, 90.0),
    ) -> None:
        """Up to ``count`` vehicles on the lane through ``lanes``, 12 m apart at least."""
        path = Path(self.town, lanes)
        s_here, _, _ = path.project(around)
        for _ in range(count):
            for _try in range(8):
                s = float(s_here + rng.uniform(*spread))
                if not 5.0 < s < path.length - 30.0:
                    continue
                xy, _ = path.at(s)
                if self.free(xy, 12.0):
                    v0 = float(speed * rng.uniform(0.85, 1.1))
                    self.add(path, s, v0, Driver(path, v0, lane_changes=False), _vehicle_size(rng))
                    break


def build_world(
    scenario: CarlaScenario | str,
    seed: int,
    *,
    noise: ExpertNoise | None = None,
    perturb: StartPerturbation | None = None,
) -> CarlaWorld:
    """The episode ``seed`` of ``scenario``: its site, vehicles, drivers and lights.

    Args:
        scenario: the scenario (or its name).
        seed: the episode seed; everything is drawn from it.
        noise: the noise the ego's expert executes (default clean).
        perturb: a start perturbation of the ego (lateral offset positive to the left,
            heading offset counter-clockwise, speed factor), or None.
    """
    sc = scenario_by_name(scenario) if isinstance(scenario, str) else scenario
    town = load_town(sc.town)
    rng = np.random.default_rng([int(seed), 0xCA71A])
    found = sites(sc.town, sc.name)
    site = found[int(rng.integers(len(found)))]
    lay = _Layout(town)
    v0 = float(rng.uniform(*sc.speed))
    lanes = list(site.lanelets)
    route_path = Path(town, lanes)
    if sc.name == "merge":
        start = max(5.0, site.key - float(rng.uniform(30.0, 45.0)))
    elif sc.name == "traffic_light":
        start = max(5.0, site.key - float(rng.uniform(35.0, 45.0)))
    else:
        start = float(rng.uniform(5.0, 15.0))
    end = min(start + sc.route, route_path.length - 5.0)
    if sc.name == "traffic_light":
        # the route ends before the next junction's stop line (a queue there is another
        # scenario)
        beyond = [s for s, _ in path_stops(town, route_path) if s > site.key + 1.0]
        if beyond:
            end = min(end, beyond[0] - 25.0)
    ego_driver = Driver(
        Path(town, lanes),
        v0,
        DriverParams(),
        noise=noise if noise is not None else ExpertNoise(),
        phase=noise_phase(seed),
    )
    lateral, dyaw, factor = perturb.draw(seed) if perturb is not None else (0.0, 0.0, 1.0)
    lay.add(route_path, start, v0 * factor, ego_driver, EGO_SIZE, lateral=lateral, dyaw=dyaw)
    ego_xy = lay.xy[0]
    if sc.name == "merge":
        assert isinstance(site.other, int)
        main = back_from(town, site.other, 120.0) + straight_on(
            town, town.succ[site.other][0], 150.0
        )
        main_path = Path(town, main)
        s_merge = main_path.end_of(site.other) or 0.0
        # the main road's traffic reaches the merge around when the ego does
        flow = float(rng.uniform(0.9, 1.2)) * v0
        merge_at = route_path.end_of(route_path.lanelet_at(site.key + 0.5)) or site.key
        t_ego = (merge_at - start) / max(v0, 1.0)
        first = s_merge - flow * t_ego + float(rng.uniform(-25.0, 25.0))
        spacing = float(rng.uniform(35.0, 55.0))
        for k in range(3):
            s = first - k * spacing
            if 5.0 < s < main_path.length - 30:
                xy, _ = main_path.at(s)
                if lay.free(xy, 10.0):
                    d = Driver(main_path, flow, lane_changes=False)
                    lay.add(main_path, s, flow, d, _vehicle_size(rng))
        lay.traffic(
            main, max(0, sc.traffic - 3), rng, main_path.at(s_merge)[0], flow, (10.0, 120.0)
        )
    elif sc.name == "overtake":
        stopped = bool(rng.uniform() < 0.5)
        speed = 0.0 if stopped else float(rng.uniform(2.0, 4.0))
        s_obs = start + float(rng.uniform(45.0, 75.0))
        lay.add(
            route_path,
            s_obs,
            speed,
            Driver(Path(town, lanes), speed, lane_changes=False),
            _vehicle_size(rng),
            static=stopped,
        )
        left = town.neighbour(route_path.lanelet_at(start), ego_xy, +1)
        if left >= 0:
            lay.traffic(straight_on(town, left, 400.0), sc.traffic, rng, ego_xy, v0, (-50.0, 120.0))
    elif sc.name == "cut_in":
        left = town.neighbour(route_path.lanelet_at(start), ego_xy, +1)
        side_lanes = straight_on(town, left, 400.0)
        side = Path(town, side_lanes)
        s_side, _, _ = side.project(ego_xy)
        fast = v0 + float(rng.uniform(3.0, 5.0))
        behind = float(rng.uniform(5.0, 15.0))
        cutter = Driver(side, fast, lane_changes=False)
        cutter.cut_in = (float(rng.uniform(6.0, 12.0)), -1, float(rng.uniform(0.3, 0.6)) * v0)
        lay.add(side, s_side - behind, fast, cutter, _vehicle_size(rng))
        # the lane beside is clear far enough ahead for the cut-in vehicle to pass the ego
        lay.traffic(side_lanes, sc.traffic, rng, ego_xy, v0 * 1.3, (110.0, 200.0))
        lay.traffic(lanes, 1, rng, ego_xy, v0 * 1.1, (80.0, 130.0))
    elif sc.name == "give_way":
        back = Path(town, back_from(town, lanes[0], 80.0) + lanes[1:])
        s_back, _, _ = back.project(ego_xy)
        fast = v0 + float(rng.uniform(6.0, 9.0))
        rescue = Driver(back, fast, lane_changes=False, emergency=True)
        lay.add(back, s_back - float(rng.uniform(35.0, 50.0)), fast, rescue, (5.5, 2.1))
        left = town.neighbour(route_path.lanelet_at(start), ego_xy, +1)
        lay.traffic(straight_on(town, left, 400.0), sc.traffic, rng, ego_xy, v0, (60.0, 200.0))
    elif sc.name == "traffic_light":
        lay.traffic(lanes, 2, rng, ego_xy, v0, (20.0, 60.0))
        left = town.neighbour(route_path.lanelet_at(start), ego_xy, +1)
        if left >= 0:
            lay.traffic(
                straight_on(town, left, 300.0), sc.traffic - 2, rng, ego_xy, v0, (-30.0, 60.0)
            )
    world = CarlaWorld(
        town=town,
        scenario=sc.name,
        seed=int(seed),
        xy=np.array(lay.xy, dtype=np.float64),
        yaw=np.array(lay.yaw, dtype=np.float64),
        v=np.array(lay.v, dtype=np.float64),
        size=np.array(lay.size, dtype=np.float64),
        static=np.array(lay.static, dtype=bool),
        drivers=lay.drivers,
        route=_trim(route_path, end),
        route_length=0.0,
        lights=light_controller(town, rng),
    )
    world.route_length = world.route.length - world.route_s
    if sc.name == "traffic_light" and world.lights is not None:
        # the ego's light turns green between 4 s before and 4 s after the ego could
        # reach the stop line: green on arrival, or red and a wait of up to about 4 s
        arrive = (site.key - start) / max(v0, 1.0)
        _green_at(world.lights, str(site.other), arrive + float(rng.uniform(-4.0, 4.0)))
    return world


def _green_at(lights: Any, actor: str, at: float) -> None:
    """Put light ``actor``'s state machine where the light turns green ``at`` s from now.

    A negative ``at``: it turned green that long ago (and may be yellow or red again by
    now). The town's other state machines keep their phases.
    """
    for k, fsm in enumerate(lights.traffic_fsms):
        states = fsm.states  # a state's index in the list is its sequence number
        greens = [i for i, st in enumerate(states) if _is_green(st, actor)]
        if not greens:
            continue
        i = greens[0]
        if at > 0:  # before the green: walk back through the states before it
            back = at
            while True:
                i = next(j for j, st in enumerate(states) if st.next_state == i)
                if back <= states[i].duration:
                    remaining = back
                    break
                back -= states[i].duration
        else:  # since the green began: walk forward
            elapsed = -at
            while elapsed >= states[i].duration:
                elapsed -= states[i].duration
                i = states[i].next_state
            remaining = states[i].duration - elapsed
        machines = [
            [m.current_state.sequence_number, m.time_remaining] for m in lights.traffic_fsms
        ]
        machines[k] = [i, remaining]
        lights.set_to(machines)
        return


def _is_green(state: Any, actor: str) -> bool:
    light = state.actor_states.get(actor)
    return light is not None and light.name == "green"


def _trim(path: Path, end: float) -> Path:
    """``path`` cut at arc length ``end`` (a new path over the same lanelets)."""
    out = Path(path.town, path.lanelets)
    keep = out.s <= end
    out.xy, out.s, out.yaw, out.lanelet = (
        out.xy[keep],
        out.s[keep],
        out.yaw[keep],
        out.lanelet[keep],
    )
    return out
