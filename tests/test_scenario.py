"""Scenario files: defaults, lossless round trips, validation errors naming the field, assets."""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import shapely
from hypothesis import assume, given
from hypothesis import strategies as st

from tests.checker import check_states, comfort_margins, occluded_region, wrap_angle
from tests.conftest import SCENARIO_DIR, bundled_scenario_paths
from visplan.scenario import (
    AI_DECK_INTRINSICS,
    MIN_HALF_FOV_RAD,
    Camera,
    MissionSegment,
    Obstacle,
    PlannerParams,
    Scenario,
    ScenarioError,
    Workspace,
    bundled_scenarios,
    dumps_scenario,
    id_slug,
    load_bundled_scenario,
    load_scenario,
    parse_scenario_text,
    save_scenario,
    scenario_from_dict,
    scenario_to_dict,
    validate_scenario,
)

FORMATS_EXAMPLE = {
    "format": "visplan-scenario",
    "version": 1,
    "name": "one-box",
    "workspace": {"min": [-4.0, -4.0, 0.0], "max": [4.0, 4.0, 2.5]},
    "camera": {"half_fov_h": 0.7854, "half_fov_v": 0.5236, "resolution": [324, 324]},
    "input_bounds": [0.5, 0.5, 0.2, 0.3],
    "standoff": 0.3,
    "vehicle_radius": 0.06,
    "obstacles": [
        {"id": "box", "polygon": [[0.5, -0.5], [1.5, -0.5], [1.5, 0.5], [0.5, 0.5]],
         "height": 2.0}
    ],
    "pois": [{"id": "tag0", "position": [3.0, 0.0, 1.0], "tag_id": 0, "tag_size": 0.16}],
    "start": [-3.0, 2.5, 1.0, -0.4],
    "goal": [2.0, 2.5, 1.2, -0.6],
    "mission": [{"goal": [2.0, 2.5, 1.2, -0.6], "pois": ["tag0"]}],
    "planner": {"gain": 1.0, "mu": 0.05, "chi": 0.025, "delta": 0.1, "eps_z": 0.02,
                "dt": 0.02, "t_max": 120.0, "goal_tolerance": [0.05, 0.05]},
}


def _filled(d: dict[str, Any]) -> dict[str, Any]:
    """``d`` with the planner's defaults filled in (a file that names every field)."""
    d = json.loads(json.dumps(d))
    defaults = scenario_to_dict(scenario_from_dict(d))["planner"]
    d["planner"] = {**defaults, **d.get("planner", {})}
    return d


# ------------------------------------------------------------------------ defaults


def test_formats_example_loads_and_round_trips() -> None:
    scn = scenario_from_dict(FORMATS_EXAMPLE)
    assert scn.name == "one-box"
    assert scn.obstacles[0].top(scn.workspace) == 2.0
    assert scn.camera.intrinsics is None
    assert scn.camera.fx == pytest.approx(162.0 / math.tan(0.7854))
    assert (scn.camera.cx, scn.camera.cy) == (162.0, 162.0)
    assert scenario_to_dict(scn) == _filled(FORMATS_EXAMPLE)
    assert scenario_from_dict(scenario_to_dict(scn)) == scn


def test_minimal_file_takes_the_documented_defaults(minimal_scenario_dict) -> None:
    scn = scenario_from_dict(minimal_scenario_dict)
    fx, fy, cx, cy = AI_DECK_INTRINSICS
    assert scn.camera.intrinsics == AI_DECK_INTRINSICS
    assert scn.camera.resolution == (324, 324)
    # Conservative half-angles: the planner's FoV lies inside the image on both sides.
    assert scn.camera.half_fov_h == math.atan(min(cx, 324 - cx) / fx)
    assert scn.camera.half_fov_v == math.atan(min(cy, 324 - cy) / fy)
    assert math.degrees(2 * scn.camera.half_fov_h) == pytest.approx(83.2, abs=0.1)
    assert scn.vehicle_radius == 0.06
    assert scn.name == "unnamed"
    assert scn.mission == ()
    assert scn.planner == PlannerParams()
    assert scn.pois[0].tag_id == 0 and scn.pois[0].tag_size == 0.16
    assert scn.obstacles[0].height is None
    assert scn.obstacles[0].top(scn.workspace) == scn.workspace.ceiling == 2.5


def test_tag_id_defaults_to_the_poi_index(minimal_scenario_dict) -> None:
    d = minimal_scenario_dict
    d["pois"] = [
        {"id": "a", "position": [3.0, 0.0, 1.0]},
        {"id": "b", "position": [3.0, 1.0, 1.0], "tag_id": 7},
        {"id": "c", "position": [3.0, 2.0, 1.0]},
    ]
    assert [p.tag_id for p in scenario_from_dict(d).pois] == [0, 7, 2]


def test_planner_defaults_and_partial_planner(minimal_scenario_dict) -> None:
    minimal_scenario_dict["planner"] = {"dt": 0.01, "goal_tolerance": [0.1, 0.02]}
    params = scenario_from_dict(minimal_scenario_dict).planner
    assert params == dataclasses.replace(PlannerParams(), dt=0.01, goal_tolerance=(0.1, 0.02))


