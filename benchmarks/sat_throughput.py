"""Throughput of the SAT overlap engine against shapely and naive baselines.

Every method runs on the same seeded random box pairs (overlap rate ~30 %). Timing uses
``torch.utils.benchmark.Timer.blocked_autorange`` (median and IQR over blocks). The
streaming bandwidth (a large float32 read) gives the memory bound: 40 bytes per float32
pair (two 5-float boxes), 80 per float64 pair.

Peak memory at 1e7 pairs is measured in a subprocess as the growth of the peak resident
set (``VmHWM``, reset just before the call through ``/proc/self/clear_refs``) over the
resident set at the call's start (torch's CPU allocations are invisible to tracemalloc);
the subprocess first runs the call on a small input so compilation memory is not counted.

    python benchmarks/sat_throughput.py                 # full sweep 1e3 .. 1e7
    python benchmarks/sat_throughput.py --quick         # < 1 minute
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch.utils import benchmark

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from pgs_supervision import _cpu, sat  # noqa: E402


def make_pairs(n: int, dtype: torch.dtype, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    a = torch.empty(n, 5, dtype=torch.float64)
    a[:, :2] = torch.rand(n, 2, generator=g, dtype=torch.float64) * 1000
    a[:, 2] = 3.0 + 2.0 * torch.rand(n, generator=g, dtype=torch.float64)
    a[:, 3] = 1.5 + torch.rand(n, generator=g, dtype=torch.float64)
    a[:, 4] = (torch.rand(n, generator=g, dtype=torch.float64) - 0.5) * 2 * math.pi
    b = a[torch.randperm(n, generator=g)].clone()
    b[:, :2] = a[:, :2] + (torch.rand(n, 2, generator=g, dtype=torch.float64) - 0.5) * 11.0
    return a.to(dtype), b.to(dtype)


def corner_baseline(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Eager corner-based SAT: corners, 8 edge normals, projections of all corners."""
    ca, cb = sat.box_corners(a), sat.box_corners(b)
    axes = []
    for c in (ca, cb):
        e = torch.roll(c, -1, dims=-2) - c
        axes.append(torch.stack([e[..., 1], -e[..., 0]], -1))
    u = torch.cat(axes, dim=-2)  # (n, 8, 2)
    pa = torch.einsum("nkd,nvd->nkv", u, ca)
    pb = torch.einsum("nkd,nvd->nkv", u, cb)
    sep = (pa.amin(-1) > pb.amax(-1)) | (pb.amin(-1) > pa.amax(-1))
    return ~sep.any(-1)


def algorithm1_loop(a: np.ndarray, b: np.ndarray) -> list[bool]:
    """The paper's Algorithm 1, one pair at a time in Python."""
    out = []
    for box_a, box_b in zip(a.tolist(), b.tolist(), strict=True):
        corners = []
        for x, y, length, width, h in (box_a, box_b):
            c, s = math.cos(h), math.sin(h)
            pts = []
            for fl, fw in ((0.5, 0.5), (-0.5, 0.5), (-0.5, -0.5), (0.5, -0.5)):
                pts.append(
                    (x + fl * length * c - fw * width * s, y + fl * length * s + fw * width * c)
                )
            corners.append(pts)
        overlap = True
        for pts in corners:
            for i in range(4):
                ex = pts[(i + 1) % 4][0] - pts[i][0]
                ey = pts[(i + 1) % 4][1] - pts[i][1]
                pa = [ey * p[0] - ex * p[1] for p in corners[0]]
                pb = [ey * p[0] - ex * p[1] for p in corners[1]]
                if max(pa) < min(pb) or max(pb) < min(pa):
                    overlap = False
        out.append(overlap)
    return out


