"""One factor at a time: the box kernels with one of their design choices undone, paired.

Builds copies of ``src/pgs_supervision/_cpu_kernels.c`` into a temporary directory, each
with one change (a source edit, checked to apply, or other compiler flags), with the flags
``setup.py`` uses, and times the raw kernels through ctypes as ``pgs_supervision._cpu``
calls them (a fresh ``torch.empty`` output per call, so fresh and reused memory behave as
in the package), one thread, float32, the variants alternating in every round. Reports per
variant and size the median over rounds of each round's median time and the median of the
per-round ratios to the unchanged build. (A developer tool: it runs the system C compiler;
the package itself never does.)

    taskset -c 1 python benchmarks/kernel_factors.py --sizes 1e5,1e6,1e7 --rounds 5
    python benchmarks/kernel_factors.py --variant x86-64-v3 ...   # one CPU variant alone
"""

from __future__ import annotations

import argparse
import ctypes
import math
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
SOURCE = ROOT / "src" / "pgs_supervision" / "_cpu_kernels.c"
#: setup.py's flags (``_FLAGS`` + ``_OPTIONAL``) and link flags.
FLAGS = ["-O3", "-std=gnu11", "-ffp-contract=off", "-fno-math-errno", "-Wno-psabi"]
FLAGS += ["-fopenmp-simd", "-shared", "-fPIC", "-pthread"]
VARIANT_FLAGS = {
    "all": ["-DPGS_CPU_VARIANT=0"],
    "baseline": ["-march=x86-64", "-mtune=generic", "-DPGS_CPU_VARIANT=1"],
    "x86-64-v3": ["-march=x86-64-v3", "-mtune=generic", "-DPGS_CPU_VARIANT=3"],
    "x86-64-v4": ["-march=x86-64-v4", "-mtune=generic", "-DPGS_CPU_VARIANT=4"],
}

#: name -> (source edits (old, new), extra flags): each undoes one choice of the source.
FACTORS: dict[str, tuple[list[tuple[str, str]], list[str]]] = {
    "this build": ([], []),
    "no huge-page advice (madvise)": (
        [("if (hi > lo) (void)madvise(", "if (0) (void)madvise(")],
        [],
    ),
    "no non-temporal gradient stores": (
        [("int stream = PGS_STREAM && (align & 15) == 0", "int stream = 0 && (align & 15) == 0")],
        [],
    ),
    "no residency probe (mincore): always stream": (
        [
            (
                "&& resident(out_a, bytes) && resident(out_b, bytes);",
                "&& (resident(out_a, 0) | 1);",
            )
        ],
        [],
    ),
    "no prefetch (inputs > 64 MiB)": (
        [("return ndim == 1 && n * 40 > PREFETCH_MIN_BYTES;", "return 0 * ndim * n;")],
        [],
    ),
    "16-float tile shuffles on every level": (
        [("#define TILE_WIDTH(p) ((p)->width)", "#define TILE_WIDTH(p) 16")],
        [],
    ),
    "ternary selects in the gradient": (
        [
            (
                "float w1 = pick(s1, g, 0.0f), w2 = pick(s2, g, 0.0f);\n"
                "    float w3 = pick(s3, g, 0.0f), w4 = pick(s4, g, 0.0f);",
                "float w1 = s1 ? g : 0.0f, w2 = s2 ? g : 0.0f;\n"
                "    float w3 = s3 ? g : 0.0f, w4 = s4 ? g : 0.0f;",
            ),
            (
                "return pick((x < 0.0f) | (x > 0.0f), w, 0.0f);",
                "return __builtin_islessgreater(x, 0.0f) ? w : 0.0f;",
            ),
        ],
        [],
    ),
    "rintf for the quarter turns": (
        [
            ("k = rint_small(h * TWO_OVER_PI);", "k = __builtin_rintf(h * TWO_OVER_PI);"),
            ("int odd = rint_small(half) != half;", "int odd = __builtin_rintf(half) != half;"),
        ],
        [],
    ),
    "multiply-add contraction (-ffp-contract=fast)": ([], ["-ffp-contract=fast"]),
    # d2687d3 compiled at first use for the CPU it ran on: its ISA and its tuning.
    "native ISA and tuning (-march=native -mtune=native)": ([], ["-march=native", "-mtune=native"]),
}

_P, _I32 = ctypes.c_void_p, ctypes.c_int32
_PAIRS = (ctypes.c_int, [_P, _P, _P, _I32, _P, _P, _P, _I32, _I32])
_GRAD = (ctypes.c_int, [_P, _P, _P, _P, _P, _I32, _P, _P, _P, _P, _I32])


