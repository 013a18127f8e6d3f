"""Real WOMD scenes, stored in ScenarioNet's format, written as 123D logs by py123d's own WOMD parser.

A test that compares redlight's ScenarioNet adapter with its 123D adapter on the same scene means something
only if the 123D side is what py123d itself makes of that scene, not our reading of it. So this helper does
not convert ScenarioNet's dict to py123d's objects itself. It does the one step py123d cannot: it rebuilds the
scene as the real Waymo protobuf message (``scenario_pb2.Scenario``, the bundled protos, no tensorflow needed).
Then py123d's ``WODMotionLogParser`` and ``WODMapParser`` run on that message unchanged (timestamps,
ego, boxes, traffic lights, aux data, and lanes with their boundaries found by ray casting, road lines, road
edges, stop zones made from stop signs, crosswalks, speed bumps, carparks), and the result goes through
py123d's ``ArrowMapWriter`` and ``ArrowLogWriter``, driven the way ``py123d.script.run_conversion`` drives them
and configured as ``config/conversion/dataset/wod-motion.yaml`` configures them (ego dynamics inferred).

How the scenario reaches py123d's parsers (they read it only from a TFRecord, with tensorflow):

- the log parser gets the scenario from the module function ``wod_motion_parser._get_scenario_from_tfrecord``,
  and nothing else reads the TFRecord. We replace only that function, while ``iter_modalities_sync`` runs, with
  one that returns our message. So all of py123d's extraction code still runs;
- the map parser reads its features in the method ``WODMapParser._load_map_features``. A subclass overrides
  that one method to return the message's ``map_features``.

How ScenarioNet's fields go back into the protobuf (ScenarioNet's WOMD converter is the inverse; see
``scenarionet/converter/waymo/utils.py``):

- tracks keep ScenarioNet's order, which is WOMD's order, so ``sdc_track_index`` is the position of
  ``metadata.sdc_id`` (checked against ``metadata.sdc_track_index`` where the pickle has it). Every state is
  copied, the invalid ones too (WOMD's -1 placeholders survive in ScenarioNet).
- light states: WOMD lists, at each step, only the lanes whose signal it saw (``lane_states``). ScenarioNet's
  two layouts record a missing step differently. The string layout puts ``None`` there. The older integer
  layout fills all three per-step arrays with zeros, so ``lane == 0`` and the stop point is (0, 0, 0). A
  missing step is therefore written as *no entry*, not as ``LANE_STATE_UNKNOWN``. An explicit
  ``LANE_STATE_UNKNOWN`` (or code 0 on a real lane) is a state WOMD reported, and is written as an entry with
  state 0. That way the logs hold the same observations as WOMD: py123d turns an entry into an UNKNOWN
  detection and turns an absent one into nothing.
- map features: ScenarioNet's type names go back to the enums (``LANE_SURFACE_STREET`` -> ``TYPE_SURFACE_STREET``,
  ``ROAD_LINE_X`` -> ``TYPE_X``, ``ROAD_EDGE_X`` -> ``TYPE_ROAD_EDGE_X``), and so do the boundary segments and
  neighbours (their values are stored as strings). Older pickles name crosswalks ``CROSS_WALK`` and store
  crosswalk and speed-bump outlines under ``polyline`` rather than ``polygon``; both spellings are read.
  ScenarioNet's derived fields (``width``, ``speed_limit_kmh``) are not WOMD fields and are dropped.
- the ego's size: py123d asserts that every valid SDC state has exactly the size of its
  ``WOD_MOTION_EGO_STATE_SE3_METADATA`` (the Chrysler Pacifica). The protobuf's float fields round
  ScenarioNet's float32 (or float32-valued float64) sizes to that same float32. So the shared scenes use
  py123d's metadata itself. A scene whose constant ego size differs gets a copy of it with the scene's size,
  keeping py123d's ``center_to_imu_se3`` (1.461 m, so the rear axle is the centre minus 1.461 m along the
  heading) and ``rear_axle_to_imu_se3``.

What a log is: ``root/logs/<split>/<scenario id>/`` holding ``sync.arrow``, the modality files and the per-log
``map.arrow`` (py123d's ``ArrowMapWriter`` puts a per-log map in the log folder, and nothing goes under
``root/maps``). The split is py123d's name for the pickle's source shard (``training`` -> ``wod-motion_train``,
``training_20s`` -> ``wod-motion-20s_train``). The log's name is ``metadata["scenario_id"]``, which equals
``str(scenario["id"])`` in every shared pickle. The dataset is ``wod-motion``. As in py123d's own WOMD logs, the
``LogMetadata`` is the parser's own (no map metadata). The map is found as the log folder's ``map.arrow``.

Cost: 7 to 18 s a scene on one core (about 90 s for the 7 shared scenes). Nearly all of it is py123d's
lane-boundary ray casting (``wod_boundary_utils.fill_lane_boundaries``); building the protobuf takes about 0.1 s.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from unittest import mock

import numpy as np

from redlight.data.scenarionet import WOMD_INT_CODES, decode_state, load_scenario

DATASET = "wod-motion"
DEFAULT_SPLIT = "wod-motion_train"
OBJECT_TYPES = {"UNSET": 0, "VEHICLE": 1, "PEDESTRIAN": 2, "CYCLIST": 3, "OTHER": 4}
"""ScenarioNet's agent type -> WOMD ``Track.ObjectType`` (what ScenarioNet's ``WaymoAgentType`` maps from)."""
LANE_TYPES = {"LANE_UNKNOWN": 0, "LANE_FREEWAY": 1, "LANE_SURFACE_STREET": 2, "LANE_BIKE_LANE": 3}
"""ScenarioNet's lane type -> WOMD ``LaneCenter.LaneType``."""
CROSSWALK_TYPES = ("CROSSWALK", "CROSS_WALK")


