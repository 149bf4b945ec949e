"""Argument checks shared by every public function (private).

All checks here read only static metadata (shapes, dtypes, devices), never tensor
values, so they cost nothing, cause no host-device synchronisation and trace cleanly
under ``torch.compile(fullgraph=True)``.

Messages follow one template so users learn it once::

    `centerlines` must have shape (B, L, P, 2), got (2, 5, 2)
    `ego_xy` must have shape (B, 2) = (4, 2), got (3, 2)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

__all__ = [
    "NUMBERS",
    "REDUCTIONS",
    "Dims",
    "broadcast_named",
    "broadcast_shapes",
    "check_bool",
    "check_choice",
    "check_floating",
    "check_index",
    "check_int",
    "check_number",
    "check_reduction",
    "check_same_device",
    "check_tensor",
    "compute_dtype",
    "is_finite",
    "reduce_loss",
]

REDUCTIONS = ("none", "mean", "sum")


def _fmt(shape: Sequence[object]) -> str:
    items = [str(s) for s in shape]
    return "(" + ", ".join(items) + ("," if len(items) == 1 else "") + ")"


def broadcast_named(shapes: Sequence[tuple[str, tuple[Any, ...]]]) -> tuple[Any, ...]:
    """The broadcast of named leading shapes; ValueError naming two that do not broadcast."""
    if any(not isinstance(n, int) for _, s in shapes for n in s):  # symbolic (tracing)
        try:
            return tuple(torch.broadcast_shapes(*(s for _, s in shapes)))
        except RuntimeError:
            named = ", ".join(f"`{name}` {shape}" for name, shape in shapes)
            raise ValueError(f"leading dimensions of {named} do not broadcast") from None
    out: list[int] = []
    owner: list[tuple[str, tuple[Any, ...]]] = []  # the argument each size comes from
    for name, shape in shapes:
        for k, n in enumerate(reversed(shape)):
            if k == len(out):
                out.append(n)
                owner.append((name, shape))
            elif out[k] == 1 and n != 1:
                out[k], owner[k] = n, (name, shape)
            elif n not in (1, out[k]):
                raise ValueError(
                    f"leading dimensions of `{owner[k][0]}` {owner[k][1]} and `{name}` "
                    f"{shape} do not broadcast"
                )
    return tuple(reversed(out))


def broadcast_shapes(*shapes: Sequence[int]) -> torch.Size:
    """``torch.broadcast_shapes`` of concrete shapes in plain Python.

    torch's own goes through its symbolic-shape machinery (~10-20 us a call on CPU, twice
    per box test); :func:`broadcast_named` takes ~1 us. Under ``torch.compile``, with
    symbolic sizes and for shapes that do not broadcast it is ``torch.broadcast_shapes``,
    so results and errors are torch's.
    """
    if torch.compiler.is_compiling() or not all(type(n) is int for s in shapes for n in s):
        return torch.broadcast_shapes(*shapes)
    try:
        return torch.Size(broadcast_named([("", tuple(s)) for s in shapes]))
    except ValueError:
        return torch.broadcast_shapes(*shapes)  # raises torch's RuntimeError


class Dims:
    """Binds symbolic dimension names across the arguments of one call.

    ``dims.check("ego_xy", ego_xy, "B 2")`` checks the rank, the literal sizes and that
    every symbol (``B``) has the size it had in the arguments checked before. A leading
    ``...`` accepts any number of leading dimensions (used by broadcasting geometry).
    """

    def __init__(self) -> None:
        self.sizes: dict[str, int] = {}

    def check(self, name: str, x: object, spec: str, *, kind: str | None = None) -> Tensor:
        """Check ``x`` against ``spec`` and return it; raise naming ``name`` otherwise.

        ``kind`` adds a dtype check: ``"float"``, ``"bool"`` (a mask) or ``"index"``.
        """
        if not isinstance(x, Tensor):
            raise TypeError(f"`{name}` must be a torch.Tensor, got {type(x).__name__}")
        tokens = spec.split()
        shape = tuple(x.shape)
        leading = bool(tokens) and tokens[0] == "..."
        fixed = tokens[1:] if leading else tokens
        if (leading and len(shape) < len(fixed)) or (not leading and len(shape) != len(fixed)):
            raise ValueError(f"`{name}` must have shape {_fmt(tokens)}, got {_fmt(shape)}")
        actual = shape[len(shape) - len(fixed) :]
        bound: list[object] = []
        ok = True
        for token, size in zip(fixed, actual, strict=True):
            if token.isdigit():
                ok = ok and size == int(token)
                bound.append(int(token))
            elif token in self.sizes:
                ok = ok and size == self.sizes[token]
                bound.append(self.sizes[token])
            else:
                bound.append(token)
        if not ok:  # the messages are formatted only here, never on the passing path
            expected = _fmt(tokens)
            prefix = ["..."] if leading else []
            bound_fmt = _fmt(prefix + bound)
            sizes = "" if bound_fmt == expected else f" = {bound_fmt}"
            raise ValueError(f"`{name}` must have shape {expected}{sizes}, got {_fmt(shape)}")
        for token, size in zip(fixed, actual, strict=True):
            if not token.isdigit():
                self.sizes.setdefault(token, size)
        if kind is not None:
            _KIND_CHECKS[kind](name, x)
        return x

    def optional(
        self, name: str, x: Tensor | None, spec: str, *, kind: str | None = None
    ) -> Tensor | None:
        """:meth:`check` for an argument that may be ``None`` (returned as is)."""
        return None if x is None else self.check(name, x, spec, kind=kind)


def check_tensor(name: str, x: object) -> Tensor:
    """Raise TypeError unless ``x`` is a tensor (numpy arrays and tuples are not)."""
    if not isinstance(x, Tensor):
        raise TypeError(f"`{name}` must be a torch.Tensor, got {type(x).__name__}")
    return x


#: Python numbers, and the symbolic ones ``torch.compile(dynamic=True)`` traces them as.
NUMBERS = (int, float, torch.SymInt, torch.SymFloat)


def is_finite(value: float | torch.SymInt | torch.SymFloat) -> bool:
    """``math.isfinite`` by comparisons (NaN fails both), which ``torch.compile`` traces."""
    return -math.inf < value < math.inf


def check_number(name: str, value: object, *, positive: bool = False) -> float:
    """A finite non-negative (``positive``: > 0) Python number as float; bools are refused."""
    if isinstance(value, bool) or not isinstance(value, NUMBERS):
        raise TypeError(f"`{name}` must be a number, got {type(value).__name__}")
    bad = not is_finite(value) or value < 0 or (positive and value == 0)
    if bad:
        kind = "positive" if positive else "non-negative"
        raise ValueError(f"`{name}` must be a finite {kind} number, got {value!r}")
    return float(value)


def check_int(name: str, value: object, *, minimum: int = 1) -> int:
    """An int ``>= minimum``; bools (``horizon=True``) are refused."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"`{name}` must be an int, got {type(value).__name__}")
    if value < minimum:
        raise ValueError(f"`{name}` must be an int >= {minimum}, got {value}")
    return value


