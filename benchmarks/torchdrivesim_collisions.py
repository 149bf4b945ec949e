"""The library's box tests beside torchdrivesim's collision checks, on the same boxes.

Four ways to answer "do these two oriented boxes overlap?" for N random box pairs
(``(x, y, length, width, heading)``, the layout both libraries use; about 30 % overlap),
all on one thread in one run:

* ``pgs_supervision.box_overlap`` (the SAT fast path NTPS uses) and
  ``box_separation(...) <= 0`` (its signed, differentiable twin, forward only);
* ``torchdrivesim.infractions.iou_differentiable(...) > 0`` (approximate polygon IoU);
* ``torchdrivesim.infractions.collision_detection_with_discs(...) > 0`` (TrafficSim's
  five discs per box).

Each is timed with ``torch.utils.benchmark.Timer.blocked_autorange`` (median and IQR)
and compared with shapely (``shapely.intersects`` of the polygons built from the same
parameters in NumPy): agreement, false positives and false negatives. The discs are a
conservative-looking approximation that in fact misses the boxes' corners (a corner
overlap is a false negative), and IoU of boxes that only touch is 0.

    pip install -e ".[test,maps]"          # shapely, torchdrivesim
    python benchmarks/torchdrivesim_collisions.py               # ~1 minute, 3 rounds
    python benchmarks/torchdrivesim_collisions.py --quick       # ~15 s, 1 round

Prints a markdown table; ``--json PATH`` also writes the numbers with the machine.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import torch
from torch.utils import benchmark

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from pgs_supervision import _cpu, box_overlap, box_separation  # noqa: E402


def make_pairs(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """N seeded box pairs in a 1 km square, car-sized, about 30 % overlapping (float32)."""
    g = torch.Generator().manual_seed(seed)
    a = torch.empty(n, 5, dtype=torch.float64)
    a[:, :2] = torch.rand(n, 2, generator=g, dtype=torch.float64) * 1000
    a[:, 2] = 3.0 + 2.0 * torch.rand(n, generator=g, dtype=torch.float64)
    a[:, 3] = 1.5 + torch.rand(n, generator=g, dtype=torch.float64)
    a[:, 4] = (torch.rand(n, generator=g, dtype=torch.float64) - 0.5) * 2 * math.pi
    b = a[torch.randperm(n, generator=g)].clone()
    b[:, :2] = a[:, :2] + (torch.rand(n, 2, generator=g, dtype=torch.float64) - 0.5) * 11.0
    return a.float(), b.float()


def shapely_truth(a: torch.Tensor, b: torch.Tensor) -> np.ndarray:
    """``shapely.intersects`` of the rectangles, corners computed here in float64."""
    import shapely

    def polygons(boxes: torch.Tensor) -> np.ndarray:
        x, y, length, width, h = boxes.double().numpy().T
        c, s = np.cos(h), np.sin(h)
        local = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=np.float64) * 0.5
        dx = local[None, :, 0] * length[:, None]
        dy = local[None, :, 1] * width[:, None]
        corners = np.stack(
            [x[:, None] + c[:, None] * dx - s[:, None] * dy,
             y[:, None] + s[:, None] * dx + c[:, None] * dy], -1
        )  # fmt: skip
        return shapely.polygons(corners)

    return shapely.intersects(polygons(a), polygons(b))


def methods() -> dict[str, Callable[[torch.Tensor, torch.Tensor], torch.Tensor]]:
    """Each method's overlap mask (N,) bool for (N, 5) boxes."""
    from torchdrivesim import infractions

    return {
        "pgs_supervision.box_overlap": lambda a, b: box_overlap(a, b),
        "pgs_supervision.box_separation <= 0": lambda a, b: box_separation(a, b) <= 0,
        "torchdrivesim iou_differentiable > 0": (
            lambda a, b: infractions.iou_differentiable(a[None], b[None])[0] > 0
        ),
        "torchdrivesim collision_detection_with_discs > 0": (
            lambda a, b: infractions.collision_detection_with_discs(a[None], b[None])[0] > 0
        ),
    }


# Pairs per timed call: the slowest method gets fewer (its rate does not depend on N).
SIZES = {
    "pgs_supervision.box_overlap": 1_000_000,
    "pgs_supervision.box_separation <= 0": 1_000_000,
    "torchdrivesim iou_differentiable > 0": 20_000,
    "torchdrivesim collision_detection_with_discs > 0": 200_000,
}


