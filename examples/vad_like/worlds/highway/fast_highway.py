"""Exact, faster replacements for highway-env's hottest small-vector functions.

highway-env computes every lane coordinate, lane test, collision pre-check and clip on
2-vectors and scalars through numpy, whose per-call overhead (1-4 us) is most of a
simulation step: in a highway episode (26 vehicles) ``StraightLane.local_coordinates``
alone is called about 1,000 times per step, mostly from ``Road.neighbour_vehicles``.

:func:`install` swaps in plain-Python versions that perform **the same IEEE-754 double
operations in the same order** (subtractions, products, one sum, ``abs``, comparisons, a
correctly rounded square root; no transcendental function is replaced, so no libm-vs-numpy
difference can enter), so every episode is bit-for-bit the one stock highway-env gives
(``tests/examples/test_vad_like_fast_highway.py`` checks whole episodes of every scenario
with and without, expert and closed loop). Measured on a 2-core AMD EPYC (Zen 3), one
thread, highway-env 1.12.2: the clean expert's 20 s episodes take about half the time
(``python -m examples.vad_like.worlds.highway.compare_fast`` prints the comparison).

Replaced (each keeps its signature, return values and return types where anything could
depend on them):

* ``StraightLane.local_coordinates``: the two dot products with the lane's direction
  vectors, from the lane's parameters cached as Python floats on first use (a lane's
  geometry never changes after construction);
* ``AbstractLane.on_lane``: ``abs`` instead of ``np.abs`` of a float;
* ``RoadObject._is_colliding``: the bounding-circle pre-check as ``sqrt(dx*dx + dy*dy)``
  (``np.linalg.norm`` of a 2-vector computes exactly this); the polygon test is unchanged;
* ``Road.neighbour_vehicles``: the same loop with the coordinate and lane tests inlined
  for straight search lanes (versions over all objects or pairs at once in numpy were
  slower at these sizes);
* ``RoadNetwork.get_closest_lane_index`` (every vehicle, every step) and
  ``StraightLane.distance_with_heading``: the same loop and sums, ``wrap_to_pi`` as float
  arithmetic (Python's float ``%`` is numpy's float64 ``%``), argmin's tie and NaN rules;
* ``Road.step``: the collision pre-check of every pair inlined, so only pairs whose
  bounding circles meet reach ``handle_collisions`` (the others return there without any
  side effect);
* ``np.clip`` of a float between two scalars in ``highway_env.vehicle.{behavior,
  controller, kinematics}``: ``max``/``min`` (numpy's clip is ``minimum(maximum(x, lo),
  hi)``), returned as ``np.float64`` as before; every other call goes to numpy.

The installed highway-env version is checked: on any other version than the one these
copies were written against, :func:`install` does nothing (and says so once), so a
changed upstream function is never silently replaced by a stale copy.
"""

from __future__ import annotations

import math
import types
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, ClassVar

import highway_env
import numpy as np
from highway_env.road import road as _road
from highway_env.road.lane import AbstractLane, StraightLane
from highway_env.vehicle import behavior as _behavior
from highway_env.vehicle import controller as _controller
from highway_env.vehicle import kinematics as _kinematics
from highway_env.vehicle import objects as _objects
from highway_env.vehicle.objects import Landmark

__all__ = ["SUPPORTED_VERSIONS", "disabled", "install", "installed", "uninstall"]

SUPPORTED_VERSIONS = ("1.12.2",)
"""highway-env releases whose functions the replacements copy."""


def _lane_params(lane: Any) -> tuple[float, ...]:
    # (start x, y, direction x, y, lateral direction x, y, heading, length) as Python floats
    try:
        return lane._pgs_fast  # type: ignore[no-any-return]
    except AttributeError:
        s, d, lat = lane.start, lane.direction, lane.direction_lateral
        p = (float(s[0]), float(s[1]), float(d[0]), float(d[1]), float(lat[0]), float(lat[1]))
        lane._pgs_fast = (*p, float(lane.heading), float(lane.length))
        return lane._pgs_fast  # type: ignore[no-any-return]


def _local_coordinates(self: Any, position: Any) -> tuple[float, float]:
    s0, s1, d0, d1, l0, l1, _, _ = _lane_params(self)
    dx = float(position[0]) - s0
    dy = float(position[1]) - s1
    return dx * d0 + dy * d1, dx * l0 + dy * l1


def _on_lane(
    self: Any,
    position: Any,
    longitudinal: float | None = None,
    lateral: float | None = None,
    margin: float = 0,
) -> bool:
    if longitudinal is None or lateral is None:
        longitudinal, lateral = self.local_coordinates(position)
    return bool(
        abs(lateral) <= self.width_at(longitudinal) / 2 + margin
        and -self.VEHICLE_LENGTH <= longitudinal < self.length + self.VEHICLE_LENGTH
    )


def _is_colliding(self: Any, other: Any, dt: float) -> Any:
    a, b = self.position, other.position
    dx = float(b[0]) - float(a[0])
    dy = float(b[1]) - float(a[1])
    if math.sqrt(dx * dx + dy * dy) > (self.diagonal + other.diagonal) / 2 + self.speed * dt:
        return False, False, np.zeros(2)
    return _objects.utils.are_polygons_intersecting(
        self.polygon(), other.polygon(), self.velocity * dt, other.velocity * dt
    )


