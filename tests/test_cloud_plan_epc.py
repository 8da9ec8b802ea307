"""The EPC's side of the cloud plan (ecu_firmware/epc/cloud_plan.py): the ghost car, the
reference it gives the MAB, when to replan, what a reply must be to count, and that the
requests it builds are what the planner accepts (cloud/planner/request.py, the contract)."""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cloud.planner.request import parse
from ecu_firmware.epc.cloud_client import Reply
from ecu_firmware.epc.cloud_plan import (
    CloudConfig,
    CloudMap,
    CloudMapError,
    CloudPlan,
    PlanRejectedError,
    Signal,
    accept_plan,
    ghost,
    plan_reference,
    plan_request,
    replan_reason,
    sign,
    spat_corrected,
)
from ecu_firmware.epc.cloud_session import CloudSession
from ecu_firmware.epc.spat import MovementEvent, SignalState

KEY = bytes(range(32))
CONFIG = CloudConfig()


def make_plan(stations, times, speeds, *, valid_until=100.0) -> CloudPlan:
    return CloudPlan(
        "00ff", valid_until, np.asarray(stations, float), np.asarray(times, float),
        np.asarray(speeds, float),
    )  # fmt: skip


def reply_body(points, *, valid_from=10.0, plan_id="0123456789abcdef") -> bytes:
    return json.dumps(
        {"plan_id": plan_id, "valid_from": valid_from, "valid_until": valid_from + 30,
         "points": points}
    ).encode()  # fmt: skip


# -- the ghost car ---------------------------------------------------------------------------
def test_ghost_moves_at_constant_acceleration_between_stations():
    # 0 -> 20 m from 8 to 12 m/s takes 2 s (mean 10 m/s): accel 2 m/s²
    plan = make_plan([0, 20], [0, 2], [8, 12])
    assert ghost(plan, 1.0) == pytest.approx((8 * 1 + 0.5 * 2 * 1, 10.0))
    assert ghost(plan, -5.0) == (0.0, 8.0)  # before the plan: at its start
    assert ghost(plan, 50.0) == (20.0, 12.0)  # after it: at its end


def test_ghost_stands_at_a_line_until_the_plan_leaves_it():
    # 0 -> 20 m from 10 to 0 m/s takes 4 s, then it stands until t = 30 (the green)
    plan = make_plan([0, 20, 40], [0, 30, 34], [10, 0, 10])
    assert ghost(plan, 4.0) == pytest.approx((20.0, 0.0))
    assert ghost(plan, 29.9) == pytest.approx((20.0, 0.0))
    station, speed = ghost(plan, 32.0)  # leaving: 0 -> 10 m/s over 20 m takes 4 s
    assert station == pytest.approx(20.0 + 0.5 * 2.5 * 4.0) and speed == pytest.approx(5.0)


@settings(max_examples=60, deadline=None)
@given(
    speeds=st.lists(st.integers(0, 15), min_size=2, max_size=12),
    wait=st.floats(0, 20),
    probes=st.lists(st.floats(-5, 200), min_size=2, max_size=20),
)
def test_ghost_never_goes_back_and_stays_on_the_plan(speeds, wait, probes):
    speeds = [float(v) for v in speeds]
    speeds = [v if i == 0 or v + speeds[i - 1] > 0 else 1.0 for i, v in enumerate(speeds)]
    stations = 20.0 * np.arange(len(speeds))
    times = [0.0]
    for k in range(1, len(speeds)):
        times.append(
            times[-1] + 40.0 / (speeds[k - 1] + speeds[k]) + (wait if speeds[k] == 0 else 0)
        )
    plan = make_plan(stations, times, speeds)
    found = [ghost(plan, t) for t in sorted(probes)]
    positions = [s for s, _ in found]
    assert all(b >= a - 1e-9 for a, b in itertools.pairwise(positions))
    assert all(stations[0] - 1e-9 <= s <= stations[-1] + 1e-9 for s in positions)
    assert all(min(speeds) - 1e-9 <= v <= max(speeds) + 1e-9 for _, v in found)


def test_the_reference_catches_up_gently_and_waits_when_ahead():
    plan = make_plan([0, 1000], [0, 100], [10, 10])
    # at t = 50 the ghost is at 500 m
    assert plan_reference(plan, station=490, now=50, config=CONFIG) == pytest.approx((12.0, 10.0))
    assert plan_reference(plan, station=505, now=50, config=CONFIG) == pytest.approx((9.0, -5.0))
    assert plan_reference(plan, station=400, now=50, config=CONFIG)[0] == pytest.approx(12.0)
    assert plan_reference(plan, station=600, now=50, config=CONFIG)[0] == pytest.approx(8.0)


