"""The synthetic world written as 123D logs with py123d's own writers: ego states, the front camera's frames
with the world camera's intrinsics and extrinsics, traffic-light detections per lane, and a per-log map with
lanes and stop zones. ``redlight data export-123d`` calls it, to view the world in py123d's viewer, and the
round-trip test converts its output back with ``convert-123d`` against the native samples.

How the world maps onto a 123D map (``py123d_logs`` reads it back by the same conventions real maps follow):

- the road is a chain of ego lanes cut at every stop line (ids ``EGO_LANE_ID + k``): the lane that starts at
  intersection k's stop line is the one its light controls (as nuPlan keys lights by the lane connector);
- each stop line is a ``StopZone`` controlling that lane: a strip ``STOP_ZONE_DEPTH_M`` deep at the lane's
  start, as py123d's own parsers draw them, whose entry edge is the line itself (skewed where the world skews it);
- a visible cross-street light is a detection on a cross lane through the intersection (``CROSS_LANE_ID + k``),
  starting ``CROSS_LANE_HALF_M`` to the right of the stop line's centre;
- an offset decoy line is the stop zone of a side lane beside the road (``SIDE_LANE_ID + k``);
- a dark light is a detection with status OFF; amber is YELLOW.

Ego poses are the world's (its rear axle, the IMU there), velocity and acceleration in the body frame, on the
world's exact 0.1 s steps; the camera renders every step. Perception noise is not exported: the logs carry
the world's true lights and lines, so they equal the native samples where the world's noise is off
(``color_flip_prob`` 0 and ``distance_noise_m`` 0).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from redlight.data.synthetic.render import CAMERA_HEIGHT_M, HORIZONTAL_FOV_DEG, LANE_HALF_WIDTH_M, render_frame
from redlight.data.synthetic.world import PHASE_AMBER, PHASE_GREEN, PHASE_RED, Sequence, WorldConfig, simulate_sequence
from redlight.kinematics import DT

DATASET = "redlight"
CAMERA_NAME = "front"
EGO_LANE_ID, CROSS_LANE_ID, SIDE_LANE_ID = 1000, 2000, 3000
STOP_ZONE_ID, DECOY_ZONE_ID = 5000, 6000
STOP_ZONE_DEPTH_M = 0.5
CROSS_LANE_HALF_M = 15.0
SIDE_LANE_LENGTH_M = 20.0
CAMERA_TO_VEHICLE = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
"""Columns: the camera's x (right), y (down) and z (forward) axes in the vehicle frame (x forward, y left, z
up). py123d's cameras follow OpenCV's convention."""


def camera_intrinsics(height: int, width: int) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) in pixels of the world's camera (``render._camera``): 60 deg horizontal field of view,
    square pixels, the principal point at the frame's centre."""
    f = (width / 2.0) / math.tan(math.radians(HORIZONTAL_FOV_DEG / 2.0))
    return f, f, width / 2.0, height / 2.0


def log_name(seed: int, index: int) -> str:
    return f"synth-{seed}-{index:06d}"


def _split_points(road_xy: np.ndarray, grid: np.ndarray, s_cuts: list[float]) -> list[np.ndarray]:
    """The road centreline cut at arc lengths ``s_cuts`` (ascending): one (N, 2) polyline per piece, each
    cut point a vertex of both pieces (so the pieces draw the world's piecewise-linear road exactly)."""
    pieces, start = [], 0.0
    for s_end in [*s_cuts, grid[-1]]:
        inside = (grid > start) & (grid < s_end)
        a = np.array([np.interp(start, grid, road_xy[:, 0]), np.interp(start, grid, road_xy[:, 1])])
        b = np.array([np.interp(s_end, grid, road_xy[:, 0]), np.interp(s_end, grid, road_xy[:, 1])])
        pieces.append(np.concatenate([a[None], road_xy[inside], b[None]]))
        start = s_end
    return pieces


def _offset(points: np.ndarray, by: float) -> np.ndarray:
    """A polyline shifted ``by`` metres to its left (negative: right)."""
    d = np.gradient(points, axis=0)
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    return points + by * np.stack([-d[:, 1], d[:, 0]], axis=-1)


def _xyz(points: np.ndarray):
    from py123d.geometry import Polyline3D

    return Polyline3D.from_array(np.concatenate([points, np.zeros((len(points), 1))], axis=1))


