"""The API reference builds from the docstrings (pdoc) and names every public symbol."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

import pgs_supervision

pytest.importorskip("pdoc")

MODULES = [
    "pgs_supervision",
    *(f"pgs_supervision.{m}" for m in ("targets", "sat", "losses", "adapters", "viz")),
]


def test_api_reference_builds(tmp_path: Path) -> None:
    subprocess.run(
        [sys.executable, "-m", "pdoc", *MODULES, "--docformat", "google", "-o", str(tmp_path)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    index = (tmp_path / "pgs_supervision.html").read_text()
    for name in pgs_supervision.__all__:
        if name != "__version__":
            assert name in index, name
    for module in MODULES[1:]:
        assert (tmp_path / "pgs_supervision" / f"{module.split('.')[-1]}.html").exists()
