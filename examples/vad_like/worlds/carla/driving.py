"""The CARLA world's driver: one model for the expert ego and for every traffic vehicle.

A driver follows a :class:`Path` (consecutive lanelets' centerlines, 1 m apart, CARLA
frame) and decides, every simulation step (0.1 s):

* **car following** -- IDM (Treiber, Hennecke & Helbing 2000) behind the nearest vehicle
  whose box reaches into its lane ahead (so a vehicle cutting in counts as soon as it
  overlaps the lane), sensed within :data:`SENSING_RANGE`;
* **stopping** -- IDM towards a standing obstacle at a stop line whose traffic light is
  red (or yellow, when it can still stop at a comfortable deceleration), at the end of
  its path, and behind a higher-priority vehicle it must give way to at a merge;
* **giving way** -- at a merge (two lanelets ending in the same successor), the driver
  on the lower-priority branch (a yield sign, else the one turning more) treats every
  vehicle on the other branch that will reach the merge point before it plus a time gap
  as a leader placed at its own distance to the merge point;
* **lane changes with gap acceptance** (MOBIL's safety and incentive criteria, Kesting,
  Treiber & Helbing 2007): to pass a slow or stopped leader, and back once past it; and
  (safety criterion only) out of the way of an emergency vehicle coming up behind in its
  lane, and back once it has passed;
* **lateral control** -- pure pursuit of the path, shifted sideways by the executed
  :class:`examples.vad_like.noise.ExpertNoise` offset (a wobble and a drift outwards in
  turns), so the noise is driven and shows in later frames' inputs.

Each decision reads only what the planner's perception would show (vehicles within
:data:`SENSING_RANGE`, the map, the light states), so the expert's choices have their
causes among the planner's inputs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ...noise import ExpertNoise, executed_offset
from .town import Town, left_normal, wrap

__all__ = [
    "SENSING_RANGE",
    "Driver",
    "DriverParams",
    "Path",
    "idm_accel",
    "to_vehicle_frame",
]

SENSING_RANGE = 60.0
"""How far a driver sees other vehicles, metres (the perception's agent range)."""


def to_vehicle_frame(xy: np.ndarray, pos: np.ndarray, yaw: float) -> np.ndarray:
    """CARLA points to a vehicle's right-handed frame (x forward, y left).

    The same conversion as :func:`pgs_supervision.adapters.carla_to_library` (mirror y,
    translate, rotate by minus the heading), in numpy for one vehicle.

    Shape:
        xy (..., 2), pos (2,) -> (..., 2)
    """
    d = np.asarray(xy, dtype=np.float64) - np.asarray(pos, dtype=np.float64)
    dx, dy = d[..., 0], -d[..., 1]
    h = -float(yaw)
    c, s = math.cos(h), math.sin(h)
    return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)


