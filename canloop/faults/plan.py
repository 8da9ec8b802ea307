"""Fault plans: which fault, on which message, node or identifier, in which time window.

A plan is a JSON or TOML file (``--faults FILE`` on every node process, written for you by
:func:`bench.faults.with_faults`)::

    seed = 1                 # random drops and bit flips are drawn from this (deterministic)
    time_base = "scenario"   # window times in s since RUN (BENCH_Control.SimTime); or "node"

    [[faults]]
    kind = "stop"            # EPC_Lead is not sent for 2 s: its receivers time out
    message = "EPC_Lead"
    start = 10.0
    end = 12.0

    [[faults]]
    kind = "drop"
    id = "0x110"             # by identifier; "node" = every message of that node
    start = 20.0
    end = 25.0
    params = { every = 3 }   # or { probability = 0.2 }

Four families, each applied where it happens on a real bench (the kinds and their
``params`` are listed in :data:`KINDS`):

- **frame faults**, applied by the sending node's bus wrapper (:mod:`canloop.faults.bus`) —
  or by the receiving node's with ``direction = "rx"`` and ``node`` the receiver — modelled
  on CANoe's interaction-layer disturbances and FMI-LS-BUS's CAN operations: drop, stop,
  delay, duplicate, corrupt (bit flips, E2E CRC left stale), crc (wrong checksum), counter
  (repeat / skip), freeze and set (a signal stuck or forced, counter and CRC valid), replay
  (an old frame instead of the current one), bus_off (the node's sends fail);
- **node faults**, applied by the bench's supervisor (:mod:`bench.harness.supervisor`): kill, hang
  (SIGSTOP until ``end``, then SIGCONT), restart (kill at ``start``, start again at ``end``);
- **attacks**, run by an attacker process on the bus (:mod:`bench.faults.attackers`): spoof,
  replay_attack, babble (a babbling idiot at a top-priority identifier), error_frames;
- **link faults**, applied by the bench's emulated cellular link between the EPC and the
  cloud planner (:mod:`bench.cloud_link.model`): link_outage (nothing passes), link_delay
  (``seconds`` more each way), link_loss (each message lost with ``probability``); on the
  scenario time base, with no message or node.

Every mistake is a :class:`FaultPlanError` naming the file and the entry.
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from canloop.com.matrix import Matrix, MessageSpec

FRAME_KINDS = frozenset(
    {
        "drop",
        "stop",
        "delay",
        "duplicate",
        "corrupt",
        "crc",
        "counter",
        "freeze",
        "set",
        "replay",
        "bus_off",
    }
)
NODE_KINDS = frozenset({"kill", "hang", "restart"})
ATTACK_KINDS = frozenset({"spoof", "replay_attack", "babble", "error_frames"})
LINK_KINDS = frozenset({"link_outage", "link_delay", "link_loss"})

#: kind -> {param: (type, required)}; the params each kind accepts.
KINDS: Mapping[str, Mapping[str, tuple[type | tuple[type, ...], bool]]] = {
    "drop": {"probability": ((int, float), False), "every": (int, False)},
    "stop": {},
    "delay": {"seconds": ((int, float), True)},
    "duplicate": {"copies": (int, False)},
    "corrupt": {"bits": (list, False), "flips": (int, False)},
    "crc": {},
    "counter": {"mode": (str, True), "step": (int, False)},
    "freeze": {"signal": (str, True)},
    "set": {"signal": (str, True), "value": ((int, float), False), "offset": ((int, float), False)},
    "replay": {"age": ((int, float), True)},
    "bus_off": {},
    "kill": {},
    "hang": {},
    "restart": {},
    "spoof": {
        "signals": (dict, True),
        "rate": ((int, float), False),
        "follow_counter": (bool, False),
    },
    "replay_attack": {"age": ((int, float), False), "trace": (str, False)},
    "babble": {"id": ((int, str), False), "rate": ((int, float), False)},
    "error_frames": {"rate": ((int, float), False)},
    "link_outage": {},
    "link_delay": {"seconds": ((int, float), True)},
    "link_loss": {"probability": ((int, float), True)},
}
#: Kinds that need one message of the DBC (they decode or encode its signals).
NEEDS_MESSAGE = frozenset({"crc", "counter", "freeze", "set", "spoof", "replay_attack"})
NEEDS_NODE = frozenset({"bus_off", *NODE_KINDS})
TIME_BASES = ("scenario", "node")
DEFAULT_SKIP_STEP = 5  # counter "skip": beyond the receivers' 3 tolerated lost frames
DEFAULT_BABBLE_RATE = 4000.0  # frames/s: above 100 % of 500 kbit/s with 8-byte frames
DEFAULT_ERROR_FRAME_RATE = 100.0  # frames/s


class FaultPlanError(ValueError):
    """A fault plan that cannot be used; the message names the file and the entry."""


@dataclass(frozen=True)
class Fault:
    index: int  # position in the plan (stats and logs name it)
    kind: str
    start: float  # s on the plan's time base
    end: float  # s; inf: until the run ends
    message: str | None = None
    frame_id: int | None = None
    node: str | None = None
    direction: str = "tx"  # "tx": applied by the sender; "rx": by the receiving ``node``
    params: Mapping[str, Any] = field(default_factory=dict)

    def active(self, t: float | None) -> bool:
        return t is not None and self.start <= t < self.end

    @property
    def label(self) -> str:
        target = self.message or (f"0x{self.frame_id:X}" if self.frame_id is not None else "")
        where = " ".join(x for x in (target, f"@{self.node}" if self.node else "") if x)
        return f"#{self.index} {self.kind} {where} [{self.start:g}, {self.end:g})"

    def matches(self, frame_id: int) -> bool:
        """Does this frame fault (already chosen for its node) concern ``frame_id``?"""
        return self.frame_id is None or frame_id == self.frame_id


@dataclass(frozen=True)
class FaultPlan:
    faults: tuple[Fault, ...]
    seed: int = 0
    time_base: str = "scenario"
    source: str = "<plan>"
    raw: Mapping[str, Any] = field(default_factory=dict, repr=False)

    # -- loading -------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path, matrix: Matrix) -> FaultPlan:
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise FaultPlanError(f"{path}: cannot read the fault plan ({exc.strerror})") from None
        try:
            data = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
        except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
            raise FaultPlanError(f"{path}: not valid {path.suffix[1:].upper()}: {exc}") from None
        return cls.from_dict(data, matrix, source=str(path))

    @classmethod
    def from_dict(
        cls, data: Mapping[str, Any], matrix: Matrix, *, source: str = "<plan>"
    ) -> FaultPlan:
        if not isinstance(data, Mapping):
            raise FaultPlanError(f"{source}: a fault plan is a table with a 'faults' list")
        unknown = set(data) - {"seed", "time_base", "faults"}
        if unknown:
            raise FaultPlanError(f"{source}: unknown top-level keys {sorted(unknown)}")
        entries = data.get("faults", [])
        if not isinstance(entries, Sequence) or isinstance(entries, str):
            raise FaultPlanError(f"{source}: 'faults' must be a list of tables")
        time_base = data.get("time_base", "scenario")
        if time_base not in TIME_BASES:
            raise FaultPlanError(f"{source}: time_base {time_base!r}: choose from {TIME_BASES}")
        seed = data.get("seed", 0)
        if not isinstance(seed, int) or isinstance(seed, bool):
            raise FaultPlanError(f"{source}: seed must be an integer, got {seed!r}")
        faults = tuple(
            _parse_fault(i, entry, matrix, f"{source}: faults[{i}]")
            for i, entry in enumerate(entries)
        )
        link = [f for f in faults if f.kind in LINK_KINDS]
        if link and time_base != "scenario":
            raise FaultPlanError(
                f"{source}: faults[{link[0].index}] ({link[0].kind}): the link runs on the "
                'scenario time base (time_base = "scenario")'
            )
        return cls(faults, seed, time_base, source, dict(data))

    def write(self, path: Path) -> Path:
        """The plan as JSON at ``path`` (what ``--faults`` reads)."""
        path.write_text(json.dumps(self.raw, indent=2))
        return path

    # -- what concerns whom ----------------------------------------------------------------
    def frame_faults(self, node: str, matrix: Matrix) -> tuple[Fault, ...]:
        """Frame faults ``node`` applies: to what it sends, or (rx) to what it receives."""
        mine = []
        for fault in self.faults:
            if fault.kind not in FRAME_KINDS:
                continue
            if fault.node is not None:  # rx faults and bus-off name their node; tx may
                if fault.node == node:
                    mine.append(fault)
            elif node in _sender_of(fault, matrix):
                mine.append(fault)
        return tuple(mine)

    def node_faults(self, node: str) -> tuple[Fault, ...]:
        return tuple(f for f in self.faults if f.kind in NODE_KINDS and f.node == node)

    @property
    def attacks(self) -> tuple[Fault, ...]:
        return tuple(f for f in self.faults if f.kind in ATTACK_KINDS)

    @property
    def link_faults(self) -> tuple[Fault, ...]:
        """Faults of the cloud link (bench.cloud_link), not of any CAN node."""
        return tuple(f for f in self.faults if f.kind in LINK_KINDS)

    @property
    def babbles(self) -> tuple[Fault, ...]:
        """Babbling idiots: every node's sends lose arbitration to them (see bus.py)."""
        return tuple(f for f in self.faults if f.kind == "babble")