def test_planner_params_are_read_and_written_generically(minimal_scenario_dict) -> None:
    """Every dataclass field of PlannerParams is a key of the file, and nothing else is."""
    names = [f.name for f in dataclasses.fields(PlannerParams)]
    written = scenario_to_dict(scenario_from_dict(minimal_scenario_dict))["planner"]
    assert list(written) == names
    changed = {n: (list(v) if isinstance(v, tuple) else v) for n, v in written.items()}
    for name in names:
        value = written[name]
        changed[name] = [0.9 * x for x in value] if isinstance(value, list) else 0.9 * value
    changed["mu"], changed["chi"] = 0.2, 0.1
    changed["delta"], changed["eps_z"] = 0.2, 0.05
    minimal_scenario_dict["planner"] = changed
    scn = scenario_from_dict(minimal_scenario_dict)
    assert scenario_to_dict(scn)["planner"] == changed


def test_segments_without_and_with_a_mission(minimal_scenario_dict) -> None:
    d = minimal_scenario_dict
    d["pois"].append({"id": "tag1", "position": [3.0, 1.0, 1.0]})
    scn = scenario_from_dict(d)
    assert scn.segments() == (MissionSegment(goal=scn.goal, pois=("tag0", "tag1")),)
    d["mission"] = [
        {"goal": [0.0, 2.5, 1.0, 0.0], "pois": ["tag1"]},
        {"goal": [2.0, 2.5, 1.2, -0.6], "pois": ["tag0", "tag1"]},
    ]
    scn = scenario_from_dict(d)
    assert [s.pois for s in scn.segments()] == [("tag1",), ("tag0", "tag1")]
    assert scn.segments()[0].goal == (0.0, 2.5, 1.0, 0.0)


def test_lookup_by_id(default_scenario) -> None:
    scn = default_scenario
    assert scn.poi("tag0").id == "tag0"
    assert scn.obstacle(scn.obstacles[0].id) is scn.obstacles[0]
    with pytest.raises(ScenarioError, match="tag9") as err:
        scn.poi("tag9")
    assert err.value.field == "poi_id"
    with pytest.raises(ScenarioError, match="nothing") as err:
        scn.obstacle("nothing")
    assert err.value.field == "obstacle_id"


def test_workspace_helpers() -> None:
    ws = Workspace((-1.0, -2.0, 0.0), (1.0, 2.0, 3.0))
    assert ws.min_xy == (-1.0, -2.0) and ws.max_xy == (1.0, 2.0)
    assert (ws.floor, ws.ceiling) == (0.0, 3.0)
    assert ws.contains((1.0, -2.0, 0.0)) and not ws.contains((1.01, 0.0, 1.0))


# ---------------------------------------------------------------- replace-friendly


def test_replace_normalises_sequences_and_stays_hashable(default_scenario) -> None:
    scn = default_scenario
    poi = dataclasses.replace(scn.pois[0], position=np.array([1, 2, 1]))
    assert poi.position == (1.0, 2.0, 1.0) and isinstance(poi.position[0], float)
    moved = dataclasses.replace(scn, start=np.array(scn.start), pois=[scn.pois[0]])
    assert moved == scn and hash(moved) == hash(scn)
    obs = dataclasses.replace(scn.obstacles[0], polygon=[[0, 0], [1, 0], [0, 1]])
    assert obs.polygon == ((0.0, 0.0), (1.0, 0.0), (0.0, 1.0))


def test_with_poi_and_with_obstacle_replace_by_id_or_append(default_scenario) -> None:
    scn = default_scenario
    poi = dataclasses.replace(scn.pois[0], position=(0.0, 3.5, 1.0))
    assert scn.with_poi(poi).poi(poi.id) == poi
    assert len(scn.with_poi(poi).pois) == len(scn.pois)
    new = Obstacle("extra", ((3.0, 3.0), (3.5, 3.0), (3.5, 3.5)))
    grown = scn.with_obstacle(new)
    assert grown.obstacles[-1] == new and len(grown.obstacles) == len(scn.obstacles) + 1
    validate_scenario(grown)


def test_validate_catches_a_bad_replacement(default_scenario) -> None:
    inside = default_scenario.obstacles[0].polygon[0]
    poi = dataclasses.replace(default_scenario.pois[0], position=(*inside, 1.0))
    # A vertex is on the boundary: fine. The centroid is strictly inside: not fine.
    validate_scenario(default_scenario.with_poi(poi))
    centroid = shapely.Polygon(default_scenario.obstacles[0].polygon).centroid
    poi = dataclasses.replace(poi, position=(centroid.x, centroid.y, 1.0))
    with pytest.raises(ScenarioError) as err:
        validate_scenario(default_scenario.with_poi(poi))
    assert err.value.field == "pois[0].position"
    with pytest.raises(ScenarioError):
        dumps_scenario(default_scenario.with_poi(poi))


# -------------------------------------------------------------------- camera forms


@pytest.mark.parametrize(
    "camera",
    [
        {"half_fov_h": 0.6, "half_fov_v": 0.4, "resolution": [324, 324]},
        {"resolution": [640, 480], "intrinsics": [500.0, 510.0, 300.0, 250.0]},
        {"half_fov_h": 0.5, "half_fov_v": 0.3, "resolution": [324, 324],
         "intrinsics": [181.9, 182.6, 162.5, 160.8]},
    ],
    ids=["half-angles", "intrinsics", "both"],
)
def test_camera_form_survives_a_round_trip(minimal_scenario_dict, camera) -> None:
    minimal_scenario_dict["camera"] = camera
    scn = scenario_from_dict(minimal_scenario_dict)
    assert scenario_to_dict(scn)["camera"] == camera
    assert scenario_from_dict(scenario_to_dict(scn)) == scn