def _search_lanes(self: Any, lane: Any, lane_index: Any) -> list[tuple[Any, float]]:
    # Road.neighbour_vehicles (1.12.2): the lane and, when enabled, its connected lanes.
    lanes_offsets: list[tuple[Any, float]] = [(lane, 0)]
    if self.neighbour_vehicles_connected_lanes:
        _from, _to, _id = lane_index
        for next_lanes in self.network.graph.get(_to, {}).values():
            if _id < len(next_lanes):
                lanes_offsets.append((next_lanes[_id], lane.length))
            elif next_lanes:
                lanes_offsets.append((next_lanes[0], lane.length))
        for to_dict in self.network.graph.values():
            if _from in to_dict:
                prev_lanes = to_dict[_from]
                if _id < len(prev_lanes):
                    prev_lane = prev_lanes[_id]
                elif prev_lanes:
                    prev_lane = prev_lanes[0]
                else:
                    continue
                lanes_offsets.append((prev_lane, -prev_lane.length))
    return lanes_offsets


def _neighbour_vehicles(self: Any, vehicle: Any, lane_index: Any = None) -> tuple[Any, Any]:
    # Road.neighbour_vehicles (1.12.2), with the lane coordinates and the on-lane test
    # (margin 1 m) of every object inlined for straight search lanes.
    lane_index = lane_index or vehicle.lane_index
    if not lane_index:
        return None, None
    lane = self.network.get_lane(lane_index)
    s = lane.local_coordinates(vehicle.position)[0]
    s_front = s_rear = None
    v_front = v_rear = None
    search = []
    for search_lane, offset in _search_lanes(self, lane, lane_index):
        if type(search_lane) is StraightLane and StraightLane.on_lane is _on_lane:
            half = search_lane.width / 2 + 1
            begin = -search_lane.VEHICLE_LENGTH
            end = search_lane.length + search_lane.VEHICLE_LENGTH
            search.append((search_lane, offset, _lane_params(search_lane), half, begin, end))
        else:
            search.append((search_lane, offset, None, 0.0, 0.0, 0.0))
    for v in self.vehicles + self.objects:
        if v is vehicle or isinstance(v, Landmark):
            continue
        position = v.position
        px = float(position[0])
        py = float(position[1])
        for search_lane, offset, params, half, begin, end in search:
            if params is not None:
                s0, s1, d0, d1, l0, l1, _, _ = params
                dx = px - s0
                dy = py - s1
                s_v = dx * d0 + dy * d1
                if not (abs(dx * l0 + dy * l1) <= half and begin <= s_v < end):
                    continue
            else:
                s_v, lat_v = search_lane.local_coordinates(position)
                if not search_lane.on_lane(position, s_v, lat_v, margin=1):
                    continue
            s_v += offset
            if s <= s_v and (s_front is None or s_v <= s_front):
                s_front = s_v
                v_front = v
            if s_v < s and (s_rear is None or s_v > s_rear):
                s_rear = s_v
                v_rear = v
            break
    return v_front, v_rear


_TWO_PI = 2 * math.pi


def _distance_with_heading(
    self: Any, position: Any, heading: float | None, heading_weight: float = 1.0
) -> Any:
    # AbstractLane.distance_with_heading (1.12.2) for a StraightLane, whose heading_at is
    # its constant heading; wrap_to_pi as Python float arithmetic (the same IEEE
    # operations as numpy's on float64 scalars, % included).
    if type(self) is not StraightLane:  # a subclass (SineLane): its own heading_at
        return AbstractLane.distance_with_heading(self, position, heading, heading_weight)
    if heading is None:
        return self.distance(position)
    s0, s1, d0, d1, l0, l1, lane_heading, length = _lane_params(self)
    dx = float(position[0]) - s0
    dy = float(position[1]) - s1
    s = dx * d0 + dy * d1
    r = dx * l0 + dy * l1
    angle = abs(((heading - lane_heading + math.pi) % _TWO_PI) - math.pi)
    return abs(r) + max(s - length, 0) + max(0 - s, 0) + heading_weight * angle


def _get_closest_lane_index(self: Any, position: Any, heading: float | None = None) -> Any:
    # RoadNetwork.get_closest_lane_index (1.12.2): the first lane of smallest distance, as
    # np.argmin over the same list (a NaN distance, argmin's minimum, wins at once).
    best_index, best = None, math.inf
    for _from, to_dict in self.graph.items():
        for _to, lanes in to_dict.items():
            for _id, lane in enumerate(lanes):
                d = lane.distance_with_heading(position, heading)
                if d != d:  # NaN
                    return (_from, _to, _id)
                if best_index is None or d < best:
                    best_index, best = (_from, _to, _id), d
    if best_index is None:
        raise ValueError("attempt to get argmin of an empty sequence")
    return best_index


