"""The compiled kernels (``_kernels.c``), where they were built, and the switch to their numpy forms.

``setup.py`` builds them when a C compiler is there; without one the estimator runs the numpy form
of each (the same arithmetic, slower).  ``numpy_forms()`` runs a block on the numpy forms, for the
benchmark's comparison and the tests that hold the two equal.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from types import ModuleType

_compiled: ModuleType | None
try:
    from companion.estimator import _kernels as _compiled
except ImportError:  # built without a C compiler (setup.py: optional)
    _compiled = None

_numpy_forms = False


def built() -> bool:
    """Whether the compiled kernels were built."""
    return _compiled is not None


def compiled() -> ModuleType | None:
    """The compiled kernels, or None: not built, or inside ``numpy_forms()``."""
    return None if _numpy_forms else _compiled


def require() -> ModuleType:
    """The compiled kernels, or a RuntimeError saying they are not available."""
    k = compiled()
    if k is None:
        raise RuntimeError("the compiled kernels (companion.estimator._kernels) are not built"
                           if _compiled is None else "the compiled kernels are switched off (numpy_forms)")
    return k


@contextmanager
def numpy_forms() -> Iterator[None]:
    """Run the block on the numpy forms (not thread safe: the estimator is single-threaded)."""
    global _numpy_forms
    before = _numpy_forms
    _numpy_forms = True
    try:
        yield
    finally:
        _numpy_forms = before


def choose(want: bool | None) -> ModuleType | None:
    """What a caller's `compiled` argument asks for: None the kernels where available, True them
    (or an error), False the numpy form (None returned)."""
    if want is None:
        return compiled()
    return require() if want else None