@pytest.mark.parametrize(
    ("camera", "field"),
    [
        ({"half_fov_h": 0.6, "half_fov_v": 1e-300, "resolution": [324, 324]}, "camera.half_fov_v"),
        ({"half_fov_h": 9e-4, "half_fov_v": 0.4, "resolution": [324, 324]}, "camera.half_fov_h"),
        ({"resolution": [324, 324], "intrinsics": [1e300, 182.0, 162.0, 162.0]}, "camera.intrinsics[0]"),
        ({"resolution": [324, 324], "intrinsics": [182.0, 2e5, 162.0, 162.0]}, "camera.intrinsics[1]"),
    ],
)
def test_a_camera_narrower_than_a_milliradian_is_refused_naming_its_field(minimal_scenario_dict, camera, field) -> None:
    """Its focal length in pixels would overflow the renderer's raster (a fuzzed film ended in a
    warning of invalid values cast)."""
    minimal_scenario_dict["camera"] = camera
    with pytest.raises(ScenarioError, match=r"\[0.001, pi/2\) rad") as caught:
        scenario_from_dict(minimal_scenario_dict)
    assert caught.value.field == field


def test_intrinsics_only_gives_conservative_half_angles(minimal_scenario_dict) -> None:
    minimal_scenario_dict["camera"] = {"resolution": [640, 480],
                                       "intrinsics": [500.0, 510.0, 300.0, 250.0]}
    cam = scenario_from_dict(minimal_scenario_dict).camera
    assert cam.half_fov_h == math.atan(300.0 / 500.0)  # cx is nearer the left edge
    assert cam.half_fov_v == math.atan(230.0 / 510.0)  # cy is nearer the bottom edge
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (500.0, 510.0, 300.0, 250.0)


def test_changing_half_angles_of_an_intrinsics_camera_is_saved(minimal_scenario_dict) -> None:
    scn = scenario_from_dict(minimal_scenario_dict)
    narrower = dataclasses.replace(scn, camera=dataclasses.replace(scn.camera, half_fov_h=0.5))
    again = scenario_from_dict(scenario_to_dict(narrower))
    assert again == narrower and again.camera.half_fov_h == 0.5


def test_half_angle_camera_is_the_centred_pinhole_of_its_fov() -> None:
    cam = Camera(half_fov_h=math.pi / 4, half_fov_v=math.pi / 6, resolution=(320, 240))
    assert (cam.cx, cam.cy) == (160.0, 120.0)
    assert cam.fx == pytest.approx(160.0)
    assert math.atan(cam.cy / cam.fy) == pytest.approx(math.pi / 6)


# -------------------------------------------------------------------- validation


def _set(path: str, value: Any) -> Callable[[dict[str, Any]], None]:
    """A mutation that sets ``d[a][b]...`` (path like ``pois.0.position``) to ``value``."""
    def mutate(d: dict[str, Any]) -> None:
        keys = [int(k) if k.isdigit() else k for k in path.split(".")]
        target = d
        for k in keys[:-1]:
            target = target[k]
        target[keys[-1]] = value
    return mutate


def _delete(path: str) -> Callable[[dict[str, Any]], None]:
    def mutate(d: dict[str, Any]) -> None:
        keys = [int(k) if k.isdigit() else k for k in path.split(".")]
        target = d
        for k in keys[:-1]:
            target = target[k]
        del target[keys[-1]]
    return mutate


def _add_second(kind: str, item: dict[str, Any]) -> Callable[[dict[str, Any]], None]:
    return lambda d: d[kind].append(item)