def build(name: str, variant: str, out: Path) -> ctypes.CDLL:
    edits, flags = FACTORS[name]
    text = SOURCE.read_text()
    for old, new in edits:
        if old not in text:
            raise SystemExit(f"{name}: the source no longer contains {old!r}")
        text = text.replace(old, new)
    src = out / f"{abs(hash(name))}.c"
    lib = src.with_suffix(".so")
    src.write_text(text)
    cmd = ["cc", *FLAGS, *VARIANT_FLAGS[variant], *flags, str(src), "-o", str(lib), "-lm"]
    subprocess.run(cmd, check=True)
    dll = ctypes.CDLL(str(lib))
    dll.pgs_box_pairs.restype, dll.pgs_box_pairs.argtypes = _PAIRS
    dll.pgs_box_grad.restype, dll.pgs_box_grad.argtypes = _GRAD
    return dll


def pairs(n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """benchmarks/compare_installs.py's pairs: ~30 % overlapping."""
    g = torch.Generator().manual_seed(0)
    a = torch.empty(n, 5, dtype=torch.float64)
    a[:, :2] = torch.rand(n, 2, generator=g, dtype=torch.float64) * 1000
    a[:, 2] = 3.0 + 2.0 * torch.rand(n, generator=g, dtype=torch.float64)
    a[:, 3] = 1.5 + torch.rand(n, generator=g, dtype=torch.float64)
    a[:, 4] = (torch.rand(n, generator=g, dtype=torch.float64) - 0.5) * 2 * math.pi
    b = a[torch.randperm(n, generator=g)].clone()
    b[:, :2] = a[:, :2] + (torch.rand(n, 2, generator=g, dtype=torch.float64) - 0.5) * 11.0
    return a.float(), b.float()


def calls(dll: ctypes.CDLL, a: torch.Tensor, b: torch.Tensor) -> dict[str, Callable[[], None]]:
    n = a.shape[0]
    shape, stride = (ctypes.c_int64 * 1)(n), (ctypes.c_int64 * 1)(5)
    zero, one = (ctypes.c_int64 * 1)(0), torch.ones(1)

    def pairs_call(out: torch.Tensor, mask: int) -> None:
        pa, pb, po = a.data_ptr(), b.data_ptr(), out.data_ptr()
        dll.pgs_box_pairs(pa, pb, po, 1, shape, stride, stride, mask, 1)

    def overlap() -> None:
        pairs_call(torch.empty(n, dtype=torch.bool), 1)

    def separation() -> None:
        pairs_call(torch.empty(n, dtype=torch.float32), 0)

    def gradient() -> None:  # of a sum: the stride-0 grad of .sum().backward()
        ga = torch.empty((n, 5), dtype=torch.float32)
        gb = torch.empty((n, 5), dtype=torch.float32)
        dll.pgs_box_grad(
            a.data_ptr(), b.data_ptr(), one.data_ptr(), ga.data_ptr(), gb.data_ptr(), 1,
            shape, stride, stride, zero, 1,
        )  # fmt: skip

    return {"box_overlap": overlap, "separation": separation, "gradient": gradient}


def median_time(fn: Callable[[], None], reps: int) -> float:
    fn()
    fn()
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--sizes", default="1e5,1e6,1e7")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--variant", choices=sorted(VARIANT_FLAGS), default="all")
    p.add_argument("--factor", action="append", choices=sorted(FACTORS), help="default: all")
    args = p.parse_args()
    torch.set_num_threads(1)
    names = ["this build", *[f for f in (args.factor or FACTORS) if f != "this build"]]
    sizes = [int(float(s)) for s in args.sizes.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        dlls = {name: build(name, args.variant, Path(tmp)) for name in names}
        times: dict[tuple[str, str, int], list[float]] = {}
        for n in sizes:
            a, b = pairs(n)
            reps = max(5, int(2e7 // n))
            for r in range(args.rounds):
                order = names if r % 2 == 0 else names[::-1]
                for name in order:
                    for op, fn in calls(dlls[name], a, b).items():
                        times.setdefault((name, op, n), []).append(median_time(fn, reps))
                print(f"{n:.0e}: round {r + 1}/{args.rounds}", file=sys.stderr, flush=True)
    print(f"variant {args.variant}, {args.rounds} alternating rounds, one thread, float32\n")
    print("| factor undone | op | " + " | ".join(f"{n:.0e}: M/s (x this build)" for n in sizes))
    print("|---|---|" + "---:|" * len(sizes))
    for name in names:
        for op in ("box_overlap", "separation", "gradient"):
            cells = []
            for n in sizes:
                t = times[(name, op, n)]
                base = times[("this build", op, n)]
                ratio = statistics.median(x / y for x, y in zip(base, t, strict=True))
                cells.append(f"{n / statistics.median(t) / 1e6:.1f} ({ratio:.2f})")
            print(f"| {name} | {op} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
