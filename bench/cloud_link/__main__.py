"""``python -m bench.cloud_link --upstream URL [--link SPEC] ...``: the link proxy process."""

from __future__ import annotations

import argparse
import asyncio
import sys
from pathlib import Path

from bench.cloud_link.model import LinkConfig, LinkConfigError, parse_link
from bench.cloud_link.proxy import LinkState, application
from canloop.lifeline import die_with_parent
from cloud.service import serve_app


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bench.cloud_link", description=__doc__)
    parser.add_argument("--upstream", required=True, help="the planner's URL")
    parser.add_argument("--link", default="", help="latency=S,jitter=S,loss=P,outage=T+D,tamper=1")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument(
        "--config", type=Path, default=None, help="the whole link as JSON (instead of --link)"
    )
    parser.add_argument("--clock", choices=("real", "virtual"), default="real")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=0)
    parser.add_argument("--ready-file", type=Path, default=None)
    parser.add_argument("--log", type=Path, default=None, help="exchanges, one JSON per line")
    args = parser.parse_args(argv)
    die_with_parent()  # started by a bench run: ends with it
    try:
        if args.config is not None:
            config = LinkConfig.from_json(args.config.read_text())
        else:
            config = parse_link(args.link, args.seed)
    except (LinkConfigError, OSError, ValueError, KeyError, TypeError) as exc:
        print(f"bench.cloud_link: {exc}", file=sys.stderr)
        return 2
    state = LinkState(config, args.upstream, args.log, virtual=args.clock == "virtual")
    asyncio.run(serve_app(application(state), args.host, args.port, args.ready_file))
    return 0


if __name__ == "__main__":
    sys.exit(main())
