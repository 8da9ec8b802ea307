"""A campaign's results: one row per run in CSV (the standard library's csv) and Parquet
(pyarrow), and ``campaign.md``: the pass rate per criterion, the worst runs with links to
their folders, and the pictures (bench/campaign/plots.py). Every row has every column (a
run that was not judged has no criteria: empty there)."""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pyarrow as pa
import pyarrow.parquet as pq

from bench.campaign.plots import write_plots

if TYPE_CHECKING:
    from bench.campaign.spec import Campaign

WORST_SHOWN = 10


def write_tables(rows: list[dict[str, Any]], out: Path, campaign: Campaign) -> None:
    columns = list(dict.fromkeys(k for row in rows for k in row))  # first-seen order
    full = [{k: row.get(k) for k in columns} for row in rows]
    with (out / "results.csv").open("w", newline="") as stream:
        writer = csv.DictWriter(stream, fieldnames=columns)
        writer.writeheader()
        writer.writerows(full)
    table = pa.Table.from_pylist(full) if full else pa.table({})
    pq.write_table(table, out / "results.parquet")
    text = summary_markdown(rows, campaign)
    pictures = write_plots(rows, out)
    if pictures:
        text += "\n## Pictures\n\n" + "\n".join(f"![{p.stem}]({p.name})" for p in pictures)
        text += "\n"
    (out / "campaign.md").write_text(text)


def summary_markdown(rows: list[dict[str, Any]], campaign: Campaign) -> str:
    total = len(campaign.runs)
    passed = sum(1 for r in rows if r["passed"])
    missing = total - len(rows)
    unfinished = f", {missing} not finished (rerun to finish them)" if missing else ""
    lines = [
        f"# Campaign: {campaign.scenario} ({campaign.clock} time)",
        "",
        f"From `{campaign.path}`: {total} runs, {len(rows)} finished, {passed} passed{unfinished}.",
        "",
        "## Pass rate per criterion",
        "",
        "| criterion | passed | of | rate |",
        "|---|---|---|---|",
    ]
    marked = {k for r in rows for k in r if k.startswith("criterion:")}
    criteria = sorted(k.removeprefix("criterion:") for k in marked)
    for name in criteria:
        judged = [r[f"criterion:{name}"] for r in rows if f"criterion:{name}" in r]
        ok = sum(1 for v in judged if v)
        lines.append(f"| {name} | {ok} | {len(judged)} | {ok / len(judged):.0%} |")
    errors = [r for r in rows if r["error"]]
    if errors:
        lines.append(f"| (run did not finish judged) | {len(rows) - len(errors)} | {len(rows)} | "
                     f"{(len(rows) - len(errors)) / len(rows):.0%} |")  # fmt: skip
    lines += ["", "## Worst runs", ""]
    worst = sorted(rows, key=_badness, reverse=True)[:WORST_SHOWN]
    worst = [r for r in worst if not r["passed"]]
    if not worst:
        lines.append("Every finished run passed.")
    coordinates = [k for k in (rows[0] if rows else {}) if _is_coordinate(k)]
    for row in worst:
        where = ", ".join(f"{k} {row[k]}" for k in coordinates)
        why = row["error"] or f"failed: {row['failed_criteria']}"
        lines.append(f"- [`{row['key']}`]({row['folder']}) {where}: {why}")
    return "\n".join(lines) + "\n"


def _badness(row: dict[str, Any]) -> tuple[int, int, float]:
    """Runs that did not finish judged first, then by how many criteria failed."""
    failed = len([n for n in row["failed_criteria"].split(";") if n])
    wall = row["wall_s"]
    wall = wall if isinstance(wall, float) and math.isfinite(wall) else 0.0
    return (1 if row["error"] else 0, failed, wall)


def _is_coordinate(key: str) -> bool:
    return key not in {"key", "scenario", "passed", "failed_criteria", "wall_s", "returncode",
                       "error", "folder"} and ":" not in key  # fmt: skip
