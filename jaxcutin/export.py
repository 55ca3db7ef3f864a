"""Concrete OpenSCENARIO 1.2 files, one per case: ``jaxcutin export``.

Each case becomes one ``.xosc`` whose ParameterDeclarations hold the case's values and
whose storyboard reads them (``$Name``, ``${...}``), beside a vehicle catalogue
(``catalogs/vehicles/vehicle_catalog.xosc``) and a straight road
(``road_networks/alks_road_straight.xodr``, five 3.5 m lanes to the right of the
reference line, as the ASAM catalogue's). Written here with ElementTree, following
the ASAM OSC-ALKS-scenarios templates' structure:

* ``alks_cut_in``: the 4.4 template's storyboard (cut-in vehicle ``ds`` ahead, one
  lane to the side; lane change at the free-space gap ``dx0``, sinusoidal at peak rate
  ``Vy``; the speed change at ``|rate|``: OpenSCENARIO 1.2 rates are non-negative; the
  end 10 s after the lane change);
* ``cut_in`` (JRC-FSM's cases): both cars 4.3 m x 1.9 m, the cut-in car ``long_dist``
  m ahead (bumper to bumper) and 3.5 m to the side, moving across at ``lat_vel``
  from the start: a linear lane change, where JRC-FSM ramps the lateral speed up at
  1.5 m/s^2 before its first sample and the ASAM template uses a sinusoid (the file's
  description says so); the run ends after 35 s (350 samples).

The ego's controller is esmini's ``ALKS_R157SM_Controller`` with its ``model``
property mapped from the case's model (:data:`ESMINI_MODEL`): FSM -> FSM, RSS -> RSS,
Reg157 -> Regulation, CC_human_driver -> ReferenceDriver; the DBN, which is
CC_human_driver's check and reaction behind a lateral-evidence filter, has no esmini
counterpart and maps to ReferenceDriver (the description says so).
:func:`jaxcutin.openscenario.read_concrete` reads a file's case values back.
"""

from __future__ import annotations

import argparse
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pandas as pd

from . import io, scenarios
from .scenarios import alks_cut_in as A
from .scenarios import cut_in as C

ESMINI_MODEL = {"FSM": "FSM", "RSS": "RSS", "Reg157": "Regulation",
                "CC_human_driver": "ReferenceDriver", "DBN": "ReferenceDriver"}
DATE = "2026-01-01T00:00:00"
AUTHOR = "jaxcutin"
SCENARIOS = ("alks_cut_in", "cut_in")
ROAD = "road_networks/alks_road_straight.xodr"
JRC_VEHICLE = "jrc_car"  # JRC-FSM's 4.3 m x 1.9 m car


def _el(parent, tag, **attrs):
    e = ET.SubElement(parent, tag) if parent is not None else ET.Element(tag)
    for k, v in attrs.items():
        e.set(k.rstrip("_"), str(v))
    return e


def _header(root, description):
    h = _el(root, "FileHeader", revMajor=1, revMinor=2, date=DATE, description=description,
            author=AUTHOR)
    return h


def _num(v) -> str:
    return repr(float(v))


def _write(root: ET.Element, path: Path) -> Path:
    ET.indent(root, space="  ")
    text = '<?xml version="1.0" encoding="utf-8"?>\n' + ET.tostring(root, encoding="unicode")
    return io.replace_atomic(path, lambda f: f.write(text + "\n"), mode="w")


# ---- the files beside the scenarios -----------------------------------------------------


