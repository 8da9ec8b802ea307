"""Comparing whole traces in tests: where two runs part, in a few lines.

``assert a == b`` on two megabyte traces makes pytest print a diff of both in full under CI
(it does not truncate there): a 1.8 MB trace buried the one differing frame in CI's output,
and difflib took minutes over it. This says where the traces part, with a little context.
"""

from __future__ import annotations

CONTEXT_LINES = 3


def first_difference(a: bytes, b: bytes) -> str:
    """A short account of where ``a`` and ``b`` part ('' when they are equal)."""
    if a == b:
        return ""
    left, right = a.splitlines(), b.splitlines()
    line = next(
        (k for k, (x, y) in enumerate(zip(left, right, strict=False)) if x != y),
        min(len(left), len(right)),
    )
    start = max(0, line - CONTEXT_LINES)
    shown = [f"the traces part at line {line + 1} ({len(left)} and {len(right)} lines):"]
    shown += [f"    {x.decode(errors='replace')}" for x in left[start:line]]
    for name, lines in (("first ", left), ("second", right)):
        ahead = lines[line : line + CONTEXT_LINES]
        shown += [f"  {name}: {x.decode(errors='replace')}" for x in ahead] or [f"  {name}: (ends)"]
    return "\n".join(shown)


def without_channel(data: bytes) -> bytes:
    """A candump-format trace with its bus name (each run may have its own) taken out."""
    channel = data.split(b"\n", 1)[0].split(b" ")[1]
    return data.replace(b" " + channel + b" ", b" BUS ")


def assert_same_trace(a: bytes, b: bytes, what: str = "") -> None:
    """Fail, naming the first differing line, unless ``a`` and ``b`` are byte-identical."""
    difference = first_difference(a, b)
    assert not difference, f"{what}: {difference}" if what else difference
