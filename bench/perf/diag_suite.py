"""Diagnostics under load (issue 16): the catch-up scenario in real time on the embedded
bus, twice in the same run, once with a tester's traffic and once without.

- UDS response time: ``REQUESTS`` requests, TesterPresent and ReadDataByIdentifier of a few
  DIDs mixed (one to three DIDs, single- and multi-frame replies), most to the MAB (the
  busiest ECU), the rest to the EPC and the PLANT, in bursts of ``BURST`` requests paced
  every ``PERIOD_S`` with as long a pause after each; from the request's last frame to the
  reply's first frame, by the run trace's bus timestamps.
- DBC message periods: every cyclic message's period p99 and jitter (std) in the window
  the tester's bursts span, against the same window (from RUN start) of the run without
  them; the worst per-message increase is the figure. In both runs the tester process is on
  the bus; only in one does it send. Two runs a minute apart on a shared machine differ by
  themselves (other people's load comes and goes), so the run with the tester also compares
  its bursts with its own pauses between them: the same minute, interleaved every few
  seconds.
- ISO-TP's largest message: after the requests, the tester writes the MAB's 4092-byte
  calibration block (a 4095-byte 0x2E request) and reads it back (a 4095-byte reply),
  ``TRANSFERS`` times, checking every byte; first frame to last frame, by the trace.

The tester is a process of its own (udsoncan over can-isotp, canloop.diag.client), as a
real tester would be: in the bench's process it would share the interpreter with the
sequencer and the recorder tap.
"""

from __future__ import annotations

import multiprocessing
import queue
import random
import tempfile
import time
import uuid
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import can

from bench.harness.run import RunResult, run_bench
from bench.harness.sequencer import Timing
from bench.perf.diag_figures import (
    Exchange,
    RateDifference,
    Summary,
    bursts,
    compare_rates,
    consecutive_frames_of,
    exchanges,
    missing,
    pauses,
    period_stats,
    sent_by,
    transfers,
    values_in,
)
from bench.perf.report import Row
from bench.scenarios import SCENARIOS
from bench.trace import read_trace
from canloop.com.matrix import Matrix
from canloop.com.node import ScenarioState
from canloop.diag import description as diag_description
from canloop.diag.client import uds_client
from canloop.diag.description import ISOTP_MAX_MESSAGE
from canloop.stats import median, percentile

ECUS = ("MAB", "EPC", "PLANT")
SHARES = (0.7, 0.15, 0.15)  # of the requests, per ECU
# What the tester asks: () is TesterPresent, else the DIDs of one ReadDataByIdentifier
# (0xF190 and three DIDs at once answer in several frames).
ASKS: tuple[tuple[int, ...], ...] = ((), (0xF186,), (0xF190,), (0xDD01,), (0xDD00, 0xDD01, 0xDD02))
REQUESTS = 1000
PERIOD_S = 0.02  # between requests in a burst
BURST = 100  # requests per burst (2 s), then as long a pause: 1000 requests in 38 s of RUN
WARMUP_S = 5.0  # after RUN starts, before the first request
RUN_S = 60.0
TRANSFERS = 5
SESSION_CONTROL = 0x10
PAUSE_MARGIN_S = 0.1  # a pause starts this long after a burst's last reply, ends as long before
TARGET_P99_MS = 25.0
TARGET_RATE_P99_MS = 1.0  # worst per-message period p99 increase


@dataclass(frozen=True)
class LoadPlan:
    channel: str
    send: bool  # False: connected and listening only (the run without diagnostics)
    requests: int
    period_s: float
    burst: int
    warmup_s: float
    transfers: int
    seed: int = 16
    startup_timeout_s: float = 90.0


