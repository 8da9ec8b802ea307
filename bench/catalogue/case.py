"""A catalogue case file: TOML in the vocabulary of ASAM OpenSCENARIO, criteria in the
manner of CARLA ScenarioRunner.

One file is one case (``bench/catalogue/cases/<name>.toml``)::

    [case]      name, description, source (the standard's clause), duration (s of RUN),
                remit = "acc" (judged as an ACC) | "beyond" (judged against the R157 driver)
    [parameters] name = default      OpenSCENARIO's ParameterDeclaration; a value anywhere
                                     below may be "$name" or an expression "${$v - 5.56}"
    [sweep]     name = [values...]   the parameter values the catalogue runs
    [road]      lanes, lane_width, speed_limit, [[road.segments]] length, curvature, grade (%)
    [ego]       speed, set_speed, lane
    [[actors]]  name, lane, gap (m from the ego's front to its rear), speed, length, v2v
    [[actors.actions]]  type = "SpeedAction" | "LaneChangeAction", a trigger, and
                        SpeedAction: target (m/s), dynamics = {shape, dimension, value}
                        LaneChangeAction: target_lane, lateral_speed (m/s)
    [[driver]]  type = "SetSpeed", a SimulationTime trigger, set_speed (m/s), acc (true |
                false, default true): the driver at the ACC's controls (ENV_DriverInput)
    [[criteria]] name, metric, success = {min|max = x}, acceptable = {...}, units, optional

Triggers (OpenSCENARIO's conditions, on this actor against the ego): ``SimulationTime``
(s since RUN), ``RelativeDistance`` (free space, m), ``TimeHeadway`` (s) and
``TimeToCollision`` (s), each with ``rule`` ``lessThan`` | ``greaterThan`` and ``value``.
Dynamics of a SpeedAction: ``shape`` ``step`` | ``linear``; ``dimension`` ``rate``
(m/s², the acceleration's magnitude) | ``time`` (s to reach the target) | ``distance`` (m).

The driver: the catalogue's ENV sends ENV_DriverInput with the ACC on at ``ego.set_speed``
from the start, and each ``[[driver]]`` action, once its time has come (``rule``
greaterThan only: an action happens once), sets the set speed and switches the ACC on or
off, as OpenSCENARIO's storyboard would for a driver model. A case without a script keeps
the ego's set speed throughout, and the EPC's route plan is that set speed; with one, the
route plan is the road's speed limit and the driver's set speed caps it (EPC side:
``ecu_firmware/epc/driver.py``). The judge measures each change of the set speed from the
trace: the time to reach it and the overshoot (bench.catalogue.set_speed).

Every error is one line naming the file, the key and what is wrong (:class:`CaseError`).
"""

from __future__ import annotations

import ast
import math
import operator
import re
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

CASES_DIR = Path(__file__).resolve().parent / "cases"
REMITS = ("acc", "beyond")
TRIGGERS = ("SimulationTime", "RelativeDistance", "TimeHeadway", "TimeToCollision")
RULES = ("lessThan", "greaterThan")
SHAPES = ("step", "linear")
DIMENSIONS = ("rate", "time", "distance")
ACTION_TYPES = ("SpeedAction", "LaneChangeAction")
DRIVER_ACTIONS = ("SetSpeed",)
MAX_SET_SPEED = 70.0  # m/s, ENV_DriverInput.SetSpeed's DBC range


class CaseError(ValueError):
    """A case file that cannot be played; the message names the file, the key and why."""


@dataclass(frozen=True)
class Trigger:
    kind: str  # one of TRIGGERS
    rule: str  # lessThan | greaterThan
    value: float
    delay: float = 0.0  # s between the condition and the action (OpenSCENARIO's delay)


@dataclass(frozen=True)
class SpeedAction:
    trigger: Trigger
    target: float  # m/s
    shape: str  # step | linear
    dimension: str  # rate | time | distance
    value: float


@dataclass(frozen=True)
class LaneChangeAction:
    trigger: Trigger
    target_lane: int
    lateral_speed: float  # m/s


Action = SpeedAction | LaneChangeAction


@dataclass(frozen=True)
class DriverAction:
    """The driver sets the ACC's set speed, and switches it on or off, at a time."""

    trigger: Trigger  # SimulationTime, greaterThan
    set_speed: float  # m/s
    acc_enabled: bool = True

    @property
    def time(self) -> float:
        """s since RUN from which the action holds."""
        return self.trigger.value + self.trigger.delay