def write_catalogue(out: Path) -> Path:
    """``catalogs/vehicles/vehicle_catalog.xosc``: the ASAM catalogue's boxes (and
    JRC-FSM's car)."""
    root = _el(None, "OpenSCENARIO")
    _header(root, "Vehicle catalogue: the ASAM ALKS catalogue's bounding boxes, JRC-FSM's car")
    cat = _el(root, "Catalog", name="vehicle_catalog")
    category = {"truck": "truck", "van": "van", "bus": "bus", "motorbike": "motorbike"}
    entries = {**A.VEHICLES, JRC_VEHICLE: (C.LENGTH_M, C.WIDTH_M, 0.0)}
    for name, (length, width, cx) in entries.items():
        v = _el(cat, "Vehicle", name=name, vehicleCategory=category.get(name, "car"))
        box = _el(v, "BoundingBox")
        _el(box, "Center", x=cx, y=0.0, z=0.9)
        _el(box, "Dimensions", width=width, length=length, height=1.8)
        _el(v, "Performance", maxSpeed=70, maxAcceleration=10, maxDeceleration=10)
        axles = _el(v, "Axles")
        _el(axles, "FrontAxle", maxSteering=0.5, wheelDiameter=0.8, trackWidth=1.68,
            positionX=max(cx * 2, 0.5), positionZ=0.4)
        _el(axles, "RearAxle", maxSteering=0, wheelDiameter=0.8, trackWidth=1.68, positionX=0,
            positionZ=0.4)
        props = _el(v, "Properties")
        if name == "car_ego":
            _el(props, "Property", name="type", value="ego_vehicle")
    return _write(root, out / "catalogs" / "vehicles" / "vehicle_catalog.xosc")


def write_road(out: Path) -> Path:
    """A straight 10 km road: right of the reference line two borders (2.0, 0.75 m),
    three 3.5 m driving lanes (-3, -4, -5) and a 3 m hard shoulder."""
    root = _el(None, "OpenDRIVE")
    _el(root, "header", revMajor=1, revMinor=6, name="alks_road_straight", version="1.00",
        date=DATE, north=0, south=0, east=0, west=0)
    road = _el(root, "road", name="Road", length=10000, id=0, junction=-1, rule="RHT")
    _el(road, "type", s=0, type="motorway")
    pv = _el(road, "planView")
    g = _el(pv, "geometry", s=0, x=0, y=0, hdg=0, length=10000)
    _el(g, "line")
    lanes = _el(road, "lanes")
    sec = _el(lanes, "laneSection", s=0)
    center = _el(sec, "center")
    c = _el(center, "lane", id=0, type="none", level="false")
    _el(c, "roadMark", sOffset=0, type="solid", weight="standard", color="standard", width=0.3)
    right = _el(sec, "right")
    for lid, kind, width in ((-1, "border", 2.0), (-2, "border", 0.75), (-3, "driving", 3.5),
                             (-4, "driving", 3.5), (-5, "driving", 3.5), (-6, "stop", 3.0)):
        ln = _el(right, "lane", id=lid, type=kind, level="false")
        _el(ln, "width", sOffset=0, a=width, b=0, c=0, d=0)
        mark = "broken" if kind == "driving" and lid != -5 else "solid"
        _el(ln, "roadMark", sOffset=0, type=mark, weight="standard", color="standard",
            width=0.15)
    return _write(root, out / ROAD)


# ---- one case -----------------------------------------------------------------------------


def _declare(root, values: dict, types: dict):
    block = _el(root, "ParameterDeclarations")
    for name, v in values.items():
        t = types[name]
        text = str(v) if t == "string" else str(int(v)) if t == "integer" else _num(v)
        _el(block, "ParameterDeclaration", name=name, parameterType=t, value=text)


def _speed(parent, target_el):
    sa = _el(_el(_el(parent, "PrivateAction"), "LongitudinalAction"), "SpeedAction")
    _el(sa, "SpeedActionDynamics", dynamicsShape="step", dynamicsDimension="time", value=0)
    target_el(_el(sa, "SpeedActionTarget"))


def _ego(entities, model: str):
    ego = _el(entities, "ScenarioObject", name="Ego")
    _el(ego, "CatalogReference", catalogName="vehicle_catalog", entryName="car_ego")
    ctl = _el(_el(ego, "ObjectController"), "Controller", name="ALKS_R157SM_Controller")
    props = _el(ctl, "Properties")
    _el(props, "Property", name="esminiController", value="ALKS_R157SM_Controller")
    _el(props, "Property", name="model", value=ESMINI_MODEL.get(model, "Regulation"))
    _el(props, "Property", name="cruise", value="true")


