"""PGSLoss forward+backward cost at the scale of a VAD training step.

Measures, on seeded synthetic inputs at VAD scale (L = 100 lanes x 20 points,
A = 300 agents x K = 6 modes x T = 6 steps), for B = 8 and 32:

* ``filter_relevant_lanes`` + ``gather_lane_features`` (the planner-side part of PGS);
* ``PGSLoss`` (the paper's "All" setting plus imitation) forward + backward, eager and
  (``--compile``) under ``torch.compile``;
* the reference planner's own forward + backward (``examples/vad_like/model.py``,
  topology head) on the same scene sizes, so the loss can be read as a fraction of a
  training step;
* peak memory of one loss forward + backward: on CUDA ``torch.cuda.max_memory_allocated``;
  on CPU the growth of the process's peak resident set (``ru_maxrss``) in a fresh
  subprocess that has already built its inputs.

* the first call of a fresh process (``first_call_ms``: import and inputs first, then one
  forward + backward timed alone): nothing is built or compiled on first use.

Timings are medians (and IQR) from ``torch.utils.benchmark.Timer.blocked_autorange``.

Usage::

    python benchmarks/loss_overhead.py                 # 1 thread, B = 32 then 8
    python benchmarks/loss_overhead.py --threads 0     # all threads
    python benchmarks/loss_overhead.py --quick --json out.json
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import subprocess
import sys
from functools import partial
from pathlib import Path
from typing import Any

import torch
from torch.utils import benchmark

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pgs_supervision import PGSLoss, filter_relevant_lanes, gather_lane_features  # noqa: E402


def vad_scale_inputs(
    b: int, lanes: int = 100, points: int = 20, agents: int = 300, modes: int = 6, t: int = 6
) -> dict[str, Any]:
    """Seeded inputs shaped like a VAD training step (planner predictions require grad)."""
    g = torch.Generator().manual_seed(0)
    xs = torch.linspace(-20, 60, points)
    clutter = torch.rand(lanes - 3, generator=g) * 60 - 30
    offsets = torch.cat([torch.tensor([0.0, 3.5, -3.5]), clutter])
    cl = torch.stack([xs.expand(lanes, -1), offsets[:, None].expand(-1, points)], -1)
    cl = cl[None].repeat(b, 1, 1, 1) + torch.randn(b, lanes, points, 2, generator=g) * 0.1
    steps = torch.arange(1, t + 1).float()
    gt = torch.stack([steps.expand(b, -1) * 3, (torch.rand(b, 1, generator=g) - 0.5) * steps], -1)
    start = torch.randn(b, agents, 2, generator=g) * 15 + torch.tensor([15.0, 0.0])
    velocity = torch.randn(b, agents, modes, 1, 2, generator=g)
    agent_traj = start[:, :, None, None] + velocity * steps[:, None]
    return {
        "centerlines": cl,
        "lane_mask": torch.rand(b, lanes, generator=g) > 0.05,
        "features": torch.randn(b, lanes, 256, generator=g, requires_grad=True),
        "gt": gt,
        "gt_mask": torch.ones(b, t, dtype=torch.bool),
        "logits": torch.randn(b, 3, generator=g, requires_grad=True),
        "ego": (gt[:, None] + torch.randn(b, 3, t, 2, generator=g)).requires_grad_(),
        "agent_traj": agent_traj.requires_grad_(),
        "agent_size": torch.tensor([4.5, 1.9]).expand(b, agents, 2).clone(),
        "agent_mask": torch.rand(b, agents, generator=g) > 0.3,
        "agent_scores": torch.randn(b, agents, modes, generator=g, requires_grad=True),
    }


def loss_step(loss: torch.nn.Module, x: dict[str, Any]) -> torch.Tensor:
    lanes = filter_relevant_lanes(x["centerlines"], lane_mask=x["lane_mask"])
    out = loss(
        x["logits"],
        x["ego"],
        lanes,
        x["gt"],
        gt_mask=x["gt_mask"],
        agent_traj=x["agent_traj"],
        agent_size=x["agent_size"],
        agent_mask=x["agent_mask"],
        agent_scores=x["agent_scores"],
    )
    out.total.backward()
    return out.total


def filter_step(x: dict[str, Any]) -> torch.Tensor:
    lanes = filter_relevant_lanes(x["centerlines"], lane_mask=x["lane_mask"])
    return gather_lane_features(x["features"], lanes)


def timed(fn: Any, threads: int, label: str, sub: str) -> benchmark.Measurement:
    t = benchmark.Timer(
        stmt="fn()", globals={"fn": fn}, num_threads=threads, label=label, sub_label=sub
    )
    return t.blocked_autorange(min_run_time=1.0)


def planner_step(b: int, quick: bool) -> Any:
    """Forward + backward of the reference planner at VAD scale (None if unavailable)."""
    try:
        from examples.vad_like.model import (
            PlannerConfig,
            VADLikePlanner,
            model_inputs,
            synthetic_batch,
        )
    except ImportError:
        return None
    model = VADLikePlanner(PlannerConfig(head="topology"))
    lanes, agents = (16, 16) if quick else (100, 300)
    batch = synthetic_batch(b, num_lanes=lanes, num_agents=agents)
    inputs = model_inputs(batch)

    def step() -> None:
        model.zero_grad(set_to_none=True)
        out = model(**inputs)
        total = out.ego_modes.sum() + out.agent_traj.sum() + out.lane_logits.clamp(min=-1e4).sum()
        total.backward()

    return step


def peak_memory_cpu(b: int) -> float:
    """MiB of peak-RSS growth of one loss forward+backward over the RSS just before it.

    Measured in a fresh subprocess with the kernel's peak mark reset before the call
    (``sat_throughput.reset_peak_rss``).
    """
    code = f"""
