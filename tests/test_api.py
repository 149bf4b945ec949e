"""The public API: exports, docstrings, the README quickstart and the examples run."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

import pgs_supervision

ROOT = Path(__file__).resolve().parents[1]


def isort_order(names: list[str]) -> list[str]:
    """The order ruff's RUF022 keeps: CONSTANTS, then Classes, then functions (each sorted)."""
    return sorted(names, key=lambda n: (0 if n.isupper() else 1 if n[0].isupper() else 2, n))


def test_all_is_sorted_unique_and_importable() -> None:
    names = pgs_supervision.__all__
    assert names == isort_order(names)
    assert len(set(names)) == len(names)
    for name in names:
        obj = getattr(pgs_supervision, name)
        if callable(obj):
            assert obj.__doc__, f"{name} has no docstring"


def test_version() -> None:
    assert pgs_supervision.__version__ == "0.1.0"


@pytest.mark.parametrize(
    "module", ["targets", "losses", "sat", "inputs", "adapters", "diagnostics", "viz"]
)
def test_submodule_all_is_sorted(module: str) -> None:
    mod = __import__(f"pgs_supervision.{module}", fromlist=["__all__"])
    assert mod.__all__ == isort_order(mod.__all__)
    for name in mod.__all__:
        assert getattr(mod, name) is getattr(pgs_supervision, name, getattr(mod, name))


def test_readme_quickstart_runs() -> None:
    text = (ROOT / "README.md").read_text()
    block = re.findall(r"```python\n(.*?)```", text, re.S)[0]
    scope: dict[str, object] = {}
    exec(compile(block, "README.md", "exec"), scope)
    assert scope["label"].tolist() == [1]  # type: ignore[attr-defined]


def test_readme_module_quickstart_runs() -> None:
    """The Module-form example runs as written: every name it uses is defined in it."""
    text = (ROOT / "README.md").read_text()
    block = re.findall(r"```python\n(.*?)```", text, re.S)[1]
    assert "PGSLoss(" in block and "LaneClassCounter()" in block
    scope: dict[str, object] = {}
    exec(compile(block, "README.md", "exec"), scope)
    out = scope["out"]
    assert out.target_lane.tolist() == [2, 0, 0, 1]  # type: ignore[attr-defined]
    assert out.total.isfinite() and out.total > 0  # type: ignore[attr-defined]


def test_quickstart_example_runs() -> None:
    out = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "quickstart.py")],
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
    )
    assert "target lane: LEFT" in out.stdout


def test_docstring_examples() -> None:
    import doctest

    for module in ("targets", "losses"):
        mod = __import__(f"pgs_supervision.{module}", fromlist=["x"])
        result = doctest.testmod(mod, optionflags=doctest.ELLIPSIS)
        assert result.failed == 0, module
        assert result.attempted > 0, module


def _code_lines(node: ast.FunctionDef | ast.AsyncFunctionDef, lines: list[str]) -> int:
    """Non-blank, non-comment lines of a function, its docstring excluded."""
    first = node.body[0]
    doc: set[int] = set()
    if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
        doc = set(range(first.lineno, (first.end_lineno or first.lineno) + 1))
    end = node.end_lineno or node.lineno
    return sum(
        1
        for i in range(node.lineno, end + 1)
        if i not in doc and lines[i - 1].strip() and not lines[i - 1].strip().startswith("#")
    )


@pytest.mark.parametrize(
    "module",
    ["losses", "targets", "adapters", "viz", "_validation", "inputs", "diagnostics", "__init__"],
)
def test_functions_fit_in_80_lines(module: str) -> None:
    path = ROOT / "src" / "pgs_supervision" / f"{module}.py"
    text = path.read_text()
    lines = text.splitlines()
    long = {
        node.name: n
        for node in ast.walk(ast.parse(text))
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
        and (n := _code_lines(node, lines)) > 80
    }
    assert not long, long


def test_license_changelog_and_citation() -> None:
    license_text = (ROOT / "LICENSE").read_text()
    assert "Apache License" in license_text and "Version 2.0, January 2004" in license_text
    assert "TERMS AND CONDITIONS" in license_text
    assert "## [Unreleased]" in (ROOT / "CHANGELOG.md").read_text()
    cff = (ROOT / "CITATION.cff").read_text()
    assert cff.startswith("cff-version: 1.2.0")
    assert "Prioritizing Perception-Guided Self-Supervision" in cff
    assert "Apache-2.0" in cff
    assert re.findall(r"family-names: (\w+)", cff) == ["Huang", "Qu", "Jiang", "Liu", "Zhang"]
