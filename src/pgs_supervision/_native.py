"""The C box kernels of the CPU fast paths: built once per machine, loaded with ctypes.

``_box_kernels.c`` (shipped with the package) has two float32 kernels:

- ``box_pairs``: box separations or overlap masks for a grid of pairs, with the tile
  transposition and the arithmetic fused per tile of 64 pairs, which ``torch.compile``
  does not do (its kernels transpose a whole chunk, then compute; see
  ``benchmarks/RESULTS.md``);
- ``trajectory_overlap``: the NTPS step-wise mask of the ego's and the agents' trajectory
  boxes, headings carried from step to step in registers (5x the compiled kernel).

The source includes no Python or torch header, so a build is one call of the system C
compiler (``$CC``, else ``cc``, ``gcc`` or ``clang``), 0.15 s on the dev machine, the
first time a process needs it. The shared library is cached in ``$PGS_CACHE_DIR``
(default ``~/.cache/pgs_supervision``, or under ``$XDG_CACHE_HOME``) under a name that
hashes the source, the flags, the compiler and the CPU, so a home directory shared by
different machines never loads a library built for another CPU. Where that directory is
not writable, the build goes to a fresh temporary directory (once per process).

If no compiler works, a warning is emitted once and the ``torch.compile`` kernels (then
eager) run instead: the kernels are an accelerator, never a requirement.
``PGS_SAT_NATIVE=0`` in the environment (or ``sat._CONFIG.native = False``) switches
them off; ``PGS_SAT_COMPILE=0`` switches off every compiled kernel, these included.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from importlib import resources
from pathlib import Path

import torch
from torch import Tensor

_SOURCE = "_box_kernels.c"
#: Flags of every build. No ``-ffast-math``: NaN tests must survive, and the kernels are
#: written so that GCC and Clang vectorise them without it.
_FLAGS = ("-O3", "-ffp-contract=fast", "-fno-math-errno", "-shared", "-fPIC")
#: Optional flags, tried in this order until one set builds (``-march=native`` is missing
#: on some compilers, OpenMP on Apple's Clang).
_OPTIONAL = (("-march=native", "-fopenmp"), ("-march=native",), ("-fopenmp",), ())
#: Pairs per thread below which a call stays on one thread (a parallel region costs
#: ~5-10 us; 2**15 pairs take ~70 us).
_PAIRS_PER_THREAD = 1 << 15


def _threads(n: int) -> int:
    """OpenMP threads for ``n`` pairs: torch's intra-op count, one per ``_PAIRS_PER_THREAD``."""
    return max(1, min(torch.get_num_threads(), n // _PAIRS_PER_THREAD))


class _State:
    library: ctypes.CDLL | None = None
    failed: bool = False


def _cache_dir() -> Path:
    if "PGS_CACHE_DIR" in os.environ:
        return Path(os.environ["PGS_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "pgs_supervision"


def _compiler() -> str | None:
    if os.environ.get("CC"):
        return os.environ["CC"]
    for name in ("cc", "gcc", "clang"):
        if shutil.which(name):
            return name
    return None


def _cpu_identity() -> str:
    """The CPU model and feature flags (what ``-march=native`` depends on)."""
    parts = [platform.system(), platform.machine(), platform.processor()]
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("model name", "flags", "Features", "CPU part")):
                    parts.append(line.strip())
                if line.strip() == "":  # the first CPU is enough
                    break
    except OSError:
        pass
    return "\n".join(parts)


def _build(compiler: str, source: bytes) -> ctypes.CDLL:
    """Compile ``source`` (cached) and load it; raise ``RuntimeError`` if nothing builds."""
    version = subprocess.run(
        [compiler, "--version"], capture_output=True, text=True, timeout=60, check=False
    ).stdout
    cache = _cache_dir()
    try:
        cache.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=cache):  # writable?
            pass
    except OSError:  # a read-only home (containers, clusters): this process only
        cache = Path(tempfile.mkdtemp(prefix="pgs_supervision-"))
    errors = []
    machine = b"\0".join([source, version.encode(), _cpu_identity().encode()])
    for optional in _OPTIONAL:
        flags = (*_FLAGS, *optional)
        key = b"\0".join([machine, " ".join(flags).encode()])
        path = cache / f"box_kernels-{hashlib.sha256(key).hexdigest()[:20]}.so"
        if not path.exists():
            fd, tmp = tempfile.mkstemp(suffix=".so", dir=cache)
            os.close(fd)
            src = Path(tmp).with_suffix(".c")
            src.write_bytes(source)
            try:
                res = subprocess.run(
                    [compiler, *flags, str(src), "-o", tmp],
                    capture_output=True,
                    text=True,
                    timeout=300,
                    check=False,
                )
                if res.returncode != 0:
                    errors.append(f"{' '.join(optional) or 'no optional flags'}: {res.stderr}")
                    continue
                os.replace(tmp, path)  # atomic: concurrent builds give the same file
            finally:
                src.unlink(missing_ok=True)
                Path(tmp).unlink(missing_ok=True)
        try:
            return ctypes.CDLL(str(path))
        except OSError as exc:  # built but not loadable (e.g. its OpenMP runtime)
            errors.append(f"{' '.join(optional) or 'no optional flags'}: {exc}")
    raise RuntimeError(f"`{compiler}` failed: " + " | ".join(e.strip()[-300:] for e in errors))


def _load() -> ctypes.CDLL:
    compiler = _compiler()
    if compiler is None:
        raise RuntimeError("no C compiler found (set $CC)")
    source = resources.files("pgs_supervision").joinpath(_SOURCE).read_bytes()
    lib = _build(compiler, source)
    i64, i32, ptr = ctypes.c_int64, ctypes.c_int32, ctypes.c_void_p
    arr = ctypes.POINTER(i64)
    lib.pgs_box_pairs.argtypes = [ptr, ptr, ptr, i32, arr, arr, arr, i32, i32]
    lib.pgs_box_pairs.restype = ctypes.c_int
    f32 = ctypes.c_float
    lib.pgs_trajectory_overlap.argtypes = [ptr] * 9 + [i64] * 4 + [f32, i32]
    lib.pgs_trajectory_overlap.restype = ctypes.c_int
    lib.pgs_vector_transpose.argtypes = []
    lib.pgs_vector_transpose.restype = ctypes.c_int
    # A self-check on two pairs: overlapping 1 m deep (separation -1) and 2 m apart.
    cpu = torch.device("cpu")  # whatever the default device is
    boxes = torch.tensor([[0.0, 0, 4, 2, 0], [0, 0, 4, 2, 0]], device=cpu)
    other = torch.tensor([[3.0, 0, 4, 2, 0], [0, 4, 2, 2, 1.5707964]], device=cpu)
    out = torch.empty(2, device=cpu)
    _call(lib, boxes, other, out, ((2,), (5,), (5,)), mask=False, threads=1)
    if not torch.allclose(out, torch.tensor([-1.0, 2.0], device=cpu), atol=1e-6):
        raise RuntimeError(f"the built kernel gives {out.tolist()}, expected [-1, 2]")
    return lib


def library() -> ctypes.CDLL | None:
    """The loaded kernels, built on first use; ``None`` (after one warning) if that fails."""
    if _State.library is None and not _State.failed:
        try:
            _State.library = _load()
        except Exception as exc:  # no compiler, a failing build, a read-only cache...
            _State.failed = True
            warnings.warn(
                f"pgs_supervision: could not build the C box kernels ({exc}); using the "
                "torch.compile kernels",
                RuntimeWarning,
                stacklevel=2,
            )
    return _State.library


_MAX_DIMS = 8  # MAX_DIMS of the C source

_Grid = tuple[tuple[int, ...], tuple[int, ...], tuple[int, ...]]


def _call(
    lib: ctypes.CDLL, a: Tensor, b: Tensor, out: Tensor, grid: _Grid, *, mask: bool, threads: int
) -> None:
    shape, sa, sb = ((ctypes.c_int64 * len(v))(*v) for v in grid)  # alive through the call
    rc = lib.pgs_box_pairs(
        a.data_ptr(), b.data_ptr(), out.data_ptr(), len(grid[0]), shape, sa, sb, mask, threads
    )
    if rc != 0:
        raise RuntimeError(f"pgs_box_pairs failed on the grid {grid}")


def _grid(shape: tuple[int, ...], stride_a: tuple[int, ...], stride_b: tuple[int, ...]) -> _Grid:
    """The pair grid with the fewest dims: size-1 dims dropped, neighbours merged.

    Two neighbouring dims merge where both operands step through them as through one dim
    (``stride[d] == stride[d + 1] * shape[d + 1]``), so a contiguous batch is one dim of
    stride 5 and broadcasting keeps only the dims where a stride changes.
    """
    dims: list[tuple[int, int, int]] = []
    for n, sa, sb in zip(shape, stride_a, stride_b, strict=True):
        if n == 1:
            continue
        if dims:
            m, ma, mb = dims[-1]
            if ma == sa * n and mb == sb * n:
                dims[-1] = (m * n, sa, sb)
                continue
        dims.append((n, sa, sb))
    if not dims:
        dims.append((1, 0, 0))
    shapes, strides_a, strides_b = zip(*dims, strict=True)
    return shapes, strides_a, strides_b


def box_pairs(a: Tensor, b: Tensor, batch: torch.Size, *, mask: bool) -> Tensor | None:
    """Separations (float32) or overlap masks (bool) of float32 boxes on CPU.

    Returns ``None`` where the kernels do not apply (another dtype or device, a
    non-contiguous field dim, a layout of more than eight strided dims) or cannot be built.

    Shape:
        a: (..., 5), b: (..., 5) -> batch, their broadcast leading dims.
    """
    if any(t.dtype != torch.float32 or t.device.type != "cpu" for t in (a, b)):
        return None  # (CPU only: the kernels take raw pointers)
    a, b = a.detach().expand(*batch, 5), b.detach().expand(*batch, 5)
    if a.stride(-1) != 1 or b.stride(-1) != 1:
        return None
    grid = _grid(tuple(batch), a.stride()[:-1], b.stride()[:-1])
    if len(grid[0]) > _MAX_DIMS:
        return None
    lib = library()
    if lib is None:
        return None
    out = torch.empty(batch, dtype=torch.bool if mask else torch.float32, device=a.device)
    n = out.numel()
    if n:
        _call(lib, a, b, out, grid, mask=mask, threads=_threads(n))
    return out


def trajectory_overlap(
    ax: Tensor,
    ay: Tensor,
    ex: Tensor,
    ey: Tensor,
    a_start: Tensor,
    e_start: Tensor,
    a_size: Tensor,
    e_size: Tensor,
    *,
    min_step: float,
) -> Tensor | None:
    """``sat._trajectory_overlap_eager`` (same arguments, float32 on CPU) in one C pass.

    Returns ``None`` where the kernel does not apply (another dtype or device) or cannot be
    built.

    Shape:
        ax, ay: (T, B, M, A); ex, ey: (T, B); a_start: (3, B, M, A); e_start: (3, B);
        a_size: (2, B, A); e_size: (2, B) -> (T, B, M, A) bool.
    """
    args = (ax, ay, ex, ey, a_start, e_start, a_size, e_size)
    if any(t.dtype != torch.float32 or t.device.type != "cpu" for t in args):
        return None
    steps, batch, modes, agents = ax.shape
    want = [
        (steps, batch, modes, agents),
        (steps, batch, modes, agents),
        (steps, batch),
        (steps, batch),
        (3, batch, modes, agents),
        (3, batch),
        (2, batch, agents),
        (2, batch),
    ]
    if [tuple(t.shape) for t in args] != want:  # the kernel trusts these sizes
        raise ValueError(f"trajectory_overlap: shapes {[tuple(t.shape) for t in args]}")
    lib = library()
    if lib is None:
        return None
    dense = [t.detach().contiguous() for t in args]
    out = torch.empty(ax.shape, dtype=torch.bool, device=ax.device)
    n = out.numel()
    if n:
        lib.pgs_trajectory_overlap(
            *(t.data_ptr() for t in dense), out.data_ptr(), *ax.shape, min_step, _threads(n)
        )
    return out