def _road_step(self: Any, dt: float) -> None:
    # Road.step (1.12.2), with _is_colliding's bounding-circle pre-check inlined: a pair
    # that fails it makes handle_collisions return without any side effect, so only the
    # other pairs are handed to it (in the same order).
    for vehicle in self.vehicles:
        vehicle.step(dt)
    vehicles, objects = self.vehicles, self.objects
    stock = all(_stock_collisions(type(v)) for v in vehicles) and all(
        _stock_collisions(type(o)) for o in objects
    )
    for i, vehicle in enumerate(vehicles):
        others = vehicles[i + 1 :] + objects
        if not stock:
            for other in others:
                vehicle.handle_collisions(other, dt)
            continue
        px, py = float(vehicle.position[0]), float(vehicle.position[1])
        diagonal, reach = vehicle.diagonal, vehicle.speed * dt
        for other in others:
            q = other.position
            dx = float(q[0]) - px
            dy = float(q[1]) - py
            if math.sqrt(dx * dx + dy * dy) > (diagonal + other.diagonal) / 2 + reach:
                continue
            vehicle.handle_collisions(other, dt)


def _stock_collisions(cls: type) -> bool:
    return (
        cls.handle_collisions is _objects.RoadObject.handle_collisions  # type: ignore[attr-defined]
        and cls._is_colliding is _is_colliding  # type: ignore[attr-defined]
    )


def _fast_clip(a: Any, a_min: Any, a_max: Any, *args: Any, **kwargs: Any) -> Any:
    if (
        not args
        and not kwargs
        and type(a) in (float, np.float64)
        and type(a_min) in (int, float, np.float64)
        and type(a_max) in (int, float, np.float64)
        and a_min <= a_max
    ):
        return np.float64(min(max(a, a_min), a_max))
    return np.clip(a, a_min, a_max, *args, **kwargs)


def _numpy_with_fast_clip() -> types.ModuleType:
    shim = types.ModuleType("numpy")
    shim.__dict__.update(np.__dict__)
    shim.clip = _fast_clip  # type: ignore[attr-defined]
    return shim


_CLIP_MODULES = (_behavior, _controller, _kinematics)
_PATCHES: tuple[tuple[Any, str, Any], ...] = (
    (StraightLane, "local_coordinates", _local_coordinates),
    (AbstractLane, "on_lane", _on_lane),
    (_objects.RoadObject, "_is_colliding", _is_colliding),
    (_road.Road, "neighbour_vehicles", _neighbour_vehicles),
    (_road.Road, "step", _road_step),
    (_road.RoadNetwork, "get_closest_lane_index", _get_closest_lane_index),
    (StraightLane, "distance_with_heading", _distance_with_heading),
)


class _State:
    originals: ClassVar[dict[tuple[int, str], Any]] = {}
    numpy_modules: ClassVar[dict[str, Any]] = {}
    warned = False
    suppressed = 0  # > 0 inside disabled(): install() (e.g. from make_env) does nothing


def installed() -> bool:
    """Whether the replacements are in place."""
    return bool(_State.originals)


def install() -> bool:
    """Put the replacements in place (idempotent); returns whether they are.

    Does nothing on a highway-env version outside :data:`SUPPORTED_VERSIONS` (with one
    warning), so a changed upstream function is never replaced by a stale copy.
    """
    if installed():
        return True
    if _State.suppressed:
        return False
    version = getattr(highway_env, "__version__", None)
    if version is None:
        from importlib.metadata import version as _version

        version = _version("highway-env")
    if version not in SUPPORTED_VERSIONS:
        if not _State.warned:
            _State.warned = True
            warnings.warn(
                f"examples.vad_like.worlds.highway.fast_highway: highway-env {version} is not "
                f"one of {SUPPORTED_VERSIONS}; running stock highway-env (slower, same results)",
                RuntimeWarning,
                stacklevel=2,
            )
        return False
    for owner, name, fn in _PATCHES:
        # None: the class inherits the attribute (uninstall deletes the override)
        _State.originals[(id(owner), name)] = owner.__dict__.get(name)
        setattr(owner, name, fn)
    shim = _numpy_with_fast_clip()
    for module in _CLIP_MODULES:
        _State.numpy_modules[module.__name__] = module.np
        module.np = shim  # type: ignore[attr-defined]
    return True


def uninstall() -> None:
    """Restore stock highway-env."""
    for owner, name, _ in _PATCHES:
        key = (id(owner), name)
        if key not in _State.originals:
            continue
        original = _State.originals.pop(key)
        if original is None:
            delattr(owner, name)
        else:
            setattr(owner, name, original)
    for module in _CLIP_MODULES:
        original = _State.numpy_modules.pop(module.__name__, None)
        if original is not None:
            module.np = original  # type: ignore[attr-defined]


@contextmanager
def disabled() -> Iterator[None]:
    """Run a block on stock highway-env (for A/B checks); restores the previous state.

    Inside the block :func:`install` does nothing, so environments built there (by
    :func:`.sim.make_env`, which installs) run stock highway-env too.
    """
    was = installed()
    uninstall()
    _State.suppressed += 1
    try:
        yield
    finally:
        _State.suppressed -= 1
        if was:
            install()
