"""An emulated ECU's diagnostics, put together: its description, fault memory, UDS server
and ISO-TP port, attached to its node (called by canloop.runner for every node that
has a description under dbc/diag/).

What the server may see and do in the ECU (:class:`~canloop.diag.uds_server.EcuAccess`):
live DIDs read the node's last received and sent signals (``rx:Message.Signal``,
``tx:Message.Signal``), its state and clock; CommunicationControl pauses the node's cyclic
messages or its normal reception; ECUReset restarts the node's supervision and
application and opens a new operation cycle of the fault memory, which survives the reset
as NVRAM would. Supervision reports into the fault memory every cycle
(canloop.diag.supervision): COM's receive checks, and the application's own
(``app.diagnostic_checks(now)``).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import Any

from canloop.com.node import Node
from canloop.diag.description import DESCRIPTION_DIR, DiagDescription, load
from canloop.diag.fault_memory import FaultMemory
from canloop.diag.port import DiagPort
from canloop.diag.supervision import Supervision
from canloop.diag.uds_server import EcuAccess, UdsServer

log = logging.getLogger(__name__)


def has_description(node_name: str) -> bool:
    return (DESCRIPTION_DIR / f"{node_name.lower()}.toml").is_file()


def description_of(node_name: str) -> DiagDescription | None:
    """The node's diagnostic description, None for a node without one."""
    return load(node_name) if has_description(node_name) else None


def receive_ids(description: DiagDescription | None) -> frozenset[int]:
    """The CAN IDs an ECU's diagnostic port receives: its physical and the functional
    request ID (none without a description)."""
    if description is None:
        return frozenset()
    return frozenset({description.request_id, description.functional_id})


def request_ids(node_name: str) -> frozenset[int]:
    """The CAN IDs the node's diagnostic port receives (none without a description)."""
    return receive_ids(description_of(node_name))


def attach(node: Node, app: Any, description: DiagDescription | None = None) -> DiagPort:
    """Give ``node`` its diagnostics; ``app`` may offer ``calibration`` (a dict it reads its
    calibratable parameters from) and ``reset()``."""
    description = description or load(node.name)
    memory = FaultMemory(description.dtcs, description.fault_memory)
    calibration: dict[str, float] = getattr(app, "calibration", None) or {}
    for did in description.dids.values():
        if did.calibration is not None and did.calibration not in calibration:
            raise KeyError(
                f"{description.path}: DID 0x{did.ident:04X} calibrates {did.calibration!r}, "
                f"which the {node.name} application does not have"
            )
    cyclic = [name for name, spec in node.tx.specs.items() if spec.cycle_time]
    port: DiagPort

    def reader(source: str) -> Callable[[], float]:
        """How to read a DID source, worked out once: live DIDs are read every snapshot."""
        if source == "time":
            return lambda: port.now
        if source == "node_state":
            return lambda: float(int(node.state))
        kind, _, path = source.partition(":")
        message, _, signal = path.partition(".")
        if kind not in ("rx", "tx"):
            raise KeyError(f"{description.path}: unknown DID source {source!r}")

        def read() -> float:
            if kind == "rx":
                snapshot = node.rx.latest(message)  # node.rx: an ECUReset makes a new one
                found = snapshot.signals.get(signal) if snapshot is not None else None
            else:
                found = node.tx.values.get((message, None), {}).get(signal)
            return 0.0 if found is None or math.isnan(found) else float(found)

        return read

    readers: dict[str, Callable[[], float]] = {}  # by source, on first read

    def value(source: str) -> float:
        found = readers.get(source)
        if found is None:
            found = readers[source] = reader(source)
        return found()

    def communication(rx: bool, tx: bool) -> None:
        node.rx_enabled = rx
        node.paused = set() if tx else set(cyclic)
        log.info("%s: communication control: rx %s, tx %s", node.name, rx, tx)

    def reset(kind: int) -> None:
        log.info("%s: ECU reset (0x%02X)", node.name, kind)
        node.restart()
        memory.new_operation_cycle()
        restart_app = getattr(app, "reset", None)
        if callable(restart_app):
            restart_app()

    access = EcuAccess(
        value=value, calibration=calibration, reset=reset, communication=communication
    )
    snapshot_dids = [description.dids[i] for i in description.fault_memory.snapshot_dids]

    def snapshot() -> dict[int, float]:
        return {d.ident: value(d.source) for d in snapshot_dids if d.source is not None}

    checks = getattr(app, "diagnostic_checks", None)
    supervision = Supervision(
        description,
        memory,
        receiver=lambda: node.rx,
        in_grace=node.in_startup_grace,
        snapshot=snapshot,
        app_checks=checks if callable(checks) else lambda now: {},
    )
    port = DiagPort(UdsServer(description, memory, access), node.transmit, supervision)
    node.attach_diagnostics(port)
    return port
