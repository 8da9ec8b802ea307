"""``canloop planner``: the cloud's long-term eco-speed planner (cloud/, issue 18).

canloop planner serve --port 8400        # the HTTP/JSON service: POST /plan, GET /health
canloop planner plan request.json        # one plan, printed as JSON (no service)
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from bench.cli.commands import add_command
from canloop.lifeline import die_with_parent
from cloud.planner.dp import NoPlanError
from cloud.planner.request import RequestError
from cloud.service import answer, read_key, serve

DEFAULT_PORT = 8400


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = add_command(sub, "planner")
    verbs = parser.add_subparsers(dest="verb", required=True)
    serving = verbs.add_parser("serve", help="run the HTTP/JSON service")
    serving.add_argument("--host", default="127.0.0.1", help="address (default %(default)s)")
    serving.add_argument(
        "--port", type=int, default=DEFAULT_PORT, help="default %(default)s; 0: any free port"
    )
    serving.add_argument(
        "--key-file", type=Path, default=None, help="hex key the plans are signed with"
    )
    serving.add_argument(
        "--ready-file", type=Path, default=None, help="write the service's URL here once it listens"
    )
    serving.set_defaults(func=_serve)
    once = verbs.add_parser("plan", help="plan one request (a JSON file, - for stdin)")
    once.add_argument("request", help="the request (see cloud/planner/request.py)")
    once.set_defaults(func=_plan)


def _serve(args: argparse.Namespace) -> int:
    die_with_parent()  # started by a bench run (bench.cloud_link.services): ends with it
    key = b""
    if args.key_file is not None:
        try:
            key = read_key(args.key_file)
        except ValueError as exc:
            print(f"canloop planner: --key-file {exc}", file=sys.stderr)
            return 2
    else:
        print("canloop planner: no --key-file: plans go unsigned", file=sys.stderr)
    print(f"canloop planner: serving on http://{args.host}:{args.port}/plan", flush=True)
    serve(args.host, args.port, key=key, ready_file=args.ready_file)
    return 0


def _plan(args: argparse.Namespace) -> int:
    try:
        text = sys.stdin.read() if args.request == "-" else Path(args.request).read_text()
        raw = json.loads(text)
        reply = answer(raw)
    except OSError as exc:
        print(f"canloop planner: {args.request}: {exc.strerror}", file=sys.stderr)
        return 2
    except json.JSONDecodeError as exc:
        print(f"canloop planner: {args.request}: not JSON ({exc})", file=sys.stderr)
        return 2
    except (RequestError, NoPlanError) as exc:
        print(f"canloop planner: {args.request}: {exc}", file=sys.stderr)
        return 2
    json.dump(reply, sys.stdout, indent=1)
    print()
    return 0
