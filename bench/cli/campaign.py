"""``canloop campaign FILE.toml``: every run of a campaign's matrix (bench/campaign), with
its results in a campaign folder; a rerun into the same folder runs only what is missing.

    canloop campaign sweep.toml --out campaigns/sweep --workers 2
    canloop campaign sweep.toml --address ray://head:10001      # on an existing Ray cluster
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bench.campaign.progress import CampaignProgress
from bench.campaign.runner import EXECUTORS, KEEP, finished_count, run_campaign
from bench.campaign.spec import CampaignError, load
from bench.cli.commands import add_command


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = add_command(sub, "campaign")
    parser.add_argument("file", type=Path, help="the campaign (TOML, see bench/campaign/spec.py)")
    parser.add_argument("--out", type=Path, default=None,
                        help="campaign folder (default campaigns/<file name>); an existing one "
                             "is resumed")  # fmt: skip
    parser.add_argument("--workers", type=int, default=2, help="runs at once (default 2)")
    parser.add_argument(
        "--keep",
        choices=KEEP,
        default="failing",
        help="whose traces and logs to keep (default: the failing runs')",
    )
    parser.add_argument("--executor", choices=EXECUTORS, default="ray",
                        help="ray: each run a Ray task (default); local: a pool of threads "
                             "here")  # fmt: skip
    parser.add_argument("--address", default=None,
                        help="join this Ray cluster (default: a local Ray instance of "
                             "--workers CPUs)")  # fmt: skip
    parser.add_argument("--list", action="store_true", help="list the runs and stop")
    parser.set_defaults(func=campaign)


def campaign(args: argparse.Namespace) -> int:
    try:
        found = load(args.file)
    except CampaignError as exc:
        print(f"canloop campaign: {exc}", file=sys.stderr)
        return 2
    if args.workers < 1:
        print("canloop campaign: --workers must be at least 1", file=sys.stderr)
        return 2
    if args.list:
        for run in found.runs:
            print(run.key, " ".join(run.cli_arguments()))
        return 0
    out = args.out or Path("campaigns") / args.file.stem
    print(f"canloop campaign {args.file}: {len(found.runs)} runs of {found.scenario} "
          f"({found.clock} time) into {out}", flush=True)  # fmt: skip
    already = finished_count(out, found)
    if already:
        print(f"  {already} of {len(found.runs)} runs finished before: not run again")
    try:
        with CampaignProgress(len(found.runs), already) as show:
            rows = run_campaign(
                found,
                out,
                workers=args.workers,
                keep=args.keep,
                executor=args.executor,
                address=args.address,
                on_progress=show,
            )
    except KeyboardInterrupt:
        print(f"\ncanloop campaign: stopped; {out} holds the finished runs (rerun to go on)",
              file=sys.stderr)  # fmt: skip
        return 130
    passed = sum(1 for r in rows if r["passed"])
    print(f"{passed} of {len(rows)} runs passed; {out / 'campaign.md'}, {out / 'results.csv'}, "
          f"{out / 'results.parquet'}")  # fmt: skip
    return 0 if passed == len(rows) == len(found.runs) else 1
