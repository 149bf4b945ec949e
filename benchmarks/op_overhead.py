"""Per-call overhead of the ops on small inputs: the dispatch, the argument checks, the call.

Small calls are where a fixed per-call cost shows: ``box_overlap`` on 64 box pairs (about
0.2 us of kernel work) through the public function and through the raw op, a few other
ops at the sizes a training step calls them with, and (where the package has it) the
op's argument check alone. Medians (and IQR) of
``torch.utils.benchmark.Timer.blocked_autorange`` on one thread, timed in the thread's CPU
time (``time.thread_time``) so that a loaded machine's waits do not count.

Usage::

    OMP_NUM_THREADS=1 python benchmarks/op_overhead.py [--json out.json] [--min-run-time 1]
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import time
from pathlib import Path
from typing import Any

import torch
from torch.utils import benchmark

from pgs_supervision import _ops, sat

ROOT = Path(__file__).resolve().parents[1]
OPS = torch.ops.pgs_supervision


def _cases() -> dict[str, tuple[Any, tuple[Any, ...]]]:
    g = torch.Generator().manual_seed(0)
    a, b = torch.rand(64, 5, generator=g) * 10, torch.rand(64, 5, generator=g) * 10
    agents, scores = torch.randn(2, 8, 6, 6, 2, generator=g), torch.randn(2, 8, 6, generator=g)
    query, poly = torch.randn(6, 4, 2, generator=g), torch.randn(6, 20, 2, generator=g)
    mask = torch.ones(6, 20, dtype=torch.bool)
    cases = {
        "sat.box_overlap, 64 pairs": (sat.box_overlap, (a, b)),
        "op box_overlap, 64 pairs": (OPS.box_overlap, (a, b)),
        "op box_separation, 64 pairs": (OPS.box_separation, (a, b)),
        "op top1_modes, B=2 A=8 K=6 T=6": (OPS.top1_modes, (agents, scores)),
        "op polyline_nearest, 6 x 4 queries x 20 points": (
            OPS.polyline_nearest,
            (query, poly, mask, True),
        ),
    }
    check = getattr(_ops, "check_args", None)
    if check is not None:  # the metadata check of every op call, alone
        cases["check_args(box_overlap), 64 pairs"] = (check, (_ops.OP["box_overlap"], (a, b)))
        cases["check_args(top1_modes)"] = (check, (_ops.OP["top1_modes"], (agents, scores)))
    return cases


def main() -> None:
    """Time every case and print (and optionally save) the medians in microseconds."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, help="write the results here")
    parser.add_argument("--min-run-time", type=float, default=1.0, help="seconds per case")
    args = parser.parse_args()
    torch.set_num_threads(1)
    results = {}
    for name, (fn, operands) in _cases().items():
        fn(*operands)  # warm up (loads the C kernels)
        timer = benchmark.Timer(
            "fn(*operands)", globals={"fn": fn, "operands": operands}, timer=time.thread_time
        )
        m = timer.blocked_autorange(min_run_time=args.min_run_time)
        results[name] = {"median_us": m.median * 1e6, "iqr_us": m.iqr * 1e6}
        print(f"{name:50s} {m.median * 1e6:8.2f} us (IQR {m.iqr * 1e6:.2f})")
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT
    ).stdout.strip()
    meta = {"torch": torch.__version__, "machine": platform.processor() or platform.machine()}
    if args.json:
        args.json.write_text(json.dumps({"commit": commit, **meta, "results": results}, indent=1))


if __name__ == "__main__":
    main()
