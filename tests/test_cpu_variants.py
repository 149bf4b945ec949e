"""The CPU variants of the C kernels: which one a build holds, and the build switch.

``PGS_CPU_VARIANT`` (read by ``setup.py`` at install time) builds the x86-64 variants
into one library (``all``, the default: ``target_clones``, one picked per CPU at load) or
one of them alone (``baseline``, ``x86-64-v3``, ``x86-64-v4``), so that one machine can
time each natively. Where the variable is set while the tests run, the installed library
must be the variant it names.
"""

from __future__ import annotations

import os
import platform
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from pgs_supervision import _cpu

ROOT = Path(__file__).resolve().parents[1]
X86_LINUX = platform.machine() == "x86_64" and sys.platform.startswith("linux")
#: CPU flags (as /proc/cpuinfo spells them) each x86-64 level needs beyond the one below.
LEVEL_FLAGS = {
    "x86-64-v3": {"avx", "avx2", "bmi1", "bmi2", "f16c", "fma", "abm", "movbe", "xsave"},
    "x86-64-v4": {"avx512f", "avx512bw", "avx512cd", "avx512dq", "avx512vl"},
}


def _library() -> object:
    lib = _cpu.library() if _cpu.available() else None
    if lib is None:
        pytest.skip("the C kernels are not installed")
    return lib


def _cpu_flags() -> set[str]:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("flags"):
            return set(line.split(":", 1)[1].split())
    return set()


def _best_level(flags: set[str]) -> str:
    if not LEVEL_FLAGS["x86-64-v3"] <= flags:
        return "baseline"
    return "x86-64-v4" if LEVEL_FLAGS["x86-64-v4"] <= flags else "x86-64-v3"


def _variant() -> str:
    name: bytes = _library().pgs_cpu_variant()  # type: ignore[attr-defined]
    return name.decode()


@pytest.mark.skipif(not X86_LINUX, reason="the variants are x86-64 Linux builds")
def test_the_variant_that_runs_is_one_this_cpu_has() -> None:
    variant = _variant()
    assert variant in ("baseline", "x86-64-v3", "x86-64-v4")
    flags = _cpu_flags()
    levels = ["baseline", "x86-64-v3", "x86-64-v4"]
    assert levels.index(variant) <= levels.index(_best_level(flags)), (variant, sorted(flags))
    if _library().pgs_cpu_dispatch():  # type: ignore[attr-defined]
        # target_clones: the resolver's pick, the best level of this CPU.
        assert variant == _best_level(flags)


@pytest.mark.skipif(
    os.environ.get("PGS_CPU_VARIANT", "all") in ("", "all"),
    reason="PGS_CPU_VARIANT names no single variant in this environment",
)
def test_a_single_variant_build_is_the_variant_asked_for() -> None:
    assert _library().pgs_cpu_dispatch() == 0  # type: ignore[attr-defined]
    assert _variant() == os.environ["PGS_CPU_VARIANT"]


@pytest.mark.skipif(not X86_LINUX, reason="the variants are x86-64 Linux builds")
@pytest.mark.skipif(shutil.which("nm") is None, reason="needs nm (binutils)")
def test_the_library_holds_the_clones_of_its_build() -> None:
    """``all``: each kernel three times (one per level); a single variant: once."""
    lib = _library()
    path = _cpu._find()
    assert path is not None
    out = subprocess.run(["nm", str(path)], capture_output=True, text=True, check=True).stdout
    names = {line.split()[-1] for line in out.splitlines() if " t " in line or " T " in line}
    clones = {"box_pairs_range.arch_x86_64_v4", "box_pairs_range.arch_x86_64_v3"}
    clones |= {"box_pairs_range.default"}
    if lib.pgs_cpu_dispatch():  # type: ignore[attr-defined]
        assert clones <= names, sorted(n for n in names if n.startswith("box_pairs"))
    else:
        assert "box_pairs_range" in names and not clones & names


@pytest.mark.skipif(not (ROOT / "setup.py").is_file(), reason="needs the source tree")
def test_an_unknown_variant_stops_the_build() -> None:
    env = {**os.environ, "PGS_CPU_VARIANT": "x86-64-v9"}
    res = subprocess.run(
        [sys.executable, "setup.py", "--name"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    assert res.returncode != 0
    assert "PGS_CPU_VARIANT must be one of" in res.stderr


@pytest.mark.slow
@pytest.mark.skipif(not X86_LINUX, reason="the variants are x86-64 Linux builds")
@pytest.mark.skipif(not (ROOT / "setup.py").is_file(), reason="needs the source tree")
@pytest.mark.skipif(
    not LEVEL_FLAGS["x86-64-v3"] <= _cpu_flags() if X86_LINUX else True,
    reason="needs an AVX2 CPU to load the x86-64-v3 build",
)
def test_a_rebuild_with_another_variant_replaces_the_library(tmp_path: Path) -> None:
    """Two builds into the same build folders: the second variant is the one built."""
    import ctypes

    lib_dir, temp_dir = tmp_path / "lib", tmp_path / "temp"
    dirs = ["--build-lib", str(lib_dir), "--build-temp", str(temp_dir)]
    for variant in ("baseline", "x86-64-v3"):
        res = subprocess.run(
            [sys.executable, "setup.py", "-q", "build_ext", *dirs],
            cwd=ROOT,
            env={**os.environ, "PGS_CPU_VARIANT": variant, "PGS_REQUIRE_KERNELS": "1"},
            capture_output=True,
            text=True,
            check=False,
        )
        assert res.returncode == 0, res.stderr[-2000:]
        (built,) = lib_dir.glob("pgs_supervision/_cpu_kernels*.so")
        copy = tmp_path / f"{variant}.so"  # a fresh path: dlopen would reuse a loaded one
        shutil.copyfile(built, copy)
        lib = ctypes.CDLL(str(copy))
        lib.pgs_cpu_variant.restype = ctypes.c_char_p
        assert lib.pgs_cpu_variant().decode() == variant
