"""The compiled parts: the EKF's per-window loop (companion/estimator/_kernels.c), the sample
counter's per-batch arithmetic (companion/timing/_clockfast.c), the grid resampler's usual case
(companion/ingest/_gridfast.c) and the receive path's per-datagram steps
(companion/mavlink/_fastrx.c, Linux: recvmmsg).

Everything else about the package is in pyproject.toml.  The extensions are optional: where no
C compiler is available (or no recvmmsg) the install goes on without them and the same work runs
in Python (the same arithmetic, slower: BENCHMARKS.md has both; `companion bench` says which
filter loop ran).
"""

from setuptools import Extension, setup

setup(ext_modules=[Extension("companion.estimator._kernels", ["companion/estimator/_kernels.c"],
                             extra_compile_args=["-O3", "-std=c99"], optional=True),
                   Extension("companion.timing._clockfast", ["companion/timing/_clockfast.c"],
                             extra_compile_args=["-O2", "-std=c99", "-ffp-contract=off"], optional=True),
                   Extension("companion.ingest._gridfast", ["companion/ingest/_gridfast.c"],
                             extra_compile_args=["-O2", "-std=c99", "-ffp-contract=off"], optional=True),
                   Extension("companion.mavlink._fastrx", ["companion/mavlink/_fastrx.c"],
                             extra_compile_args=["-O2", "-std=gnu99"], optional=True)])