def _sender_of(fault: Fault, matrix: Matrix) -> set[str]:
    spec = matrix.by_id.get(fault.frame_id) if fault.frame_id is not None else None
    return set(spec.senders) if spec is not None else set()


def parse_frame_id(value: object, where: str) -> int:
    if isinstance(value, bool):
        raise FaultPlanError(f"{where}: id {value!r} is not an identifier")
    if isinstance(value, int):
        frame_id = value
    elif isinstance(value, str):
        try:
            frame_id = int(value, 0)
        except ValueError:
            raise FaultPlanError(f"{where}: id {value!r} is not a number (e.g. 0x120)") from None
    else:
        raise FaultPlanError(f"{where}: id {value!r} is not a number (e.g. 0x120)")
    if not 0 <= frame_id < 1 << 29:
        raise FaultPlanError(f"{where}: id 0x{frame_id:X} is outside 29 bits")
    return frame_id


def _time(entry: Mapping[str, Any], key: str, default: float, where: str) -> float:
    value = entry.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | float) or math.isnan(value):
        raise FaultPlanError(f"{where}: {key} must be a number of seconds, got {value!r}")
    return float(value)


def _parse_fault(index: int, entry: object, matrix: Matrix, where: str) -> Fault:
    if not isinstance(entry, Mapping):
        raise FaultPlanError(f"{where}: each fault is a table, got {entry!r}")
    kind = str(entry.get("kind"))
    if kind not in KINDS:
        raise FaultPlanError(f"{where}: kind {entry.get('kind')!r}: choose from {sorted(KINDS)}")
    where = f"{where} ({kind})"
    unknown = set(entry) - {"kind", "message", "id", "node", "start", "end", "direction", "params"}
    if unknown:
        raise FaultPlanError(f"{where}: unknown keys {sorted(unknown)}")
    start = _time(entry, "start", 0.0, where)
    end = _time(entry, "end", math.inf, where)
    if end < start:
        raise FaultPlanError(f"{where}: end {end:g} is before start {start:g}")
    direction = entry.get("direction", "tx")
    if direction not in ("tx", "rx"):
        raise FaultPlanError(f"{where}: direction {direction!r}: 'tx' or 'rx'")
    spec, frame_id = _target(entry, matrix, where)
    node = entry.get("node")
    if kind in LINK_KINDS and (spec is not None or frame_id is not None or node is not None):
        raise FaultPlanError(f"{where}: a link fault takes no message, id or node")
    if node is not None and node not in matrix.nodes:
        raise FaultPlanError(f"{where}: no node {node!r} in the DBC (nodes: {matrix.nodes})")
    if kind in NEEDS_NODE and node is None:
        raise FaultPlanError(f"{where}: give the node it happens to")
    if kind in NEEDS_MESSAGE and spec is None:
        raise FaultPlanError(f'{where}: give the DBC message (message = "NAME")')
    if direction == "rx":
        if kind not in {"drop", "stop", "delay", "duplicate", "corrupt"}:
            raise FaultPlanError(f"{where}: only drop/stop/delay/duplicate/corrupt can be rx")
        if node is None:
            raise FaultPlanError(f"{where}: an rx fault needs the receiving node")
    elif kind in FRAME_KINDS and node is None and spec is None:
        raise FaultPlanError(
            f"{where}: give the DBC message, the sending node, or an id with its sending node"
        )
    if (
        kind in FRAME_KINDS
        and direction == "tx"
        and spec is not None
        and node is not None
        and node not in spec.senders
    ):
        raise FaultPlanError(f"{where}: {node} does not send {spec.name} (senders: {spec.senders})")
    params = entry.get("params", {})
    if not isinstance(params, Mapping):
        raise FaultPlanError(f"{where}: params must be a table, got {params!r}")
    _check_params(kind, params, spec, where)
    return Fault(
        index,
        kind,
        start,
        end,
        spec.name if spec is not None else entry.get("message"),
        frame_id,
        node,
        direction,
        dict(params),
    )