def _protos():
    """(scenario_pb2, map_pb2): py123d's bundled Waymo protos, imported in dependency order (as py123d's
    ``_lazy_import_tf_and_scenario_pb2`` does, minus tensorflow, which only reading a TFRecord needs)."""
    for name in ("vector_pb2", "map_pb2", "keypoint_pb2", "label_pb2", "dataset_pb2", "camera_tokens_pb2",
                 "compressed_lidar_pb2", "scenario_pb2"):
        importlib.import_module(f"py123d.parser.wod.waymo_open_dataset.protos.{name}")
    from py123d.parser.wod.waymo_open_dataset.protos import map_pb2, scenario_pb2

    return scenario_pb2, map_pb2


def scenario_id(scenario: dict) -> str:
    """The WOMD scenario id: the py123d log name."""
    meta = scenario["metadata"]
    return str(meta.get("scenario_id", scenario["id"]))


def split_of(scenario: dict) -> str:
    """py123d's split for the pickle's source shard (``training_20s.tfrecord-...`` -> ``wod-motion-20s_train``);
    ``DEFAULT_SPLIT`` when the pickle does not say."""
    from py123d.parser.wod.utils.wod_constants import WOD_MOTION_SPLIT_TO_GCS_FOLDER

    folder = str(scenario["metadata"].get("source_file", "")).split(".tfrecord")[0]
    by_folder = {gcs: split for split, gcs in WOD_MOTION_SPLIT_TO_GCS_FOLDER.items()}
    return by_folder.get(folder, DEFAULT_SPLIT)


def _set_points(points, xyz) -> None:
    """Append (N, 2) or (N, 3) points to a repeated ``MapPoint`` field (z 0 where ScenarioNet has none)."""
    arr = np.asarray(xyz, dtype=np.float64)
    arr = arr.reshape(1, -1) if arr.ndim == 1 else arr
    for p in arr:
        points.add(x=float(p[0]), y=float(p[1]), z=float(p[2]) if len(p) > 2 else 0.0)


