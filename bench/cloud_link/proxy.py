"""The link as an HTTP proxy between the EPC and the planner, on the bench's clock.

Why a proxy of ours and not Linux netem: netem delays packets on the kernel's clock, and a
virtual-time run must give the same bytes whatever the host's speed, so the link has to
follow the bench's virtual clock; and this machine's kernel has no netem outside the UML
guest. The proxy judges every message by the EPC's run time (``X-Bench-Time``) with the
seeded :class:`~bench.cloud_link.model.LinkConfig`:

- **virtual time**: it forwards at once and says in ``X-Link-Deliver-At`` when the reply
  reaches the car (sent + uplink + downlink), or ``X-Link-Lost``; the EPC holds the reply
  until then.
- **real time**: it really waits out the uplink before forwarding and the downlink before
  answering; a lost message is answered at once with ``X-Link-Lost`` (the EPC then waits
  out its timeout, as for a message that never came).

Every exchange is a line of ``exchanges.jsonl`` (run times, fates, the planner's status,
plan ID and compute time), so that a run is explainable from its recordings. ``tamper=1``
in the link spec adds one byte to every plan on the way (a man in the middle; the plan
still means the same): the EPC must refuse them.
"""

from __future__ import annotations

import asyncio
import json
import logging
from pathlib import Path
from typing import Any

import aiohttp
from aiohttp import web

from bench.cloud_link.model import DOWNLINK, UPLINK, LinkConfig
from cloud.service import SIGNATURE_HEADER
from ecu_firmware.epc.cloud_client import DELIVER_HEADER, LOST_HEADER, TIME_HEADER

log = logging.getLogger("bench.cloud_link")


class LinkState:
    def __init__(
        self, config: LinkConfig, upstream: str, log_path: Path | None, *, virtual: bool
    ) -> None:
        self.config = config
        self.upstream = upstream.rstrip("/") + "/plan"
        self.virtual = virtual
        self.index = 0
        self.log_file = log_path.open("a", buffering=1) if log_path is not None else None
        self.session: aiohttp.ClientSession | None = None

    def record(self, entry: dict[str, Any]) -> None:
        if self.log_file is not None:
            self.log_file.write(json.dumps(entry, sort_keys=True) + "\n")


STATE = web.AppKey("link", LinkState)


def _lost(entry: dict[str, Any], state: LinkState, where: str) -> web.Response:
    entry["lost"] = where
    state.record(entry)
    return web.Response(status=200, headers={LOST_HEADER: where})


async def _plan(http: web.Request) -> web.Response:
    state = http.app[STATE]
    try:
        sent = float(http.headers[TIME_HEADER])
    except (KeyError, ValueError):
        return web.json_response({"error": f"the link needs {TIME_HEADER}"}, status=400)
    index = state.index
    state.index += 1
    body = await http.read()
    entry: dict[str, Any] = {"exchange": index, "sent": sent}
    up = state.config.fate(index, UPLINK, sent)
    if up is None:
        return _lost(entry, state, "request")
    entry["uplink_s"] = round(up, 6)
    if not state.virtual:
        await asyncio.sleep(up)
    assert state.session is not None
    loop = asyncio.get_running_loop()
    started = loop.time()
    try:
        async with state.session.post(
            state.upstream, data=body, headers={"Content-Type": "application/json"}
        ) as reply:
            status, data = reply.status, await reply.read()
            signature = reply.headers.get(SIGNATURE_HEADER)
    except aiohttp.ClientError as exc:
        entry["planner_error"] = str(exc)
        return _lost(entry, state, "planner unreachable")
    entry.update(status=status, compute_wall_s=round(loop.time() - started, 3))
    if status == 200:
        try:
            entry["plan_id"] = json.loads(data)["plan_id"]
        except (ValueError, KeyError, TypeError):
            entry["plan_id"] = None
        if state.config.tamper:
            data = data.replace(b'"points": [[', b'"points":  [[', 1)  # one byte more
            entry["tampered"] = True
    arrived = sent + up
    down = state.config.fate(index, DOWNLINK, arrived)
    if down is None:
        return _lost(entry, state, "reply")
    entry.update(downlink_s=round(down, 6), delivered=round(arrived + down, 6))
    if not state.virtual:
        await asyncio.sleep(down)
    state.record(entry)
    headers = {DELIVER_HEADER: repr(arrived + down)}
    if signature is not None:
        headers[SIGNATURE_HEADER] = signature
    return web.Response(status=status, body=data, content_type="application/json",
                        headers=headers)  # fmt: skip


async def _open(app: web.Application) -> None:
    app[STATE].session = aiohttp.ClientSession(timeout=aiohttp.ClientTimeout(total=120))


async def _close(app: web.Application) -> None:
    state = app[STATE]
    if state.session is not None:
        await state.session.close()
    if state.log_file is not None:
        state.log_file.close()


def application(state: LinkState) -> web.Application:
    app = web.Application(client_max_size=1 << 20)
    app[STATE] = state
    app.router.add_post("/plan", _plan)
    app.on_startup.append(_open)
    app.on_cleanup.append(_close)
    return app
