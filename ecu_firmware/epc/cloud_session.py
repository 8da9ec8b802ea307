"""The EPC's cloud plan, step by step: ask when a plan is needed, take up what arrives,
and say on CAN what the MAB should track (EPC_CloudPlan). The rules are the pure functions
of :mod:`ecu_firmware.epc.cloud_plan`; the exchange is :mod:`ecu_firmware.epc.cloud_client`.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, replace

from ecu_firmware.epc.cloud_client import CloudClient, Reply
from ecu_firmware.epc.cloud_plan import (
    CloudConfig,
    CloudMap,
    CloudPlan,
    PlanRejectedError,
    PlanState,
    accept_plan,
    plan_reference,
    plan_request,
    replan_reason,
    spat_corrected,
)
from ecu_firmware.epc.spat import MovementEvent, green_intervals

log = logging.getLogger(__name__)

MIN_INTERVAL = 5.0  # s of run time between two requests (a car stuck in a queue keeps
# deviating from any free-road plan; asking every step would not help it)


@dataclass(frozen=True)
class CloudOutput:
    """What EPC_CloudPlan carries."""

    valid: bool
    speed: float = 0.0  # m/s the MAB is asked to track
    behind: float = 0.0  # m behind the plan's ghost car (negative: ahead)
    age: float = 0.0  # s since the plan's start
    state: PlanState = PlanState.OFF
    plan_id: int = 0  # low 6 bits of the plan ID


CLOUD_OFF = CloudOutput(False)


class CloudSession:
    def __init__(
        self, cloud_map: CloudMap, key: bytes, client: CloudClient, config: CloudConfig
    ) -> None:
        self.map = cloud_map
        self.key = key
        self.client = client
        self.config = config
        self.plan: CloudPlan | None = None
        self.state = PlanState.WAITING
        self.last_sent = -float("inf")
        self.counts = {"plans": 0, "rejected": 0, "errors": 0, "spat_corrections": 0}
        self.reasons: dict[str, int] = {}
        self._spat_changed = False

    def step(
        self,
        run_time: float | None,
        station: float | None,
        speed: float | None,
        spat: list[MovementEvent] | None = None,
    ) -> CloudOutput:
        if run_time is None or station is None or speed is None:
            return CloudOutput(False, state=self.state)  # before RUN, or no position
        self._take_up(self.client.poll(run_time), run_time)
        if spat:
            self._check_spat(spat, run_time)
        plan = self.plan
        if plan is not None and run_time >= plan.valid_until:
            self.plan, self.state = None, PlanState.STALE
            plan = None
        if plan is not None and station >= plan.end:
            self.state = PlanState.DONE
            return CloudOutput(False, state=self.state)
        self._ask_if_needed(plan, run_time, station, speed)
        if plan is None:
            return CloudOutput(False, state=self.state)
        reference, behind = plan_reference(plan, station=station, now=run_time, config=self.config)
        return CloudOutput(
            True,
            reference,
            behind,
            run_time - float(plan.times[0]),
            PlanState.TRACKING,
            int(plan.plan_id, 16) % 64,
        )

    def _take_up(self, reply: Reply | None, run_time: float) -> None:
        if reply is None:
            return
        if reply.status != 200:
            self.counts["errors"] += 1
            log.warning("cloud planner answered %d: %s", reply.status, reply.body[:200])
            return
        try:
            plan = accept_plan(reply.body, reply.signature, self.key, run_time, self.config)
        except PlanRejectedError as exc:
            self.counts["rejected"] += 1
            self.state = PlanState.REJECTED
            log.warning("cloud plan rejected: %s", exc)
            return
        self.plan = plan
        self.state = PlanState.TRACKING
        self.counts["plans"] += 1

    def _check_spat(self, spat: list[MovementEvent], run_time: float) -> None:
        """The next signal's live SPaT against the map: where its greens differ, the map
        takes them and the plan is asked for again."""
        ident = spat[0].intersection_id
        if any(e.intersection_id != ident for e in spat):
            return
        greens = [
            (run_time + start if start > 0.0 else None,
             run_time + onset if math.isfinite(onset) else None)
            for start, onset, _red in green_intervals(spat)
            if onset > 0.0
        ]  # fmt: skip
        signals = list(self.map.signals)
        for k, signal in enumerate(signals):
            if signal.id != ident:
                continue
            corrected = spat_corrected(signal, greens, self.config)
            if corrected is not None:
                signals[k] = corrected
                self.map = replace(self.map, signals=tuple(signals))
                self.counts["spat_corrections"] += 1
                self._spat_changed = True
            return

    def _ask_if_needed(
        self, plan: CloudPlan | None, run_time: float, station: float, speed: float
    ) -> None:
        if self.client.busy(run_time) or run_time - self.last_sent < MIN_INTERVAL:
            return
        if station >= self.map.length - 1.0:
            return
        reason = replan_reason(plan, station=station, now=run_time, config=self.config)
        if reason is None and self._spat_changed:
            reason = "spat"
        if reason is None:
            return
        self._spat_changed = False
        request = plan_request(
            self.map, station=station, speed=speed, now=run_time, config=self.config
        )
        self.reasons[reason.split()[0]] = self.reasons.get(reason.split()[0], 0) + 1
        self.last_sent = run_time
        self.client.send(json.dumps(request).encode(), run_time)

    def diagnostic_checks(self) -> dict[str, bool]:
        """This step's results for the EPC's fault memory (True = failed): the last reply
        refused; the plan expired with none to follow it."""
        return {
            "cloud:rejected": self.state == PlanState.REJECTED,
            "cloud:stale": self.state == PlanState.STALE,
        }

    def stats(self) -> dict[str, object]:
        return {**self.counts, "requests": self.reasons, "link": self.client.stats()}
