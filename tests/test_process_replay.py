"""Process replay: one ECU in-process on virtual time, diffed against committed references."""

from __future__ import annotations

import shutil
from dataclasses import replace
from pathlib import Path

import can
import numpy as np
import pytest

from bench.cli.main import main
from bench.replay.process_replay import (
    CONFIGS,
    ReplayBus,
    ReplayClock,
    format_comparison,
    node_inputs,
    replay_node,
)
from bench.replay.references import (
    REFERENCE_DIR,
    ReferenceSet,
    check_node,
    new_reference_input,
    write_trace,
)
from bench.trace import decode, from_messages, read_trace
from canloop.com.matrix import Matrix
from ecu_firmware.eco_acc.mpc import EcoAccMpc, MpcParams
from ecu_firmware.mab.app import MabApp


@pytest.fixture(scope="module")
def refs() -> ReferenceSet:
    return ReferenceSet.load(REFERENCE_DIR)


def _frame(t: float, arbitration_id: int = 0x110) -> can.Message:
    return can.Message(timestamp=t, arbitration_id=arbitration_id, is_extended_id=False)


def test_replay_clock_delivers_frames_at_their_time_and_otherwise_jumps_to_the_deadline() -> None:
    clock = ReplayClock(10.0)
    bus = ReplayBus([_frame(10.5), _frame(10.5), _frame(12.0)], clock)
    assert clock.wait_for_frame(bus, 10.2) is None
    assert clock.now() == 10.2
    first = clock.wait_for_frame(bus, 11.0)
    assert first is not None and first.timestamp == 10.5 and clock.now() == 10.5
    second = bus.recv(0.0)  # the node drains what has "arrived": same instant only
    assert second is not None and second.timestamp == 10.5
    assert bus.recv(0.0) is None
    assert clock.wait_for_frame(bus, 11.0) is None and clock.now() == 11.0
    assert clock.wait_for_frame(bus, 10.0) is None and clock.now() == 11.0  # never back
    bus.send(can.Message(arbitration_id=0x100, data=b"\x01"))
    assert bus.sent[0].timestamp == 11.0
    bus.shutdown()


def test_only_the_messages_a_node_receives_are_fed(matrix: Matrix, refs: ReferenceSet) -> None:
    frames = read_trace(refs.input)
    for node in CONFIGS:
        fed = node_inputs(matrix, node, frames)
        received = {s.frame_id for s in matrix.received_by(node)}
        assert {f.arbitration_id for f in fed} == received
        assert len(fed) == sum(f.arbitration_id in received for f in frames)


@pytest.mark.parametrize("node", sorted(CONFIGS))
def test_replay_matches_the_committed_reference(
    node: str, matrix: Matrix, refs: ReferenceSet
) -> None:
    verdict = check_node(refs, node, matrix)
    assert verdict.comparison is not None
    assert verdict.comparison.ok, format_comparison(verdict.comparison)
    assert not verdict.updated
    run = verdict.run
    assert run.end - run.start == pytest.approx(25.0)
    # Virtual time: a 25 s excerpt takes well under its real duration (~50x measured).
    assert run.speedup > 2.0, f"replay ran at only {run.speedup:.1f}x real time"


def test_epc_replay_reproduces_the_live_run(matrix: Matrix, refs: ReferenceSet) -> None:
    """After its start-up, the replayed EPC says what the live EPC said in the recording
    (values held between frames: the replay's TX phase is not the live one's)."""
    frames = read_trace(refs.input)
    app = CONFIGS["EPC"].build_app(matrix, refs.node_args["EPC"])
    run = replay_node("EPC", app, matrix, frames, start=refs.start, end=refs.end)
    replayed = decode(from_messages(run.outputs), matrix)["EPC_Lead"]
    live = decode(from_messages(frames), matrix)["EPC_Lead"]
    after = replayed.t > refs.start + 2.0
    held = np.searchsorted(live.t, replayed.t[after], side="right") - 1
    assert held.min() >= 0
    for signal, tolerance in (("Distance", 0.02), ("Speed", 0.02), ("Valid", 0), ("Source", 0)):
        diff = np.abs(replayed.signals[signal][after] - live.signals[signal][held])
        assert diff.max() <= tolerance + 1e-9, f"EPC_Lead.{signal} off by {diff.max()}"


def _heavier_braking_penalty_app(matrix: Matrix) -> MabApp:
    app = MabApp(matrix)
    app.mpc = EcoAccMpc(replace(MpcParams(), weight_brake=MpcParams().weight_brake / 10))
    return app


