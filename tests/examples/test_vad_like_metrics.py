"""Tests of the closed-loop metrics (examples/vad_like/metrics.py)."""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np
import pytest
import torch
from examples.vad_like.metrics import (
    EpisodeLog,
    EpisodeMetrics,
    PenaltyFactors,
    aggregate,
    bootstrap_ci,
    count_events,
    episode_metrics,
    hierarchical_bootstrap_ci,
    lane_change_mask,
    lane_departure_mask,
    step_durations,
)

DT = 0.1
N = 101  # 10 s at 10 Hz


def _log(**overrides: Any) -> EpisodeLog:
    """A clean 10 s episode at 10 m/s in the centre of lane 1 (4 m wide, ego 2 m wide)."""
    t = DT * np.arange(N)
    base: dict[str, Any] = {
        "time": t,
        "position": np.stack([10.0 * t, np.full(N, 4.0)], -1),
        "heading": np.zeros(N),
        "speed": np.full(N, 10.0),
        "acceleration": np.zeros(N),
        "lane_id": np.ones(N, dtype=int),
        "lateral_offset": np.zeros(N),
        "lane_width": 4.0,
        "collision": np.zeros(N, dtype=bool),
        "on_road": np.ones(N, dtype=bool),
        "route_distance": 10.0 * t,
        "scenario": "straight",
    }
    base.update(overrides)
    return EpisodeLog(**base)


REF = 100.0  # the expert covers 100 m in 10 s


# --------------------------------------------------------------------------- episodes


def test_clean_episode_scores_perfectly() -> None:
    m = episode_metrics(_log(), REF)
    assert m.success
    assert not m.collision
    assert not m.off_road
    assert m.num_collisions == 0
    assert m.num_off_road == 0
    assert m.lane_departure_time == 0.0
    assert m.route_progress == pytest.approx(1.0)
    assert m.route_completion == pytest.approx(100.0)
    assert m.infraction_penalty == 1.0
    assert m.driving_score == pytest.approx(100.0)
    assert m.mean_speed == pytest.approx(10.0)
    assert m.mean_abs_jerk == 0.0
    assert m.duration == pytest.approx(10.0)


def test_collision_is_scored_with_the_carla_vehicle_factor() -> None:
    collision = np.zeros(N, dtype=bool)
    collision[60:] = True  # one crash, contact persists
    distance = np.minimum(10.0 * DT * np.arange(N), 60.0)  # stopped at the crash
    m = episode_metrics(_log(collision=collision, route_distance=distance, completed=False), REF)
    assert m.collision
    assert not m.success
    assert m.num_collisions == 1
    assert m.infraction_penalty == pytest.approx(0.60)
    assert m.route_completion == pytest.approx(60.0)
    assert m.driving_score == pytest.approx(60.0 * 0.60)


def test_two_collision_events_compound() -> None:
    collision = np.zeros(N, dtype=bool)
    collision[[10, 11, 50]] = True
    m = episode_metrics(_log(collision=collision), REF)
    assert m.num_collisions == 2
    assert m.infraction_penalty == pytest.approx(0.60**2)
    assert not m.success


def test_off_road_is_penalised_and_not_a_lane_departure() -> None:
    on_road = np.ones(N, dtype=bool)
    on_road[30:40] = False
    offset = np.zeros(N)
    offset[30:40] = 3.0  # off the road, far from any lane centre
    m = episode_metrics(_log(on_road=on_road, lateral_offset=offset), REF)
    assert m.off_road
    assert m.num_off_road == 1
    assert not m.success
    assert m.lane_departure_time == 0.0
    assert m.infraction_penalty == pytest.approx(0.65)
    assert m.driving_score == pytest.approx(65.0)


def test_lane_departure_time_and_penalty() -> None:
    offset = np.zeros(N)
    offset[20:40] = 1.2  # 1.2 + 1.0 > 2.0: straddling, 20 steps = 2.0 s
    offset[60:70] = -1.5  # the other side, 1.0 s
    offset[80:90] = 0.9  # 0.9 + 1.0 < 2.0: inside the lane
    m = episode_metrics(_log(lateral_offset=offset), REF)
    assert m.lane_departure_time == pytest.approx(3.0)
    assert m.infraction_penalty == pytest.approx(0.98**3.0)
    assert m.success  # a departure is penalised, not a failure
    assert m.driving_score == pytest.approx(100.0 * 0.98**3.0)


