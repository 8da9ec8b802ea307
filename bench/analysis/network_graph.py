"""A picture of the network: the communication matrix as a Graphviz DOT graph.

ECUs are boxes; every message travels from its sender into a message box (a table row with
its ID, cycle time and protection) and from there to each of its receivers, so one
broadcast reads as one fan-out. Messages with the same sender and the same receivers share
one box; the nodes' heartbeats (``<node>_Heartbeat``, all to the same receivers) share
another, each sender's arrow pointing at its own row. Ground truth, which no ECU may
receive, is dashed. The diagnostic channel (UDS on ISO-TP: the tester's requests, each ECU's
responses; :attr:`Matrix.diagnostic`) is dotted, and left out of the flow order: it is a
side channel, not the data flow the picture reads along.

Pure: a :class:`~canloop.com.matrix.Matrix` in, DOT source out, every list in a fixed
order (nodes by :func:`flow_order`, ties by name; boxes and arrows by frame ID; colours by
name), so the same DBC always gives byte-identical DOT and the committed
``docs/network.dot`` can be compared with a fresh one. The DOT carries a fingerprint of
itself as its graph ``comment``, which Graphviz copies into the SVG: a rendered picture
says which DOT it was made from.
"""

from __future__ import annotations

import hashlib
from collections import Counter, defaultdict
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from html import escape
from itertools import permutations

import graphviz

from canloop.com.matrix import Matrix, MessageSpec, nominal_bus_load

GROUND_TRUTH_WORDS = ("ground truth", "groundtruth")
HEARTBEAT_SUFFIX = "_Heartbeat"
HEARTBEAT_BOX = "heartbeats"
FINGERPRINT_PREFIX = "canloop network graph, DOT sha256 "

# Fill (node box, its message rows) and stroke (its arrows, borders) per node, given in
# sorted name order: pale fills with dark strokes of the same hue, legible on white.
_PALETTE = (
    ("#d9ead3", "#38761d"),
    ("#cfe2f3", "#1c4587"),
    ("#fce5cd", "#b45f06"),
    ("#ead1dc", "#741b47"),
    ("#fff2cc", "#7f6000"),
    ("#d0e0e3", "#134f5c"),
    ("#f4cccc", "#990000"),
    ("#d9d2e9", "#351c75"),
)
_GROUND_TRUTH_STROKE = "#666666"
_FONT = "Helvetica"
_EXHAUSTIVE_NODES = 7  # 5040 orders


@dataclass(frozen=True)
class MessageRow:
    """One message as the picture shows it."""

    name: str
    frame_id: int
    is_extended_id: bool
    senders: tuple[str, ...]
    receivers: tuple[str, ...]
    cycle_ms: float | None
    frames_per_cycle: int
    e2e: bool
    mac_bits: int | None
    ground_truth: bool
    load_percent: float
    diagnostic: bool = False

    @property
    def id_text(self) -> str:
        return f"0x{self.frame_id:08X}" if self.is_extended_id else f"0x{self.frame_id:03X}"

    @property
    def cycle_text(self) -> str:
        if self.cycle_ms is None:
            return "event"
        burst = f" ×{self.frames_per_cycle}" if self.frames_per_cycle > 1 else ""
        return f"{self.cycle_ms:g} ms{burst}"

    @property
    def marks(self) -> tuple[str, ...]:
        marks = []
        if self.e2e:
            marks.append("E2E")
        if self.mac_bits is not None:
            marks.append(f"SecOC {self.mac_bits}b")
        if self.ground_truth:
            marks.append("ground truth")
        if self.diagnostic:
            marks.append("UDS")
        return tuple(marks)


@dataclass(frozen=True)
class MessageBox:
    """Messages drawn together: one sender set (or the heartbeats), one receiver set."""

    key: str  # DOT node ID
    rows: tuple[MessageRow, ...]
    receivers: tuple[str, ...]
    per_row_senders: bool  # arrows go to each row's port (the heartbeat box)

    @property
    def ground_truth(self) -> bool:
        return all(row.ground_truth for row in self.rows)

    @property
    def diagnostic(self) -> bool:
        return all(row.diagnostic for row in self.rows)


@dataclass(frozen=True)
class Node:
    name: str
    comment: str
    sends: int  # messages
    tx_load_percent: float
    fill: str
    stroke: str


@dataclass(frozen=True)
class Arrow:
    tail: str  # a node name or a box key
    head: str
    port: str | None  # the row of the head box the arrow points at
    upstream: bool  # against the picture's top-to-bottom flow


