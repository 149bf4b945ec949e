"""Tests of the closed-loop trajectory followers (examples/vad_like/control.py)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
import torch
from examples.vad_like.control import (
    KinematicBicycle,
    PIDController,
    PurePursuitFollower,
    TrajectoryFollower,
    aim_distance_for_speed,
    aim_point,
    desired_speed,
    to_env_action,
)
from hypothesis import given
from hypothesis import strategies as st

# --------------------------------------------------------------------------- helpers


def _reference(s: np.ndarray, kappa: float) -> np.ndarray:
    """Points at arc length ``s`` on a path from the origin heading +x, curvature kappa."""
    if kappa == 0.0:
        return np.stack([s, np.zeros_like(s)], -1)
    r = 1.0 / kappa
    return np.stack([r * np.sin(s * kappa), r * (1.0 - np.cos(s * kappa))], -1)


def _project(x: float, y: float, kappa: float) -> tuple[float, float]:
    """(arc length, signed lateral error, + = left of the path) of a point on the path."""
    if kappa == 0.0:
        return x, y
    r = 1.0 / kappa
    dx, dy = x, y - r  # centre of the circle at (0, r)
    phi = math.atan2(dx, -dy) if kappa > 0 else math.atan2(dx, dy)
    dist = math.hypot(dx, dy)
    lateral = abs(r) - dist if kappa > 0 else dist - abs(r)
    return abs(r) * phi, lateral


def _closed_loop(
    follower: TrajectoryFollower | PurePursuitFollower,
    kappa: float,
    v_ref: float,
    *,
    v0: float,
    y0: float,
    duration: float = 30.0,
    control_dt: float = 0.1,
    substeps: int = 2,
) -> tuple[np.ndarray, np.ndarray]:
    """Follow a planner that re-plans the reference path at v_ref from the ego every step.

    Returns the lateral error (m) and speed error (m/s) at every control step.
    """
    car = KinematicBicycle(x=0.0, y=y0, heading=0.0, speed=v0)
    follower.reset()
    lateral, speed_err = [], []
    for _ in range(round(duration / control_dt)):
        s0, e = _project(car.x, car.y, kappa)
        plan = car.to_ego(_reference(s0 + v_ref * 0.5 * np.arange(1, 7), kappa))
        accel, steer = follower(plan, car.speed)
        for _ in range(substeps):
            car.step(accel, steer, control_dt / substeps)
        lateral.append(e)
        speed_err.append(car.speed - v_ref)
    return np.array(lateral), np.array(speed_err)


def _straight_plan(spacing: float, t: int = 6, y: float = 0.0) -> np.ndarray:
    return np.stack([spacing * np.arange(1, t + 1), np.full(t, y)], -1)


# --------------------------------------------------------------------------- PID


def test_pid_matches_bench2drive_discrete_form() -> None:
    pid = PIDController(k_p=2.0, k_i=1.0, k_d=0.5, n=3)
    errors = [1.0, 2.0, -1.0, 4.0]
    window = [0.0, 0.0, 0.0]
    previous = 0.0
    for e in errors:
        window = [*window[1:], e]
        expected = 2.0 * e + 1.0 * np.mean(window) + 0.5 * (e - previous)
        assert pid.step(e) == pytest.approx(expected)
        previous = e


def test_pid_integral_windup_is_bounded() -> None:
    pid = PIDController(k_p=0.0, k_i=1.0, k_d=0.0, n=40)
    for _ in range(5000):  # a classical integrator would reach 5000
        out = pid.step(1.0)
    assert out == pytest.approx(1.0)
    assert abs(pid.integral) <= 1.0
    # after a sign flip the integral term has fully recovered within n steps
    for _ in range(40):
        out = pid.step(-1.0)
    assert out == pytest.approx(-1.0)


def test_follower_windup_bounded_with_unreachable_target() -> None:
    """A plan demanding 100 m/s for 60 s: the speed PID's integral stays <= clip_delta."""
    follower = TrajectoryFollower()
    plan = _straight_plan(50.0)
    for _ in range(600):
        follower(plan, 1.0)
    assert follower.speed_controller.integral <= follower.clip_delta + 1e-12
    assert follower.last is not None
    assert follower.last.throttle <= follower.max_throttle


