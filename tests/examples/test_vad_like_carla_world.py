"""Tests of the CARLA world (examples/vad_like/worlds/carla).

Frames, perception, Bench2Drive scoring, off-road, batched stepping, the world protocol.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("torchdrivesim")
pytest.importorskip("lanelet2")

import torch
from examples.vad_like.closed_loop import run_episodes
from examples.vad_like.demo import closed_loop
from examples.vad_like.episodes import EpisodeConfig, split_seeds
from examples.vad_like.model import PlannerConfig, VADLikePlanner
from examples.vad_like.noise import DEFAULT_NOISE, ExpertNoise
from examples.vad_like.samples import SHAPES, keys
from examples.vad_like.worlds import WORLDS, World, get_world
from examples.vad_like.worlds.carla.driving import to_vehicle_frame
from examples.vad_like.worlds.carla.episode import (
    CarlaEpisode,
    LaneKeepPolicy,
    from_vehicle_frame,
    step_episodes,
)
from examples.vad_like.worlds.carla.perception import Perception, observe
from examples.vad_like.worlds.carla.scenarios import build_world
from examples.vad_like.worlds.carla.scoring import route_score
from examples.vad_like.worlds.carla.town import load_town
from examples.vad_like.worlds.carla.world import step_worlds

from pgs_supervision.adapters import carla_to_library, library_to_carla

SEED = split_seeds("test", 1)[0]
CFG = EpisodeConfig(world="carla", controller="pure_pursuit")


# ---------------------------------------------------------------------------- frames
def test_vehicle_frame_hand_case() -> None:
    # CARLA is left-handed: an ego facing world +y (yaw 90 deg) has world +x on its LEFT.
    ego, yaw = np.array([10.0, 20.0]), math.pi / 2
    pts = np.array([[13.5, 20.0], [10.0, 30.0], [6.5, 20.0]])
    local = to_vehicle_frame(pts, ego, yaw)
    np.testing.assert_allclose(local, [[0.0, 3.5], [10.0, 0.0], [0.0, -3.5]], atol=1e-12)
    np.testing.assert_allclose(from_vehicle_frame(local, ego, yaw), pts, atol=1e-12)


def test_vehicle_frame_is_the_library_adapter() -> None:
    rng = np.random.default_rng(0)
    pts = rng.normal(0.0, 50.0, size=(7, 2))
    ego = rng.normal(0.0, 50.0, size=2)
    yaw = 2.3
    ours = to_vehicle_frame(pts, ego, yaw)
    lib = carla_to_library(
        torch.from_numpy(pts)[None],
        torch.from_numpy(ego)[None],
        torch.tensor([math.degrees(yaw)], dtype=torch.float64),
    )[0].numpy()
    np.testing.assert_allclose(ours, lib, atol=1e-9)
    back = library_to_carla(
        torch.from_numpy(ours)[None],
        torch.from_numpy(ego)[None],
        torch.tensor([math.degrees(yaw)], dtype=torch.float64),
    )[0].numpy()
    np.testing.assert_allclose(from_vehicle_frame(ours, ego, yaw), back, atol=1e-9)


# ---------------------------------------------------------------------------- perception
def test_perception_is_in_the_ego_frame() -> None:
    world = build_world("overtake", SEED)
    exact = Perception(point_std=0.0, drop_prob=0.0, spurious_rate=0.0, agent_range=100.0)
    sample, ids = observe(world, exact, np.random.default_rng(0))
    for key, value in sample.items():
        shape, dtype = SHAPES[key]
        assert value.shape == shape and value.dtype == dtype, key
    # the ego's own lane runs through the origin along +x
    lanes = sample["centerlines"][sample["lane_mask"]]
    own = lanes[0]
    assert np.abs(own[:, 1]).max() < 1.0
    assert own[-1, 0] - own[0, 0] > 40.0
    # its left neighbour (the site has one all along) is one lane width to the +y side
    offsets = [float(np.median(line[:, 1])) for line in lanes]
    assert any(2.5 < o < 4.5 for o in offsets), offsets
    # the slow or parked vehicle ahead in the ego's lane: x > 0, y ~ 0; traffic beside it
    # in the left lane: y > 0 (CARLA's y points right: the conversion mirrors it)
    states = sample["agent_states"][sample["agent_mask"]]
    world_idx = np.array(ids)
    obstacle = states[world_idx == 1]
    assert len(obstacle) == 1 and obstacle[0, 0] > 20.0 and abs(obstacle[0, 1]) < 0.5
    left = states[world_idx > 1]
    assert len(left) and (left[:, 1] > 2.0).all()
    # headings relative to the ego, velocities along them
    assert np.abs(states[:, 2]).max() < 0.2
    np.testing.assert_allclose(
        np.hypot(states[:, 5], states[:, 6]), world.v[world_idx], rtol=1e-5, atol=1e-5
    )
    # the goal lies 40 m ahead along the route
    assert 35.0 < sample["goal"][0] < 41.0 and abs(sample["goal"][1]) < 1.5
    assert sample["ego_state"][0] == pytest.approx(world.v[0], rel=1e-6)
    assert sample["ego_state"][3] == pytest.approx(3.5, abs=0.5)


def test_perception_errors_are_seeded() -> None:
    world = build_world("merge", SEED)
    a, _ = observe(world, Perception(), np.random.default_rng(5))
    b, _ = observe(world, Perception(), np.random.default_rng(5))
    c, _ = observe(world, Perception.exact(), np.random.default_rng(5))
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    assert not np.array_equal(a["centerlines"], c["centerlines"])


# ---------------------------------------------------------------------------- scoring
def test_driving_score_hand_cases() -> None:
    clean = route_score(
        route_length=100.0,
        progress=100.0,
        completed=True,
        partners=[frozenset()] * 5,
        red_light=[False] * 5,
        outside_distance=0.0,
    )
    assert clean.driving_score == 100.0 and clean.success and not clean.infractions
    # half the route, one vehicle collision and one red light: 50 x 0.60 x 0.70
    half = route_score(
        route_length=100.0,
        progress=50.0,
        completed=False,
        partners=[frozenset(), frozenset({2}), frozenset({2}), frozenset()],
        red_light=[False, True, False, False],
        outside_distance=0.0,
    )
    assert half.route_completion == pytest.approx(50.0)
    assert half.driving_score == pytest.approx(50.0 * 0.60 * 0.70)
    assert half.infractions == {"collisions_vehicle": 1, "red_light": 1}
    assert not half.success
    # a contact that lasts is one event, a new partner another, the same partner again a
    # third; 10 m of a 200 m route outside the lanes: x (1 - 5 / 100)
    many = route_score(
        route_length=200.0,
        progress=200.0,
        completed=True,
        partners=[frozenset({1}), frozenset({1, 3}), frozenset({3}), frozenset(), frozenset({1})],
        red_light=[False] * 5,
        outside_distance=10.0,
    )
    assert many.infractions["collisions_vehicle"] == 3
    assert many.infractions["outside_route_lanes"] == pytest.approx(5.0)
    assert many.driving_score == pytest.approx(100.0 * 0.60**3 * 0.95)
    assert many.completed and not many.success
    # holding up an emergency vehicle for 2 s or more: one event, x 0.70
    held = route_score(
        route_length=100.0,
        progress=100.0,
        completed=True,
        partners=[],
        red_light=[],
        outside_distance=0.0,
        blocked_s=2.0,
    )
    assert held.infractions == {"yield_emergency_vehicle_infractions": 1}
    assert held.driving_score == pytest.approx(70.0)
    brief = route_score(
        route_length=100.0,
        progress=100.0,
        completed=True,
        partners=[],
        red_light=[],
        outside_distance=0.0,
        blocked_s=1.9,
    )
    assert brief.success
    with pytest.raises(ValueError, match="route_length"):
        route_score(
            route_length=0.0,
            progress=0.0,
            completed=False,
            partners=[],
            red_light=[],
            outside_distance=0.0,
        )


# ---------------------------------------------------------------------------- off-road
def test_off_road_from_lanelet_polygons() -> None:
    town = load_town("Town06")
    lanelet = 131
    c = town.centerlines[lanelet]
    k = len(c) // 2
    yaw = float(town.yaw_at(lanelet, k))
    left = np.array([math.sin(yaw), -math.cos(yaw)])
    # the bound beside this lanelet; probe along the normal until we leave every lanelet
    on = c[k]
    assert town.on_road(on[None])[0]
    box_min = np.min([p.min(axis=0) for p in town.lane_polylines], axis=0)
    far = box_min - 200.0
    assert not town.on_road(far[None])[0]
    offs = np.arange(0.0, 40.0, 0.05)
    inside = np.array([bool(town.containing(on + d * left)) for d in offs])
    edge = offs[np.argmin(inside)]  # the first point outside every lanelet on that side
    just_out = on + (edge + 0.3) * left
    assert town.on_road(just_out[None], tolerance=0.5)[0]
    assert not town.on_road(just_out[None], tolerance=0.1)[0]
    # the vectorised form agrees point by point
    pts = np.stack([on, far, just_out])
    np.testing.assert_array_equal(town.on_road(pts), [town.on_road(p[None])[0] for p in pts])


def test_wrong_way_counts_as_outside() -> None:
    world = build_world("overtake", SEED)
    assert not world._outside()
    world.yaw[0] += math.pi  # turned round in its own lane
    assert world._outside()


# ---------------------------------------------------------------------------- batching
def _drive(episodes: list[CarlaEpisode], frames: int, batched: bool) -> None:
    policies = [LaneKeepPolicy() for _ in episodes]
    for policy, e in zip(policies, episodes, strict=True):
        policy.reset(e.env, e.seed)
    for _ in range(frames):
        plans = [p.plan(e.env, e.frame) for p, e in zip(policies, episodes, strict=True)]
        if batched:
            step_episodes(episodes, plans)
        else:
            for e, plan in zip(episodes, plans, strict=True):
                e.apply(plan)


def test_batched_steps_are_each_episode_alone() -> None:
    specs = [("overtake", SEED), ("merge", SEED), ("cut_in", SEED + 1)]
    together = [CarlaEpisode(sc, s, CFG) for sc, s in specs]
    _drive(together, 6, batched=True)
    for (sc, s), e in zip(specs, together, strict=True):
        alone = CarlaEpisode(sc, s, CFG)
        _drive([alone], 6, batched=False)
        np.testing.assert_array_equal(alone.world.xy, e.world.xy)
        np.testing.assert_array_equal(alone.world.v, e.world.v)
        got, want = e.finish("lane_keep"), alone.finish("lane_keep")
        np.testing.assert_array_equal(got.log.position, want.log.position)
        assert got.metrics.driving_score == want.metrics.driving_score


def test_expert_worlds_step_together_bit_for_bit() -> None:
    worlds = [build_world("cut_in", SEED, noise=DEFAULT_NOISE), build_world("merge", SEED + 2)]
    for _ in range(15):
        step_worlds(worlds)
    for w, (sc, s, noise) in zip(
        worlds, [("cut_in", SEED, DEFAULT_NOISE), ("merge", SEED + 2, None)], strict=True
    ):
        alone = build_world(sc, s, noise=noise)
        for _ in range(15):
            step_worlds([alone])
        np.testing.assert_array_equal(alone.xy, w.xy)
        np.testing.assert_array_equal(alone.yaw, w.yaw)


def test_runner_drives_carla_episodes_in_lockstep() -> None:
    class Planner:
        name = "planner"

        def plan_batch(self, episodes: list[CarlaEpisode]) -> list[np.ndarray]:
            # the lane keeper's plans, as a batched policy would hand them over
            out = []
            for e in episodes:
                lk = LaneKeepPolicy(target_speed=8.0)
                out.append(lk.plan(e.env, e.frame))
            return out

    seeds = [SEED, SEED + 1]
    results = run_episodes(Planner(), "merge", seeds, CFG, reference_distances=[1.0, 1.0])
    assert [r.metrics.seed for r in results] == seeds
    for r in results:
        assert r.infractions is not None
        assert 0.0 <= r.metrics.driving_score <= 100.0
        assert r.log.time[-1] <= max(CFG.duration, 22.0) + 1e-9
        assert r.progress > 20.0


# ---------------------------------------------------------------------------- protocol
def test_carla_is_a_registered_world() -> None:
    assert "carla" in WORLDS
    w = get_world("carla")
    for name in World.__annotations__:
        assert hasattr(w, name), name
    for name in ("scenario_name", "default_perception", "generate_episode", "data_file"):
        assert callable(getattr(w, name))
    assert set(w.ABILITY) == set(w.SCENARIO_NAMES)
    assert w.ABILITY["merge"] == "Merging"
    a = w.data_file(["merge"], [0, 1], noise=DEFAULT_NOISE, perception=Perception(), perturb=None)
    b = w.data_file(["merge"], [0, 1], noise=ExpertNoise(), perception=Perception(), perturb=None)
    assert a != b and a.endswith(".pt")
    with pytest.raises(ValueError, match="unknown baseline"):
        w.baseline("nothing")


def test_expert_episode_samples() -> None:
    w = get_world("carla")
    data = w.generate_episode("cut_in", SEED, noise=DEFAULT_NOISE)
    assert set(data) == set(keys())
    n = len(data["frame"])
    assert n == 32  # 16 s at 2 Hz, no collision
    for key, value in data.items():
        shape, dtype = SHAPES[key]
        assert value.shape == (n, *shape) and value.dtype == dtype, key
    # the first future point is half a second of driving ahead, nearly straight on
    speed = data["ego_state"][:, 0]
    np.testing.assert_allclose(data["ego_future"][:, 0, 0], 0.5 * speed, atol=1.0)
    # the executed noise: logged and clean futures differ by the commanded offset
    lateral = data["ego_future"][..., 1] - data["ego_future_clean"][..., 1]
    assert 0.1 < np.abs(lateral).max() <= 0.6
    # the cut-in vehicle is perceived and its future is known
    assert data["agent_future_mask"][data["agent_mask"]].all()


def test_demo_closed_loop_measures_throughput() -> None:
    torch.manual_seed(0)
    model = VADLikePlanner(PlannerConfig(d_model=16, num_heads=2, num_layers=1))
    table, timings, rows = closed_loop("carla", {"tiny": model}, 1)
    names = get_world("carla").SCENARIO_NAMES
    assert len(rows) == 2 * len(names)  # the expert and the model on every scenario
    assert table.count("\n") == 1 + 2 * len(names)
    assert "| expert | give_way | Give_Way | 1 |" in table
    assert timings["closed_loop_episodes"] == len(names)
    # the steps counted are those the model's episodes logged (a log: start + each step)
    model_rows = [r for r in rows if r["policy"] == "tiny"]
    assert timings["closed_loop_steps"] == round(sum(10 * r["duration"] for r in model_rows))
    assert timings["closed_loop_steps_per_s"] > 0 and timings["closed_loop_episodes_per_s"] > 0
    assert timings["expert_steps_per_s"] > 0 and timings["expert_episodes_per_s"] > 0
