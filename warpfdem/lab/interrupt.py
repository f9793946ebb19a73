"""Ctrl-C that a run does not lose.

Python raises KeyboardInterrupt wherever the main thread is when SIGINT arrives, and drops an
exception raised inside a weakref callback or a __del__ (it prints "Exception ignored in ..."
and goes on): a Ctrl-C that lands in garbage collection is lost and the run goes on to its
end. Inside `guard()` the interrupt is also remembered, Python's report of the dropped one is
held back, and `raise_pending()`, which the run loop calls at every history row, raises it
again there.
"""
from __future__ import annotations

import contextlib
import signal
import sys
import threading

_pending = False


def _on_sigint(signum, frame):
    global _pending
    _pending = True
    raise KeyboardInterrupt


@contextlib.contextmanager
def guard():
    """SIGINT raises KeyboardInterrupt as Python's own handler does, and is remembered.

    A no-op outside the main thread (signal handlers are the main thread's) and where SIGINT
    is ignored (a background job started without job control keeps ignoring it)."""
    global _pending
    if threading.current_thread() is not threading.main_thread() or \
            signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        yield
        return
    previous, previous_hook = signal.signal(signal.SIGINT, _on_sigint), sys.unraisablehook

    def hook(unraisable):  # the dropped interrupt is raised again at the next row: no traceback for it
        if not (_pending and unraisable.exc_type is KeyboardInterrupt):
            previous_hook(unraisable)

    _pending = False
    sys.unraisablehook = hook
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        sys.unraisablehook = previous_hook
        _pending = False


def raise_pending():
    """Raise KeyboardInterrupt if a SIGINT arrived inside guard() and was dropped (see the module)."""
    global _pending
    if _pending:
        _pending = False
        raise KeyboardInterrupt