def test_lane_departure_uses_ego_and_lane_width() -> None:
    offset = np.full(N, 1.2)
    assert episode_metrics(_log(lateral_offset=offset), REF).lane_departure_time > 9.9
    # narrower car: 1.2 + 0.7 < 2.0, no departure
    assert episode_metrics(_log(lateral_offset=offset, ego_width=1.4), REF).lane_departure_time == 0
    # wider lane: 1.2 + 1.0 < 2.5, no departure
    assert (
        episode_metrics(_log(lateral_offset=offset, lane_width=5.0), REF).lane_departure_time == 0
    )
    # exactly on the line is not straddling (strict inequality)
    assert episode_metrics(_log(lateral_offset=np.full(N, 1.0)), REF).lane_departure_time == 0


def _lane_change_offsets() -> tuple[np.ndarray, np.ndarray]:
    """Move from lane 1 to lane 2 (4 m to the left) between t = 4 s and t = 6 s."""
    t = DT * np.arange(N)
    y = np.clip((t - 4.0) / 2.0, 0.0, 1.0) * 4.0  # lateral position relative to lane 1
    lane = np.where(y > 2.0, 2, 1)
    offset = np.where(lane == 2, y - 4.0, y)
    return lane, offset


def test_lane_change_is_not_a_departure() -> None:
    lane, offset = _lane_change_offsets()
    log = _log(lane_id=lane, lateral_offset=offset)
    straddling = np.abs(offset) + 1.0 > 2.0
    assert straddling.sum() > 5  # the body does cross the line ...
    assert lane_departure_mask(log).sum() == 0  # ... during a lane change
    m = episode_metrics(log, REF)
    assert m.lane_departure_time == 0.0
    assert m.infraction_penalty == 1.0


def test_same_drift_without_lane_change_is_a_departure() -> None:
    """The lane-change test can fail: without the lane-id change the straddle counts."""
    _, offset = _lane_change_offsets()
    drift = np.where(np.abs(offset) > 0, np.abs(offset), 0.0)
    m = episode_metrics(_log(lateral_offset=np.minimum(drift, 1.9)), REF)
    assert m.lane_departure_time > 0.5


def test_straddle_long_after_a_lane_change_counts() -> None:
    lane, offset = _lane_change_offsets()
    offset = offset.copy()
    offset[90:] = 1.5  # 3 s after the change, outside the 2 s window
    m = episode_metrics(_log(lane_id=lane, lateral_offset=offset), REF)
    assert m.lane_departure_time == pytest.approx(1.1)  # steps 90..100, 11 x 0.1 s


def test_explicit_lane_change_flag_overrides_the_window() -> None:
    offset = np.full(N, 1.5)
    flag = np.zeros(N, dtype=bool)
    flag[:50] = True
    m = episode_metrics(_log(lateral_offset=offset, lane_change=flag), REF)
    assert m.lane_departure_time == pytest.approx(5.1)


@pytest.mark.parametrize(
    ("travelled", "progress", "completion"),
    [(50.0, 0.5, 50.0), (100.0, 1.0, 100.0), (125.0, 1.25, 100.0), (0.0, 0.0, 0.0)],
)
def test_route_progress_relative_to_reference(
    travelled: float, progress: float, completion: float
) -> None:
    distance = np.linspace(0.0, travelled, N) + 7.0  # an offset start does not count
    m = episode_metrics(_log(route_distance=distance), REF)
    assert m.route_progress == pytest.approx(progress)
    assert m.route_completion == pytest.approx(completion)
    assert m.driving_score == pytest.approx(completion)


def test_mean_abs_jerk_from_acceleration_differences() -> None:
    t = DT * np.arange(N)
    ramp = _log(acceleration=0.5 * t)  # constant jerk 0.5 m/s^3
    assert episode_metrics(ramp, REF).mean_abs_jerk == pytest.approx(0.5)
    step = np.where(t < 5.0, 0.0, 2.0)  # one jump of 2 m/s^2 in 0.1 s
    assert episode_metrics(_log(acceleration=step), REF).mean_abs_jerk == pytest.approx(
        20.0 / (N - 1)
    )
    zigzag = np.where(np.arange(N) % 2 == 0, 1.0, -1.0)  # |jerk| = 2 / 0.1 everywhere
    assert episode_metrics(_log(acceleration=zigzag), REF).mean_abs_jerk == pytest.approx(20.0)