def _lane(object_id: int, centre: np.ndarray, successors: list[int], predecessors: list[int], speed: float):
    from py123d.datatypes.map_objects.map_layer_types import LaneType
    from py123d.datatypes.map_objects.map_objects import Lane

    return Lane(object_id=object_id, lane_type=LaneType.SURFACE_STREET,
                left_boundary=_xyz(_offset(centre, LANE_HALF_WIDTH_M)),
                right_boundary=_xyz(_offset(centre, -LANE_HALF_WIDTH_M)), centerline=_xyz(centre),
                predecessor_ids=predecessors, successor_ids=successors, speed_limit_mps=speed)


def _stop_zone(object_id: int, edge: np.ndarray, into: np.ndarray, lane_id: int, kind):
    """A strip at the start of the lane it controls, as py123d's parsers draw them: from the stop line ``edge``
    (2, 2) ``STOP_ZONE_DEPTH_M`` into the lane along ``into`` (a unit vector)."""
    from py123d.datatypes.map_objects.map_objects import StopZone

    ring = np.stack([edge[0], edge[1], edge[1] + into * STOP_ZONE_DEPTH_M, edge[0] + into * STOP_ZONE_DEPTH_M,
                     edge[0]])
    return StopZone(object_id=object_id, stop_zone_type=kind, outline=_xyz(ring), lane_ids=[lane_id])


def exported_intersections(seq: Sequence) -> list:
    """The intersections on the road's drawn length, in order (the k of the ids above)."""
    grid_end = (len(seq.road.kappa) - 1) * seq.road.ds
    return sorted((i for i in seq.intersections if 0.0 < i.s_line < grid_end), key=lambda i: i.s_line)


def map_objects(seq: Sequence, config: WorldConfig, id_base: int = 0) -> list:
    """The per-log map of one sequence: ego lanes, cross and side lanes, stop zones (py123d map objects), every
    id shifted by ``id_base`` (so that many sequences' roads can share one city map)."""
    from py123d.datatypes.map_objects.map_layer_types import StopZoneType

    from redlight.data.synthetic.world import stop_line_segments

    road = seq.road
    grid = np.arange(len(road.kappa)) * road.ds
    inters = exported_intersections(seq)
    pieces = _split_points(road.xy, grid, [float(inter.s_line) for inter in inters])
    n = len(pieces)
    ego = id_base + EGO_LANE_ID
    objects = [_lane(ego + k, piece, [ego + k + 1] if k + 1 < n else [], [ego + k - 1] if k else [],
                     road.speed_limit) for k, piece in enumerate(pieces)]
    for k, inter in enumerate(inters):
        controlled = ego + k + 1
        centre, heading, _ = road.at(inter.s_line)
        tangent = np.array([math.cos(heading), math.sin(heading)])
        normal = np.array([-tangent[1], tangent[0]])
        lines = stop_line_segments(seq, inter, None, config)
        objects.append(_stop_zone(id_base + STOP_ZONE_ID + k, lines[0].points, tangent, controlled,
                                  StopZoneType.TRAFFIC_LIGHT))
        if inter.cross_light:
            across = centre[None] + np.linspace(-CROSS_LANE_HALF_M, CROSS_LANE_HALF_M, 31)[:, None] * normal[None]
            objects.append(_lane(id_base + CROSS_LANE_ID + k, across, [], [], road.speed_limit))
        if inter.offset_decoy is not None:
            edge = lines[1].points
            mid = edge.mean(axis=0)
            side = mid[None] + np.linspace(0.0, SIDE_LANE_LENGTH_M, 21)[:, None] * tangent[None]
            objects.append(_lane(id_base + SIDE_LANE_ID + k, side, [], [], road.speed_limit))
            objects.append(_stop_zone(id_base + DECOY_ZONE_ID + k, edge, tangent, id_base + SIDE_LANE_ID + k,
                                      StopZoneType.STOP_SIGN))
    return objects


def light_statuses(inters: list, t: int, id_base: int = 0) -> list[tuple[int, str]]:
    """(lane id, py123d ``TrafficLightStatus`` name) at step t of the ``exported_intersections``: each one's
    light on the lane it controls (OFF when dark, YELLOW at amber) and each visible cross-street light on its
    cross lane."""
    status = {PHASE_GREEN: "GREEN", PHASE_AMBER: "YELLOW", PHASE_RED: "RED", None: "OFF"}
    out = []
    for k, inter in enumerate(inters):
        out.append((id_base + EGO_LANE_ID + k + 1, status[inter.phase(t * DT)]))
        if inter.cross_light:
            out.append((id_base + CROSS_LANE_ID + k, "GREEN" if inter.cross_state(t * DT) == 1 else "RED"))
    return out


