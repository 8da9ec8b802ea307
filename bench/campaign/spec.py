"""A campaign file: one scenario, a matrix of its options, parameters, seeds and fault plans.

    scenario = "catalogue:fsra_lead_brake"
    seeds = [1, 2, 3]                         # the scenario's --seed (default: its own)
    faults = ["none", "plans/radar_gap.toml"] # fault plans, relative to this file
    clock = "virtual"                         # or "real" (default virtual: deterministic)
    duration = 30.0                           # s in RUN (default: the scenario's own)

    [options]                                 # any other option of the scenario
    controller = ["eco", "baseline"]

    [params]                                  # a catalogue case's parameters
    decel = [1.0, 2.0, 3.0]
    speed = { from = 15.0, to = 25.0, step = 5.0 }

The matrix is the product of every list; a scalar is a list of one. Each run has a stable
key, a hash of what it runs (the scenario, its option values, the fault plan's content), so
a rerun knows which runs are done whatever their order or the number of workers. Every run
is configured here, through the scenario's own checks, before anything runs: a bad file
gives one line naming the file, the key and what is wrong, and nothing is written.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bench.scenarios import SCENARIOS
from bench.scenarios.base import ScenarioOptionError
from canloop.com.matrix import Matrix
from canloop.faults import FaultPlan
from canloop.faults.plan import NODE_KINDS, FaultPlanError

NO_FAULTS = "none"
CLOCKS = ("virtual", "real")
TOP_KEYS = {"scenario", "seeds", "faults", "clock", "execution", "duration", "options", "params"}
EXECUTIONS = ("co-scheduled", "process")  # bench.harness.co_scheduled: the same trace either way
MAX_RANGE_VALUES = 10_000  # a range that expands beyond this is a typo, not a campaign


class CampaignError(ValueError):
    """A campaign file that cannot run (the message is one line naming file and key)."""


@dataclass(frozen=True)
class RunSpec:
    """One run of a campaign: what ``canloop run`` gets, and its stable key."""

    key: str
    scenario: str
    values: Mapping[str, str]  # scenario option -> value ("param": "a=1;b=2")
    faults: Path | None
    clock: str
    duration: float | None = None
    #: how the nodes run; not part of the key, since both give the same trace
    execution: str = "process"
    #: a DBC other than the bench's own (its content is part of the key)
    dbc: Path | None = None

    def cli_arguments(self) -> list[str]:
        """The ``canloop run`` arguments of this run (without --out and --bus)."""
        args = [self.scenario, "--clock", self.clock, "--exec", self.execution]
        for name, value in sorted(self.values.items()):
            if name == "param":
                for param, number in self.params():
                    args += ["--param", f"{param}={number}"]
            else:
                args += [f"--{name}", value]
        if self.faults is not None:
            args += ["--faults", str(self.faults)]
        if self.duration is not None:
            args += ["--duration", f"{self.duration:g}"]
        if self.dbc is not None:
            args += ["--dbc", str(self.dbc)]
        return args

    def params(self) -> list[tuple[str, str]]:
        """The case parameters (NAME, VALUE as given) of the ``param`` option's "a=1;b=2"."""
        items = filter(None, self.values.get("param", "").split(";"))
        return [(name, value) for name, _, value in (i.partition("=") for i in items)]

    def labels(self) -> dict[str, str]:
        """The run's coordinates for a results row: each option and parameter, the plan."""
        out = {k: v for k, v in self.values.items() if k != "param"}
        out.update((f"param_{name}", value) for name, value in self.params())
        out["faults"] = self.faults.name if self.faults is not None else NO_FAULTS
        return out


@dataclass(frozen=True)
class Campaign:
    path: Path
    scenario: str
    clock: str
    runs: tuple[RunSpec, ...]


