"""Tests of the CARLA world's expert: every scenario, red lights, making way, executed noise."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("torchdrivesim")
pytest.importorskip("lanelet2")

from examples.vad_like.closed_loop import run_episode
from examples.vad_like.episodes import EpisodeConfig, split_seeds
from examples.vad_like.noise import DEFAULT_NOISE
from examples.vad_like.worlds import get_world
from examples.vad_like.worlds.carla.episode import LaneKeepPolicy
from examples.vad_like.worlds.carla.scenarios import SCENARIO_NAMES, build_world, sites
from examples.vad_like.worlds.carla.world import path_stops, step_worlds
from torchdrivesim.traffic_lights import TrafficLightState

CFG = EpisodeConfig(world="carla", controller="pure_pursuit", duration=20.0)


@pytest.mark.parametrize("scenario", SCENARIO_NAMES)
def test_expert_completes_its_routes_without_infractions(scenario: str) -> None:
    world = get_world("carla")
    for seed in [*split_seeds("test", 2), *split_seeds("train", 1)]:
        result = world.run_expert(scenario, seed, CFG)
        assert result.infractions == {}, (seed, result.infractions)
        assert result.b2d_success, (seed, result.metrics.route_completion)
        assert result.metrics.driving_score == pytest.approx(100.0)
        assert result.metrics.success
        assert not result.log.collision.any()


def test_every_scenario_has_sites() -> None:
    for name in SCENARIO_NAMES:
        assert len(sites("Town06", name)) >= 3, name


def _hold_red(world: object, actor: str) -> None:
    lights = world.lights  # type: ignore[attr-defined]
    for k, fsm in enumerate(lights.traffic_fsms):
        reds = [
            i
            for i, st in enumerate(fsm.states)
            if actor in st.actor_states and st.actor_states[actor] == TrafficLightState.red
        ]
        if reds:
            machines = [
                [m.current_state.sequence_number, m.time_remaining] for m in lights.traffic_fsms
            ]
            machines[k] = [reds[0], 1e6]
            lights.set_to(machines)
            return
    raise AssertionError(f"light {actor} is never red")


def test_expert_stops_at_a_red_light() -> None:
    seed = split_seeds("test", 1)[0]
    world = build_world("traffic_light", seed)
    stops = [(s, a) for s, a in path_stops(world.town, world.route) if s > world.route_s + 5.0]
    s_stop, actor = stops[0]
    _hold_red(world, actor)
    for _ in range(250):
        step_worlds([world])
    assert world.route_s < s_stop
    assert world.v[0] < 0.2  # standing at the line
    assert s_stop - world.route_s < 12.0
    assert not any(r.red_light for r in world.records)


def test_expert_executes_its_noise() -> None:
    seed = split_seeds("test", 1)[0]
    lateral = {}
    for label, noise in (("clean", None), ("noisy", DEFAULT_NOISE)):
        world = build_world("cut_in", seed, noise=noise)
        lat = []
        for _ in range(60):
            step_worlds([world])
            lat.append(world.ego.lat)
        lateral[label] = np.array(lat)
    assert np.abs(lateral["clean"]).max() < 0.15
    assert 0.2 < np.abs(lateral["noisy"]).max() < 0.6


def test_expert_makes_way_for_an_emergency_vehicle() -> None:
    seed = split_seeds("test", 1)[0]
    world = build_world("give_way", seed)
    rescue = next(j for j, d in enumerate(world.drivers) if d.emergency)
    assert world._behind(0, rescue, 20.0)  # it starts well behind the ego
    yielded = False
    for _ in range(200):
        step_worlds([world])
        yielded |= world.ego.yielding
    assert yielded
    assert world._behind(rescue, 0, 0.0)  # it got past
    assert sum(r.blocking for r in world.records) * 0.1 < 2.0
    # a driver blind to it holds it up: Bench2Drive's yield infraction
    result = run_episode(LaneKeepPolicy(), "give_way", seed, CFG, reference_distance=1.0)
    assert result.infractions == {"yield_emergency_vehicle_infractions": 1}
    assert result.metrics.driving_score == pytest.approx(70.0)
    assert not result.b2d_success


def test_clean_labels_stand_still_while_the_ego_stands() -> None:
    # val seed 100001: the ego waits at a red light for several frames
    data = get_world("carla").generate_episode(
        "traffic_light", split_seeds("val", 2)[1], noise=DEFAULT_NOISE
    )
    standing = data["ego_state"][:, 0] < 0.5
    assert standing.sum() >= 4
    # sideways, the logged future stands still, and so does the clean one (no wobble taken
    # out of a vehicle that cannot follow it; before: steps of up to 0.37 m)
    lateral = data["ego_future"][standing][..., 1]
    clean = data["ego_future_clean"][standing][..., 1]
    assert np.abs(np.diff(lateral, axis=1)).max() < 0.05
    assert np.abs(np.diff(clean, axis=1)).max() < 0.05
