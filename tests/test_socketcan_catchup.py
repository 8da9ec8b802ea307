"""The paper's catch-up on real SocketCAN, with the MAB as a real ECU on its own wire.

The bench runs ``canloop run catchup --bus socketcan:vcan0 --without MAB``: the PLANT, EPC
and ENV are its processes on vcan0, and the MAB is an ECU process on vcan1 that the bench
does not start, joined to vcan0 by the kernel's CAN gateway with the DBC's rules (the
diagnostic channel included, so the after-run readout reads its fault memory too). The real
``candump -L vcan0`` records beside it, for the run's whole life.

It must pass every criterion (the run's exit code), keep every message within 3 % of its
DBC cycle time, and candump's file, read by ``canloop stats --dbc``, must agree with the
bench's own trace: per-identifier counts within one frame, the same payload sequence per
identifier.

It needs a kernel whose system calls cost what a native kernel's do. In the User-mode Linux
guest each is a round trip through the host's ptrace (measured there: 55-87 us per system
call or clock read, against 0.05-0.3 us on the host; ``python -m bench.perf --suite kcan``),
and the whole bench in real time does not fit in its one CPU: run there, the catch-up's
nodes sent at about 40 % of their rates and never reached RUN. So it runs natively (vcan0
and vcan1 on a Linux machine, README "Real CAN") and skips, saying so, in the guest.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import can
import pytest

from bench.perf.kernel_can_suite import syscall_costs
from bench.trace.reading import read_trace
from canloop.busspec import open_bus
from canloop.com.matrix import Matrix
from tests.socketcan_tools import STARTUP_S, Candump, EcuProcess, KernelGateway

pytestmark = pytest.mark.socketcan

BENCH, ECU = "vcan0", "vcan1"
RATE_ERROR = 0.03  # issue 14: every message within 3 % of its DBC cycle time
MAX_RUN_S = 240  # the catch-up is ~90 s of real time plus start-up and readout
# A native kernel's system call costs well under a microsecond; the guest's 55-87 us alone,
# but 15-21 us measured in make test beside the other worker: too near a threshold to rely
# on, so User-mode Linux is also recognised by name, as systemd-detect-virt does.
MAX_SYSCALL_US = 10.0
UML_CPUINFO = "\nvendor_id\t: User Mode Linux\n"


def _user_mode_linux() -> bool:
    try:
        return UML_CPUINFO in Path("/proc/cpuinfo").read_text()
    except OSError:
        return False


@pytest.mark.timeout(MAX_RUN_S + 120)
def test_catchup_on_vcan0_with_the_mab_behind_the_kernel_gateway(
    matrix: Matrix, tmp_path: Path
) -> None:
    cost = syscall_costs()["syscall_us"]
    if _user_mode_linux() or cost > MAX_SYSCALL_US:
        kernel = "User-mode Linux" if _user_mode_linux() else "this kernel"
        pytest.skip(f"a system call costs {cost:.0f} us in {kernel}: the whole bench does "
                    "not run real time in it")  # fmt: skip
    run_dir, dump = tmp_path / "run", tmp_path / "vcan0.log"
    with (
        KernelGateway(matrix, "MAB", bench=BENCH, ecu=ECU),
        Candump(BENCH, dump),
        EcuProcess("ecu_firmware.mab", ECU, log=tmp_path / "MAB.log") as mab,
    ):
        _wait_for_heartbeat_through_the_gateway(matrix, mab)
        started = time.monotonic()
        run = subprocess.run(
            [sys.executable, "-m", "bench.cli", "run", "catchup", "--bus", f"socketcan:{BENCH}",
             "--without", "MAB", "--out", str(run_dir)],
            capture_output=True, text=True, timeout=MAX_RUN_S,
            env={**os.environ, "CANLOOP_REALTIME": "0"},  # as the EcuProcess: see its docstring
        )  # fmt: skip
        took = time.monotonic() - started
    print(run.stdout[-4000:], run.stderr[-2000:], f"the run took {took:.0f} s", sep="\n")
    summary = json.loads((run_dir / "summary.json").read_text())
    criteria = summary["criteria"]
    for name, verdict in criteria.items():
        print(f"{name}: measured {verdict['measured']:.4g} (limit {verdict['limit']})")
    assert run.returncode == 0, run.stderr[-2000:]
    assert all(v["passed"] for v in criteria.values()) and len(criteria) == 7, criteria
    assert criteria["message rates within 5 %"]["measured"] <= RATE_ERROR
    mab_memory = summary["diagnostics"]["ecus"]["MAB"]  # read through the gateway
    print("MAB fault memory:", mab_memory)
    assert mab_memory["complete"] and mab_memory["error"] is None, mab_memory

    ours, theirs = read_trace(run_dir / "trace.log"), read_trace(dump)
    first, last = ours[0].timestamp, ours[-1].timestamp
    window = [m for m in theirs if first <= m.timestamp <= last]  # both kernel timestamps
    by_id_ours, by_id_theirs = _payloads(ours), _payloads(window)
    assert by_id_ours.keys() == by_id_theirs.keys()
    worst = max(abs(len(by_id_ours[i]) - len(by_id_theirs[i])) for i in by_id_ours)
    print(f"bench trace {len(ours)} frames, candump {len(window)} in the same window "
          f"({len(theirs)} in all); largest per-identifier count difference {worst}")  # fmt: skip
    assert worst <= 1
    for ident, payloads in by_id_ours.items():
        assert _same_sequence(payloads, by_id_theirs[ident]), f"0x{ident:X} differs"
    _stats_agree(matrix, run_dir / "trace.log", dump)


def _wait_for_heartbeat_through_the_gateway(matrix: Matrix, mab: EcuProcess) -> None:
    heartbeat = matrix.get("MAB_Heartbeat").frame_id
    with open_bus(f"socketcan:{BENCH}") as bus:
        deadline = time.monotonic() + STARTUP_S
        while (msg := bus.recv(1.0)) is None or msg.arbitration_id != heartbeat:
            assert time.monotonic() < deadline and mab.running(), "the MAB did not start"


def _payloads(frames: list[can.Message]) -> dict[int, list[bytes]]:
    out: dict[int, list[bytes]] = defaultdict(list)
    for msg in frames:
        out[msg.arbitration_id].append(bytes(msg.data))
    return out


def _same_sequence(a: list[bytes], b: list[bytes]) -> bool:
    """Equal, or equal but for one frame at either end of the window (counts within one)."""
    if a == b:
        return True
    short, long = (a, b) if len(a) < len(b) else (b, a)
    return len(long) - len(short) == 1 and short in (long[1:], long[:-1])


def _stats_agree(matrix: Matrix, ours: Path, theirs: Path) -> None:
    """``canloop stats --dbc`` reads candump's file as it reads the bench's: same messages,
    counts within one frame of the bench trace's (candump's file spans a little longer)."""

    def stats(trace: Path) -> dict[str, int]:
        out = subprocess.run(
            [sys.executable, "-m", "bench.cli", "stats", "--json", "--dbc", str(matrix.path),
             str(trace)],
            capture_output=True, text=True, check=True, timeout=300,
        )  # fmt: skip
        return {m["label"]: m["count"] for m in json.loads(out.stdout)["messages"]}

    bench, dumped = stats(ours), stats(theirs)
    assert bench.keys() == dumped.keys()
    extra = {name: dumped[name] - bench[name] for name in bench}
    print("candump's file minus the bench trace, per message:", extra)
    # candump listened from before the bench started until after the MAB stopped: only the
    # MAB's frames, and the restbus start-up's, lie outside the bench trace's window.
    assert all(n >= -1 for n in extra.values()), extra