def load(path: Path) -> Campaign:
    """Read and expand ``path``; CampaignError (one line) if anything in it cannot run."""
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise CampaignError(f"{path}: no such file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise CampaignError(f"{path}: not TOML ({exc})") from None
    return expand(raw, path)


def expand(raw: Mapping[str, Any], path: Path) -> Campaign:
    """The campaign of a parsed file (``path`` names it in errors and anchors fault plans)."""

    def fail(key: str, what: str) -> CampaignError:
        return CampaignError(f"{path}: {key}: {what}")

    unknown = sorted(set(raw) - TOP_KEYS)
    if unknown:
        raise fail(unknown[0], f"unknown key (keys: {', '.join(sorted(TOP_KEYS))})")
    name = raw.get("scenario")
    if not isinstance(name, str) or name not in SCENARIOS:
        raise fail("scenario", f"{name!r} is not a scenario (canloop catalogue lists them)")
    clock = raw.get("clock", "virtual")
    if clock not in CLOCKS:
        raise fail("clock", f"{clock!r}: want one of {', '.join(CLOCKS)}")
    execution = raw.get("execution", default_execution(clock))
    if execution not in EXECUTIONS:
        raise fail("execution", f"{execution!r}: want one of {', '.join(EXECUTIONS)}")
    if execution == "co-scheduled" and clock != "virtual":
        raise fail("execution", 'co-scheduled runs in virtual time only (clock = "virtual")')
    duration = raw.get("duration")
    if duration is not None and (
        isinstance(duration, bool)
        or not isinstance(duration, int | float)
        or not math.isfinite(duration)
        or duration <= 0
    ):
        raise fail("duration", f"{duration!r}: want seconds > 0")
    options = raw.get("options", {})
    params = raw.get("params", {})
    for key, table in (("options", options), ("params", params)):
        if not isinstance(table, Mapping):
            raise fail(key, "want a table")
    axes: dict[str, list[str]] = {k: _values(v, f"options.{k}", fail) for k, v in options.items()}
    if "param" in axes:
        raise fail("options.param", "give case parameters in [params]")
    if "seeds" in raw:
        if "seed" in axes:
            raise fail("seeds", "given twice (also options.seed)")
        axes["seed"] = _values(raw["seeds"], "seeds", fail)
    param_axes = {k: _values(v, f"params.{k}", fail) for k, v in params.items()}
    plans = _plans(raw.get("faults", [NO_FAULTS]), path, fail)
    if execution == "co-scheduled":
        for plan_path in filter(None, plans):
            if any(f.kind in NODE_KINDS for f in FaultPlan.load(plan_path, Matrix.load()).faults):
                raise fail(
                    "faults",
                    f"{plan_path.name} has node faults (kill, hang, restart), which act on a "
                    'node\'s process: set execution = "process"',
                )

    runs: dict[str, RunSpec] = {}
    names, param_names = sorted(axes), sorted(param_axes)
    grid = itertools.product(
        itertools.product(*(axes[n] for n in names)),
        itertools.product(*(param_axes[n] for n in param_names)),
        plans,
    )
    for option_values, param_values, plan in grid:
        values = dict(zip(names, option_values, strict=True))
        if param_names:
            values["param"] = ";".join(
                f"{n}={v}" for n, v in zip(param_names, param_values, strict=True)
            )
        try:
            run = make_run(
                name, values, plan=plan, clock=clock, duration=duration, execution=execution
            )
        except ScenarioOptionError as exc:
            raise fail("options" if "param" not in str(exc) else "params", str(exc)) from None
        runs.setdefault(run.key, run)  # the same run twice (e.g. 1.0 and 1) is one run
    return Campaign(path, name, clock, tuple(runs.values()))


def make_run(
    scenario: str,
    values: Mapping[str, str],
    *,
    plan: Path | None,
    clock: str,
    duration: float | None,
    execution: str,
    dbc: Path | None = None,
) -> RunSpec:
    """One run, its option values checked by the scenario itself (ScenarioOptionError) and
    written as the scenario reads them back, so 1.0 and 1 give one key."""
    configured = SCENARIOS[scenario].configure(values)
    chosen = {k: str(v) for k, v in configured.values.items() if k in values}
    key = run_key(scenario, chosen, plan, clock, duration=duration, dbc=dbc)  # as given
    seconds = None if duration is None else float(duration)
    return RunSpec(key, scenario, chosen, plan, clock, seconds, execution, dbc)


def default_execution(clock: str) -> str:
    """Virtual time runs co-scheduled: one process per run, the same trace, less CPU. Real
    time needs a process per node."""
    return "co-scheduled" if clock == "virtual" else "process"


def run_key(
    scenario: str,
    values: Mapping[str, str],
    plan: Path | None,
    clock: str,
    *,
    duration: float | None = None,
    dbc: Path | None = None,
) -> str:
    """A stable 12-hex-digit key of what a run runs: the fault plan (and a DBC of its own)
    by content, so a moved campaign folder keeps its keys."""
    content = hashlib.sha256(plan.read_bytes()).hexdigest() if plan is not None else None
    identity: dict[str, Any] = {
        "scenario": scenario,
        "values": dict(sorted(values.items())),
        "faults": content,
        "clock": clock,
        "duration": duration,
    }
    if dbc is not None:  # only then: the keys of runs on the bench's DBC stay as they were
        identity["dbc"] = hashlib.sha256(dbc.read_bytes()).hexdigest()
    identity_text = json.dumps(identity, sort_keys=True)
    return hashlib.sha256(identity_text.encode()).hexdigest()[:12]


def _values(raw: Any, key: str, fail: Any) -> list[str]:
    """A matrix axis as option strings: a scalar, a list, or {from, to, step} (inclusive)."""
    if isinstance(raw, Mapping):
        if set(raw) != {"from", "to", "step"}:
            raise fail(key, "a range wants exactly from, to and step")
        start, stop, step = (raw[k] for k in ("from", "to", "step"))
        if not all(isinstance(x, int | float) and not isinstance(x, bool) for x in raw.values()):
            raise fail(key, "from, to and step must be numbers")
        if not all(math.isfinite(x) for x in (start, stop, step)) or step <= 0 or stop < start:
            raise fail(key, f"bad range {start}..{stop} step {step} (want from <= to, step > 0)")
        count = math.floor((stop - start) / step + 1e-9) + 1
        if count > MAX_RANGE_VALUES:
            raise fail(key, f"the range has {count} values (at most {MAX_RANGE_VALUES})")
        return [_text(round(start + i * step, 12)) for i in range(count)]
    items: Sequence[Any] = raw if isinstance(raw, list) else [raw]
    if not items:
        raise fail(key, "an empty list runs nothing")
    for item in items:
        if isinstance(item, bool) or not isinstance(item, str | int | float):
            raise fail(key, f"{item!r}: want a string or a number")
    return [_text(item) for item in items]


def _text(value: str | float) -> str:
    if isinstance(value, float) and value.is_integer():
        return str(int(value))
    return str(value)


def _plans(raw: Any, path: Path, fail: Any) -> list[Path | None]:
    items = raw if isinstance(raw, list) else [raw]
    if not items or not all(isinstance(p, str) for p in items):
        raise fail("faults", 'want a list of fault plan files (or "none")')
    plans: list[Path | None] = []
    for item in items:
        if item == NO_FAULTS:
            plans.append(None)
            continue
        plan = (path.parent / item).resolve()
        if not plan.is_file():
            raise fail("faults", f"{item}: no such file (relative to {path.parent})")
        try:
            FaultPlan.load(plan, Matrix.load())  # as canloop run will: refused here, not later
        except FaultPlanError as exc:
            raise fail("faults", str(exc)) from None
        plans.append(plan)
    return plans
