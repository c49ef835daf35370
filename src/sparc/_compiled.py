"""``kernel``: numba's ``njit`` for sparc's compiled loops, cached on a digest of the whole package.

numba keys a cached kernel on its own bytecode and its own file's contents. A kernel compiles in
the compiled functions it calls from other modules (:func:`sparc._numerics.clip`,
:func:`sparc.conformal.box_distance`, ...), so after an edit or a ``git pull`` into an editable
install that changes only those, its cached copy would run the old code. A :func:`kernel` is
cached where numba would cache it (``NUMBA_CACHE_DIR``, the module's ``__pycache__`` or the
user-wide cache), but its entries are stamped with :func:`sparc._io.sources_digest`, a digest of
every source file of the package: any change to the package's sources misses the cache and the
kernels compile again (about 10 s).
"""

from __future__ import annotations

import functools

import numba
from numba.core import caching

from sparc._io import sources_digest

__all__ = ["kernel"]


class _PackageStamp:
    """A numba cache locator whose source stamp is the package's :func:`sources_digest`."""

    def get_source_stamp(self):
        return sources_digest()


_LOCATORS = [type(f"Package{base.__name__}", (_PackageStamp, base), {}) for base in
             (caching.UserProvidedCacheLocator, caching.InTreeCacheLocator, caching.UserWideCacheLocator)]


class _Implementation(caching.CompileResultCacheImpl):
    _locator_classes = _LOCATORS


class _Cache(caching.FunctionCache):
    _impl_class = _Implementation


def kernel(function=None, **options):
    """``numba.njit(nogil=True, **options)`` with the package-stamped cache; ``@kernel`` or
    ``@kernel(error_model="numpy")``."""
    if function is None:
        return functools.partial(kernel, **options)
    dispatcher = numba.njit(nogil=True, **options)(function)
    if numba.config.DISABLE_JIT:  # NUMBA_DISABLE_JIT=1: the Python function itself
        return dispatcher
    dispatcher._cache = _Cache(dispatcher.py_func)  # what njit(cache=True) does, with our locators
    return dispatcher
