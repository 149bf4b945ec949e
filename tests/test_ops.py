"""Tests generated from the op table (``pgs_supervision._ops.OPS``): the same set for every op.

For each entry: its pieces exist (examples, agreement rule, released schema, a row in the
module docstring, autograd exactly for the differentiable ops), ``torch.library.opcheck``
(schema, autograd registration, fake tensors, AOT dispatch with dynamic shapes), the schema
freeze, ``vmap`` against a loop, every kernel (C on CPU; Triton, interpreted on CPU) against
the reference over dtype x layout, and the gradient of each differentiable op against
autograd of its formula, also under ``torch.func``. A new op without one of these pieces
fails here.
"""

from __future__ import annotations

import ast
import importlib.util
import math
import os
import re
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
import torch
from torch import Tensor

from pgs_supervision import _cpu, _ops

from .op_examples import AGREEMENT, EXAMPLES, GRAD_ARGS

# NumPy (Triton's interpreter) warns where NaN/Inf inputs meet; the tests want exactly those.
pytestmark = pytest.mark.filterwarnings(
    "ignore:(invalid value|overflow) encountered:RuntimeWarning"
)
OPS = _ops.OPS
NAMES = [op.name for op in OPS]
ROOT = Path(__file__).resolve().parents[1]

#: The schemas of released ops. They never change: a user's warm inductor cache holds
#: compiled graphs that call them with these signatures (a changed op is a new name). A
#: new op is added here when it is released (the test below fails until it is).
RELEASED_SCHEMAS = {
    "box_separation": "(Tensor a, Tensor b) -> Tensor",
    "box_overlap": "(Tensor a, Tensor b) -> Tensor",
    "box_separation_grads": "(Tensor a, Tensor b, Tensor grad) -> (Tensor, Tensor)",
    "box_separation_backward": "(Tensor a, Tensor b, Tensor grad) -> Tensor",
    "trajectory_overlap": (
        "(Tensor ax, Tensor ay, Tensor ex, Tensor ey, Tensor a_start, Tensor e_start, "
        "Tensor a_size, Tensor e_size, float min_step) -> Tensor"
    ),
    "top1_modes": "(Tensor agents, Tensor scores) -> Tensor",
    "lane_nearest": (
        "(Tensor pts, Tensor? point_mask, Tensor? lane_mask, Tensor ego) "
        "-> (Tensor, Tensor, Tensor, Tensor)"
    ),
    "lane_slots": (
        "(Tensor pts, Tensor? point_mask, Tensor? lane_mask, Tensor? candidate, Tensor ego, "
        "Tensor cos_h, Tensor sin_h, Tensor half_w) -> (Tensor, Tensor, Tensor, Tensor, Tensor)"
    ),
    "polyline_nearest": (
        "(Tensor query, Tensor poly, Tensor poly_mask, bool segments) -> (Tensor, Tensor)"
    ),
    "ntps_hinge_sum": (
        "(Tensor ax, Tensor ay, Tensor ex, Tensor ey, Tensor overlap, Tensor beta, "
        "Tensor weight) -> Tensor"
    ),
    "ntps_hinge_sum_backward": (
        "(Tensor ax, Tensor ay, Tensor ex, Tensor ey, Tensor overlap, Tensor beta, "
        "Tensor weight, Tensor grad) -> Tensor[]"
    ),
    "poly_separation": "(Tensor a, Tensor b) -> Tensor",
    "poly_overlap": "(Tensor a, Tensor b) -> Tensor",
    # new in the unreleased version (the gradient of poly_separation)
    "poly_separation_grads": "(Tensor a, Tensor b, Tensor grad) -> (Tensor, Tensor)",
    "first_collision": (
        "(Tensor ego, Tensor agents, Tensor? ego_mask, Tensor? agent_mask) -> (Tensor, Tensor)"
    ),
}

#: Where a kernel's NaN results differ from the reference's. Strict: each turns into a
#: failure when its kernel is fixed, and its mark goes.
KNOWN_NAN_DIFFERENCES: dict[tuple[str, str, str, str], str] = {}
"""(op, backend, dtype, layout) cases whose NaN results differ from the reference (none)."""


def overload(name: str) -> Any:
    return getattr(torch.ops.pgs_supervision, name).default


def example(name: str, dtype: torch.dtype = torch.float32, seed: int = 0) -> list[Any]:
    return EXAMPLES[name](dtype, seed)