def _road_line_type(name: str, map_pb2) -> int:
    """ScenarioNet's road-line name (``ROAD_LINE_BROKEN_SINGLE_WHITE``, or ``UNKNOWN``) -> ``RoadLineType``."""
    if name in ("UNKNOWN", "ROAD_LINE_UNKNOWN"):
        return map_pb2.RoadLine.TYPE_UNKNOWN
    return map_pb2.RoadLine.RoadLineType.Value("TYPE_" + name.removeprefix("ROAD_LINE_"))


def _fill_boundary(segment, b: dict, map_pb2) -> None:
    segment.lane_start_index = int(b["lane_start_index"])
    segment.lane_end_index = int(b["lane_end_index"])
    segment.boundary_feature_id = int(b["boundary_feature_id"])
    segment.boundary_type = _road_line_type(str(b["boundary_type"]), map_pb2)


def _fill_neighbor(neighbor, n: dict, map_pb2) -> None:
    neighbor.feature_id = int(n["feature_id"])
    neighbor.self_start_index = int(n["self_start_index"])
    neighbor.self_end_index = int(n["self_end_index"])
    neighbor.neighbor_start_index = int(n["neighbor_start_index"])
    neighbor.neighbor_end_index = int(n["neighbor_end_index"])
    for b in n.get("boundaries", []):
        _fill_boundary(neighbor.boundaries.add(), b, map_pb2)


def _fill_map_feature(feature, kind: str, f: dict, map_pb2) -> None:
    """One ScenarioNet map feature into a ``MapFeature`` (its ``id`` already set)."""
    if kind.startswith("LANE_"):
        lane = feature.lane
        lane.type = LANE_TYPES[kind]
        lane.speed_limit_mph = float(f.get("speed_limit_mph", 0.0))
        lane.interpolating = bool(f.get("interpolating", False))
        _set_points(lane.polyline, f["polyline"])
        lane.entry_lanes.extend(int(x) for x in f.get("entry_lanes", []))
        lane.exit_lanes.extend(int(x) for x in f.get("exit_lanes", []))
        for b in f.get("left_boundaries", []):
            _fill_boundary(lane.left_boundaries.add(), b, map_pb2)
        for b in f.get("right_boundaries", []):
            _fill_boundary(lane.right_boundaries.add(), b, map_pb2)
        for n in f.get("left_neighbor", []):
            _fill_neighbor(lane.left_neighbors.add(), n, map_pb2)
        for n in f.get("right_neighbor", []):
            _fill_neighbor(lane.right_neighbors.add(), n, map_pb2)
    elif kind.startswith("ROAD_LINE_") or kind == "UNKNOWN":
        # ScenarioNet names an unknown road line and an unknown road edge both "UNKNOWN"; a line is the reading
        # that leaves py123d's lane boundaries alone (its ray casting hits road edges and lanes, not lines).
        feature.road_line.type = _road_line_type(kind, map_pb2)
        _set_points(feature.road_line.polyline, f["polyline"])
    elif kind.startswith("ROAD_EDGE_"):
        feature.road_edge.type = map_pb2.RoadEdge.RoadEdgeType.Value("TYPE_" + kind)
        _set_points(feature.road_edge.polyline, f["polyline"])
    elif kind == "STOP_SIGN":
        feature.stop_sign.lane.extend(int(x) for x in f.get("lane", []))
        x, y, z = (float(v) for v in np.asarray(f["position"], dtype=np.float64).reshape(-1)[:3])
        feature.stop_sign.position.x, feature.stop_sign.position.y, feature.stop_sign.position.z = x, y, z
    elif kind in CROSSWALK_TYPES:
        _set_points(feature.crosswalk.polygon, f["polygon"] if "polygon" in f else f["polyline"])
    elif kind == "SPEED_BUMP":
        _set_points(feature.speed_bump.polygon, f["polygon"] if "polygon" in f else f["polyline"])
    elif kind == "DRIVEWAY":
        _set_points(feature.driveway.polygon, f["polygon"] if "polygon" in f else f["polyline"])
    else:
        raise ValueError(f"map feature type {kind!r} has no WOMD counterpart")


