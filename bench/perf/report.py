"""Benchmark rows: a figure, its baseline from the same run, the ratio, and the target."""

from __future__ import annotations

import json
import platform
import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class Row:
    suite: str
    metric: str
    unit: str
    value: float
    baseline: float | None
    baseline_name: str
    higher_is_better: bool
    target: str
    met: bool | None

    @property
    def ratio(self) -> float | None:
        """How many times better than the baseline (> 1 is better, either direction)."""
        if not self.baseline or not self.value:
            return None
        return self.value / self.baseline if self.higher_is_better else self.baseline / self.value


def format_table(rows: Iterable[Row]) -> str:
    rows = list(rows)
    labels = [f"{r.metric} [{r.unit}]" for r in rows]
    width = max([34, *map(len, labels)])  # long metric names keep the columns aligned
    lines = [
        f"{'suite':<6} {'metric':<{width}} {'canloop':>11} {'baseline':>11} {'x better':>8}  "
        f"{'target':<18} met"
    ]
    for r, label in zip(rows, labels, strict=True):
        base = f"{r.baseline:.4g}" if r.baseline is not None else "-"
        ratio = f"{r.ratio:.1f}" if r.ratio is not None else "-"
        met = {True: "yes", False: "NO", None: "-"}[r.met]
        lines.append(
            f"{r.suite:<6} {label:<{width}} {r.value:>11.4g} "
            f"{base:>11} {ratio:>8}  {r.target:<18} {met}"
        )
    return "\n".join(lines)


def write_json(rows: Iterable[Row], path: Path, extra: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "when": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "machine": {"python": platform.python_version(), "platform": platform.platform()},
        "rows": [dict(asdict(r), ratio=r.ratio) for r in rows],
        **extra,
    }
    path.write_text(json.dumps(payload, indent=2))