def test_pid_reset_and_validation() -> None:
    pid = PIDController(1.0, 1.0, 1.0, n=4)
    first = [pid.step(e) for e in (0.3, -0.2, 0.5)]
    pid.reset()
    assert [pid.step(e) for e in (0.3, -0.2, 0.5)] == pytest.approx(first)
    with pytest.raises(ValueError, match="n"):
        PIDController(n=0)


# --------------------------------------------------------------------------- aim point


def test_aim_distance_switches_exactly_at_6_5() -> None:
    assert aim_distance_for_speed(0.0) == 4.0
    assert aim_distance_for_speed(np.nextafter(6.5, 0.0)) == 4.0
    assert aim_distance_for_speed(6.5) == 10.0
    assert aim_distance_for_speed(30.0) == 10.0


@pytest.mark.parametrize(("speed", "aim_x"), [(6.49, 4.0), (6.5, 10.0), (6.51, 10.0)])
def test_follower_uses_the_speed_dependent_aim_point(speed: float, aim_x: float) -> None:
    follower = TrajectoryFollower()
    follower(_straight_plan(3.0), speed)
    assert follower.last is not None
    assert follower.last.aim_distance == aim_x
    np.testing.assert_allclose(follower.last.aim, [aim_x, 0.0], atol=1e-12)


def test_aim_point_interpolates_along_the_polyline() -> None:
    plan = np.array([[3.0, 0.0], [3.0, 4.0], [3.0, 8.0]])  # arc lengths 3, 7, 11
    np.testing.assert_allclose(aim_point(plan, 1.5), [1.5, 0.0])
    np.testing.assert_allclose(aim_point(plan, 3.0), [3.0, 0.0])
    np.testing.assert_allclose(aim_point(plan, 5.0), [3.0, 2.0])
    np.testing.assert_allclose(aim_point(plan, 10.0), [3.0, 7.0])
    np.testing.assert_allclose(aim_point(plan, 50.0), [3.0, 8.0])  # shorter: last point
    np.testing.assert_allclose(aim_point(np.zeros((0, 2)), 4.0), [0.0, 0.0])


@given(st.floats(0.0, 40.0), st.floats(0.5, 6.0))
def test_aim_point_arc_length_property(distance: float, spacing: float) -> None:
    """On a straight plan the aim point lies at min(distance, plan length) on the x axis."""
    plan = _straight_plan(spacing)
    aim = aim_point(plan, distance)
    assert aim[0] == pytest.approx(min(distance, 6 * spacing))
    assert aim[1] == 0.0


def test_desired_speed_from_waypoint_spacing() -> None:
    assert desired_speed(_straight_plan(5.0)) == pytest.approx(10.0)
    plan = np.array([[1.0, 0.0], [2.0, 0.0], [4.0, 0.0], [8.0, 0.0]])  # spacings 1, 2, 4
    assert desired_speed(plan) == pytest.approx((1 + 2 + 4) / 3 / 0.5)
    assert desired_speed(plan, num_segments=1) == pytest.approx(2.0)
    assert desired_speed(np.array([[2.0, 0.0]])) == pytest.approx(4.0)
    assert desired_speed(torch.tensor(_straight_plan(2.0), dtype=torch.float32)) == (
        pytest.approx(4.0)
    )
    assert desired_speed(np.full((6, 2), np.nan)) == 0.0


# --------------------------------------------------------------------------- steering sign


@pytest.mark.parametrize("follower_cls", [TrajectoryFollower, PurePursuitFollower])
def test_steering_turns_towards_the_aim_side(follower_cls: type) -> None:
    left = follower_cls()(_straight_plan(2.0, y=1.0), 5.0)[1]
    right = follower_cls()(_straight_plan(2.0, y=-1.0), 5.0)[1]
    straight = follower_cls()(_straight_plan(2.0), 5.0)[1]
    assert left > 0.0 > right
    assert straight == 0.0
    assert left == pytest.approx(-right)


# --------------------------------------------------------------------------- tracking

# Stated bounds after settling (the second half of a 30 s run, 10 Hz control, ego starting
# 0.5 m off the path at half the reference speed). The Bench2Drive PID has only a
# moving-average integral, so constant-curvature paths keep a small steady offset.
TRACKING_CASES = [
    # kappa (1/m), v_ref (m/s), max |lateral error| (m), max |speed error| (m/s)
    (0.0, 5.0, 0.10, 0.10),
    (0.0, 10.0, 0.05, 0.10),
    (0.0, 20.0, 0.02, 0.10),
    (1.0 / 100.0, 10.0, 0.15, 0.10),
    (1.0 / 50.0, 10.0, 0.25, 0.10),
    (-1.0 / 50.0, 10.0, 0.25, 0.10),
    (1.0 / 50.0, 5.0, 0.35, 0.10),
    (1.0 / 100.0, 20.0, 0.08, 0.10),
]