def test_acceleration_derived_from_speed_when_missing() -> None:
    t = DT * np.arange(N)
    log = _log(acceleration=None, speed=10.0 + 0.5 * t**2)  # a = t, jerk = 1
    np.testing.assert_allclose(log.acceleration[1:], t[1:] - DT / 2, atol=1e-9)
    assert episode_metrics(log, REF).mean_abs_jerk == pytest.approx(1.0, rel=0.02)


def test_mean_speed_is_time_weighted() -> None:
    speed = np.where(np.arange(N) < 50, 5.0, 15.0)
    m = episode_metrics(_log(speed=speed), REF)
    expected = (5.0 * 50 + 15.0 * 51) / N
    assert m.mean_speed == pytest.approx(expected)


def test_incomplete_episode_is_not_a_success() -> None:
    assert not episode_metrics(_log(completed=False), REF).success


def test_custom_penalties() -> None:
    collision = np.zeros(N, dtype=bool)
    collision[50] = True
    m = episode_metrics(_log(collision=collision), REF, penalties=PenaltyFactors(collision=0.5))
    assert m.infraction_penalty == pytest.approx(0.5)


def test_empty_and_single_step_logs_give_zeros() -> None:
    empty = EpisodeLog.from_records([])
    m = episode_metrics(empty, REF)
    values = [v for v in m.as_dict().values() if isinstance(v, float)]
    assert all(math.isfinite(v) for v in values)
    assert m.driving_score == 0.0
    assert m.mean_speed == 0.0
    assert not m.success
    one = _log(**{k: v[:1] for k, v in _arrays().items()})
    m1 = episode_metrics(one, REF)
    assert m1.mean_abs_jerk == 0.0
    assert m1.route_progress == 0.0
    assert m1.duration == 0.0


def _arrays() -> dict[str, Any]:
    log = _log()
    names = ["time", "position", "heading", "speed", "acceleration", "lane_id"]
    names += ["lateral_offset", "lane_width", "collision", "on_road", "route_distance"]
    return {k: getattr(log, k) for k in names}


def test_from_records_and_torch_inputs() -> None:
    arrays = _arrays()
    records = [{k: v[i] for k, v in arrays.items()} for i in range(N)]
    a = episode_metrics(EpisodeLog.from_records(records, scenario="straight"), REF)
    torch_arrays = {k: torch.as_tensor(v) for k, v in arrays.items()}
    b = episode_metrics(_log(**torch_arrays), REF)
    assert a == b == episode_metrics(_log(), REF)


def test_log_validation() -> None:
    with pytest.raises(ValueError, match=r"`position` must have shape \(101, 2\), got \(101, 3\)"):
        _log(position=np.zeros((N, 3)))
    with pytest.raises(ValueError, match=r"`speed` must have shape \(101,\), got \(100,\)"):
        _log(speed=np.zeros(N - 1))
    with pytest.raises(ValueError, match="strictly increasing"):
        _log(time=np.zeros(N))
    with pytest.raises(ValueError, match="reference_distance"):
        episode_metrics(_log(), 0.0)


def test_helpers() -> None:
    assert count_events([False, True, True, False, True]) == 2
    assert count_events([True, False]) == 1
    assert count_events([]) == 0
    np.testing.assert_allclose(step_durations([0.0, 0.1, 0.3]), [0.1, 0.2, 0.2])
    t = np.arange(10.0)
    mask = lane_change_mask([0, 0, 0, 0, 0, 1, 1, 1, 1, 1], t, window=2.0)
    np.testing.assert_array_equal(mask, [0, 0, 0, 1, 1, 1, 1, 1, 0, 0])


# --------------------------------------------------------------------------- bootstrap


def test_bootstrap_ci_contains_mean_and_is_deterministic() -> None:
    x = np.random.default_rng(1).exponential(size=40)
    ci = bootstrap_ci(x)
    assert ci.low <= ci.mean <= ci.high
    assert ci.mean == pytest.approx(x.mean())
    assert ci.n_values == 40
    assert bootstrap_ci(x, seed=0) == ci
    assert bootstrap_ci(x, seed=1) != ci
    assert bootstrap_ci(torch.tensor(x)) == ci