# --------------------------------------------------------------------------- the pieces


def test_every_op_has_its_pieces() -> None:
    """Examples, agreement rules, gradients and released schemas name exactly the table."""
    names = set(NAMES)
    assert len(names) == len(NAMES), "two entries with one name"
    assert set(EXAMPLES) == names, set(EXAMPLES) ^ names
    assert set(AGREEMENT) == names, set(AGREEMENT) ^ names
    assert set(RELEASED_SCHEMAS) == names, set(RELEASED_SCHEMAS) ^ names
    assert set(torch.ops.pgs_supervision) >= names
    assert {op.name for op in OPS if op.autograd is not None} == set(GRAD_ARGS)
    for op in OPS:  # a gradient needs the formula torch.func transforms differentiate
        assert (op.differentiable is not None) == (op.autograd is not None), op.name


@pytest.mark.parametrize("name", NAMES)
def test_schema_is_frozen(name: str) -> None:
    op = _ops.OP[name]
    assert op.schema == RELEASED_SCHEMAS[name]
    assert str(overload(name)._schema) == f"pgs_supervision::{name}{RELEASED_SCHEMAS[name]}"
    assert len(op.args) == len(overload(name)._schema.arguments), "one rule per argument"
    for spec, arg in zip(op.args, overload(name)._schema.arguments, strict=True):
        assert (spec is None) == ("Tensor" not in str(arg.type)), (name, arg.name)


def test_the_docstring_table_lists_every_op_and_its_kernels() -> None:
    rows = {}
    lines = (_ops.__doc__ or "").splitlines()
    rules = [i for i, line in enumerate(lines) if line.startswith("=====")]
    for line in lines[rules[1] + 1 : rules[2]]:  # the body of the one table
        if line.startswith("``"):
            name = line.split("``")[1].split("(")[0]
            rows[name] = re.split(r"\s{2,}", line.split("``", 2)[2].strip())
    assert set(rows) == set(NAMES), set(rows) ^ set(NAMES)
    for op in OPS:
        cpu, cuda = rows[op.name]
        assert cpu.startswith("(reference") == (op.cpu is None), (op.name, cpu)
        assert cuda.startswith("(reference") == (op.cuda is None), (op.name, cuda)


#: Shared rules of ``_reference`` the public modules may use (they are no op's kernel).
RULES = {"hinge", "last_valid_step", "step_offsets"}


def test_callers_go_through_the_ops() -> None:
    """No public module calls an op's reference (or any kernel) around the op."""
    package = ROOT / "src" / "pgs_supervision"
    for path in package.glob("*.py"):
        if path.name.startswith("_") and path.name != "__init__.py":
            continue
        used = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module in ("_reference", "_cpu"):
                used |= {a.name for a in node.names}
            if isinstance(node, ast.ImportFrom) and node.module == "_triton":
                used.add("_triton")
            value = getattr(node, "value", None)
            if isinstance(node, ast.Attribute) and isinstance(value, ast.Name):
                used |= {node.attr} if value.id in ("_reference", "_cpu", "_triton") else set()
        assert used <= RULES, (path.name, used - RULES)


# --------------------------------------------------------------------------- opcheck


def _with_grad(name: str, args: list[Any]) -> list[Any]:
    want = GRAD_ARGS.get(name, ())
    return [x.requires_grad_() if i in want else x for i, x in enumerate(args)]


def _without_optional(name: str, args: list[Any]) -> list[Any]:
    schema = overload(name)._schema.arguments
    return [None if "Optional" in str(a.type) else x for a, x in zip(schema, args, strict=True)]


OPTIONAL = [op.name for op in OPS if "Tensor?" in op.schema]


@pytest.mark.slow
@pytest.mark.parametrize(
    ("name", "masks"),
    [(n, "given") for n in NAMES] + [(n, "none") for n in OPTIONAL],
)
def test_opcheck(name: str, masks: str) -> None:
    """Schema, autograd registration, fake kernel, AOT dispatch with dynamic shapes."""
    args = example(name)
    if masks == "none":
        args = _without_optional(name, args)
    torch.library.opcheck(overload(name), tuple(_with_grad(name, args)))