BOX2 = {"id": "box", "polygon": [[-2.0, -2.0], [-1.0, -2.0], [-1.0, -1.0]]}
BAD = [
    ("unknown-top", _set("colour", "red"), "colour", "unknown key"),
    ("unknown-nested", _set("workspace.mid", [0, 0, 0]), "workspace.mid", "unknown key"),
    ("unknown-planner", _set("planner", {"speed": 1.0}), "planner.speed", "unknown key"),
    ("missing-start", _delete("start"), "start", "missing"),
    ("missing-position", _delete("pois.0.position"), "pois[0].position", "missing"),
    ("missing-format", _delete("format"), "format", "missing"),
    ("wrong-format", _set("format", "visplan-trajectory"), "format", "visplan-scenario"),
    ("future-version", _set("version", 2), "version", "unsupported"),
    ("bool-version", _set("version", True), "version", "unsupported"),
    ("string-number", _set("standoff", "0.3"), "standoff", "expected a number"),
    ("bool-number", _set("standoff", True), "standoff", "boolean"),
    ("bool-in-vector", _set("start", [0.0, True, 1.0, 0.0]), "start[1]", "boolean"),
    ("null-height", _set("obstacles.0.height", None), "obstacles[0].height", "null"),
    ("short-start", _set("start", [0.0, 0.0, 1.0]), "start", "expected 4 values"),
    ("object-not-array", _set("goal", {"x": 1}), "goal", "expected an array"),
    ("string-not-array", _set("obstacles", "box"), "obstacles", "expected an array"),
    ("poi-not-object", _set("pois.0", [3, 0, 1]), "pois[0]", "expected an object"),
    ("nan", _set("start", [math.nan, 0.0, 1.0, 0.0]), "start[0]", "finite"),
    ("inf-vertex", _set("obstacles.0.polygon.1", [math.inf, 0.0]),
     "obstacles[0].polygon[1][0]", "finite"),
    ("huge-int", _set("standoff", 10**400), "standoff", "finite"),
    ("bowtie", _set("obstacles.0.polygon", [[0, 0], [1, 1], [1, 0], [0, 1]]),
     "obstacles[0].polygon", "not simple"),
    ("two-vertices", _set("obstacles.0.polygon", [[0, 0], [1, 0], [0, 0]]),
     "obstacles[0].polygon", "3 distinct"),
    ("collinear", _set("obstacles.0.polygon", [[0, 0], [1, 0], [2, 0]]),
     "obstacles[0].polygon", ""),
    ("vertex-3d", _set("obstacles.0.polygon.2", [1.5, 0.5, 2.0]),
     "obstacles[0].polygon[2]", "expected 2 values"),
    ("height-at-floor", _set("obstacles.0.height", 0.0), "obstacles[0].height", "above"),
    ("flat-workspace", _set("workspace.max", [4.0, 4.0, 0.0]), "workspace.max[2]", "exceed"),
    ("inverted-workspace", _set("workspace.min", [5.0, -4.0, 0.0]), "workspace.max[0]", ""),
    ("poi-in-obstacle", _set("pois.0.position", [1.0, 0.0, 1.0]),
     "pois[0].position", "inside obstacle 'box'"),
    ("poi-outside", _set("pois.0.position", [5.0, 0.0, 1.0]), "pois[0].position", "outside"),
    ("poi-below-floor", _set("pois.0.position", [3.0, 0.0, -0.1]), "pois[0].position",
     "outside"),
    ("fov-zero", _set("camera", {"half_fov_h": 0.0, "half_fov_v": 0.5}),
     "camera.half_fov_h", "[0.001, pi/2)"),
    ("fov-90", _set("camera", {"half_fov_h": 0.5, "half_fov_v": math.pi / 2}),
     "camera.half_fov_v", "[0.001, pi/2)"),
    ("fov-negative", _set("camera", {"half_fov_h": -0.5, "half_fov_v": 0.5}),
     "camera.half_fov_h", ""),
    ("one-half-angle", _set("camera", {"half_fov_h": 0.5}), "camera.half_fov_v", "missing"),
    ("empty-camera", _set("camera", {}), "camera", "intrinsics"),
    ("fx-zero", _set("camera", {"intrinsics": [0.0, 180.0, 160.0, 160.0]}),
     "camera.intrinsics[0]", "positive"),
    ("cx-outside", _set("camera", {"intrinsics": [180.0, 180.0, 400.0, 160.0]}),
     "camera.intrinsics[2]", "inside the image"),
    ("float-resolution", _set("camera", {"half_fov_h": 0.5, "half_fov_v": 0.5,
                                         "resolution": [324.0, 324]}),
     "camera.resolution[0]", "integer"),
    ("zero-resolution", _set("camera", {"half_fov_h": 0.5, "half_fov_v": 0.5,
                                        "resolution": [0, 324]}),
     "camera.resolution[0]", "positive"),
    ("zero-bound", _set("input_bounds", [0.5, 0.5, 0.0, 0.3]), "input_bounds[2]", "positive"),
    ("negative-bound", _set("input_bounds", [-0.5, 0.5, 0.2, 0.3]), "input_bounds[0]", ""),
    ("zero-standoff", _set("standoff", 0.0), "standoff", "positive"),
    ("negative-radius", _set("vehicle_radius", -0.01), "vehicle_radius", "negative"),
    ("zero-dt", _set("planner", {"dt": 0.0}), "planner.dt", "above 0"),
    ("negative-t-max", _set("planner", {"t_max": -1.0}), "planner.t_max", ""),
    ("zero-tolerance", _set("planner", {"goal_tolerance": [0.05, 0.0]}),
     "planner.goal_tolerance[1]", ""),
    ("long-tolerance", _set("planner", {"goal_tolerance": [0.05, 0.05, 0.05]}),
     "planner.goal_tolerance", "expected 2 values"),
    ("bool-gain", _set("planner", {"gain": True}), "planner.gain", "boolean"),
    ("chi-above-mu", _set("planner", {"chi": 0.1, "mu": 0.05}), "planner.chi", "chi < mu"),
    ("eps-above-delta", _set("planner", {"eps_z": 0.2, "delta": 0.1}), "planner.eps_z", ""),
    ("dt-above-t-max", _set("planner", {"dt": 2.0, "t_max": 1.0}), "planner.dt", "t_max"),
    ("duplicate-obstacle", _add_second("obstacles", BOX2), "obstacles[1].id", "duplicate"),
    ("duplicate-poi", _add_second("pois", {"id": "tag0", "position": [3.0, 1.0, 1.0]}),
     "pois[1].id", "duplicate"),
    ("empty-id", _set("pois.0.id", ""), "pois[0].id", "empty"),
    ("numeric-id", _set("obstacles.0.id", 3), "obstacles[0].id", "expected a string"),
    ("tag-id-float", _set("pois.0.tag_id", 1.0), "pois[0].tag_id", "integer"),
    ("tag-id-range", _set("pois.0.tag_id", 587), "pois[0].tag_id", "0..586"),
    ("tag-size-zero", _set("pois.0.tag_size", 0.0), "pois[0].tag_size", "positive"),
    ("mission-unknown-poi", _set("mission", [{"goal": [0, 0, 1, 0], "pois": ["tagX"]}]),
     "mission[0].pois[0]", "unknown PoI 'tagX'"),
    ("mission-poi-twice", _set("mission", [{"goal": [0, 0, 1, 0], "pois": ["tag0", "tag0"]}]),
     "mission[0].pois[1]", "twice"),
    ("mission-empty", _set("mission", []), "mission", "empty"),
    ("mission-goal-outside", _set("mission", [{"goal": [0, 0, 9, 0], "pois": ["tag0"]}]),
     "mission[0].goal", "outside"),
    ("mission-missing-pois", _set("mission", [{"goal": [0, 0, 1, 0]}]), "mission[0].pois",
     "missing"),
    ("start-outside", _set("start", [-5.0, 0.0, 1.0, 0.0]), "start", "outside"),
    ("goal-above-ceiling", _set("goal", [0.0, 0.0, 2.6, 0.0]), "goal", "outside"),
    ("name-number", _set("name", 7), "name", "expected a string"),
    # Ids and names: text every output can carry, and ids that stay apart as scene names.
    ("id-lone-surrogate", _set("pois.0.id", "\ud800"), "pois[0].id", "printable"),
    ("id-control-character", _set("obstacles.0.id", "a\tb"), "obstacles[0].id", "printable"),
    ("id-too-long", _set("obstacles.0.id", "o" * 65), "obstacles[0].id", "longer than 64"),
    ("ids-one-scene-name", lambda d: d["pois"].extend([{"id": "a.b", "position": [3.0, 1.0, 1.0]},
                                                       {"id": "a_b", "position": [3.0, 2.0, 1.0]}]),
     "pois[2].id", "'a_b' and pois[1].id 'a.b' are both 'a_b' as scene names"),
    ("name-control-character", _set("name", "a\x00b"), "name", "printable"),
    # The limits on work (docs/limits.md).
    ("too-many-obstacles", lambda d: d.update(obstacles=[dict(BOX2, id=f"b{k}") for k in range(1001)]),
     "obstacles", "at most 1000"),
    ("too-many-vertices", _set("obstacles.0.polygon", [[0.5 + 1e-4 * k, -0.5] for k in range(1001)]),
     "obstacles[0].polygon", "at most 1000"),
    ("too-many-vertices-in-all",
     lambda d: d.update(obstacles=[{"id": f"b{k}", "polygon": [[0.0, 0.0]] * 910} for k in range(11)]),
     "obstacles[10].polygon", "at most 10000 in all"),
    ("too-many-pois", lambda d: d.update(pois=[{"id": f"p{k}", "position": [3.0, 0.1 * k, 1.0]} for k in range(17)]),
     "pois", "at most 16"),
    ("too-many-legs", _set("mission", [{"goal": [0, 0, 1, 0], "pois": ["tag0"]}] * 101), "mission",
     "at most 100"),
    ("workspace-too-wide", _set("workspace", {"min": [-60.0, -4.0, 0.0], "max": [60.0, 4.0, 2.5]}),
     "workspace.max[0]", "at most 100 m"),
    ("workspace-too-tall", _set("workspace.max", [4.0, 4.0, 25.0]), "workspace.max[2]", "at most 20 m"),
    ("vertex-far-outside", _set("obstacles.0.polygon", [[1e308, 1e308], [-1e308, 1e308], [0.0, -1e308]]),
     "obstacles[0].polygon[0]", "outside the workspace"),
    ("dt-too-small", _set("planner", {"dt": 1e-5}), "planner.dt", "at least 0.0001 s"),
    ("too-many-steps", _set("planner", {"t_max": 1e3, "dt": 1e-3}), "planner.t_max", "at most 200000"),
    ("flight-too-long", _set("planner", {"t_max": 5e3, "dt": 1.0}), "planner.t_max", "at most 4000 s"),
    ("mission-leg-without-pois", _set("mission", [{"goal": [2.0, 2.5, 1.2, -0.6], "pois": []}]),
     "mission[0].pois", "at least one PoI"),
    ("resolution-too-large", _set("camera", {"half_fov_h": 0.5, "half_fov_v": 0.5, "resolution": [10**400, 324]}),
     "camera.resolution[0]", "at most 4096 px"),
]