def _target(
    entry: Mapping[str, Any], matrix: Matrix, where: str
) -> tuple[MessageSpec | None, int | None]:
    name, raw_id = entry.get("message"), entry.get("id")
    if name is not None and raw_id is not None:
        raise FaultPlanError(f"{where}: give message or id, not both")
    if name is not None:
        spec = matrix.by_name.get(str(name))
        if spec is None:
            raise FaultPlanError(f"{where}: no message {name!r} in {matrix.path or 'the DBC'}")
        return spec, spec.frame_id
    if raw_id is not None:
        frame_id = parse_frame_id(raw_id, where)
        return matrix.by_id.get(frame_id), frame_id
    return None, None


def _check_params(
    kind: str, params: Mapping[str, Any], spec: MessageSpec | None, where: str
) -> None:
    allowed = KINDS[kind]
    unknown = set(params) - set(allowed)
    if unknown:
        raise FaultPlanError(
            f"{where}: unknown params {sorted(unknown)} (it takes {sorted(allowed) or 'none'})"
        )
    for name, (types, required) in allowed.items():
        if name not in params:
            if required:
                raise FaultPlanError(f"{where}: params.{name} is required")
            continue
        value = params[name]
        if isinstance(value, bool) and types is not bool:
            raise FaultPlanError(f"{where}: params.{name} = {value!r} has the wrong type")
        if not isinstance(value, types):
            raise FaultPlanError(f"{where}: params.{name} = {value!r} has the wrong type")
    _check_values(kind, params, spec, where)