def _start(parent, name, cond_name, value=0.0):
    t = _el(_el(parent, "StartTrigger"), "ConditionGroup")
    c = _el(t, "Condition", name=cond_name, delay=0, conditionEdge="none")
    _el(_el(c, "ByValueCondition"), "SimulationTimeCondition", value=value,
        rule="greaterOrEqual")


def _cut_in_lane_change(sb):
    """The story's act, its one event and the cut-in vehicle's LaneChangeAction (both
    templates share them; the dynamics and the start condition are each template's)."""
    story = _el(sb, "Story", name="CutInStory")
    act = _el(story, "Act", name="CutInAct")
    mg = _el(act, "ManeuverGroup", maximumExecutionCount=1, name="CutInManeuverGroup")
    _el(_el(mg, "Actors", selectTriggeringEntities="false"), "EntityRef",
        entityRef="CutInVehicle")
    ev = _el(_el(mg, "Maneuver", name="CutInManeuver"), "Event", name="CutInEvent",
             priority="override")
    lc = _el(_el(_el(_el(ev, "Action", name="CutInAction"), "PrivateAction"), "LateralAction"),
             "LaneChangeAction")
    return act, ev, lc


def _activate_story(sb):
    story = _el(sb, "Story", name="ActivateALKSControllerStory")
    act = _el(story, "Act", name="ActivateALKSControllerAct")
    mg = _el(act, "ManeuverGroup", maximumExecutionCount=1,
             name="ActivateALKSControllerManeuverGroup")
    _el(_el(mg, "Actors", selectTriggeringEntities="false"), "EntityRef", entityRef="Ego")
    ev = _el(_el(mg, "Maneuver", name="ActivateALKSControllerManeuver"), "Event",
             name="ActivateALKSControllerEvent", priority="override")
    a = _el(_el(ev, "Action", name="ActivateALKSControllerAction"), "PrivateAction")
    _el(_el(a, "ControllerAction"), "ActivateControllerAction", lateral="true",
        longitudinal="true")
    _start(ev, "ActivateALKSControllerEvent", "ActivateALKSControllerEventCondition",
           A.ACTIVATE_S)
    _start(act, "ActivateALKSControllerAct", "ActivateALKSControllerActCondition")


def _base(description, values, types, model):
    root = _el(None, "OpenSCENARIO")
    _header(root, description)
    _declare(root, values, types)
    cl = _el(root, "CatalogLocations")
    _el(_el(cl, "VehicleCatalog"), "Directory", path="./catalogs/vehicles")
    _el(_el(root, "RoadNetwork"), "LogicFile", filepath="./" + ROAD)
    entities = _el(root, "Entities")
    _ego(entities, model)
    return root, entities