@dataclass(frozen=True)
class NetworkGraph:
    title: str
    bitrate: int
    load_percent: float
    nodes: tuple[Node, ...]  # in flow order, see :func:`flow_order`
    boxes: tuple[MessageBox, ...]

    def arrows(self) -> list[Arrow]:
        """Every arrow, sender -> box -> receiver, box by box.

        A box whose messages go upstream (a receiver before a sender in flow order) stays
        beside its sender and its arrows to earlier receivers go up; a broadcast to only
        earlier nodes from one sender (scenario control) sits above its receivers instead,
        so one long arrow climbs rather than one per receiver.
        """
        rank = {node.name: i for i, node in enumerate(self.nodes)}
        arrows = []
        for box in self.boxes:
            senders = sorted({s for row in box.rows for s in row.senders})
            lowest = max(rank[s] for s in senders) if senders else -1
            near_receivers = (
                bool(senders)
                and len(box.receivers) > len(senders)
                and max(rank[r] for r in box.receivers) < min(rank[s] for s in senders)
            )
            for row in box.rows:
                for sender in row.senders:
                    port = row.name if box.per_row_senders else None
                    arrow = Arrow(sender, box.key, port, upstream=near_receivers)
                    if arrow not in arrows:
                        arrows.append(arrow)
            arrows += [
                Arrow(box.key, r, None, upstream=not near_receivers and rank[r] <= lowest)
                for r in box.receivers
            ]
        return arrows


def is_ground_truth(spec: MessageSpec) -> bool:
    """Ground truth by the DBC's own words: its name or comment says so."""
    text = f"{spec.name} {spec.message.comment or ''}".lower()
    return any(word in text for word in GROUND_TRUTH_WORDS)


def network_graph(matrix: Matrix) -> NetworkGraph:
    """The picture's content: nodes in flow order, boxes by their lowest ID."""
    load_rows, total = nominal_bus_load(matrix)
    load = {row.name: row.load_percent for row in load_rows}
    com_rows = [_row(spec, load.get(spec.name, 0.0)) for spec in matrix.messages]
    rows = com_rows + _diagnostic_rows(matrix)
    names = sorted(set(matrix.nodes) | {n for row in rows for n in (*row.senders, *row.receivers)})
    comments = {node.name: str(node.comment or "") for node in matrix.db.nodes}
    tx: dict[str, float] = defaultdict(float)
    sends: Counter[str] = Counter()
    for row in rows:
        for sender in row.senders:
            tx[sender] += row.load_percent
            sends[sender] += 1
    colours = {name: _PALETTE[i % len(_PALETTE)] for i, name in enumerate(names)}
    pairs = Counter((s, r) for row in com_rows for s in row.senders for r in row.receivers)
    nodes = tuple(
        Node(name, comments.get(name, ""), sends[name], tx[name], *colours[name])
        for name in flow_order(names, pairs)
    )
    title = f"Communication matrix of {matrix.path.name}" if matrix.path else "Communication matrix"
    return NetworkGraph(title, matrix.bitrate, total, nodes, _boxes(rows))


def flow_order(names: Iterable[str], pairs: Mapping[tuple[str, str], int]) -> tuple[str, ...]:
    """The node order that sends the fewest (message, receiver) pairs upstream, the first
    such in sorted order: the picture then reads top to bottom along the data flow
    (``PLANT -> ENV -> EPC -> MAB``, results to ``BENCH``). Exhaustive, so only for
    small networks; above ``_EXHAUSTIVE_NODES`` nodes, sorted by name."""
    names = sorted(names)
    if len(names) > _EXHAUSTIVE_NODES:
        return tuple(names)

    def upstream(order: tuple[str, ...]) -> int:
        rank = {name: i for i, name in enumerate(order)}
        return sum(n for (s, r), n in pairs.items() if rank[r] < rank[s])

    return min(permutations(names), key=upstream)


def _row(spec: MessageSpec, load_percent: float) -> MessageRow:
    return MessageRow(
        name=spec.name,
        frame_id=spec.frame_id,
        is_extended_id=spec.is_extended_id,
        senders=tuple(sorted(spec.senders)),
        receivers=tuple(sorted(spec.receivers - set(spec.senders))),
        cycle_ms=spec.cycle_time * 1e3 if spec.cycle_time else None,
        frames_per_cycle=spec.frames_per_cycle,
        e2e=spec.e2e,
        mac_bits=spec.secoc.mac_length if spec.secoc else None,
        ground_truth=is_ground_truth(spec),
        load_percent=load_percent,
    )


