"""The compiled per-window loop of the EKF (companion/estimator/_kernels.c).

Everything else about the package is in pyproject.toml.  The extension is optional: where no C
compiler is available the install goes on without it and the filter runs its numpy loop (the
same arithmetic, slower: BENCHMARKS.md has both; `companion bench` says which one ran).
"""

from setuptools import Extension, setup

setup(ext_modules=[Extension("companion.estimator._kernels", ["companion/estimator/_kernels.c"],
                             extra_compile_args=["-O3", "-std=c99"], optional=True)])