def write_log(root: Path, name: str, split: str, ts_us: np.ndarray, xy: np.ndarray, yaw: np.ndarray,
              speed: np.ndarray, accel: np.ndarray, lights: list[list[tuple[int, str]]] | None, objects: list | None,
              frames: list[tuple[int, np.ndarray]] | None, intrinsics: tuple[float, float, float, float] | None,
              camera_name: str = "PCAM_F0", map_metadata=None) -> Path:
    """Write one 123D log ``root/logs/<split>/<name>`` with py123d's writers, and its per-log map.

    Args:
        ts_us: (T,) ego timestamps (µs, increasing); xy (T, 2) m and yaw (T,) rad: rear-axle poses; speed and
            accel (T,): body-frame longitudinal m/s and m/s².
        lights: per ego step, (lane id, ``TrafficLightStatus`` name) detections; None: a log without the light
            modality (as py123d's nuScenes logs).
        objects: py123d map objects (``map_objects``), or None for a log without a map of its own.
        frames: (timestamp µs, (H, W, 3) uint8 image) camera frames in time order, each written with the last
            ego step at or before it that no earlier frame took (a sync row holds one frame of a camera; each
            keeps its own timestamp); None: no camera.
        intrinsics: (fx, fy, cx, cy) px of the camera (None: written without, for the bad-input test).
        map_metadata: py123d ``MapMetadata`` of a map the log shares (a city's, ``write_city_map``), when
            ``objects`` is None.
    """
    from py123d.api.map.arrow.arrow_map_writer import ArrowMapWriter
    from py123d.api.scene.arrow.arrow_log_writer import ArrowLogWriter
    from py123d.api.scene.arrow.utils.log_writer_config import LogWriterConfig
    from py123d.datatypes import (
        LogMetadata,
        MapMetadata,
        Timestamp,
        TrafficLightDetection,
        TrafficLightDetections,
        TrafficLightDetectionsMetadata,
        TrafficLightStatus,
    )
    from py123d.datatypes.sensors.base_camera import Camera, CameraID
    from py123d.datatypes.sensors.pinhole_camera import PinholeCameraMetadata, PinholeDistortion, PinholeIntrinsics
    from py123d.datatypes.vehicle_state.dynamic_state import DynamicStateSE3
    from py123d.datatypes.vehicle_state.ego_state import EgoStateSE3
    from py123d.datatypes.vehicle_state.ego_state_metadata import EgoStateSE3Metadata
    from py123d.geometry import PoseSE3, Vector3D
    from py123d.parser.base_dataset_parser import ModalitiesSync

    logs = Path(root) / "logs"
    map_meta = map_metadata
    if objects is not None:
        map_meta = MapMetadata(dataset=DATASET, location=name, map_has_z=False, map_is_per_log=True, split=split,
                               log_name=name)
        map_writer = ArrowMapWriter(force_map_conversion=True, maps_root=Path(root) / "maps", logs_root=logs)
        map_writer.reset(map_meta)
        for obj in objects:
            map_writer.write_map_object(obj)
        map_writer.close()
    writer = ArrowLogWriter(LogWriterConfig(force_log_conversion=True, camera_store_option="png_binary"),
                            logs_root=logs, sensors_root=Path(root) / "sensors")
    location = map_meta.location if map_meta is not None else name  # py123d finds a shared map by location
    writer.reset(LogMetadata(dataset=DATASET, split=split, log_name=name, location=location, map_metadata=map_meta))
    identity = PoseSE3(x=0.0, y=0.0, z=0.0, qw=1.0, qx=0.0, qy=0.0, qz=0.0)
    ego_meta = EgoStateSE3Metadata(vehicle_name="redlight-synthetic", width=1.85, length=4.5, height=1.5,
                                   wheel_base=2.8, center_to_imu_se3=PoseSE3(x=1.4, y=0.0, z=0.0, qw=1.0, qx=0.0,
                                                                              qy=0.0, qz=0.0),
                                   rear_axle_to_imu_se3=identity)
    by_step: dict[int, list] = {}
    if frames:
        height, width = frames[0][1].shape[:2]
        fx, fy, cx, cy = intrinsics if intrinsics is not None else (0.0, 0.0, 0.0, 0.0)
        cam_meta = PinholeCameraMetadata(
            camera_name=CAMERA_NAME, camera_id=CameraID[camera_name],
            intrinsics=PinholeIntrinsics(fx=fx, fy=fy, cx=cx, cy=cy) if intrinsics is not None else None,
            distortion=PinholeDistortion(k1=0.0, k2=0.0, p1=0.0, p2=0.0, k3=0.0), width=width, height=height,
            camera_to_imu_se3=PoseSE3.from_R_t(CAMERA_TO_VEHICLE, np.array([0.0, 0.0, CAMERA_HEIGHT_M])),
            is_undistorted=True)
        last = -1
        for stamp, image in frames:  # one frame a sync row: the last step at or before it, if no frame took it
            step = max(int(np.searchsorted(ts_us, stamp, side="right")) - 1, last + 1, 0)
            if step >= len(ts_us):
                raise ValueError(f"{name}: more camera frames than ego steps to write them with")
            last = step
            by_step.setdefault(step, []).append(Camera(metadata=cam_meta, image=np.ascontiguousarray(image),
                                                       camera_to_global_se3=None, timestamp=Timestamp.from_us(stamp)))
    for t in range(len(ts_us)):
        stamp = Timestamp.from_us(int(ts_us[t]))
        c, s = math.cos(float(yaw[t])), math.sin(float(yaw[t]))
        rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        ego = EgoStateSE3.from_rear_axle(
            rear_axle_se3=PoseSE3.from_R_t(rotation, np.array([xy[t, 0], xy[t, 1], 0.0])),
            metadata=ego_meta, timestamp=stamp, tire_steering_angle=0.0,
            dynamic_state_se3=DynamicStateSE3(velocity=Vector3D(float(speed[t]), 0.0, 0.0),
                                              acceleration=Vector3D(float(accel[t]), 0.0, 0.0),
                                              angular_velocity=Vector3D(0.0, 0.0, 0.0)))
        modalities = [ego]
        if lights is not None:
            detections = [TrafficLightDetection(lane_id=int(lane), status=TrafficLightStatus[status])
                          for lane, status in lights[t]]
            modalities.append(TrafficLightDetections(detections=detections, timestamp=stamp,
                                                     metadata=TrafficLightDetectionsMetadata()))
        writer.write_sync(ModalitiesSync(timestamp=stamp, modalities=modalities + by_step.get(t, [])))
    writer.close()
    return logs / split / name


