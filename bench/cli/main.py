"""``canloop`` command line: one module per subcommand, each adding its own parser."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

from bench.cli import (
    campaign,
    catalogue,
    compare,
    convert,
    dbc,
    diag,
    hub,
    keys,
    planner,
    process_replay,
    record,
    replay,
    report,
    restbus,
    run,
    stats,
)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="canloop", description="CAN-first ECU bench")
    parser.add_argument("--log-level", default="WARNING")
    sub = parser.add_subparsers(dest="command", required=True)
    for module in (
        run,
        catalogue,
        campaign,
        compare,
        restbus,
        stats,
        convert,
        record,
        replay,
        process_replay,
        report,
        dbc,
        diag,
        hub,
        keys,
        planner,
    ):
        module.add_parser(sub)
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(),
        stream=sys.stderr,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