def alks_case(values: dict, model: str) -> ET.Element:
    """The 4.4 cut-in of one case (``values``: the template's parameters)."""
    types = {n: "double" for n in A.CASE_COLUMNS}
    types[A.MODEL], types[A.LANE] = "string", "integer"
    dbn = " The DBN has no esmini counterpart: ReferenceDriver." if model == "DBN" else ""
    root, entities = _base(
        f"ALKS 4.4 cut-in (ASAM OSC-ALKS-scenarios template), one case of jaxcutin model "
        f"{model} (esmini ALKS_R157SM model {ESMINI_MODEL.get(model, 'Regulation')}).{dbn}",
        values, types, model)
    cut = _el(entities, "ScenarioObject", name="CutInVehicle")
    _el(cut, "CatalogReference", catalogName="vehicle_catalog", entryName=f"${A.MODEL}")
    sb = _el(root, "Storyboard")
    acts = _el(_el(sb, "Init"), "Actions")
    ego = _el(acts, "Private", entityRef="Ego")
    pos = _el(_el(_el(ego, "PrivateAction"), "TeleportAction"), "Position")
    _el(pos, "LanePosition", roadId=0, laneId=-4, offset=0.0, s=5.0)
    _speed(ego, lambda t: _el(t, "AbsoluteTargetSpeed", value=f"${{${A.EGO} / 3.6}}"))
    cp = _el(acts, "Private", entityRef="CutInVehicle")
    pos = _el(_el(_el(cp, "PrivateAction"), "TeleportAction"), "Position")
    _el(pos, "RelativeLanePosition", entityRef="Ego", dLane=f"${A.LANE}",
        ds=f"${{${A.DX0} + (-10.0 * (${A.REL} / 3.6))}}", offset=0.0)
    _speed(cp, lambda t: _el(t, "RelativeTargetSpeed", entityRef="Ego",
                             value=f"${{${A.REL} / 3.6}}", speedTargetValueType="delta",
                             continuous="false"))
    _activate_story(sb)
    act, ev, lc = _cut_in_lane_change(sb)
    _el(lc, "LaneChangeActionDynamics", dynamicsShape="sinusoidal", value=f"${A.VY}",
        dynamicsDimension="rate")
    _el(_el(lc, "LaneChangeTarget"), "RelativeTargetLane", entityRef="Ego", value=0)
    sa = _el(_el(_el(_el(ev, "Action", name="CutInAccelerateAction"), "PrivateAction"),
                 "LongitudinalAction"), "SpeedAction")
    # OpenSCENARIO 1.2: a rate is non-negative; the target gives the direction
    _el(sa, "SpeedActionDynamics", dynamicsShape="linear",
        value=f"${{sqrt(pow(${A.RATE}, 2))}}", dynamicsDimension="rate")
    _el(_el(sa, "SpeedActionTarget"), "AbsoluteTargetSpeed", value=f"${{${A.TARGET} / 3.6}}")
    t = _el(_el(ev, "StartTrigger"), "ConditionGroup")
    c = _el(t, "Condition", name="CutInStartCondition", delay=0, conditionEdge="rising")
    bec = _el(c, "ByEntityCondition")
    _el(_el(bec, "TriggeringEntities", triggeringEntitiesRule="any"), "EntityRef",
        entityRef="Ego")
    _el(_el(bec, "EntityCondition"), "RelativeDistanceCondition", entityRef="CutInVehicle",
        relativeDistanceType="longitudinal", value=f"${A.DX0}", freespace="true",
        rule="lessThan", coordinateSystem="entity")
    _start(act, "CutInAct", "CutInActStart")
    stop = _el(_el(sb, "StopTrigger"), "ConditionGroup")
    c = _el(stop, "Condition", name="End", delay=A.END_DELAY_S, conditionEdge="rising")
    _el(_el(c, "ByValueCondition"), "StoryboardElementStateCondition",
        storyboardElementType="action", storyboardElementRef="CutInAction",
        state="completeState")
    return root


def jrc_case(values: dict, model: str) -> ET.Element:
    """A JRC-FSM cut-in case (``ego_kmh, cut_in_kmh, long_dist, lat_vel``)."""
    types = {n: "double" for n in C.CASE_COLUMNS}
    dbn = " The DBN has no esmini counterpart: ReferenceDriver." if model == "DBN" else ""
    root, entities = _base(
        "JRC-FSM cut-in case: both cars 4.3 m x 1.9 m, the cut-in car long_dist m ahead "
        "(bumper to bumper) and 3.5 m to the side, crossing at lat_vel from the start "
        "(here a linear lane change; JRC-FSM ramps the lateral speed up at 1.5 m/s^2 "
        "before its first sample, where the ASAM template uses a sinusoid), 35 s; jaxcutin "
        f"model {model} (esmini ALKS_R157SM model "
        f"{ESMINI_MODEL.get(model, 'Regulation')}).{dbn}", values, types, model)
    entities.find("ScenarioObject/CatalogReference").set("entryName", JRC_VEHICLE)
    cut = _el(entities, "ScenarioObject", name="CutInVehicle")
    _el(cut, "CatalogReference", catalogName="vehicle_catalog", entryName=JRC_VEHICLE)
    sb = _el(root, "Storyboard")
    acts = _el(_el(sb, "Init"), "Actions")
    ego = _el(acts, "Private", entityRef="Ego")
    pos = _el(_el(_el(ego, "PrivateAction"), "TeleportAction"), "Position")
    _el(pos, "LanePosition", roadId=0, laneId=-4, offset=0.0, s=5.0)
    _speed(ego, lambda t: _el(t, "AbsoluteTargetSpeed", value="${$ego_kmh / 3.6}"))
    cp = _el(acts, "Private", entityRef="CutInVehicle")
    pos = _el(_el(_el(cp, "PrivateAction"), "TeleportAction"), "Position")
    _el(pos, "RelativeLanePosition", entityRef="Ego", dLane=1,
        ds=f"${{$long_dist + {C.LENGTH_M!r}}}", offset=0.0)
    _speed(cp, lambda t: _el(t, "AbsoluteTargetSpeed", value="${$cut_in_kmh / 3.6}"))
    _activate_story(sb)
    act, ev, lc = _cut_in_lane_change(sb)
    _el(lc, "LaneChangeActionDynamics", dynamicsShape="linear", value="$lat_vel",
        dynamicsDimension="rate")
    _el(_el(lc, "LaneChangeTarget"), "RelativeTargetLane", entityRef="Ego", value=0)
    _start(ev, "CutInEvent", "CutInStartCondition")
    _start(act, "CutInAct", "CutInActStart")
    stop = _el(_el(sb, "StopTrigger"), "ConditionGroup")
    c = _el(stop, "Condition", name="End", delay=0, conditionEdge="rising")
    _el(_el(c, "ByValueCondition"), "SimulationTimeCondition",
        value=C.HORIZON_SAMPLES / C.FREQ_HZ, rule="greaterOrEqual")
    return root


