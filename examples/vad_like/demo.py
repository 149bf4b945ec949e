"""The example's main job: data, two trainings, the open-loop table and scene pictures.

On a fresh machine (two CPU cores, no GPU)::

    python -m examples.vad_like.demo            # ~6-9 minutes
    python -m examples.vad_like.demo --quick    # ~1 minute smoke run
    python -m examples.vad_like.demo --world carla --quick --closed-loop 2   # CARLA towns

1. simulates expert episodes of every scenario of a world (``--world``, highway-env by
   default; train and validation seeds are disjoint; cached, see
   :func:`examples.vad_like.data.generate`);
2. trains the VAD-like planner twice, ``base`` (imitation only, single trajectory head)
   and ``all`` (PGS: MTPS + STPS + NTPS + imitation, Road-Topology-Guided head);
3. prints the open-loop Markdown table (L2, target-lane accuracy and recall, collision
   rate of the plan with the true agent futures), with the clean expert as a reference;
4. writes scene pictures and the table under ``--out`` (default ``outputs/``);
5. with ``--closed-loop N``: drives every trained variant, and the world's clean expert,
   in closed loop on ``N`` held-out (``test`` split) episodes per scenario (the variants
   in lockstep, one batched forward pass per frame) and prints the per-scenario table
   with each scenario's Bench2Drive ability (Bench2Drive-style success, Driving Score,
   route completion, collisions); the closed loop's throughput (simulated steps/s and
   episodes/s of the variants' and of the expert's episodes, measured) goes into
   ``timings`` of ``demo_summary.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .closed_loop import ModelPolicy, run_episodes
from .data import generate
from .episodes import EpisodeConfig, EpisodeResult, split_seeds
from .evaluate import evaluate_model, expert_result, format_table, save_figures
from .metrics import aggregate
from .model import VADLikePlanner
from .train import VARIANTS, TrainConfig, train
from .worlds import WORLDS, get_world

__all__ = ["main", "run_demo"]


def _data(
    args: argparse.Namespace,
) -> tuple[dict[str, dict[str, torch.Tensor]], dict[str, Any]]:
    t0 = time.perf_counter()
    names = get_world(args.world).SCENARIO_NAMES
    train_data = generate(
        args.world, names, split_seeds("train", args.train_seeds), workers=args.workers
    )
    val_data = generate(args.world, names, split_seeds("val", args.val_seeds), workers=args.workers)
    info = {
        "data_s": round(time.perf_counter() - t0, 1),
        "train_samples": int(train_data["centerlines"].shape[0]),
        "val_samples": int(val_data["centerlines"].shape[0]),
    }
    return {"train": train_data, "val": val_data}, info


def _steps(results: Sequence[EpisodeResult]) -> int:
    """Simulation steps driven in ``results`` (a log holds the start and every step)."""
    return sum(max(len(r.log) - 1, 0) for r in results)


def closed_loop(
    world_name: str,
    models: dict[str, VADLikePlanner],
    episodes: int,
    *,
    duration: float = 20.0,
) -> tuple[str, dict[str, float], list[dict[str, Any]]]:
    """Every model and the clean expert on ``episodes`` test episodes per scenario.

    Returns:
        The Markdown table (per policy and scenario), the timings (seconds, and measured
        throughput: ``closed_loop_steps_per_s`` / ``closed_loop_episodes_per_s`` of the
        models' episodes, ``expert_steps_per_s`` / ``expert_episodes_per_s``), and the
        per-episode rows.
    """
    threads = torch.get_num_threads()
    # one thread, as in the study's workers: the planner's forward pass on a batch of a
    # few episodes is ~6 ms on one thread and was ~650 ms on two busy cores
    torch.set_num_threads(1)
    try:
        return _closed_loop(world_name, models, episodes, duration)
    finally:
        torch.set_num_threads(threads)


def _closed_loop(
    world_name: str, models: dict[str, VADLikePlanner], episodes: int, duration: float
) -> tuple[str, dict[str, float], list[dict[str, Any]]]:
    world = get_world(world_name)
    cfg = EpisodeConfig(duration=duration, controller="pure_pursuit", world=world_name)
    seeds = split_seeds("test", episodes)
    by_policy: dict[str, list[EpisodeResult]] = {}
    t0 = time.perf_counter()
    expert = [world.run_expert(sc, s, cfg) for sc in world.SCENARIO_NAMES for s in seeds]
    expert_s = time.perf_counter() - t0
    refs = {(r.metrics.scenario, r.metrics.seed): max(r.progress, 1.0) for r in expert}
    by_policy["expert"] = expert
    t0 = time.perf_counter()
    stages: dict[str, float] = {}
    for name, model in models.items():
        policy = ModelPolicy(model, name)
        results: list[EpisodeResult] = []
        for sc in world.SCENARIO_NAMES:
            results += run_episodes(
                policy,
                sc,
                seeds,
                cfg,
                reference_distances=[refs[(sc, s)] for s in seeds],
                stage_s=stages,
            )
        for k, v in policy.stage_s.items():
            stages[k] = stages.get(k, 0.0) + v
        by_policy[name] = results
    models_s = time.perf_counter() - t0
    driven = [r for name, rs in by_policy.items() if name != "expert" for r in rs]
    timings = {
        "closed_loop_s": round(models_s, 1),
        "closed_loop_episodes": len(driven),
        "closed_loop_steps": _steps(driven),
        "closed_loop_steps_per_s": round(_steps(driven) / max(models_s, 1e-9), 1),
        "closed_loop_episodes_per_s": round(len(driven) / max(models_s, 1e-9), 3),
        **{f"closed_loop_{k}_s": round(v, 1) for k, v in stages.items()},
        "expert_s": round(expert_s, 1),
        "expert_steps_per_s": round(_steps(expert) / max(expert_s, 1e-9), 1),
        "expert_episodes_per_s": round(len(expert) / max(expert_s, 1e-9), 3),
    }
    lines = [
        "| policy | scenario | ability | episodes | success % | DS | route completion % "
        "| collision % |",
        "|---|---|---|---|---|---|---|---|",
    ]
    rows = []
    for name, results in by_policy.items():
        table = aggregate([r.metrics for r in results], n=200)
        for sc, cells in table.items():
            b2d = [r.b2d_success for r in results if r.metrics.scenario == sc]
            lines.append(
                f"| {name} | {sc} | {world.ABILITY.get(str(sc)) or '-'} | {len(b2d)} "
                f"| {100 * np.mean(b2d):.0f} "
                f"| {cells['driving_score'].mean:.1f} | {cells['route_completion'].mean:.1f} "
                f"| {100 * cells['collision'].mean:.0f} |"
            )
        rows += [r.as_dict() for r in results]
    return "\n".join(lines), timings, rows


def run_demo(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Run the demo; return the table, timings and written paths."""
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    p.add_argument("--out", default="outputs", help="directory for runs, table and pictures")
    p.add_argument("--world", choices=tuple(WORLDS), default="highway", help="the world")
    p.add_argument("--quick", action="store_true", help="~1 minute smoke run")
    p.add_argument("--variants", default="base,all", help="comma-separated variants")
    p.add_argument("--train-seeds", type=int, default=None, help="episodes per scenario")
    p.add_argument("--val-seeds", type=int, default=None, help="episodes per scenario")
    p.add_argument("--epochs", type=int, default=None)
    p.add_argument("--batch-size", type=int, default=64)
    # The paper's 4e-4 is for 12 epochs on 16 GPUs; in this ~500-step CPU budget 1e-3
    # converged faster (PGS_All, 10 epochs, val avg L2 over 2 s: 0.85 m vs 0.90 m).
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2, help="simulation processes")
    p.add_argument("--threads", type=int, default=None, help="torch threads for training")
    p.add_argument(
        "--closed-loop",
        type=int,
        default=0,
        metavar="N",
        help="drive each variant and the expert on N test episodes per scenario (0: skip)",
    )
    args = p.parse_args(argv)
    defaults = (4, 2, 2) if args.quick else (24, 6, 10)
    args.train_seeds = args.train_seeds or defaults[0]
    args.val_seeds = args.val_seeds or defaults[1]
    args.epochs = args.epochs or defaults[2]
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    for v in variants:
        if v not in VARIANTS:
            raise SystemExit(f"unknown variant {v!r}; known: {', '.join(VARIANTS)}")
    if args.threads is not None:
        torch.set_num_threads(args.threads)

    start = time.perf_counter()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"[1/4] data: {args.train_seeds} train + {args.val_seeds} val episodes per scenario")
    data, info = _data(args)
    print(f"      {info['train_samples']} train / {info['val_samples']} val samples")

    rows = []
    models = {}
    timings: dict[str, float] = {"data_s": info["data_s"]}
    for name in variants:
        print(f"[2/4] training {name} ({VARIANTS[name].description}), {args.epochs} epochs")
        cfg = TrainConfig(
            variant=name,
            epochs=args.epochs,
            batch_size=args.batch_size,
            lr=args.lr,
            seed=args.seed,
            out=str(out / "runs"),
            # 3 agent modes (the default 6 doubles the decoder's queries): keeps the demo
            # inside 10 minutes on 2 cores with the 20 s merge / overtake episodes.
            model={"num_modes": 3},
        )
        summary = train(cfg, data["train"], None)
        timings[f"train_{name}_s"] = round(summary["wall_s"], 1)
        model = summary["model"]
        models[name] = model
        rows.append((name, model.config.head, evaluate_model(model, data["val"]).summary()))
    rows.append(("expert (clean)", "-", expert_result(data["val"]).summary()))

    print("[3/4] open-loop evaluation on the validation episodes")
    table = format_table(rows)
    print(table)
    (out / "open_loop.md").write_text(table + "\n")

    print("[4/4] pictures")
    figures: list[str] = []
    indices = None
    for name, model in models.items():
        paths = save_figures(model, data["val"], out / "figures", name=name, indices=indices)
        if indices is None:  # the same scenes for every variant
            indices = [int(path.stem.rsplit("_", 1)[1]) for path in paths]
        figures += [str(path) for path in paths]
    for path in figures:
        print(f"      {path}")
    rows_cl: list[dict[str, Any]] = []
    if args.closed_loop > 0:
        print(f"[+]   closed loop: {args.closed_loop} test episodes per scenario")
        table_cl, timings_cl, rows_cl = closed_loop(args.world, models, args.closed_loop)
        print(table_cl)
        print(
            f"      {timings_cl['closed_loop_steps_per_s']:.0f} simulated steps/s, "
            f"{timings_cl['closed_loop_episodes_per_s']:.2f} episodes/s (planner in the loop); "
            f"expert {timings_cl['expert_steps_per_s']:.0f} steps/s"
        )
        (out / "closed_loop.md").write_text(table_cl + "\n")
        timings.update(timings_cl)
    timings["total_s"] = round(time.perf_counter() - start, 1)
    result = {
        "table": table,
        "timings": timings,
        "figures": figures,
        "samples": {k: info[k] for k in ("train_samples", "val_samples")},
        "metrics": {name: summary for name, _, summary in rows},
        "closed_loop": rows_cl,
        "args": vars(args),
    }
    (out / "demo_summary.json").write_text(json.dumps(result, indent=2, default=str) + "\n")
    print(f"done in {timings['total_s']:.0f} s; table in {out / 'open_loop.md'}")
    return result


def main(argv: Sequence[str] | None = None) -> None:
    """Command-line entry point."""
    run_demo(argv)


if __name__ == "__main__":
    main()