@pytest.mark.parametrize(("mutate", "field", "text"), [b[1:] for b in BAD],
                         ids=[b[0] for b in BAD])
def test_bad_scenarios_are_rejected_naming_the_field(
    minimal_scenario_dict, mutate, field, text
) -> None:
    mutate(minimal_scenario_dict)
    with pytest.raises(ScenarioError) as err:
        scenario_from_dict(minimal_scenario_dict)
    assert err.value.field == field, str(err.value)
    assert text in err.value.message
    assert str(err.value) == f"{field}: {err.value.message}"


def test_not_an_object_is_rejected() -> None:
    with pytest.raises(ScenarioError, match="expected an object"):
        scenario_from_dict([1, 2, 3])  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "mutate",
    [
        _set("vehicle_radius", 0.0),
        _set("start", [-3, 2, 1, 7]),  # ints, and a yaw far outside (-pi, pi]
        _set("start", [0.0, 0.0, 1.0, math.pi]),  # behind the box: not admissible, still loads
        _set("pois.0.position", [1.5, 0.0, 1.0]),  # a tag on the box's wall
        _delete("obstacles"),
        _set("obstacles.0.polygon", [[-5, -5], [-3, -5], [-3, -3], [-5, -3]]),  # past the walls
        _set("obstacles.0.polygon",  # an L, clockwise
             [[0, 0], [0, 2], [0.5, 2], [0.5, 0.5], [2, 0.5], [2, 0]]),
        _set("pois", []),
    ],
    ids=["radius-0", "ints", "inadmissible-start", "poi-on-wall", "no-obstacles",
         "beyond-walls", "l-shape-cw", "no-pois"],
)
def test_unusual_but_valid_scenarios_load(minimal_scenario_dict, mutate) -> None:
    mutate(minimal_scenario_dict)
    scn = scenario_from_dict(minimal_scenario_dict)
    assert scenario_from_dict(scenario_to_dict(scn)) == scn


