"""Ctrl-C that never passes for a result.

Solvers run inside casadi: BONMIN's branch and bound (CBC) puts its own SIGINT handler in place and
returns a "user interrupt" status, and Ipopt stops with "user requested stop" when casadi sees the
signal; a step so stopped would be recorded as ``interrupted`` like a time limit.  :func:`install`
puts a SIGINT handler in place that remembers the request before raising ``KeyboardInterrupt``;
every solver call ends with :func:`after_solver`, which puts that handler back and raises
``KeyboardInterrupt`` when the solver swallowed one.  The command line turns it into exit code 130
with nothing written as if complete.

A Ctrl-C that lands while the interpreter runs a finaliser or a weak-reference callback (the import
system uses those for its module locks) cannot propagate: Python reports it as "Exception ignored"
and goes on.  The handler keeps such an interrupt quiet, because the request is remembered and the
next :func:`check` raises it.
"""

from __future__ import annotations

import signal
import sys
import threading

_requested = threading.Event()
_installed = threading.Event()
USER_STOPS = ("USER_INTERRUPT", "User_Requested_Stop")
"""the return statuses of BONMIN and Ipopt (through casadi) for a stop on SIGINT"""


def _on_sigint(signum: int, frame: object) -> None:
    _requested.set()
    raise KeyboardInterrupt


def _quiet_unraisable(unraisable: object) -> None:
    if isinstance(getattr(unraisable, "exc_value", None), KeyboardInterrupt) and _requested.is_set():
        return  # remembered: the next check() raises it
    _report_unraisable(unraisable)


_report_unraisable = sys.unraisablehook


def install() -> None:
    """Handle SIGINT (unless this process was started with it ignored, as background jobs are)."""
    global _report_unraisable
    if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:
        signal.signal(signal.SIGINT, _on_sigint)
        if sys.unraisablehook is not _quiet_unraisable:
            _report_unraisable, sys.unraisablehook = sys.unraisablehook, _quiet_unraisable
        _installed.set()


def requested() -> bool:
    """Whether Ctrl-C (SIGINT) was received since :func:`install`."""
    return _requested.is_set()


def check() -> None:
    """Raise ``KeyboardInterrupt`` if Ctrl-C was received (call after code that may swallow it)."""
    if _requested.is_set():
        raise KeyboardInterrupt


def after_solver(return_status: str) -> None:
    """Call after every native solver run: restores the SIGINT handler that the solver may have
    replaced, and raises ``KeyboardInterrupt`` where the solver stopped on a Ctrl-C."""
    if _installed.is_set() and threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, _on_sigint)
    if return_status in USER_STOPS:
        _requested.set()
    check()


__all__ = ["install", "requested", "check", "after_solver", "USER_STOPS"]