def on_reference(fn: Callable[[], object]) -> Callable[[], object]:
    """``fn`` with ``PGS_KERNELS=reference``: the chunked eager reference instead of a kernel."""

    def run() -> object:
        saved = os.environ.get("PGS_KERNELS")
        os.environ["PGS_KERNELS"] = "reference"
        try:
            return fn()
        finally:
            if saved is None:
                del os.environ["PGS_KERNELS"]
            else:
                os.environ["PGS_KERNELS"] = saved

    return run


def measure(fn: Callable[[], object], min_run_time: float) -> dict[str, float]:
    fn()  # warm-up
    m = benchmark.Timer(stmt="fn()", globals={"fn": fn}).blocked_autorange(
        min_run_time=min_run_time
    )
    return {"median_s": m.median, "iqr_s": m.iqr}


def bandwidth(threads: int, device: str = "cpu") -> float:
    """Streaming-read bound (bytes/s): a 256 MiB (CPU) or 2 GiB (CUDA) float32 sum."""
    torch.set_num_threads(threads)
    x = torch.ones((512 if device == "cuda" else 64) * 1024 * 1024, device=device)
    m = benchmark.Timer(stmt="x.sum()", globals={"x": x}).blocked_autorange(min_run_time=0.5)
    return x.numel() * 4 / m.median


