"""A campaign's pictures: the distribution of each criterion's measured value over the runs
(failing runs marked), and a pass/fail grid over the two most swept coordinates.

Pure functions of the results rows (bench/campaign/runner.py) and a folder; matplotlib on
the Agg backend through :func:`bench.analysis.plotting.pyplot`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bench.analysis.plotting import pyplot

DISTRIBUTIONS = "distributions.png"
GRID = "grid.png"
MAX_PANELS = 9


def coordinates(rows: Sequence[dict[str, Any]]) -> dict[str, list[str]]:
    """The swept coordinates (options, parameters, fault plan) with their distinct values in
    first-seen order; only those with more than one value."""
    fixed = {"key", "scenario", "passed", "failed_criteria", "wall_s", "returncode", "error",
             "folder", "trace_sha256"}  # fmt: skip
    found: dict[str, list[str]] = {}
    for row in rows:
        for name, value in row.items():
            if name in fixed or ":" in name:
                continue
            values = found.setdefault(name, [])
            if str(value) not in values:
                values.append(str(value))
    return {name: values for name, values in found.items() if len(values) > 1}


def grid_axes(rows: Sequence[dict[str, Any]]) -> tuple[str, str] | None:
    """The two coordinates with the most values (ties: first seen), or None if fewer than
    two are swept."""
    swept = coordinates(rows)
    if len(swept) < 2:
        return None
    first, second = sorted(swept, key=lambda n: -len(swept[n]))[:2]
    return first, second


def pass_grid(
    rows: Sequence[dict[str, Any]], x: str, y: str
) -> tuple[list[str], list[str], list[list[tuple[int, int]]]]:
    """(x values, y values, cells[y][x] = (passed, runs)) over every other coordinate."""
    swept = coordinates(rows)
    xs, ys = _ordered(swept[x]), _ordered(swept[y])
    cells = [[(0, 0) for _ in xs] for _ in ys]
    for row in rows:
        i, j = ys.index(str(row[y])), xs.index(str(row[x]))
        passed, runs = cells[i][j]
        cells[i][j] = (passed + bool(row["passed"]), runs + 1)
    return xs, ys, cells


def write_plots(rows: Sequence[dict[str, Any]], out: Path) -> list[Path]:
    """The pictures ``rows`` allow (none for no rows); their paths."""
    written = []
    measured = sorted({k for r in rows for k in r if k.startswith("measured:")})
    if measured:
        written.append(_distributions(rows, measured[:MAX_PANELS], out / DISTRIBUTIONS))
    axes = grid_axes(rows)
    if axes is not None:
        written.append(_grid(rows, *axes, out / GRID))
    return written


def _distributions(rows: Sequence[dict[str, Any]], columns: list[str], path: Path) -> Path:
    plt = pyplot()
    side = math.ceil(math.sqrt(len(columns)))
    fig, axes = plt.subplots(side, side, figsize=(4 * side, 3 * side), squeeze=False)
    for panel, column in zip(axes.flat, columns, strict=False):
        name = column.removeprefix("measured:")
        verdict = f"criterion:{name}"
        # An infinite measure (no moving lead: no gap margin) has no place on an axis: the
        # panel counts those runs in its title instead.
        found = [r for r in rows if r.get(column) is not None]
        finite = [r for r in found if math.isfinite(r[column])]
        ok = [r[column] for r in finite if r.get(verdict)]
        bad = [r[column] for r in finite if not r.get(verdict)]
        panel.hist([ok, bad], bins=min(20, max(3, len(ok) + len(bad))), stacked=True,
                   color=["tab:green", "tab:red"], label=["passed", "failed"])  # fmt: skip
        unplotted = len(found) - len(finite)
        if unplotted:
            name += f" ({unplotted} not finite)"
        panel.set_title(name, fontsize=9)
        panel.set_ylabel("runs")
    for panel in list(axes.flat)[len(columns) :]:
        panel.set_visible(False)
    axes.flat[0].legend(fontsize=8)
    fig.suptitle("measured value of each criterion over the runs")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _grid(rows: Sequence[dict[str, Any]], x: str, y: str, path: Path) -> Path:
    plt = pyplot()
    xs, ys, cells = pass_grid(rows, x, y)
    rate = [[p / n if n else math.nan for p, n in line] for line in cells]
    fig, ax = plt.subplots(figsize=(1.2 * len(xs) + 2.5, 0.8 * len(ys) + 2))
    image = ax.imshow(rate, cmap="RdYlGn", vmin=0.0, vmax=1.0, origin="lower", aspect="auto")
    for i, line in enumerate(cells):
        for j, (passed, runs) in enumerate(line):
            ax.text(j, i, f"{passed}/{runs}", ha="center", va="center", fontsize=8)
    ax.set_xticks(range(len(xs)), xs)
    ax.set_yticks(range(len(ys)), ys)
    ax.set_xlabel(x)
    ax.set_ylabel(y)
    fig.colorbar(image, ax=ax, label="pass rate")
    ax.set_title("runs passed (all criteria) per cell")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _ordered(values: list[str]) -> list[str]:
    """Numbers in numeric order, anything else as first seen."""
    try:
        return sorted(values, key=float)
    except ValueError:
        return list(values)
