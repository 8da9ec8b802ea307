"""The real ``canplayer`` feeds a recorded bench trace into an ECU under test on vcan.

The MAB runs alone on vcan0; canplayer plays it its inputs from the process-replay
reference input (traces/reference/input.blf: 25 s of a catch-up, converted to candump's
format by ``canloop convert``), in real time; candump records what the MAB answers, for the
MAB's whole life. The dump must hold every frame the MAB says it sent (the kernel path loses
nothing), and commands in most seconds of the played input (the rate is judged on
the host: in the guest the MAB's one CPU is as fast as the host's load lets it be). Its
longitudinal commands must match the reference outputs of the same input
(traces/reference/MAB.blf, a virtual-time replay) within the tolerances below. They are
looser than process replay's one raw step, because in real time the MAB's own 100 ms MPC
phase against the played frames is wherever its start put it, and a command in a transient
then comes from a solve up to one period earlier or later.
"""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from bench.replay.process_replay import node_inputs
from bench.replay.references import REFERENCE_DIR, ReferenceSet
from bench.trace.reading import read_trace
from bench.trace.writers import open_writer
from canloop.busspec import open_bus
from canloop.com.matrix import Matrix
from tests.socketcan_tools import STARTUP_S, Candump, EcuProcess, need

pytestmark = pytest.mark.socketcan

VCAN = "vcan0"
# Longitudinal force (traction + brake, N) against the reference at the same time since the
# first input: measured in the guest, see the note.
FORCE_MEDIAN_N = 50.0
FORCE_P90_N = 400.0
COMMAND_PERIOD_S = 0.02  # MAB_LongCmd's cycle
# Alive and commanding, however starved the guest: commands in at least this share of the
# seconds in which canplayer played. A MAB that dies or hangs fails it; one starved of CPU in
# the guest does not. Measured beside a loaded host (load ~5-6, issue 13): 2-50 commands a
# second, none at all for up to 4.6 s at a time, 20 of 25 seconds with commands; a bound of
# 10 commands in every second failed there, and so did one of 2 s of silence.
ANSWERED_SHARE = 0.6
MAX_GUEST_STALL_S = 3  # seconds of the 25 in which canplayer itself could not play


def test_canplayer_drives_the_mab_like_the_reference_replay(matrix: Matrix, tmp_path: Path) -> None:
    refs = ReferenceSet.load(REFERENCE_DIR)
    frames = [f for f in read_trace(refs.input) if refs.start <= f.timestamp < refs.end]
    inputs = node_inputs(matrix, "MAB", frames)
    played = tmp_path / "inputs.log"
    writer = open_writer(played)
    for msg in inputs:
        msg.channel = VCAN  # canplayer sends each frame to the interface its line names
        writer.on_message_received(msg)
    writer.stop()
    dumped, stats_file = tmp_path / "vcan0.log", tmp_path / "MAB.json"
    # candump for the MAB's whole life, so the dump holds every frame it sent.
    with (
        Candump(VCAN, dumped),
        EcuProcess(
            "ecu_firmware.mab", VCAN, "--stats-out", str(stats_file), log=tmp_path / "MAB.log"
        ) as mab,
    ):
        with open_bus(f"socketcan:{VCAN}") as bus:
            heartbeat = matrix.get("MAB_Heartbeat").frame_id
            deadline = time.monotonic() + STARTUP_S
            while (msg := bus.recv(1.0)) is None or msg.arbitration_id != heartbeat:
                assert time.monotonic() < deadline and mab.running(), "the MAB did not start"
        subprocess.run([need("canplayer"), "-I", str(played)], check=True, timeout=120)
        mab.stop()  # it writes its stats as it stops
    stats = json.loads(stats_file.read_text())
    seen = read_trace(dumped)
    own = {s.frame_id for s in matrix.sent_by("MAB")}
    # The kernel path loses nothing: candump holds exactly what the MAB sent.
    sent = stats["tx"]["frames_sent"] - stats["send_errors"]
    assert sum(m.arbitration_id in own for m in seen) == sent
    first_input = next(m.timestamp for m in seen if m.arbitration_id == inputs[0].arbitration_id)
    got = _force_series(matrix, seen, first_input)
    expected = _force_series(matrix, read_trace(refs.outputs("MAB")), inputs[0].timestamp)
    times = got[0][(got[0] >= 0) & (got[0] <= expected[0][-1])]
    skipped = stats["tx_slots_skipped"].get("MAB_LongCmd", 0)
    lifetime = [m.timestamp for m in seen if m.arbitration_id in own]
    slots = (lifetime[-1] - lifetime[0]) / COMMAND_PERIOD_S
    all_commands = len(got[0])
    bins = np.arange(0.0, expected[0][-1] + 1.0, 1.0)
    per_second = np.histogram(times, bins=bins)[0]
    # canplayer's frames as candump saw them, in the same seconds: where they are missing
    # too, the whole guest stood still (its kernel is one host process, which the host may
    # not run for a while), not the MAB.
    input_ids = {m.arbitration_id for m in inputs}
    played_at = np.asarray(
        [m.timestamp - first_input for m in seen if m.arbitration_id in input_ids]
    )
    inputs_per_second = np.histogram(played_at, bins=bins)[0]
    guest_ran = inputs_per_second >= np.median(inputs_per_second) / 2
    print(f"{len(times)} commands in the played {expected[0][-1]:.1f} s against "
          f"{len(expected[0])} in the reference, largest gap {np.diff(times).max() * 1e3:.0f} ms; "
          f"commands per second {per_second.tolist()}, played frames per second "
          f"{inputs_per_second.tolist()}; over its life the MAB sent {all_commands} "
          f"and skipped {skipped} of {slots:.0f} command slots; deadline misses "
          f"{stats['deadline_misses']}; MPC task {stats['app'].get('mpc_task')}")  # fmt: skip
    # The rate itself is judged on the host (tests/test_multiprocess_rates.py): in the guest
    # the MAB shares one CPU, whose speed the host's load sets (in CI: 698 of 1250). Here it
    # must answer the played inputs throughout, every second in which they were played.
    assert guest_ran.sum() >= len(bins) - 1 - MAX_GUEST_STALL_S, "the guest hardly ran"
    answered = float(np.mean(per_second[guest_ran] > 0))
    assert answered >= ANSWERED_SHARE, f"the MAB answered in {answered:.0%} of the seconds"
    error = np.abs(np.interp(expected[0], got[0], got[1]) - expected[1])
    window = expected[0] > 1.0  # the cold start's first second
    median, p90 = np.percentile(error[window], [50, 90])
    print(f"force error against the reference: median {median:.1f} N, p90 {p90:.1f} N, "
          f"max {error[window].max():.1f} N")  # fmt: skip
    assert median < FORCE_MEDIAN_N and p90 < FORCE_P90_N


def _force_series(matrix: Matrix, frames: list, origin: float) -> tuple[np.ndarray, np.ndarray]:  # type: ignore[type-arg]
    spec = matrix.get("MAB_LongCmd")
    t, force = [], []
    for msg in frames:
        if msg.arbitration_id == spec.frame_id and len(msg.data) == spec.length:
            signals = spec.decode(bytes(msg.data))
            t.append(msg.timestamp - origin)
            force.append(signals["TractionForceReq"] + signals["BrakeForceReq"])
    return np.asarray(t), np.asarray(force)
