"""Builds and loads the compiled tree search core (``itrs_ros/core/tree/_native/treecore.cpp``).

``python -m itrs_ros.core.tree.native`` compiles it (skipped when the library is newer than the
source); :func:`load` also builds on first use, under a file lock so that concurrent
processes do not race, so a fresh clone works before the bootstrap has run. Only g++
and the C++ standard library are needed; the library is loaded with ctypes.
"""

from __future__ import annotations

import ctypes
import fcntl
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Optional

NATIVE_DIR = Path(__file__).resolve().parent / '_native'
SOURCE = NATIVE_DIR / 'treecore.cpp'
LIBRARY = NATIVE_DIR / 'treecore.so'
# -march=native: the library is built on the machine that runs it (it is not shipped).
FLAGS = ['-O3', '-std=c++17', '-shared', '-fPIC', '-fno-math-errno']

_lib: Optional[ctypes.CDLL] = None
_error: Optional[str] = None


def up_to_date() -> bool:
    return LIBRARY.exists() and LIBRARY.stat().st_mtime >= SOURCE.stat().st_mtime


def build(force: bool = False) -> Path:
    """Compile the core if needed; returns the library path. Raises RuntimeError on failure."""
    compiler = os.environ.get('CXX', 'g++')
    # Lock the source itself: it always exists and needs no extra (untracked) file.
    with open(SOURCE, 'rb') as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not force and up_to_date():
            return LIBRARY
        fd, tmp = tempfile.mkstemp(suffix='.so', dir=NATIVE_DIR)
        os.close(fd)
        try:
            errors = ''
            for arch in (['-march=native'], []):
                cmd = [compiler, *FLAGS, *arch, str(SOURCE), '-o', tmp]
                proc = subprocess.run(cmd, capture_output=True, text=True)
                if proc.returncode == 0:
                    os.replace(tmp, LIBRARY)
                    return LIBRARY
                errors += f'$ {" ".join(cmd)}\n{proc.stderr}\n'
            raise RuntimeError(f'building {SOURCE.name} failed:\n{errors}')
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)


def load() -> Optional[ctypes.CDLL]:
    """The loaded core, building it when missing or stale; None if it cannot be built."""
    global _lib, _error
    if _lib is not None or _error is not None:
        return _lib
    try:
        path = build()
        lib = ctypes.CDLL(str(path))
    except (OSError, RuntimeError) as exc:
        _error = str(exc)
        return None
    f = lib.itrs_tree_search
    f.restype = ctypes.c_int
    f.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p,
                  ctypes.c_int, ctypes.c_double, ctypes.c_int, ctypes.c_double, ctypes.c_int,
                  ctypes.c_void_p, ctypes.c_int, ctypes.POINTER(ctypes.c_int),
                  ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_double)]
    _lib = lib
    return _lib


def load_error() -> Optional[str]:
    return _error


def main() -> int:
    fresh = up_to_date()
    path = build()
    print(f'{path} {"up to date" if fresh else "built"}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
