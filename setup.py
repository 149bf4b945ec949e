"""Build of the CPU kernels (``src/pgs_supervision/_cpu_kernels.c``) at install time.

Everything else about the package is in ``pyproject.toml``. The kernels are plain C (no
Python or torch headers), loaded by ``pgs_supervision._cpu`` with ctypes, so one build
serves every torch version. The extension is optional: without a working C compiler the
package installs anyway and runs its eager reference (with one warning at first use).

``PGS_CPU_VARIANT`` (read here, at install time) picks the x86-64 code the kernels are
built for: ``all`` (the default) compiles every kernel for x86-64-v4 (AVX-512),
x86-64-v3 (AVX2 + FMA) and baseline x86-64 and picks one when the library is loaded
(``target_clones``); ``baseline``, ``x86-64-v3`` or ``x86-64-v4`` compiles that one alone,
so one machine can time each variant natively (a build for a level the CPU lacks stops
with SIGILL).
"""

from __future__ import annotations

import os
import platform
import sys

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

#: No -ffast-math: the NaN tests of the kernels must survive; they vectorise without it. No
#: multiply-add contraction either: every product rounds as in the eager reference, so NaN
#: lands where the reference's does (a fused ``ca * sb - sa * cb`` is not 0 for equal
#: headings, and an infinite width times it was finite), and every CPU variant gives the
#: same bits. It costs ~10 % more instructions in the box kernels (callgrind, AVX2).
_FLAGS = ["-O3", "-std=gnu11", "-ffp-contract=off", "-fno-math-errno", "-Wno-psabi"]
#: Dropped, in order, by the retries when the compiler rejects them.
_OPTIONAL = ["-fopenmp-simd"]
#: PGS_CPU_VARIANT: the flags of each single-variant build (PGS_CPU_VARIANT in the C source
#: is the x86-64 level, 0 for all levels in one library).
_VARIANTS = {
    "all": ["-DPGS_CPU_VARIANT=0"],
    "baseline": ["-march=x86-64", "-mtune=generic", "-DPGS_CPU_VARIANT=1"],
    "x86-64-v3": ["-march=x86-64-v3", "-mtune=generic", "-DPGS_CPU_VARIANT=3"],
    "x86-64-v4": ["-march=x86-64-v4", "-mtune=generic", "-DPGS_CPU_VARIANT=4"],
}


def _variant_flags() -> list[str]:
    """The compiler flags of ``PGS_CPU_VARIANT`` (default ``all``); exits on a bad value."""
    variant = os.environ.get("PGS_CPU_VARIANT", "all") or "all"
    if variant not in _VARIANTS:
        choices = ", ".join(_VARIANTS)
        sys.exit(f"pgs_supervision: PGS_CPU_VARIANT must be one of {choices}; got {variant!r}")
    if variant != "all" and platform.machine().lower() not in ("x86_64", "amd64"):
        sys.exit(f"pgs_supervision: PGS_CPU_VARIANT={variant} needs an x86-64 machine")
    return _VARIANTS[variant]


class BuildKernels(build_ext):
    """``build_ext`` that retries without optional flags and never fails the install.

    It always compiles: setuptools would keep a library already in ``build/`` that is
    newer than the source, whatever ``PGS_CPU_VARIANT`` it was built for (a reinstall
    with another variant silently kept the first one).
    """

    def finalize_options(self) -> None:
        """Set ``force``: the flags, not only the source's time stamp, decide the build."""
        super().finalize_options()
        self.force = True

    def build_extension(self, ext: Extension) -> None:
        """Build ``ext``; warn instead of failing (unless ``PGS_REQUIRE_KERNELS=1``)."""
        if self.compiler.compiler_type == "msvc":
            self.warn("pgs_supervision: no CPU kernels on MSVC; the eager reference will run")
            return
        base = list(ext.extra_compile_args)
        for extra in (_OPTIONAL, []):
            ext.extra_compile_args = base + extra
            try:
                super().build_extension(ext)
                return
            except Exception as err:  # any compiler failure: retry, then install without
                self.warn(f"pgs_supervision: the CPU kernels failed to build with {extra}: {err}")
        if os.environ.get("PGS_REQUIRE_KERNELS") == "1":
            sys.exit("pgs_supervision: PGS_REQUIRE_KERNELS=1 and the CPU kernels did not build")
        self.warn("pgs_supervision: installing without CPU kernels; the eager reference will run")


setup(
    ext_modules=[
        Extension(
            "pgs_supervision._cpu_kernels",
            sources=["src/pgs_supervision/_cpu_kernels.c"],
            extra_compile_args=_FLAGS + _variant_flags(),
            extra_link_args=["-pthread", "-lm"],
        )
    ],
    cmdclass={"build_ext": BuildKernels},
)