def check_choice(name: str, value: object, choices: Sequence[str]) -> str:
    """Raise ValueError unless ``value`` is one of ``choices``."""
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"`{name}` must be one of {tuple(choices)}, got {value!r}")
    return value


def check_floating(name: str, x: Tensor) -> None:
    """Raise TypeError unless ``x`` has a floating-point dtype."""
    if not x.is_floating_point():
        raise TypeError(f"`{name}` must be a floating-point tensor, got dtype {x.dtype}")


def check_bool(name: str, x: Tensor) -> None:
    """Raise TypeError unless ``x`` is a boolean mask."""
    if x.dtype != torch.bool:
        raise TypeError(f"`{name}` must be a bool tensor (True = valid), got dtype {x.dtype}")


def check_index(name: str, x: Tensor) -> None:
    """Raise TypeError unless ``x`` has an integer dtype."""
    if x.is_floating_point() or x.is_complex() or x.dtype == torch.bool:
        raise TypeError(f"`{name}` must be an integer tensor, got dtype {x.dtype}")


def check_same_device(ref_name: str, ref: Tensor, **others: Tensor | None) -> None:
    """Raise ValueError naming both devices when an argument is not on ``ref``'s device."""
    for name, x in others.items():
        if x is not None and x.device != ref.device:
            raise ValueError(
                f"`{name}` is on device {x.device} but `{ref_name}` is on device {ref.device}"
            )


_KIND_CHECKS = {"float": check_floating, "bool": check_bool, "index": check_index}


def compute_dtype(*tensors: Tensor | None) -> torch.dtype:
    """Return float64 if any floating input is float64, otherwise float32.

    Half-precision inputs are computed in float32: the geometry (distances of tens of
    metres, cross products) loses centimetres in float16 and metres in bfloat16.
    """
    for t in tensors:
        if t is not None and t.dtype == torch.float64:
            return torch.float64
    return torch.float32


def check_reduction(reduction: str) -> str:
    """Raise ValueError unless ``reduction`` is one of ``"none" | "mean" | "sum"``."""
    return check_choice("reduction", reduction, REDUCTIONS)


def reduce_loss(loss: Tensor, weight: Tensor, reduction: str) -> Tensor:
    """Reduce ``loss`` with the empty-safe weighted mean used by every loss here.

    Args:
        loss: per-element losses, already zero where ``weight`` is zero.
        weight: per-element weights of the mean (e.g. a validity mask as float), same
            shape as ``loss``.
        reduction: ``"none"`` returns ``loss``; ``"sum"`` its sum; ``"mean"`` the sum
            divided by the sum of ``weight``, and exactly ``0.0`` (with a gradient path)
            when the weights sum to zero.

    Returns:
        The reduced loss.
    """
    if reduction == "none":
        return loss
    total = loss.sum()
    if reduction == "sum":
        return total
    denom = weight.sum()
    return total / denom.clamp(min=torch.finfo(total.dtype).tiny)