def _diagnostic_rows(matrix: Matrix) -> list[MessageRow]:
    """The diagnostic messages as rows: a physical request to its ECU, the functional one to
    every ECU that answers, a response to every tester that asks."""
    testers = tuple(sorted({d.sender for d in matrix.diagnostic if d.request}))
    ecus = tuple(sorted({d.sender for d in matrix.diagnostic if not d.request}))
    return [
        MessageRow(
            name=d.name,
            frame_id=d.frame_id,
            is_extended_id=False,
            senders=(d.sender,),
            receivers=((d.ecu,) if d.ecu else ecus) if d.request else testers,
            cycle_ms=None,
            frames_per_cycle=1,
            e2e=False,
            mac_bits=None,
            ground_truth=False,
            load_percent=0.0,
            diagnostic=True,
        )
        for d in matrix.diagnostic
    ]


def _boxes(rows: Iterable[MessageRow]) -> tuple[MessageBox, ...]:
    rows = sorted(rows, key=lambda r: (r.is_extended_id, r.frame_id))
    heartbeats = [r for r in rows if r.name in {f"{s}{HEARTBEAT_SUFFIX}" for s in r.senders}]
    if len(heartbeats) < 2 or len({r.receivers for r in heartbeats}) != 1:
        heartbeats = []  # drawn with the rest: one box would claim wrong receivers
    groups: dict[tuple[tuple[str, ...], tuple[str, ...], bool, bool], list[MessageRow]] = {}
    for row in rows:
        if row not in heartbeats:
            key = (row.senders, row.receivers, row.ground_truth, row.diagnostic)
            groups.setdefault(key, []).append(row)
    boxes = [
        MessageBox(_box_key(members[0]), tuple(members), receivers, False)
        for (_, receivers, _, _), members in groups.items()
    ]
    if heartbeats:
        boxes.append(MessageBox(HEARTBEAT_BOX, tuple(heartbeats), heartbeats[0].receivers, True))
    return tuple(sorted(boxes, key=lambda b: (b.rows[0].is_extended_id, b.rows[0].frame_id)))


def _box_key(row: MessageRow) -> str:
    return f"m{row.frame_id:X}{'x' if row.is_extended_id else ''}"


def to_dot(graph: NetworkGraph, dpi: int | None = None) -> str:
    """DOT source of ``graph``, fingerprinted (see the module doc); ``dpi`` for bitmaps."""
    body = _digraph(graph, comment="", dpi=dpi).source
    digest = hashlib.sha256(body.encode()).hexdigest()[:16]
    return _digraph(graph, comment=FINGERPRINT_PREFIX + digest, dpi=dpi).source


def fingerprint(dot_source: str) -> str | None:
    """The fingerprint a DOT or SVG text carries, if any."""
    start = dot_source.find(FINGERPRINT_PREFIX)
    if start < 0:
        return None
    start += len(FINGERPRINT_PREFIX)
    return dot_source[start : start + 16]


def _digraph(graph: NetworkGraph, comment: str, dpi: int | None) -> graphviz.Digraph:
    dot: graphviz.Digraph = graphviz.Digraph("canloop_network")
    if dpi is not None:
        dot.attr("graph", dpi=str(dpi))
    dot.attr(
        "graph",
        comment=comment,
        rankdir="TB",
        nodesep="0.25",
        ranksep="0.7",
        labelloc="t",
        fontname=_FONT,
        label=_title(graph),
        bgcolor="white",
    )
    dot.attr("node", fontname=_FONT, fontsize="11")
    dot.attr("edge", arrowsize="0.7", penwidth="1.4")
    for node in graph.nodes:
        dot.node(
            node.name,
            label=_node_label(node),
            shape="box",
            style="rounded,filled,bold",
            fillcolor=node.fill,
            color=node.stroke,
            margin="0.15,0.08",
        )
    colours = {node.name: node for node in graph.nodes}
    for box in graph.boxes:
        dot.node(box.key, label=_box_label(box, colours), shape="plain")
    boxes = {box.key: box for box in graph.boxes}
    for arrow in graph.arrows():
        box = boxes[arrow.head] if arrow.tail in colours else boxes[arrow.tail]
        stroke = colours[arrow.tail].stroke if arrow.tail in colours else _box_stroke(box, colours)
        head = f"{arrow.head}:{arrow.port}:w" if arrow.port else arrow.head  # rows: from the left
        # An upstream arrow is written head -> tail and drawn backwards (dir=back): it still
        # ranks the layout the right way round, and dot routes it around the side instead
        # of through the middle as it does with constraint=false.
        ends = (head, arrow.tail) if arrow.upstream else (arrow.tail, head)
        attrs = {"color": _GROUND_TRUTH_STROKE if box.ground_truth else stroke}
        if box.ground_truth:
            attrs["style"] = "dashed"
        if box.diagnostic:  # a side channel: thin and dotted, the control flow stands out
            attrs["style"], attrs["penwidth"] = "dotted", "1.0"
        if arrow.upstream:
            attrs["dir"] = "back"
        if box.per_row_senders:  # heartbeats are housekeeping: thin, the control flow stands out
            attrs["penwidth"] = "0.8"
        dot.edge(*ends, **attrs)
    return dot


