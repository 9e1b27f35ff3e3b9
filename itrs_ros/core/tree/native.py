"""
Load the compiled tree search core (``itrs_ros/core/tree/_native/treecore.cpp``).

The library is built with the package, by ``setup.py``'s ``build_ext``: ``colcon build``
(plain or ``--symlink-install``), ``pip install`` or, in a source checkout,
``python setup.py build_ext --inplace``. It is installed beside this module as
``_native/treecore.so`` and loaded with ctypes. Loading never compiles or writes
anything; when the library is missing, stale or unloadable, :func:`load` returns None
and :func:`load_error` says why and how to build it.

``python -m itrs_ros.core.tree.native`` reports whether the core loads (exit status 1
when it does not).
"""

from __future__ import annotations

import ctypes
from pathlib import Path
import sys
from typing import Optional

NATIVE_DIR = Path(__file__).resolve().parent / '_native'
SOURCE = NATIVE_DIR / 'treecore.cpp'
LIBRARY = NATIVE_DIR / 'treecore.so'
HOW_TO_BUILD = ('build it with the package: `colcon build` (or `scripts/bootstrap.sh`) in the '
                'workspace, `pip install .`, or `python setup.py build_ext --inplace` in the '
                'source tree')

_lib: Optional[ctypes.CDLL] = None
_error: Optional[str] = None


def up_to_date() -> bool:
    """
    Tell whether the library exists and is not older than its source.

    An install carries no source, so there only existence counts.
    """
    if not LIBRARY.exists():
        return False
    return not SOURCE.exists() or LIBRARY.stat().st_mtime >= SOURCE.stat().st_mtime


def _problem() -> Optional[str]:
    if not LIBRARY.exists():
        return f'{LIBRARY} is missing; {HOW_TO_BUILD}'
    if not up_to_date():
        return f'{LIBRARY} is older than {SOURCE.name}; rebuild it: {HOW_TO_BUILD}'
    return None


def load() -> Optional[ctypes.CDLL]:
    """Return the loaded core, or None (see :func:`load_error`) if it is unavailable."""
    global _lib, _error
    if _lib is not None or _error is not None:
        return _lib
    problem = _problem()
    if problem is not None:
        _error = problem
        return None
    try:
        lib = ctypes.CDLL(str(LIBRARY))
        f = lib.itrs_tree_search
    except (OSError, AttributeError) as exc:
        _error = f'{LIBRARY} does not load ({exc}); {HOW_TO_BUILD}'
        return None
    f.restype = ctypes.c_int
    f.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p,
                  ctypes.c_int, ctypes.c_double, ctypes.c_int, ctypes.c_double, ctypes.c_int,
                  ctypes.c_void_p, ctypes.c_int, ctypes.POINTER(ctypes.c_int),
                  ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_double)]
    _lib = lib
    return _lib


def load_error() -> Optional[str]:
    """Return why :func:`load` found no core (None if it loaded or was not tried)."""
    return _error


def main() -> int:
    """Report whether the core loads; exit status 1 if it does not."""
    if load() is None:
        print(f'the compiled tree core is unavailable: {load_error()}', file=sys.stderr)
        return 1
    print(f'{LIBRARY} loads')
    return 0


if __name__ == '__main__':
    sys.exit(main())
