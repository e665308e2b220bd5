"""A run's progress and interruption: the progress bar (or log lines), and
SIGINT deferred to safe points.

* :class:`Progress`: on a terminal a one-line bar, elsewhere one line every
  twentieth of the run; both with the time left;
* :func:`deferred_interrupts` / :func:`poll_interrupt`: within the context,
  SIGINT is raised as KeyboardInterrupt at the next poll (between
  reference views, between iterations), never inside a renderer's callback
  where it could be lost; a second SIGINT interrupts at once.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
import time


class Progress:
    """Progress on stderr: on a terminal a one-line bar redrawn every
    iteration; elsewhere (a log file, a pipe) one line every twentieth of the
    run and at its end, so logs stay short. Both give the loss, the seconds
    per iteration and the time left."""

    def __init__(self, total, start=0, stream=None):
        self.total, self.start, self.t0 = total, start, time.perf_counter()
        self.stream = stream or sys.stderr
        isatty = getattr(self.stream, "isatty", None)
        self.tty = bool(isatty and isatty())
        self.every = max(1, total // 20)

    def update(self, it, loss):
        done = it + 1
        frac = done / max(self.total, 1)
        rate = (time.perf_counter() - self.t0) / max(done - self.start, 1)
        left = rate * (self.total - done)
        text = (f"{done}/{self.total} loss {loss:.5f} ({rate:.2f} s/it, "
                f"{int(left // 60)}:{int(left % 60):02d} left)")
        if self.tty:
            self.stream.write(f"\r[{'#' * int(30 * frac):<30}] {text}")
            if done == self.total:
                self.stream.write("\n")
        elif done % self.every == 0 or done == self.total or done == self.start + 1:
            self.stream.write(f"[fit] {text}\n")
        self.stream.flush()


_SIGINT = {"pending": False}


def _on_sigint(signum, frame):
    if _SIGINT["pending"]:  # a second Ctrl-C: at once
        raise KeyboardInterrupt
    _SIGINT["pending"] = True


def poll_interrupt() -> None:
    """Raise KeyboardInterrupt here if SIGINT arrived since the last call
    (inside :func:`deferred_interrupts`)."""
    if _SIGINT["pending"]:
        _SIGINT["pending"] = False
        raise KeyboardInterrupt("interrupted")


@contextlib.contextmanager
def deferred_interrupts():
    """Within: SIGINT is remembered and raised as KeyboardInterrupt at the
    next safe point (:func:`poll_interrupt`: between reference views at
    start-up, between iterations), never inside a renderer's callback where
    it could be lost; a second SIGINT interrupts at once."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _SIGINT["pending"] = False
    old = signal.signal(signal.SIGINT, _on_sigint)
    try:
        yield
        poll_interrupt()
    finally:
        signal.signal(signal.SIGINT, old)
        _SIGINT["pending"] = False