def _box_stroke(box: MessageBox, nodes: Mapping[str, Node]) -> str:
    senders = {s for row in box.rows for s in row.senders}
    return nodes[next(iter(senders))].stroke if len(senders) == 1 else "#444444"


def _title(graph: NetworkGraph) -> str:
    rows = [row for box in graph.boxes for row in box.rows]
    truth_receivers = sorted({r for row in rows if row.ground_truth for r in row.receivers})
    legend = (
        "Arrows: sender → message → each receiver, in the sender's colour. A row: ID (hex), "
        "name, cycle time<BR/>(×n: n multiplexed frames per cycle), E2E: alive counter + "
        "CRC-8, SecOC nb: n-bit truncated AES-CMAC."
    )
    if truth_receivers:
        legend += f" Dashed: ground truth, to {escape(', '.join(truth_receivers))} only."
    if any(row.diagnostic for row in rows):
        legend += " Dotted: UDS diagnostics on ISO-TP, event driven."
    com = sum(not row.diagnostic for row in rows)
    diagnostic = len(rows) - com
    also = f" and {diagnostic} diagnostic ones" if diagnostic else ""
    return (
        "<"
        f'<FONT POINT-SIZE="18"><B>{escape(graph.title)}</B></FONT><BR/>'
        f'<FONT POINT-SIZE="13">{com} messages{also} · CAN {graph.bitrate // 1000} '
        f"kbit/s · nominal bus load <B>{graph.load_percent:.1f} %</B> "
        "(DBC cycle times, worst-case bit stuffing)</FONT><BR/>"
        f'<FONT POINT-SIZE="11" COLOR="#444444">{legend}</FONT><BR/> '
        ">"
    )


def _node_label(node: Node) -> str:
    comment = escape(_wrap(node.comment, 34)).replace("\n", "<BR/>")
    about = f'<FONT POINT-SIZE="9">{comment}</FONT><BR/>' if comment else ""  # no empty FONT
    return (
        "<"
        f'<FONT POINT-SIZE="16"><B>{escape(node.name)}</B></FONT><BR/>{about}'
        f'<FONT POINT-SIZE="10">{_sends(node)}</FONT>'
        ">"
    )


def _sends(node: Node) -> str:
    if not node.sends:
        return "sends nothing"
    return f"sends {node.tx_load_percent:.1f} % of the bus"


def _box_label(box: MessageBox, nodes: Mapping[str, Node]) -> str:
    border = _GROUND_TRUTH_STROKE if box.ground_truth else _box_stroke(box, nodes)
    cells = []
    for row in box.rows:
        fill = nodes[row.senders[0]].fill if row.senders else "white"
        marks = f'<FONT COLOR="#990000">{escape(" ".join(row.marks))}</FONT>' if row.marks else ""
        port = f' PORT="{escape(row.name)}"' if box.per_row_senders else ""
        cells.append(
            f'<TR><TD ALIGN="LEFT"{port}><FONT FACE="Courier">{row.id_text}</FONT></TD>'
            f'<TD ALIGN="LEFT"><B>{escape(row.name)}</B></TD>'
            f'<TD ALIGN="RIGHT">{escape(row.cycle_text)}</TD>'
            f'<TD ALIGN="LEFT">{marks}</TD></TR>'
        )
        cells[-1] = cells[-1].replace("<TD", f'<TD BGCOLOR="{fill}"')
    style = ' STYLE="DASHED"' if box.ground_truth else ' STYLE="DOTTED"' if box.diagnostic else ""
    return (
        f'<<TABLE BORDER="1" CELLBORDER="0" CELLSPACING="0" CELLPADDING="3" '
        f'COLOR="{border}"{style}>{"".join(cells)}</TABLE>>'
    )


def _wrap(text: str, width: int) -> str:
    lines: list[str] = []
    for word in text.split():
        if lines and len(lines[-1]) + 1 + len(word) <= width:
            lines[-1] += " " + word
        else:
            lines.append(word)
    return "\n".join(lines)
