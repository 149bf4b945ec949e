"""Tests of the closed-loop runner (examples/vad_like/closed_loop.py)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

pytest.importorskip("highway_env")

import torch
from examples.vad_like.closed_loop import (
    ModelPolicy,
    PolicySpec,
    evaluate,
    run_episode,
    run_expert,
)
from examples.vad_like.episodes import EpisodeConfig, EpisodeResult, split_seeds
from examples.vad_like.metrics import EpisodeLog
from examples.vad_like.model import PlannerConfig, VADLikePlanner
from examples.vad_like.worlds.highway.episode import LaneKeepPolicy
from examples.vad_like.worlds.highway.frames import ego_to_world, world_to_ego
from examples.vad_like.worlds.highway.scenarios import SCENARIO_NAMES, scenario_by_name
from examples.vad_like.worlds.highway.sim import expert_branch, make_env
from hypothesis import given, settings
from hypothesis import strategies as st

SEED = split_seeds("test", 1)[0]
SHORT = EpisodeConfig(duration=2.0)


def _check_scored(result: EpisodeResult, scenario: str, policy: str) -> None:
    log = result.log
    assert isinstance(log, EpisodeLog)
    assert log.scenario == scenario
    assert log.seed == SEED
    assert result.policy == policy
    # 10 Hz frames: the initial state plus one record per simulated frame.
    assert 2 <= len(log) <= round(SHORT.duration * 10) + 1
    assert np.allclose(np.diff(log.time), 0.1)
    m = result.metrics
    assert m.scenario == scenario
    for name in ("route_progress", "route_completion", "driving_score", "mean_speed"):
        assert math.isfinite(getattr(m, name)), name
    assert 0.0 <= m.driving_score <= 100.0
    assert 0.0 < m.infraction_penalty <= 1.0
    assert result.b2d_success == (m.success and m.route_completion >= 80.0)


@pytest.mark.parametrize("scenario", SCENARIO_NAMES)
def test_lane_keep_episode_is_scored(scenario: str) -> None:
    result = run_episode(LaneKeepPolicy(), scenario, SEED, SHORT, reference_distance=30.0)
    _check_scored(result, scenario, "lane_keep")
    # It drives: the start speed is kept, so it makes progress along the route.
    assert result.progress > 5.0
    assert result.metrics.route_progress == pytest.approx(result.progress / 30.0)


@pytest.mark.parametrize("scenario", SCENARIO_NAMES)
@pytest.mark.parametrize("head", ["single", "topology"])
def test_untrained_model_episode_is_scored(scenario: str, head: str) -> None:
    torch.manual_seed(0)
    model = VADLikePlanner(PlannerConfig(head=head, d_model=16, num_heads=2, num_layers=1))
    result = run_episode(ModelPolicy(model, "tiny"), scenario, SEED, SHORT, reference_distance=30.0)
    _check_scored(result, scenario, "tiny")


def test_expert_is_deterministic_by_seed() -> None:
    a = run_expert("highway", SEED, SHORT)
    b = run_expert("highway", SEED, SHORT)
    c = run_expert("highway", SEED + 1, SHORT)
    np.testing.assert_array_equal(a.log.position, b.log.position)
    np.testing.assert_array_equal(a.log.speed, b.log.speed)
    assert a.progress == b.progress
    assert not np.array_equal(a.log.position, c.log.position)
    # The expert is its own reference: full route completion when it does not crash.
    assert a.metrics.route_completion == pytest.approx(100.0)


def test_policy_episode_is_deterministic_by_seed() -> None:
    cfg = EpisodeConfig(duration=1.5)
    torch.manual_seed(1)
    model = VADLikePlanner(PlannerConfig(d_model=16, num_heads=2, num_layers=1))
    a = run_episode(ModelPolicy(model), "merge", SEED, cfg, reference_distance=20.0)
    b = run_episode(ModelPolicy(model), "merge", SEED, cfg, reference_distance=20.0)
    np.testing.assert_array_equal(a.log.position, b.log.position)


@pytest.mark.parametrize("scenario", ["merge", "overtake", "highway", "roundabout"])
def test_expert_branch_from_the_control_start_is_the_experts_own_future(scenario: str) -> None:
    sc = scenario_by_name(scenario)
    expert = make_env(sc, 4).unwrapped
    control = make_env(sc, 4, for_control=True)
    start = control.unwrapped.vehicle.position.copy()
    xy, crashed = expert_branch(control, 6, target_speed=expert.vehicle.target_speed)
    logged = []
    for _ in range(6):
        expert.step(None)
        logged.append(expert.vehicle.position.copy())
    np.testing.assert_array_equal(xy, np.array(logged))
    assert not crashed
    np.testing.assert_array_equal(control.unwrapped.vehicle.position, start)


def test_expert_branches_leave_a_closed_loop_episode_alone() -> None:
    class Branching(LaneKeepPolicy):
        """Lane keeping that also branches the expert at every frame (DAgger labels)."""

        def __init__(self) -> None:
            super().__init__()
            self.branches: list[np.ndarray] = []

        def plan(self, env: Any, frame: int) -> np.ndarray:
            xy, _ = expert_branch(env, 3, target_speed=20.0)
            self.branches.append(xy)
            return super().plan(env, frame)

    cfg = EpisodeConfig(duration=3.0)
    plain = run_episode(LaneKeepPolicy(), "merge", SEED, cfg, reference_distance=30.0)
    policy = Branching()
    branched = run_episode(policy, "merge", SEED, cfg, reference_distance=30.0)
    np.testing.assert_array_equal(plain.log.position, branched.log.position)
    np.testing.assert_array_equal(plain.log.speed, branched.log.speed)
    assert len(policy.branches) == 6
    # every branch starts where the ego is and drives forward
    assert all(np.isfinite(b).all() and b[-1, 0] > b[0, 0] for b in policy.branches)


def test_on_frame_sees_every_frame_before_the_plan() -> None:
    seen: list[int] = []
    cfg = EpisodeConfig(duration=2.0)
    plain = run_episode(LaneKeepPolicy(), "merge", SEED, cfg, reference_distance=30.0)
    hooked = run_episode(
        LaneKeepPolicy(),
        "merge",
        SEED,
        cfg,
        reference_distance=30.0,
        on_frame=lambda env, k: seen.append(k),
    )
    assert seen == [0, 1, 2, 3]
    np.testing.assert_array_equal(plain.log.position, hooked.log.position)


def test_left_plan_moves_the_ego_left() -> None:
    """Sign convention end to end: +y in the ego frame (left) must become a left turn."""

    class Left:
        name = "left"

        def reset(self, env: object, seed: int) -> None:
            pass

        def plan(self, env: object, frame: int) -> np.ndarray:
            t = np.arange(1, 7) * 0.5
            return np.stack([25.0 * t, np.minimum(1.5 * t, 3.5)], axis=-1)

    env = make_env(scenario_by_name("highway"), SEED, for_control=True)
    u: Any = env.unwrapped
    start_xy, start_h = u.vehicle.position.copy(), float(u.vehicle.heading)
    env.close()
    result = run_episode(
        Left(), "highway", SEED, EpisodeConfig(duration=2.0), reference_distance=10
    )
    end_world = np.array([result.log.position[-1][0], -result.log.position[-1][1]])
    end_ego = world_to_ego(end_world, start_xy, start_h)
    assert end_ego[0] > 20.0
    assert end_ego[1] > 0.8, end_ego


def test_lane_keep_plan_follows_the_lane_centre() -> None:
    env = make_env(scenario_by_name("roundabout"), SEED, for_control=True)
    policy = LaneKeepPolicy(target_speed=8.0)
    policy.reset(env, SEED)
    plan = policy.plan(env, 0)
    u: Any = env.unwrapped
    world = ego_to_world(plan, u.vehicle.position, u.vehicle.heading)
    lanes = u.road.network.lanes_list()
    dist = [min(ln.distance(p) for ln in lanes) for p in world]
    env.close()
    assert plan.shape == (6, 2)
    # On a lane centerline; the straight bridge over the entry-to-ring gap stays within 1 m.
    assert max(dist) < 1.0
    step = np.linalg.norm(np.diff(np.concatenate([np.zeros((1, 2)), plan]), axis=0), axis=-1)
    np.testing.assert_allclose(step, 4.0, atol=0.6)  # 8 m/s x 0.5 s along the path


@settings(max_examples=30, deadline=None)
@given(
    st.floats(-100, 100),
    st.floats(-100, 100),
    st.floats(-math.pi, math.pi),
    st.floats(-50, 50),
    st.floats(-50, 50),
)
def test_ego_to_world_inverts_world_to_ego(
    ex: float, ey: float, h: float, px: float, py: float
) -> None:
    p = np.array([[px, py]])
    back = world_to_ego(ego_to_world(p, np.array([ex, ey]), h), np.array([ex, ey]), h)
    np.testing.assert_allclose(back, p, atol=1e-9)


def test_evaluate_keeps_episode_order_and_names() -> None:
    eps = [("highway", SEED), ("merge", SEED)]
    res = evaluate(
        PolicySpec("lane_keep", name="lk"),
        eps,
        EpisodeConfig(duration=1.0),
        references={e: 10.0 for e in eps},
        workers=1,
    )
    assert [(r.metrics.scenario, r.metrics.seed) for r in res] == eps
    assert all(r.policy == "lk" for r in res)


def test_episode_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="controller"):
        EpisodeConfig(controller="mpc")
    with pytest.raises(ValueError, match="duration"):
        EpisodeConfig(duration=0.0)