@dataclass(frozen=True)
class Actor:
    name: str
    lane: int
    gap: float  # m, ego front bumper to this actor's rear at the start
    speed: float  # m/s at the start
    length: float = 4.5
    width: float = 1.8
    v2v: bool = False  # sends its speed forecast by V2V (ENV_V2VForecast)
    actions: tuple[Action, ...] = ()


@dataclass(frozen=True)
class Segment:
    length: float  # m
    curvature: float = 0.0  # 1/m, positive left
    grade: float = 0.0  # %, positive uphill


@dataclass(frozen=True)
class Road:
    segments: tuple[Segment, ...]
    lanes: int = 1
    lane_width: float = 3.5
    speed_limit: float = 36.1  # m/s (130 km/h)


@dataclass(frozen=True)
class Ego:
    speed: float  # m/s at the start
    set_speed: float  # m/s, the driver's ACC set speed
    lane: int = 0
    width: float = 1.8


@dataclass(frozen=True)
class Bound:
    """``min <= measured <= max`` (either may be absent)."""

    low: float | None = None
    high: float | None = None

    def holds(self, measured: float) -> bool:
        if math.isnan(measured):
            return False
        return (self.low is None or measured >= self.low) and (
            self.high is None or measured <= self.high
        )

    def text(self) -> str:
        parts = [f">= {self.low:g}"] if self.low is not None else []
        parts += [f"<= {self.high:g}"] if self.high is not None else []
        return " and ".join(parts)


@dataclass(frozen=True)
class Criterion:
    name: str
    metric: str  # a key of bench.catalogue.judge's metrics
    success: Bound
    acceptable: Bound | None = None
    units: str = ""
    optional: bool = False


@dataclass(frozen=True)
class Case:
    name: str
    description: str
    source: str
    duration: float
    remit: str
    road: Road
    ego: Ego
    actors: tuple[Actor, ...]
    criteria: tuple[Criterion, ...]
    parameters: Mapping[str, float] = field(default_factory=dict)  # as resolved
    sweep: Mapping[str, tuple[float, ...]] = field(default_factory=dict)
    path: Path | None = None
    driver: tuple[DriverAction, ...] = ()  # in time order

    def driver_at(self, run_time: float | None) -> tuple[float, bool]:
        """(set speed m/s, ACC on) the driver has selected at ``run_time`` s since RUN
        (None: before RUN, the ego's set speed with the ACC on)."""
        set_speed, enabled = self.ego.set_speed, True
        for action in self.driver:
            if run_time is not None and run_time > action.time:
                set_speed, enabled = action.set_speed, action.acc_enabled
        return set_speed, enabled


def case_path(name: str) -> Path:
    return CASES_DIR / f"{name}.toml"


def case_names() -> list[str]:
    return sorted(p.stem for p in CASES_DIR.glob("*.toml"))


def load_case(path: Path, values: Mapping[str, float] | None = None) -> Case:
    """The case in ``path`` with its parameters set from ``values`` (others: defaults)."""
    try:
        raw = tomllib.loads(path.read_text())
    except OSError as error:
        raise CaseError(f"{path}: cannot read it ({error.strerror})") from None
    except tomllib.TOMLDecodeError as error:
        raise CaseError(f"{path}: not TOML: {error}") from None
    return _Reader(path).case(raw, dict(values or {}))