def test_changed_mpc_weights_fail_with_a_readable_diff(matrix: Matrix, refs: ReferenceSet) -> None:
    verdict = check_node(refs, "MAB", matrix, app=_heavier_braking_penalty_app(matrix))
    assert verdict.comparison is not None and not verdict.comparison.ok
    assert not verdict.updated
    text = format_comparison(verdict.comparison)
    header = text.splitlines()[1].split()
    assert header[:4] == ["signal", "first", "at", "s"]
    assert "tolerance" in header and "mismatching" in header
    rows = {line.split()[0]: line.split() for line in text.splitlines()[2:]}
    assert "MAB_LongCmd.BrakeForceReq" in rows
    row = rows["MAB_LongCmd.BrakeForceReq"]
    expected, got, tolerance = float(row[2]), float(row[3]), float(row[4])
    assert abs(expected - got) > tolerance == 0.5
    bad, total = (int(n) for n in row[5].split("/"))
    assert 0 < bad <= total
    assert "MAB_MpcStatus.SolveTime (CPU time" in text  # the ignore list, with its reason


def test_update_refs_writes_only_when_asked(
    tmp_path: Path, matrix: Matrix, refs: ReferenceSet, capsys: pytest.CaptureFixture[str]
) -> None:
    ref = tmp_path / "reference"
    shutil.copytree(REFERENCE_DIR, ref)
    copy = ReferenceSet.load(ref)
    # Make the copy's MAB reference the outputs of a different MPC tuning.
    check_node(copy, "MAB", matrix, app=_heavier_braking_penalty_app(matrix), update=True)
    tampered = copy.outputs("MAB").read_bytes()
    assert tampered != refs.outputs("MAB").read_bytes()

    assert main(["process-replay", "MAB", "--ref", str(ref)]) == 1
    out = capsys.readouterr().out
    assert "FAIL" in out and "MAB_LongCmd.BrakeForceReq" in out
    assert copy.outputs("MAB").read_bytes() == tampered  # a failing check writes nothing

    assert main(["process-replay", "MAB", "--ref", str(ref), "--update-refs"]) == 0
    assert "updated" in capsys.readouterr().out
    refreshed = copy.outputs("MAB").read_bytes()
    assert refreshed != tampered

    assert main(["process-replay", "MAB", "--ref", str(ref), "--update-refs"]) == 0
    assert "PASS" in capsys.readouterr().out
    assert copy.outputs("MAB").read_bytes() == refreshed  # unchanged behaviour: file kept
    assert main(["process-replay", "EPC", "--ref", str(ref)]) == 0


def test_a_new_input_cut_from_a_virtual_time_trace_replays(tmp_path: Path, matrix: Matrix) -> None:
    """A virtual-time run's trace counts bus time from 0; its excerpt in BLF (which keeps no
    start time before 1990) comes back shifted, and the window must follow (an excerpt from
    28 s on once replayed 0 input frames)."""
    frames = read_trace(REFERENCE_DIR / "input.blf")
    t0 = frames[0].timestamp
    virtual = [
        can.Message(
            timestamp=f.timestamp - t0,
            arbitration_id=f.arbitration_id,
            is_extended_id=f.is_extended_id,
            data=f.data,
        )
        for f in frames
    ]
    trace = tmp_path / "run" / "trace.log"
    trace.parent.mkdir()
    write_trace(trace, virtual)
    refs = new_reference_input(
        trace, tmp_path / "reference", matrix, scenario="catchup", window=(6.0, 11.0)
    )
    verdict = check_node(refs, "MAB", matrix, update=True)
    assert verdict.run.inputs_fed > 1000  # 5 s of the MAB's inputs
    assert verdict.run.end - verdict.run.start == pytest.approx(5.0)


def test_bad_reference_folder_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["process-replay", "MAB", "--ref", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "manifest.json" in err
    shutil.copy(REFERENCE_DIR / "manifest.json", tmp_path)
    shutil.copy(REFERENCE_DIR / "input.blf", tmp_path)
    assert main(["process-replay", "MAB", "--ref", str(tmp_path)]) == 2
    assert "--update-refs" in capsys.readouterr().err


def test_the_replayed_mab_is_built_for_virtual_time(matrix: Matrix) -> None:
    """A replay's clock is virtual: the MAB solves in its step (no worker thread taking
    results up by the wall clock, which a busy host moves) and has no CPU-time budget. Built
    for real time it gave a different replay now and then on a busy machine (one
    ``--update-refs`` after another did not say PASS)."""
    app = CONFIGS["MAB"].build_app(matrix)
    assert isinstance(app, MabApp)
    assert not app.mpc_task.threaded
    assert app.config.solve_budget == float("inf")