def test_replan_reasons():
    plan = make_plan([0, 1000], [0, 100], [10, 10], valid_until=60.0)
    assert replan_reason(None, station=0, now=0, config=CONFIG) == "no plan"
    assert replan_reason(plan, station=300, now=30, config=CONFIG) is None
    assert replan_reason(plan, station=550, now=56, config=CONFIG) == "expiring"
    assert replan_reason(plan, station=260, now=30, config=CONFIG) == "deviation +40 m"
    assert replan_reason(plan, station=1000, now=59, config=CONFIG) is None  # done


# -- what counts as a plan -------------------------------------------------------------------
POINTS = [[0, 10.0, 0], [20, 14.0, 10], [40, 16.0, 10]]


def test_a_signed_plan_is_accepted():
    body = reply_body(POINTS)
    plan = accept_plan(body, sign(body, KEY), KEY, 10.5, CONFIG)
    assert plan.plan_id == "0123456789abcdef" and plan.valid_until == 40.0
    assert plan.stations.tolist() == [0, 20, 40] and plan.speeds.tolist() == [0, 10, 10]


@pytest.mark.parametrize(
    ("body", "signature", "why"),
    [
        (reply_body(POINTS), None, "signature"),
        (reply_body(POINTS), sign(reply_body(POINTS), b"another key"), "signature"),
        (reply_body(POINTS).replace(b"10]", b"11]", 1), sign(reply_body(POINTS), KEY), "signature"),
        (b"not json", sign(b"not json", KEY), "not a plan"),
        (reply_body([[0, 10, 0], [0, 11, 5]]), None, "stations must rise"),
        (reply_body([[0, 10, 0], [20, 9, 5]]), None, "times not fall"),
        (reply_body([[0, 10, 0], [20, 11, -1]]), None, "speeds >= 0"),
        (reply_body([[0, 10, 0]]), None, "stations must rise"),
        (reply_body(POINTS, plan_id="zz"), None, "not a plan"),
        (reply_body(POINTS, valid_from=2.0), None, "plan starts at 2.0 s"),
    ],
)
def test_what_is_not_a_plan_is_refused(body, signature, why):
    if signature is None and why != "signature":
        signature = sign(body, KEY)
    with pytest.raises(PlanRejectedError, match=why):
        accept_plan(body, signature, KEY, 10.5, CONFIG)


# -- the request ---------------------------------------------------------------------------
MAP = CloudMap(
    {"length": 1000.0, "speed_limit": 15.0},
    (
        Signal(1, 200.0, ((0.0, 30.0), (60.0, 90.0), (120.0, 150.0))),
        Signal(2, 600.0, ((10.0, 40.0), (70.0, 100.0))),
    ),
)


def test_the_request_is_what_the_planner_accepts():
    config = CloudConfig(queue_clearance=12.0)
    request = plan_request(MAP, station=250.0, speed=8.0, now=65.0, config=config)
    parsed = parse(request)
    assert parsed.state.station == 250.0 and parsed.state.speed == 8.0
    # signal 1 is behind the car; signal 2's first green is over, its next one shifted to
    # the request's time and opened queue_clearance (12 s) late
    assert [s.id for s in parsed.signals] == [2]
    assert parsed.signals[0].greens == ((17.0, 35.0),)


def test_a_window_shorter_than_the_queue_clearance_is_left_out():
    cloud_map = CloudMap(
        {"length": 500.0, "speed_limit": 15.0}, (Signal(1, 300.0, ((0, 10), (50, 90))),)
    )
    config = CloudConfig(queue_clearance=12.0)
    request = plan_request(cloud_map, station=0.0, speed=0.0, now=0.0, config=config)
    assert request["signals"][0]["greens"] == [[62.0, 90.0]]


def test_the_maps_own_queue_clearance_wins(tmp_path):
    path = tmp_path / "map.json"
    path.write_text(
        '{"route": {"length": 500, "speed_limit": 15}, "signals": ['
        '{"id": 1, "station": 300, "greens": [[0, 30], [50, 90]], "queue_clearance": 3.5},'
        '{"id": 2, "station": 400, "greens": [[0, 30], [50, 90]]}]}'
    )
    cloud_map = CloudMap.load(path)
    request = plan_request(cloud_map, station=0.0, speed=0.0, now=0.0, config=CloudConfig())
    first, second = request["signals"]
    assert first["greens"] == [[3.5, 30.0], [53.5, 90.0]]
    assert second["greens"] == [[6.0, 30.0], [56.0, 90.0]]  # CloudConfig's default


