"""Process replay: one ECU, fed the inputs of a recorded trace, diffed against reference outputs.

openpilot's ``selfdrive/test/process_replay`` idea. The node's real :class:`~canloop.com.node.Node`
runtime and application run in this process on a :class:`ReplayBus` (a python-can bus that
returns the trace's frames and keeps what the node sends) and a :class:`ReplayClock` (virtual
time that jumps from frame to deadline to frame). No real time passes inside the replay, so
two replays of the same trace are identical frame for frame and one runs many times faster
than real time.

Only the messages the node receives per the DBC are fed; its outputs are compared with
reference outputs of the same replay, signal by signal, with the tolerances and ignore list
of its :class:`ReplayConfig`. See :mod:`bench.replay.references` for the reference folder.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import can
import numpy as np
import numpy.typing as npt

from bench.trace import DecodedTrace, FrameArrays, TracePlan, decode
from canloop.com.matrix import CRC_SIGNAL, Matrix, MessageSpec
from canloop.com.node import Application, Node
from canloop.com.secoc import MAC_SIGNAL
from canloop.runner import node_argument_parser
from ecu_firmware.epc import app as epc_app
from ecu_firmware.mab import app as mab_app

# -- the replay bus and clock ---------------------------------------------------------------


class ReplayBus(can.BusABC):
    """A bus that delivers recorded frames once the replay clock has reached their time.

    ``recv`` never blocks: it returns the next recorded frame if its timestamp is not after
    the clock's time, else None. Whatever the node sends is kept in :attr:`sent`, stamped
    with the clock's time (the node's own TX timestamps, as a bus would give them).
    """

    def __init__(self, frames: Sequence[can.Message], clock: ReplayClock) -> None:
        super().__init__(channel="replay")
        self.channel_info = "process replay"
        self._frames = frames
        self._next = 0
        self._clock = clock
        self.sent: list[can.Message] = []

    def next_timestamp(self) -> float | None:
        """Timestamp of the next undelivered frame (None when the trace is used up)."""
        return self._frames[self._next].timestamp if self._next < len(self._frames) else None

    @property
    def delivered(self) -> int:
        return self._next

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        upcoming = self.next_timestamp()
        if upcoming is None or upcoming > self._clock.now():
            return None, False
        msg = self._frames[self._next]
        self._next += 1
        return msg, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(
            can.Message(
                timestamp=self._clock.now(),
                arbitration_id=msg.arbitration_id,
                is_extended_id=msg.is_extended_id,
                is_remote_frame=msg.is_remote_frame,
                is_fd=msg.is_fd,
                is_rx=False,
                dlc=msg.dlc,
                data=msg.data,
                channel="replay",
                check=False,
            )
        )


class ReplayClock:
    """The :class:`~canloop.clock.Clock` protocol on virtual time driven by a ReplayBus.

    ``wait_for_frame`` returns the next recorded frame whose timestamp is at or before the
    deadline and moves the clock to that timestamp; if there is none, the clock moves to the
    deadline and it returns None. Time never goes backwards, and every frame is delivered at
    exactly its recorded time (the node's compute takes no virtual time).
    """

    def __init__(self, start: float) -> None:
        self.time = start

    def now(self) -> float:
        return self.time

    def leave(self) -> None:
        pass  # nobody else shares this clock

    def wait_for_frame(self, bus: can.BusABC, deadline: float) -> can.Message | None:
        if not isinstance(bus, ReplayBus):
            raise TypeError(f"ReplayClock drives a ReplayBus, not {type(bus).__name__}")
        upcoming = bus.next_timestamp()
        if upcoming is not None and upcoming <= deadline:
            self.time = max(self.time, upcoming)
            return bus.recv(0.0)
        self.time = max(self.time, deadline)
        return None


# -- which node, built how, compared how ----------------------------------------------------

AppFactory = Callable[[Matrix, argparse.Namespace], Application]


@dataclass(frozen=True)
class ReplayConfig:
    """How one node is built and its outputs judged.

    ``tolerances``: ``"Message.Signal"`` → largest allowed absolute difference in physical
    units; every signal not listed must match exactly. They only matter across machines
    (float results of the solver may differ in the last bit and so round to a neighbouring
    raw value); on one machine a replay is bit-exact. ``ignore``: ``"Message.Signal"`` → why
    it is not compared.
    """

    node: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    from_arguments: AppFactory
    tolerances: Mapping[str, float]
    ignore: Mapping[str, str]

    def build_app(self, matrix: Matrix, node_args: Sequence[str] = ()) -> Application:
        """The application exactly as ``python -m <node> NODE_ARGS`` would build it on a
        virtual-time bus: a replay's clock is virtual (:class:`ReplayClock`), so the node
        must not measure itself against the wall clock (the MAB would solve on its own
        thread and take each result up when the wall clock says, which a busy host moves)."""
        parser = node_argument_parser(f"process-replay {self.node}", f"{self.node} replay")
        self.add_arguments(parser)
        args = parser.parse_args(list(node_args))
        args.virtual_time = True  # as canloop.runner sets it for a virtual-time bus
        return self.from_arguments(matrix, args)


# The alive counter is compared exactly: it advances once per transmission, so a skipped or
# extra frame shows as a counter diff. The CRC is ignored: it is a hash of the payload, so
# any signal that moves within its tolerance changes it, and with every signal and the
# counter equal it can only differ if the E2E profile changed (tests/test_e2e.py covers that).
_CRC_REASON = "hash of the payload: differs whenever a tolerated signal does"


# The MAC of an authenticated message is ignored too: it depends on the machine's SecOC key
# (never committed), and any change of the payload or the freshness (the counter, compared
# exactly) already shows as a diff of those.
_MAC_REASON = "keyed hash: depends on this machine's SecOC key"


# A step's CPU time decides whether the node counts a deadline miss: on a loaded host a
# replay that behaves identically can count one more than the reference did.
_DEADLINE_REASON = "counts steps over their CPU budget: a property of the host's load"


def _host_load_ignores(node: str) -> dict[str, str]:
    return {f"{node}_Heartbeat.DeadlineMisses": _DEADLINE_REASON}


def _crc_ignores(names: Iterable[str]) -> dict[str, str]:
    return {f"{name}.{CRC_SIGNAL}": _CRC_REASON for name in names}


def _mac_ignores(names: Iterable[str]) -> dict[str, str]:
    return {f"{name}.{MAC_SIGNAL}": _MAC_REASON for name in names}


CONFIGS: dict[str, ReplayConfig] = {
    "MAB": ReplayConfig(
        node="MAB",
        add_arguments=mab_app.add_arguments,
        from_arguments=mab_app.from_arguments,
        tolerances={
            # One raw step (the DBC scale) on the continuous outputs of the MPC and the lane
            # keeping controller; solver status, iterations, fallback stay exact.
            "MAB_LongCmd.TractionForceReq": 0.5,
            "MAB_LongCmd.BrakeForceReq": 0.5,
            "MAB_SteerCmd.SteerAngleReq": 0.0001,
        },
        ignore={
            "MAB_MpcStatus.SolveTime": "CPU time of the solve: a property of the host",
            **_host_load_ignores("MAB"),
            **_crc_ignores(("MAB_LongCmd", "MAB_SteerCmd")),
            **_mac_ignores(("MAB_LongCmd", "MAB_SteerCmd")),
        },
    ),
    "EPC": ReplayConfig(
        node="EPC",
        add_arguments=epc_app.add_arguments,
        from_arguments=epc_app.from_arguments,
        tolerances={
            "EPC_Lead.Distance": 0.01,
            "EPC_Lead.Speed": 0.01,
            "EPC_LeadForecast.Speed0": 0.01,
            "EPC_LeadForecast.Speed1": 0.01,
            "EPC_LeadForecast.Speed2": 0.01,
        },
        ignore={**_crc_ignores(("EPC_Lead",)), **_host_load_ignores("EPC")},
    ),
}


def config_for(node: str) -> ReplayConfig:
    try:
        return CONFIGS[node]
    except KeyError:
        raise KeyError(f"no process replay for node {node!r} (have {sorted(CONFIGS)})") from None


# -- running one replay ---------------------------------------------------------------------


@dataclass(frozen=True)
class ReplayRun:
    node: str
    outputs: list[can.Message]
    inputs_fed: int
    start: float
    end: float
    wall_seconds: float

    @property
    def speedup(self) -> float:
        """Replayed trace seconds per wall-clock second."""
        return (self.end - self.start) / max(self.wall_seconds, 1e-9)


def node_inputs(matrix: Matrix, node: str, frames: Iterable[can.Message]) -> list[can.Message]:
    """The frames of ``frames`` that ``node`` receives per the DBC, in trace order."""
    wanted = {(s.frame_id, s.is_extended_id) for s in matrix.received_by(node)}
    return [
        f
        for f in frames
        if (f.arbitration_id, f.is_extended_id) in wanted
        and not (f.is_error_frame or f.is_remote_frame)
    ]


def replay_node(
    node: str,
    app: Application,
    matrix: Matrix,
    frames: Sequence[can.Message],
    *,
    start: float,
    end: float,
) -> ReplayRun:
    """Run ``node`` with ``app`` on the frames it receives, from ``start`` to ``end``."""
    inputs = [f for f in node_inputs(matrix, node, frames) if start <= f.timestamp <= end]
    clock = ReplayClock(start)
    bus = ReplayBus(inputs, clock)
    began = time.perf_counter()
    try:
        Node(node, matrix, bus, clock, app=app, cpu_figures_on_bus=False).run(end - start)
    finally:
        bus.shutdown()
    wall = time.perf_counter() - began
    return ReplayRun(node, bus.sent, bus.delivered, start, end, wall)


# -- comparing outputs ----------------------------------------------------------------------


@dataclass(frozen=True)
class SignalDiff:
    """One signal (or one message's frame times) that does not match the reference."""

    name: str  # "Message.Signal", "Message[mux].Signal" or "Message (frames)"
    first_time: float  # s after the replay start, first mismatching sample
    expected: float
    got: float
    tolerance: float
    mismatches: int
    samples: int


@dataclass(frozen=True)
class Comparison:
    node: str
    diffs: list[SignalDiff]
    compared: int  # signal instances compared
    ignored: Mapping[str, str]

    @property
    def ok(self) -> bool:
        return not self.diffs


def _instance(
    decoded: DecodedTrace, spec: MessageSpec, mux: int | None
) -> tuple[npt.NDArray[np.float64], dict[str, npt.NDArray[Any]]]:
    message = decoded.messages.get(spec.name)
    if message is None:
        return np.array([]), {s.name: np.array([]) for s in spec.message.signals}
    if mux is None or spec.mux_signal is None:
        return message.t, message.signals
    keep = message.signals[spec.mux_signal] == mux
    return message.t[keep], {k: v[keep] for k, v in message.signals.items()}


def _time_keys(t: npt.NDArray[np.float64]) -> npt.NDArray[np.int64]:
    """Microsecond keys (the resolution of a .log trace), made unique by occurrence so that
    two frames at one instant pair up in order."""
    us = np.round(t * 1e6).astype(np.int64)
    occurrence = np.zeros(len(us), dtype=np.int64)
    for k in range(1, len(us)):
        if us[k] == us[k - 1]:
            occurrence[k] = occurrence[k - 1] + 1
    return us * 16 + occurrence


def _over(
    expected: npt.NDArray[Any], got: npt.NDArray[Any], tolerance: float
) -> npt.NDArray[np.bool_]:
    a, b = expected.astype(np.float64), got.astype(np.float64)
    # A relative slack of 1e-9 keeps "one raw step" tolerances from failing on the float
    # error of scale * raw (0.01 * 101 - 0.01 * 100 > 0.01).
    bad: npt.NDArray[np.bool_] = np.abs(a - b) > tolerance * (1 + 1e-9) + 1e-12
    bad |= np.isnan(a) != np.isnan(b)
    return bad


def compare_outputs(
    expected: FrameArrays,
    got: FrameArrays,
    matrix: Matrix,
    config: ReplayConfig,
    *,
    origin: float,
) -> Comparison:
    """Diff ``got`` against ``expected``, per message instance and signal.

    Frames are paired by timestamp; a frame present on one side only is reported once per
    message instance as ``Message (frames)`` with the two frame counts. ``origin``: the
    replay start, so times read as seconds into the replay.
    """
    plan = TracePlan.from_matrix(matrix)
    ref, new = decode(expected, plan), decode(got, plan)
    diffs: list[SignalDiff] = []
    compared = 0
    for spec in matrix.sent_by(config.node):
        for mux in spec.mux_values or (None,):
            label = spec.name if mux is None else f"{spec.name}[{mux}]"
            ref_t, ref_values = _instance(ref, spec, mux)
            new_t, new_values = _instance(new, spec, mux)
            ref_keys, new_keys = _time_keys(ref_t), _time_keys(new_t)
            _, ri, gi = np.intersect1d(ref_keys, new_keys, return_indices=True)
            unmatched = np.concatenate(
                [ref_t[np.setdiff1d(np.arange(len(ref_t)), ri)],
                 new_t[np.setdiff1d(np.arange(len(new_t)), gi)]]
            )  # fmt: skip
            if len(unmatched):
                diffs.append(
                    SignalDiff(
                        f"{label} (frames)",
                        float(unmatched.min()) - origin,
                        float(len(ref_t)),
                        float(len(new_t)),
                        0.0,
                        len(unmatched),
                        max(len(ref_t), len(new_t)),
                    )
                )
            times = ref_t[ri]
            for signal in spec.message.signals:
                key = f"{spec.name}.{signal.name}"
                if key in config.ignore or (mux is not None and signal.name == spec.mux_signal):
                    continue
                compared += 1
                tolerance = config.tolerances.get(key, 0.0)
                a, b = ref_values[signal.name][ri], new_values[signal.name][gi]
                bad = _over(a, b, tolerance)
                if bad.any():
                    first = int(np.argmax(bad))
                    diffs.append(
                        SignalDiff(
                            f"{label}.{signal.name}",
                            float(times[first]) - origin,
                            float(a[first]),
                            float(b[first]),
                            tolerance,
                            int(np.count_nonzero(bad)),
                            len(a),
                        )
                    )
    diffs.sort(key=lambda d: (d.first_time, d.name))
    return Comparison(config.node, diffs, compared, config.ignore)


def format_comparison(comparison: Comparison, *, limit: int = 40) -> str:
    """The diff as a table a person can act on (first mismatches first)."""
    if comparison.ok:
        lines = [f"all {comparison.compared} compared signals match"]
    else:
        lines = [
            f"{len(comparison.diffs)} of {comparison.compared} compared signals differ",
            f"  {'signal':<34} {'first at s':>10} {'expected':>11} {'got':>11} "
            f"{'tolerance':>9} {'mismatching':>13}",
        ]
        for d in comparison.diffs[:limit]:
            lines.append(
                f"  {d.name:<34} {d.first_time:>10.3f} {d.expected:>11.6g} {d.got:>11.6g} "
                f"{d.tolerance:>9.4g} {f'{d.mismatches}/{d.samples}':>13}"
            )
        if len(comparison.diffs) > limit:
            lines.append(f"  ... and {len(comparison.diffs) - limit} more")
    if comparison.ignored:
        ignored = "; ".join(f"{k} ({why})" for k, why in comparison.ignored.items())
        lines.append(f"  not compared: {ignored}")
    return "\n".join(lines)