def export(cases: pd.DataFrame, scenario: str, out, model: str | None = None) -> list[Path]:
    """One concrete ``.xosc`` per case under ``out`` (and the catalogue and road beside
    them); the ego's model is each row's ``model`` column, else ``model`` (default
    Reg157). Returns the scenario files' paths."""
    if scenario not in SCENARIOS:
        raise ValueError(f"scenario must be one of {', '.join(SCENARIOS)}; got {scenario!r}")
    scn = scenarios.get(scenario)
    models = (cases["model"].astype(str).to_numpy() if "model" in cases.columns
              else np.full(len(cases), model or "Reg157"))
    if model is not None and "model" in cases.columns:
        raise ValueError("--model is for cases without a model column")
    for m in set(models):
        if m not in ESMINI_MODEL:
            raise ValueError(f"model {m!r} has no esmini ALKS_R157SM counterpart; models: "
                             f"{', '.join(ESMINI_MODEL)}")
    frame = scn.validate(cases).reset_index(drop=True)
    out = Path(out)
    write_catalogue(out)
    write_road(out)
    build = alks_case if scenario == "alks_cut_in" else jrc_case
    paths = []
    for i, row in frame.iterrows():
        values = {c: row[c] for c in scn.case_columns}
        paths.append(_write(build(values, models[i]), out / f"{scenario}_{i:05d}_{models[i]}.xosc"))
    return paths


# ---- the command line ---------------------------------------------------------------------


def add_parser(sub, common) -> None:
    e = sub.add_parser("export", parents=[common],
                       help="concrete OpenSCENARIO 1.2 files, one per case")
    e.add_argument("--cases", required=True,
                   help="CSV of cases (cases_results.csv, r157_failures.csv, ...): the "
                        "scenario's case columns; a model column picks each file's controller")
    e.add_argument("--scenario", default="alks_cut_in", help="alks_cut_in (default) or cut_in")
    e.add_argument("--model", default=None,
                   help="the ego's model for cases without a model column (default Reg157)")
    e.add_argument("--out", required=True, help="output folder")


def cmd(a: argparse.Namespace, usage_error) -> int:
    try:
        if a.scenario not in SCENARIOS:
            raise ValueError(f"--scenario must be one of {', '.join(SCENARIOS)}; got "
                             f"{a.scenario!r}")
        try:
            cases = pd.read_csv(a.cases)
        except FileNotFoundError:
            raise ValueError(f"--cases {a.cases!r}: no such file") from None
        except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as e:
            raise ValueError(f"--cases {a.cases!r} is not a readable CSV: {e}") from None
        out = io.check_out_dir(a.out)
        paths = export(cases, a.scenario, out, a.model)
    except (ValueError, TypeError) as e:
        raise usage_error(str(e)) from None
    print(f"wrote {len(paths):,} scenarios, catalogs/ and road_networks/ under {out}")
    return 0
