"""validate's time budget inside a check (docs/validate.md, "Bounded time").

Every check gets a deadline (its share of validation.budget) and polls it between its
steps: shooting iterations, closed-loop steps, IPOPT calls (the NMPC baseline's IPOPT is
also given the time left as its own `max_wall_time`, and an iteration callback stops a
solve at the deadline, nmpc.NMPC). Behind that, `Watchdog` is the hard stop for a single
call that cannot be polled (one cvodes integration that runs into CV_TOO_MUCH_WORK, one
IPOPT solve): a SIGALRM just past the deadline whose handler raises CheckTimedOut. CasADi polls for interrupts inside SUNDIALS and IPOPT, so the exception
stops the call. A check that was stopped gets a row marked `cut_short`: FAIL, no figure
(nan: a figure over part of the work would read as a verdict), `timed_out` in its
figures, and a note that starts "budget: cut short at ...".
"""

from __future__ import annotations

import contextlib
import math
import signal
import threading
import time
import warnings
from typing import Callable

#: below this many seconds left no IPOPT solve is started
MIN_SOLVE_S = 0.01

#: the watchdog fires GRACE_S + GRACE_FRACTION x the check's share (at most GRACE_MAX_S)
#: after the deadline (the polls stop a check at the deadline and it reports what ran; the
#: watchdog only catches a call that does not return), then every INTERVAL_S
GRACE_S = 0.5
GRACE_FRACTION = 0.05
GRACE_MAX_S = 3.0
INTERVAL_S = 0.25


def grace(share: float) -> float:
    """How long after a check's deadline its watchdog fires."""
    return min(GRACE_MAX_S, GRACE_S + GRACE_FRACTION * max(0.0, share))


#: code objects the watchdog never raises in (protect())
_PROTECTED: set = set()


def protect(fn):
    """Never raise the watchdog's exception inside `fn` (e.g. a context manager's restore of
    file descriptor 2); returns fn, so it can decorate. Unwraps @contextmanager."""
    _PROTECTED.add(getattr(fn, "__wrapped__", fn).__code__)
    return fn


class CheckTimedOut(Exception):
    """A check ran past its budget (validation.budget); carries what it was doing."""


def cut_short(row: dict, at: str) -> dict:
    """`row` (a checks.result dict) marked as stopped by the budget at `at`: FAIL, figure
    nan (the figure over what ran is kept as figures["partial_figure"]), figures
    timed_out and cut_short_at, the note led by "budget: cut short at <at>"."""
    figs = dict(row.get("figures") or {})
    if not figs.get("timed_out") and "partial_figure" not in figs:
        figs["partial_figure"] = row["figure"]
    figs["timed_out"], figs["cut_short_at"] = True, at
    note = row.get("note") or ""
    lead = f"budget: cut short at {at}"
    row.update(figure=math.nan, passed=False, status="fail", figures=figs,
               note=note if note.startswith(lead) else lead + (f"; {note}" if note else ""))
    return row


def is_cut_short(row: dict) -> bool:
    return bool((row.get("figures") or {}).get("timed_out"))


class Watchdog:
    """The hard stop at `at` (a time.perf_counter time) + `grace_s`: SIGALRM, then every
    INTERVAL_S until disarmed, each raising CheckTimedOut(doing()). Inert where signals
    cannot be used (not the main thread, no setitimer) or when `at` is None. Never raises
    in its own frames, in `protected` code objects (the caller's frame, which must handle
    the exception) or in context managers' __enter__/__exit__ and contextlib (a restore of
    stderr or of warning filters is never skipped): there it waits for the next interval.
    `fired` counts the alarms that raised."""

    def __init__(self, at: float | None, doing: Callable[[], str] = lambda: "", *, protected=(),
                 grace_s: float = GRACE_S):
        self.at, self.doing, self.grace_s = at, doing, grace_s
        self.fired = 0
        self.armed = False
        self._protected = {*protected, *(f.__code__ for f in (Watchdog._fire, Watchdog.arm, Watchdog.disarm))}
        self._old = None

    def _fire(self, signum, frame) -> None:
        if not self.armed:
            return
        f = frame
        if f is not None and (f.f_code in self._protected or f.f_code in _PROTECTED
                              or f.f_code.co_name in ("__enter__", "__exit__")
                              or f.f_code.co_filename in (contextlib.__file__, warnings.__file__)):
            return  # the next interval
        self.fired += 1
        raise CheckTimedOut(self.doing() or "the watchdog (a call that did not return at the deadline)")

    def arm(self) -> "Watchdog":
        if self.at is None or threading.current_thread() is not threading.main_thread() \
                or not hasattr(signal, "setitimer"):
            return self
        delay = max(1e-3, self.at + self.grace_s - time.perf_counter())
        self._old = (signal.signal(signal.SIGALRM, self._fire), signal.getitimer(signal.ITIMER_REAL),
                     time.perf_counter())
        self.armed = True
        signal.setitimer(signal.ITIMER_REAL, delay, INTERVAL_S)
        return self

    def disarm(self) -> None:
        if self._old is None:
            return
        self.armed = False
        signal.setitimer(signal.ITIMER_REAL, 0.0, 0.0)
        handler, (delay, interval), t_arm = self._old
        self._old = None
        signal.signal(signal.SIGALRM, handler)
        if delay > 0.0:  # someone else's timer: put it back, less the time spent here
            signal.setitimer(signal.ITIMER_REAL, max(1e-3, delay - (time.perf_counter() - t_arm)), interval)


__all__ = ["CheckTimedOut", "MIN_SOLVE_S", "Watchdog", "cut_short", "grace", "is_cut_short", "protect"]