@pytest.mark.parametrize(("kappa", "v_ref", "lat_bound", "speed_bound"), TRACKING_CASES)
def test_pid_follower_tracks_reference(
    kappa: float, v_ref: float, lat_bound: float, speed_bound: float
) -> None:
    lateral, speed_err = _closed_loop(TrajectoryFollower(), kappa, v_ref, v0=0.5 * v_ref, y0=0.5)
    settled = slice(len(lateral) // 2, None)
    assert np.abs(lateral[settled]).max() < lat_bound
    assert np.abs(speed_err[settled]).max() < speed_bound
    assert np.abs(lateral).max() < 1.2  # no large transient either


def test_pid_follower_tracks_at_highway_env_rate() -> None:
    """5 Hz policy, 15 Hz simulation (3 substeps), as a highway-env config would run it."""
    follower = TrajectoryFollower(control_dt=0.2)
    lateral, speed_err = _closed_loop(
        follower, 1.0 / 100.0, 10.0, v0=5.0, y0=0.5, control_dt=0.2, substeps=3
    )
    settled = slice(len(lateral) // 2, None)
    assert np.abs(lateral[settled]).max() < 0.15
    assert np.abs(speed_err[settled]).max() < 0.5


@pytest.mark.parametrize("kappa", [0.0, 1.0 / 50.0, -1.0 / 50.0])
def test_pure_pursuit_tracks_reference(kappa: float) -> None:
    lateral, speed_err = _closed_loop(PurePursuitFollower(), kappa, 10.0, v0=5.0, y0=0.5)
    settled = slice(len(lateral) // 2, None)
    assert np.abs(lateral[settled]).max() < (0.05 if kappa == 0.0 else 0.5)
    assert np.abs(speed_err[settled]).max() < 0.05


def test_tracking_fails_with_wrong_steering_sign() -> None:
    """The closed-loop harness can fail: a follower steering the wrong way diverges."""

    class Flipped(TrajectoryFollower):
        def __call__(self, plan_xy: Any, speed: Any, **kw: Any) -> tuple[float, float]:
            accel, steer = super().__call__(plan_xy, speed, **kw)
            return accel, -steer

    lateral, _ = _closed_loop(Flipped(), 0.0, 10.0, v0=10.0, y0=0.5, duration=10.0)
    assert np.abs(lateral).max() > 2.0


# --------------------------------------------------------------------------- braking


@pytest.mark.parametrize("follower_cls", [TrajectoryFollower, PurePursuitFollower])
@pytest.mark.parametrize(
    "plan",
    [
        np.zeros((6, 2)),  # zero plan
        np.array([[0.1, 0.0], [0.15, 0.0], [0.18, 0.0], [0.2, 0.0], [0.2, 0.0], [0.2, 0.0]]),
        np.full((6, 2), np.nan),  # non-finite: fail safe
    ],
    ids=["zero", "stop", "nan"],
)
def test_stop_plan_brakes(follower_cls: type, plan: np.ndarray) -> None:
    follower = follower_cls()
    accel, steer = follower(plan, 8.0)
    assert accel == pytest.approx(-5.0)  # full braking deceleration
    assert math.isfinite(steer)
    accel, _ = follower(plan, 0.2)  # never drives backwards within one control period
    assert accel == pytest.approx(-0.2 / follower.control_dt)
    assert follower(plan, 0.0)[0] == 0.0


def test_brake_ratio_rule() -> None:
    follower = TrajectoryFollower()
    follower(_straight_plan(2.5), 5.4)  # desired 5 m/s, ratio 1.08: no brake
    assert follower.last is not None
    assert not follower.last.brake
    follower(_straight_plan(2.5), 5.6)  # ratio 1.12 > 1.1: brake
    assert follower.last.brake
    assert follower.last.throttle == 0.0


def test_zero_plan_stops_the_car_without_reversing() -> None:
    car = KinematicBicycle(speed=10.0)
    follower = TrajectoryFollower()
    speeds = []
    for _ in range(50):
        accel, steer = follower(np.zeros((6, 2)), car.speed)
        for _ in range(2):
            car.step(accel, steer, 0.05)
        speeds.append(car.speed)
    assert min(speeds) >= 0.0
    assert speeds[-1] == pytest.approx(0.0, abs=1e-9)
    assert car.x < 10.0**2 / (2 * 5.0) + 1.0  # braking distance at 5 m/s^2, + one period


# --------------------------------------------------------------------------- I/O


def test_torch_and_numpy_inputs_agree() -> None:
    plan = _straight_plan(3.0, y=0.4)
    a = TrajectoryFollower()(plan, 7.0)
    b = TrajectoryFollower()(torch.tensor(plan, dtype=torch.float64), torch.tensor(7.0))
    assert a == pytest.approx(b)


def test_bad_shapes_raise() -> None:
    follower = TrajectoryFollower()
    with pytest.raises(ValueError, match=r"`plan_xy` must have shape \(T, 2\), got \(6, 3\)"):
        follower(np.zeros((6, 3)), 1.0)
    with pytest.raises(ValueError, match="`speed` must be a scalar"):
        follower(np.zeros((6, 2)), np.zeros(2))
    with pytest.raises(ValueError, match="control_dt"):
        TrajectoryFollower(control_dt=0.0)


def test_reset_restores_fresh_behaviour() -> None:
    plans = [_straight_plan(2.0 + 0.1 * i, y=0.2 * (-1) ** i) for i in range(5)]
    fresh = TrajectoryFollower()
    expected = np.array([fresh(p, 3.0 + 0.2 * i) for i, p in enumerate(plans)])
    assert (expected[:, 0] > 0).all()  # the throttle path, which uses the PID state
    used = TrajectoryFollower()
    for p in plans[::-1]:
        used(p, 1.0)
    changed = np.array([used(p, 3.0 + 0.2 * i) for i, p in enumerate(plans)])
    assert not np.allclose(changed, expected)  # the state matters ...
    used.reset()
    got = np.array([used(p, 3.0 + 0.2 * i) for i, p in enumerate(plans)])
    np.testing.assert_allclose(got, expected)  # ... and reset() clears it


def test_to_env_action_inverts_highway_env_mapping() -> None:
    np.testing.assert_allclose(to_env_action(5.0, math.pi / 4), [1.0, 1.0])
    np.testing.assert_allclose(to_env_action(-5.0, -math.pi / 4), [-1.0, -1.0])
    np.testing.assert_allclose(to_env_action(0.0, 0.0), [0.0, 0.0])
    np.testing.assert_allclose(to_env_action(2.5, -math.pi / 8), [0.5, -0.5], atol=1e-7)
    np.testing.assert_allclose(to_env_action(50.0, -3.0), [1.0, -1.0])  # clipped
    utils = pytest.importorskip("highway_env.utils")
    action = to_env_action(-1.7, 0.3)
    assert utils.lmap(action[0], [-1, 1], [-5.0, 5.0]) == pytest.approx(-1.7, abs=1e-6)
    assert utils.lmap(action[1], [-1, 1], [-math.pi / 4, math.pi / 4]) == pytest.approx(
        0.3, abs=1e-6
    )


def test_bicycle_matches_highway_env_vehicle() -> None:
    kinematics = pytest.importorskip("highway_env.vehicle.kinematics")
    vehicle = kinematics.Vehicle(None, [1.0, 2.0], heading=0.3, speed=7.0)
    car = KinematicBicycle(x=1.0, y=2.0, heading=0.3, speed=7.0)
    rng = np.random.default_rng(0)
    for _ in range(60):
        accel, steer = float(rng.uniform(-5, 5)), float(rng.uniform(-0.7, 0.7))
        vehicle.act({"acceleration": accel, "steering": steer})
        vehicle.step(1.0 / 15.0)
        car.step(accel, steer, 1.0 / 15.0)
    np.testing.assert_allclose([car.x, car.y], vehicle.position, rtol=1e-12, atol=1e-9)
    assert car.heading == pytest.approx(vehicle.heading, abs=1e-12)
    assert car.speed == pytest.approx(vehicle.speed, abs=1e-12)


def test_to_ego_frame_convention() -> None:
    car = KinematicBicycle(x=10.0, y=5.0, heading=math.pi / 2)  # facing +y
    pts = np.array([[10.0, 8.0], [7.0, 5.0]])  # 3 m ahead; 3 m to the left
    np.testing.assert_allclose(car.to_ego(pts), [[3.0, 0.0], [0.0, 3.0]], atol=1e-12)
