"""A real ECU on its own wire: the kernel's CAN gateway (``cangw``) rules from the DBC.

On a HIL bench the device under test often sits on its own CAN channel, and a gateway
passes across only what the DBC says crosses: the frames the ECU receives, towards it, and
the frames it sends, back. Linux does that in the kernel with ``can-gw``; these are its
rules, one exact-identifier filter per message, for can-utils' ``cangw``. The diagnostic
channel crosses too (the ECU's physical and the functional requests towards it, its
responses back): the bench reads a real ECU's fault memory after every run.

    for rule in gateway_rules(matrix, "MAB", bench="vcan0", ecu="vcan1"):
        subprocess.run(["cangw", *rule], check=True)
"""

from __future__ import annotations

from dataclasses import dataclass

from canloop.com.matrix import DiagnosticMessage, Matrix, MessageSpec


@dataclass(frozen=True)
class Route:
    name: str
    frame_id: int
    is_extended_id: bool
    is_fd: bool
    source: str
    destination: str

    @classmethod
    def of(cls, message: MessageSpec | DiagnosticMessage, source: str, destination: str) -> Route:
        if isinstance(message, DiagnosticMessage):  # ISO-TP on 11-bit classic CAN (the DBC)
            return cls(message.name, message.frame_id, False, False, source, destination)
        return cls(
            message.name,
            message.frame_id,
            message.is_extended_id,
            message.is_fd,
            source,
            destination,
        )

    def cangw_arguments(self) -> list[str]:
        """``cangw -A -s SRC -d DST -e -f ID:MASK``: ``-e`` echoes each routed frame to
        the destination's own local sockets (without it, processes on this host listening on
        a vcan destination never see it: can-utils' help says "recommended on vcan");
        ``-X`` for CAN FD frames, which cangw routes only when asked."""
        if self.is_extended_id:
            ident, mask = f"{self.frame_id:08X}", "1FFFFFFF"
        else:
            ident, mask = f"{self.frame_id:03X}", "7FF"
        fd = ["-X"] if self.is_fd else []
        route = ["-A", "-s", self.source, "-d", self.destination, "-e", *fd]
        return [*route, "-f", f"{ident}:{mask}"]


def gateway_routes(matrix: Matrix, node: str, *, bench: str, ecu: str) -> list[Route]:
    """What crosses between the bench's interface and the ECU's for ``node``: every message
    it receives from another sender goes to ``ecu``, every message it sends to ``bench``,
    and its diagnostic requests (physical and functional) in, its responses out."""
    if node not in matrix.nodes:
        raise KeyError(f"no node {node!r} in the DBC (nodes: {matrix.nodes})")
    inbound: list[MessageSpec | DiagnosticMessage] = [
        s for s in matrix.received_by(node) if node not in s.senders
    ]
    outbound: list[MessageSpec | DiagnosticMessage] = list(matrix.sent_by(node))
    inbound += [d for d in matrix.diagnostic if d.request and d.ecu in (node, None)]
    outbound += [d for d in matrix.diagnostic if not d.request and d.ecu == node]
    return [Route.of(s, bench, ecu) for s in inbound] + [Route.of(s, ecu, bench) for s in outbound]


def gateway_rules(matrix: Matrix, node: str, *, bench: str, ecu: str) -> list[list[str]]:
    """:func:`gateway_routes` as ``cangw`` argument lists."""
    return [route.cangw_arguments() for route in gateway_routes(matrix, node, bench=bench, ecu=ecu)]
