"""The worker processes of the parallel stages (`radarlabel build`, `radarlabel autolabel`): each
asks the kernel (prctl PR_SET_PDEATHSIG) to be killed with SIGKILL when its parent dies, so a run
killed with kill -9 leaves no orphaned worker; a worker that finds its parent already gone at
start exits at once (the race prctl cannot cover); Ctrl-C is the parent's to handle.

Kept apart from the stages' modules so that a spawned worker reaches this setup after few imports.
"""
from __future__ import annotations

import ctypes
import os
import signal

__all__ = ["set_parent_death_signal", "init_worker_process", "PR_SET_PDEATHSIG"]

PR_SET_PDEATHSIG = 1


def set_parent_death_signal(sig: int = signal.SIGKILL) -> bool:
    """Ask Linux to send `sig` to this process when its parent exits. False where unsupported."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def init_worker_process(parent_pid: int) -> None:
    """First thing in a worker: die with the parent, exit if it is gone already, ignore SIGINT."""
    set_parent_death_signal(signal.SIGKILL)
    if os.getppid() != parent_pid:   # the parent died before prctl took effect
        os._exit(1)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
