"""Trajectory followers that turn a planned ego trajectory into highway-env actions.

The reference planner outputs ``T`` future ego positions (by default ``T = 6`` at 0.5 s
spacing) in the ego frame of the current step::

          y (left)
          ^
          |     o  o  o      planned waypoints plan_xy[t] = (x_t, y_t), metres
          |  o
          +-------------> x (forward)
         ego (origin, heading 0)

A follower maps ``plan_xy`` and the current speed to a longitudinal acceleration
(m/s^2) and a front-wheel steering angle (rad, positive turns towards +y, i.e. the
heading increases counter-clockwise, as in highway-env's kinematic model).
:func:`to_env_action` normalises these to highway-env's ``ContinuousAction``
``[acceleration, steering]`` in ``[-1, 1]`` (highway-env 1.12 maps ``[-1, 1]`` linearly
to ``acceleration_range = (-5, 5)`` m/s^2 and ``steering_range = (-pi/4, pi/4)`` rad).

:class:`TrajectoryFollower` (the default) is the Bench2Drive PID controller with the PGS
paper's aim-point rule (appendix "PID Controller Configuration": aim 4.0 m ahead below
6.5 m/s, 10.0 m at and above). Its gains and thresholds are the values in
Bench2DriveZoo/TCP (``TCP/config.py`` of OpenDriveLab/TCP and of
Thinklab-SJTU/Bench2DriveZoo, and the defaults of Bench2DriveZoo's
``team_code/pid_controller.py``):

======================  =========================================  ==========
quantity                meaning                                    value
======================  =========================================  ==========
turn K_P, K_I, K_D, n   lateral PID on the normalised aim angle    0.75, 0.75, 0.3, 40
speed K_P, K_I, K_D, n  longitudinal PID on the speed error (m/s)  5.0, 0.5, 1.0, 40
max_throttle            upper limit of the throttle                0.75
brake_speed             brake when the desired speed is below      0.4 m/s
brake_ratio             brake when speed / desired speed exceeds   1.1
clip_delta              speed error fed to the PID clipped to      [0, 0.25] m/s
aim angle               (angle to the aim point) / 90 degrees      in [-2, 2]
desired speed           mean waypoint spacing / 0.5 s              m/s
======================  =========================================  ==========

The PID is the Bench2Drive discrete form: ``u = K_P e + K_I mean(window) + K_D (e_t -
e_{t-1})`` with a window of the last ``n`` errors (initialised with zeros), so the integral
term is a moving average and can never exceed ``K_I * max|e|`` (no windup by
construction). The gains are per control step (CARLA ran them at 20 Hz).

What changes for highway-env (each a documented argument):

- CARLA's steer in ``[-1, 1]`` is a fraction of the vehicle's maximum wheel angle; here the
  clipped turn-PID output is multiplied by ``max_steer`` (default pi/4, highway-env's
  ``steering_range``), so the PID output *is* the normalised steering action.
- CARLA's throttle is not an acceleration. Here ``throttle * throttle_accel`` (default
  5 m/s^2 per unit, so a throttle equals highway-env's normalised acceleration action)
  minus ``coast_decel`` (default 0.5 m/s^2, standing in for the rolling resistance and
  drag that make a CARLA car slow down when coasting; highway-env has none, and without it
  the PID's moving-average term keeps accelerating past the desired speed).
- CARLA's brake is a pedal; here braking commands ``-min(brake_decel, speed / control_dt)``
  so one control period never reverses the car (highway-env allows negative speeds).
- Bench2Drive picks the waypoint whose segment midpoint is nearest in norm to the aim
  distance; here the aim point is interpolated along the polyline ``origin -> plan`` at
  the aim arc length (the paper's rule; a smooth function of the plan). A plan shorter
  than the aim distance aims at its last point.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

__all__ = [
    "ControlInfo",
    "KinematicBicycle",
    "PIDController",
    "PurePursuitFollower",
    "TrajectoryFollower",
    "aim_distance_for_speed",
    "aim_point",
    "desired_speed",
    "to_env_action",
]

#: highway-env 1.12 ``ContinuousAction.ACCELERATION_RANGE`` (m/s^2).
HIGHWAY_ACCELERATION_RANGE: tuple[float, float] = (-5.0, 5.0)
#: highway-env 1.12 ``ContinuousAction.STEERING_RANGE`` (rad).
HIGHWAY_STEERING_RANGE: tuple[float, float] = (-math.pi / 4, math.pi / 4)


def _as_numpy(x: Any, name: str) -> np.ndarray:
    """Convert a numpy array, torch tensor or nested sequence to a float64 array."""
    if hasattr(x, "detach"):  # torch.Tensor without importing torch
        x = x.detach().cpu().numpy()
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"`{name}` must be array-like, got {type(x).__name__}") from exc
    return arr


def _as_plan(plan_xy: Any) -> np.ndarray:
    plan = _as_numpy(plan_xy, "plan_xy")
    if plan.ndim != 2 or plan.shape[-1] != 2:
        raise ValueError(f"`plan_xy` must have shape (T, 2), got {tuple(plan.shape)}")
    return plan


def _as_speed(speed: Any) -> float:
    arr = _as_numpy(speed, "speed")
    if arr.size != 1:
        raise ValueError(f"`speed` must be a scalar, got shape {tuple(arr.shape)}")
    return float(arr.reshape(()))


class PIDController:
    """Discrete PID with a moving-window integral, as in Bench2Drive/TCP.

    ``step(e) = k_p * e + k_i * mean(last n errors) + k_d * (e - previous e)``. The window
    starts filled with zeros (so the first derivative is ``e``, and the integral ramps up
    over ``n`` steps). Because the integral is a mean over a fixed window,
    ``|k_i * integral| <= k_i * max |e|`` over the window: it cannot wind up.

    Args:
        k_p: proportional gain (output units per error unit).
        k_i: gain on the window mean of the error.
        k_d: gain on the per-step difference of the error (per control step, not per
            second: the gains depend on the control rate).
        n: window length in control steps (>= 1).
    """

    def __init__(self, k_p: float = 1.0, k_i: float = 0.0, k_d: float = 0.0, n: int = 20):
        if int(n) < 1:
            raise ValueError(f"`n` must be >= 1, got {n}")
        self.k_p = float(k_p)
        self.k_i = float(k_i)
        self.k_d = float(k_d)
        self.n = int(n)
        self._window = np.zeros(self.n)
        self._head = 0  # index of the most recent error in the ring buffer

    def reset(self) -> None:
        """Clear the error window (all zeros, as at construction)."""
        self._window[:] = 0.0
        self._head = 0

    @property
    def integral(self) -> float:
        """Mean of the error window (the quantity multiplied by ``k_i``)."""
        return float(self._window.mean())

    def step(self, error: float) -> float:
        """Push ``error`` into the window and return the control output."""
        e = float(error)
        previous = self._window[self._head]
        self._head = (self._head + 1) % self.n
        self._window[self._head] = e
        return self.k_p * e + self.k_i * float(self._window.mean()) + self.k_d * (e - previous)

    def __repr__(self) -> str:
        return f"PIDController(k_p={self.k_p}, k_i={self.k_i}, k_d={self.k_d}, n={self.n})"


def aim_distance_for_speed(
    speed: float, *, near: float = 4.0, far: float = 10.0, threshold: float = 6.5
) -> float:
    """The PGS aim-point rule: ``near`` metres below ``threshold`` m/s, ``far`` at or above.

    The paper: 4.0 m "for low-speed scenarios (below 6.5 m/s)", 10.0 m above. At exactly
    6.5 m/s the speed is not below the threshold, so the far aim point is used.
    """
    return float(near) if float(speed) < float(threshold) else float(far)


def aim_point(plan_xy: Any, distance: float) -> np.ndarray:
    """The point at arc length ``distance`` along the polyline ``origin -> plan_xy``.

    Args:
        plan_xy: (T, 2) waypoints in the ego frame, metres (numpy or torch).
        distance: arc length from the ego (origin), metres.

    Returns:
        (2,) the interpolated point; the last waypoint when the polyline is shorter than
        ``distance``; the origin for an empty plan.

    Shape:
        plan_xy (T, 2) -> (2,)
    """
    plan = _as_plan(plan_xy)
    poly = np.concatenate([np.zeros((1, 2)), plan], axis=0)
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=-1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    if plan.shape[0] == 0:
        return np.zeros(2)
    if distance >= cum[-1]:
        return poly[-1].copy()
    # first vertex whose arc length exceeds the distance; the segment before it holds it
    k = int(np.searchsorted(cum, distance, side="right"))
    k = min(max(k, 1), poly.shape[0] - 1)
    length = seg[k - 1]
    w = 0.0 if length <= 0.0 else (distance - cum[k - 1]) / length
    return (1.0 - w) * poly[k - 1] + w * poly[k]


def desired_speed(plan_xy: Any, *, dt: float = 0.5, num_segments: int | None = None) -> float:
    """Target speed implied by the spacing of consecutive waypoints (Bench2Drive/TCP).

    The mean of ``||plan[t+1] - plan[t]|| / dt`` over the first ``num_segments`` segments
    between waypoints (None: all ``T - 1``, as Bench2Drive). A single waypoint uses its
    distance from the ego. Non-finite plans give 0 (a stop).

    Shape:
        plan_xy (T, 2) -> float, m/s
    """
    plan = _as_plan(plan_xy)
    if plan.shape[0] == 0 or not np.isfinite(plan).all():
        return 0.0
    pts = plan if plan.shape[0] >= 2 else np.concatenate([np.zeros((1, 2)), plan], axis=0)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=-1)
    if num_segments is not None:
        if num_segments < 1:
            raise ValueError(f"`num_segments` must be >= 1 or None, got {num_segments}")
        seg = seg[:num_segments]
    return float(seg.mean() / dt)


def to_env_action(
    accel: float,
    steer: float,
    *,
    acceleration_range: tuple[float, float] = HIGHWAY_ACCELERATION_RANGE,
    steering_range: tuple[float, float] = HIGHWAY_STEERING_RANGE,
) -> np.ndarray:
    """Normalise (acceleration m/s^2, steering rad) to highway-env's ``ContinuousAction``.

    The inverse of highway-env's ``lmap([-1, 1] -> range)``, clipped to ``[-1, 1]``.

    Returns:
        (2,) float32 ``[acceleration, steering]`` in ``[-1, 1]``.
    """
    a_lo, a_hi = acceleration_range
    s_lo, s_hi = steering_range
    a = 2.0 * (float(accel) - a_lo) / (a_hi - a_lo) - 1.0
    s = 2.0 * (float(steer) - s_lo) / (s_hi - s_lo) - 1.0
    return np.clip(np.array([a, s], dtype=np.float32), -1.0, 1.0)


class ControlInfo(NamedTuple):
    """Diagnostics of the last control step (for logging and tests).

    Attributes:
        aim: (2,) aim point in the ego frame, metres.
        aim_distance: arc length of the aim point, metres.
        angle: normalised aim angle fed to the lateral controller (angle / 90 degrees).
        desired_speed: target speed from the waypoint spacing, m/s.
        brake: whether the brake rule fired.
        throttle: throttle in [0, max_throttle] (0 when braking).
        steer_normalised: lateral output in [-1, 1].
    """

    aim: np.ndarray
    aim_distance: float
    angle: float
    desired_speed: float
    brake: bool
    throttle: float
    steer_normalised: float


class TrajectoryFollower:
    """Bench2Drive PID trajectory follower with the PGS speed-dependent aim point.

    Each call: the aim point is the point at arc length ``aim_distance_for_speed(speed)``
    along ``origin -> plan``; its angle ``atan2(y, x) / (pi / 2)`` feeds the turn PID, whose
    output clipped to ``[-1, 1]`` times ``max_steer`` is the steering angle. The desired
    speed is the mean waypoint spacing divided by ``plan_dt``; the brake fires when it is
    below ``brake_speed`` or ``speed / desired > brake_ratio``; otherwise the speed PID on
    ``clip(desired - speed, 0, clip_delta)`` gives the throttle in ``[0, max_throttle]``.
    Non-finite plans brake with zero steering.

    Args:
        turn_kp, turn_ki, turn_kd, turn_n: lateral PID (Bench2Drive: 0.75, 0.75, 0.3, 40).
        speed_kp, speed_ki, speed_kd, speed_n: longitudinal PID (5.0, 0.5, 1.0, 40).
        max_throttle: throttle limit (0.75).
        brake_speed: desired speed below which to brake, m/s (0.4).
        brake_ratio: speed / desired speed above which to brake (1.1).
        clip_delta: upper clip of the speed error given to the PID, m/s (0.25).
        aim_near, aim_far: aim distances, metres (PGS: 4.0 and 10.0).
        aim_threshold: speed at which the far aim point takes over, m/s (PGS: 6.5).
        plan_dt: time between waypoints, s (0.5).
        speed_segments: waypoint segments averaged for the desired speed (None: all).
        max_steer: steering angle of a full turn output, rad (pi/4, highway-env's range).
        throttle_accel: acceleration per unit throttle, m/s^2 (5.0).
        coast_decel: deceleration when coasting, m/s^2, subtracted from the throttle's
            acceleration (0.5; stands in for CARLA's drag, absent in highway-env).
        brake_decel: braking deceleration, m/s^2 (5.0, highway-env's full range).
        control_dt: control period, s (0.1); limits braking so the car stops at 0 m/s.
        target_angle_threshold: Bench2Drive uses the route target's angle instead of the
            plan's when ``|angle| <`` this (0.03); only when ``target_xy`` is passed.

    Example:
        >>> follower = TrajectoryFollower()
        >>> plan = np.stack([np.arange(1, 7) * 5.0, np.zeros(6)], axis=-1)  # 10 m/s
        >>> accel, steer = follower(plan, speed=8.0)
        >>> action = to_env_action(accel, steer)
    """

    def __init__(
        self,
        *,
        turn_kp: float = 0.75,
        turn_ki: float = 0.75,
        turn_kd: float = 0.3,
        turn_n: int = 40,
        speed_kp: float = 5.0,
        speed_ki: float = 0.5,
        speed_kd: float = 1.0,
        speed_n: int = 40,
        max_throttle: float = 0.75,
        brake_speed: float = 0.4,
        brake_ratio: float = 1.1,
        clip_delta: float = 0.25,
        aim_near: float = 4.0,
        aim_far: float = 10.0,
        aim_threshold: float = 6.5,
        plan_dt: float = 0.5,
        speed_segments: int | None = None,
        max_steer: float = math.pi / 4,
        throttle_accel: float = 5.0,
        coast_decel: float = 0.5,
        brake_decel: float = 5.0,
        control_dt: float = 0.1,
        target_angle_threshold: float = 0.03,
    ):
        if control_dt <= 0 or plan_dt <= 0:
            raise ValueError(
                f"`control_dt` and `plan_dt` must be > 0, got {control_dt} and {plan_dt}"
            )
        self.turn_controller = PIDController(turn_kp, turn_ki, turn_kd, turn_n)
        self.speed_controller = PIDController(speed_kp, speed_ki, speed_kd, speed_n)
        self.max_throttle = float(max_throttle)
        self.brake_speed = float(brake_speed)
        self.brake_ratio = float(brake_ratio)
        self.clip_delta = float(clip_delta)
        self.aim_near = float(aim_near)
        self.aim_far = float(aim_far)
        self.aim_threshold = float(aim_threshold)
        self.plan_dt = float(plan_dt)
        self.speed_segments = speed_segments
        self.max_steer = float(max_steer)
        self.throttle_accel = float(throttle_accel)
        self.coast_decel = float(coast_decel)
        self.brake_decel = float(brake_decel)
        self.control_dt = float(control_dt)
        self.target_angle_threshold = float(target_angle_threshold)
        self.last: ControlInfo | None = None

    def reset(self) -> None:
        """Clear both PID windows (call at the start of every episode)."""
        self.turn_controller.reset()
        self.speed_controller.reset()
        self.last = None

    def _brake_accel(self, speed: float) -> float:
        return -min(self.brake_decel, speed / self.control_dt)

    def __call__(
        self, plan_xy: Any, speed: Any, *, target_xy: Sequence[float] | None = None
    ) -> tuple[float, float]:
        """One control step.

        Args:
            plan_xy: (T, 2) planned ego positions in the current ego frame, metres.
            speed: current ego speed, m/s.
            target_xy: optional (2,) route target point in the ego frame (Bench2Drive's
                fallback for near-zero plan angles).

        Returns:
            ``(accel, steer)``: acceleration in m/s^2, steering angle in rad (positive
            turns left, towards +y).

        Shape:
            plan_xy (T, 2) -> (float, float)
        """
        plan = _as_plan(plan_xy)
        v = _as_speed(speed)
        if plan.shape[0] == 0 or not np.isfinite(plan).all():
            self.turn_controller.step(0.0)
            self.speed_controller.step(0.0)
            self.last = ControlInfo(np.zeros(2), 0.0, 0.0, 0.0, True, 0.0, 0.0)
            return self._brake_accel(v), 0.0

        dist = aim_distance_for_speed(
            v, near=self.aim_near, far=self.aim_far, threshold=self.aim_threshold
        )
        aim = aim_point(plan, dist)
        norm = float(np.hypot(aim[0], aim[1]))
        angle = math.atan2(aim[1], aim[0]) / (math.pi / 2) if norm > 1e-6 else 0.0
        if target_xy is not None and abs(angle) < self.target_angle_threshold:
            t = _as_numpy(target_xy, "target_xy").reshape(-1)
            if t.shape != (2,):
                raise ValueError(f"`target_xy` must have shape (2,), got {tuple(t.shape)}")
            if np.isfinite(t).all() and np.hypot(t[0], t[1]) > 1e-6:
                angle = math.atan2(t[1], t[0]) / (math.pi / 2)
        steer_n = float(np.clip(self.turn_controller.step(angle), -1.0, 1.0))

        v_des = desired_speed(plan, dt=self.plan_dt, num_segments=self.speed_segments)
        brake = v_des < self.brake_speed or v / max(v_des, 1e-9) > self.brake_ratio
        delta = float(np.clip(v_des - v, 0.0, self.clip_delta))
        throttle = float(np.clip(self.speed_controller.step(delta), 0.0, self.max_throttle))
        if brake:
            throttle = 0.0
            accel = self._brake_accel(v)
        else:
            accel = throttle * self.throttle_accel - self.coast_decel
            if v <= 0.0:  # coasting never drives the car backwards
                accel = max(accel, 0.0)
        self.last = ControlInfo(aim, dist, angle, v_des, bool(brake), throttle, steer_n)
        return float(accel), steer_n * self.max_steer

    def to_env_action(self, accel: float, steer: float) -> np.ndarray:
        """Normalise ``(accel, steer)`` for highway-env (see :func:`to_env_action`)."""
        return to_env_action(accel, steer)

    def __repr__(self) -> str:
        return (
            f"TrajectoryFollower(turn={self.turn_controller}, speed={self.speed_controller}, "
            f"aim=({self.aim_near}, {self.aim_far}) m at {self.aim_threshold} m/s, "
            f"control_dt={self.control_dt})"
        )


class PurePursuitFollower:
    """Opt-in pure-pursuit follower (geometric steering, proportional speed control).

    Steering: the arc through the ego and the aim point (same aim rule as
    :class:`TrajectoryFollower` by default, or ``lookahead_gain * speed`` clamped to
    ``[min_lookahead, max_lookahead]`` when ``lookahead_gain`` is set) has curvature
    ``kappa = 2 y / L_d^2`` (L_d the distance to the aim point). It is inverted exactly for
    highway-env's kinematic model (heading rate ``v sin(beta) / (length / 2)``, slip
    ``beta = atan(tan(delta) / 2)``): ``beta = asin(kappa * length / 2)``,
    ``delta = atan(2 tan(beta))``, clipped to ``max_steer``. Speed: ``accel =
    speed_gain * (desired - speed)`` clipped to ``[-brake_decel, max_accel]``, and the same
    stop rule (brake when the desired speed is below ``brake_speed``).

    Args:
        length: the vehicle length of highway-env's model, metres (5.0).
        aim_near, aim_far, aim_threshold: the aim rule (4.0 m, 10.0 m, 6.5 m/s).
        lookahead_gain: optional s; when set, the look-ahead is ``gain * speed``.
        min_lookahead, max_lookahead: clamp of the speed-proportional look-ahead, metres.
        plan_dt: time between waypoints, s (0.5).
        speed_segments: waypoint segments averaged for the desired speed (None: all).
        speed_gain: 1/s (1.0).
        max_accel: m/s^2 (3.0).
        brake_decel: m/s^2 (5.0).
        brake_speed: m/s (0.4).
        max_steer: rad (pi/4).
        control_dt: control period, s (0.1).
    """

    def __init__(
        self,
        *,
        length: float = 5.0,
        aim_near: float = 4.0,
        aim_far: float = 10.0,
        aim_threshold: float = 6.5,
        lookahead_gain: float | None = None,
        min_lookahead: float = 4.0,
        max_lookahead: float = 20.0,
        plan_dt: float = 0.5,
        speed_segments: int | None = None,
        speed_gain: float = 1.0,
        max_accel: float = 3.0,
        brake_decel: float = 5.0,
        brake_speed: float = 0.4,
        max_steer: float = math.pi / 4,
        control_dt: float = 0.1,
    ):
        if control_dt <= 0 or plan_dt <= 0 or length <= 0:
            raise ValueError(
                "`control_dt`, `plan_dt` and `length` must be > 0, got "
                f"{control_dt}, {plan_dt} and {length}"
            )
        self.length = float(length)
        self.aim_near = float(aim_near)
        self.aim_far = float(aim_far)
        self.aim_threshold = float(aim_threshold)
        self.lookahead_gain = lookahead_gain
        self.min_lookahead = float(min_lookahead)
        self.max_lookahead = float(max_lookahead)
        self.plan_dt = float(plan_dt)
        self.speed_segments = speed_segments
        self.speed_gain = float(speed_gain)
        self.max_accel = float(max_accel)
        self.brake_decel = float(brake_decel)
        self.brake_speed = float(brake_speed)
        self.max_steer = float(max_steer)
        self.control_dt = float(control_dt)

    def reset(self) -> None:
        """Stateless; present for interface parity with :class:`TrajectoryFollower`."""

    def lookahead(self, speed: float) -> float:
        """Look-ahead arc length for ``speed`` (metres)."""
        if self.lookahead_gain is None:
            return aim_distance_for_speed(
                speed, near=self.aim_near, far=self.aim_far, threshold=self.aim_threshold
            )
        return float(
            np.clip(self.lookahead_gain * abs(speed), self.min_lookahead, self.max_lookahead)
        )

    def __call__(self, plan_xy: Any, speed: Any) -> tuple[float, float]:
        """One control step: ``(accel m/s^2, steer rad)`` as :class:`TrajectoryFollower`.

        Shape:
            plan_xy (T, 2) -> (float, float)
        """
        plan = _as_plan(plan_xy)
        v = _as_speed(speed)
        stop = -min(self.brake_decel, v / self.control_dt)
        if plan.shape[0] == 0 or not np.isfinite(plan).all():
            return stop, 0.0
        aim = aim_point(plan, self.lookahead(v))
        d2 = float(aim[0] ** 2 + aim[1] ** 2)
        steer = 0.0
        if d2 > 1e-12:
            kappa = 2.0 * float(aim[1]) / d2
            beta = math.asin(float(np.clip(kappa * self.length / 2.0, -1.0, 1.0)))
            steer = float(np.clip(math.atan(2.0 * math.tan(beta)), -self.max_steer, self.max_steer))
        v_des = desired_speed(plan, dt=self.plan_dt, num_segments=self.speed_segments)
        if v_des < self.brake_speed:
            return stop, steer
        accel = float(np.clip(self.speed_gain * (v_des - v), -self.brake_decel, self.max_accel))
        return accel, steer

    def to_env_action(self, accel: float, steer: float) -> np.ndarray:
        """Normalise ``(accel, steer)`` for highway-env (see :func:`to_env_action`)."""
        return to_env_action(accel, steer)


@dataclass
class KinematicBicycle:
    """highway-env's kinematic vehicle model, for tests and offline rollouts.

    The equations of highway-env 1.12 ``Vehicle.step`` (centre-of-gravity slip model)::

        beta     = atan(tan(steer) / 2)
        x       += v cos(heading + beta) dt
        y       += v sin(heading + beta) dt
        heading += v sin(beta) / (length / 2) dt
        v       += accel dt

    where, as in highway-env's ``clip_actions``, a speed above ``max_speed`` (below
    ``min_speed``) limits ``accel`` to at most ``max_speed - v`` (at least ``min_speed - v``).

    Attributes:
        x, y: position, metres (world frame, right-handed, heading counter-clockwise).
        heading: rad.
        speed: m/s.
        length: vehicle length, metres (highway-env ``Vehicle.LENGTH`` = 5.0).
        min_speed, max_speed: m/s (highway-env: -40 and 40).
    """

    x: float = 0.0
    y: float = 0.0
    heading: float = 0.0
    speed: float = 0.0
    length: float = 5.0
    min_speed: float = -40.0
    max_speed: float = 40.0

    def step(self, accel: float, steer: float, dt: float) -> None:
        """Integrate one explicit-Euler step of ``dt`` seconds."""
        if self.speed > self.max_speed:
            accel = min(accel, self.max_speed - self.speed)
        elif self.speed < self.min_speed:
            accel = max(accel, self.min_speed - self.speed)
        beta = math.atan(0.5 * math.tan(steer))
        self.x += self.speed * math.cos(self.heading + beta) * dt
        self.y += self.speed * math.sin(self.heading + beta) * dt
        self.heading += self.speed * math.sin(beta) / (self.length / 2.0) * dt
        self.speed += accel * dt

    def to_ego(self, points_xy: Any) -> np.ndarray:
        """World points (N, 2) expressed in this vehicle's ego frame (x forward, y left).

        Shape:
            (N, 2) -> (N, 2)
        """
        p = _as_numpy(points_xy, "points_xy") - np.array([self.x, self.y])
        c, s = math.cos(self.heading), math.sin(self.heading)
        return np.stack([c * p[..., 0] + s * p[..., 1], -s * p[..., 0] + c * p[..., 1]], -1)
