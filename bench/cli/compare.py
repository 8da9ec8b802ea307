"""``canloop compare urban --seeds 1 2 3 --out DIR``: the eco-ACC against the baseline.

A campaign preset (bench.campaign.presets): for each seed, ``canloop run urban`` twice
through the same plant, traffic, signals and seed — ``--controller eco`` and ``--controller
baseline`` — as the runs of a campaign in DIR, with everything a campaign folder has
(``runs/<key>/``, results.csv and .parquet, campaign.md, the plots). Each run's folder is
also ``DIR/seed-<N>-<controller>`` (trace, summary.json, report.png, logs; its console
output ``DIR/seed-<N>-<controller>.console.log``), links into ``runs/``. Then
DIR/comparison.md and DIR/comparison.json: per seed energy per km, travel time, stops and
criteria; the averages; the relative energy saving and travel-time increase
(bench.analysis.comparison). Exit code 0 when every run was judged (the figures exist),
whatever they say; 1 otherwise; 2 for bad options.

Each run is a child ``canloop run`` process, on a local pool (default) or as Ray tasks
(``--executor ray``); ``--jobs 2`` runs two at once, each on its own embedded bus (named
after ``--bus canloop:NAME``); with virtual time the results do not depend on it. A rerun
into the same DIR runs only the runs that did not finish.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from bench.analysis.comparison import RunRow, compare, markdown, row_from_summary
from bench.campaign.presets import ComparedRun, compare_campaign
from bench.campaign.progress import CampaignProgress
from bench.campaign.runner import EXECUTORS, KEEP, check_bus, finished_count, run_campaign
from bench.cli.commands import add_command
from bench.harness.run import TRACES_DIR, new_run_dir
from bench.scenarios import SCENARIOS
from bench.scenarios.base import ScenarioOptionError
from canloop import DEFAULT_DBC
from canloop.busspec import DEFAULT_BUS_SPEC, BusSpecError, parse_bus_spec

# The catalogue's cases compare controllers per case instead: canloop catalogue --controller.
COMPARABLE = tuple(
    name
    for name, s in SCENARIOS.items()
    if any(o.name == "controller" for o in s.options) and not name.startswith("catalogue:")
)


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    parser = add_command(sub, "compare")
    parser.add_argument("scenario", choices=COMPARABLE)
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="folder (new, empty, or an earlier comparison's, which is resumed)",
    )
    parser.add_argument("--bus", default=DEFAULT_BUS_SPEC, help="bus spec (default %(default)s)")
    parser.add_argument("--dbc", default=str(DEFAULT_DBC))
    parser.add_argument("--clock", choices=("real", "virtual"), default="real")
    parser.add_argument("--signals", default=None, help="plan | events:FILE | events:sample")
    parser.add_argument(
        "--jobs",
        "--workers",
        type=int,
        default=1,
        help="runs at once (embedded bus only; default 1)",
    )
    parser.add_argument("--executor", choices=EXECUTORS, default="local",
                        help="local: a pool of threads here (default); ray: each run a Ray "
                             "task")  # fmt: skip
    parser.add_argument("--address", default=None, help="with --executor ray: join this cluster")
    parser.add_argument("--keep", choices=KEEP, default="all",
                        help="whose traces and logs to keep (default: every run's)")  # fmt: skip
    parser.add_argument("--duration", type=float, default=None, help="max seconds in RUN")
    parser.add_argument(
        "--cloud",
        choices=("on", "off"),
        default=None,
        help="the eco-ACC's runs with the cloud plan (on, urban's default) or the on-board eco "
        "cruise alone (off)",
    )
    parser.add_argument("--link", default=None, help="the cloud link (see canloop run --link)")
    parser.add_argument("--traffic", default=None, help="SUMO traffic volume multiplier")
    parser.add_argument(
        "--exec", choices=("process", "co-scheduled"), default=None, help="see canloop run --exec"
    )
    parser.set_defaults(func=run)


def _prepare(out: Path | None, scenario: str) -> Path:
    """The comparison's folder: new, empty, or an earlier one's (campaign.json), resumed."""
    if out is None:
        return new_run_dir(TRACES_DIR, f"compare-{scenario}")
    if out.exists() and any(out.iterdir()) and not (out / "campaign.json").is_file():
        raise FileExistsError(f"--out {out} exists and is not empty (nor a comparison's folder)")
    out.mkdir(parents=True, exist_ok=True)
    return out


def _link_run_folders(out: Path, compared: tuple[ComparedRun, ...]) -> None:
    """``seed-N-CONTROLLER`` and its ``.console.log``: links to the campaign's run folder and
    output, the names a comparison's runs have always had."""
    for c in compared:
        folder = f"runs/{c.run.key}"
        for name, target in (
            (c.name, f"{folder}/run"),
            (f"{c.name}.console.log", f"{folder}/output.txt"),
        ):
            link = out / name
            if link.is_symlink() or link.exists():
                link.unlink()
            link.symlink_to(target)


