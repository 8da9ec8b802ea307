"""``canloop planner``: the cloud's long-term eco-speed planner (cloud/, issue 18).

canloop planner serve --port 8400        # the HTTP/JSON service: POST /plan, GET /health
canloop planner plan request.json        # one plan, printed as JSON (no service)
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from cloud.planner.dp import NoPlanError
from cloud.planner.request import RequestError
from cloud.service import answer, serve

DEFAULT_PORT = 8400


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = sub.add_parser("planner", help="the cloud planner: serve it, or plan one request")
    verbs = parser.add_subparsers(dest="verb", required=True)
    serving = verbs.add_parser("serve", help="run the HTTP/JSON service")
    serving.add_argument("--host", default="127.0.0.1", help="address (default %(default)s)")
    serving.add_argument("--port", type=int, default=DEFAULT_PORT, help="default %(default)s")
    serving.set_defaults(func=_serve)
    once = verbs.add_parser("plan", help="plan one request (a JSON file, - for stdin)")
    once.add_argument("request", help="the request (see cloud/planner/request.py)")
    once.set_defaults(func=_plan)


def _serve(args: argparse.Namespace) -> int:
    print(f"canloop planner: serving on http://{args.host}:{args.port}/plan", flush=True)
    serve(args.host, args.port)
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