@pytest.mark.parametrize("name", NAMES)
def test_opcheck_of_the_reference(name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """The reference path under ``SchemaCheckMode`` (a dispatch mode) and autograd."""
    monkeypatch.setenv("PGS_KERNELS", "reference")
    args = tuple(_with_grad(name, example(name, torch.float64)))
    torch.library.opcheck(
        overload(name), args, test_utils=("test_schema", "test_autograd_registration")
    )


def test_gradients_under_a_dispatch_mode() -> None:
    """The reference gradient ops differentiate inside a kernel, also under a dispatch mode."""
    from torch.utils.flop_counter import FlopCounterMode

    a, b = example("box_separation", torch.float64)
    p, q = example("poly_separation", torch.float64)
    leaves = [x.clone().requires_grad_() for x in (a, b, p, q)]
    with FlopCounterMode(display=False):
        total = overload("box_separation")(*leaves[:2]).sum()
        total = total + overload("poly_separation")(*leaves[2:]).sum()
        total.backward()
    assert all(x.grad is not None and torch.isfinite(x.grad).all() for x in leaves)


# --------------------------------------------------------------------------- vmap


@pytest.fixture
def no_vmap_fallback() -> Any:
    """Without a registered rule, vmap fails (instead of looping over the op, silently)."""
    before = torch._C._functorch._is_vmap_fallback_enabled()
    torch._C._functorch._set_vmap_fallback_enabled(False)
    yield
    torch._C._functorch._set_vmap_fallback_enabled(before)


@pytest.mark.usefixtures("no_vmap_fallback")
@pytest.mark.parametrize("name", NAMES)
def test_vmap_equals_a_loop(name: str) -> None:
    """The vmap rule against the op on each slice; the last tensor argument unbatched."""
    first, second = example(name, seed=0), example(name, seed=1)
    tensors = [i for i, x in enumerate(first) if isinstance(x, Tensor)]
    shared = tensors[-1]
    batched = [
        torch.stack([x, y]) if i in tensors and i != shared else x
        for i, (x, y) in enumerate(zip(first, second, strict=True))
    ]
    in_dims = tuple(0 if i in tensors and i != shared else None for i in range(len(first)))
    out = torch.vmap(overload(name), in_dims=in_dims)(*batched)
    for k in range(2):
        args = [x[k] if d == 0 else x for x, d in zip(batched, in_dims, strict=True)]
        want = overload(name)(*args)
        got = [o[k] for o in out] if isinstance(out, (tuple, list)) else out[k]
        AGREEMENT[name](got, want, args)


# --------------------------------------------------------------------------- agreement


def _strided(x: Any) -> Any:
    """The same values through a view with every stride doubled (non-contiguous)."""
    return torch.stack([x, x], -1)[..., 0] if isinstance(x, Tensor) and x.dim() else x


def _expanded(x: Any) -> Any:
    """The first slice of dim 0 repeated through a stride-0 view."""
    if isinstance(x, Tensor) and x.dim() and x.shape[0] > 1:
        return x[:1].expand_as(x)
    return x


def _nonfinite(x: Any) -> Any:
    """NaN in the first element and +inf in the last of every floating-point tensor."""
    if not (isinstance(x, Tensor) and x.is_floating_point() and x.numel() > 1):
        return x
    x = x.clone()
    x.view(-1)[0] = math.nan
    x.view(-1)[-1] = math.inf
    return x


LAYOUTS = {
    "contiguous": lambda name, args: args,
    "strided": lambda name, args: [_strided(x) for x in args],
    "expanded": lambda name, args: [_expanded(x) for x in args],
    "no-masks": lambda name, args: _without_optional(name, args),
    "nonfinite": lambda name, args: [_nonfinite(x) for x in args],
}
DTYPES = {"float32": torch.float32, "float64": torch.float64}


def _interpreted_triton() -> ModuleType | None:
    """``pgs_supervision._triton`` run by Triton's interpreter on CPU tensors, or ``None``."""
    if torch.cuda.is_available():
        return None
    os.environ.setdefault("TRITON_INTERPRET", "1")
    try:
        from pgs_supervision import _triton
    except ImportError:
        return None
    if not _triton._compiled(_triton._box_pairs_kernel):
        return _triton
    if os.environ.get("TRITON_INTERPRET") != "1":
        return None
    spec = importlib.util.spec_from_file_location("_pgs_triton_interpreted_ops", _triton.__file__)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return None if module._compiled(module._box_pairs_kernel) else module


@pytest.fixture(scope="module")
def triton_module() -> ModuleType:
    module = _interpreted_triton()
    if module is None:
        pytest.skip("Triton's interpreter is not available here")
    saved = module.BLOCK_PAIRS, module.BLOCK_LANES
    module.BLOCK_PAIRS, module.BLOCK_LANES = 64, 8  # several programs and tails
    yield module
    module.BLOCK_PAIRS, module.BLOCK_LANES = saved


def _cases() -> list[Any]:
    cases = []
    for op in OPS:
        backends = ["cpu"] + (["triton"] if op.cuda is not None else [])
        for backend in backends:
            for dtype in DTYPES:
                for layout in LAYOUTS:
                    if layout == "no-masks" and op.name not in OPTIONAL:
                        continue
                    key = (op.name, backend, dtype, layout)
                    marks = []
                    if key in KNOWN_NAN_DIFFERENCES:
                        reason = KNOWN_NAN_DIFFERENCES[key]
                        marks.append(pytest.mark.xfail(strict=True, reason=reason))
                    cases.append(pytest.param(*key, id="-".join(key), marks=marks))
    return cases


@pytest.mark.parametrize(("name", "backend", "dtype", "layout"), _cases())
def test_kernel_agrees_with_the_reference(
    name: str, backend: str, dtype: str, layout: str, request: pytest.FixtureRequest,
    monkeypatch: pytest.MonkeyPatch,
) -> None:  # fmt: skip
    """Each device's registered path (check, kernel, fallback) gives the reference's answer."""
    op = _ops.OP[name]
    args = LAYOUTS[layout](name, example(name, DTYPES[dtype]))
    if backend == "triton":
        monkeypatch.setattr(_ops._Triton, "module", request.getfixturevalue("triton_module"))
        monkeypatch.setattr(_ops._Triton, "tried", True)
        fast = _ops._kernel(op, op.cuda)(*args)
    else:
        if dtype == "float32" and not _cpu.available():
            pytest.skip("no C kernels installed")
        fast = overload(name)(*args)
    monkeypatch.setenv("PGS_KERNELS", "reference")
    ref = overload(name)(*args)
    AGREEMENT[name](fast, ref, args)


# --------------------------------------------------------------------------- gradients

DIFFERENTIABLE = sorted(GRAD_ARGS)


def _weighted_sum(out: Tensor) -> Tensor:
    weight = torch.linspace(0.5, 1.5, out.numel(), dtype=out.dtype).view(out.shape)
    return (out * weight).sum()


@pytest.mark.parametrize("name", DIFFERENTIABLE)
def test_gradcheck_float64(name: str) -> None:
    """The registered autograd formula against finite differences."""
    args = example(name, torch.float64)
    want = GRAD_ARGS[name]

    def fn(*leaves: Tensor) -> Tensor:
        full = list(args)
        for i, leaf in zip(want, leaves, strict=True):
            full[i] = leaf
        out: Tensor = overload(name)(*full)
        return out

    leaves = [args[i].clone().requires_grad_() for i in want]
    assert torch.autograd.gradcheck(fn, leaves, eps=1e-6, atol=1e-5)


@pytest.mark.parametrize("name", DIFFERENTIABLE)
@pytest.mark.parametrize("layout", ["contiguous", "expanded"])
def test_gradient_agrees_with_autograd_of_the_formula(name: str, layout: str) -> None:
    """float32 (the C kernels): the op's gradients equal autograd of its formula's.

    Also under ``torch.func.grad``, where the entry differentiates the formula itself.
    """
    op = _ops.OP[name]
    args = LAYOUTS[layout](name, example(name))
    want = GRAD_ARGS[name]
    grads = []
    for fn in (overload(name), op.differentiable):
        assert fn is not None
        leaves = [args[i].detach().requires_grad_() for i in want]  # views stay views
        full = list(args)
        for i, leaf in zip(want, leaves, strict=True):
            full[i] = leaf
        grads.append(torch.autograd.grad(_weighted_sum(fn(*full)), leaves))

    def value(*leaves: Tensor) -> Tensor:
        full = list(args)
        for i, leaf in zip(want, leaves, strict=True):
            full[i] = leaf
        return _weighted_sum(op(*full))

    under_func = torch.func.grad(value, argnums=tuple(range(len(want))))(*(args[i] for i in want))
    for fast, ref, func in zip(*grads, under_func, strict=True):
        torch.testing.assert_close(fast, ref, atol=2e-4, rtol=1e-4)
        torch.testing.assert_close(func, ref, atol=2e-4, rtol=1e-4)