def _table_row(out: Path, c: ComparedRun) -> RunRow:
    summary_path = out / "runs" / c.run.key / "run" / "summary.json"
    summary: dict[str, Any] = {}
    if summary_path.is_file():
        summary = json.loads(summary_path.read_text())
    if not summary:
        summary = {"aborted": f"no summary.json; see {out / f'{c.name}.console.log'}"}
    return row_from_summary(summary, seed=c.seed, controller=c.controller, run_dir=out / c.name)


def run(args: argparse.Namespace) -> int:
    try:
        bus = parse_bus_spec(args.bus)
        if args.jobs < 1:
            raise ValueError(f"--jobs {args.jobs}: must be at least 1")
        check_bus(bus, executor=args.executor, workers=args.jobs)
        # Bad options fail here, once, not in every child run.
        campaign, compared = compare_campaign(
            args.scenario,
            args.seeds,
            clock=args.clock,
            duration=args.duration,
            execution=args.exec,
            options={
                "signals": args.signals,
                "cloud": args.cloud,
                "link": args.link,
                "traffic": args.traffic,
            },
            dbc=None if Path(args.dbc) == Path(DEFAULT_DBC) else Path(args.dbc).resolve(),
        )
        out = _prepare(args.out, args.scenario)
    except (BusSpecError, ScenarioOptionError, ValueError, FileExistsError) as exc:
        print(f"canloop compare: {exc}", file=sys.stderr)
        return 2
    print(
        f"canloop compare {args.scenario}: seeds {args.seeds}, eco and baseline, "
        f"{args.clock} time, {args.jobs} at a time ({args.executor}); output {out}",
        flush=True,
    )
    started = time.monotonic()
    _link_run_folders(out, compared)
    try:
        already = finished_count(out, campaign)
        if already:
            print(f"  {already} of {len(compared)} runs finished before: not run again")
        with CampaignProgress(len(compared), already) as show:
            rows = run_campaign(campaign, out, workers=args.jobs, keep=args.keep,
                                executor=args.executor, address=args.address,
                                on_progress=show, bus=bus)  # fmt: skip
    except KeyboardInterrupt:
        print(f"\ncanloop compare: stopped; rerun with --out {out} to go on", file=sys.stderr)
        return 130
    walls = {r["key"]: float(r["wall_s"]) for r in rows}
    table_rows = [_table_row(out, c) for c in compared]
    for row, c in zip(table_rows, compared, strict=True):
        state = "judged" if row.judged else f"NOT judged ({row.problem})"
        print(
            f"  seed {c.seed} {c.controller:<8} {walls.get(c.run.key, 0.0):6.1f} s wall  "
            f"{state}; {row.energy_wh_per_km:.1f} Wh/km, {row.travel_time_s:.1f} s, "
            f"{row.stops:.0f} stops"
        )
    comparison = compare(table_rows)
    record = {
        "scenario": args.scenario,
        "clock": args.clock,
        "signals": args.signals or "plan",
        "cloud": args.cloud or "on",
        "link": args.link,
        "traffic": args.traffic,
        "jobs": args.jobs,
        "executor": args.executor,
        "runs": {c.name: c.run.key for c in compared},
        "wall_seconds": {
            "total": time.monotonic() - started,
            **{c.name: walls[c.run.key] for c in compared if c.run.key in walls},
        },
        **comparison.as_dict(),
    }
    (out / "comparison.json").write_text(json.dumps(record, indent=2, default=str))
    text = markdown(
        comparison,
        title=f"canloop compare {args.scenario}: eco-ACC (cloud plan {args.cloud or 'on'}) vs "
        f"baseline, seeds "
        f"{' '.join(map(str, args.seeds))} ({args.clock} time)",
    )
    (out / "comparison.md").write_text(text)
    print("\n" + text)
    print(f"comparison {out / 'comparison.md'}\n           {out / 'comparison.json'}\n"
          f"campaign   {out / 'campaign.md'}")  # fmt: skip
    return 0 if comparison.all_judged else 1
