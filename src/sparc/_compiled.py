"""``kernel``: numba's ``njit`` for sparc's compiled loops, cached on a digest of the whole package.

numba keys a cached kernel on its own bytecode and its own file's contents. A kernel compiles in
the compiled functions it calls from other modules (:func:`sparc._numerics.clip`,
:func:`sparc.regions.box_distance`, ...), so after an edit or a ``git pull`` into an editable
install that changes only those, its cached copy would run the old code. A :func:`kernel` is
cached where numba would cache it (``NUMBA_CACHE_DIR``, the module's ``__pycache__``, the
user-wide cache, ...), but its cache index is stamped with :func:`sparc._io.sources_digest`, a
digest of every source file of the package, too: any change to the package's sources misses the
cache and the kernels compile again (about 10 s).
"""

from __future__ import annotations

import functools

import numba
from numba.core import caching

from sparc._io import sources_digest

__all__ = ["kernel"]


class _Cache(caching.FunctionCache):
    """numba's cache of one function, found by numba's own locators, whose index is fresh only for
    the same :func:`sources_digest` as well as numba's stamp of the function's own file."""

    def __init__(self, py_func):
        super().__init__(py_func)
        self._cache_file._source_stamp = (self._cache_file._source_stamp, sources_digest())


def kernel(function=None, **options):
    """``numba.njit(cache=True, nogil=True, **options)`` with the package-stamped cache; ``@kernel``
    or ``@kernel(error_model="numpy")``."""
    if function is None:
        return functools.partial(kernel, **options)
    dispatcher = numba.njit(nogil=True, **options)(function)
    if numba.config.DISABLE_JIT:  # NUMBA_DISABLE_JIT=1: the Python function itself
        return dispatcher
    dispatcher._cache = _Cache(dispatcher.py_func)  # what njit(cache=True) does, with the stamp
    return dispatcher