def _lane_state_steps(key: str, entry: dict, steps: int) -> Iterator[tuple[int, int, int, np.ndarray]]:
    """(step, lane id, WOMD state code, stop point (3,)) for each step at which WOMD reported this signal, in
    either ScenarioNet layout (see the module docstring for how an unreported step is recognised)."""
    state = entry.get("state", {})
    states = state.get("object_state")
    if states is None:
        return
    states = np.asarray(states, dtype=object).reshape(-1)
    lane = entry.get("lane", state.get("lane"))
    stop = entry.get("stop_point", state.get("stop_point"))
    lane_arr = None if lane is None else np.asarray(lane).reshape(-1)
    stop_arr = np.zeros((1, 3)) if stop is None else np.asarray(stop, dtype=np.float64).reshape(-1, 3)
    per_step = lane_arr is not None and len(lane_arr) > 1  # the integer layout: lane and stop point per step
    for t in range(min(steps, len(states))):
        value = states[t]
        stop_t = stop_arr[t] if len(stop_arr) > 1 else stop_arr[0]
        if per_step:
            if int(lane_arr[t]) == 0 and not stop_t.any():  # the layout's zero template: unreported
                continue
            lane_t = int(lane_arr[t])
        else:
            if value is None or (isinstance(value, str) and value == "None"):  # unreported
                continue
            lane_t = int(lane_arr[0]) if lane_arr is not None else int(key)
        name = decode_state(value)
        if name not in WOMD_INT_CODES:
            raise ValueError(f"dynamic map state {key}: {name!r} at step {t} is not a WOMD lane state")
        yield t, lane_t, WOMD_INT_CODES.index(name), stop_t


def scenario_message(scenario: dict):
    """The WOMD ``scenario_pb2.Scenario`` that ScenarioNet's converter would have made ``scenario`` from."""
    scenario_pb2, map_pb2 = _protos()
    meta = scenario["metadata"]
    msg = scenario_pb2.Scenario()
    msg.scenario_id = scenario_id(scenario)
    ts = np.asarray(meta["ts"], dtype=np.float64).reshape(-1)
    msg.timestamps_seconds.extend(float(t) for t in ts)
    steps = len(ts)
    # WOMD's 9 s scenes are at step 10; the older pickles (all 20 s scenes) do not say, and the 20 s scene that
    # does says 0. The value only labels py123d's aux phase (history / current / future).
    msg.current_time_index = int(meta.get("current_time_index", 0))

    track_ids = list(scenario["tracks"])
    sdc_index = track_ids.index(meta["sdc_id"])
    if "sdc_track_index" in meta and int(meta["sdc_track_index"]) != sdc_index:
        raise ValueError(f"{msg.scenario_id}: sdc_id {meta['sdc_id']} is track {sdc_index}, metadata says "
                         f"{meta['sdc_track_index']}")
    msg.sdc_track_index = sdc_index
    for tid in track_ids:
        record = scenario["tracks"][tid]
        st = record["state"]
        track = msg.tracks.add()
        track.id = int(tid)
        track.object_type = OBJECT_TYPES.get(str(record["type"]), 0)
        pos = np.asarray(st["position"], dtype=np.float64).reshape(len(st["position"]), -1)
        size = [np.asarray(st[k], dtype=np.float64).reshape(-1) for k in ("length", "width", "height")]
        heading = np.asarray(st["heading"], dtype=np.float64).reshape(-1)
        vel = np.asarray(st["velocity"], dtype=np.float64).reshape(-1, 2)
        valid = np.asarray(st["valid"], dtype=bool).reshape(-1)
        for t in range(steps):
            track.states.add(center_x=pos[t, 0], center_y=pos[t, 1], center_z=pos[t, 2] if pos.shape[1] > 2 else 0.0,
                             length=size[0][t], width=size[1][t], height=size[2][t], heading=heading[t],
                             velocity_x=vel[t, 0], velocity_y=vel[t, 1], valid=bool(valid[t]))
    msg.objects_of_interest.extend(int(i) for i in meta.get("objects_of_interest", []))
    for item in meta.get("tracks_to_predict", {}).values():
        msg.tracks_to_predict.add(track_index=int(item["track_index"]), difficulty=int(item["difficulty"]))

    per_step = [msg.dynamic_map_states.add() for _ in range(steps)]
    for key, entry in scenario["dynamic_map_states"].items():
        for t, lane, code, stop in _lane_state_steps(str(key), entry, steps):
            per_step[t].lane_states.add(lane=lane, state=code, stop_point=map_pb2.MapPoint(
                x=float(stop[0]), y=float(stop[1]), z=float(stop[2])))

    for fid, f in scenario["map_features"].items():
        feature = msg.map_features.add()
        feature.id = int(fid)
        _fill_map_feature(feature, str(f["type"]), f, map_pb2)
    return msg


