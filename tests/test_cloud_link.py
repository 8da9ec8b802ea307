"""The emulated cellular link (bench/cloud_link) and the EPC's client through it, against the
real planner service: two processes, real HTTP, the bench's clock."""

from __future__ import annotations

import json
import time

import pytest

from bench.cloud_link.model import LinkConfig, LinkConfigError, parse_link
from bench.cloud_link.services import EXCHANGES, CloudServiceError, cloud_services
from bench.scenarios.urban import link_config
from canloop.faults import FaultPlan, FaultPlanError
from ecu_firmware.epc.cloud_client import CloudClient
from ecu_firmware.epc.cloud_plan import (
    CloudConfig,
    CloudMap,
    PlanRejectedError,
    Signal,
    accept_plan,
    plan_request,
)
from tests.nodes import run_cli

MAP = CloudMap(
    {"length": 600.0, "speed_limit": 15.0},
    (Signal(1, 300.0, ((0.0, 20.0), (50.0, 80.0), (110.0, 140.0))),),
)


def request_body(now: float) -> bytes:
    return json.dumps(
        plan_request(MAP, station=0.0, speed=5.0, now=now, config=CloudConfig())
    ).encode()


# -- the model ------------------------------------------------------------------------------
def test_a_message_meets_the_same_fate_every_time():
    link = LinkConfig(latency=0.3, jitter=0.05, loss=0.2, seed=7)
    fates = [link.fate(i, d, 10.0 * i) for i in range(200) for d in (0, 1)]
    assert fates == [link.fate(i, d, 10.0 * i) for i in range(200) for d in (0, 1)]
    delays = [f for f in fates if f is not None]
    assert all(f >= 0.0 for f in delays)
    lost = fates.count(None) / len(fates)
    assert 0.15 < lost < 0.25  # 400 draws at p = 0.2 (fixed seed: the same share every run)
    assert 0.29 < sum(delays) / len(delays) < 0.31


def test_an_outage_loses_everything_inside_it_and_nothing_outside():
    link = LinkConfig(outages=((100.0, 130.0),))
    assert link.fate(0, 0, 99.9) == pytest.approx(0.05)
    assert link.fate(1, 0, 100.0) is None and link.fate(2, 1, 129.9) is None
    assert link.fate(3, 0, 130.0) is not None


def test_the_link_spec():
    link = parse_link("latency=0.3, jitter=0.02,loss=0.05,outage=100+30,outage=200+5", seed=3)
    assert link == LinkConfig(0.3, 0.02, 0.05, ((100.0, 130.0), (200.0, 205.0)), 3)
    assert parse_link("tamper=1").tamper and not parse_link("tamper=0").tamper
    assert parse_link("") == LinkConfig()
    assert parse_link(link.describe(), seed=3) == link


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("latency", "is not NAME=VALUE"),
        ("latency=fast", "latency='fast': want a number"),
        ("loss=1.5", "loss=1.5: want >= 0 and <= 1"),
        ("jitter=-1", "jitter=-1: want >= 0"),
        ("outage=100", "outage='100': want START\\+DURATION"),
        ("bandwidth=3", "unknown 'bandwidth'"),
    ],
)
def test_a_bad_link_spec_says_what_is_wrong(spec, message):
    with pytest.raises(LinkConfigError, match=message):
        parse_link(spec)


# -- through the link, to the planner and back ----------------------------------------------
def wait_until(client: CloudClient, now: float, *, wall: float = 60.0):
    deadline = time.monotonic() + wall
    while time.monotonic() < deadline:
        reply = client.poll(now)
        if reply is not None or not client.busy(now):
            return reply
        time.sleep(0.01)
    raise AssertionError("no reply")


def test_virtual_time_the_reply_reaches_the_car_after_the_links_delays(tmp_path):
    with cloud_services(tmp_path, link=parse_link("latency=0.3"), virtual=True) as cloud:
        key = bytes.fromhex(cloud.key_file.read_text())
        client = CloudClient(cloud.url, virtual=True)
        client.send(request_body(10.0), 10.0)
        assert client.poll(10.59) is None and client.busy(10.59)  # 0.3 s up, 0.3 s down
        reply = client.poll(10.6 + 1e-9)
        assert reply is not None and reply.status == 200
        plan = accept_plan(reply.body, reply.signature, key, 10.6, CloudConfig())
        assert plan.stations[0] == 0.0 and plan.stations[-1] == 600.0
    entries = [json.loads(line) for line in (cloud.folder / EXCHANGES).read_text().splitlines()]
    assert entries[0]["sent"] == 10.0 and entries[0]["delivered"] == pytest.approx(10.6)
    assert entries[0]["plan_id"] == plan.plan_id and entries[0]["status"] == 200


def test_a_lost_request_is_given_up_after_the_timeout(tmp_path):
    with cloud_services(tmp_path, link=parse_link("outage=0+50"), virtual=True) as cloud:
        client = CloudClient(cloud.url, virtual=True, timeout=5.0)
        client.send(request_body(10.0), 10.0)
        assert client.poll(14.9) is None and client.busy(14.9)
        assert not client.busy(15.0) and client.stats()["lost"] == 1
    assert json.loads((cloud.folder / EXCHANGES).read_text())["lost"] == "request"


