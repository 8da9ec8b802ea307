"""The planner as a network service: HTTP/JSON, served with aiohttp.

    canloop planner serve --port 8400 --key-file plan.key   # POST /plan, GET /health
    curl -d @request.json http://127.0.0.1:8400/plan

Authenticity: with a key (``--key-file``, hex), every 200 reply carries
``X-Plan-Signature``, the hex HMAC-SHA256 of its body under that key, which the EPC shares
and checks; a planner is an attack surface too. Without a key replies go unsigned (the EPC
refuses them).

Why aiohttp: a well-kept asyncio HTTP server and client in one library (the EPC's client
side uses the same), with no framework around it; the planner is one route. A plan is
computed on a worker thread (numpy releases the GIL for most of it), so a slow plan does
not stop the service answering ``/health`` or refusing a bad request.

Replies: 200 with the plan; 400 with ``{"error": ...}`` naming the field for a request that
is not a plan request (not JSON, a missing or bad field); 422 when the request is fine but
no plan exists (the horizon is too short for the greens). The service never dies of a
request: anything else is a 500 with its message, and the service goes on.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import hmac
import json
import logging
import signal
import socket
import time
from pathlib import Path
from typing import Any

from aiohttp import web

from cloud.planner.dp import GRID, NoPlanError, Plan, plan
from cloud.planner.request import PlanRequest, RequestError, parse

log = logging.getLogger("cloud.planner")

PLANNER_VERSION = "dp-1"
VALIDITY_S = 30.0  # how long a plan stands before the EPC must have a new one
MAX_BODY = 1 << 20  # bytes: a corridor's request is a few kB
SIGNATURE_HEADER = "X-Plan-Signature"
KEY = web.AppKey("key", bytes)


def answer(raw: Any) -> dict[str, Any]:
    """The reply to one decoded request (the service's logic, without HTTP)."""
    request = parse(raw)
    started = time.perf_counter()
    found = plan(request)
    computed = time.perf_counter() - started
    return reply(request, found, raw, computed)


def reply(request: PlanRequest, found: Plan, raw: Any, computed: float) -> dict[str, Any]:
    t0 = request.state.time
    identity = json.dumps([PLANNER_VERSION, raw], sort_keys=True, default=str)
    return {
        "plan_id": hashlib.sha256(identity.encode()).hexdigest()[:16],
        "planner": PLANNER_VERSION,
        "valid_from": t0,
        "valid_until": t0 + VALIDITY_S,
        "computed_in_s": round(computed, 6),
        "energy_wh": round(found.energy / 3600.0, 3),
        "travel_time_s": round(float(found.times[-1]), 3),
        "signals_met": found.signals_met,
        "grid": {
            "step_m": GRID.step,
            "speed_step_mps": GRID.speed_step,
            "time_step_s": GRID.time_step,
        },
        "points": [
            [round(float(s), 3), round(t0 + float(t), 3), round(float(v), 3)]
            for s, t, v in zip(found.stations, found.times, found.speeds, strict=True)
        ],
    }


async def _plan(http: web.Request) -> web.Response:
    try:
        raw = await http.json(loads=json.loads)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        return _error(400, f"not JSON: {exc}")
    try:
        body = await asyncio.to_thread(answer, raw)
    except RequestError as exc:
        return _error(400, str(exc))
    except NoPlanError as exc:
        return _error(422, str(exc))
    except Exception as exc:  # never the end of the service
        log.exception("planner: request failed")
        return _error(500, f"{type(exc).__name__}: {exc}")
    log.info("plan %s in %.3f s", body["plan_id"], body["computed_in_s"])
    data = json.dumps(body).encode()
    headers = {}
    key = http.app[KEY]
    if key:
        headers[SIGNATURE_HEADER] = hmac.new(key, data, hashlib.sha256).hexdigest()
    return web.Response(body=data, content_type="application/json", headers=headers)


async def _health(_http: web.Request) -> web.Response:
    return web.json_response({"ok": True, "planner": PLANNER_VERSION})


def _error(status: int, message: str) -> web.Response:
    return web.json_response({"error": message}, status=status)


def application(key: bytes = b"") -> web.Application:
    app = web.Application(client_max_size=MAX_BODY)
    app[KEY] = key
    app.router.add_post("/plan", _plan)
    app.router.add_get("/health", _health)
    return app


def read_key(path: Path) -> bytes:
    """The hex key on the file's first line (ValueError naming the file when it is not)."""
    try:
        return bytes.fromhex(path.read_text().strip())
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: want a hex key ({exc})") from None


def serve(host: str, port: int, *, key: bytes = b"", ready_file: Path | None = None) -> None:
    """Run the service until interrupted (Ctrl-C / SIGTERM)."""
    asyncio.run(serve_app(application(key), host, port, ready_file))


async def serve_app(
    app: web.Application, host: str, port: int, ready_file: Path | None = None
) -> None:
    """Serve ``app`` on ``host:port`` (0: any free port) until SIGINT or SIGTERM; once it
    listens, its URL is written to ``ready_file`` (atomically: whoever waits for the file
    reads a whole line)."""
    runner = web.AppRunner(app, access_log=None)
    await runner.setup()
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, port))
    site = web.SockSite(runner, sock)
    await site.start()
    url = f"http://{host}:{sock.getsockname()[1]}"
    if ready_file is not None:
        partial = ready_file.with_name(ready_file.name + ".partial")
        partial.write_text(url + "\n")
        partial.replace(ready_file)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, stop.set)
    try:
        await stop.wait()
    finally:
        await runner.cleanup()
