"""The EPC's network side of the cloud plan: one HTTP/JSON exchange at a time with the
planner (through the bench's emulated cellular link), on the bench's clock.

Python's own ``urllib`` is the client: one POST at a time needs no more, and a blocking
call is what virtual time wants. Times here are the EPC's *run time* (seconds since the
bench's RUN, what the map's signal plans use). Every request carries it (``X-Bench-Time``),
so that the link (``bench.cloud_link``) judges it on the bench's clock, real or virtual.

- **Virtual time**: the exchange is made at once, inside the EPC's step (the bench's clock
  waits, as for a solve; the planner's compute takes no bus time). The link's verdict comes
  back in headers: ``X-Link-Deliver-At`` (the bus time the reply reaches the car) or
  ``X-Link-Lost``. The reply is held until the EPC's run time reaches that time, so the run is
  the same whatever the host's speed.
- **Real time**: the exchange runs on a worker thread; the link really delays it, and the
  reply counts when it has arrived.

A request not answered within ``timeout`` seconds of run time is given up: the EPC may then
ask again. A planner or link that cannot be reached is a lost exchange, never an exception
in the node's loop.
"""

from __future__ import annotations

import logging
import math
import threading
import urllib.error
import urllib.request
from dataclasses import dataclass

from ecu_firmware.epc.cloud_plan import SIGNATURE_HEADER

log = logging.getLogger(__name__)

TIME_HEADER = "X-Bench-Time"
DELIVER_HEADER = "X-Link-Deliver-At"
LOST_HEADER = "X-Link-Lost"


@dataclass(frozen=True)
class Reply:
    status: int  # HTTP status; 0: no answer (connection failed)
    body: bytes
    signature: str | None
    sent: float  # run time the request left


class CloudClient:
    def __init__(self, url: str, *, virtual: bool, timeout: float = 5.0) -> None:
        self.url = url.rstrip("/") + "/plan"
        self.virtual = virtual
        self.timeout = timeout
        self._pending: tuple[float, float, Reply | None] | None = None  # sent, deliver, reply
        self._lock = threading.Lock()
        self.sent = 0
        self.lost = 0
        self.unreachable = 0

    def busy(self, now: float) -> bool:
        """An exchange is under way (not yet delivered, not yet given up)."""
        with self._lock:
            if self._pending is None:
                return False
            sent, _deliver, _reply = self._pending
            if now - sent >= self.timeout:
                self._pending = None  # given up: the reply, if any comes, is dropped
                self.lost += 1
                return False
            return True

    def send(self, body: bytes, now: float) -> None:
        if self.busy(now):
            raise RuntimeError("one exchange at a time: the last one is still under way")
        self.sent += 1
        if self.virtual:
            reply, deliver = self._exchange(body, now)
            with self._lock:
                self._pending = (now, deliver, reply)
            return
        with self._lock:
            self._pending = (now, math.inf, None)
        threading.Thread(
            target=self._exchange_in_background, args=(body, now), daemon=True, name="cloud"
        ).start()

    def poll(self, now: float) -> Reply | None:
        """The reply, once it has reached the car."""
        with self._lock:
            if self._pending is None:
                return None
            _sent, deliver, reply = self._pending
            if reply is None or now < deliver:
                return None
            self._pending = None
            return reply

    def _exchange_in_background(self, body: bytes, now: float) -> None:
        reply, _deliver = self._exchange(body, now)
        with self._lock:
            if self._pending is not None and self._pending[0] == now and reply is not None:
                self._pending = (now, -math.inf, reply)  # arrived: deliver at the next poll

    def _exchange(self, body: bytes, now: float) -> tuple[Reply | None, float]:
        """(the reply or None if the link lost it, the run time it reaches the car)."""
        request = urllib.request.Request(
            self.url,
            data=body,
            method="POST",
            headers={"Content-Type": "application/json", TIME_HEADER: repr(now)},
        )
        try:
            with urllib.request.urlopen(request, timeout=self._wall_timeout()) as http:
                status, headers, data = http.status, http.headers, http.read()
        except urllib.error.HTTPError as exc:
            status, headers, data = exc.code, exc.headers, exc.read()
        except (urllib.error.URLError, OSError) as exc:
            self.unreachable += 1
            if self.unreachable == 1:
                log.warning("cloud planner unreachable at %s: %s", self.url, exc)
            return None, math.inf
        if headers.get(LOST_HEADER) is not None:
            return None, math.inf
        deliver = float(headers.get(DELIVER_HEADER, now)) if self.virtual else now
        return Reply(status, data, headers.get(SIGNATURE_HEADER), now), deliver

    def _wall_timeout(self) -> float:
        # Virtual time: the planner's wall-clock compute is not run time; allow it plenty.
        return 60.0 if self.virtual else self.timeout

    def stats(self) -> dict[str, int]:
        return {"sent": self.sent, "lost": self.lost, "unreachable": self.unreachable}
