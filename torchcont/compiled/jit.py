"""The numba options of every kernel here, and a disk cache that sees edits anywhere in this package.

Numba keys a cached kernel by its own file's modification stamp, but a kernel compiles in the
kernels it calls from the other files here (and their constants from :mod:`.layout`): after an
edit of ``steps.py`` the cached LM loop of ``lm.py`` would still be the old one. The cache locator
below keys every kernel of this package by the stamps of all the package's files.
"""

from __future__ import annotations

import pathlib

from numba.core import caching

JIT = dict(cache=True, nogil=True)

_HERE = pathlib.Path(__file__).resolve().parent


def _package_stamp() -> tuple:
    return tuple((p.name, p.stat().st_mtime, p.stat().st_size) for p in sorted(_HERE.glob("*.py")))


class _PackageStamp:
    """Mixin of a numba cache locator: kernels of this package carry the whole package's stamp."""

    @classmethod
    def from_function(cls, py_func, py_file):
        if pathlib.Path(py_file).resolve().parent != _HERE:
            return None
        return super().from_function(py_func, py_file)

    def get_source_stamp(self):
        return _package_stamp()


class _InTree(_PackageStamp, caching.InTreeCacheLocator):
    pass


class _UserWide(_PackageStamp, caching.UserWideCacheLocator):
    pass


# Tried in order before numba's own locators (an unwritable install dir falls through to the user-wide one).
caching.CacheImpl._locator_classes[:0] = [_InTree, _UserWide]
