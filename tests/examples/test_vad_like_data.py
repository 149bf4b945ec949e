"""Driving data of the VAD-like example: scenarios, frame conversion, labels, cache."""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import pytest
import torch

pytest.importorskip("highway_env")
warnings.filterwarnings("ignore", category=DeprecationWarning, module="gymnasium.*")

from examples.vad_like import data, samples  # noqa: E402
from examples.vad_like.episodes import SPLITS, split_seeds  # noqa: E402
from examples.vad_like.noise import ExpertNoise, apply_expert_noise  # noqa: E402
from examples.vad_like.worlds import highway  # noqa: E402
from examples.vad_like.worlds.highway import data as hdata  # noqa: E402
from examples.vad_like.worlds.highway import frames, perception, sim  # noqa: E402
from examples.vad_like.worlds.highway.episode import LaneKeepPolicy  # noqa: E402
from examples.vad_like.worlds.highway.scenarios import SCENARIOS, scenario_by_name  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def short(name: str, duration: float = 2.0):
    return dataclasses.replace(scenario_by_name(name), duration=duration)


# ------------------------------------------------------------------------------ frames
def test_world_to_ego_known_points() -> None:
    # Ego at (10, 5) facing +y of highway-env (down on screen): in the flipped world it
    # faces -y, so the point 3 m further down is ahead and x - 1 is on its right.
    ego_xy, heading = np.array([10.0, 5.0]), math.pi / 2
    pts = np.array([[10.0, 8.0], [9.0, 5.0], [11.0, 5.0], [10.0, 5.0]])
    out = frames.world_to_ego(pts, ego_xy, heading)
    np.testing.assert_allclose(out, [[3.0, 0.0], [0.0, -1.0], [0.0, 1.0], [0.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(
        frames.vector_to_ego(np.array([0.0, 2.0]), heading), [2.0, 0.0], atol=1e-12
    )
    assert frames.heading_to_ego(math.pi / 2 + 0.3, heading) == pytest.approx(-0.3)


@pytest.mark.parametrize("angle", [0.0, 0.7, -2.0, 3.0])
def test_world_to_ego_lane_geometry(angle: float) -> None:
    from highway_env.road.lane import StraightLane

    start = np.array([3.0, -4.0])
    lane = StraightLane(start, start + 100.0 * np.array([math.cos(angle), math.sin(angle)]))
    s = 30.0
    ego_xy, ego_h = lane.position(s, 0.0), lane.heading_at(s)
    # highway-env's positive lateral offset is right of travel: negative y in the ego frame.
    np.testing.assert_allclose(
        frames.world_to_ego(lane.position(s, 2.0), ego_xy, ego_h), [0.0, -2.0], atol=1e-9
    )
    np.testing.assert_allclose(
        frames.world_to_ego(lane.position(s + 5.0, -1.0), ego_xy, ego_h), [5.0, 1.0], atol=1e-9
    )


# --------------------------------------------------------------------------- episodes
def test_splits_disjoint() -> None:
    ranges = list(SPLITS.values())
    for i, a in enumerate(ranges):
        for b in ranges[i + 1 :]:
            assert not set(a) & set(b)
    assert split_seeds("val", 3) == [SPLITS["val"][0], SPLITS["val"][1], SPLITS["val"][2]]
    with pytest.raises(ValueError, match="split"):
        split_seeds("nope", 1)


@pytest.mark.slow
@pytest.mark.parametrize("name", [s.name for s in SCENARIOS])
def test_episode_format(name: str) -> None:
    scenario = short(name)
    data = hdata.generate_episode(scenario, 1, relabel=True)
    n = len(data["frame"])
    assert n == 4
    assert set(data) == set(samples.keys(relabel=True)) == set(samples.SHAPES)
    for key, (shape, dtype) in samples.SHAPES.items():
        assert data[key].shape == (n, *shape), key
        assert data[key].dtype == np.dtype(dtype), key
        if data[key].dtype.kind == "f":
            assert np.isfinite(data[key]).all(), key
    assert (data["lane_mask"] == data["point_mask"].any(-1)).all()
    assert (data["centerlines"][~data["point_mask"]] == 0).all()
    assert data["lane_mask"].sum(-1).min() >= 1
    # masks are prefixes: nearest-first packing
    for mask in (data["lane_mask"], data["agent_mask"]):
        assert (np.diff(mask.astype(int), axis=-1) <= 0).all()
    assert not data["agent_future_mask"][~data["agent_mask"]].any()
    assert data["ego_future_mask"].all()
    # the expert moves forward, the goal lies ahead, the lane width is highway-env's
    assert (data["ego_future_clean"][:, -1, 0] > 0).all()
    assert (data["goal"][:, 0] > 0).all()
    np.testing.assert_allclose(data["ego_state"][:, 3], 4.0)
    np.testing.assert_allclose(data["ego_size"], np.tile([5.0, 2.0], (n, 1)))
    # agent 0's first future step is near its current position plus velocity * DT
    if data["agent_future_mask"][:, 0, 0].any():
        k = int(np.flatnonzero(data["agent_future_mask"][:, 0, 0])[0])
        st = data["agent_states"][k, 0]
        moved = data["agent_future"][k, 0, 0] - st[:2]
        assert np.linalg.norm(moved - st[5:7] * samples.DT) < 0.5 * np.linalg.norm(st[5:7]) + 1.0
    expected = {"roundabout", "intersection"}
    assert (data["command"] > 0).all() == (name in expected)
    assert (data["scenario"] == SCENARIOS.index(scenario_by_name(name))).all()


# ---------------------------------------------------------------- lane filter vs sim
def test_filter_agrees_with_side_lanes() -> None:
    targets = pytest.importorskip("pgs_supervision.targets")
    checked = 0
    for seed in (0, 3, 5):
        env = sim.make_env(scenario_by_name("highway"), seed)
        u = env.unwrapped
        for _ in range(12):
            ego = u.vehicle
            network = u.road.network
            index = network.get_closest_lane_index(ego.position, ego.heading)
            lat = network.get_lane(index).local_coordinates(ego.position)[1]
            if abs(lat) < 0.5 and abs(ego.heading) < 0.05:
                lanes = perception.perceive_lanes(env, perception.Perception.exact())
                pts = torch.from_numpy(lanes.points).float()[None]
                pmask = torch.from_numpy(lanes.point_mask)[None]
                rel = targets.filter_relevant_lanes(pts, lane_width=4.0, point_mask=pmask)
                got = [
                    None if int(i) < 0 else lanes.chains[int(i)][0] for i in rel.index[0].tolist()
                ]
                sides = network.side_lanes(index)
                left = (index[0], index[1], index[2] - 1)
                right = (index[0], index[1], index[2] + 1)
                assert got[0] == index
                assert got[1] == (left if left in sides else None)
                assert got[2] == (right if right in sides else None)
                checked += 1
            u.step(None)
        env.close()
    assert checked >= 10


# ------------------------------------------------------------------------------ noise
def test_noise_function() -> None:
    fut = np.stack([np.arange(1, 7) * 5.0, np.zeros(6)], -1).astype(np.float32)
    dh = np.zeros(6)
    t = np.arange(1, 7) * 0.5
    assert apply_expert_noise(fut, dh, t, ExpertNoise(), 1.0) is fut
    out = apply_expert_noise(fut, dh, t, ExpertNoise(amplitude=0.5, period=3.0), 0.0)
    np.testing.assert_allclose(out[:, 0], fut[:, 0])
    np.testing.assert_allclose(out[:, 1], 0.5 * np.sin(2 * np.pi * t / 3.0), atol=1e-6)
    # a left turn drifts outwards (to the right) by turn_drift * heading change
    turn = apply_expert_noise(fut, np.full(6, 0.5), t, ExpertNoise(turn_drift=2.0), 0.0)
    np.testing.assert_allclose(
        turn - fut, np.tile([math.sin(0.5), -math.cos(0.5)], (6, 1)), atol=1e-6
    )


def _lane_offsets(noise: ExpertNoise, frames: int = 12) -> np.ndarray:
    """Per 0.5 s frame: the ego's lateral offset from the nearest perceived centerline."""
    env = sim.make_env(scenario_by_name("highway"), 3, noise=noise, config={"vehicles_count": 1})
    out = []
    for _ in range(frames):
        obs = perception.observe(env, perception.Perception.exact())
        pts, mask = obs["centerlines"][0], obs["point_mask"][0]
        i = int(np.argmin(np.where(mask, np.abs(pts[:, 0]), np.inf)))
        out.append(float(pts[i, 1]))
        env.unwrapped.step(None)
    env.close()
    return np.array(out)


@pytest.mark.slow
def test_executed_noise_shows_up_in_later_inputs() -> None:
    """The noisy expert drives its offset: later frames' inputs differ, not only labels."""
    clean = _lane_offsets(ExpertNoise())
    noisy = _lane_offsets(ExpertNoise(amplitude=0.8, period=3.0))
    assert abs(noisy[0] - clean[0]) < 1e-6  # the same start state
    assert np.abs(clean).max() < 0.15  # alone on the road the clean expert keeps the centre
    assert np.abs(noisy[2:]).max() > 0.4  # the wobble is in the inputs
    assert np.sign(noisy[2:]).min() < 0 < np.sign(noisy[2:]).max()  # both sides: it oscillates


@pytest.mark.slow
def test_noisy_labels_deterministic_and_clean_reference() -> None:
    scenario = short("merge")
    clean = hdata.generate_episode(scenario, 2, noise=ExpertNoise())
    np.testing.assert_array_equal(clean["ego_future"], clean["ego_future_clean"])
    noise = ExpertNoise(amplitude=0.3, period=2.0, turn_drift=1.0)
    a = hdata.generate_episode(scenario, 2, noise=noise)
    b = hdata.generate_episode(scenario, 2, noise=noise)
    np.testing.assert_array_equal(a["ego_future"], b["ego_future"])
    offset = np.linalg.norm(a["ego_future"] - a["ego_future_clean"], axis=-1)
    assert offset.max() > 0.05
    assert offset.max() <= 0.3 + 1.0 * np.pi + 1e-4
    # the noise is executed: the driven future itself differs from the clean expert's
    assert np.abs(a["ego_future"][:, :, 1] - clean["ego_future"][:, :, 1]).max() > 0.05


@pytest.mark.slow
def test_clean_branch_labels_reproduce_the_clean_experts_logged_future() -> None:
    """A branch copies the whole world: the clean expert's branches drive its logged future.

    Every frame's branch of the clean expert drives exactly the future it logged.
    """
    scenario = short("overtake", 6.0)
    plain = hdata.generate_episode(scenario, 4, noise=ExpertNoise())
    data = hdata.generate_episode(scenario, 4, noise=ExpertNoise(), relabel=True)
    assert set(data) == set(samples.keys(relabel=True)) == {*samples.KEYS, "ego_future_expert"}
    assert set(plain) == set(samples.KEYS)
    assert len(data["frame"]) == len(plain["frame"]) > 0
    np.testing.assert_array_equal(data["ego_future_expert"], data["ego_future"])


@pytest.mark.slow
def test_branch_labels_leave_the_episode_alone_and_recover_from_the_noise() -> None:
    scenario = short("merge", 8.0)
    noise = ExpertNoise(amplitude=1.0, period=4.0, turn_drift=2.5)
    plain = hdata.generate_episode(scenario, 3, noise=noise)
    data = hdata.generate_episode(scenario, 3, noise=noise, relabel=True)
    # The branches do not touch the simulated episode (no frame's branch crashed here).
    assert len(data["frame"]) == len(plain["frame"]) > 0
    for key in samples.KEYS:
        np.testing.assert_array_equal(data[key], plain[key], err_msg=key)
    expert, noisy, centre = data["ego_future_expert"], data["ego_future"], data["ego_future_clean"]
    assert np.abs(expert - noisy).max() > 0.1  # the clean expert drives another future
    # From the same state, the clean expert's future is continuous with the present (no
    # jump to the lane centre at the first step, as the offset-subtracted label has) and
    # ends nearer the lane centre than the noisy expert's.
    assert np.abs(expert[:, 0, 1]).mean() < np.abs(centre[:, 0, 1]).mean()
    end = slice(-2, None)
    assert np.abs(expert - centre)[:, end, 1].mean() < np.abs(noisy - centre)[:, end, 1].mean()


@pytest.mark.slow
def test_policy_episode_frame_zero_is_the_experts_and_labels_follow_the_expert() -> None:
    """DAgger data start where the expert's do: the first sample is the clean expert's.

    At the start the policy and the expert are in the same state, so perception and label
    of frame 0 agree bit for bit.
    """
    scenario = short("merge", 5.0)
    data = hdata.generate_policy_episode(LaneKeepPolicy(), scenario, 4)
    expert = hdata.generate_episode(scenario, 4, noise=ExpertNoise())
    assert set(data) == set(samples.keys(relabel=True))
    assert len(data["frame"]) == 10
    np.testing.assert_array_equal(data["frame"], np.arange(10))
    for key in samples.KEYS:
        if key not in ("agent_future", "agent_future_mask", "decision"):
            np.testing.assert_array_equal(data[key][0], expert[key][0], err_msg=key)
    np.testing.assert_array_equal(data["ego_future"], data["ego_future_expert"])
    # the labels start at the ego and drive forward along the road
    assert (data["ego_future"][:, 0, 0] > 0).all()
    assert (np.diff(data["ego_future"][..., 0], axis=-1) > 0).all()
    # the last frames' agent futures run past the episode's end: masked, never invented
    assert not data["agent_future_mask"][-1].any()


def test_branch_labels_have_their_own_cache_file(tmp_path) -> None:
    scenario = short("merge", 1.0)
    plain = data.cache_path("highway", [scenario], [0, 1], directory=tmp_path)
    assert (
        data.cache_path("highway", [scenario], [0, 1], relabel=False, directory=tmp_path) == plain
    )
    assert data.cache_path("highway", [scenario], [0, 1], relabel=True, directory=tmp_path) != plain


# ------------------------------------------------------------------------------ cache
@pytest.mark.slow
def test_cache_round_trip(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    scenario = short("merge", 1.0)
    kwargs = {"workers": 0, "progress": False, "directory": tmp_path}
    first = data.generate("highway", [scenario], [0, 1], **kwargs)
    path = data.cache_path("highway", [scenario], [0, 1], directory=tmp_path)
    assert path.exists()
    assert first["frame"].shape == (4,)

    def fail(*args, **kw):
        raise AssertionError("regenerated instead of reading the cache")

    monkeypatch.setattr(highway, "generate_episode", fail)
    second = data.generate("highway", [scenario], [0, 1], **kwargs)
    assert second.keys() == first.keys()
    for key in first:
        assert torch.equal(first[key], second[key]), key
    assert data.cache_path("highway", [scenario], [0, 2], directory=tmp_path) != path
    with pytest.raises(AssertionError, match="regenerated"):
        data.generate("highway", [scenario], [0, 1], noise=ExpertNoise(), **kwargs)

    ds = samples.DrivingDataset(first)
    assert len(ds) == 4
    batch = samples.collate([ds[0], ds[3]])
    assert batch["centerlines"].shape == (2, samples.MAX_LANES, samples.POINTS, 2)
    assert batch["command"].dtype == torch.long
    assert torch.equal(batch["seed"], torch.tensor([0, 1]))


# ----------------------------------------------------------------------- closed loop
@pytest.mark.parametrize("name", ["overtake", "merge", "roundabout"])
def test_control_env_matches_expert_start(name: str) -> None:
    scenario = scenario_by_name(name)
    expert = sim.make_env(scenario, 4)
    control = sim.make_env(scenario, 4, for_control=True)
    ue, uc = expert.unwrapped, control.unwrapped
    np.testing.assert_allclose(uc.vehicle.position, ue.vehicle.position)
    assert uc.pgs_command == ue.pgs_command
    a, b = (
        perception.observe(expert, perception.Perception.exact()),
        perception.observe(control, perception.Perception.exact()),
    )
    for key in ("centerlines", "lane_mask", "goal", "command"):
        np.testing.assert_allclose(a[key], b[key], atol=1e-5, err_msg=key)
    uc.step(np.array([0.5, 0.0], dtype=np.float32))
    obs = perception.observe(control)
    assert obs["centerlines"].shape == (samples.MAX_LANES, samples.POINTS, 2)
    assert obs["agent_states"].shape == (samples.MAX_AGENTS, 7)
    assert np.isfinite(obs["goal"]).all()


@pytest.mark.parametrize("for_control", [False, True])
def test_dropping_the_env_observation_changes_no_episode(for_control: bool) -> None:
    # The default env computes no Kinematics observation; every vehicle must still move
    # exactly as in an env that computes it (the observation only reads the road).
    scenario = scenario_by_name("merge")
    envs = [
        sim.make_env(scenario, 3, for_control=for_control, env_observation=keep)
        for keep in (True, False)
    ]
    assert envs[0].unwrapped.observation_type.observe().size > 0
    assert envs[1].unwrapped.observation_type.observe().size == 0
    action = np.array([0.3, 0.05], dtype=np.float32) if for_control else None
    for _ in range(12):
        for env in envs:
            env.unwrapped.step(action)
        a, b = (e.unwrapped.road.vehicles for e in envs)
        assert len(a) == len(b)
        for va, vb in zip(a, b, strict=True):
            assert np.array_equal(va.position, vb.position)
            assert va.heading == vb.heading and va.speed == vb.speed
            assert va.crashed == vb.crashed


def test_to_tensors_keeps_scalar_shapes() -> None:
    out = samples.to_tensors(
        {"command": np.array(2, dtype=np.int64), "goal": np.zeros(2, np.float32)}
    )
    assert out["command"].shape == ()
    assert out["goal"].shape == (2,)
