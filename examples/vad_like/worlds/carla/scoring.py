"""Bench2Drive's route score of one CARLA-world episode: Driving Score and success.

Bench2Drive scores a route as the CARLA leaderboard 2.0 does
(``leaderboard/utils/statistics_manager.py``)::

    Driving Score = route completion (%) x infraction penalty
    infraction penalty = product over infraction events of their factor
                         x (1 - percentage of the route driven outside its lanes / 100)

with the factors (:data:`PENALTIES`) collision with a pedestrian 0.50, with a vehicle 0.60,
with the static layout 0.65, red light 0.70, stop sign 0.80, scenario timeout 0.70, not
yielding to an emergency vehicle 0.70 (the minimum-speed infraction is recorded but unused
in Bench2Drive). A route is *successful* (Bench2Drive's ``merge_route_json.py``) when its
end is reached and it has no infraction other than the minimum-speed one.

What this world can produce: collisions with vehicles (moving or parked: both are
vehicles in CARLA), red lights, not yielding to an emergency vehicle, driving outside the
lanes. It has no pedestrians, no static layout to hit, no stop signs on its routes and no
scenario timeouts, so those factors never apply here (they are listed for completeness).

Counting (:func:`route_score`): a collision event is a step where the ego touches a
vehicle it did not touch in the step before (each new partner counts, as CARLA's
collision test does per other actor); a red light is a step in which the ego's centre
crosses a stop line whose light is red; the outside percentage is the distance the ego
travelled while outside its lanes over the route's length; not yielding is one event
when the ego held an emergency vehicle up (it followed the ego at under 80 % of its
desired speed) for :data:`BLOCKING_LIMIT` seconds or more in all.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

__all__ = ["BLOCKING_LIMIT", "PENALTIES", "RouteScore", "route_score"]

BLOCKING_LIMIT = 2.0
"""Seconds of holding up an emergency vehicle that make a yield infraction."""

PENALTIES: dict[str, float] = {
    "collisions_pedestrian": 0.50,
    "collisions_vehicle": 0.60,
    "collisions_layout": 0.65,
    "red_light": 0.70,
    "stop_infraction": 0.80,
    "scenario_timeouts": 0.70,
    "yield_emergency_vehicle_infractions": 0.70,
}
"""Bench2Drive's (CARLA leaderboard 2.0's) factor per infraction event."""


@dataclass(frozen=True)
class RouteScore:
    """One route's Bench2Drive score.

    Attributes:
        route_completion: percent of the route's length driven, in [0, 100] (100 when its
            end is reached).
        infraction_penalty: the product of the factors, in [0, 1].
        driving_score: ``route_completion * infraction_penalty``.
        infractions: events per kind (the keys of :data:`PENALTIES` that occurred, and
            ``outside_route_lanes`` as a percentage of the route).
        completed: the route's end was reached.
        success: completed and no infraction.
    """

    route_completion: float
    infraction_penalty: float
    driving_score: float
    infractions: dict[str, float]
    completed: bool
    success: bool


def route_score(
    *,
    route_length: float,
    progress: float,
    completed: bool,
    partners: Sequence[frozenset[int]],
    red_light: Sequence[bool],
    outside_distance: float,
    blocked_s: float = 0.0,
) -> RouteScore:
    """Score one route (see the module docstring).

    Args:
        route_length: the route's length, metres (> 0).
        progress: the distance driven along the route, metres.
        completed: the route's end was reached.
        partners: per step, the vehicles the ego's box overlaps.
        red_light: per step, the ego crossed a red light's stop line.
        outside_distance: metres travelled while outside the lanes.
        blocked_s: seconds the ego held up an emergency vehicle.

    Returns:
        :class:`RouteScore`.
    """
    if not route_length > 0:
        raise ValueError(f"`route_length` must be > 0, got {route_length}")
    collisions = 0
    before: frozenset[int] = frozenset()
    for now in partners:
        collisions += len(now - before)
        before = now
    reds = int(sum(bool(r) for r in red_light))
    outside = min(100.0, 100.0 * max(0.0, outside_distance) / route_length)
    rc = 100.0 if completed else min(100.0, max(0.0, 100.0 * progress / route_length))
    yields = int(blocked_s >= BLOCKING_LIMIT)
    penalty = PENALTIES["collisions_vehicle"] ** collisions * PENALTIES["red_light"] ** reds
    penalty *= PENALTIES["yield_emergency_vehicle_infractions"] ** yields
    penalty *= 1.0 - outside / 100.0
    infractions: dict[str, float] = {}
    if collisions:
        infractions["collisions_vehicle"] = collisions
    if reds:
        infractions["red_light"] = reds
    if yields:
        infractions["yield_emergency_vehicle_infractions"] = yields
    if outside > 0:
        infractions["outside_route_lanes"] = outside
    return RouteScore(
        route_completion=rc,
        infraction_penalty=penalty,
        driving_score=rc * penalty,
        infractions=infractions,
        completed=bool(completed),
        success=bool(completed and not infractions),
    )
