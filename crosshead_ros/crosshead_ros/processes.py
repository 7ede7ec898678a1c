"""Child processes the suite starts: ended with their parent, and running one of its modules.

- :func:`parent_death_signal`: a function that asks the kernel to send SIGTERM to the
  calling process when its parent dies (Linux prctl PR_SET_PDEATHSIG): a preexec function
  for ``subprocess.Popen``, or a call a child makes itself first thing;
- :func:`module_command`: the command line and environment that run ``python -m <module>``
  with this interpreter and this process's ``sys.path`` (editable installs and a test run's
  path alike).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import sys
from collections.abc import Callable

_PR_SET_PDEATHSIG = 1


def parent_death_signal() -> Callable[[], None] | None:
    """A function that makes the kernel send SIGTERM to the calling process when its parent
    dies; None where that is not available. libc is loaded here, so that a forked child
    calling it makes one call only."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        prctl = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True).prctl
    except (OSError, AttributeError):
        return None

    def set_signal() -> None:
        prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    return set_signal


def module_command(module: str) -> tuple[list[str], dict[str, str]]:
    """(argv, env) for ``python -m module`` seeing the modules this process sees."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(entry for entry in sys.path if entry))
    return [sys.executable, "-m", module], env
