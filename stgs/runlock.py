"""One run per output folder: an advisory lock on ``OUT/.stgs.lock`` that a training run holds while it runs.

The lock is the operating system's (``fcntl.flock``): it goes with its holder, however that ends (a kill
included), so a lock file naming a holder that no longer holds it is taken over, with a line saying so. Where
the platform has no ``fcntl`` (Windows) runs are not locked.
"""

from __future__ import annotations

import contextlib
import os
import socket
import sys

try:
    import fcntl
except ImportError:  # Windows
    fcntl = None

LOCK_NAME = ".stgs.lock"


class OutputInUse(ValueError):
    """Another run holds the output folder's lock (a user's mistake: the CLI's one line and status 2)."""


@contextlib.contextmanager
def run_lock(out_dir: str):
    """Hold ``out_dir``'s lock for the block; :class:`OutputInUse` naming the holder's pid and host where another
    run holds it."""
    if fcntl is None:
        yield
        return
    path = os.path.join(out_dir, LOCK_NAME)
    fh = open(path, "a+")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        fh.seek(0)
        holder = fh.read().strip() or "a process that has not written its name yet"
        fh.close()
        raise OutputInUse(f"{out_dir} is in use by another run ({holder}): give this run another --out, or wait "
                          f"for that one to end") from None
    try:
        fh.seek(0)
        previous = fh.read().strip()
        if previous:  # the file names a holder that no longer holds the lock: it ended without letting go
            print(f"note: took over {path} from {previous}, which no longer holds it", file=sys.stderr)
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
        fh.flush()
        yield
    finally:
        fh.seek(0)
        fh.truncate()
        fh.flush()
        fcntl.flock(fh, fcntl.LOCK_UN)
        fh.close()