import resource, sys, torch
sys.path.insert(0, {str(ROOT / "benchmarks")!r})
from loss_overhead import vad_scale_inputs, loss_step
from pgs_supervision import PGSLoss
torch.set_num_threads(1)
x = vad_scale_inputs({b})
loss = PGSLoss(w_imitation=1.0, label_horizon=4)
from sat_throughput import peak_rss_kib, reset_peak_rss
loss_step(loss, x)  # warm-up: first-call allocations are not the steady state
before = reset_peak_rss()
loss_step(loss, x)
after = peak_rss_kib()
print((after - before) / 1024)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def first_call_ms(b: int) -> float:
    """Milliseconds of the first PGSLoss forward + backward in a fresh process."""
    code = f"""
import sys, time, torch
sys.path.insert(0, {str(ROOT / "benchmarks")!r})
from loss_overhead import vad_scale_inputs, loss_step
from pgs_supervision import PGSLoss
torch.set_num_threads(1)
x = vad_scale_inputs({b})
loss = PGSLoss(w_imitation=1.0, label_horizon=4)
t0 = time.perf_counter()
loss_step(loss, x)
print(1e3 * (time.perf_counter() - t0))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batch", type=int, nargs="+", default=[32, 8])
    parser.add_argument("--threads", type=int, default=1, help="0 = all threads")
    parser.add_argument("--compile", action="store_true", help="also time torch.compile(PGSLoss)")
    parser.add_argument("--quick", action="store_true", help="B = 8 only, small planner")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    threads = args.threads or torch.get_num_threads()
    torch.set_num_threads(threads)
    batches = [8] if args.quick else args.batch
    device = "cuda" if torch.cuda.is_available() else "cpu"
    rows: list[dict[str, Any]] = []
    for b in batches:
        x = vad_scale_inputs(b)
        loss = PGSLoss(w_imitation=1.0, label_horizon=4)
        res: dict[str, Any] = {"B": b, "threads": threads}
        m = timed(partial(loss_step, loss, x), threads, "PGSLoss fwd+bwd", f"B={b}")
        res["loss_ms"], res["loss_iqr_ms"] = m.median * 1e3, m.iqr * 1e3
        m = timed(partial(filter_step, x), threads, "filter+gather", f"B={b}")
        res["filter_ms"] = m.median * 1e3
        if args.compile:
            compiled = torch.compile(loss)
            loss_step(compiled, x)  # warm up / compile
            m = timed(partial(loss_step, compiled, x), threads, "compiled PGSLoss", f"B={b}")
            res["compiled_loss_ms"] = m.median * 1e3
        step = planner_step(b, args.quick)
        if step is not None:
            m = timed(step, threads, "planner fwd+bwd", f"B={b}")
            res["planner_ms"] = m.median * 1e3
            res["loss_fraction"] = res["loss_ms"] / res["planner_ms"]
        if device == "cpu" and not args.quick:
            res["peak_mem_mib"] = peak_memory_cpu(b)
            res["first_call_ms"] = first_call_ms(b)
        rows.append(res)
        print(json.dumps(res))
    print()
    print(
        "| B | threads | PGSLoss fwd+bwd (ms, median) | filter+gather (ms) "
        "| planner fwd+bwd (ms) | loss / planner | peak mem (MiB) | first call (ms) "
        "| compiled PGSLoss (ms) |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['B']} | {r['threads']} | {r['loss_ms']:.2f} +- {r['loss_iqr_ms']:.2f} | "
            f"{r['filter_ms']:.2f} | {r.get('planner_ms', float('nan')):.1f} | "
            f"{100 * r.get('loss_fraction', float('nan')):.1f} % | "
            f"{r.get('peak_mem_mib', float('nan')):.1f} | "
            f"{r.get('first_call_ms', float('nan')):.0f} | "
            f"{r.get('compiled_loss_ms', float('nan')):.2f} |"
        )
    if args.json:
        meta = {
            "torch": torch.__version__,
            "machine": platform.processor() or platform.machine(),
            "device": device,
            "maxrss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        }
        args.json.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