def _ego_metadata(msg):
    """py123d's ``WOD_MOTION_EGO_STATE_SE3_METADATA``, or a copy of it with the scene's ego size where that
    differs (py123d's ``_extract_all_ego_states`` asserts the size; the extrinsics stay py123d's)."""
    from py123d.datatypes import EgoStateSE3Metadata
    from py123d.parser.wod.wod_motion_parser import WOD_MOTION_EGO_STATE_SE3_METADATA as base

    sizes = {(s.length, s.width, s.height) for s in msg.tracks[msg.sdc_track_index].states if s.valid}
    if sizes <= {(base.length, base.width, base.height)}:
        return base
    if len(sizes) > 1:
        raise ValueError(f"{msg.scenario_id}: the ego's size changes over the scene ({sorted(sizes)[:3]} ...); "
                         "py123d's WOMD parser needs one size")
    length, width, height = sizes.pop()
    return EgoStateSE3Metadata(vehicle_name=base.vehicle_name, width=width, length=length, height=height,
                               wheel_base=base.wheel_base, center_to_imu_se3=base.center_to_imu_se3,
                               rear_axle_to_imu_se3=base.rear_axle_to_imu_se3)


def _in_memory_map_parser(msg, split: str, add_dummy_lane_groups: bool):
    """py123d's ``WODMapParser`` for the scene, its features read from ``msg`` instead of a TFRecord; built
    with the arguments ``WODMotionParser.get_map_parsers`` gives it."""
    from py123d.parser.wod.wod_map_parser import WODMapParser

    class InMemoryWODMapParser(WODMapParser):
        def _load_map_features(self) -> list:
            return list(msg.map_features)

    return InMemoryWODMapParser(dataset=DATASET, split=split, log_name=msg.scenario_id,
                                source_tf_record_path=Path(f"<in memory: {msg.scenario_id}>"),
                                scenario_id=msg.scenario_id, add_dummy_lane_groups=add_dummy_lane_groups)


@contextmanager
def _scenario_source(msg):
    """While open, py123d's WOMD log parser reads ``msg`` where it would read its TFRecord (and uses the ego
    metadata ``_ego_metadata`` picks)."""
    from py123d.parser.wod import wod_motion_parser

    def from_memory(tf_record_path: Path, wanted: str):
        assert wanted == msg.scenario_id, (wanted, msg.scenario_id)
        return msg

    with mock.patch.object(wod_motion_parser, "_get_scenario_from_tfrecord", from_memory), \
         mock.patch.object(wod_motion_parser, "WOD_MOTION_EGO_STATE_SE3_METADATA", _ego_metadata(msg)):
        yield


def _writers(root: Path):
    """py123d's map and log writers, configured as ``config/conversion/dataset/wod-motion.yaml`` (with forced
    conversion, so that rewriting a root replaces its logs)."""
    from py123d.api.map.arrow.arrow_map_writer import ArrowMapWriter
    from py123d.api.scene.arrow.arrow_log_writer import ArrowLogWriter
    from py123d.api.scene.arrow.utils.log_writer_config import LogWriterConfig

    logs = root / "logs"
    config = LogWriterConfig(force_log_conversion=True, force_map_conversion=True, infer_ego_dynamics=True,
                             infer_box_dynamics=False)
    return (ArrowMapWriter(force_map_conversion=True, maps_root=root / "maps", logs_root=logs),
            ArrowLogWriter(config, logs_root=logs, sensors_root=root / "sensors"))


