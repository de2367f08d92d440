"""Ctrl-C for the `jaxquad` executable: exit at once with one line, never inside a write.

Python turns SIGINT into a `KeyboardInterrupt` raised in the main thread at its next bytecode.
Inside JAX that is unsafe: the main thread spends its time in C++ (tracing callbacks, XLA's
compiler), where an exception raised from a Python callback can be swallowed (the command then
goes on) or crash the process, and during a long compile the exception waits until it ends.
`exit_on_interrupt()` replaces that for a whole process: the signal wakes a watcher thread
(through `signal.set_wakeup_fd`, written by the C-level handler whatever the main thread is
doing), which prints one line and ends the process with status 130 (`os._exit`: no unwinding
through JAX, no interpreter shutdown under running compiler threads).

What must not be cut short runs under `critical()`: writing one output file (a temporary, then
its rename) and renaming a set of outputs into place.  An interrupt that comes during one is
carried out when the last critical block ends, so that an interrupted command leaves its
earlier outputs or its new ones, whole, and no temporary file.  Once a command's results are
in place it calls `finished()`: an interrupt from then on (or one held back by the renames of
those results) ends nothing, so that a run whose outputs landed exits 0, never 130 with a
complete set of outputs.

Only a process's entry point calls `exit_on_interrupt` (`jaxquad.cli.console_main`); code that
calls `jaxquad.cli.main` in its own process (a notebook, a test) keeps Python's
`KeyboardInterrupt`.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from typing import Callable, Iterator

__all__ = ["exit_on_interrupt", "critical", "finished", "at_interrupt", "set_hint", "message",
           "EXIT_INTERRUPTED"]

EXIT_INTERRUPTED = 130

_lock = threading.Lock()
_depth = 0            # critical blocks open
_pending = False      # an interrupt came during one
_installed = False
_exiting = False      # the watcher is ending the process
_finished = False     # the command's results are in place: interrupts end nothing
_cleanups: list[Callable[[], None]] = []
_hint: Callable[[], str] | None = None


def set_hint(hint: Callable[[], str] | None) -> None:
    """What the interrupt line adds after 'jaxquad: interrupted': a function called when the
    interrupt comes (so that it can look at what is on disk by then, e.g. whether there is a
    checkpoint to resume from) returning the text, '' for none; None: nothing."""
    global _hint
    _hint = hint


def message() -> str:
    """The interrupt line (without its newline), with the hint as of now."""
    try:
        extra = _hint() if _hint is not None else ""
    except Exception:  # the line must come out whatever the hint's function does
        extra = ""
    return "jaxquad: interrupted" + (f"; {extra}" if extra else "")


def at_interrupt(fn: Callable[[], None]) -> None:
    """Have `fn()` called (errors ignored) just before an interrupt ends the process: e.g.
    removing the temporary files of an output set that will now never land."""
    _cleanups.append(fn)


def _exit_now() -> None:
    """The cleanups, the line, then the end of the process with status 130."""
    for fn in _cleanups:
        try:
            fn()
        except Exception:
            pass
    line = message() + "\n"
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    try:
        os.write(2, line.encode())
    except OSError:
        pass
    os._exit(EXIT_INTERRUPTED)


def _interrupted() -> None:
    """An interrupt arrived: exit, or defer to the end of the open critical blocks."""
    global _pending, _exiting
    with _lock:
        if _finished:
            return
        if _depth > 0:
            _pending = True
            return
        _exiting = True
    _exit_now()


@contextlib.contextmanager
def critical() -> Iterator[None]:
    """A block that an interrupt does not cut short (see the module docstring); nests.
    Without `exit_on_interrupt` it does nothing."""
    global _depth, _exiting
    while True:
        with _lock:
            if not _exiting:
                _depth += 1
                break
        threading.Event().wait()  # the process is ending: start no write
    try:
        yield
    finally:
        with _lock:
            _depth -= 1
            due = _depth == 0 and _pending and not _finished
            if due:
                _exiting = True
        if due:
            _exit_now()


def finished() -> None:
    """Say that the command's results are in place: an interrupt from here on, or one held
    back by an open critical block, no longer ends the process (the command goes on to its
    normal exit).  Without `exit_on_interrupt` it does nothing."""
    global _finished
    with _lock:
        if _installed:
            _finished = True


def exit_on_interrupt() -> bool:
    """Make SIGINT end this process as the module docstring says.  Call it from the main
    thread before the work starts; returns False where it cannot be installed (not the main
    thread, no pipe), leaving Python's default."""
    global _installed
    if _installed:
        return True
    if threading.current_thread() is not threading.main_thread():
        return False
    try:
        r, w = os.pipe()
        os.set_blocking(w, False)
        signal.set_wakeup_fd(w, warn_on_full_buffer=False)
        # A Python-level handler must be set for the wakeup fd to be written; the watcher
        # thread does the work, so this one does nothing (no KeyboardInterrupt).
        signal.signal(signal.SIGINT, lambda signum, frame: None)
    except (OSError, ValueError):
        return False

    def watch() -> None:
        while True:
            try:
                data = os.read(r, 64)
            except InterruptedError:
                continue
            except OSError:
                return
            if signal.SIGINT in data:
                _interrupted()

    threading.Thread(target=watch, name="jaxquad-interrupt", daemon=True).start()
    _installed = True
    return True