def test_bootstrap_ci_shrinks_with_sample_size() -> None:
    rng = np.random.default_rng(2)
    widths = []
    for m in (20, 80, 320, 1280):
        ci = bootstrap_ci(rng.normal(size=m))
        widths.append(ci.high - ci.low)
    assert all(b < a for a, b in itertools.pairwise(widths))
    # ~ 2 * 1.96 / sqrt(m) for unit variance
    assert widths[-1] == pytest.approx(2 * 1.96 / math.sqrt(1280), rel=0.15)


def test_bootstrap_ci_coverage_monte_carlo() -> None:
    """The 95 % interval covers the true mean in about 95 % of repeated experiments."""
    rng = np.random.default_rng(3)
    hits = sum(
        (lambda ci: ci.low <= 0.0 <= ci.high)(bootstrap_ci(rng.normal(size=60), n=500, seed=s))
        for s in range(300)
    )
    assert 0.90 <= hits / 300 <= 0.99


def test_bootstrap_ci_edge_cases() -> None:
    assert bootstrap_ci([]) == (0.0, 0.0, 0.0, 0)
    assert bootstrap_ci([3.0]) == (3.0, 3.0, 3.0, 1)
    with pytest.raises(ValueError, match="level"):
        bootstrap_ci([1.0, 2.0], level=1.5)


def test_hierarchical_bootstrap_accounts_for_between_seed_variance() -> None:
    rng = np.random.default_rng(4)
    seed_effects = [-2.0, 0.0, 2.0, 4.0]
    groups = [effect + 0.1 * rng.normal(size=30) for effect in seed_effects]
    hier = hierarchical_bootstrap_ci(groups)
    flat = bootstrap_ci(np.concatenate(groups))
    assert hier.low <= hier.mean <= hier.high
    assert hier.mean == pytest.approx(np.mean([g.mean() for g in groups]))
    assert hier.n_values == 120
    assert (hier.high - hier.low) > 3.0 * (flat.high - flat.low)
    assert hierarchical_bootstrap_ci(groups, seed=0) == hier


def test_hierarchical_bootstrap_weights_seeds_equally() -> None:
    groups = [np.zeros(90), np.ones(10)]
    hier = hierarchical_bootstrap_ci(groups)
    assert hier.mean == pytest.approx(0.5)  # pooled mean would be 0.1
    assert hierarchical_bootstrap_ci([[2.0], []]) == (2.0, 2.0, 2.0, 1)
    assert hierarchical_bootstrap_ci([]) == (0.0, 0.0, 0.0, 0)


def test_hierarchical_inner_resampling_matches_a_naive_loop() -> None:
    """Oracle: one group, so the two-level bootstrap is a flat bootstrap within it."""
    x = np.random.default_rng(5).normal(size=25)
    hier = hierarchical_bootstrap_ci([x], n=4000, seed=7)
    rng = np.random.default_rng(11)
    naive = [x[rng.integers(0, x.size, x.size)].mean() for _ in range(4000)]
    lo, hi = np.quantile(naive, [0.025, 0.975])
    assert hier.low == pytest.approx(lo, abs=0.05)
    assert hier.high == pytest.approx(hi, abs=0.05)


def _metrics(scenario: str, train_seed: int, ds: float, success: bool) -> EpisodeMetrics:
    return EpisodeMetrics(
        scenario=scenario,
        seed=0,
        train_seed=train_seed,
        success=success,
        collision=not success,
        num_collisions=int(not success),
        off_road=False,
        num_off_road=0,
        lane_departure_time=0.0,
        route_progress=ds / 100.0,
        route_completion=ds,
        mean_speed=10.0,
        mean_abs_jerk=0.1,
        infraction_penalty=1.0,
        driving_score=ds,
    )


def test_aggregate_per_scenario() -> None:
    items = [_metrics("a", s, 80.0 + s, True) for s in range(3)]
    items += [_metrics("b", s, 20.0, s == 0) for s in range(4)]
    out = aggregate(items)
    assert list(out) == ["a", "b"]
    assert out["a"]["driving_score"].mean == pytest.approx(81.0)
    assert out["a"]["success"].mean == 1.0
    assert out["b"]["success"].mean == pytest.approx(0.25)
    assert out["b"]["driving_score"] == (20.0, 20.0, 20.0, 4)
    pooled = aggregate(items, by="all")
    assert pooled["all"]["success"].n_values == 7
    hier = aggregate(items, hierarchical=True)
    assert hier["a"]["driving_score"].mean == pytest.approx(81.0)
    assert aggregate(items, by=lambda m: m.train_seed)[0]["success"].n_values == 2
