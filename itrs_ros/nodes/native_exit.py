"""
A timer that ends the process without the GIL.

Python's own timers need the GIL to fire, and faulthandler's watchdog, which does not,
can only exit 1. A POSIX timer whose notification is a thread running libc's
``_exit`` ends the process with the status its value carries, whatever Python is
doing: the way out of a middleware teardown stuck in C with the GIL held, after the
node has released what it holds. A second timer, a moment earlier, says so on stderr
(``perror``, which takes one string and writes it unbuffered).
"""

from __future__ import annotations

import ctypes
import ctypes.util

CLOCK_MONOTONIC = 1
SIGEV_THREAD = 2


class _SigEvent(ctypes.Structure):
    # glibc's struct sigevent on 64-bit Linux (64 bytes): the value, then signo and
    # notify, then the SIGEV_THREAD function and its attributes in the padded union.
    _fields_ = [('value', ctypes.c_void_p), ('signo', ctypes.c_int), ('notify', ctypes.c_int),
                ('function', ctypes.c_void_p), ('attribute', ctypes.c_void_p),
                ('pad', ctypes.c_int * 8)]


class _TimeSpec(ctypes.Structure):
    _fields_ = [('sec', ctypes.c_long), ('nsec', ctypes.c_long)]


class _ITimerSpec(ctypes.Structure):
    _fields_ = [('interval', _TimeSpec), ('value', _TimeSpec)]


def _libc():
    if ctypes.sizeof(ctypes.c_void_p) != 8 or ctypes.sizeof(_SigEvent) != 64:
        return None
    for name in (None, ctypes.util.find_library('rt')):
        try:
            lib = ctypes.CDLL(name)
            for symbol in ('timer_create', 'timer_settime', 'timer_delete', '_exit', 'perror'):
                getattr(lib, symbol)
            return lib
        except (OSError, AttributeError):
            continue
    return None


class ExitTimer:
    """``_exit(status)`` after ``seconds``, ``message`` on stderr just before it."""

    def __init__(self, seconds: float, status: int, message: str):
        self._lib = _libc()
        self._timers = []
        self._message = ctypes.create_string_buffer(message.encode())
        if self._lib is None:
            return
        say = max(0.0, seconds - 0.05)
        for at, function, value in ((say, self._lib.perror, ctypes.addressof(self._message)),
                                    (seconds, self._lib._exit, status)):
            self._arm(at, function, value)

    @property
    def armed(self) -> bool:
        """Say whether the timers are set (libc has what they need)."""
        return len(self._timers) == 2

    def _arm(self, seconds: float, function, value: int) -> None:
        event = _SigEvent(value=value, notify=SIGEV_THREAD,
                          function=ctypes.cast(function, ctypes.c_void_p).value)
        timer = ctypes.c_void_p()
        if self._lib.timer_create(CLOCK_MONOTONIC, ctypes.byref(event), ctypes.byref(timer)):
            return
        sec = int(seconds)
        spec = _ITimerSpec(value=_TimeSpec(sec, max(1, int((seconds - sec) * 1e9))))
        if self._lib.timer_settime(timer, 0, ctypes.byref(spec), None):
            self._lib.timer_delete(timer)
            return
        self._timers.append(timer)

    def cancel(self) -> None:
        """Delete the timers; neither fires afterwards."""
        while self._timers:
            self._lib.timer_delete(self._timers.pop())