# ------------------------------------------------------------------------- files


def test_load_save_round_trip(tmp_path: Path, default_scenario) -> None:
    path = save_scenario(default_scenario, tmp_path / "copy.json")
    assert load_scenario(path) == default_scenario
    assert path.read_text() == dumps_scenario(default_scenario)
    assert [p.name for p in tmp_path.iterdir()] == ["copy.json"]  # no temporary left behind


def test_save_refuses_an_invalid_scenario_and_keeps_the_old_file(tmp_path, default_scenario):
    path = save_scenario(default_scenario, tmp_path / "s.json")
    before = path.read_text()
    broken = dataclasses.replace(default_scenario, standoff=-1.0)
    with pytest.raises(ScenarioError, match="standoff"):
        save_scenario(broken, path)
    assert path.read_text() == before
    assert [p.name for p in tmp_path.iterdir()] == ["s.json"]


@pytest.mark.parametrize(
    ("content", "text"),
    [
        (b"{\"format\": ", "not valid JSON"),
        (b"", "not valid JSON"),
        (b"\xff\xfe\x00", "UTF-8"),
        (b"{\"a\": 1, \"a\": 2}", "duplicate key 'a'"),
    ],
    ids=["truncated", "empty", "binary", "duplicate-key"],
)
def test_unparsable_file_names_the_file(tmp_path: Path, content: bytes, text: str) -> None:
    path = tmp_path / "bad.json"
    path.write_bytes(content)
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    assert err.value.field == str(path) == err.value.path
    assert text in err.value.message
    assert err.value.located() == str(err.value)


def test_nan_and_infinity_tokens_are_refused_naming_the_field(tmp_path, minimal_scenario_dict) -> None:
    path = tmp_path / "nan.json"
    text = json.dumps(minimal_scenario_dict)
    path.write_text(text.replace('"standoff": 0.3', '"standoff": NaN'))
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    assert (err.value.field, err.value.path) == ("standoff", str(path))
    assert "NaN" in err.value.message
    path.write_text(text.replace('"start": [-3.0', '"start": [-Infinity'))
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    assert err.value.field == "start[0]" and "-Infinity" in err.value.message


def test_deep_nesting_and_huge_files_are_refused_naming_the_file(tmp_path, minimal_scenario_dict) -> None:
    path = tmp_path / "deep.json"
    path.write_text(json.dumps(minimal_scenario_dict).replace('"format"', '"name": ' + "[" * 1000 + "]" * 1000 + ', "format"'))
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    assert err.value.field == str(path) and "nested too deeply" in err.value.message
    path.write_text(json.dumps(minimal_scenario_dict).replace('"format"', '"name": ' + "[" * 100 + "]" * 100 + ', "format"'))
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    assert err.value.field == "name"
    path.write_bytes(b" " * 8_000_001)
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    assert err.value.field == str(path) and "larger than 8 MB" in err.value.message


def test_ids_as_scene_names() -> None:
    assert id_slug("crate_1") == "crate_1"
    assert id_slug("a.b") == id_slug("a_b") == id_slug("a b") == "a_b"
    assert id_slug("Kr\u00e4te") == "Kr_te"
    assert id_slug("") == "_"


def test_printable_non_ascii_ids_load(minimal_scenario_dict) -> None:
    minimal_scenario_dict["pois"][0]["id"] = "Etikett \u00e4"
    minimal_scenario_dict["obstacles"][0]["id"] = "\u6807\u7b7e"
    scn = scenario_from_dict(minimal_scenario_dict)
    assert scn.poi_ids == ("Etikett \u00e4",)


@pytest.mark.parametrize("name", ["nope", "../scenarios/default", "default.json", "/etc/passwd", "",
                                  "default\x00", "\ud800"])
def test_a_bundled_scenario_is_found_by_its_name_only(name: str) -> None:
    """A name from a client is looked up in the bundled list, never joined to a path."""
    with pytest.raises(ScenarioError) as err:
        load_bundled_scenario(name)
    assert err.value.field == "name" and "bundled: default" in err.value.message
    assert len(str(err.value).splitlines()) == 1 and str(err.value).isascii()


def test_missing_file_and_folder(tmp_path: Path) -> None:
    for path in (tmp_path / "nope.json", tmp_path):
        with pytest.raises(ScenarioError) as err:
            load_scenario(path)
        assert err.value.field == str(path)
        assert "cannot read" in err.value.message


def test_field_error_from_a_file_names_both(tmp_path: Path, minimal_scenario_dict) -> None:
    minimal_scenario_dict["standoff"] = -1
    path = tmp_path / "s.json"
    path.write_text(json.dumps(minimal_scenario_dict))
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    assert (err.value.field, err.value.path) == ("standoff", str(path))
    assert err.value.located() == f"{path}: standoff: must be positive, got -1.0"


# --------------------------------------------------------------- property: lossless


