"""What the link does to one message: pure, seeded, on the bench's run time.

Each message (the request of exchange ``index``, or its reply) meets, in order: an outage
(a window of run time in which nothing passes), loss (with probability ``loss``), and a
one-way delay of ``latency`` plus normal jitter of standard deviation ``jitter`` (never
below zero). A fault plan's link faults (``canloop.faults.plan``: link_outage, link_delay,
link_loss) add windows: an outage, extra delay, or a higher loss while they last. The draws
of a message come from its own generator, seeded by (seed, index, direction), so a
message's fate does not depend on how many came before it or on the host: a virtual-time
run sees the same link every time.

Loss here is of whole application messages. On a real cellular link TCP retransmits lost
packets, so what the application sees is a late reply or, after the client's timeout, none;
the EPC's client gives up after its timeout and asks again, which is what a lost message
makes it do here.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from dataclasses import asdict, dataclass, replace

import numpy as np

UPLINK, DOWNLINK = 0, 1


class LinkConfigError(ValueError):
    """A bad ``--link`` description; the message names the part."""


@dataclass(frozen=True)
class LinkWindow:
    """A fault plan's link fault: ``kind`` (outage, delay, loss) over [start, end)."""

    kind: str
    start: float
    end: float
    value: float = 0.0  # delay: seconds more each way; loss: probability


@dataclass(frozen=True)
class LinkConfig:
    latency: float = 0.05  # s one way (a good LTE link: ~50 ms)
    jitter: float = 0.0  # s, standard deviation
    loss: float = 0.0  # probability per message
    outages: tuple[tuple[float, float], ...] = ()  # (start, end) in run time
    seed: int = 1
    tamper: bool = False  # a man in the middle alters every plan (the EPC must refuse it)
    windows: tuple[LinkWindow, ...] = ()  # a fault plan's link faults

    def fate(self, index: int, direction: int, sent: float) -> float | None:
        """The message's one-way delay (s), or None when the link loses it."""
        active = [w for w in self.windows if w.start <= sent < w.end]
        if any(start <= sent < end for start, end in self.outages) or any(
            w.kind == "outage" for w in active
        ):
            return None
        rng = np.random.default_rng([self.seed, index, direction])
        lost, noise = rng.random(), rng.standard_normal()
        loss = max([self.loss, *(w.value for w in active if w.kind == "loss")])
        if lost < loss:
            return None
        extra = sum(w.value for w in active if w.kind == "delay")
        return max(0.0, self.latency + self.jitter * float(noise)) + extra

    def with_faults(self, faults: Iterable[tuple[str, float, float, float]]) -> LinkConfig:
        """With a fault plan's link faults, given as (kind, start, end, value)."""
        return replace(self, windows=self.windows + tuple(LinkWindow(*f) for f in faults))

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> LinkConfig:
        raw = json.loads(text)  # to_json's: JSON lists back to the tuples they were
        raw["outages"] = tuple((a, b) for a, b in raw["outages"])
        raw["windows"] = tuple(LinkWindow(**w) for w in raw["windows"])
        return cls(**raw)

    def describe(self) -> str:
        outages = ",".join(f"outage={a:g}+{b - a:g}" for a, b in self.outages)
        text = f"latency={self.latency:g},jitter={self.jitter:g},loss={self.loss:g}"
        text = f"{text},{outages}" if outages else text
        return f"{text},tamper=1" if self.tamper else text


def parse_link(text: str, seed: int = 1) -> LinkConfig:
    """``latency=0.3,jitter=0.05,loss=0.05,outage=100+30`` (seconds; loss a fraction;
    ``outage=START+DURATION`` in run time, as often as needed; ``tamper=1``: a man in the
    middle); empty: the defaults."""
    values: dict[str, float] = {}
    outages: list[tuple[float, float]] = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        name, eq, value = part.partition("=")
        if not eq:
            raise LinkConfigError(f"--link {text!r}: {part!r} is not NAME=VALUE")
        try:
            if name == "outage":
                start, plus, length = value.partition("+")
                a, d = float(start), float(length) if plus else math.nan
                if not (a >= 0 and d > 0):
                    raise ValueError
                outages.append((a, a + d))
                continue
            number = float(value)
        except ValueError:
            want = "START+DURATION, seconds" if name == "outage" else "a number"
            raise LinkConfigError(f"--link {text!r}: {name}={value!r}: want {want}") from None
        if name not in ("latency", "jitter", "loss", "tamper"):
            raise LinkConfigError(
                f"--link {text!r}: unknown {name!r} (latency, jitter, loss, outage, tamper)"
            )
        if not math.isfinite(number) or number < 0 or (name == "loss" and number > 1):
            raise LinkConfigError(
                f"--link {text!r}: {name}={value}: want >= 0"
                + (" and <= 1" if name == "loss" else "")
            )
        values[name] = number
    tamper = values.pop("tamper", 0.0)
    if tamper not in (0.0, 1.0):
        raise LinkConfigError(f"--link {text!r}: tamper={tamper:g}: want 0 or 1")
    return LinkConfig(
        latency=values.get("latency", LinkConfig.latency),
        jitter=values.get("jitter", LinkConfig.jitter),
        loss=values.get("loss", LinkConfig.loss),
        outages=tuple(sorted(outages)),
        seed=seed,
        tamper=bool(tamper),
    )
