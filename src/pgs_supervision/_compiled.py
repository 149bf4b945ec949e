"""Compiled kernels of the fast paths: the registry, the switches and the eager fallback.

Every kernel is an eager function registered under a name in ``_KERNELS``; ``_kernel``
compiles it with ``torch.compile(fullgraph=True)`` on first use (static shapes, or
automatic dynamic shapes for the names in ``_AUTO_DYNAMIC``), caches it in ``_COMPILED``
and runs it. If the compiled call fails while the eager function succeeds on the same
arguments (a missing C++ compiler, an inductor bug), a warning is emitted once and the
eager kernels are used from then on; if the eager function fails too, its error (bad
input) propagates. ``PGS_SAT_COMPILE=0`` in the environment disables compilation.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch


def _env_flag(name: str) -> bool:
    """An on/off environment switch, on unless set to 0/false/no/off."""
    return os.environ.get(name, "1").strip().lower() not in ("0", "false", "no", "off")


@dataclass
class _FastPathConfig:
    """Switches of the fast path (private; tests and benchmarks change them).

    ``native``: the float32 box forward runs in the C kernels of ``_native`` (needs
    ``compile`` too); ``PGS_SAT_NATIVE=0`` turns them off.
    ``min_native_pairs``: from it the C kernels run. A call costs ~20 us more than the
    validation every path shares, against ~100 us for the eager closed form even at 64
    pairs (measured on the dev machine), so they run from one pair.
    ``min_pairs``: below it (where the C kernels do not apply) the eager reference runs.
    A compiled-path call costs at least one full (padded) chunk, ~0.5-0.6 ms; the eager
    closed form takes that long at ~2e4 pairs (measured 0.54 ms at 16,384 and 1.16 ms at
    32,768 pairs).
    ``min_poly_pairs``, ``poly_chunk``: the same for polygons. Their kernel costs ~40 ns a
    pair, so 2**13-pair chunks amortise the call as well and pad less; their eager path is
    ~3-20x slower (1.9 vs 0.57 ms at 1e3, 16 vs 0.87 ms at 1e4 pairs of 4-gons).
    ``min_fused``: the same for the fused NTPS kernels (no padding, one call of ~0.08 ms):
    at 1,800 trajectory steps eager took 0.52 ms.
    ``chunk``: the static pair count of one compiled call. 2**16 pairs (2.6 MB of float32
    boxes per operand) amortise the ~25 us cost of a compiled call; 2**15 lost ~10 %,
    2**17 gained nothing (measured on the 2-core AMD EPYC dev machine, float32, one thread:
    see benchmarks/RESULTS.md).
    """

    compile: bool = _env_flag("PGS_SAT_COMPILE")
    native: bool = _env_flag("PGS_SAT_NATIVE")
    min_native_pairs: int = 1
    min_pairs: int = 24_576
    min_poly_pairs: int = 1024
    poly_chunk: int = 1 << 13
    min_fused: int = 1024
    chunk: int = 1 << 16
    compile_failed: bool = False


_CONFIG = _FastPathConfig()
_COMPILED: dict[str, Callable[..., object]] = {}


#: Inductor options of every kernel: let the C++ compiler contract ``a * b + c`` into one
#: fused multiply-add (the box kernels are mostly such products; ~10 % faster measured, and
#: each contraction rounds once instead of twice). Only options this torch knows are passed
#: (see ``_inductor_options``): an unknown one would fail every compile.
_INDUCTOR_OPTIONS: dict[str, Any] = {"cpp.enable_floating_point_contract_flag": "fast"}


def _inductor_options() -> dict[str, Any]:
    """The entries of ``_INDUCTOR_OPTIONS`` that this torch's inductor config has."""
    from torch._inductor import config

    known = {}
    for key, value in _INDUCTOR_OPTIONS.items():
        node: Any = config
        for part in key.split("."):
            node = getattr(node, part, _MISSING)
        if node is not _MISSING:
            known[key] = value
    return known


_MISSING = object()
#: Eager kernels by name (registered by the modules that define them).
_KERNELS: dict[str, Callable[..., Any]] = {}
#: Kernels compiled with automatic dynamic shapes (static first, dynamic after the first
#: new shape) instead of one static chunk size.
_AUTO_DYNAMIC: set[str] = set()


def _use_fast_path(num_pairs: int, device: torch.device, *, kind: str = "box") -> bool:
    """Whether ``num_pairs`` work items take a fast path; ``kind`` picks the threshold.

    Never on other devices, while ``torch.compile`` or ``torch.jit`` trace, or inside a
    ``torch.func`` transform.

    ``kind``: ``"box"`` (``min_pairs``), ``"native"`` (``min_native_pairs``; the C kernels,
    so also only with ``compile`` and ``native`` on), ``"poly"`` (``min_poly_pairs``) or
    ``"fused"`` (``min_fused``).
    """
    if kind == "box":
        threshold = _CONFIG.min_pairs
    elif kind == "native":
        if not (_CONFIG.compile and _CONFIG.native):
            return False
        threshold = _CONFIG.min_native_pairs
    elif kind == "poly":
        threshold = _CONFIG.min_poly_pairs
    else:
        threshold = _CONFIG.min_fused
    return (
        num_pairs >= threshold
        and device.type == "cpu"
        and not torch.compiler.is_compiling()
        and not torch.jit.is_tracing()
        and _functorch_level() is None
    )


def _functorch_level() -> int | None:
    """The innermost active ``torch.func`` transform (vmap, grad, ...), ``None`` outside.

    Inside a transform the operands are wrapped tensors without storage, which neither the
    C kernels nor a compiled graph called from eager code accept: the eager reference runs.
    """
    level = getattr(torch._C._functorch, "maybe_current_level", None)
    return None if level is None else level()


def _kernel(name: str, *args: Any) -> Any:
    """Run a registered kernel compiled once and cached; fall back to eager if that fails.

    Python scalars among ``args`` (widths, radii, flags) are guarded constants of the
    compiled code; tensors may change shape (automatic dynamic shapes for the names in
    ``_AUTO_DYNAMIC``).
    """
    eager = _KERNELS[name]
    if not _CONFIG.compile or _CONFIG.compile_failed:
        return eager(*args)
    fn = _COMPILED.get(name)
    if fn is None:
        dynamic = None if name in _AUTO_DYNAMIC else False
        options = _inductor_options()
        fn = torch.compile(eager, fullgraph=True, dynamic=dynamic, options=options)
        _COMPILED[name] = fn
    try:
        if name not in _AUTO_DYNAMIC:  # static chunk kernels: no patching (15 us a call)
            return fn(*args)
        # Floats stay constants (guarded) when dynamic shapes kick in: the validation code
        # branches on them in Python.
        with torch._dynamo.config.patch(specialize_float=True):
            return fn(*args)
    except Exception as exc:  # compiler/toolchain failure, or an input error
        result = eager(*args)  # an input error raises here, from the reference path
        _CONFIG.compile_failed = True
        warnings.warn(
            f"pgs_supervision: torch.compile failed ({type(exc).__name__}: {exc}); "
            "using the eager kernels",
            RuntimeWarning,
            stacklevel=3,
        )
        return result


def _fused(name: str, work: int, device: torch.device, *args: Any) -> Any:
    """A registered no-gradient kernel: compiled for ``work >= min_fused`` on CPU, else eager."""
    if _use_fast_path(work, device, kind="fused"):
        return _kernel(name, *args)
    return _KERNELS[name](*args)
