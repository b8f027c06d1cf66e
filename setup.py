"""The one compiled part of trajmem: an optional C kernel for the canonical re-score.

Everything else is in pyproject.toml. ``optional=True``: without a C compiler the install goes
on and trajmem uses its numpy path (the same results; slower re-score at large batches).
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "trajmem.index._kernels",
            sources=["trajmem/index/_kernels.c"],
            extra_compile_args=["-O3"],
            optional=True,
        )
    ]
)
