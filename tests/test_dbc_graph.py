"""``canloop dbc --graph``: the picture of the network says what the DBC says, no more.

The DOT is read back with a small parser of the statements the graphviz package writes, and
every expectation is taken from cantools' own view of the DBC, not from the graph module.
"""

from __future__ import annotations

import html
import re
import shutil
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import cantools
import pytest

from bench.analysis.network_graph import fingerprint, flow_order, network_graph, to_dot
from bench.cli.main import main
from canloop import DEFAULT_DBC
from canloop.com.matrix import Matrix, nominal_bus_load

ROOT = Path(__file__).resolve().parent.parent
COMMITTED_DOT = ROOT / "docs" / "network.dot"
COMMITTED_SVG = ROOT / "docs" / "network.svg"
REGENERATE = "canloop dbc --graph docs/network.dot --graph docs/network.svg"
SVG = "{http://www.w3.org/2000/svg}"
needs_dot = pytest.mark.skipif(
    shutil.which("dot") is None,
    reason="Graphviz's dot program is not installed (apt-get install graphviz)",
)

_NODE = re.compile(r"^\t(\S+) \[label=<(.*)>(?: [^<>]*)?\]$")
_EDGE = re.compile(r"^\t(\S+) -> (\S+)(?: \[(.*)\])?$")
_CELL = re.compile(r"<TD([^>]*)>(.*?)</TD>")


@dataclass(frozen=True)
class Row:
    id_text: str
    name: str
    cycle: str
    marks: str
    port: str | None


@dataclass(frozen=True)
class Edge:
    tail: str
    head: str  # a node, or a box
    port: str | None
    attrs: str


@dataclass
class Dot:
    labels: dict[str, str]  # node ID -> HTML label
    boxes: dict[str, list[Row]]
    edges: list[Edge]  # as drawn: dir=back undone
    written: list[tuple[str, str]]  # (tail, head) as the DOT statements name them


def _text(fragment: str) -> str:
    return html.unescape(re.sub(r"<[^>]*>", "", fragment)).strip()


def parse_dot(source: str) -> Dot:
    dot = Dot({}, {}, [], [])
    for line in source.splitlines():
        if edge := _EDGE.match(line):
            tail, head, attrs = edge.group(1), edge.group(2), edge.group(3) or ""
            dot.written.append((tail.split(":")[0], head.split(":")[0]))
            if "dir=back" in attrs:
                tail, head = head, tail
            box, _, port = head.partition(":")
            dot.edges.append(Edge(tail, box, port.split(":")[0] or None, attrs))
        elif node := _NODE.match(line):
            dot.labels[node.group(1)] = node.group(2)
    for key, label in dot.labels.items():
        if "<TABLE" not in label:
            continue
        rows = []
        for tr in re.findall(r"<TR>(.*?)</TR>", label):
            cells = _CELL.findall(tr)
            port = re.search(r'PORT="([^"]*)"', cells[0][0])
            texts = [_text(content) for _, content in cells]
            rows.append(Row(*texts, port.group(1) if port else None))
        dot.boxes[key] = rows
    return dot


def is_diagnostic(message: cantools.database.can.Message) -> bool:
    attributes = message.dbc.attributes if message.dbc is not None else {}
    return any(
        name in attributes and attributes[name].value == 1
        for name in ("DiagRequest", "DiagResponse")
    )


def receivers(
    message: cantools.database.can.Message, db: cantools.database.can.Database
) -> set[str]:
    """A message's receivers: its signals' in the DBC; a diagnostic message has none, so by
    the DBC's diagnostic convention (its bus comment): a physical request goes to its
    DiagEcu, the functional one to every ECU that responds, a response to the testers."""
    if not is_diagnostic(message):
        return set(message.receivers)
    attributes = message.dbc.attributes  # type: ignore[union-attr]
    responders = {
        m.senders[0]
        for m in db.messages
        if is_diagnostic(m) and "DiagResponse" in m.dbc.attributes  # type: ignore[union-attr]
    }
    testers = {m.senders[0] for m in db.messages if is_diagnostic(m)} - responders
    if "DiagResponse" in attributes:
        return testers
    ecu = attributes["DiagEcu"].value if "DiagEcu" in attributes else ""
    return {ecu} if ecu else responders


def dbc_triples(db: cantools.database.can.Database) -> set[tuple[str, str, str]]:
    """(sender, message, receiver) for every message of the DBC."""
    return {
        (sender, m.name, receiver)
        for m in db.messages
        for sender in m.senders
        for receiver in receivers(m, db)
        if receiver != sender
    }


def drawn_triples(dot: Dot) -> set[tuple[str, str, str]]:
    """(sender, message, receiver) for every path sender -> box row -> receiver drawn."""
    triples = set()
    for box, rows in dot.boxes.items():
        into = [e for e in dot.edges if e.head == box]
        out = [e.head for e in dot.edges if e.tail == box]
        for row in rows:
            for edge in into:
                if edge.port in (None, row.name):
                    triples |= {(edge.tail, row.name, receiver) for receiver in out}
    return triples


