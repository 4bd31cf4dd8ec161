"""SIGTERM and SIGHUP as interrupts, so that a terminated host STOPs the device before it dies.

:func:`terminate_as_interrupt` is what ``torchcont hw run`` wraps itself in. :func:`hold` and
:func:`release` are what :class:`~torchcont.hardware.session.Session` calls from ``open()`` and
``close()``: while a device is open, a signal whose handler is the default (terminate) raises
:class:`Terminated` in the main thread instead, the ``with`` block sends its STOP, and when the last
device closes the default handler is put back; the signal is raised again when the interpreter
exits (``atexit``), after the program's own ``finally`` blocks and files have closed, so the process
still dies by it (exit status −15 / −1); a second signal before the last close has its default effect
at once. Handlers a program installed itself are never replaced.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import signal
import threading

_NAMES = ("SIGTERM", "SIGHUP")
SIGNALS = tuple(getattr(signal, n) for n in _NAMES if hasattr(signal, n))

_lock = threading.Lock()
_holders = 0  # open devices that hold the handlers
_installed: list[int] = []  # the signals whose default handler _handler replaced
_pending: int | None = None  # the signal that arrived while held, raised again at exit after the last release
_at_exit: int | None = None  # that signal, once the last device closed: atexit raises it


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised in the main thread so that an open device is stopped as for Ctrl-C."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum
        self.signame = signal.Signals(signum).name


def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


def _handler(signum, frame) -> None:
    global _pending
    if _holders == 0 or _pending is not None:
        # the last device closed from another thread, or a second signal (the first one's STOP is taking
        # too long, or the program caught Terminated and went on): the default action, now
        _restore()
        os.kill(os.getpid(), signum)
        return
    _pending = signum
    raise Terminated(signum)


def _restore() -> None:
    for sig in _installed:
        if signal.getsignal(sig) is _handler:
            signal.signal(sig, signal.SIG_DFL)
    _installed.clear()


def hold() -> bool:
    """One more open device: install the handler where the default one is in place; True if counted.

    Only the main thread can set handlers; from another thread nothing is installed (False).
    """
    global _holders, _pending
    if not _in_main_thread():
        return False
    with _lock:
        _holders += 1
        if _holders == 1:
            _pending = None
            for sig in SIGNALS:
                if signal.getsignal(sig) is signal.SIG_DFL:
                    signal.signal(sig, _handler)
                    _installed.append(sig)
    return True


def release() -> None:
    """One device fewer; at the last one restore the default handlers. A signal that arrived is raised again
    when the interpreter exits, so that the :class:`Terminated` propagating now runs the program's cleanup."""
    global _holders, _pending, _at_exit
    with _lock:
        _holders = max(0, _holders - 1)
        if _holders or not _in_main_thread():
            return
        _restore()
        sig, _pending = _pending, None
        if sig is not None and _at_exit is None:
            _at_exit = sig
            atexit.register(_die_by_signal)


def _die_by_signal() -> None:
    """At exit: the default action of the signal the process was sent while a device was open (−15 / −1)."""
    if _at_exit is not None:
        signal.signal(_at_exit, signal.SIG_DFL)
        os.kill(os.getpid(), _at_exit)


@contextlib.contextmanager
def terminate_as_interrupt():
    """While inside, SIGTERM and SIGHUP raise :class:`Terminated` (a KeyboardInterrupt) in the main thread."""
    if not _in_main_thread():
        yield  # signal handlers can only be set from the main thread
        return

    def handler(signum, frame):
        raise Terminated(signum)

    previous = {sig: signal.signal(sig, handler) for sig in SIGNALS}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
