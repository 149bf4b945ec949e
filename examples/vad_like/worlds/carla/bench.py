"""The CARLA world's throughput and its expert's record, measured.

::

    python -m examples.vad_like.worlds.carla.bench --episodes 8 --json outputs/carla_bench.json

For every scenario, ``--episodes`` clean-expert episodes (``test`` seeds) are driven two
ways: one at a time (:func:`.episode.run_expert`) and all together, stepped as one batch
(:func:`.episode.step_episodes`: one batched bicycle-model call per 0.1 s for every
episode still running). Printed and written: simulated steps/s (ego steps; each step also
moves the episode's traffic) and episodes/s of both, per wall-clock second and per
second of this process's CPU time (the fair figure on a machine shared with other jobs),
whether the two ways give the same episodes (bit for bit), and the expert's Bench2Drive
success, Driving Score and infractions per scenario.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ...episodes import EpisodeConfig, split_seeds
from .episode import CarlaEpisode, run_expert, step_episodes
from .scenarios import SCENARIO_NAMES

__all__ = ["bench", "main"]


def bench(
    episodes: int, duration: float = 20.0, scenarios: Sequence[str] = SCENARIO_NAMES
) -> dict[str, Any]:
    """Measure (see the module docstring); returns the numbers per scenario and overall."""
    cfg = EpisodeConfig(world="carla", controller="pure_pursuit", duration=duration)
    seeds = split_seeds("test", episodes)
    out: dict[str, Any] = {"episodes_per_scenario": episodes, "scenarios": {}}
    totals = {"single_s": 0.0, "batched_s": 0.0, "single_cpu": 0.0, "batched_cpu": 0.0}
    totals.update(steps=0, episodes=0)
    for sc in scenarios:
        t0, c0 = time.perf_counter(), time.process_time()
        single = [run_expert(sc, s, cfg) for s in seeds]
        single_s, single_cpu = time.perf_counter() - t0, time.process_time() - c0
        t0, c0 = time.perf_counter(), time.process_time()
        group = [CarlaEpisode(sc, s, cfg, expert=True) for s in seeds]
        while not all(e.done() for e in group):
            step_episodes(group)
        batched = [e.finish("expert") for e in group]
        batched_s, batched_cpu = time.perf_counter() - t0, time.process_time() - c0
        steps = sum(len(r.log) - 1 for r in single)
        same = all(
            np.array_equal(a.log.position, b.log.position)
            for a, b in zip(single, batched, strict=True)
        )
        infractions: dict[str, float] = {}
        for r in single:
            for k, v in (r.infractions or {}).items():
                infractions[k] = infractions.get(k, 0) + v
        out["scenarios"][sc] = {
            "steps": steps,
            "single_steps_per_s": round(steps / single_s, 1),
            "batched_steps_per_s": round(steps / batched_s, 1),
            "single_steps_per_cpu_s": round(steps / single_cpu, 1),
            "batched_steps_per_cpu_s": round(steps / batched_cpu, 1),
            "single_episodes_per_s": round(len(seeds) / single_s, 3),
            "batched_episodes_per_s": round(len(seeds) / batched_s, 3),
            "batched_equals_single": same,
            "expert_b2d_success": float(np.mean([r.b2d_success for r in single])),
            "expert_driving_score": float(np.mean([r.metrics.driving_score for r in single])),
            "expert_infractions": infractions,
        }
        totals["single_s"] += single_s
        totals["batched_s"] += batched_s
        totals["single_cpu"] += single_cpu
        totals["batched_cpu"] += batched_cpu
        totals["steps"] += steps
        totals["episodes"] += len(seeds)
    out["single_steps_per_s"] = round(totals["steps"] / totals["single_s"], 1)
    out["batched_steps_per_s"] = round(totals["steps"] / totals["batched_s"], 1)
    out["single_episodes_per_s"] = round(totals["episodes"] / totals["single_s"], 3)
    out["batched_episodes_per_s"] = round(totals["episodes"] / totals["batched_s"], 3)
    out["single_steps_per_cpu_s"] = round(totals["steps"] / totals["single_cpu"], 1)
    out["batched_steps_per_cpu_s"] = round(totals["steps"] / totals["batched_cpu"], 1)
    return out


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Command line (see the module docstring)."""
    p = argparse.ArgumentParser(description="CARLA world throughput and expert record")
    p.add_argument("--episodes", type=int, default=8, help="test episodes per scenario")
    p.add_argument("--scenarios", default=",".join(SCENARIO_NAMES), help="comma-separated")
    p.add_argument("--json", default=None, help="write the numbers here")
    args = p.parse_args(argv)
    res = bench(args.episodes, scenarios=[s for s in args.scenarios.split(",") if s])
    print(
        "| scenario | steps | single steps/s (per CPU s) | batched steps/s (per CPU s) "
        "| same | expert success | DS |"
    )
    print("|---|---|---|---|---|---|---|")
    for sc, r in res["scenarios"].items():
        print(
            f"| {sc} | {r['steps']} | {r['single_steps_per_s']:.0f} "
            f"({r['single_steps_per_cpu_s']:.0f}) | {r['batched_steps_per_s']:.0f} "
            f"({r['batched_steps_per_cpu_s']:.0f}) | {r['batched_equals_single']} | "
            f"{100 * r['expert_b2d_success']:.0f} % | {r['expert_driving_score']:.1f} |"
        )
    print(
        f"overall: {res['single_steps_per_s']:.0f} steps/s one at a time, "
        f"{res['batched_steps_per_s']:.0f} steps/s batched; "
        f"{res['single_episodes_per_s']:.2f} / {res['batched_episodes_per_s']:.2f} episodes/s; "
        f"per CPU second {res['single_steps_per_cpu_s']:.0f} / "
        f"{res['batched_steps_per_cpu_s']:.0f} steps"
    )
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
