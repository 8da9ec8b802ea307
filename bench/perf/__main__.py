"""``make bench``: every benchmark suite, each figure against its same-run baseline.

python -m bench.perf [--quick] [--suite NAME ...] [--out reports/bench.json]

``--suite diag`` (repeatable) runs only the suites named, e.g. the diagnostics figures alone.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bench.perf import (
    bus_suite,
    busload_suite,
    campaign_suite,
    com_suite,
    diag_suite,
    kernel_can_suite,
    mpc_suite,
    planner_suite,
    plant_suite,
    trace_suite,
    virtual_suite,
    write_suite,
)
from bench.perf.report import format_table, write_json

SUITES = {
    "bus": bus_suite,
    "busload": busload_suite,
    "campaign": campaign_suite,
    "com": com_suite,
    "diag": diag_suite,
    "kcan": kernel_can_suite,
    "mpc": mpc_suite,
    "plant": plant_suite,
    "planner": planner_suite,
    "trace": trace_suite,
    "vtime": virtual_suite,
    "write": write_suite,
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.perf", description=__doc__)
    parser.add_argument("--quick", action="store_true", help="smaller sizes (a smoke run)")
    parser.add_argument("--suite", choices=sorted(SUITES), action="append")
    parser.add_argument("--out", type=Path, default=Path("reports/bench.json"))
    args = parser.parse_args(argv)
    rows = []
    details = {}
    for name in args.suite or sorted(SUITES):
        print(f"running suite {name} ...", flush=True)
        suite_rows, suite_details = SUITES[name].run(quick=args.quick)
        rows += suite_rows
        details[name] = suite_details
    print()
    print(format_table(rows))
    write_json(rows, args.out, {"details": details})
    print(f"\nJSON: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
