"""Trajectory-set collision scoring against commonroad-drivability-checker.

N candidate ego trajectories (a fan of constant-speed, constant-yaw-rate rollouts from the
origin) against A agent forecasts (constant velocity) over T steps, float32, the same
inputs for every method:

- ``first_collision``: :func:`pgs_supervision.sat.first_collision` (the first colliding
  step of each candidate), boxes built from ``(x, y, heading)`` tensors in the timing.
- ``box_overlap mask``: the full (N, A, T) mask through broadcasting
  ``box_overlap(ego[:, None], agents[None])``, boxes built in the timing.
- ``commonroad``: ``pycrcc.OBBTrajectoryBatch`` built from the (N, T * 3) array, the agents
  as ``TimeVariantCollisionObject``s of ``RectOBB``s built from their arrays, and
  ``trajectory_queries.trajectories_collision_dynamic_obstacles`` (its fastest
  broadphase, chosen once per size), which returns each trajectory's first collision step.

Answers are checked against each other (commonroad in float64 on the float32 values).
Timings alternate the methods within each repeat (each timed call after an untimed warm
one) and report medians (the machine may be shared: medians of interleaved runs are robust
to load that comes and goes). Rows for one
thread and for all threads (``torch.set_num_threads``; commonroad is single-threaded), and
a CUDA row when a GPU is available. Output: a markdown table (and ``--json``).

    pip install -e ".[bench]"
    python benchmarks/trajectory_scoring.py --sizes 1000 4096 16384 100000
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import subprocess
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pgs_supervision import _cpu
from pgs_supervision.sat import box_overlap, first_collision

try:
    from commonroad_dc import pycrcc
    from commonroad_dc.collision.trajectory_queries import trajectory_queries
except ImportError:  # optional peer: pip install -e ".[bench]"
    pycrcc = trajectory_queries = None

EGO_SIZE = (4.5, 2.0)
DT = 0.5
EXTENT = 55.0


def scene(
    num: int, num_agents: int, steps: int, seed: int, extent: float = EXTENT
) -> dict[str, np.ndarray]:
    """Candidates and agents as ``(x, y, heading)`` per step, float32, and their sizes.

    The agents start in a (2 extent) x (2 extent) square ahead of the ego; ``EXTENT`` makes
    about half of the candidates collide with 64 agents over 6 steps.
    """
    rng = np.random.default_rng(seed)
    t = DT * np.arange(1, steps + 1)
    speed = rng.uniform(0.0, 15.0, (num, 1))
    yaw_rate = rng.uniform(-0.4, 0.4, (num, 1))
    heading = yaw_rate * t  # (N, T)
    # exact integral of a constant speed and yaw rate (a straight line where the rate is 0)
    rate = np.where(np.abs(yaw_rate) < 1e-6, 1e-6, yaw_rate)
    x = speed * np.sin(heading) / rate
    y = speed * (1.0 - np.cos(heading)) / rate
    ego = np.stack([x, y, heading], axis=-1)
    rng = np.random.default_rng(1000 + num_agents)  # the same agents for every N
    start = np.stack(
        [
            rng.uniform(-0.2 * extent, 1.8 * extent, num_agents),
            rng.uniform(-extent, extent, num_agents),
        ],
        -1,
    )
    agent_heading = rng.uniform(-math.pi, math.pi, num_agents)
    agent_speed = rng.uniform(0.0, 10.0, num_agents)
    direction = np.stack([np.cos(agent_heading), np.sin(agent_heading)], -1)
    xy = start[:, None] + agent_speed[:, None, None] * t[None, :, None] * direction[:, None]
    agents = np.concatenate(
        [xy, np.broadcast_to(agent_heading[:, None, None], (*xy.shape[:2], 1))], -1
    )
    size = np.stack([rng.uniform(3.5, 5.0, num_agents), rng.uniform(1.6, 2.2, num_agents)], -1)
    return {
        "ego": ego.astype(np.float32),
        "agents": agents.astype(np.float32),
        "agent_size": size.astype(np.float32),
    }


def boxes(xyh: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
    """``(x, y, length, width, heading)`` boxes from (..., T, 3) poses and (..., 2) sizes."""
    wl = size.unsqueeze(-2).expand(*xyh.shape[:-1], 2)
    return torch.cat([xyh[..., :2], wl, xyh[..., 2:]], dim=-1)


def ours_first(ego: torch.Tensor, agents: torch.Tensor, agent_size: torch.Tensor) -> torch.Tensor:
    ego_size = torch.tensor(EGO_SIZE, device=ego.device)
    return first_collision(boxes(ego, ego_size), boxes(agents, agent_size)).step


def ours_mask(ego: torch.Tensor, agents: torch.Tensor, agent_size: torch.Tensor) -> torch.Tensor:
    ego_size = torch.tensor(EGO_SIZE, device=ego.device)
    return box_overlap(boxes(ego, ego_size)[:, None], boxes(agents, agent_size)[None])


def peer_inputs(data: dict[str, np.ndarray]) -> tuple[list, list]:
    """The peer's objects from the arrays (part of its timing)."""
    ego = data["ego"].astype(np.float64)
    num = ego.shape[0]
    batch = pycrcc.OBBTrajectoryBatch(
        ego.reshape(num, -1), np.zeros(num, dtype=np.int32), EGO_SIZE[0] / 2, EGO_SIZE[1] / 2
    )
    trajectories = batch.to_tvobstacle()
    obstacles = []
    for poses, (length, width) in zip(
        data["agents"].tolist(), data["agent_size"].tolist(), strict=True
    ):
        tv = pycrcc.TimeVariantCollisionObject(0)
        for x, y, h in poses:
            tv.append_obstacle(pycrcc.RectOBB(length / 2, width / 2, h, x, y))
        obstacles.append(tv)
    return trajectories, obstacles