finite = st.floats(-3.0, 3.0, allow_nan=False).map(lambda v: round(v, 6))


@st.composite
def star_polygon(draw: st.DrawFn) -> list[list[float]]:
    """A simple polygon: vertices at increasing angles around a centre (star-shaped)."""
    cx, cy = draw(finite), draw(finite)
    n = draw(st.integers(3, 8))
    step = 2 * math.pi / n
    jitter = draw(st.lists(st.floats(0.0, 0.8), min_size=n, max_size=n))
    angles = [step * (i + j) for i, j in enumerate(jitter)]
    radii = draw(st.lists(st.floats(0.1, 0.8), min_size=n, max_size=n))
    return [[round(cx + r * math.cos(a), 6), round(cy + r * math.sin(a), 6)]
            for a, r in zip(angles, radii)]


PRINTABLE_TEXT = st.text(st.characters(categories=("L", "M", "N", "P", "S")) | st.just(" "), max_size=12)
"""Names a scenario may carry: printable text (letters, marks, digits, punctuation, symbols)."""


@st.composite
def scenario_dicts(draw: st.DrawFn) -> dict[str, Any]:
    """Valid scenario files naming every field, in the writer's canonical form."""
    polygons = draw(st.lists(star_polygon(), max_size=4))
    obstacles = []
    for i, polygon in enumerate(polygons):
        obs: dict[str, Any] = {"id": f"o{i}", "polygon": polygon}
        if draw(st.booleans()):
            obs["height"] = draw(st.floats(0.1, 2.5))
        obstacles.append(obs)
    shapes = [shapely.Polygon(o["polygon"]) for o in obstacles]
    pois = []
    for i in range(draw(st.integers(1, 3))):
        p = [draw(finite), draw(finite), draw(st.floats(0.0, 2.5))]
        assume(not any(s.contains(shapely.Point(p[:2])) for s in shapes))
        pois.append({"id": f"p{i}", "position": p, "tag_id": draw(st.integers(0, 586)),
                     "tag_size": draw(st.floats(0.01, 1.0))})
    state = st.tuples(finite, finite, st.floats(0.0, 2.5), st.floats(-10.0, 10.0)).map(list)
    camera_form = draw(st.sampled_from(["angles", "intrinsics", "both"]))
    width, height = draw(st.integers(16, 2000)), draw(st.integers(16, 2000))
    camera: dict[str, Any] = {}
    if camera_form != "intrinsics":
        camera["half_fov_h"] = draw(st.floats(0.01, 1.56))
        camera["half_fov_v"] = draw(st.floats(0.01, 1.56))
    camera["resolution"] = [width, height]
    if camera_form != "angles":
        camera["intrinsics"] = [draw(st.floats(1.0, 3000.0)), draw(st.floats(1.0, 3000.0)),
                                draw(st.floats(0.5, width - 0.5)),
                                draw(st.floats(0.5, height - 0.5))]
        if camera_form == "intrinsics":
            # The half-angles they give must be legal too: at least MIN_HALF_FOV_RAD.
            fx, fy, cx, cy = camera["intrinsics"]
            assume(min(cx, width - cx) / fx >= math.tan(MIN_HALF_FOV_RAD))
            assume(min(cy, height - cy) / fy >= math.tan(MIN_HALF_FOV_RAD))
    d: dict[str, Any] = {
        "format": "visplan-scenario", "version": 1, "name": draw(PRINTABLE_TEXT),
        "workspace": {"min": [-3.0, -3.0, 0.0], "max": [3.0, 3.0, 2.5]},
        "camera": camera,
        "input_bounds": [draw(st.floats(0.01, 5.0)) for _ in range(4)],
        "standoff": draw(st.floats(0.01, 1.0)),
        "vehicle_radius": draw(st.floats(0.0, 0.5)),
        "obstacles": obstacles, "pois": pois,
        "start": draw(state), "goal": draw(state),
    }
    if draw(st.booleans()):
        ids = [p["id"] for p in pois]
        d["mission"] = [{"goal": draw(state), "pois": draw(st.lists(st.sampled_from(ids),
                                                                      min_size=1, unique=True))}
                        for _ in range(draw(st.integers(1, 3)))]
    params = scenario_to_dict(scenario_from_dict(d))["planner"]
    params["dt"] = draw(st.floats(0.001, 0.1))
    params["gain"] = draw(st.floats(0.01, 10.0))
    d["planner"] = params
    return d


@given(scenario_dicts())
def test_round_trips_are_lossless(d: dict[str, Any]) -> None:
    scn = scenario_from_dict(d)
    assert scenario_to_dict(scn) == d
    assert scenario_from_dict(scenario_to_dict(scn)) == scn
    assert parse_scenario_text(dumps_scenario(scn), "text") == scn
    assert json.loads(dumps_scenario(scn)) == d


# ------------------------------------------------------------------ bundled assets

NAMES = ("default", "fig6_fov45", "fig11_one_obstacle", "fig12_altitude")


def test_the_bundled_scenarios_are_all_there() -> None:
    assert {p.stem for p in bundled_scenario_paths()} >= set(NAMES)


def test_installed_assets_match_the_source_tree() -> None:
    """``visplan_assets`` (the installed copy of assets/) serves the same scenarios."""
    assert set(bundled_scenarios()) == {p.stem for p in bundled_scenario_paths()}
    for path in bundled_scenario_paths():
        assert load_bundled_scenario(path.stem) == load_scenario(path)
    with pytest.raises(ScenarioError, match="no bundled scenario 'nope'"):
        load_bundled_scenario("nope")