@pytest.fixture(scope="module")
def db() -> cantools.database.can.Database:
    return cantools.database.load_file(str(DEFAULT_DBC))


@pytest.fixture(scope="module")
def fresh_dot() -> str:
    return to_dot(network_graph(Matrix.load()))


def test_every_arrow_runs_sender_to_message_to_receiver_as_in_the_dbc(
    fresh_dot: str, db: cantools.database.can.Database
) -> None:
    dot = parse_dot(fresh_dot)
    nodes = {node.name for node in db.nodes}
    assert set(dot.labels) == nodes | set(dot.boxes)
    for edge in dot.edges:  # no node -> node, no box -> box, nothing dangling
        assert (edge.tail in nodes) != (edge.head in nodes), edge
        assert {edge.tail, edge.head} <= set(dot.labels), edge
    expected = dbc_triples(db)
    assert len(expected) >= len(db.messages) > 10  # so this test cannot pass on nothing
    assert drawn_triples(dot) == expected
    drawn_rows = sorted(row.name for rows in dot.boxes.values() for row in rows)
    assert drawn_rows == sorted(m.name for m in db.messages)  # each message exactly once


def test_every_row_gives_the_id_cycle_time_and_protection_of_its_message(
    fresh_dot: str, db: cantools.database.can.Database
) -> None:
    rows = {row.name: row for rows in parse_dot(fresh_dot).boxes.values() for row in rows}
    for message in db.messages:
        row = rows[message.name]
        signals = {s.name: s for s in message.signals}
        assert int(row.id_text, 16) == message.frame_id and len(row.id_text) == 5
        if is_diagnostic(message):
            assert (row.cycle, row.marks) == ("event", "UDS"), message.name
            continue
        mux = next((s for s in message.signals if s.is_multiplexer), None)
        burst = f" ×{int(mux.maximum) + 1}" if mux is not None else ""
        assert row.cycle == f"{message.cycle_time} ms{burst}", message.name
        marks = []
        if {"Counter", "CRC"} <= set(signals):
            marks.append("E2E")
        if "MAC" in signals:
            marks.append(f"SecOC {signals['MAC'].length}b")
        if "GroundTruth" in message.name:
            marks.append("ground truth")
        assert row.marks == " ".join(marks), message.name
    assert rows["MAB_LongCmd"].marks == "E2E SecOC 20b"  # the reading above is the right one
    assert rows["ENV_RadarObject"].cycle == "50 ms ×6"
    assert rows["MAB_DiagResp"].id_text == "0x7E8"


def test_ground_truth_alone_is_dashed_and_heartbeats_share_one_box(fresh_dot: str) -> None:
    dot = parse_dot(fresh_dot)
    truth = [key for key, rows in dot.boxes.items() if rows[0].name == "ENV_GroundTruth"]
    assert len(truth) == 1 and [r.name for r in dot.boxes[truth[0]]] == ["ENV_GroundTruth"]
    assert 'STYLE="DASHED"' in dot.labels[truth[0]]
    dashed = {(e.tail, e.head) for e in dot.edges if "style=dashed" in e.attrs}
    assert dashed == {("ENV", truth[0]), (truth[0], "BENCH")}
    beats = [key for key, rows in dot.boxes.items() if "MAB_Heartbeat" in {r.name for r in rows}]
    rows = dot.boxes[beats[0]]
    assert sorted(r.name for r in rows) == sorted(
        f"{n}_Heartbeat" for n in ("MAB", "EPC", "PLANT", "ENV")
    )
    assert all(row.port == row.name for row in rows)  # each sender's arrow to its own row


def test_title_gives_bus_load_and_each_node_its_share(fresh_dot: str, matrix: Matrix) -> None:
    dot = parse_dot(fresh_dot)
    label = re.search(r"\tgraph \[.*label=<(.*)>", fresh_dot)
    assert label is not None
    title = _text(label.group(1))
    rows, total = nominal_bus_load(matrix)
    assert f"nominal bus load {total:.1f} %" in title and "500 kbit/s" in title
    assert f"{len(matrix.messages)} messages" in title
    load = {row.name: row.load_percent for row in rows}
    for node in matrix.nodes:
        share = sum(load[s.name] for s in matrix.sent_by(node))
        assert f"sends {share:.1f} % of the bus" in _text(dot.labels[node]), node


def test_the_layout_reads_along_the_data_flow(fresh_dot: str) -> None:
    """Upstream arrows are written reversed (dir=back), so the statements form no cycle and
    dot ranks PLANT -> ENV -> EPC -> MAB -> BENCH top to bottom."""
    graph = network_graph(Matrix.load())
    assert [n.name for n in graph.nodes] == ["PLANT", "ENV", "EPC", "MAB", "BENCH"]
    written = parse_dot(fresh_dot).written
    remaining = set(written)
    while remaining:  # peel off sources: a cycle would leave edges behind
        heads = {h for _, h in remaining}
        sources = {t for t, _ in remaining} - heads
        assert sources, f"cycle among {sorted(remaining)}"
        remaining = {(t, h) for t, h in remaining if t not in sources}
    assert any("dir=back" in e.attrs for e in parse_dot(fresh_dot).edges)  # the loop closes


