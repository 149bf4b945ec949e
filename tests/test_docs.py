"""The API reference builds from the docstrings (pdoc) and names every public symbol."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

import pgs_supervision

pytest.importorskip("pdoc")

ROOT = Path(__file__).resolve().parents[1]
MODULES = [
    "pgs_supervision",
    *(
        f"pgs_supervision.{m}"
        for m in ("targets", "sat", "losses", "inputs", "adapters", "diagnostics", "viz")
    ),
]


def test_api_reference_builds_without_warnings(tmp_path: Path) -> None:
    run = subprocess.run(
        [sys.executable, "-m", "pdoc", *MODULES, "--docformat", "google", "--math",
         "-o", str(tmp_path)],
        check=True,
        capture_output=True,
        text=True,
        timeout=300,
    )  # fmt: skip
    assert "Warn" not in run.stderr, run.stderr
    index = (tmp_path / "pgs_supervision.html").read_text()
    for name in pgs_supervision.__all__:
        if name != "__version__":
            assert name in index, name
    for module in MODULES[1:]:
        assert (tmp_path / "pgs_supervision" / f"{module.split('.')[-1]}.html").exists()
    losses = (tmp_path / "pgs_supervision" / "losses.html").read_text()
    assert "<table>" in losses  # the ablation table of pgs_loss renders
    assert "$$" in losses and "mathjax" in losses.lower()  # the equations render (MathJax)
    assert "<code>~" not in losses  # no Sphinx-only role prefix leaks into the text


def test_porting_frame_check_recipe_runs(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    text = (ROOT / "docs" / "porting.md").read_text()
    section = text.split("## 5. Frame check")[1]
    code = re.findall(r"```python\n(.*?)```", section, re.S)[0]
    expected = re.findall(r"```text\n(.*?)```", section, re.S)[0]
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True,
        check=True, timeout=120, env=env,
    )  # fmt: skip
    assert out.stdout == expected
    assert (tmp_path / "frame_check.png").stat().st_size > 10_000
    assert (ROOT / "docs" / "figures" / "frame_check.png").exists()