def tester(plan: LoadPlan, results: Any) -> None:
    """The tester process: waits for the bench's RUN, then sends the plan's requests and
    transfers; puts what it saw into ``results`` (a multiprocessing queue)."""
    matrix = Matrix.load()
    control = matrix.get("BENCH_Control")
    descriptions = {e: diag_description.load(e) for e in ECUS}
    ids = [control.frame_id, *(d.response_id for d in descriptions.values())]
    out: dict[str, Any] = {"requests": 0, "failures": [], "transfers_ok": 0, "mismatches": 0}
    with can.Bus(interface="canloop", channel=plan.channel) as bus:
        bus.set_filters([{"can_id": i, "can_mask": 0x7FF} for i in ids])
        deadline = time.monotonic() + plan.startup_timeout_s
        while time.monotonic() < deadline:
            msg = bus.recv(0.5)
            if (
                msg is not None
                and msg.arbitration_id == control.frame_id
                and int(control.decode(msg.data)["ScenarioState"]) == ScenarioState.RUN
            ):
                break
        else:
            out["failures"].append("no RUN seen")
            results.put(out)
            return
        start = time.monotonic() + plan.warmup_s
        if not plan.send:  # on the bus as long as the load would take, reading what it gets
            bursts_needed = -(-plan.requests // plan.burst)
            end = start + (2 * bursts_needed - 1) * plan.burst * plan.period_s
            while (left := end - time.monotonic()) > 0:
                bus.recv(min(left, 0.5))
            results.put(out)
            return
        rng = random.Random(plan.seed)
        notifier = can.Notifier(bus, [], timeout=0.01)
        try:
            with (
                uds_client(bus, descriptions["MAB"], notifier, use_server_timing=False,
                           p2_timeout=2.0) as mab,  # a 4095-byte reply arrives whole
                uds_client(bus, descriptions["EPC"], notifier) as epc,
                uds_client(bus, descriptions["PLANT"], notifier) as plant,
            ):  # fmt: skip
                clients = dict(zip(ECUS, (mab, epc, plant), strict=True))
                for k in range(plan.requests):
                    burst, index = divmod(k, plan.burst)
                    due = start + (2 * burst * plan.burst + index) * plan.period_s
                    time.sleep(max(0.0, due - time.monotonic()))
                    ecu = rng.choices(ECUS, SHARES)[0]
                    ask = rng.choice(ASKS)
                    try:
                        if ask:
                            clients[ecu].read_data_by_identifier(list(ask))
                        else:
                            clients[ecu].tester_present()
                        out["requests"] += 1
                    except Exception as exc:  # counted and reported
                        out["failures"].append(f"{ecu} {ask}: {exc!r}")
                _transfer(mab, descriptions["MAB"], plan, rng, out)
        finally:
            notifier.stop()
    results.put(out)


def _transfer(
    client: Any, mab: diag_description.DiagDescription, plan: LoadPlan, rng: random.Random,
    out: dict[str, Any],
) -> None:  # fmt: skip
    block = mab.did_named("calibration_block")
    client.change_session(3)
    try:
        client.unlock_security_access(1)
        for _ in range(plan.transfers):
            data = rng.randbytes(block.codec.size)
            client.write_data_by_identifier(block.ident, data)
            if client.read_data_by_identifier_first(block.ident) == data:
                out["transfers_ok"] += 1
            else:
                out["mismatches"] += 1
    except Exception as exc:  # reported
        out["failures"].append(f"transfer: {exc!r}")
    finally:
        client.change_session(1)


def _run(send: bool, run_s: float, plan_args: dict[str, Any], tmp: Path) -> tuple[RunResult, Any]:
    channel = f"perfdiag{uuid.uuid4().hex[:8]}"
    plan = LoadPlan(channel=channel, send=send, **plan_args)
    context = multiprocessing.get_context("spawn")
    results = context.Queue()
    proc = context.Process(target=tester, args=(plan, results), name="diag-tester")
    proc.start()
    try:
        result = run_bench(
            SCENARIOS["catchup"].processes,
            bus_spec=f"canloop:{channel}",
            matrix=Matrix.load(),
            timing=Timing(run_time=run_s, startup_timeout=60.0),
            run_dir=tmp / ("with" if send else "without"),
        )
        try:
            seen = results.get(timeout=30.0)
        except queue.Empty:
            seen = {"failures": ["the tester reported nothing"]}
    finally:
        proc.join(timeout=10.0)
        if proc.is_alive():
            proc.terminate()
    if not result.ok:
        raise RuntimeError(f"catch-up ({'with' if send else 'without'} diagnostics): "
                           f"{result.aborted or 'did not run'}")  # fmt: skip
    return result, seen


def run(quick: bool = False) -> tuple[list[Row], dict[str, Any]]:
    requests = 300 if quick else REQUESTS
    run_s = 25.0 if quick else RUN_S
    plan_args = {
        "requests": requests,
        "period_s": PERIOD_S,
        "burst": BURST,
        "warmup_s": WARMUP_S,
        "transfers": 2 if quick else TRANSFERS,
    }
    matrix = Matrix.load()
    descriptions = {e: diag_description.load(e) for e in ECUS}
    with tempfile.TemporaryDirectory(prefix="canloop-perf-diag-") as name:
        tmp = Path(name)
        without, _ = _run(False, run_s, plan_args, tmp)
        with_diag, seen = _run(True, run_s, plan_args, tmp)
        frames_without = read_trace(without.trace)
        frames_with = read_trace(with_diag.trace)
    assert without.run_window is not None and with_diag.run_window is not None
    by_ecu = {
        e: exchanges(frames_with, d.request_id, d.response_id) for e, d in descriptions.items()
    }
    ordered: list[Exchange] = sorted(
        (x for found in by_ecu.values() for x in found), key=lambda x: x.request_at
    )
    # The paced requests (TesterPresent, ReadDataByIdentifier) come first; the transfers
    # begin with a session change.
    cut = next((x.request_at for x in ordered if x.sid == SESSION_CONTROL), float("inf"))
    load = [x for x in ordered if x.request_at < cut]
    in_load = set(load)
    latencies = Summary.of([x.latency for x in load])
    # The rate window: what the bursts span, at the same offset in both runs.
    offset = with_diag.run_window[0]
    window = (load[0].request_at - offset, load[-1].reply_at - offset) if load else (0.0, 0.0)
    rates_with = period_stats(frames_with, matrix, [(offset + window[0], offset + window[1])])
    base = without.run_window[0]
    rates_without = period_stats(frames_without, matrix, [(base + window[0], base + window[1])])
    diffs = compare_rates(rates_without, rates_with)
    worst_p99 = diffs[0] if diffs else None
    worst_jitter = max(diffs, key=lambda d: d.jitter_ms) if diffs else None
    # The same run: its bursts against its pauses (periods across an edge not counted).
    on = bursts(load, gap=BURST * PERIOD_S / 4)
    off = pauses(on, margin=PAUSE_MARGIN_S)
    same_run = compare_rates(
        period_stats(frames_with, matrix, off), period_stats(frames_with, matrix, on)
    )

    # The MAB's solve time (MAB_MpcStatus.SolveTime), bursts against pauses: the step that
    # takes the 100 ms task's result up sends MAB_LongCmd, so its period follows the solve.
    solve_on = values_in(frames_with, matrix, "MAB_MpcStatus", "SolveTime", on)
    solve_off = values_in(frames_with, matrix, "MAB_MpcStatus", "SolveTime", off)

    mab = descriptions["MAB"]
    writes = transfers(frames_with, mab.request_id, ISOTP_MAX_MESSAGE)
    reads = transfers(frames_with, mab.response_id, ISOTP_MAX_MESSAGE)
    expected_frames = 1 + consecutive_frames_of(ISOTP_MAX_MESSAGE)
    write_s = [t.duration for t in writes]
    read_s = [t.duration for t in reads]
    complete = seen.get("transfers_ok", 0)
    bad_frames = sum(t.frames != expected_frames for t in [*writes, *reads])

    rows = [
        Row("diag", f"UDS response median ({len(load)} requests)", "ms", latencies.median_ms,
            None, "-", False, "-", None),
        Row("diag", "UDS response p99", "ms", latencies.p99_ms, None, "-", False,
            f"<= {TARGET_P99_MS:.0f}", latencies.p99_ms <= TARGET_P99_MS),
        Row("diag", "UDS response max", "ms", latencies.max_ms, mab.p2_s * 1e3, "P2", False,
            f"< P2 = {mab.p2_s * 1e3:.0f}", latencies.max_ms < mab.p2_s * 1e3),
        Row("diag", "requests answered", "requests", len(load), requests, "sent", True,
            "all, no failure", len(load) == requests and not seen.get("failures")),
    ]  # fmt: skip
    if worst_p99 is not None and worst_jitter is not None:
        rows += [
            Row("diag", f"period p99 of {worst_p99.label} (worst increase)", "ms",
                worst_p99.with_diag.p99_ms, worst_p99.without.p99_ms, "the run without",
                False, f"+<= {TARGET_RATE_P99_MS:.0f} ms", worst_p99.p99_ms <= TARGET_RATE_P99_MS),
            Row("diag", "  worst per-message period p99 increase", "ms", worst_p99.p99_ms,
                None, "-", False, f"<= {TARGET_RATE_P99_MS:.0f}",
                worst_p99.p99_ms <= TARGET_RATE_P99_MS),
            # Two runs differ by themselves: the largest decrease is the noise floor the
            # increase stands against (the tester cannot make another node's timing better).
            Row("diag", f"  largest decrease ({diffs[-1].label}): run-to-run noise", "ms",
                diffs[-1].p99_ms, None, "-", False, "-", None),
            Row("diag", f"period jitter of {worst_jitter.label} (worst increase)", "ms",
                worst_jitter.with_diag.jitter_ms, worst_jitter.without.jitter_ms,
                "the run without", False, "-", None),
        ]  # fmt: skip
        rows += _ecu_row(diffs, matrix)
    if same_run:
        worst, jitter = same_run[0], max(same_run, key=lambda d: d.jitter_ms)
        rows += [
            Row("diag", f"bursts vs pauses: period p99 of {worst.label}", "ms",
                worst.with_diag.p99_ms, worst.without.p99_ms, "its own pauses", False,
                f"+<= {TARGET_RATE_P99_MS:.0f} ms", worst.p99_ms <= TARGET_RATE_P99_MS),
            Row("diag", "  worst per-message period p99 increase", "ms", worst.p99_ms, None,
                "-", False, f"<= {TARGET_RATE_P99_MS:.0f}", worst.p99_ms <= TARGET_RATE_P99_MS),
            Row("diag", f"  worst jitter increase ({jitter.label})", "ms", jitter.jitter_ms,
                None, "-", False, "-", None),
        ]  # fmt: skip
        rows += _ecu_row(same_run, matrix)
    if solve_on.size and solve_off.size:
        rows.append(
            Row("diag", "  MPC solve p99 in bursts vs pauses", "ms",
                percentile(solve_on, 99), percentile(solve_off, 99), "its own pauses", False,
                "-", None)
        )  # fmt: skip
    rows += [
        Row("diag", "4095-byte read (ECU -> tester) median", "ms", median(read_s) * 1e3, None,
            "-", False, "-", None),
        Row("diag", "4095-byte write (tester -> ECU) median", "ms", median(write_s) * 1e3,
            None, "-", False, "-", None),
        Row("diag", f"4095-byte transfers intact ({expected_frames} frames)", "transfers",
            complete, plan_args["transfers"], "attempted", True, "all, byte for byte",
            complete == len(writes) == len(reads) == plan_args["transfers"]
            and not seen.get("mismatches") and not bad_frames),
    ]  # fmt: skip
    details = {
        "run_s": run_s,
        "period_s": PERIOD_S,
        "burst": BURST,
        "warmup_s": WARMUP_S,
        "window_from_run_start_s": window,
        "latency_ms": asdict(latencies),
        "latency_ms_by_ecu": {
            e: asdict(Summary.of([x.latency for x in found if x in in_load]))
            for e, found in by_ecu.items()
        },
        "bursts_s": [(a - offset, b - offset) for a, b in on],
        "pauses_s": [(a - offset, b - offset) for a, b in off],
        "bursts_vs_pauses_ms": _differences(same_run),
        "solve_ms_bursts_vs_pauses": {
            "bursts": asdict(Summary.of(solve_on / 1e3)) if solve_on.size else None,
            "pauses": asdict(Summary.of(solve_off / 1e3)) if solve_off.size else None,
        },
        "rate_differences_ms": _differences(diffs),
        "messages_in_one_run_only": missing(rates_without, rates_with),
        "transfer_write_ms": [s * 1e3 for s in write_s],
        "transfer_read_ms": [s * 1e3 for s in read_s],
        "transfer_frames": [t.frames for t in [*writes, *reads]],
        "tester": seen,
        "realtime_factor": {"without": without.realtime_factor, "with": with_diag.realtime_factor},
    }
    return rows, details


def _differences(diffs: list[RateDifference]) -> list[dict[str, Any]]:
    return [
        {
            "message": d.label,
            "cycle_ms": d.without.cycle_ms,
            "p99_without": d.without.p99_ms,
            "p99_with": d.with_diag.p99_ms,
            "p99_increase": d.p99_ms,
            "jitter_without": d.without.jitter_ms,
            "jitter_with": d.with_diag.jitter_ms,
            "jitter_increase": d.jitter_ms,
            "periods_without": d.without.count,
            "periods_with": d.with_diag.count,
        }
        for d in diffs
    ]


def _ecu_row(diffs: list[RateDifference], matrix: Matrix) -> list[Row]:
    """The worst increase among the ECUs' own messages: the nodes under test run at
    real-time priority, the bench and the environment (and the tester) do not."""
    own = sent_by(diffs, matrix, set(ECUS))
    if not own:
        return []
    return [Row("diag", f"  ECUs' messages only: worst ({own[0].label})", "ms", own[0].p99_ms,
                None, "-", False, f"<= {TARGET_RATE_P99_MS:.0f}",
                own[0].p99_ms <= TARGET_RATE_P99_MS)]  # fmt: skip