def test_a_bad_map_names_the_file(tmp_path):
    path = tmp_path / "map.json"
    path.write_text('{"route": {"length": 100}, "signals": [{"id": 1}]}')
    with pytest.raises(CloudMapError, match=r"--cloud-map .*map.json: want"):
        CloudMap.load(path)
    path.write_text("{")
    with pytest.raises(CloudMapError, match=r"map\.json"):
        CloudMap.load(path)


def test_nothing_here_is_nan():
    plan = make_plan([0, 20], [0, 2], [0, 20])
    assert all(math.isfinite(x) for x in ghost(plan, 1.0))


# -- the live SPaT against the map ----------------------------------------------------------
SIGNAL = Signal(1, 300.0, ((0.0, 30.0), (60.0, 90.0), (120.0, 150.0)))


def test_a_spat_that_agrees_with_the_map_changes_nothing():
    # green now until 29.6 s (rounding, age), the next from 60.4 to 90: within 1 s
    assert spat_corrected(SIGNAL, [(None, 29.6), (60.4, 90.0)], CONFIG) is None
    assert spat_corrected(SIGNAL, [(60.0, None)], CONFIG) is None  # its end unknown


def test_a_later_green_moves_the_maps_window():
    corrected = spat_corrected(SIGNAL, [(65.0, 95.0)], CONFIG)
    assert corrected is not None
    assert corrected.greens == ((0.0, 30.0), (65.0, 95.0), (120.0, 150.0))
    # a green that ends early, seen while it lasts: the start stays the map's
    shorter = spat_corrected(SIGNAL, [(None, 80.0)], CONFIG)
    assert shorter is not None and shorter.greens[1] == (60.0, 80.0)


def test_a_green_where_the_map_has_red_is_added():
    corrected = spat_corrected(SIGNAL, [(35.0, 50.0)], CONFIG)
    assert corrected is not None and (35.0, 50.0) in corrected.greens
    assert spat_corrected(SIGNAL, [(35.0, None)], CONFIG) is None  # too little known


class _Planner:
    """A client whose planner answers every request at once with one signed plan."""

    def __init__(self) -> None:
        self.bodies: list[bytes] = []
        self._reply: Reply | None = None

    def busy(self, now: float) -> bool:
        return False

    def poll(self, now: float) -> Reply | None:
        reply, self._reply = self._reply, None
        return reply

    def send(self, body: bytes, now: float) -> None:
        self.bodies.append(body)
        plan = reply_body([[0, now, 5.0], [600, now + 120, 5.0]], valid_from=now)
        self._reply = Reply(200, plan, sign(plan, KEY), now)

    def stats(self) -> dict[str, int]:
        return {}


def test_the_session_asks_again_with_the_spats_green():
    client = _Planner()
    cloud_map = CloudMap({"length": 600.0, "speed_limit": 15.0}, (SIGNAL,))
    config = CloudConfig(queue_clearance=0.0)
    session = CloudSession(cloud_map, KEY, client, config)  # type: ignore[arg-type]
    session.step(10.0, 0.0, 5.0)  # no plan: asks
    assert session.step(10.1, 0.5, 5.0).valid  # the plan arrived: tracked
    # red now for 55 s, then green for 30 s: the map said green from 60 to 90
    spat = [
        MovementEvent(SignalState.RED, 1, 290.0, 55.0, 55.0, 55.0),
        MovementEvent(SignalState.GREEN, 1, 290.0, 85.0, 85.0, 85.0),
        MovementEvent(SignalState.YELLOW, 1, 290.0, 88.0, 88.0, 88.0),
    ]
    session.step(16.0, 30.0, 5.0, spat)
    assert session.counts["spat_corrections"] == 1
    assert session.reasons == {"no": 1, "spat": 1} and len(client.bodies) == 2
    sent = json.loads(client.bodies[-1])["signals"][0]["greens"]
    assert sent == [[0.0, 14.0], [55.0, 85.0], [104.0, 134.0]]  # from 71 to 101 s, run time
    assert session.step(16.1, 0.5, 5.0).valid  # the new plan taken up
    aged = [replace(e, age=5.0) for e in spat]  # the same SPaT, 5 s on: the map agrees now
    session.step(21.0, 25.0, 5.0, aged)  # on the new plan's ghost: no deviation
    assert session.counts["spat_corrections"] == 1 and len(client.bodies) == 2
    assert session.counts["rejected"] == 0
