"""Worker processes of the farm's local cluster ignore SIGINT and SIGTERM (their Dask ``preload``).

A terminal's Ctrl-C (SIGINT) and SLURM's ``scancel`` (SIGTERM) signal the whole process group:
the driver *and* the worker processes of the local cluster it started.  Each worker used to die
on its own with KeyboardInterrupt / CancelledError tracebacks while its nanny logged the exit.
Now only the driver unwinds (``render.cli``): it closes its cluster, which stops the workers,
and exits 130 / 143 with one line.  A worker whose driver is killed outright (SIGKILL) still
exits: Dask's worker process leaves when its parent's pipe closes.

Importing this module in a worker process (Dask imports a preload as the worker starts) sets
SIG_IGN; in a process that is not a multiprocessing child (the driver) the import does nothing.
"""

from __future__ import annotations

import multiprocessing
import signal
import threading

PRELOAD = __name__  # the name to give as a Dask worker ``preload``


def ignore_interrupts() -> None:
    """SIGINT and SIGTERM ignored by this process (main thread only; elsewhere a no-op)."""
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)


def dask_setup(worker) -> None:
    """Dask preload hook, run once the worker is up: ignore again (a library may have set a handler)."""
    if multiprocessing.parent_process() is not None:
        ignore_interrupts()


if multiprocessing.parent_process() is not None:  # a worker process: as early as the preload import
    ignore_interrupts()
