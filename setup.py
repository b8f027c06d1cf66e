"""The one compiled part of trajmem: an optional C kernel for the canonical re-score.

Everything else is in pyproject.toml. Without a C compiler (or when compiling fails) the install
goes on, says so, and trajmem uses its numpy path (the same results; a slower re-score at large
batches); ``trajmem --version`` and ``trajmem info`` report which one is active.
"""

import sys

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext


class build_ext_with_fallback(build_ext):
    """Build the kernel where a compiler can; otherwise one clear line instead of a failure."""

    def build_extension(self, ext):
        try:
            super().build_extension(ext)
        except Exception as exc:  # no compiler, a failed compile or link
            reason = " ".join(str(exc).split()) or type(exc).__name__
            print(
                f"trajmem: the optional re-score kernel {ext.name} was not compiled ({reason}); "
                "trajmem falls back to numpy, with the same results",
                file=sys.stderr,
            )


setup(
    cmdclass={"build_ext": build_ext_with_fallback},
    ext_modules=[
        Extension(
            "trajmem.index._kernels",
            sources=["trajmem/index/_kernels.c"],
            extra_compile_args=["-O3"],
            optional=True,
        )
    ],
)
