"""A catalogue case as ASAM OpenSCENARIO (.xosc) with its road as OpenDRIVE (.xodr), through
``scenariogeneration``: for exchange with other tools and for viewing in esmini.

The mapping:

- Road: one OpenDRIVE road, a Line per straight segment and an Arc per curved one, the
  grades as its elevation profile, ``lanes`` right-hand lanes (our lane k, counted from the
  right, is OpenDRIVE lane ``-(lanes - k)``), each ``lane_width`` wide.
- Entities: ``Ego`` and every actor, cars with the bench's sizes. Positions are bounding-box
  centres, so an actor ``gap`` ahead of the ego's front bumper starts ``gap + (ego length +
  actor length) / 2`` further along the lane, the ego at s = ``START_S``.
- Init: a TeleportAction to that LanePosition and an AbsoluteSpeedAction (step) each.
- Story: an Event per action, in a ManeuverGroup per actor. SpeedAction becomes an
  AbsoluteSpeedAction with the case's TransitionDynamics; LaneChangeAction an
  AbsoluteLaneChangeAction over ``lane_width / lateral_speed`` seconds (linear). Triggers:
  SimulationTime is a ValueTrigger; RelativeDistance (free space, longitudinal, to the
  ego), TimeHeadway and TimeToCollision (the ego's, to the actor) EntityTriggers; the
  trigger's delay is the condition's.
- Driver: the ``[[driver]]`` script (the ACC's set speed, which no OpenSCENARIO action
  carries) as OpenSCENARIO 1.2 variables ``EgoSetSpeed`` (m/s) and ``EgoAccEnabled`` (1 or
  0), declared with the ego's set speed and the ACC on, and a VariableSetAction per action
  in a ManeuverGroup of the ego, on the action's SimulationTime trigger.
- Stop: simulation time above the case's duration.
- Parameters: declared with the values this export resolved them to (the file is one
  concrete variant; the sweep stays in the catalogue).

The ego is declared, not driven: in the bench the ego is the ECU under test. A viewer
without a controller for it shows it at its initial speed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from bench.catalogue.case import Actor, Case, DriverAction, LaneChangeAction, SpeedAction, Trigger

START_S = 20.0  # m along the road where the ego's centre starts
EGO = "Ego"
EGO_LENGTH, CAR_HEIGHT = 4.3, 1.5
SET_SPEED, ACC_ENABLED = "EgoSetSpeed", "EgoAccEnabled"  # the driver's variables


def export(case: Case, folder: Path) -> tuple[Path, Path]:
    """Write ``<case>.xosc`` and ``<case>.xodr`` into ``folder``; both paths."""
    from scenariogeneration import xodr, xosc  # noqa: PLC0415  # 2 s to import; only here

    folder.mkdir(parents=True, exist_ok=True)
    road_path = folder / f"{case.name}.xodr"
    _road(case, xodr).write_xml(str(road_path))
    scenario = xosc.Scenario(
        case.name,
        "canloop catalogue",
        _parameters(case, xosc),
        _entities(case, xosc),
        _storyboard(case, xosc),
        xosc.RoadNetwork(roadfile=road_path.name),
        xosc.Catalog(),
        osc_minor_version=2,
        variable_declaration=_variables(case, xosc),
    )
    scenario_path = folder / f"{case.name}.xosc"
    scenario.write_xml(str(scenario_path))
    return scenario_path, road_path


def lane_id(case: Case, lane: int) -> int:
    return -(case.road.lanes - lane)


def _road(case: Case, xodr: Any) -> Any:
    geometry = [
        xodr.Arc(s.curvature, length=s.length) if s.curvature else xodr.Line(s.length)
        for s in case.road.segments
    ]
    road = xodr.create_road(
        geometry, id=0, left_lanes=0, right_lanes=case.road.lanes, lane_width=case.road.lane_width
    )
    start, height = 0.0, 0.0
    for segment in case.road.segments:
        road.add_elevation(start, height, segment.grade / 100.0, 0.0, 0.0)
        height += segment.grade / 100.0 * segment.length
        start += segment.length
    drive = xodr.OpenDrive(case.name)
    drive.add_road(road)
    drive.adjust_roads_and_lanes()
    return drive


def _parameters(case: Case, xosc: Any) -> Any:
    declarations = xosc.ParameterDeclarations()
    for name, value in sorted(case.parameters.items()):
        declarations.add_parameter(xosc.Parameter(name, xosc.ParameterType.double, str(value)))
    return declarations


def _variables(case: Case, xosc: Any) -> Any:
    if not case.driver:
        return None
    declarations = xosc.VariableDeclarations()
    double = xosc.ParameterType.double
    declarations.add_variable(xosc.Variable(SET_SPEED, double, str(case.ego.set_speed)))
    declarations.add_variable(xosc.Variable(ACC_ENABLED, double, "1.0"))
    return declarations


def _vehicle(name: str, length: float, width: float, max_speed: float, xosc: Any) -> Any:
    box = xosc.BoundingBox(width, length, CAR_HEIGHT, 0.0, 0.0, CAR_HEIGHT / 2)
    front = xosc.Axle(0.0, 0.7, 1.6, 1.4, 0.3)
    rear = xosc.Axle(0.0, 0.7, 1.6, -1.4, 0.3)
    return xosc.Vehicle(name, xosc.VehicleCategory.car, box, front, rear, max_speed, 5.0, 10.0)


def _entities(case: Case, xosc: Any) -> Any:
    entities = xosc.Entities()
    entities.add_scenario_object(EGO, _vehicle(EGO, EGO_LENGTH, case.ego.width, 60.0, xosc))
    for actor in case.actors:
        vehicle = _vehicle(actor.name, actor.length, actor.width, 60.0, xosc)
        entities.add_scenario_object(actor.name, vehicle)
    return entities


def actor_s(actor: Actor) -> float:
    return START_S + actor.gap + (EGO_LENGTH + actor.length) / 2


def _storyboard(case: Case, xosc: Any) -> Any:
    init = xosc.Init()
    step = xosc.TransitionDynamics(xosc.DynamicsShapes.step, xosc.DynamicsDimension.time, 0.0)
    starts = [(EGO, START_S, case.ego.lane, case.ego.speed)]
    starts += [(a.name, actor_s(a), a.lane, a.speed) for a in case.actors]
    for name, s, lane, speed in starts:
        where = xosc.LanePosition(s, 0.0, lane_id(case, lane), 0)
        init.add_init_action(name, xosc.TeleportAction(where))
        init.add_init_action(name, xosc.AbsoluteSpeedAction(speed, step))
    stop = xosc.ValueTrigger(
        "end",
        0.0,
        xosc.ConditionEdge.rising,
        xosc.SimulationTimeCondition(case.duration, xosc.Rule.greaterThan),
        "stop",
    )
    board = xosc.StoryBoard(init, stop)
    if any(a.actions for a in case.actors) or case.driver:
        story = xosc.Story(f"{case.name}_story")
        act = xosc.Act(f"{case.name}_act")
        for actor in case.actors:
            if actor.actions:
                act.add_maneuver_group(_maneuvers(case, actor, xosc))
        if case.driver:
            act.add_maneuver_group(_driver(case.driver, xosc))
        story.add_act(act)
        board.add_story(story)
    return board


def _maneuvers(case: Case, actor: Actor, xosc: Any) -> Any:
    group = xosc.ManeuverGroup(f"{actor.name}_group")
    group.add_actor(actor.name)
    maneuver = xosc.Maneuver(f"{actor.name}_maneuver")
    for index, action in enumerate(actor.actions):
        name = f"{actor.name}_{index}"
        event = xosc.Event(name, xosc.Priority.parallel)
        event.add_trigger(_trigger(action.trigger, actor, name, xosc))
        event.add_action(name, _action(case, action, xosc))
        maneuver.add_event(event)
    group.add_maneuver(maneuver)
    return group


def _driver(script: tuple[DriverAction, ...], xosc: Any) -> Any:
    group = xosc.ManeuverGroup("driver_group")
    group.add_actor(EGO)
    maneuver = xosc.Maneuver("driver_maneuver")
    for index, action in enumerate(script):
        name = f"driver_{index}"
        event = xosc.Event(name, xosc.Priority.parallel)
        event.add_trigger(_trigger(action.trigger, None, name, xosc))
        event.add_action(f"{name}_set_speed", xosc.VariableSetAction(SET_SPEED, action.set_speed))
        enabled = 1.0 if action.acc_enabled else 0.0
        event.add_action(f"{name}_acc", xosc.VariableSetAction(ACC_ENABLED, enabled))
        maneuver.add_event(event)
    group.add_maneuver(maneuver)
    return group


def _action(case: Case, action: SpeedAction | LaneChangeAction, xosc: Any) -> Any:
    if isinstance(action, SpeedAction):
        shape = xosc.DynamicsShapes.step if action.shape == "step" else xosc.DynamicsShapes.linear
        dimension = getattr(xosc.DynamicsDimension, action.dimension)
        dynamics = xosc.TransitionDynamics(shape, dimension, action.value)
        return xosc.AbsoluteSpeedAction(action.target, dynamics)
    duration = case.road.lane_width / action.lateral_speed
    dynamics = xosc.TransitionDynamics(
        xosc.DynamicsShapes.linear, xosc.DynamicsDimension.time, duration
    )
    return xosc.AbsoluteLaneChangeAction(lane_id(case, action.target_lane), dynamics)


def _trigger(trigger: Trigger, actor: Actor | None, name: str, xosc: Any) -> Any:
    """The OpenSCENARIO trigger; ``actor`` None (the driver's): SimulationTime only."""
    rule = getattr(xosc.Rule, trigger.rule)
    edge = xosc.ConditionEdge.rising
    if trigger.kind == "SimulationTime":
        condition = xosc.SimulationTimeCondition(trigger.value, rule)
        return xosc.ValueTrigger(name, trigger.delay, edge, condition)
    assert actor is not None, trigger
    if trigger.kind == "RelativeDistance":
        condition = xosc.RelativeDistanceCondition(
            trigger.value, rule, xosc.RelativeDistanceType.longitudinal, EGO, freespace=True
        )
        return xosc.EntityTrigger(name, trigger.delay, edge, condition, actor.name)
    if trigger.kind == "TimeHeadway":
        condition = xosc.TimeHeadwayCondition(actor.name, trigger.value, rule)
    else:
        condition = xosc.TimeToCollisionCondition(trigger.value, rule, entity=actor.name)
    return xosc.EntityTrigger(name, trigger.delay, edge, condition, EGO)
