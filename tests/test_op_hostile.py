"""A hostile suite against the raw ops: every op x every tensor argument x every way to be wrong.

Generated from the op table (``pgs_supervision._ops.OPS``) and its examples
(``op_examples.py``): wrong rank, wrong last dim, a size that disagrees with another
argument's, wrong dtypes, another device, and the legal but unusual layouts (strided,
expanded, misaligned, zero-size). Each call must raise a clean ValueError/TypeError that
names an argument, or give the reference's answer; never crash or read past a buffer.

The calls run in a worker subprocess, so a segfault fails its case instead of killing
pytest: the worker reports each case before running it, and where it dies the case is
marked crashed and a new worker goes on from the next one.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import torch
from torch import Tensor

from pgs_supervision import _ops

from .op_examples import AGREEMENT, EXAMPLES

ROOT = Path(__file__).resolve().parents[1]
RAISE, AGREE, EITHER = "raise", "agree", "either"


# --------------------------------------------------------------------------- the cases


def _grow(x: Tensor, dim: int) -> Tensor:
    return torch.cat([x, x.narrow(dim, 0, 1) if x.shape[dim] else x.new_zeros(1)], dim)


def _resized(x: Tensor, dim: int, delta: int) -> Tensor:
    if delta > 0 or x.shape[dim] <= 1:
        return _grow(x, dim) if x.shape[dim] else torch.cat([x, x.new_zeros(
            (*x.shape[:dim], 1, *x.shape[dim + 1 :]))], dim)  # fmt: skip
    return x.narrow(dim, 0, x.shape[dim] - 1)


def _misaligned(x: Tensor) -> Tensor:
    """The same values in a buffer that starts one element past an allocation's start."""
    flat = torch.empty(x.numel() + 1, dtype=x.dtype)[1:]
    return flat.view(x.shape).copy_(x)


def _rules(name: str) -> tuple[Any, ...]:
    return _ops._RULES[name]


def _symbols(rules: tuple[Any, ...], args: list[Any], skip: int) -> set[str]:
    """The symbols of the tensor arguments other than ``skip`` that are given."""
    return {
        d
        for i, (r, x) in enumerate(zip(rules, args, strict=True))
        if r is not None and x is not None and i != skip
        for d in r.dims
        if isinstance(d, str)
    }


def _broadcasts(rules: tuple[Any, ...], args: list[Any]) -> bool:
    heads = [
        x.shape[: x.dim() - len(r.dims)]
        for r, x in zip(rules, args, strict=True)
        if r is not None and x is not None and r.leading
    ]
    try:
        torch.broadcast_shapes(*heads)
    except RuntimeError:
        return False
    return True


def _variants(name: str) -> dict[str, tuple[list[Any], str]]:
    """``{case: (args, expectation)}`` for one op."""
    rules = _rules(name)
    base = EXAMPLES[name](torch.float32, 0)
    floats = [i for i, r in enumerate(rules) if r is not None and not r.mask]
    out: dict[str, tuple[list[Any], str]] = {}

    def put(case: str, i: int, x: Any, expect: str) -> None:
        args = list(base)
        args[i] = x
        out[f"{rules[i].name}/{case}"] = (args, expect)

    for i, rule in enumerate(rules):
        x = base[i]
        if rule is None or x is None:
            continue
        fixed = len(rule.dims)
        first = x.dim() - fixed  # the first fixed dim
        # rank: one dim more (legal where leading dims broadcast) or one less
        put("rank+1", i, x.unsqueeze(0), AGREE if rule.leading and rule.dims else RAISE)
        if fixed:
            put("rank-1", i, x[..., 0], RAISE if rule.dims[-1] != 1 else EITHER)
        # sizes: each fixed dim one larger and one smaller
        shared = _symbols(rules, base, i)
        for k, want in enumerate(rule.dims):
            for delta, tag in ((1, "+1"), (-1, "-1")):
                expect = RAISE if isinstance(want, int) or want in shared else AGREE
                put(f"dim{k}({want}){tag}", i, _resized(x, first + k, delta), expect)
        if rule.leading and first:  # a leading dim one larger: broadcasts or not
            args = list(base)
            args[i] = _resized(x, 0, 1)
            expect = AGREE if _broadcasts(rules, args) else RAISE
            put("lead0+1", i, args[i], expect)
        # dtypes
        if rule.mask:
            put("uint8", i, x.to(torch.uint8), RAISE)
            put("float32", i, x.to(torch.float32), RAISE)
        else:
            put("int64", i, x.to(torch.int64), RAISE)
            put("bool", i, x > 0, RAISE)
            put("float64", i, x.double(), RAISE if len(floats) > 1 else AGREE)
        put("meta", i, x.to("meta"), RAISE)
        # legal layouts: the reference's answer
        put("strided", i, torch.stack([x, x], -1)[..., 0], AGREE)
        if x.dim() and x.shape[0] > 1:
            put("expanded", i, x[:1].expand_as(x), AGREE)
        put("misaligned", i, _misaligned(x), AGREE)
    # zero-size: one symbol 0 in every argument that has it
    symbols = _symbols(rules, base, -1)
    for sym in sorted(symbols):
        args = list(base)
        for i, rule in enumerate(rules):
            if rule is None or args[i] is None:
                continue
            first = args[i].dim() - len(rule.dims)
            for k, d in enumerate(rule.dims):
                if d == sym:
                    args[i] = args[i].narrow(first + k, 0, 0)
        out[f"{sym}=0"] = (args, EITHER)
    if any(r is not None and r.leading for r in rules):  # an empty leading dim
        args = [
            x.narrow(0, 0, 0) if r is not None and r.leading and x.dim() > len(r.dims)
            and x.shape[0] > 1 else x
            for r, x in zip(rules, base, strict=True)
        ]  # fmt: skip
        out["lead0=0"] = (args, EITHER)
    return out