def _status_kib(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise OSError(field)


def reset_peak_rss() -> int:
    """Reset the kernel's peak-RSS mark (Linux: ``clear_refs`` 5) and return the RSS in KiB.

    After this, ``VmHWM`` is the peak of what follows, so the growth of a call is measured
    from its own start rather than from an earlier high-water mark left by building the
    inputs. Off Linux, falls back to ``ru_maxrss`` (an upper bound).
    """
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return _status_kib("VmRSS")
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def peak_rss_kib() -> int:
    """Peak RSS in KiB since :func:`reset_peak_rss` (``VmHWM``), else ``ru_maxrss``."""
    try:
        return _status_kib("VmHWM")
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def _fwd_bwd(a: torch.Tensor, b: torch.Tensor) -> None:
    a, b = a.requires_grad_(), b.requires_grad_()
    sat.box_separation(a, b).sum().backward()


def peak_memory_child(n: int, method: str) -> None:
    torch.set_num_threads(1)
    a, b = make_pairs(n, torch.float32)
    fn = {
        "box_overlap": sat.box_overlap,
        "box_separation": sat.box_separation,
        "box_separation_fwd_bwd": _fwd_bwd,
    }[method]
    fn(a[:100000].clone(), b[:100000].clone())  # first-call allocations outside the window
    before = reset_peak_rss()
    t0 = time.perf_counter()
    fn(a, b)
    dt = time.perf_counter() - t0
    after = peak_rss_kib()
    print(
        json.dumps(
            {
                "delta_bytes": (after - before) * 1024,
                "input_bytes": 2 * a.numel() * 4,
                "seconds": dt,
            }
        )
    )


def peak_memory(n: int, method: str) -> dict[str, float]:
    res = subprocess.run(
        [sys.executable, __file__, "--peak-child", method, "--sizes", str(n)],
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(res.stdout.strip().splitlines()[-1])


def git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            check=False,
        )
        return out.stdout.strip() or "uncommitted"
    except OSError:
        return "unknown"


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--sizes", default="1e3,1e4,1e5,1e6,1e7", help="comma-separated pair counts")
    p.add_argument("--threads", default="1,all", help="comma-separated: numbers or 'all'")
    p.add_argument("--dtypes", default="float32,float64")
    p.add_argument(
        "--baseline-max",
        type=float,
        default=1e6,
        help="largest N for shapely and the eager corner baseline",
    )
    p.add_argument("--loop-n", type=int, default=2000, help="pairs for the Python loop")
    p.add_argument("--min-run-time", type=float, default=1.0)
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    p.add_argument("--no-memory", action="store_true", help="skip the 1e7 peak-memory run")
    p.add_argument("--cuda", action="store_true", help="also time on CUDA if available")
    p.add_argument("--quick", action="store_true", help="1e3..1e5, one thread, float32 (< 1 min)")
    p.add_argument("--smoke", action="store_true", help="tiny sizes, eager only (for tests)")
    p.add_argument("--peak-child", default=None, help=argparse.SUPPRESS)
    args = p.parse_args()
    sizes = [int(float(s)) for s in args.sizes.split(",")]
    if args.peak_child:
        peak_memory_child(sizes[0], args.peak_child)
        return
    if args.quick or args.smoke:
        sizes = [1000, 10000] if args.smoke else [1000, 10000, 100000]
        args.threads, args.dtypes, args.no_memory = "1", "float32", True
        args.min_run_time = 0.02 if args.smoke else 0.2
        args.loop_n = 200 if args.smoke else 1000
        args.baseline_max = min(args.baseline_max, 1e5)
    import shapely  # imported here: only the benchmark needs it

    all_threads = os.cpu_count() or 1
    thread_list = [all_threads if t == "all" else int(t) for t in args.threads.split(",")]
    devices = ["cpu"] + (["cuda"] if args.cuda and torch.cuda.is_available() else [])
    rows: list[dict[str, object]] = []
    bw: dict[int, float] = {}
    bw_dev = math.nan  # the accelerator's bound (one device)
    for device in devices[1:]:
        bw_dev = bandwidth(1, device)
        print(f"{device}: streaming read {bw_dev / 1e9:.1f} GB/s", flush=True)
    for threads in thread_list:
        bw[threads] = bandwidth(threads)
        print(f"threads={threads}: streaming read {bw[threads] / 1e9:.1f} GB/s", flush=True)
        for dtype_name in args.dtypes.split(","):
            dtype = getattr(torch, dtype_name)
            bytes_per_pair = 10 * torch.finfo(dtype).bits // 8
            for device in devices:
                for n in sizes:
                    a, b = make_pairs(n, dtype)
                    a, b = a.to(device), b.to(device)
                    rate = sat.box_overlap(a, b).double().mean().item()
                    pa, pb = sat.box_corners(a), sat.box_corners(b)
                    ag, bg = a.clone().requires_grad_(), b.clone().requires_grad_()

                    def fwd_bwd(ag: torch.Tensor = ag, bg: torch.Tensor = bg) -> None:
                        sat.box_separation(ag, bg).sum().backward()
                        ag.grad = bg.grad = None

                    methods: dict[str, tuple[Callable[[], object], int]] = {
                        "box_overlap": (lambda a=a, b=b: sat.box_overlap(a, b), n),
                        "box_separation fwd": (lambda a=a, b=b: sat.box_separation(a, b), n),
                        "box_separation fwd+bwd": (fwd_bwd, n),
                        "sat_overlap (corners)": (lambda pa=pa, pb=pb: sat.sat_overlap(pa, pb), n),
                    }
                    if n <= args.baseline_max:  # what runs where no kernel applies
                        methods["box_overlap (reference)"] = (
                            on_reference(lambda a=a, b=b: sat.box_overlap(a, b)),
                            n,
                        )
                    if n <= args.baseline_max:
                        methods["eager corner 8-axis"] = (lambda a=a, b=b: corner_baseline(a, b), n)
                        if device == "cpu" and dtype_name == args.dtypes.split(",")[0]:
                            ca = pa.double().cpu().numpy()
                            cb = pb.double().cpu().numpy()
                            ga, gb = shapely.polygons(ca), shapely.polygons(cb)
                            methods["shapely prebuilt"] = (
                                lambda ga=ga, gb=gb: shapely.intersects(ga, gb),
                                n,
                            )
                            an, bn = a.double().cpu().numpy(), b.double().cpu().numpy()

                            def shp_params(an: np.ndarray = an, bn: np.ndarray = bn) -> object:
                                pa_ = sat.box_corners(torch.from_numpy(an)).numpy()
                                pb_ = sat.box_corners(torch.from_numpy(bn)).numpy()
                                return shapely.intersects(
                                    shapely.polygons(pa_), shapely.polygons(pb_)
                                )

                            methods["shapely from params"] = (shp_params, n)
                    if device == "cpu" and n == sizes[0] and threads == thread_list[0]:
                        m = min(args.loop_n, n)
                        an, bn = a[:m].double().numpy(), b[:m].double().numpy()
                        methods["python loop (Alg. 1)"] = (
                            lambda an=an, bn=bn: algorithm1_loop(an, bn),
                            m,
                        )
                    torch.set_num_threads(threads)
                    for name, (fn, count) in methods.items():
                        r = measure(fn, args.min_run_time)
                        pairs_s = count / r["median_s"]
                        rel_iqr = r["iqr_s"] / r["median_s"]
                        row = {
                            "method": name,
                            "n": n,
                            "dtype": dtype_name,
                            "threads": threads,
                            "device": device,
                            "pairs_per_s": pairs_s,
                            "iqr_pairs_per_s": pairs_s * rel_iqr,
                            "overlap_rate": rate,
                            "bandwidth_fraction": pairs_s
                            * bytes_per_pair
                            / (bw[threads] if device == "cpu" else bw_dev),
                        }
                        rows.append(row)
                        print(
                            f"{name:26s} n={n:>9d} {dtype_name} t={threads} {device}: "
                            f"{pairs_s / 1e6:9.3f} M pairs/s (IQR {rel_iqr:.1%}), "
                            f"{row['bandwidth_fraction']:.1%} of bandwidth bound",
                            flush=True,
                        )
    # ratio to shapely (prebuilt, float64, same n and threads)
    ref = {
        (r["n"], r["threads"]): r["pairs_per_s"] for r in rows if r["method"] == "shapely prebuilt"
    }
    for r in rows:
        base = ref.get((r["n"], r["threads"]))
        r["vs_shapely"] = (r["pairs_per_s"] / base) if base else None  # type: ignore[operator]
    memory = {}
    if not args.no_memory:
        for method in ("box_overlap", "box_separation", "box_separation_fwd_bwd"):
            memory[method] = peak_memory(10_000_000, method)
            print(f"peak memory {method} 1e7: {memory[method]}", flush=True)
    meta = {
        "torch": torch.__version__,
        "python": platform.python_version(),
        "cpu": cpu_name(),
        "cpu_count": all_threads,
        "git_commit": git_commit(),
        "cpu_kernels": _cpu.available(),
        "cpu_dispatch": bool(lib.pgs_cpu_dispatch()) if (lib := _cpu.library()) else None,
        "bandwidth_bytes_per_s": {str(k): v for k, v in bw.items()},
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "cuda": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "sat_throughput.json").write_text(
        json.dumps({"meta": meta, "results": rows, "peak_memory": memory}, indent=2)
    )
    lines = [
        "| method | N | dtype | threads | device | M pairs/s | IQR | x shapely | of BW bound |",
        "|---|---:|---|---:|---|---:|---:|---:|---:|",
    ]
    for r in rows:
        vs = f"{r['vs_shapely']:.1f}" if r["vs_shapely"] else "-"
        lines.append(
            f"| {r['method']} | {r['n']:.0e} | {r['dtype']} | {r['threads']} | {r['device']} | "
            f"{r['pairs_per_s'] / 1e6:.2f} | {r['iqr_pairs_per_s'] / 1e6:.2f} | {vs} | "
            f"{r['bandwidth_fraction']:.1%} |"
        )
    for method, mem in memory.items():
        lines.append(
            f"\nPeak memory {method} at 1e7 pairs: {mem['delta_bytes'] / 1e6:.0f} MB "
            f"over {mem['input_bytes'] / 1e6:.0f} MB of inputs "
            f"({mem['delta_bytes'] / mem['input_bytes']:.2f}x)"
        )
    (out / "sat_throughput.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {out / 'sat_throughput.json'} and {out / 'sat_throughput.md'}")


if __name__ == "__main__":
    main()