def test_a_plan_altered_on_the_way_is_refused(tmp_path):
    with cloud_services(tmp_path, link=parse_link("latency=0.05,tamper=1"), virtual=True) as cloud:
        key = bytes.fromhex(cloud.key_file.read_text())
        client = CloudClient(cloud.url, virtual=True)
        client.send(request_body(0.0), 0.0)
        reply = client.poll(1.0)
        assert reply is not None and reply.status == 200
        with pytest.raises(PlanRejectedError, match="signature"):
            accept_plan(reply.body, reply.signature, key, 1.0, CloudConfig())


def test_a_bad_request_is_answered_with_the_planners_error(tmp_path):
    with cloud_services(tmp_path, link=parse_link(""), virtual=True) as cloud:
        client = CloudClient(cloud.url, virtual=True)
        client.send(b'{"route": {"length": -1}}', 0.0)
        reply = client.poll(1.0)
        assert reply is not None and reply.status == 400
        assert "route.length" in json.loads(reply.body)["error"]


def test_real_time_the_link_really_waits(tmp_path):
    with cloud_services(tmp_path, link=parse_link("latency=0.3"), virtual=False) as cloud:
        client = CloudClient(cloud.url, virtual=False, timeout=30.0)
        started = time.monotonic()
        client.send(request_body(0.0), 0.0)
        assert client.poll(0.0) is None
        reply = wait_until(client, 0.0)
        elapsed = time.monotonic() - started
        assert reply is not None and reply.status == 200
        assert elapsed >= 0.6, f"the reply came {elapsed:.3f} s after the request"  # 2 x 0.3 s
    print(f"real-time exchange through a 0.3 s link: {elapsed:.3f} s")


def test_an_unreachable_planner_is_a_lost_exchange_not_an_error():
    client = CloudClient("http://127.0.0.1:9", virtual=True, timeout=5.0)  # discard port
    client.send(request_body(0.0), 0.0)
    assert client.poll(1.0) is None and client.busy(1.0)
    assert not client.busy(5.0) and client.stats() == {"sent": 1, "lost": 1, "unreachable": 1}


# -- link faults in a fault plan ------------------------------------------------------------
LINK_PLAN = {
    "faults": [
        {"kind": "link_outage", "start": 100.0, "end": 130.0},
        {"kind": "link_delay", "start": 10.0, "end": 20.0, "params": {"seconds": 0.5}},
        {"kind": "link_loss", "start": 40.0, "end": 50.0, "params": {"probability": 1.0}},
    ]
}


def test_a_fault_plans_link_faults_act_in_their_windows(matrix):
    plan = FaultPlan.from_dict(LINK_PLAN, matrix)
    assert [f.kind for f in plan.link_faults] == ["link_outage", "link_delay", "link_loss"]
    assert plan.frame_faults("EPC", matrix) == () and plan.node_faults("EPC") == ()
    link = link_config({"link": "latency=0.1", "seed": "3"}, plan)
    assert link.fate(0, 0, 5.0) == pytest.approx(0.1)
    assert link.fate(1, 0, 15.0) == pytest.approx(0.6)  # 0.5 s more
    assert link.fate(2, 1, 45.0) is None and link.fate(3, 0, 115.0) is None
    assert link.fate(4, 0, 130.0) == pytest.approx(0.1)
    assert LinkConfig.from_json(link.to_json()) == link  # what the proxy process is given


@pytest.mark.parametrize(
    ("fault", "message"),
    [
        ({"kind": "link_outage", "node": "EPC"}, "a link fault takes no message, id or node"),
        ({"kind": "link_loss", "params": {"probability": 2}}, r"probability must be in \(0, 1\]"),
        ({"kind": "link_delay"}, "params.seconds is required"),
    ],
)
def test_a_bad_link_fault_names_the_entry(matrix, fault, message):
    with pytest.raises(FaultPlanError, match=message):
        FaultPlan.from_dict({"faults": [fault]}, matrix)


def test_link_faults_run_on_the_scenario_time_base(matrix):
    plan = {"time_base": "node", "faults": [{"kind": "link_outage"}]}
    with pytest.raises(FaultPlanError, match="scenario time base"):
        FaultPlan.from_dict(plan, matrix)


def test_link_faults_without_a_cloud_link_are_refused(matrix, tmp_path):
    plan = FaultPlan.from_dict(LINK_PLAN, matrix)
    with pytest.raises(CloudServiceError, match="need the cloud link"):
        link_config({"cloud": "off"}, plan)
    path = tmp_path / "link.json"
    path.write_text(json.dumps(LINK_PLAN))
    result = run_cli("run", "catchup", "--faults", str(path), "--out", str(tmp_path / "r"))
    assert result.returncode == 2
    assert "link faults, but scenario 'catchup' has no cloud link" in result.stderr
    assert not (tmp_path / "r").exists()