def peer(data: dict[str, np.ndarray], method: str) -> list[int]:
    trajectories, obstacles = peer_inputs(data)
    return trajectory_queries.trajectories_collision_dynamic_obstacles(
        trajectories, obstacles, method=method
    )


def median_ms(
    fns: dict[str, Callable[[], Any]],
    repeats: int,
    sync: Callable[[], None],
    clock: Callable[[], float] = time.perf_counter,
) -> dict[str, float]:
    """Median wall time of each function, the functions interleaved within each repeat.

    Each timed call follows an untimed call of the same function, so every method is timed
    warm (its own data in cache) rather than after the previous method evicted it.
    """
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            fn()
            sync()
            t0 = clock()
            fn()
            sync()
            times[name].append(1e3 * (clock() - t0))
    return {k: statistics.median(v) for k, v in times.items()}


def first_steps_of(mask: torch.Tensor) -> torch.Tensor:
    steps = mask.shape[-1]
    hit = mask.any(1)
    first = torch.where(hit, torch.arange(steps, device=mask.device), steps).amin(-1)
    return torch.where(first < steps, first, -1)


def measure(num: int, args: argparse.Namespace) -> list[dict[str, Any]]:
    """The rows of one N: one thread, all threads, CUDA."""
    rows: list[dict[str, Any]] = []
    data = scene(num, args.agents, args.steps, seed=num)
    tensors = {k: torch.from_numpy(v) for k, v in data.items()}
    args_cpu = (tensors["ego"], tensors["agents"], tensors["agent_size"])
    ref_steps = ours_first(*args_cpu)
    mask_steps = first_steps_of(ours_mask(*args_cpu))
    agree = {"box_overlap mask": int((mask_steps != ref_steps).sum())}
    colliding = float((ref_steps >= 0).float().mean())
    method = None
    if pycrcc is not None:  # its fastest broadphase at this size, and its answers
        picks = {}
        for m in args.methods:
            t0 = time.perf_counter()
            answer = torch.tensor(peer(data, m))
            picks[m] = time.perf_counter() - t0
            agree[f"commonroad {m}"] = int((answer != ref_steps).sum())
        method = min(picks, key=picks.__getitem__)
    repeats = args.repeats if num < 50000 else max(3, args.repeats // 3)
    for threads in sorted({1, args.threads}):
        torch.set_num_threads(threads)
        fns: dict[str, Callable[[], Any]] = {
            "first_collision": partial(ours_first, *args_cpu),
            "box_overlap mask": partial(ours_mask, *args_cpu),
        }
        if method is not None:
            fns["commonroad"] = partial(peer, data, method)
        # one thread: optionally the thread's CPU time, immune to preemption on a shared machine
        clock = time.thread_time if threads == 1 and args.cpu_clock else time.perf_counter
        ms = median_ms(fns, repeats, _no_sync, clock)
        rows.append(
            {"device": "cpu", "threads": threads, "N": num, "ms": ms, "method": method,
             "colliding": colliding, "disagreements": agree}
        )  # fmt: skip
    if torch.cuda.is_available():
        args_cuda = tuple(t.cuda() for t in args_cpu)
        fns = {
            "first_collision": partial(ours_first, *args_cuda),
            "box_overlap mask": partial(ours_mask, *args_cuda),
        }
        gpu_steps = fns["first_collision"]().cpu()
        ms = median_ms(fns, repeats, torch.cuda.synchronize)
        rows.append(
            {"device": torch.cuda.get_device_name(), "threads": None, "N": num, "ms": ms,
             "method": None, "colliding": colliding,
             "disagreements": {"cuda first_collision": int((gpu_steps != ref_steps).sum())}}
        )  # fmt: skip
    return rows


def _no_sync() -> None:
    pass


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 4096, 16384, 100000])
    parser.add_argument("--agents", type=int, default=64)
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--repeats", type=int, default=9)
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--methods", nargs="+", default=["fcl", "box2d", "grid"])
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument(
        "--cpu-clock",
        action="store_true",
        help="time the one-thread rows by the thread's CPU time (a loaded, shared machine)",
    )
    args = parser.parse_args()
    if pycrcc is None:
        print(
            "commonroad-drivability-checker is not installed (pip install -e '.[bench]'): "
            "skipping the peer, timing pgs_supervision only"
        )
    rows: list[dict[str, Any]] = []
    for num in args.sizes:
        rows += measure(num, args)
    torch.set_num_threads(args.threads)
    pairs = lambda r: r["N"] * args.agents * args.steps  # noqa: E731
    clock = "thread CPU time (one thread), wall (others)" if args.cpu_clock else "wall time"
    print(
        f"\nA = {args.agents} agents, T = {args.steps} steps, float32; medians of interleaved "
        f"runs ({clock}), input building included; {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPUs, torch {torch.__version__}, C kernels {_cpu.available()}\n"
    )
    print(
        "| device | threads | N | colliding | first_collision ms | box_overlap mask ms | "
        "commonroad ms (broadphase) | speed-up first / mask | M pairs/s first / mask | "
        "disagreements |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        ms = r["ms"]
        peer_ms = ms.get("commonroad")
        speed = (
            f"{peer_ms / ms['first_collision']:.1f}x / {peer_ms / ms['box_overlap mask']:.1f}x"
            if peer_ms
            else "-"
        )
        rate = "{:.0f} / {:.0f}".format(
            pairs(r) / ms["first_collision"] / 1e3, pairs(r) / ms["box_overlap mask"] / 1e3
        )
        peer_cell = f"{peer_ms:.2f} ({r['method']})" if peer_ms else "-"
        bad = ", ".join(f"{k}: {v}" for k, v in r["disagreements"].items())
        print(
            f"| {r['device']} | {r['threads'] or '-'} | {r['N']} | {100 * r['colliding']:.0f} % | "
            f"{ms['first_collision']:.3f} | {ms['box_overlap mask']:.3f} | {peer_cell} | "
            f"{speed} | {rate} | {bad} |"
        )
    if args.json is not None:
        try:
            commit = subprocess.run(
                ["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True
            ).stdout.strip()
        except (OSError, subprocess.CalledProcessError):
            commit = "unknown"
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps(
                {"torch": torch.__version__, "commit": commit, "cpus": os.cpu_count(),
                 "agents": args.agents, "steps": args.steps, "rows": rows},
                indent=2,
            )
        )  # fmt: skip


if __name__ == "__main__":
    main()
