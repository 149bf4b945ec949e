"""The faster highway-env functions are exact; lockstep episodes equal one-at-a-time ones."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest

pytest.importorskip("highway_env")

import torch
from examples.vad_like import closed_loop as cl
from examples.vad_like.closed_loop import (
    ModelPolicy,
    PolicySpec,
    evaluate,
    run_episode,
    run_episodes,
    run_expert,
)
from examples.vad_like.episodes import EpisodeConfig, split_seeds
from examples.vad_like.model import PlannerConfig, VADLikePlanner
from examples.vad_like.samples import MAX_AGENTS, POINTS
from examples.vad_like.worlds import highway
from examples.vad_like.worlds.highway import fast_highway, frames, perception
from examples.vad_like.worlds.highway.episode import LaneKeepPolicy
from examples.vad_like.worlds.highway.scenarios import SCENARIO_NAMES, scenario_by_name
from examples.vad_like.worlds.highway.sim import make_env
from highway_env.road.lane import StraightLane
from highway_env.vehicle.kinematics import Vehicle
from hypothesis import given, settings
from hypothesis import strategies as st

SEEDS = split_seeds("test", 2)
LOG_FIELDS = ("position", "heading", "speed", "lane_id", "lateral_offset", "collision", "on_road")


def _log_bytes(result: Any) -> tuple[bytes, ...]:
    return tuple(np.asarray(getattr(result.log, f)).tobytes() for f in LOG_FIELDS)


@pytest.fixture(autouse=True)
def _installed() -> Any:
    fast_highway.install()
    yield
    fast_highway.install()


#: Whether numpy's 2-element dot fuses multiply-add on this CPU (its BLAS kernel on AVX-512
#: machines does: [0.1, -0.1] . [0.3, 0.3] leaves the rounding residual instead of 0).
#: Stock highway-env's lane coordinates (np.dot) then differ in the last bits from CPU to
#: CPU, while the fast path's plain IEEE arithmetic is the same on every CPU; bit-identity
#: to stock is a property of the CPUs whose numpy does not fuse.
NUMPY_DOT_FUSES = float(np.dot(np.array([0.1, -0.1]), np.array([0.3, 0.3]))) != 0.0
plain_numpy_dot = pytest.mark.skipif(
    NUMPY_DOT_FUSES,
    reason="numpy's dot fuses multiply-add on this CPU: stock highway-env is not bit-stable here",
)


@pytest.mark.slow
@plain_numpy_dot
@pytest.mark.parametrize("scenario", SCENARIO_NAMES)
def test_expert_episodes_are_bit_identical_to_stock_highway_env(scenario: str) -> None:
    cfg = EpisodeConfig(duration=8.0, controller="pure_pursuit")
    fast = [run_expert(scenario, s, cfg) for s in SEEDS]
    with fast_highway.disabled():
        stock = [run_expert(scenario, s, cfg) for s in SEEDS]
        assert not fast_highway.installed()  # make_env did not put them back
    assert fast_highway.installed()
    for a, b in zip(fast, stock, strict=True):
        assert _log_bytes(a) == _log_bytes(b)
        assert a.progress == b.progress


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["highway", "merge", "overtake"])
def test_closed_loop_episodes_are_bit_identical_to_stock_highway_env(scenario: str) -> None:
    # A lane keeper drives into traffic (crashes and near misses exercise the collision
    # pre-check); an untrained planner swerves across lanes.
    torch.manual_seed(0)
    model = VADLikePlanner(PlannerConfig(head="topology", d_model=16, num_heads=2, num_layers=1))
    cfg = EpisodeConfig(duration=6.0, controller="pure_pursuit")

    def both() -> list[Any]:
        return [
            run_episode(LaneKeepPolicy(), scenario, SEEDS[0], cfg, reference_distance=30.0),
            run_episode(ModelPolicy(model), scenario, SEEDS[1], cfg, reference_distance=30.0),
        ]

    fast = both()
    with fast_highway.disabled():
        stock = both()
        assert not fast_highway.installed()
    for a, b in zip(fast, stock, strict=True):
        assert _log_bytes(a) == _log_bytes(b)


@settings(max_examples=200)
@given(
    st.floats(-500, 500),
    st.floats(-500, 500),
    st.floats(-500, 500),
    st.floats(-500, 500),
    st.floats(-1e4, 1e4),
    st.floats(-1e4, 1e4),
)
def test_local_coordinates_equal_numpys(
    x0: float, y0: float, x1: float, y1: float, px: float, py: float
) -> None:
    if math.hypot(x1 - x0, y1 - y0) < 1e-3:
        return
    lane = StraightLane([x0, y0], [x1, y1])
    fast = lane.local_coordinates(np.array([px, py]))
    # numpy's elementwise product and 2-term sum round each step (never fused): the
    # CPU-independent value of stock's np.dot, which the fast path reproduces everywhere.
    delta = np.array([px, py]) - lane.start
    plain = (float((delta * lane.direction).sum()), float((delta * lane.direction_lateral).sum()))
    assert fast == plain  # bit for bit (== on floats), both coordinates
    assert all(type(v) is float for v in fast)
    if not NUMPY_DOT_FUSES:
        with fast_highway.disabled():
            stock = lane.local_coordinates(np.array([px, py]))
        assert fast == stock


def _road_with_vehicles(xs: list[float], lanes: list[int]) -> tuple[Any, list[Any]]:
    env = make_env(scenario_by_name("highway"), SEEDS[0])
    road = env.unwrapped.road
    lane_ids = [li for li in road.network.lanes_dict() if li[:2] == road.vehicles[0].lane_index[:2]]
    road.vehicles = []
    vehicles = []
    for x, k in zip(xs, lanes, strict=True):
        lane = road.network.get_lane(lane_ids[k % len(lane_ids)])
        v = Vehicle(road, lane.position(x, 0.0), lane.heading_at(x), 20.0)
        road.vehicles.append(v)
        vehicles.append(v)
    return road, vehicles


@settings(max_examples=40, deadline=None)
@given(
    st.lists(
        st.tuples(st.sampled_from([0.0, 10.0, 10.0, 25.0, 40.0, 55.5, 80.0]), st.integers(0, 3)),
        min_size=2,
        max_size=12,
    ),
    st.integers(0, 3),
)
def test_neighbour_vehicles_equal_stock(cars: list[tuple[float, int]], lane_k: int) -> None:
    # Repeated positions on purpose: the tie rules (front = the last object at the nearest
    # s, rear = the first) must match the loop's.
    road, vehicles = _road_with_vehicles([c[0] for c in cars], [c[1] for c in cars])
    lane_index = (*vehicles[0].lane_index[:2], lane_k)
    for v in vehicles:
        fast = road.neighbour_vehicles(v, lane_index)
        with fast_highway.disabled():
            stock = road.neighbour_vehicles(v, lane_index)
        assert fast == stock


def test_unsupported_highway_env_version_is_left_alone(monkeypatch: pytest.MonkeyPatch) -> None:
    fast_highway.uninstall()
    monkeypatch.setattr(fast_highway.highway_env, "__version__", "0.0.1")
    monkeypatch.setattr(fast_highway._State, "warned", False)
    original = StraightLane.local_coordinates
    with pytest.warns(RuntimeWarning, match="0.0.1"):
        assert fast_highway.install() is False
    assert StraightLane.local_coordinates is original
    assert not fast_highway.installed()


def test_uninstall_restores_every_function() -> None:
    patched = [getattr(owner, name) for owner, name, _ in fast_highway._PATCHES]
    fast_highway.uninstall()
    stock = [getattr(owner, name) for owner, name, _ in fast_highway._PATCHES]
    assert all(a is not b for a, b in zip(patched, stock, strict=True))
    assert all(m.np is np for m in fast_highway._CLIP_MODULES)
    fast_highway.install()
    assert [getattr(owner, name) for owner, name, _ in fast_highway._PATCHES] == patched


def test_fast_clip_keeps_numpys_types_and_values() -> None:
    clip = fast_highway._fast_clip
    for x, lo, hi in [(0.3, -1, 1), (-2.0, -1, 1), (5.0, 0, 2.5), (np.float64(0.7), -0.5, 0.5)]:
        got, want = clip(x, lo, hi), np.clip(x, lo, hi)
        assert type(got) is type(want)
        assert got == want
    assert type(clip(3, 0, 2)) is type(np.clip(3, 0, 2))  # ints go to numpy
    assert np.isnan(clip(float("nan"), 0.0, 1.0))


# ----------------------------------------------------------------------- lockstep episodes
def _tiny_model(head: str) -> VADLikePlanner:
    torch.manual_seed(3)
    return VADLikePlanner(PlannerConfig(head=head, d_model=16, num_heads=2, num_layers=1))


@pytest.mark.slow
def test_a_lockstep_group_of_one_is_bit_identical_to_run_episode() -> None:
    model = _tiny_model("topology")
    cfg = EpisodeConfig(duration=4.0, controller="pure_pursuit")
    single = run_episode(ModelPolicy(model), "merge", SEEDS[0], cfg, reference_distance=30.0)
    (group,) = run_episodes(
        ModelPolicy(model), "merge", [SEEDS[0]], cfg, reference_distances=[30.0]
    )
    assert _log_bytes(single) == _log_bytes(group)
    assert dataclasses.asdict(single.metrics) == dataclasses.asdict(group.metrics)


@pytest.mark.slow
def test_lockstep_episodes_do_not_depend_on_their_group() -> None:
    # Each episode of a group gets the plans it would get alone, up to the rounding of a
    # batched forward pass: compare the first frame's plans and the episodes' lengths.
    model = _tiny_model("single")
    cfg = EpisodeConfig(duration=3.0, controller="pure_pursuit")
    seeds = split_seeds("test", 3)
    policy = ModelPolicy(model)
    episodes = [highway.open_episode("overtake", s, cfg, reference_distance=30.0) for s in seeds]
    batched = policy.plan_batch(episodes)
    for episode, plan in zip(episodes, batched, strict=True):
        alone = policy.plan_batch([episode])[0]
        np.testing.assert_allclose(plan, alone, atol=1e-4)
    group = run_episodes(policy, "overtake", seeds, cfg, reference_distances=[30.0] * 3)
    assert [r.metrics.seed for r in group] == seeds
    assert all(r.log.scenario == "overtake" for r in group)


def test_topology_policy_counts_the_slots_it_chose() -> None:
    model = _tiny_model("topology")
    cfg = EpisodeConfig(duration=2.0, controller="pure_pursuit")
    policy = ModelPolicy(model)
    results = run_episodes(policy, "highway", SEEDS, cfg, reference_distances=[30.0, 30.0])
    for r in results:
        counts = policy.slot_counts[("highway", r.metrics.seed)]
        assert len(counts) == 4
        assert sum(counts) == math.ceil((len(r.log) - 1) / 5)  # one plan per 2 Hz frame


def test_evaluate_groups_episodes_and_keeps_their_order() -> None:
    model = _tiny_model("topology")
    cfg = EpisodeConfig(duration=1.0, controller="pure_pursuit")
    path_model = model
    episodes = [("merge", SEEDS[0]), ("merge", SEEDS[1]), ("highway", SEEDS[0])]
    cl._MODELS["tiny"] = (path_model, {"variant": "tiny"})
    try:
        results = evaluate(
            PolicySpec("model", "tiny", name="m"),
            episodes,
            cfg,
            references={e: 20.0 for e in episodes},
            workers=1,
            batch=2,
        )
    finally:
        cl._MODELS.pop("tiny")
    assert [(r.log.scenario, r.log.seed) for r in results] == episodes
    assert all(r.policy == "m" and r.slots is not None for r in results)
    with pytest.raises(ValueError, match="batch"):
        evaluate(PolicySpec("lane_keep"), episodes, cfg, batch=0)


# ----------------------------------------------------------------------- perception
def _naive_crop(network: Any, chain: list[Any], xy: np.ndarray, back: float, ahead: float):
    # perception._crop_chain as it was, one lane.position call per point (the oracle)
    segs = [network.get_lane(k) for k in chain]
    lengths = np.array([ln.length for ln in segs])
    offsets = np.concatenate([[0.0], np.cumsum(lengths)])
    dists = [ln.distance(xy) for ln in segs]
    j = int(np.argmin(dists))
    s = offsets[j] + float(np.clip(segs[j].local_coordinates(xy)[0], 0.0, lengths[j]))
    grid = np.linspace(max(0.0, s - back), min(offsets[-1], s + ahead), POINTS)
    seg_of = np.clip(np.searchsorted(offsets, grid, side="right") - 1, 0, len(segs) - 1)
    pts = np.array(
        [segs[i].position(float(g - offsets[i]), 0.0) for i, g in zip(seg_of, grid, strict=True)]
    )
    return pts, float(dists[j])


def _naive_agents(env: Any) -> np.ndarray:
    # the per-agent loop of perception.observe_frame as it was (the oracle)
    u = env.unwrapped
    ego = u.vehicle
    others = perception.perceivable(u.road, ego)
    dist = np.array([np.linalg.norm(v.position - ego.position) for v in others])
    order = [
        i for i in np.argsort(dist, kind="stable") if dist[i] <= perception.Perception().agent_range
    ]
    out = np.zeros((MAX_AGENTS, 7), dtype=np.float32)
    for slot, i in enumerate(order[:MAX_AGENTS]):
        v = others[i]
        xy = frames.world_to_ego(v.position, ego.position, ego.heading)
        vel = frames.vector_to_ego(perception._velocity(v), ego.heading)
        h = frames.heading_to_ego(v.heading, ego.heading)
        out[slot] = (xy[0], xy[1], h, v.LENGTH, v.WIDTH, vel[0], vel[1])
    return out


@pytest.mark.parametrize("scenario", ["highway", "merge", "roundabout"])
def test_perception_equals_the_per_point_and_per_agent_oracles(scenario: str) -> None:
    env = make_env(scenario_by_name(scenario), SEEDS[0])
    u = env.unwrapped
    for _ in range(6):  # a few frames into the episode: traffic around, curved lanes
        u.step(None)
        ego = u.vehicle
        for chain in perception.lane_chains(u.road.network):
            fast = perception._crop_chain(u.road.network, chain, ego.position, 15.0, 45.0)
            slow = _naive_crop(u.road.network, chain, ego.position, 15.0, 45.0)
            assert fast[1] == slow[1]
            assert fast[0].tobytes() == slow[0].tobytes()
        got = perception.observe(env, perception.Perception.exact())["agent_states"]
        assert got.tobytes() == _naive_agents(env).tobytes()


@pytest.mark.parametrize("scenario", ["merge", "roundabout", "intersection"])
def test_closest_lane_equals_stock_on_every_kind_of_lane(scenario: str) -> None:
    # merge has sine lanes (the ramp), roundabout and intersection circular ones: only
    # plain straight lanes take the fast distance, the rest their own heading_at
    env = make_env(scenario_by_name(scenario), SEEDS[0])
    network = env.unwrapped.road.network
    rng = np.random.default_rng(0)
    lanes = list(network.lanes_dict().values())
    for _ in range(300):
        lane = lanes[int(rng.integers(len(lanes)))]
        p = lane.position(float(rng.uniform(-10, lane.length + 10)), float(rng.normal(0, 4)))
        heading = None if rng.uniform() < 0.2 else float(rng.uniform(-7, 7))
        fast = network.get_closest_lane_index(p, heading)
        d_fast = [ln.distance_with_heading(p, heading) for ln in lanes]
        with fast_highway.disabled():
            assert network.get_closest_lane_index(p, heading) == fast
            assert [ln.distance_with_heading(p, heading) for ln in lanes] == d_fast
