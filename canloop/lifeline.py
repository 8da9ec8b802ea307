"""A node process started by a bench dies with it.

A bench killed with SIGKILL cannot stop its nodes; left alone they would keep a bus busy
(and, in virtual time, run on in lockstep with nobody reading). The bench passes its pid in
``CANLOOP_PARENT_PID``; the node asks the kernel for SIGTERM when that parent goes
(Linux ``prctl(PR_SET_PDEATHSIG)``, what systemd and container runtimes use) and stops
cleanly on it like on any SIGTERM. Elsewhere the check at start-up is all there is.
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
from typing import Any

PARENT_PID_ENV = "CANLOOP_PARENT_PID"
_PR_SET_PDEATHSIG = 1


def child_environment() -> dict[str, str]:
    """The environment for a node this process starts and supervises."""
    return {**os.environ, PARENT_PID_ENV: str(os.getpid())}


def die_with_parent() -> None:
    """Get SIGTERM when the bench that started this process exits (no-op without one)."""
    # Taken out of the environment: a process this node starts is not the bench's child.
    parent = os.environ.pop(PARENT_PID_ENV, None)
    if parent is None:
        return
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG) failed")
    if os.getppid() != int(parent):  # the bench died before we got here
        os.kill(os.getpid(), signal.SIGTERM)


def end_process(proc: subprocess.Popen[Any], grace: float) -> None:
    """End a child as the bench ends its nodes and services: SIGTERM, and SIGKILL if it is
    still there after ``grace`` seconds (one that hangs in its shutdown)."""
    if proc.poll() is None:
        proc.terminate()
    try:
        proc.wait(grace)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
