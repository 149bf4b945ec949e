"""Throughput of the Triton box kernels on one CUDA device, against the HBM bound and eager.

One run measures, on the same device: the streaming bandwidth (a large ``copy_``: read +
write, and a large ``sum``: read only), then ``box_pairs`` (separations and masks),
``box_separation_backward`` and ``trajectory_overlap``, each against the eager torch
reference on CUDA (``sat._box_sep_fields``, ``sat._trajectory_overlap_eager``). Timing:
CUDA events around each call, median of ``--repeat`` calls after warm-up (the first call,
which compiles the kernel, is reported separately). The bound of a call is its bytes moved
(float32 boxes read once: 40 bytes per pair; 4 bytes per separation, 1 per mask written)
over the measured copy bandwidth. Before timing, the kernels are checked against the
reference on 1e6 pairs, huge headings included. Prints markdown tables.

    python benchmarks/cuda_kernels.py                   # 1e6, 1e7, 1e8 pairs
    python benchmarks/cuda_kernels.py --sizes 1e6 1e7 --repeat 5
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from pgs_supervision import sat  # noqa: E402


def cuda_ms(fn: Callable[[], object], repeat: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        fn()
        end.record()
        end.synchronize()
        times.append(start.elapsed_time(end))
    return statistics.median(times)


def boxes(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator(device="cuda").manual_seed(seed)
    x = torch.rand(n, 5, device="cuda", generator=g)
    x[:, :2] = x[:, :2] * 40.0 - 20.0
    x[:, 2:4] = x[:, 2:4] * 4.0 + 0.5
    x[:, 4] = x[:, 4] * 12.0 - 6.0
    return x


def bandwidth(repeat: int) -> tuple[float, float]:
    """Copy (read + write) and read-only bandwidth in bytes/s over 2 GiB."""
    src = torch.empty(2**29, device="cuda")  # 2 GiB of float32
    src.uniform_()
    dst = torch.empty_like(src)
    nbytes = src.numel() * 4
    copy = 2 * nbytes / (cuda_ms(lambda: dst.copy_(src), repeat) * 1e-3)
    read = nbytes / (cuda_ms(src.sum, repeat) * 1e-3)
    return copy, read


def check(k: ModuleType) -> str:
    """Max separation error (relative to the scene) and mask mismatches on 1e6 pairs."""
    a, b = boxes(10**6, 1), boxes(10**6, 2)
    idx = torch.arange(0, a.shape[0], 97, device="cuda")
    huge = torch.tensor([1e8, -1e8, 1e30, -3e38, 3e38], device="cuda")
    a[idx, 4] = huge[torch.arange(idx.numel(), device="cuda") % huge.numel()]
    ref = sat._box_sep_fields(*a.unbind(-1), *b.unbind(-1))
    sep = k.box_pairs(a, b, mask=False)
    ovl = k.box_pairs(a, b, mask=True)
    err = float((sep - ref).abs().max() / 41.0)
    clear = ref.abs() > 1e-4
    wrong = int((ovl != (ref <= 0))[clear].sum())
    bcast = k.box_pairs(*torch.broadcast_tensors(a[:1000, None], b[None, :1000]), mask=False)
    ref_b = sat._box_sep_fields(*a[:1000, None].unbind(-1), *b[None, :1000].unbind(-1))
    err_b = float((bcast - ref_b).abs().max() / 41.0)
    return f"max rel. error {err:.2e} (broadcast 1000x1000: {err_b:.2e}), mask mismatches {wrong}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", type=float, nargs="+", default=[1e6, 1e7, 1e8])
    parser.add_argument("--repeat", type=int, default=10)
    args = parser.parse_args()
    if not torch.cuda.is_available():
        raise SystemExit("cuda_kernels.py: no CUDA device here; run it on a GPU machine.")
    from pgs_supervision import _triton as k

    torch.manual_seed(0)
    print(f"device: {torch.cuda.get_device_name()}, torch {torch.__version__}", end="")
    import triton

    print(f", triton {triton.__version__}\n")
    copy_bw, read_bw = bandwidth(args.repeat)
    print(f"HBM: copy {copy_bw / 1e9:.0f} GB/s (read + write), sum {read_bw / 1e9:.0f} GB/s\n")
    t0 = time.perf_counter()
    k.box_pairs(boxes(1000, 0), boxes(1000, 1), mask=False)
    torch.cuda.synchronize()
    print(f"first box_pairs call (compile): {time.perf_counter() - t0:.2f} s")
    print(f"check vs eager: {check(k)}\n")

    print("| op | pairs | Triton ms | pairs/s | bound ms | % of bound | eager ms | speed-up |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for size in args.sizes:
        bench_boxes(k, int(size), copy_bw, args.repeat)
        torch.cuda.empty_cache()
    for agents in (300, 3000):  # NTPS step mask at VAD scale and 10x the agents
        bench_trajectories(k, agents, copy_bw, args.repeat)


def row(
    name: str,
    n: int,
    fn: Callable[[], object],
    ref: Callable[[], object],
    nbytes: int,
    copy_bw: float,
    repeat: int,
) -> None:
    ms = cuda_ms(fn, repeat)
    try:
        ref_ms = cuda_ms(ref, max(3, repeat // 3), warmup=1)
        ref_s = f"{ref_ms:.3f} | {ref_ms / ms:.1f}x"
    except torch.OutOfMemoryError:
        ref_s = "out of memory | -"
    torch.cuda.empty_cache()
    bound = nbytes / copy_bw * 1e3
    print(
        f"| {name} | {n:.0e} | {ms:.3f} | {n / ms * 1e3:.3g} | {bound:.3f} | "
        f"{100 * bound / ms:.0f} % | {ref_s} |"
    )


def bench_boxes(k: ModuleType, n: int, copy_bw: float, repeat: int) -> None:
    a, b = boxes(n, 3), boxes(n, 4)
    fields = (*a.unbind(-1), *b.unbind(-1))
    row(
        "box_pairs (sep)",
        n,
        lambda: k.box_pairs(a, b, mask=False),
        lambda: sat._box_sep_fields(*fields),
        44 * n,
        copy_bw,
        repeat,
    )
    row(
        "box_pairs (mask)",
        n,
        lambda: k.box_pairs(a, b, mask=True),
        lambda: sat._box_sep_fields(*fields) <= 0,
        41 * n,
        copy_bw,
        repeat,
    )
    if n > 10**7:
        return
    grad = torch.ones(n, device="cuda")

    def eager_backward() -> None:
        ar, br = a.detach().requires_grad_(), b.detach().requires_grad_()
        sat._box_sep_fields(*ar.unbind(-1), *br.unbind(-1)).backward(grad)

    row(
        "backward",
        n,
        lambda: k.box_separation_backward(a, b, grad),
        eager_backward,
        84 * n,
        copy_bw,
        repeat,
    )


def bench_trajectories(k: ModuleType, agents: int, copy_bw: float, repeat: int) -> None:
    t, bsz, m = 6, 32, 6
    g = torch.Generator(device="cuda").manual_seed(5)

    def r(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, device="cuda", generator=g)

    targs = (
        r(t, bsz, m, agents).cumsum(0) * 3,
        r(t, bsz, m, agents).cumsum(0) * 3,
        r(t, bsz).cumsum(0) * 3,
        r(t, bsz).cumsum(0) * 3,
        r(3, bsz, m, agents),
        r(3, bsz),
        r(2, bsz, agents).abs() + 1,
        r(2, bsz).abs() + 1,
    )
    out = k.trajectory_overlap(*targs, sat._DEFAULT_MIN_STEP)
    wrong = int((out != sat._trajectory_overlap_eager(*targs)[0]).sum())
    print(f"| (trajectory_overlap A={agents}: {wrong} steps differ from eager) | | | | | | | |")
    lanes = t * bsz * m * agents
    row(
        f"trajectory_overlap A={agents}",
        lanes,
        lambda: k.trajectory_overlap(*targs, sat._DEFAULT_MIN_STEP),
        lambda: sat._trajectory_overlap_eager(*targs),
        lanes * 9 + (3 * bsz * m * agents) * 4,
        copy_bw,
        repeat,
    )


if __name__ == "__main__":
    main()
