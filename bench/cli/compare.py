"""``canloop compare urban --seeds 1 2 3 --out DIR``: the eco-ACC against the baseline.

For each seed, ``canloop run urban`` twice through the same plant, traffic, signals and seed
— ``--controller eco`` and ``--controller baseline`` — each into its own folder
``DIR/seed-<N>-<controller>`` (trace, summary.json, report.png, logs; console output in
``DIR/seed-<N>-<controller>.console.log``). Then DIR/comparison.md and DIR/comparison.json:
per seed energy per km, travel time, stops and criteria; the averages; the relative energy
saving and travel-time increase (bench.analysis.comparison). Exit code 0 when every run was judged
(the figures exist), whatever they say; 1 otherwise; 2 for bad options.

Each run is a child ``canloop run`` process. ``--jobs 2`` runs two at once, each on its own
embedded bus (``--bus canloop:NAME`` → ``canloop:NAME-<seed>-<controller>``); with virtual
time the results do not depend on it.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from bench.analysis.comparison import BASELINE, ECO, RunRow, compare, markdown, row_from_summary
from bench.harness.run import TRACES_DIR, new_run_dir
from bench.scenarios import SCENARIOS
from canloop import DEFAULT_DBC
from canloop.busspec import DEFAULT_BUS_SPEC, BusSpec, BusSpecError, parse_bus_spec

# The catalogue's cases compare controllers per case instead: canloop catalogue --controller.
COMPARABLE = tuple(
    name
    for name, s in SCENARIOS.items()
    if any(o.name == "controller" for o in s.options) and not name.startswith("catalogue:")
)


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    parser = sub.add_parser(
        "compare", help="eco-ACC against the baseline controller over several seeds"
    )
    parser.add_argument("scenario", choices=COMPARABLE)
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument(
        "--out", type=Path, default=None, help="folder (must not exist or be empty)"
    )
    parser.add_argument("--bus", default=DEFAULT_BUS_SPEC, help="bus spec (default %(default)s)")
    parser.add_argument("--dbc", default=str(DEFAULT_DBC))
    parser.add_argument("--clock", choices=("real", "virtual"), default="real")
    parser.add_argument("--signals", default=None, help="plan | events:FILE | events:sample")
    parser.add_argument(
        "--jobs", type=int, default=1, help="runs at once (embedded bus only; default 1)"
    )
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


@dataclass(frozen=True)
class PlannedRun:
    seed: int
    controller: str
    folder: Path
    bus: str

    @property
    def console(self) -> Path:
        """The child's console output, next to its run folder (which must start empty)."""
        return self.folder.with_name(f"{self.folder.name}.console.log")


def plan_runs(seeds: list[int], out: Path, bus: BusSpec, *, parallel: bool) -> list[PlannedRun]:
    """Eco then baseline for each seed; own bus names only when runs overlap."""
    planned = []
    for seed in seeds:
        for controller in (ECO, BASELINE):
            spec = bus
            if parallel:
                spec = BusSpec(bus.interface, f"{bus.channel}-{seed}-{controller}", bus.options)
            planned.append(
                PlannedRun(seed, controller, out / f"seed-{seed}-{controller}", str(spec))
            )
    return planned


def _command(args: argparse.Namespace, planned: PlannedRun) -> list[str]:
    command = [
        sys.executable, "-m", "bench.cli", "run", args.scenario,
        "--out", str(planned.folder),
        "--seed", str(planned.seed),
        "--controller", planned.controller,
        "--clock", args.clock,
        "--bus", planned.bus,
        "--dbc", args.dbc,
    ]  # fmt: skip
    if args.signals is not None:
        command += ["--signals", args.signals]
    if args.duration is not None:
        command += ["--duration", str(args.duration)]
    for option in ("traffic", "exec"):
        if getattr(args, option) is not None:
            command += [f"--{option}", getattr(args, option)]
    if planned.controller == ECO:
        for option in ("cloud", "link"):
            if getattr(args, option) is not None:
                command += [f"--{option}", getattr(args, option)]
    elif any(o.name == "cloud" for o in SCENARIOS[args.scenario].options):
        command += ["--cloud", "off"]  # the baseline's IDM takes no plan: no planner for it
    return command


def _execute(args: argparse.Namespace, planned: PlannedRun) -> tuple[RunRow, float]:
    started = time.monotonic()
    with planned.console.open("w") as console:
        subprocess.run(
            _command(args, planned),
            stdout=console,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            check=False,
        )
    wall = time.monotonic() - started
    summary_path = planned.folder / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    if not summary:
        summary = {"aborted": f"no summary.json; see {planned.console}"}
    row = row_from_summary(
        summary, seed=planned.seed, controller=planned.controller, run_dir=planned.folder
    )
    return row, wall


def _prepare(out: Path | None, scenario: str) -> Path:
    if out is None:
        return new_run_dir(TRACES_DIR, f"compare-{scenario}")
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"--out {out} exists and is not empty")
    out.mkdir(parents=True, exist_ok=True)
    return out


def run(args: argparse.Namespace) -> int:
    try:
        bus = parse_bus_spec(args.bus)
        if args.jobs < 1:
            raise ValueError(f"--jobs {args.jobs}: must be at least 1")
        if args.jobs > 1 and not bus.is_embedded:
            raise ValueError(f"--jobs {args.jobs}: parallel runs need the embedded bus, not {bus}")
        if len(set(args.seeds)) != len(args.seeds):
            raise ValueError(f"--seeds {args.seeds}: each seed once")
        # Bad options fail here, once, not in every child run.
        SCENARIOS[args.scenario].configure(
            {
                "signals": args.signals,
                "cloud": args.cloud,
                "link": args.link,
                "traffic": args.traffic,
            }
        )
        out = _prepare(args.out, args.scenario)
    except (BusSpecError, ValueError, FileExistsError) as exc:
        print(f"canloop compare: {exc}", file=sys.stderr)
        return 2
    planned = plan_runs(args.seeds, out, bus, parallel=args.jobs > 1)
    print(
        f"canloop compare {args.scenario}: seeds {args.seeds}, eco and baseline, "
        f"{args.clock} time, {args.jobs} at a time; output {out}",
        flush=True,
    )
    started = time.monotonic()
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        results = list(pool.map(lambda p: _execute(args, p), planned))
    for (row, wall), p in zip(results, planned, strict=True):
        state = "judged" if row.judged else f"NOT judged ({row.problem})"
        print(
            f"  seed {p.seed} {p.controller:<8} {wall:6.1f} s wall  {state}; "
            f"{row.energy_wh_per_km:.1f} Wh/km, {row.travel_time_s:.1f} s, {row.stops:.0f} stops"
        )
    comparison = compare([row for row, _wall in results])
    walls = {
        f"seed-{p.seed}-{p.controller}": w for (_r, w), p in zip(results, planned, strict=True)
    }
    record = {
        "scenario": args.scenario,
        "clock": args.clock,
        "signals": args.signals or "plan",
        "cloud": args.cloud or "on",
        "link": args.link,
        "traffic": args.traffic,
        "jobs": args.jobs,
        "wall_seconds": {"total": time.monotonic() - started, **walls},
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
    print(f"comparison {out / 'comparison.md'}\n           {out / 'comparison.json'}")
    return 0 if comparison.all_judged else 1
