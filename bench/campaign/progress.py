"""The campaign's live progress: a tqdm bar on stderr that ticks every second (elapsed, runs
per minute, ETA), and a line per finished run on stdout, which logs and tests read.

tqdm only redraws when it is updated; a run takes seconds to minutes, so a small thread
refreshes the bar meanwhile. Where stderr is not a terminal the bar is off (tqdm's own rule:
``disable=None``) and only the lines remain.
"""

from __future__ import annotations

import sys
import threading
from types import TracebackType
from typing import IO, Any

from tqdm import tqdm

from bench.campaign.runner import Progress

REFRESH_S = 1.0


def run_line(progress: Progress, already: int = 0) -> str:
    """One finished run, e.g. ``[3/10] 1a2b3c4d5e6f pass (12.3 s)``."""
    row: dict[str, Any] = progress.row
    verdict = "pass" if row["passed"] else f"FAIL {row['error'] or row['failed_criteria']}"
    eta = f", about {progress.eta_s / 60:.1f} min left" if progress.eta_s is not None else ""
    done, total = already + progress.done, already + progress.total
    return f"  [{done}/{total}] {row['key']} {verdict} ({row['wall_s']:.1f} s{eta})"


class CampaignProgress:
    """``with CampaignProgress(total, already) as show: run_campaign(..., on_progress=show)``"""

    def __init__(self, total: int, already: int, *, bar_file: IO[str] | None = None) -> None:
        self.already = already
        self.bar = tqdm(
            total=total,
            initial=already,
            unit="run",
            desc="campaign",
            file=bar_file or sys.stderr,
            disable=None,  # off where the file is no terminal
            dynamic_ncols=True,
        )
        self.failed = 0
        self._stop = threading.Event()
        self._ticker = threading.Thread(target=self._tick, name="campaign-bar", daemon=True)

    def __enter__(self) -> CampaignProgress:
        self._ticker.start()
        return self

    def __exit__(
        self,
        _type: type[BaseException] | None,
        _value: BaseException | None,
        _trace: TracebackType | None,
    ) -> None:
        self._stop.set()
        self._ticker.join()
        self.bar.close()

    def __call__(self, progress: Progress) -> None:
        if not progress.row["passed"]:
            self.failed += 1
            self.bar.set_postfix(failed=self.failed, refresh=False)
        self.bar.write(run_line(progress, self.already), file=sys.stdout)
        sys.stdout.flush()
        self.bar.update(1)

    def _tick(self) -> None:
        while not self._stop.wait(REFRESH_S):
            self.bar.refresh()
