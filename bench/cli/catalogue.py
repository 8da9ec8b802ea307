"""``canloop catalogue``: list the standard longitudinal test cases, or run them all.

canloop catalogue                       the cases: remit, duration, sweep, source
canloop catalogue --run [--sweep]       every case (and, with --sweep, every swept
                                        value) in virtual time, each on its own bus;
                                        catalogue.md: case x criterion, measured values
canloop run catalogue:<case> [--param NAME=VALUE ...]   one case, any clock and bus
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from bench.catalogue.case import Case, case_names, case_path, load_case
from bench.catalogue.reference_driver import impact_speed_band
from bench.catalogue.xosc_export import export
from bench.cli.commands import add_command
from bench.harness.run import TRACES_DIR, new_run_dir
from bench.harness.scenario_run import JudgedRun, run_scenario
from bench.scenarios import SCENARIOS
from bench.scenarios.catalogue import CONTROLLERS, PREFIX
from canloop import DEFAULT_DBC
from canloop.com.matrix import Matrix


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    parser = add_command(sub, "catalogue")
    parser.add_argument("--run", action="store_true", help="run every case (virtual time)")
    parser.add_argument("--sweep", action="store_true", help="with --run: every swept value")
    parser.add_argument("--case", action="append", default=[], help="only this case (repeat)")
    parser.add_argument("--controller", choices=CONTROLLERS, default="eco")
    parser.add_argument("--out", type=Path, default=None, help="default traces/<time>-catalogue")
    parser.add_argument("--dbc", default=str(DEFAULT_DBC))
    parser.add_argument(
        "--export",
        type=Path,
        default=None,
        metavar="DIR",
        help="write each case as OpenSCENARIO (.xosc) with its OpenDRIVE road (.xodr) to DIR",
    )
    parser.set_defaults(func=main)


@dataclass(frozen=True)
class Variant:
    case: str
    params: dict[str, float]

    @property
    def label(self) -> str:
        values = ",".join(f"{k}={v:g}" for k, v in sorted(self.params.items()))
        return f"{self.case}[{values}]" if values else self.case


def variants(names: list[str], sweep: bool) -> Iterator[Variant]:
    for name in names:
        case = load_case(case_path(name))
        if not sweep or not case.sweep:
            yield Variant(name, {})
            continue
        keys = sorted(case.sweep)
        for values in itertools.product(*(case.sweep[k] for k in keys)):
            yield Variant(name, dict(zip(keys, values, strict=True)))


def listing(cases: list[Case]) -> str:
    lines = [f"{'case':28} {'remit':7} {'RUN s':>6}  sweep / source"]
    for case in cases:
        sweep = "; ".join(f"{k} {list(v)}" for k, v in case.sweep.items()) or "-"
        lines.append(f"{case.name:28} {case.remit:7} {case.duration:6.0f}  {sweep}")
        lines.append(f"{'':44}{case.source}")
    return "\n".join(lines)


def markdown(rows: list[tuple[Variant, JudgedRun, float]], controller: str) -> str:
    passed = sum(judged.passed for _, judged, _ in rows)
    out = [
        f"# canloop catalogue ({controller} controller, virtual time)",
        "",
        f"{passed} of {len(rows)} runs pass.",
        "",
        "| case | criterion | measured | limit | result |",
        "|---|---|---|---|---|",
    ]
    for variant, judged, _wall in rows:
        if not judged.result.ok:
            why = judged.result.aborted or "startup failed"
            out.append(f"| {variant.label} | the run itself | - | - | FAIL: {why} |")
            continue
        for name, (ok, measured, limit) in judged.verdicts.items():
            verdict = "pass" if ok else "FAIL"
            out.append(f"| {variant.label} | {name} | {measured:.3g} | {limit} | {verdict} |")
        impact_kmh = 3.6 * float(judged.metrics.get("impact_speed", 0.0))
        band = impact_speed_band(impact_kmh)
        out.append(f"| {variant.label} | impact speed band | {impact_kmh:.3g} km/h | - | {band} |")
    out += ["", "| case | wall s | folder | figure |", "|---|---|---|---|"]
    out += [
        f"| {v.label} | {wall:.1f} | {j.run_dir.name} | {figure_link(j)} |" for v, j, wall in rows
    ]
    return "\n".join(out) + "\n"


def figure_link(judged: JudgedRun) -> str:
    """A Markdown link to the run's report.png, relative to catalogue.md (beside the runs)."""
    figure = judged.run_dir / "report.png"
    return f"[report.png]({judged.run_dir.name}/report.png)" if figure.exists() else "-"


def main(args: argparse.Namespace) -> int:
    names = args.case or case_names()
    unknown = sorted(set(names) - set(case_names()))
    if unknown:
        print(f"canloop catalogue: no case {', '.join(unknown)}", file=sys.stderr)
        return 2
    if args.export is not None:
        for name in names:
            xosc_file, xodr_file = export(load_case(case_path(name)), args.export)
            print(f"{xosc_file}  {xodr_file.name}")
        return 0
    if not args.run:
        print(listing([load_case(case_path(n)) for n in names]))
        return 0
    matrix = Matrix.load(args.dbc)
    out = args.out or new_run_dir(TRACES_DIR, "catalogue")
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for variant in variants(names, args.sweep):
        params = ";".join(f"{k}={v:g}" for k, v in variant.params.items())
        scenario = SCENARIOS[f"{PREFIX}{variant.case}"].configure(
            {"param": params or None, "controller": args.controller}
        )
        folder = new_run_dir(out, variant.label.replace("[", "_").replace("]", ""))
        started = time.monotonic()
        judged = run_scenario(
            scenario,
            bus_spec=f"canloop:cat{uuid.uuid4().hex[:10]}",
            matrix=matrix,
            out=folder,
            clock="virtual",
        )
        wall = time.monotonic() - started
        rows.append((variant, judged, wall))
        print(
            f"  {'pass' if judged.passed else 'FAIL'}  {variant.label}  ({wall:.1f} s)", flush=True
        )
    (out / "catalogue.md").write_text(markdown(rows, args.controller))
    (out / "catalogue.json").write_text(
        json.dumps([j.summary() for _, j, _ in rows], indent=2, default=str)
    )
    print(f"catalogue {out / 'catalogue.md'}")
    return 0 if all(j.passed for _, j, _ in rows) else 1