class _Reader:
    """Reads one file's tables, each error prefixed with the file and the key."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.parameters: dict[str, float] = {}

    def fail(self, key: str, what: str) -> CaseError:
        return CaseError(f"{self.path}: {key}: {what}")

    def case(self, raw: dict[str, Any], values: dict[str, float]) -> Case:
        self._known(
            raw, "", {"case", "parameters", "sweep", "road", "ego", "actors", "driver", "criteria"}
        )
        head = self.table(raw, "case")
        self._known(head, "case", {"name", "description", "source", "duration", "remit"})
        self.parameters = self._parameters(raw.get("parameters", {}), values)
        sweep = self._sweep(raw.get("sweep", {}))
        name = self.text(head, "case", "name")
        if name != self.path.stem:
            raise self.fail("case.name", f"{name!r} must match the file name {self.path.stem!r}")
        remit = self.text(head, "case", "remit", "acc")
        if remit not in REMITS:
            raise self.fail("case.remit", f"{remit!r}: choose from {', '.join(REMITS)}")
        actors = raw.get("actors", [])
        if not isinstance(actors, list):
            raise self.fail("actors", "must be an array of tables ([[actors]])")
        driver = raw.get("driver", [])
        if not isinstance(driver, list):
            raise self.fail("driver", "must be an array of tables ([[driver]])")
        road = self._road(self.table(raw, "road"))
        ego = self._ego(self.table(raw, "ego"), road)
        script = [self._driver(d, f"driver[{i}]") for i, d in enumerate(driver)]
        return Case(
            name=name,
            description=self.text(head, "case", "description"),
            source=self.text(head, "case", "source"),
            duration=self.number(head, "case", "duration", low=1.0),
            remit=remit,
            road=road,
            ego=ego,
            actors=tuple(self._actor(a, f"actors[{i}]", road) for i, a in enumerate(actors)),
            criteria=tuple(
                self._criterion(c, f"criteria[{i}]") for i, c in enumerate(raw.get("criteria", []))
            ),
            parameters=dict(self.parameters),
            sweep=sweep,
            path=self.path,
            driver=tuple(sorted(script, key=lambda action: action.time)),
        )

    # -- tables ---------------------------------------------------------------------------

    def _parameters(self, raw: object, values: dict[str, float]) -> dict[str, float]:
        if not isinstance(raw, dict):
            raise self.fail("parameters", "must be a table of name = number")
        found: dict[str, float] = {}
        for name, default in raw.items():
            if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name):
                raise self.fail(f"parameters.{name}", "not a valid parameter name")
            if isinstance(default, bool) or not isinstance(default, int | float):
                raise self.fail(f"parameters.{name}", f"{default!r} is not a number")
            found[name] = float(default)
        unknown = sorted(set(values) - set(found))
        if unknown:
            have = ", ".join(found) or "none"
            raise CaseError(f"{self.path}: no parameter {', '.join(unknown)} (parameters: {have})")
        return {**found, **{k: float(v) for k, v in values.items()}}

    def _sweep(self, raw: object) -> dict[str, tuple[float, ...]]:
        if not isinstance(raw, dict):
            raise self.fail("sweep", "must be a table of parameter = [values]")
        sweep = {}
        for name, values in raw.items():
            if name not in self.parameters:
                raise self.fail(f"sweep.{name}", "sweeps no declared parameter")
            if not isinstance(values, list) or not values:
                raise self.fail(f"sweep.{name}", "must be a non-empty array of numbers")
            sweep[name] = tuple(self.value(v, f"sweep.{name}") for v in values)
        return sweep

    def _road(self, raw: dict[str, Any]) -> Road:
        self._known(raw, "road", {"lanes", "lane_width", "speed_limit", "segments"})
        segments = raw.get("segments")
        if not isinstance(segments, list) or not segments:
            raise self.fail("road.segments", "needs at least one [[road.segments]]")
        parsed = []
        for i, seg in enumerate(segments):
            key = f"road.segments[{i}]"
            self._known(seg, key, {"length", "curvature", "grade"})
            parsed.append(
                Segment(
                    length=self.number(seg, key, "length", low=1.0),
                    curvature=self.number(seg, key, "curvature", 0.0, low=-0.2, high=0.2),
                    grade=self.number(seg, key, "grade", 0.0, low=-30.0, high=30.0),
                )
            )
        return Road(
            segments=tuple(parsed),
            lanes=int(self.number(raw, "road", "lanes", 1, low=1, high=6)),
            lane_width=self.number(raw, "road", "lane_width", 3.5, low=2.0, high=5.0),
            speed_limit=self.number(raw, "road", "speed_limit", 36.1, low=1.0, high=70.0),
        )

    def _ego(self, raw: dict[str, Any], road: Road) -> Ego:
        self._known(raw, "ego", {"speed", "set_speed", "lane"})
        return Ego(
            speed=self.number(raw, "ego", "speed", low=0.0, high=60.0),
            set_speed=self.number(raw, "ego", "set_speed", low=1.0, high=60.0),
            lane=self._lane(raw, "ego", road),
        )

    def _actor(self, raw: object, key: str, road: Road) -> Actor:
        if not isinstance(raw, dict):
            raise self.fail(key, "must be a table")
        self._known(raw, key, {"name", "lane", "gap", "speed", "length", "v2v", "actions"})
        actions = raw.get("actions", [])
        if not isinstance(actions, list):
            raise self.fail(f"{key}.actions", "must be an array of tables")
        v2v = raw.get("v2v", False)
        if not isinstance(v2v, bool):
            raise self.fail(f"{key}.v2v", f"{v2v!r} is not true or false")
        return Actor(
            name=self.text(raw, key, "name"),
            lane=self._lane(raw, key, road),
            gap=self.number(raw, key, "gap", low=-500.0, high=5000.0),
            speed=self.number(raw, key, "speed", low=0.0, high=60.0),
            length=self.number(raw, key, "length", 4.5, low=1.0, high=25.0),
            v2v=v2v,
            actions=tuple(
                self._action(a, f"{key}.actions[{i}]", road) for i, a in enumerate(actions)
            ),
        )

    def _action(self, raw: object, key: str, road: Road) -> Action:
        if not isinstance(raw, dict):
            raise self.fail(key, "must be a table")
        kind = self.text(raw, key, "type")
        trigger = self._trigger(raw.get("trigger"), f"{key}.trigger")
        if kind == "SpeedAction":
            self._known(raw, key, {"type", "trigger", "target", "dynamics"})
            dyn = raw.get("dynamics", {"shape": "step"})
            dkey = f"{key}.dynamics"
            if not isinstance(dyn, dict):
                raise self.fail(dkey, "must be a table {shape, dimension, value}")
            self._known(dyn, dkey, {"shape", "dimension", "value"})
            shape = self.choice(dyn, dkey, "shape", SHAPES)
            linear = shape == "linear"
            return SpeedAction(
                trigger=trigger,
                target=self.number(raw, key, "target", low=0.0, high=60.0),
                shape=shape,
                dimension=self.choice(dyn, dkey, "dimension", DIMENSIONS, "rate"),
                value=self.number(dyn, dkey, "value", low=1e-3) if linear else 0.0,
            )
        if kind == "LaneChangeAction":
            self._known(raw, key, {"type", "trigger", "target_lane", "lateral_speed"})
            return LaneChangeAction(
                trigger=trigger,
                target_lane=self._lane(raw, key, road, "target_lane"),
                lateral_speed=self.number(raw, key, "lateral_speed", low=0.05, high=5.0),
            )
        raise self.fail(f"{key}.type", f"{kind!r}: choose from {', '.join(ACTION_TYPES)}")

    def _driver(self, raw: object, key: str) -> DriverAction:
        if not isinstance(raw, dict):
            raise self.fail(key, "must be a table")
        self._known(raw, key, {"type", "trigger", "set_speed", "acc"})
        self.choice(raw, key, "type", DRIVER_ACTIONS)
        trigger = self._trigger(raw.get("trigger"), f"{key}.trigger")
        if trigger.kind != "SimulationTime" or trigger.rule != "greaterThan":
            raise self.fail(f"{key}.trigger", "the driver acts on SimulationTime greaterThan only")
        acc = raw.get("acc", True)
        if not isinstance(acc, bool):
            raise self.fail(f"{key}.acc", f"{acc!r} is not true or false")
        return DriverAction(
            trigger=trigger,
            set_speed=self.number(raw, key, "set_speed", low=0.0, high=MAX_SET_SPEED),
            acc_enabled=acc,
        )

    def _trigger(self, raw: object, key: str) -> Trigger:
        if not isinstance(raw, dict):
            raise self.fail(key, "every action needs a trigger = {type, value[, rule, delay]}")
        self._known(raw, key, {"type", "value", "rule", "delay"})
        kind = self.choice(raw, key, "type", TRIGGERS)
        default_rule = "greaterThan" if kind == "SimulationTime" else "lessThan"
        return Trigger(
            kind=kind,
            rule=self.choice(raw, key, "rule", RULES, default_rule),
            value=self.number(raw, key, "value"),
            delay=self.number(raw, key, "delay", 0.0, low=0.0),
        )

    def _criterion(self, raw: object, key: str) -> Criterion:
        if not isinstance(raw, dict):
            raise self.fail(key, "must be a table")
        self._known(raw, key, {"name", "metric", "success", "acceptable", "units", "optional"})
        acceptable = raw.get("acceptable")
        optional = raw.get("optional", False)
        if not isinstance(optional, bool):
            raise self.fail(f"{key}.optional", f"{optional!r} is not true or false")
        return Criterion(
            name=self.text(raw, key, "name"),
            metric=self.text(raw, key, "metric"),
            success=self._bound(raw.get("success"), f"{key}.success"),
            acceptable=None if acceptable is None else self._bound(acceptable, f"{key}.acceptable"),
            units=self.text(raw, key, "units", ""),
            optional=optional,
        )

    def _bound(self, raw: object, key: str) -> Bound:
        if not isinstance(raw, dict) or not raw:
            raise self.fail(key, "must be a table {min = x} and/or {max = y}")
        self._known(raw, key, {"min", "max"})
        low = self.number(raw, key, "min") if "min" in raw else None
        high = self.number(raw, key, "max") if "max" in raw else None
        if low is not None and high is not None and low > high:
            raise self.fail(key, f"min {low:g} above max {high:g}")
        return Bound(low, high)

    def _lane(self, raw: dict[str, Any], key: str, road: Road, name: str = "lane") -> int:
        lane = self.number(raw, key, name, 0.0)
        if lane != int(lane) or not 0 <= lane < road.lanes:
            raise self.fail(f"{key}.{name}", f"{lane:g} is not a lane 0..{road.lanes - 1}")
        return int(lane)

    # -- values -----------------------------------------------------------------------------

    def table(self, raw: dict[str, Any], key: str) -> dict[str, Any]:
        found = raw.get(key)
        if not isinstance(found, dict):
            raise self.fail(key, f"missing table [{key}]")
        return found

    def _known(self, raw: object, key: str, allowed: set[str]) -> None:
        if not isinstance(raw, dict):
            raise self.fail(key or "file", "must be a table")
        unknown = sorted(set(raw) - allowed)
        if unknown:
            where = f"{key}.{unknown[0]}" if key else unknown[0]
            raise self.fail(where, f"unknown key (allowed here: {', '.join(sorted(allowed))})")

    def text(self, raw: dict[str, Any], key: str, name: str, default: str | None = None) -> str:
        value = raw.get(name, default)
        if value is None:
            raise self.fail(f"{key}.{name}", "missing")
        if not isinstance(value, str):
            raise self.fail(f"{key}.{name}", f"{value!r} is not text")
        return value

    def choice(
        self,
        raw: dict[str, Any],
        key: str,
        name: str,
        choices: tuple[str, ...],
        default: str | None = None,
    ) -> str:
        value = self.text(raw, key, name, default)
        if value not in choices:
            raise self.fail(f"{key}.{name}", f"{value!r}: choose from {', '.join(choices)}")
        return value

    def number(
        self,
        raw: dict[str, Any],
        key: str,
        name: str,
        default: float | None = None,
        *,
        low: float | None = None,
        high: float | None = None,
    ) -> float:
        where = f"{key}.{name}"
        if name not in raw:
            if default is None:
                raise self.fail(where, "missing")
            return float(default)
        value = self.value(raw[name], where)
        if (low is not None and value < low) or (high is not None and value > high):
            lowest = "-inf" if low is None else f"{low:g}"
            highest = "inf" if high is None else f"{high:g}"
            raise self.fail(where, f"{value:g} is outside {lowest}..{highest}")
        return value

    def value(self, raw: object, where: str) -> float:
        """A number, ``"$param"`` or ``"${expression}"`` (OpenSCENARIO 1.1's syntax)."""
        if isinstance(raw, bool):
            raise self.fail(where, f"{raw!r} is not a number")
        if isinstance(raw, int | float):
            value = float(raw)
        elif isinstance(raw, str):
            value = self._expression(raw, where)
        else:
            raise self.fail(where, f"{raw!r} is not a number")
        if not math.isfinite(value):
            raise self.fail(where, f"{raw!r} is not finite")
        return value

    def _expression(self, text: str, where: str) -> float:
        match = re.fullmatch(r"\$\{(.*)\}|\$([A-Za-z_][A-Za-z0-9_]*)", text.strip())
        if match is None:
            raise self.fail(where, f"{text!r} is not a number, $parameter or ${{expression}}")
        source = match.group(1) if match.group(1) is not None else f"${match.group(2)}"
        try:
            tree = ast.parse(source.replace("$", "_P_"), mode="eval")
            return _evaluate(tree.body, self.parameters)
        except (SyntaxError, ZeroDivisionError, _ExpressionError) as error:
            raise self.fail(where, f"{text!r}: {error}") from None


class _ExpressionError(ValueError):
    pass


_OPERATORS: dict[type, Callable[[float, float], float]] = {
    ast.Add: operator.add,
    ast.Sub: operator.sub,
    ast.Mult: operator.mul,
    ast.Div: operator.truediv,
}


def _evaluate(node: ast.expr, parameters: Mapping[str, float]) -> float:
    """Arithmetic on numbers and $parameters only: nothing of Python is reachable."""
    if isinstance(node, ast.Constant) and isinstance(node.value, int | float):
        return float(node.value)
    if isinstance(node, ast.Name) and node.id.startswith("_P_"):
        name = node.id[3:]
        if name not in parameters:
            raise _ExpressionError(f"no parameter ${name}")
        return parameters[name]
    if isinstance(node, ast.BinOp) and type(node.op) in _OPERATORS:
        left, right = _evaluate(node.left, parameters), _evaluate(node.right, parameters)
        return _OPERATORS[type(node.op)](left, right)
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
        return -_evaluate(node.operand, parameters)
    raise _ExpressionError("only numbers, $parameters, + - * / and brackets")