def _check_values(
    kind: str, params: Mapping[str, Any], spec: MessageSpec | None, where: str
) -> None:
    def positive(name: str) -> None:
        if name in params and not params[name] > 0:
            raise FaultPlanError(f"{where}: params.{name} must be > 0, got {params[name]!r}")

    for name in ("seconds", "age", "rate", "every", "copies", "flips", "step"):
        positive(name)
    if kind == "link_loss" and not 0.0 < params["probability"] <= 1.0:
        raise FaultPlanError(
            f"{where}: params.probability must be in (0, 1], got {params['probability']!r}"
        )
    if kind == "drop":
        if "probability" in params and "every" in params:
            raise FaultPlanError(f"{where}: give probability or every, not both")
        p = params.get("probability", 1.0)
        if not 0.0 < p <= 1.0:
            raise FaultPlanError(f"{where}: params.probability must be in (0, 1], got {p!r}")
    if kind == "corrupt":
        if "bits" in params and "flips" in params:
            raise FaultPlanError(f"{where}: give bits or flips, not both")
        bits = params.get("bits", [])
        if not all(isinstance(b, int) and not isinstance(b, bool) and b >= 0 for b in bits):
            raise FaultPlanError(f"{where}: params.bits must be bit numbers >= 0, got {bits!r}")
        if spec is not None and any(b >= 8 * spec.length for b in bits):
            raise FaultPlanError(f"{where}: a bit in {bits} is beyond {spec.name}'s payload")
    if kind == "counter":
        if params["mode"] not in ("repeat", "skip"):
            raise FaultPlanError(f"{where}: params.mode {params['mode']!r}: 'repeat' or 'skip'")
        if spec is not None and not spec.counter_modulo:
            raise FaultPlanError(f"{where}: {spec.name} has no alive counter")
    if kind == "crc" and spec is not None and spec.crc_byte is None:
        raise FaultPlanError(f"{where}: {spec.name} has no CRC")
    if kind in ("freeze", "set") and spec is not None:
        signal = params["signal"]
        if signal not in spec.app_signals:
            raise FaultPlanError(
                f"{where}: {spec.name} has no signal {signal!r} (signals: {spec.app_signals})"
            )
    if kind == "set" and ("value" in params) == ("offset" in params):
        raise FaultPlanError(f"{where}: give exactly one of params.value or params.offset")
    if kind == "spoof" and spec is not None:
        unknown = set(params["signals"]) - set(spec.app_signals)
        if unknown:
            raise FaultPlanError(
                f"{where}: {spec.name} has no signals {sorted(unknown)} "
                f"(signals: {spec.app_signals})"
            )
    if kind == "replay_attack" and ("age" in params) == ("trace" in params):
        raise FaultPlanError(f"{where}: give exactly one of params.age or params.trace")
    if kind == "babble" and "id" in params:
        parse_frame_id(params["id"], where)