@pytest.mark.parametrize("path", bundled_scenario_paths(), ids=lambda p: p.stem)
def test_bundled_file_is_in_canonical_form(path: Path) -> None:
    scn = load_scenario(path)
    assert scn.name == path.stem
    assert json.loads(path.read_text()) == scenario_to_dict(scn)


def _checkpoints(scn: Scenario) -> list[tuple[str, tuple[float, ...], tuple[str, ...]]]:
    segments = scn.segments()
    points = [("start", scn.start, segments[0].pois)]
    points += [(f"goal {k}", s.goal, s.pois) for k, s in enumerate(segments)]
    return points


@pytest.mark.parametrize("path", bundled_scenario_paths(), ids=lambda p: p.stem)
def test_bundled_start_and_goal_are_comfortably_admissible(path: Path) -> None:
    scn = load_scenario(path)
    for name, y, pois in _checkpoints(scn):
        assert check_states(scn, [y], [pois]).ok, name
        comfort = comfort_margins(scn, y, pois)
        assert comfort["yaw_deg"] >= 8.0, (name, comfort)
        assert comfort["height_m"] >= 0.1, (name, comfort)
        assert comfort["occluded_m"] >= 0.15, (name, comfort)
        assert comfort["poi_m"] >= 0.5, (name, comfort)
        assert comfort["obstacle_m"] >= 0.15, (name, comfort)


def _straight_crosses_occluded(scn: Scenario) -> float:
    hidden = occluded_region(scn, scn.poi_ids[0])
    return shapely.LineString([scn.start[:2], scn.goal[:2]]).intersection(hidden).length


def test_default_scene() -> None:
    scn = load_scenario(SCENARIO_DIR / "default.json")
    assert len(scn.pois) == 1 and len(scn.obstacles) >= 3
    shapes = [shapely.Polygon(o.polygon) for o in scn.obstacles]
    boxes = [s for s in shapes if math.isclose(s.area, s.minimum_rotated_rectangle.area)]
    non_convex = [s for s in shapes if s.area < s.convex_hull.area - 1e-9]
    assert len(boxes) >= 2 and len(non_convex) >= 1
    assert _straight_crosses_occluded(scn) > 0.5  # start and goal on two sides of a shadow


def _naive_run(scn: Scenario, per_axis: bool) -> np.ndarray:
    """The attraction field ``w = k (y_g - y)`` alone, bounded either by clipping each axis
    or by scaling the whole vector, integrated until it arrives."""
    y, goal = np.array(scn.start), np.array(scn.goal)
    bounds, dt = np.array(scn.input_bounds), scn.planner.dt
    states = [y]
    for _ in range(int(scn.planner.t_max / dt)):
        error = goal - y
        error[3] = wrap_angle(error[3])
        v = scn.planner.gain * error
        w = np.clip(v, -bounds, bounds) if per_axis else v / max(1.0, np.max(np.abs(v) / bounds))
        y = y + w * dt
        y[3] = wrap_angle(y[3])
        states.append(y)
        if np.linalg.norm(error[:3]) < 1e-3 and abs(error[3]) < 1e-3:
            break
    return np.array(states)


@pytest.mark.parametrize("per_axis", [False, True], ids=["scaled", "clipped"])
def test_fig6_naive_field_loses_the_poi(per_axis: bool) -> None:
    scn = load_scenario(SCENARIO_DIR / "fig6_fov45.json")
    assert scn.obstacles == ()
    assert scn.camera.half_fov_h == pytest.approx(math.pi / 4, abs=1e-12)
    states = _naive_run(scn, per_axis)
    assert np.allclose(states[-1][:3], scn.goal[:3], atol=0.01)
    result = check_states(scn, states, [scn.poi_ids] * len(states))
    assert result.maxima["fov_h"] > 0.2


def test_fig11_one_obstacle_between_path_and_poi() -> None:
    scn = load_scenario(SCENARIO_DIR / "fig11_one_obstacle.json")
    assert len(scn.obstacles) == 1 and len(scn.pois) == 1
    assert scn.input_bounds == (0.5, 0.5, 0.2, 0.3)
    assert scn.camera.half_fov_h == pytest.approx(math.pi / 4, abs=1e-12)
    assert scn.start[2] == scn.goal[2] == scn.pois[0].position[2]  # the paper's 2-D setting
    hull = shapely.MultiPoint([scn.start[:2], scn.goal[:2], scn.pois[0].position[:2]]).convex_hull
    assert hull.contains(shapely.Polygon(scn.obstacles[0].polygon))
    assert _straight_crosses_occluded(scn) > 0.5


def test_fig12_changes_altitude() -> None:
    scn = load_scenario(SCENARIO_DIR / "fig12_altitude.json")
    assert scn.input_bounds[2] == 0.2
    assert abs(scn.goal[2] - scn.start[2]) >= 1.0
    assert _straight_crosses_occluded(scn) > 0.5
    # The short way past the obstacle's shadow runs between the obstacle and the PoI, within
    # 1.2 m of it, where the vertical band is narrower than the climb: the height law acts.
    poi = shapely.Point(scn.pois[0].position[:2])
    assert shapely.Polygon(scn.obstacles[0].polygon).distance(poi) <= 1.2
    assert 2 * math.tan(scn.camera.half_fov_v) * 1.2 < abs(scn.goal[2] - scn.start[2])