def run(agree_n: int, scale: float, min_run_time: float, rounds: int) -> list[dict[str, Any]]:
    """Time every method in ``rounds`` interleaved rounds; agreement on ``agree_n`` pairs."""
    torch.set_num_threads(1)
    a_all, b_all = make_pairs(max(int(max(SIZES.values()) * scale), agree_n))
    truth = shapely_truth(a_all[:agree_n], b_all[:agree_n])
    fns = methods()
    rates: dict[str, list[float]] = {name: [] for name in fns}
    iqrs: dict[str, list[float]] = {name: [] for name in fns}
    with torch.no_grad():
        for _ in range(rounds):  # interleaved, so a load change hits every method alike
            for name, fn in fns.items():
                n = max(1000, int(SIZES[name] * scale))
                a, b = a_all[:n].contiguous(), b_all[:n].contiguous()
                fn(a, b)  # warm-up (first-call allocations, kernel loading)
                m = benchmark.Timer(
                    "fn(a, b)", globals={"fn": fn, "a": a, "b": b}, num_threads=1
                ).blocked_autorange(min_run_time=min_run_time)
                rates[name].append(n / m.median)
                iqrs[name].append(m.iqr / m.median if m.median > 0 else 0.0)
        rows = []
        for name, fn in fns.items():
            got = fn(a_all[:agree_n], b_all[:agree_n]).numpy()
            rows.append({
                "method": name,
                "n": max(1000, int(SIZES[name] * scale)),
                "pairs_per_s": float(np.median(rates[name])),
                "pairs_per_s_rounds": rates[name],
                "iqr_rel": float(np.median(iqrs[name])),
                "agree": float((got == truth).mean()),
                "false_pos": int((got & ~truth).sum()),
                "false_neg": int((~got & truth).sum()),
                "agree_n": agree_n,
                "overlap_rate": float(truth.mean()),
            })  # fmt: skip
    return rows


def machine() -> dict[str, Any]:
    cpu = "unknown"
    flags: set[str] = set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and cpu == "unknown":
                cpu = line.split(":", 1)[1].strip()
            if line.startswith("flags") and not flags:
                flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    isa = "AVX-512" if "avx512f" in flags else "AVX2" if "avx2" in flags else "baseline"
    try:
        commit = subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
            capture_output=True, text=True, check=False,
        ).stdout.strip()  # fmt: skip
    except OSError:
        commit = "unknown"
    import torchdrivesim

    return {
        "cpu": cpu,
        "isa": isa,
        "threads": 1,
        "torch": torch.__version__,
        "torchdrivesim": getattr(torchdrivesim, "__version__", "?"),
        "python": platform.python_version(),
        "cpu_kernels": _cpu.available(),
        "commit": commit,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="a tenth of the pairs, short timing")
    parser.add_argument("--agree-n", type=int, default=100_000, help="pairs checked by shapely")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved timing rounds")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    scale, min_run = (0.1, 0.3) if args.quick else (1.0, 1.0)
    rounds = 1 if args.quick else args.rounds
    rows = run(args.agree_n if not args.quick else 20_000, scale, min_run, rounds)
    meta = machine()
    print(
        f"{meta['cpu']} ({meta['isa']}), 1 thread, torch {meta['torch']}, torchdrivesim "
        f"{meta['torchdrivesim']}, C kernels {meta['cpu_kernels']}, commit {meta['commit']}; "
        f"{rows[0]['agree_n']} pairs against shapely, {rows[0]['overlap_rate']:.1%} overlapping"
    )
    print()
    print(
        "| method | N timed | M pairs/s (median of rounds) | rounds | IQR | agreement with "
        "shapely | false pos | false neg |"
    )
    print("|---|---:|---:|---|---:|---:|---:|---:|")
    for r in rows:
        each = ", ".join(f"{x / 1e6:.3g}" for x in r["pairs_per_s_rounds"])
        print(
            f"| {r['method']} | {r['n']:.0e} | {r['pairs_per_s'] / 1e6:.3g} | {each} | "
            f"{r['iqr_rel']:.0%} | {100 * r['agree']:.2f} % | {r['false_pos']} | "
            f"{r['false_neg']} |"
        )
    if args.json:
        args.json.write_text(json.dumps({"meta": meta, "results": rows}, indent=2))


if __name__ == "__main__":
    main()
