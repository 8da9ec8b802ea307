"""A developer's CPU profile of one process's main loop (``CANLOOP_PROFILE_DIR``).

``CANLOOP_PROFILE_DIR=/tmp/p canloop run catchup --clock virtual`` leaves one
``NAME.prof`` per node and ``HUB-<bus>.prof`` for the embedded hub, for
``python -m pstats``. CPU time, not wall time: waiting for the hub or a release is free,
so the profile shows what each process costs. Start-up and imports stay out of it.
"""

from __future__ import annotations

import cProfile
import os
import time
from collections.abc import Callable
from pathlib import Path

PROFILE_DIR_ENV = "CANLOOP_PROFILE_DIR"


def run_profiled(name: str, loop: Callable[[], None]) -> None:
    """``loop()``, under cProfile into ``$CANLOOP_PROFILE_DIR/<name>.prof`` when set."""
    folder = os.environ.get(PROFILE_DIR_ENV)
    if not folder:
        loop()
        return
    profile = cProfile.Profile(time.process_time)
    try:
        profile.runcall(loop)
    finally:
        Path(folder).mkdir(parents=True, exist_ok=True)
        profile.dump_stats(str(Path(folder) / f"{name}.prof"))
