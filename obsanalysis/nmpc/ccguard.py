"""Run one compiler command, and stop it when the process that started it goes away.

The compile cache (:mod:`obsanalysis.nmpc.cache`) starts this file as a script, in a
session of its own, with its stdin a pipe from the builder that nobody writes:
``python -I ccguard.py CC ARGS...``. It runs the compiler in that session's process
group and waits for whichever comes first: the compiler's exit (its return code is
returned), or end of file on stdin, which is the builder's end of the pipe closing when
the builder exits, however it dies (SIGKILL and SIGTERM included, which run no clean-up).
Then the guard kills the whole process group (the driver, ``cc1``, ``as``, ``ld`` and
itself), so a killed build leaves no compiler running. Its output went to the build's temporary
directory only, so it leaves no half-written library either.

It is run as a file, not as a module of the package: it imports only the standard
library (a few milliseconds), never CasADi.
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys


def _watch(proc: subprocess.Popen, fd: int) -> int:
    """Block until the compiler exits (its return code) or ``fd`` reaches end of file
    (the group is killed)."""
    try:  # Linux 5.3+: the compiler's exit is a readable descriptor too
        pidfd = os.pidfd_open(proc.pid)
    except (AttributeError, OSError):
        pidfd = None
    watched = [fd] if pidfd is None else [fd, pidfd]
    while True:
        rc = proc.poll()
        if rc is not None:
            return rc
        # without a pidfd, look at the compiler every 50 ms
        ready, _, _ = select.select(watched, [], [], None if pidfd is not None else 0.05)
        if fd in ready and not os.read(fd, 1):  # the builder is gone
            if os.getpgrp() == os.getpid():  # the group is the compiler's and ours only
                os.killpg(0, signal.SIGKILL)
            proc.kill()  # not started as a group leader: the compiler's driver alone
            return proc.wait()


def main(argv: list[str]) -> int:
    """Run ``argv`` and return its exit status (1 for a compiler killed by a signal)."""
    if not argv:
        return 2
    rc = _watch(subprocess.Popen(argv), sys.stdin.fileno())
    return rc if rc >= 0 else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
