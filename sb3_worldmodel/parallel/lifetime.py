"""
Worker processes that end with their parent, whatever ends it (SIGTERM, SIGKILL, a crash): no orphan keeps
collecting rollouts or playing episodes after ``sb3-wm`` is gone.

Two mechanisms, called once at a worker's start by :func:`die_with_parent`:

- on Linux, ``prctl(PR_SET_PDEATHSIG, SIGKILL)``: the kernel kills the worker the moment its parent exits;
- everywhere, a daemon thread that polls ``os.getppid()`` and exits the worker once it changes (the parent died
  and the worker was handed to another process).

A worker forked by a forkserver (:func:`~sb3_worldmodel.parallel.backend.worker_context`) has the forkserver for
its OS parent, and the forkserver outlives a killed ``sb3-wm`` while any child of it lives; such a worker also
watches the process that asked for it (:func:`die_with_parent_if_worker`).

The main process turns its first SIGTERM into an interrupt (:func:`sigterm_as_interrupt`): a terminated run
unwinds like one stopped with Ctrl-C, recording "interrupted" in its files and ending its worker pools at once.

Files stay safe: every file is written under a temporary name and renamed when complete, so a worker killed
mid-write leaves at most a temporary, which the next run removes or ignores.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator

from sb3_worldmodel.errors import Terminated

WATCH_INTERVAL_S = 0.5
"""How often the watchdog thread checks the parent (the fallback where prctl is not available)."""

_PR_SET_PDEATHSIG = 1
_armed_for: int | None = None


def _set_parent_death_signal() -> bool:
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _watch(parent: int) -> None:
    while True:
        time.sleep(WATCH_INTERVAL_S)
        if os.getppid() != parent:
            os._exit(1)


def die_with_parent(parent: int | None = None) -> None:
    """
    Make this (worker) process end when its parent process does. Safe to call more than once.

    :param parent: the parent's pid (None: the current parent, ``os.getppid()``)
    """
    global _armed_for
    parent = os.getppid() if parent is None else parent
    if _armed_for == parent:
        return
    _set_parent_death_signal()
    if os.getppid() != parent:  # the parent died before the signal was armed
        os._exit(1)
    threading.Thread(target=_watch, args=(parent,), name="sb3wm-parent-watch", daemon=True).start()
    _armed_for = parent


def die_with_parent_if_worker() -> None:
    """:func:`die_with_parent` in a process started by :mod:`multiprocessing` (a pool or VecEnv worker)."""
    import multiprocessing

    parent = multiprocessing.parent_process()
    if parent is None:
        return
    if os.getppid() == parent.pid:  # spawn (or fork): the process that started this one is its OS parent
        if not parent.is_alive():  # ... and it is gone already
            os._exit(1)
        die_with_parent(parent.pid)
        return
    # Forked by a forkserver on behalf of parent.pid. The forkserver outlives a killed parent for as long as any
    # of its children lives, so end with either of them.
    die_with_parent(os.getppid())
    threading.Thread(target=_watch_pid, args=(parent.pid,), name="sb3wm-requester-watch", daemon=True).start()


def _watch_pid(pid: int) -> None:
    """Exit this process once process ``pid`` has ended (a pidfd where Linux has one, else polling)."""
    try:
        if hasattr(os, "pidfd_open"):
            import select

            try:
                fd = os.pidfd_open(pid)
            except ProcessLookupError:
                os._exit(1)
            except OSError:  # pidfds unsupported by this kernel: poll below
                pass
            else:
                select.select([fd], [], [])  # readable once the process has terminated
                os._exit(1)
        while True:
            os.kill(pid, 0)
            time.sleep(WATCH_INTERVAL_S)
    except (ProcessLookupError, PermissionError):  # gone (PermissionError: its pid now belongs to another user)
        os._exit(1)


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """
    Within the block, this process's first SIGTERM raises :class:`~sb3_worldmodel.errors.Terminated` (a
    KeyboardInterrupt) in the main thread, so the work unwinds as if interrupted with Ctrl-C; a second SIGTERM
    ends the process at once (the default action). The previous handler is restored on leaving. No effect off the
    main thread, where Python cannot set signal handlers.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def terminate(signum: int, frame: object) -> None:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        raise Terminated(f"stopped by {signal.Signals(signum).name}")

    previous = signal.signal(signal.SIGTERM, terminate)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