class Path:
    """A polyline through consecutive lanelets, about 1 m between points (CARLA frame).

    Attributes:
        lanelets: the lanelets in driving order.
        xy: (M, 2) points; s: (M,) arc length; yaw: (M,) CARLA direction at each point;
        lanelet: (M,) the lanelet of each point.
        cache: what the world derives from the path once (its stop lines, its merges).
    """

    def __init__(self, town: Town, lanelets: list[int]) -> None:
        self.town = town
        self.lanelets = list(lanelets)
        self.cache: dict[str, Any] = {}
        parts, owner = [], []
        for k, i in enumerate(self.lanelets):
            c = town.centerlines[i]
            if k > 0 and len(parts) and np.linalg.norm(c[0] - parts[-1][-1]) < 0.3:
                c = c[1:]
            parts.append(c)
            owner.append(np.full(len(c), i))
        self.xy = np.concatenate(parts)
        self.lanelet = np.concatenate(owner)
        seg = np.linalg.norm(np.diff(self.xy, axis=0), axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(seg)])
        d = np.diff(self.xy, axis=0)
        yaw = np.arctan2(d[:, 1], d[:, 0])
        self.yaw = np.concatenate([yaw, yaw[-1:]])

    @property
    def length(self) -> float:
        """Arc length, metres."""
        return float(self.s[-1])

    def project(self, xy: np.ndarray, hint: int | None = None) -> tuple[float, float, int]:
        """(arc length, lateral offset left-positive, nearest point) of ``xy``.

        With ``hint`` (the point index of the last projection) only points from 5 behind
        to 40 ahead are searched, so progress is monotone along loops and overlaps.
        """
        lo, hi = (0, len(self.xy)) if hint is None else (max(0, hint - 5), hint + 40)
        pts = self.xy[lo:hi]
        k = lo + int(np.argmin(((pts - xy) ** 2).sum(-1)))
        j = min(k, len(self.xy) - 2)
        a, b = self.xy[j], self.xy[j + 1]
        ab = b - a
        t = float(np.clip(np.dot(xy - a, ab) / max(float(np.dot(ab, ab)), 1e-12), -1.0, 2.0))
        if j > 0 and t < 0:  # before this segment: the previous one
            j -= 1
            a, b = self.xy[j], self.xy[j + 1]
            ab = b - a
            t = float(np.clip(np.dot(xy - a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0, 1))
        s = float(self.s[j] + t * np.linalg.norm(ab))
        lat = float(np.dot(xy - (a + t * ab), left_normal(self.yaw[j])))
        return s, lat, k

    def project_many(self, xy: np.ndarray, s0: float, ahead: float) -> tuple[np.ndarray, ...]:
        """(arc length, lateral offset, yaw there) of points near the path.

        Only the path from ``s0 - 10`` to ``s0 + ahead`` is searched.

        Shape:
            xy (N, 2) -> three (N,) arrays
        """
        lo = int(np.searchsorted(self.s, s0 - 10.0))
        hi = int(np.searchsorted(self.s, s0 + ahead)) + 2
        pts = self.xy[lo:hi]
        d2 = ((xy[:, None] - pts[None]) ** 2).sum(-1)
        k = lo + d2.argmin(axis=1)
        j = np.minimum(k, len(self.xy) - 2)
        a, b = self.xy[j], self.xy[j + 1]
        ab = b - a
        t = np.clip(((xy - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
        foot = a + t[:, None] * ab
        s = self.s[j] + t * np.linalg.norm(ab, axis=1)
        lat = ((xy - foot) * left_normal(self.yaw[j])).sum(-1)
        return s, lat, self.yaw[j]

    def at(self, s: float) -> tuple[np.ndarray, float]:
        """The point and direction at arc length ``s`` (extrapolated past the end)."""
        if s >= self.s[-1]:
            yaw = float(self.yaw[-1])
            return self.xy[-1] + (s - self.s[-1]) * np.array([math.cos(yaw), math.sin(yaw)]), yaw
        s = max(float(s), 0.0)
        j = min(int(np.searchsorted(self.s, s, side="right")) - 1, len(self.xy) - 2)
        f = (s - self.s[j]) / max(self.s[j + 1] - self.s[j], 1e-9)
        return self.xy[j] + f * (self.xy[j + 1] - self.xy[j]), float(self.yaw[j])

    def lanelet_at(self, s: float) -> int:
        """The lanelet at arc length ``s``."""
        j = int(np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.xy) - 1))
        return int(self.lanelet[j])

    def start_of(self, lanelet: int) -> float | None:
        """Arc length where ``lanelet`` begins on the path (None: not on it)."""
        hit = np.flatnonzero(self.lanelet == lanelet)
        return float(self.s[hit[0]]) if len(hit) else None

    def end_of(self, lanelet: int) -> float | None:
        """Arc length where ``lanelet`` ends on the path (None: not on it)."""
        hit = np.flatnonzero(self.lanelet == lanelet)
        return float(self.s[min(hit[-1] + 1, len(self.s) - 1)]) if len(hit) else None


def idm_accel(v: float, v0: float, gap: float, dv: float, p: DriverParams) -> float:
    """IDM acceleration, m/s^2: free road term and interaction with a leader.

    Args:
        v: own speed, m/s.
        v0: desired speed, m/s.
        gap: bumper-to-bumper distance to the leader, metres (inf: none).
        dv: own speed minus the leader's, m/s.
        p: the driver's parameters.
    """
    free = 1.0 - (max(v, 0.0) / max(v0, 0.1)) ** p.delta
    if not math.isfinite(gap):
        return p.a_max * free
    s_star = p.s0 + max(0.0, v * p.headway + v * dv / (2.0 * math.sqrt(p.a_max * p.b_comf)))
    return p.a_max * (free - (s_star / max(gap, 0.1)) ** 2)


@dataclass(frozen=True)
class DriverParams:
    """IDM, gap acceptance and control parameters of a driver.

    Attributes:
        a_max: IDM maximum acceleration, m/s^2.
        b_comf: IDM comfortable deceleration, m/s^2 (also: a yellow light is run only
            when stopping would need more).
        b_max: the hardest braking, m/s^2.
        headway: IDM time headway, s.
        s0: IDM standstill gap, metres.
        delta: IDM acceleration exponent.
        b_safe: MOBIL: the new follower may be made to brake at most this hard, m/s^2.
        gain: MOBIL: the acceleration a lane change must gain, m/s^2.
        slow: a leader slower than this fraction of the desired speed is passed.
        merge_gap: a vehicle on the priority branch counts as in the way at a merge when
            it reaches the merge point less than this many seconds after the driver.
    """

    a_max: float = 1.8
    b_comf: float = 3.0
    b_max: float = 8.0
    headway: float = 1.3
    s0: float = 2.5
    delta: float = 4.0
    b_safe: float = 2.5
    gain: float = 0.3
    slow: float = 0.6
    merge_gap: float = 2.5


@dataclass
class Driver:
    """One vehicle's driver: its path, desired speed, noise and lane-change state.

    Attributes:
        path: the lanes it drives along now.
        v0: desired speed, m/s.
        params: IDM and gap-acceptance parameters.
        noise: the executed noise (clean for traffic).
        phase: the noise's phase, rad.
        lane_changes: may change lanes to pass slow vehicles.
        hint: point index of its last projection on ``path``.
        home: the path it left to pass a vehicle (it returns there), or None.
        passing: the vehicle index it is passing, or -1.
        changed_at: time of its last lane change, s.
        cut_in: a scripted cut-in: (gap ahead of the ego, m; side; target speed m/s): it
            changes lanes, whatever the gaps, once that far ahead of the ego, or None.
        hard_brake: brakes hard down to ``v0`` (after a cut-in).
        s, lat: its arc length and lateral offset (left positive) on ``path``.
        leader: the vehicle it followed at its last decision (-1: none); a driver does
            not give way at a merge to a vehicle that follows it.
        emergency: an emergency vehicle (it ignores lights; others make way for it).
        yielding: the driver left its lane to let the vehicle ``passing`` go by.
    """

    path: Path
    v0: float
    params: DriverParams = field(default_factory=DriverParams)
    noise: ExpertNoise = field(default_factory=ExpertNoise)
    phase: float = 0.0
    lane_changes: bool = True
    hint: int = 0
    home: Path | None = None
    passing: int = -1
    changed_at: float = -1e9
    cut_in: tuple[float, int, float] | None = None
    hard_brake: bool = False
    s: float = 0.0
    lat: float = 0.0
    leader: int = -1
    emergency: bool = False
    yielding: bool = False

    def offset(self, time: float, speed: float) -> float:
        """The executed noise offset now, metres, positive = left of travel."""
        if self.noise.clean:
            return 0.0
        _, yaw_now = self.path.at(self.s)
        _, yaw_ahead = self.path.at(self.s + max(speed, 1.0) * self.noise.drift_lookahead)
        dheading = -float(wrap(yaw_ahead - yaw_now))  # counter-clockwise positive
        return executed_offset(self.noise, time, self.phase, dheading)

    def steer(self, pos: np.ndarray, yaw: float, speed: float, lr: float, offset: float) -> float:
        """Pure pursuit of the path shifted by ``offset``: the slip angle beta, rad.

        Positive beta turns left (the library's convention; the bicycle model of the
        CARLA world flips it for the left-handed frame).
        """
        look = float(np.clip(0.9 * speed + 4.0, 5.0, 25.0))
        target, tyaw = self.path.at(self.s + look)
        target = target + offset * left_normal(tyaw)
        local = to_vehicle_frame(target, pos, yaw)
        dist2 = max(float((local**2).sum()), 1.0)
        curvature = 2.0 * float(local[1]) / dist2
        return float(np.clip(math.asin(float(np.clip(lr * curvature, -0.95, 0.95))), -0.6, 0.6))