def export_sequence(seq: Sequence, root: Path, name: str, split: str, config: WorldConfig,
                    images: bool = True, with_map: bool = True, id_base: int = 0, map_metadata=None) -> Path:
    """Write one simulated sequence as the 123D log ``root/logs/<split>/<name>`` (with its per-log map unless
    ``with_map`` is False, or the city map ``map_metadata`` names, whose objects for this sequence carry ids
    shifted by ``id_base``): every step's pose and lights, and (``images``) its camera frame. Returns the log
    directory."""
    steps = len(seq.ego_s)
    ts_us = np.round(np.arange(steps) * DT * 1e6).astype(np.int64)
    xy, yaw, _ = seq.road.at(seq.ego_s)
    inters = exported_intersections(seq)
    frames = None
    if images:
        frames = [(int(ts_us[t]), render_frame(seq, t, config).transpose(1, 2, 0)) for t in range(steps)]
    own_map = map_objects(seq, config, id_base) if with_map and map_metadata is None else None
    return write_log(root, name, split, ts_us, xy, yaw, seq.ego_v, seq.ego_a,
                     [light_statuses(inters, t, id_base) for t in range(steps)], own_map,
                     frames, camera_intrinsics(config.image_height, config.image_width), map_metadata=map_metadata)


def write_city_map(root: Path, location: str, split: str, objects: list):
    """Write one map that many logs share (as nuPlan's cities are shared): ``root/maps/...`` by py123d's map
    writer, not per log. Returns its ``MapMetadata`` for ``export_sequence``."""
    from py123d.api.map.arrow.arrow_map_writer import ArrowMapWriter
    from py123d.datatypes import MapMetadata

    meta = MapMetadata(dataset=DATASET, location=location, map_has_z=False, map_is_per_log=False, split=split,
                       log_name=None)
    writer = ArrowMapWriter(force_map_conversion=True, maps_root=Path(root) / "maps", logs_root=Path(root) / "logs")
    writer.reset(meta)
    for obj in objects:
        writer.write_map_object(obj)
    writer.close()
    return meta


def export_world(out: str | Path, sequences: int, seed: int = 0, config: WorldConfig | None = None,
                 split: str = f"{DATASET}_test", images: bool = True) -> list[Path]:
    """Simulate sequences 0 .. ``sequences - 1`` of ``seed`` and write each as a 123D log under ``out``
    (``logs/<split>/synth-<seed>-<index>``). Returns the log directories."""
    from redlight.data.py123d_logs import require_py123d

    require_py123d()
    config = config or WorldConfig()
    return [export_sequence(simulate_sequence(seed, index, config), Path(out), log_name(seed, index), split, config,
                            images) for index in range(sequences)]