#: The calls of the issue that crashed or read past their buffers before the checks.
REGRESSIONS: dict[str, tuple[str, Any]] = {
    "top1_modes/issue-segfault": (
        "top1_modes",
        lambda: [torch.randn(2, 20000, 6, 6, 2), torch.randn(2, 20000, 1)],
    ),
    "box_separation/issue-overread": (
        "box_separation",
        lambda: [torch.randn(4000, 1), torch.randn(4000, 5)],
    ),
}


def _all_cases() -> dict[str, tuple[str, list[Any], str]]:
    cases = {}
    for op in _ops.OPS:
        for case, (args, expect) in _variants(op.name).items():
            cases[f"{op.name}:{case}"] = (op.name, args, expect)
    for case, (name, make) in REGRESSIONS.items():
        cases[f"regression:{case}"] = (name, make(), RAISE)
    return cases


CASES = sorted(_all_cases())


# --------------------------------------------------------------------------- judging


def _judge(name: str, args: list[Any], expect: str) -> str:
    """``"ok"``, or what went wrong (the worker's verdict on one call)."""
    op = getattr(torch.ops.pgs_supervision, name).default
    names = [r.name for r in _rules(name) if r is not None]
    os.environ.pop("PGS_KERNELS", None)
    try:
        fast = op(*args)
    except (ValueError, TypeError) as err:
        if expect == AGREE:
            return f"raised {type(err).__name__}: {err}"
        if not any(f"`{n}`" in str(err) for n in names):
            return f"raised without naming an argument: {err}"
        return "ok"
    except Exception as err:
        return f"raised an unclean {type(err).__name__}: {err}"
    if expect == RAISE:
        return "did not raise"
    os.environ["PGS_KERNELS"] = "reference"
    try:
        ref = op(*args)
    except Exception as err:
        return f"the kernel returned where the reference raised {type(err).__name__}: {err}"
    finally:
        os.environ.pop("PGS_KERNELS", None)
    try:
        AGREEMENT[name](fast, ref, args)
    except AssertionError as err:
        return f"differs from the reference: {err}"
    return "ok"


def work(ids_path: str) -> None:
    """The worker: run the cases of ``ids_path`` in order, reporting each before it runs."""
    cases = _all_cases()
    for case in json.loads(Path(ids_path).read_text()):
        print("START", case, flush=True)
        verdict = _judge(*cases[case])
        print("RESULT", json.dumps([case, verdict]), flush=True)


@pytest.fixture(scope="module")
def verdicts(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    """Every case's verdict, from workers that survive crashes (a crash fails its case)."""
    todo, found = list(CASES), {}
    ids = tmp_path_factory.mktemp("hostile") / "ids.json"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), *sys.path])}
    code = f"from tests.test_op_hostile import work; work({str(ids)!r})"
    while todo:
        ids.write_text(json.dumps(todo))
        res = subprocess.run(
            [sys.executable, "-X", "faulthandler", "-c", code],
            capture_output=True, text=True, timeout=600, env=env, cwd=ROOT,
        )  # fmt: skip
        started = None
        for line in res.stdout.splitlines():
            if line.startswith("START "):
                started = line[6:]
            elif line.startswith("RESULT "):
                case, verdict = json.loads(line[7:])
                found[case] = verdict
                started = None
        if res.returncode == 0:
            break
        if started is None:  # died outside a case
            raise AssertionError(f"the worker failed: {res.stderr[-3000:]}")
        found[started] = f"crashed (exit {res.returncode}): {res.stderr[-1500:]}"
        todo = todo[todo.index(started) + 1 :]
    return found


@pytest.mark.parametrize("case", CASES)
def test_raw_op_is_safe(case: str, verdicts: dict[str, str]) -> None:
    assert verdicts.get(case) == "ok", verdicts.get(case, "not run")


def test_every_op_is_attacked() -> None:
    attacked = {case.split(":")[0] for case in CASES}
    assert attacked >= {op.name for op in _ops.OPS}
    assert len(CASES) > 20 * len(_ops.OPS)