def write_scenario(scenario: dict, root: Path, add_dummy_lane_groups: bool = False) -> Path:
    """Write one ScenarioNet WOMD scenario as the 123D log ``root/logs/<split>/<scenario id>`` (with its per-log
    map), through py123d's parsers and writers in ``run_conversion``'s order (maps, then logs). Errors raise
    (``run_conversion`` would only log them). Returns the log folder."""
    from py123d.parser.wod.wod_motion_parser import WODMotionLogParser

    msg = scenario_message(scenario)
    split = split_of(scenario)
    map_writer, log_writer = _writers(Path(root))

    map_parser = _in_memory_map_parser(msg, split, add_dummy_lane_groups)
    if map_writer.reset(map_parser.get_map_metadata()):
        for map_object in map_parser.iter_map_objects():
            map_writer.write_map_object(map_object)
    map_writer.close()

    log_parser = WODMotionLogParser(split=split, source_tf_record_path=Path(f"<in memory: {msg.scenario_id}>"),
                                    scenario_id=msg.scenario_id)
    log_metadata = log_parser.get_log_metadata()
    if log_writer.reset(log_metadata):
        with _scenario_source(msg):
            for modalities_sync in log_parser.iter_modalities_sync():
                log_writer.write_sync(modalities_sync)
    log_writer.close()
    return Path(root) / "logs" / log_metadata.split / log_metadata.log_name


def write_womd_as_123d(pickles: Iterable[Path], root: Path) -> Path:
    """Write each ScenarioNet WOMD pickle as a 123D log under ``root`` (``root/logs/<split>/<scenario id>/``,
    each with its per-log ``map.arrow``) and return the directory to pass as ``--src`` to ``redlight data
    convert-123d`` (``root/logs``: its subfolders hold ``sync.arrow``)."""
    root = Path(root)
    for path in pickles:
        write_scenario(load_scenario(path), root)
    return root / "logs"


def expected_stop_zones(scenario: dict, lane_ids: Iterable[str]) -> int:
    """How many stop zones py123d should make of the scene's stop signs, given the lanes its map kept: one per
    sign that controls at least one of them (``_create_stop_zone_from_stop_sign`` drops the others)."""
    kept = {str(i) for i in lane_ids}
    return sum(f["type"] == "STOP_SIGN" and any(str(lane) in kept for lane in f.get("lane", []))
               for f in scenario["map_features"].values())


def lit_lanes(scenario: dict) -> set[str]:
    """The lanes with at least one reported light state (the lanes py123d's detections name)."""
    steps = len(scenario["metadata"]["ts"])
    return {str(lane) for key, entry in scenario["dynamic_map_states"].items()
            for _, lane, _, _ in _lane_state_steps(str(key), entry, steps)}


def rear_axle_xy(scenario: dict) -> tuple[np.ndarray, np.ndarray]:
    """(valid (T,) bool, (T, 2) rear axle) of the ScenarioNet ego: its centre minus py123d's 1.461 m
    centre-to-rear-axle offset along the heading (computed here independently of py123d)."""
    st = scenario["tracks"][scenario["metadata"]["sdc_id"]]["state"]
    pos = np.asarray(st["position"], dtype=np.float64)[:, :2]
    heading = np.asarray(st["heading"], dtype=np.float64).reshape(-1)
    valid = np.asarray(st["valid"], dtype=bool).reshape(-1)
    offset = 1.461 * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    return valid, pos - offset


def lane_feature_count(scenario: dict) -> int:
    return sum(str(f["type"]).startswith("LANE_") for f in scenario["map_features"].values())


def pickles_in(folder: Path) -> list[Path]:
    return sorted(Path(folder).glob("*.pkl"))
