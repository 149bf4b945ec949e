"""Build of the CPU kernels (``src/pgs_supervision/_cpu_kernels.c``) at install time.

Everything else about the package is in ``pyproject.toml``. The kernels are plain C (no
Python or torch headers), loaded by ``pgs_supervision._cpu`` with ctypes, so one build
serves every torch version. The extension is optional: without a working C compiler the
package installs anyway and runs its eager reference (with one warning at first use).
"""

from __future__ import annotations

import os
import sys

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

#: No -ffast-math: the NaN tests of the kernels must survive; they vectorise without it.
_FLAGS = ["-O3", "-std=gnu11", "-ffp-contract=fast", "-fno-math-errno", "-Wno-psabi"]
#: Dropped, in order, by the retries when the compiler rejects them.
_OPTIONAL = ["-fopenmp-simd"]


class BuildKernels(build_ext):
    """``build_ext`` that retries without optional flags and never fails the install."""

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
            extra_compile_args=_FLAGS,
            extra_link_args=["-pthread", "-lm"],
        )
    ],
    cmdclass={"build_ext": BuildKernels},
)
