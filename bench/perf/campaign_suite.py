"""Campaigns at scale (issue 17): a catch-up sweep on Ray against the same runs in a local pool.

The sweep varies what a controls engineer varies: the front vehicle's speed, the initial
gap, the set speed and the radar noise seed — 5 x 5 x 2 x 4 = 200 runs of the 90 s
catch-up, in virtual time, co-scheduled (the campaign default). It runs twice in the same
``make bench``: as Ray tasks on a local Ray instance of every core, then from a local pool
of as many threads (each thread waits on its run's process). The figures:

- the sweep's wall time on Ray (target: at most 10 minutes on this 2-core machine);
- Ray's overhead, its wall time against the pool's (target: at most +10 %);
- whether every run's trace digest is the same on both (and, ``--quick``, with one worker).

``--quick`` sweeps 2 x 2 x 1 x 1 runs of 20 s.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Any

from bench.campaign.runner import run_campaign
from bench.campaign.spec import Campaign, expand
from bench.perf.report import Row

SWEEP_TARGET_S = 600.0  # issue 17: the 200-run sweep in at most 10 minutes
RAY_OVERHEAD_TARGET = 0.10  # issue 17: Ray adds at most 10 % against a local pool


def sweep(quick: bool) -> dict[str, Any]:
    """The campaign file's content (as parsed TOML)."""
    if quick:
        return {"scenario": "catchup", "duration": 20.0, "seeds": [1],
                "options": {"lead-speed": [16.0, 20.0], "gap": [150.0, 220.0]}}  # fmt: skip
    return {
        "scenario": "catchup",
        "seeds": [1, 2, 3, 4],
        "options": {
            "lead-speed": [12.0, 15.0, 18.0, 21.0, 24.0],
            "gap": [120.0, 170.0, 220.0, 270.0, 320.0],
            "desired-speed": [25.0, 28.0],
        },
    }


def _timed(
    campaign: Campaign, out: Path, executor: str, workers: int
) -> tuple[float, dict[str, str]]:
    started = time.monotonic()
    rows = run_campaign(campaign, out, workers=workers, executor=executor, keep="failing")
    wall = time.monotonic() - started
    lost = [r["key"] for r in rows if r.get("error")]
    if lost:
        raise RuntimeError(f"campaign on {executor}: runs without a result: {lost}")
    return wall, {r["key"]: str(r["trace_sha256"]) for r in rows}


def run(quick: bool = False) -> tuple[list[Row], dict[str, Any]]:
    cores = len(os.sched_getaffinity(0))
    with tempfile.TemporaryDirectory(prefix="canloop-campaign-") as tmp:
        campaign = expand(sweep(quick), Path(tmp) / "sweep.toml")
        ray_wall, ray_digests = _timed(campaign, Path(tmp) / "ray", "ray", cores)
        pool_wall, pool_digests = _timed(campaign, Path(tmp) / "pool", "local", cores)
        same = ray_digests == pool_digests
        one_worker = None
        if quick:  # and whatever the number of workers
            _wall, one = _timed(campaign, Path(tmp) / "one", "local", 1)
            one_worker = one == pool_digests
    runs = len(campaign.runs)
    overhead = ray_wall / pool_wall - 1.0
    rows = [
        Row("campaign", f"{runs}-run catch-up sweep on Ray, wall", "s", ray_wall, pool_wall,
            f"local pool of {cores}", False,
            f"<= {SWEEP_TARGET_S:.0f} s" if not quick else "-",
            ray_wall <= SWEEP_TARGET_S if not quick else None),
        Row("campaign", "  Ray's overhead against the pool", "%", 100.0 * overhead, None, "-",
            False, f"<= {100 * RAY_OVERHEAD_TARGET:.0f} %", overhead <= RAY_OVERHEAD_TARGET),
        Row("campaign", "  core time per run (Ray)", "core-s", ray_wall / runs * cores, None,
            "-", False, "-", None),
        Row("campaign", "  per-run trace digests Ray == pool", "runs", float(runs), None, "-",
            True, "all equal", same),
    ]  # fmt: skip
    details = {
        "runs": runs,
        "cores": cores,
        "ray_wall_s": ray_wall,
        "pool_wall_s": pool_wall,
        "digests_equal": same,
        "digests_equal_with_one_worker": one_worker,
    }
    return rows, details
