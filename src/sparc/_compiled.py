"""``kernel``: numba's ``njit`` for sparc's compiled loops, cached on a digest of the whole package.

numba keys a cached kernel on its own bytecode and its own file's contents. A kernel compiles in
the compiled functions it calls from other modules (:func:`sparc._numerics.clip`,
:func:`sparc.conformal.box_distance`, ...), so after an edit or a ``git pull`` into an editable
install that changes only those, its cached copy would run the old code. A :func:`kernel` is
cached where numba would cache it (``NUMBA_CACHE_DIR``, the module's ``__pycache__`` or the
user-wide cache), but its entries are stamped with a digest of every source file of the package:
any change to the package's sources misses the cache and the kernels compile again (about 10 s).
"""

from __future__ import annotations

import functools
import hashlib
from pathlib import Path

import numba
from numba.core import caching

__all__ = ["kernel", "sources_digest"]

_PACKAGE = Path(__file__).resolve().parent


@functools.lru_cache(maxsize=None)
def sources_digest(root: Path = _PACKAGE) -> str:
    """SHA-256 over the relative path and the bytes of every ``*.py`` file under ``root``."""
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        digest.update(path.relative_to(root).as_posix().encode() + b"\0")
        digest.update(path.read_bytes() + b"\0")
    return digest.hexdigest()


class _PackageStamp:
    """A numba cache locator whose source stamp is :func:`sources_digest` of the package."""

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
