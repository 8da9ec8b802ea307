"""A catalogue case as a bench scenario: ``canloop run catalogue:<case>``.

The case's ego speed goes to the PLANT (with the road's grades and curvature as its
``--road``), the set speed and speed limit to the EPC, the case file and its parameters to
the catalogue ENV node. A case with a ``[[driver]]`` script gives the EPC the speed limit
as its route plan instead: the driver's set speed, on ENV_DriverInput, caps it.
Parameters are scenario options: ``--param decel=2`` (repeatable), so every process is
rebuilt from the case as resolved with them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bench.analysis.signals import decode_messages
from bench.catalogue.case import Case, CaseError, case_names, case_path, load_case
from bench.catalogue.judge import case_metrics, judge
from bench.catalogue.report import MESSAGES as REPORT_MESSAGES
from bench.catalogue.report import catalogue_report
from bench.scenarios.base import RunContext, Scenario, ScenarioOption, ScenarioOptionError, Verdicts
from bench.scenarios.processes import ProcessSpec
from plant.road import format_road_spec

PREFIX = "catalogue:"
CONTROLLERS = ("eco", "baseline")  # the MAB's --controller
SEED = 1
LEAD_IN = 5.0  # s of RUN the lead-in to a case's first event may take on top of its duration


def road_points(case: Case) -> list[tuple[float, float, float]]:
    """(station m, grade %, curvature 1/m) for the plant: each segment constant, with a
    1 m transition into the next (the plant's tables are piecewise linear). Passed as
    ``--road=SPEC``: a spec may start with a minus sign, which argparse would take for an
    option."""
    points: list[tuple[float, float, float]] = []
    start = 0.0
    for segment in case.road.segments:
        points.append((start, segment.grade, segment.curvature))
        start += segment.length
        points.append((start - min(1.0, segment.length / 2), segment.grade, segment.curvature))
    return points


def parse_params(text: str | None) -> dict[str, float]:
    """``"a=1;b=2"`` (how ``--param`` options reach a scenario) into a dict."""
    found: dict[str, float] = {}
    for item in filter(None, (text or "").split(";")):
        name, sep, value = item.partition("=")
        try:
            if not sep:
                raise ValueError
            found[name.strip()] = float(value)
        except ValueError:
            raise ScenarioOptionError(f"--param {item!r}: want NAME=NUMBER") from None
    return found


def epc_args(case: Case) -> tuple[str, ...]:
    """The route plan: the set speed, or with a driver script the speed limit (which the
    EPC's desired speed defaults to) for the driver's set speed to cap."""
    limit = ("--speed-limit", f"{case.road.speed_limit:g}")
    return limit if case.driver else ("--desired-speed", f"{case.ego.set_speed:g}", *limit)


def processes(
    case: Case, params: Mapping[str, float], seed: str, controller: str = "eco"
) -> tuple[ProcessSpec, ...]:
    assert case.path is not None
    env_args = ["--case", str(case.path), "--seed", seed]
    for name, value in sorted(params.items()):
        env_args += ["--param", f"{name}={value:g}"]
    return (
        ProcessSpec(
            "PLANT",
            "plant",
            (
                "--initial-speed",
                f"{case.ego.speed:g}",
                f"--road={format_road_spec(road_points(case))}",
            ),
        ),
        ProcessSpec("MAB", "ecu_firmware.mab", ("--controller", controller)),
        ProcessSpec("EPC", "ecu_firmware.epc", epc_args(case)),
        ProcessSpec("ENV", "bench.catalogue.player", tuple(env_args)),
    )


@dataclass(frozen=True)
class CatalogueScenario(Scenario):
    """A Scenario whose processes follow its case and parameters (see :meth:`configure`)."""

    case: Case | None = None

    def configure(self, values: Mapping[str, str | None]) -> Scenario:
        known = {o.name for o in self.options}
        given = {k: v for k, v in values.items() if v is not None}
        unknown = sorted(set(given) - known)
        if unknown:
            raise ScenarioOptionError(
                f"scenario {self.name!r} has no option {', '.join('--' + n for n in unknown)} "
                f"(options: {', '.join('--' + n for n in sorted(known))})"
            )
        assert self.case is not None and self.case.path is not None
        params = parse_params(given.get("param"))
        try:
            case = load_case(self.case.path, params)
        except CaseError as error:
            raise ScenarioOptionError(str(error)) from None
        seed = given.get("seed", str(SEED))
        controller = given.get("controller", "eco")
        if controller not in CONTROLLERS:
            raise ScenarioOptionError(f"--controller {controller!r}: choose from eco, baseline")
        chosen = {"param": given.get("param", ""), "seed": seed, "controller": controller}
        return build(case, params, seed, controller, values=chosen)


def build(
    case: Case,
    params: Mapping[str, float],
    seed: str = str(SEED),
    controller: str = "eco",
    values: dict[str, str] | None = None,
) -> CatalogueScenario:
    def metrics(context: RunContext) -> dict[str, Any]:
        found = case_metrics(context)
        found.update({f"param_{k}": v for k, v in case.parameters.items()})
        return found

    def criteria(m: dict[str, Any]) -> Verdicts:
        return judge(case, m)

    def report(context: RunContext, _metrics: dict[str, Any], path: Path) -> None:
        series = decode_messages(context.messages, context.matrix, REPORT_MESSAGES)
        start, end = context.window
        windowed = {k: v.window(start, end) for k, v in series.items()}
        catalogue_report(windowed, start, path, f"canloop {PREFIX}{case.name}: {case.description}")

    return CatalogueScenario(
        name=f"{PREFIX}{case.name}",
        description=case.description,
        run_time=case.duration + LEAD_IN,
        processes=processes(case, params, seed, controller),
        criteria=criteria,
        metrics=metrics,
        report=report,
        options=(
            ScenarioOption("seed", "ENV", "--seed", str(SEED), "sensor noise seed", check=int),
            ScenarioOption("param", "ENV", "--param", "", "case parameters NAME=VALUE;..."),
            ScenarioOption(
                "controller", "MAB", "--controller", "eco", "eco | baseline", choices=CONTROLLERS
            ),
        ),
        values=values or {"param": "", "seed": seed, "controller": controller},
        case=case,
    )


def catalogue_scenarios() -> dict[str, Scenario]:
    """Every case of the catalogue, by scenario name (``catalogue:<case>``)."""
    return {f"{PREFIX}{name}": build(load_case(case_path(name)), {}) for name in case_names()}