def test_flow_order_sends_fewest_pairs_upstream_ties_by_name() -> None:
    assert flow_order(["c", "b", "a"], {("c", "b"): 1, ("b", "a"): 1}) == ("c", "b", "a")
    assert flow_order(["a", "b"], {("a", "b"): 1, ("b", "a"): 1}) == ("a", "b")
    assert flow_order(["a", "b"], {("a", "b"): 1, ("b", "a"): 2}) == ("b", "a")


def test_same_matrix_in_another_order_gives_the_same_bytes(fresh_dot: str) -> None:
    db = cantools.database.load_file(str(DEFAULT_DBC))
    db.messages.reverse()
    db.nodes.reverse()
    shuffled = Matrix.from_database(db, Path("elsewhere") / DEFAULT_DBC.name)
    assert to_dot(network_graph(shuffled)) == fresh_dot


def test_a_changed_dbc_changes_the_dot_and_its_fingerprint(fresh_dot: str) -> None:
    db = cantools.database.load_file(str(DEFAULT_DBC))
    db.get_message_by_name("PLANT_Pose").cycle_time = 20
    changed = to_dot(network_graph(Matrix.from_database(db, DEFAULT_DBC)))
    rows = {row.name: row for rows in parse_dot(changed).boxes.values() for row in rows}
    assert rows["PLANT_Pose"].cycle == "20 ms"
    assert fingerprint(changed) not in (None, fingerprint(fresh_dot))


def test_committed_dot_is_up_to_date_with_the_dbc(fresh_dot: str) -> None:
    assert COMMITTED_DOT.read_text(encoding="utf-8") == fresh_dot, (
        f"docs/network.dot is stale: run `{REGENERATE}` and commit both files"
    )


def test_committed_svg_was_drawn_from_that_dot_and_names_every_message(
    fresh_dot: str, db: cantools.database.can.Database
) -> None:
    svg = COMMITTED_SVG.read_text(encoding="utf-8")
    assert fingerprint(svg) == fingerprint(fresh_dot), (
        f"docs/network.svg was not drawn from the current DOT: run `{REGENERATE}`"
    )
    tree = ET.fromstring(svg)
    texts = {(t.text or "").strip() for t in tree.iter(f"{SVG}text")}
    titles = {(t.text or "").strip() for t in tree.iter(f"{SVG}title")}
    for message in db.messages:
        assert message.name in texts and f"0x{message.frame_id:03X}" in texts, message.name
    for node in db.nodes:
        assert node.name in texts and node.name in titles
    svg_edges = set()
    for title in titles:
        if "->" in title:  # an edge: "tail->head", a head may name a row port
            tail, head = title.split("->")
            svg_edges.add((tail.split(":")[0], head.split(":")[0]))
    assert svg_edges == set(parse_dot(fresh_dot).written)


def test_cli_writes_dot_without_the_dot_program(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, fresh_dot: str
) -> None:
    monkeypatch.setenv("PATH", str(tmp_path))  # an empty folder: no dot anywhere
    out = tmp_path / "net.dot"
    assert main(["dbc", "--graph", str(out)]) == 0
    assert out.read_text(encoding="utf-8") == fresh_dot


def test_cli_without_dot_program_fails_in_one_clear_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("PATH", str(tmp_path))  # an empty folder: no dot anywhere
    svg, dot = tmp_path / "net.svg", tmp_path / "net.dot"
    assert main(["dbc", "--graph", str(dot), "--graph", str(svg)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "apt-get install graphviz" in err
    assert "dot program" in err and str(svg) in err
    assert not svg.exists() and not dot.exists()  # nothing half written


@pytest.mark.parametrize("name", ["net.jpg", "net", "net.svg.txt"])
def test_cli_rejects_unknown_suffix(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str
) -> None:
    dot = tmp_path / "ok.dot"
    assert main(["dbc", "--graph", str(dot), "--graph", str(tmp_path / name)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and name in err and ".svg, .png, .dot" in err
    assert not dot.exists()


def test_cli_unwritable_file_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["dbc", "--graph", str(tmp_path / "no" / "such" / "net.dot")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cannot write" in err


@needs_dot
def test_cli_draws_svg_and_png(
    tmp_path: Path, db: cantools.database.can.Database, fresh_dot: str
) -> None:
    svg, png = tmp_path / "net.svg", tmp_path / "net.png"
    assert main(["dbc", "--graph", str(svg), "--graph", str(png)]) == 0
    tree = ET.parse(svg).getroot()
    texts = {(t.text or "").strip() for t in tree.iter(f"{SVG}text")}
    assert {m.name for m in db.messages} <= texts
    assert fingerprint(svg.read_text(encoding="utf-8")) == fingerprint(fresh_dot)
    data = png.read_bytes()
    assert data.startswith(b"\x89PNG\r\n\x1a\n")
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    assert width > 1200 and height > 1200  # 120 dpi: the small print stays legible
