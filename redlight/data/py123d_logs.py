"""Real camera logs: py123d's unified 123D log format (nuPlan, nuScenes, Waymo, Argoverse 2, PandaSet, KITTI-360,
CARLA) converted into the project's on-disk format, with the front camera.

py123d is an optional extra (``pip install -e '.[123d]'``); this module imports it only when a log is read.
(Named ``py123d_logs`` rather than ``py123d`` so that it never reads as the library itself.)

Per log (a folder under ``--src`` holding ``sync.arrow``; its map is the log's ``map.arrow`` or the dataset's
map under ``maps/``, as py123d finds it):

- The ego track: py123d's rear-axle poses (the contract's point) at the log's own timestamps, conditioned by
  ``redlight.data.ego_track`` (to the exact 0.1 s grid, its glitch repair and its smoother) like every real
  log; the frame's history (velocities from the positions), future and route then come from
  ``redlight.data.log_frames`` (the ScenarioNet adapter's definitions, so the route takes the exit the log
  takes at a fork and runs the full 95 m).
- The camera (``--camera``, py123d's name, ``pcam_f0`` by default): for each frame the 5 images 0.4 s apart
  ending at t0, each the camera frame nearest its time within ``CAMERA_TOLERANCE_S``; a frame missing one is
  skipped and counted. Images are resized to ``--image-size`` (bilinear), untouched at their native size; the
  camera's intrinsics (native and scaled) and extrinsics go into the manifest.
- ``tl_state``: the detections nearest t0 (within ``LIGHT_TOLERANCE_S``). A detection on a lane of the ego's
  route (the lane it drives and those it will enter) is ego-relevant; one on another lane counts only as a
  light seen (``tl_any_raw``). A light is perceived while its stop point lies in the contract's perception
  window along the route (``targets.PerceptionWindow``: 3 m behind to 110 m ahead); the stop point
  is the front edge of the stop zone controlling its lane, else the lane's entry. ``STATUS_TABLE`` maps the
  statuses: YELLOW is red (as CAUTION is for ScenarioNet), OFF is a light seen with no colour; UNKNOWN and any
  other status are no colour too, and are counted by name.
- Stop lines: each stop zone's front edge (the edge across its controlled lane furthest along it), and a line
  across the lane at the stop point of each light whose lane no zone controls (``light_lines``), perceived
  from 10 m behind to 60 m ahead (the window), through ``targets.perception_targets`` (the corridor,
  angle and cap rules of the world and ScenarioNet).
- A log without a map converts with its route from the driven path, no light relevance and no stop lines:
  its frames carry ``rules_known`` False (their light and stop-line targets are unknown, and the aux losses
  skip them), counted in the summary.
"""

from __future__ import annotations

import io
import math
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from redlight.data import ego_reference
from redlight.data.codecs import FrameCodec
from redlight.data.conversion import (
    LogJob,
    LogOutput,
    convert_logs,
    part_columns,
    remove_parts,
    timing_summary,
)
from redlight.data.ego_track import TrackConditioning, TrackReport, condition_track, repair_timestamps, resample
from redlight.data.lane_graph import Lanes, StopLines, stop_line_at
from redlight.data.log_frames import LightDetection, ego_frame, frame_steps, perceive, split_logs
from redlight.data.schema import IMAGE_FRAMES, TL_GREEN, TL_NONE, TL_RED, make_sample
from redlight.data.shards import write_manifest
from redlight.data.storage import Location
from redlight.data.targets import PerceptionWindow, TargetConfig, perception_targets
from redlight.errors import ConfigError, InputNotFoundError, RedlightError
from redlight.kinematics import DT

IMAGE_STRIDE_S = 0.4
"""The contract's camera spacing: 5 frames 0.4 s apart, the newest at t0."""
CAMERA_TOLERANCE_S = 0.05
"""A camera frame stands for a wanted time if it is the nearest one and within this (half a 10 Hz period;
nuScenes' 12 Hz cameras are always within 42 ms of some frame)."""
LIGHT_TOLERANCE_S = 0.1
"""The detections used at t0 are those nearest it, if within this."""
WINDOW = PerceptionWindow()
"""What perception sees: the world's and the ScenarioNet adapter's window (``targets.PerceptionWindow``)."""
LINE_ZONE_TYPES = ("TRAFFIC_LIGHT", "STOP_SIGN", "YIELD_SIGN", "UNKNOWN")
"""Stop-zone types whose line is a stop line (py123d's ``StopZoneType``); a pedestrian crossing's or a turn
stop's zone is neither a stop line nor a light's stop point."""
TRANSVERSE_DEG = 30.0
"""A stop zone's stop line runs at least this far off its lane's direction (deg): a line skewed up to 60 deg
from perpendicular still counts (the world skews up to 50), a strip's sides along the lane do not."""
STATUS_TABLE: dict[str, int] = {"GREEN": TL_GREEN, "YELLOW": TL_RED, "RED": TL_RED, "OFF": TL_NONE,
                                "UNKNOWN": TL_NONE}
"""py123d ``TrafficLightStatus`` name -> contract state. OFF: a dark light (seen, no colour)."""
KNOWN_STATUSES = {"GREEN", "YELLOW", "RED", "OFF"}
DEFAULT_CAMERA = "pcam_f0"
DEFAULT_IMAGE_SIZE = (64, 128)


class Log123dError(RedlightError, ValueError):
    """An unreadable or unusable 123D log; the message names the file, the log or the camera."""


def require_py123d():
    """The py123d package, or a ConfigError saying how to install the extra."""
    try:
        import py123d
    except ImportError as err:
        raise ConfigError("reading or writing 123D logs needs py123d: pip install -e '.[123d]' (the optional "
                          f"extra; see the README, 'Real camera logs') ({err})") from err
    return py123d


def check_arrow_files(log_dir: Path) -> None:
    """Open every ``*.arrow`` file of a log (footer only), so that a corrupt one is named before py123d reads it.

    Raises:
        Log123dError: naming the first file that is not a readable Arrow IPC file.
    """
    import pyarrow as pa

    for path in sorted(log_dir.glob("*.arrow")):
        try:
            with pa.memory_map(str(path), "r") as source:
                pa.ipc.open_file(source)
        except (pa.ArrowInvalid, OSError) as err:
            raise Log123dError(f"{path}: not a readable Arrow IPC file ({err})") from err


def entry_edge(ring: np.ndarray, heading: float | None) -> np.ndarray:
    """The stop line of a stop-zone outline ``ring`` (N, 2; closed or not): py123d's zones (and nuPlan's stop
    polygons) cover the start of the lane they control, so the line is where that lane enters the zone: of the
    edges running at least ``TRANSVERSE_DEG`` off the lane's ``heading`` (rad), the one whose midpoint lies
    least far along it. Without a lane heading: the longest edge. Returns (2, 2).

    Raises:
        ValueError: an outline without two distinct points (the caller names the zone).
    """
    ring = np.asarray(ring, dtype=np.float64)
    if len(ring) and np.linalg.norm(ring[0] - ring[-1]) > 1e-9:
        ring = np.concatenate([ring, ring[:1]])
    edges = [(ring[i], ring[i + 1]) for i in range(len(ring) - 1) if np.linalg.norm(ring[i + 1] - ring[i]) > 1e-6]
    if not edges:
        raise ValueError("a stop zone with a degenerate outline")
    if heading is None:
        a, b = max(edges, key=lambda e: float(np.linalg.norm(e[1] - e[0])))
        return np.stack([a, b])
    tangent = np.array([math.cos(heading), math.sin(heading)])
    limit = math.cos(math.radians(TRANSVERSE_DEG))
    across = [e for e in edges if abs(float(np.dot((e[1] - e[0]) / np.linalg.norm(e[1] - e[0]), tangent))) <= limit]
    a, b = min(across or edges, key=lambda e: float(np.dot((e[0] + e[1]) / 2.0, tangent)))
    return np.stack([a, b])


@dataclass
class LogContent:
    """What the converter reads from one 123D log.

    Attributes:
        name: the log's name; dataset: py123d's dataset name.
        ts_us: (T,) ego timestamps (µs); pos (T, 2) m (the rear axle), heading (T,) rad (world frame).
        rear_axle_behind_centre_m: the log's vehicle parameter (py123d's ``rear_axle_to_center_longitudinal``).
        lanes: the map's lanes (None without a map); stop_lines: the map's stop lines (each stop zone's entry
            edge, world m) and the log's (its lights' lines where no zone is, ``light_lines``).
        stop_points: lane id -> its stop point (2,) world m (its zone's front-edge midpoint, else its entry).
        light_ts_us: (K,) detection timestamps; lights: per timestamp, (lane id, status name) pairs.
        camera_ts_us: (N,) the camera's frame timestamps (µs), or None for a camera-less conversion.
    """

    name: str
    dataset: str
    ts_us: np.ndarray
    pos: np.ndarray
    heading: np.ndarray
    lanes: Lanes | None
    stop_lines: StopLines
    stop_points: dict[str, np.ndarray]
    light_ts_us: np.ndarray
    lights: list[list[tuple[str, str]]]
    rear_axle_behind_centre_m: float | None = None
    camera_ts_us: np.ndarray | None = None
    camera: dict = field(default_factory=dict)
    scene: object = None
    camera_id: object = None
    has_lights: bool = True
    log_dir: Path | None = None
    stages: dict = field(default_factory=dict)

    @property
    def unknown_rules(self) -> str | None:
        """Why the log's light and stop-line targets are unknown (None: they are known): no map, no light
        detections (py123d's nuScenes, AV2, PandaSet, KITTI-360 parsers write none) or no stop zones."""
        if self.lanes is None:
            return "no map"
        if not self.has_lights:
            return "no light detections"
        if not len(self.stop_lines):
            return "no stop zones"
        return None


def _camera_id(scene, name: str, log_dir: Path):
    from py123d.datatypes.sensors.base_camera import CameraID

    present = sorted(c.name.lower() for c in scene.available_camera_ids)
    try:
        camera_id = CameraID[name.upper()]
    except KeyError:
        camera_id = None
    if camera_id is None or camera_id not in scene.available_camera_ids:
        raise Log123dError(f"{log_dir}: no camera {name!r} in this log; cameras present: "
                           f"{', '.join(present) if present else 'none'} (pass one with --camera, or --no-images)")
    return camera_id


def camera_record(metadata, name: str, log_dir: Path) -> dict:
    """The manifest's record of a pinhole camera: size, intrinsics [fx, fy, cx, cy] (px) and the camera-to-IMU
    pose [x, y, z, qw, qx, qy, qz] (m; OpenCV camera axes)."""
    intrinsics = getattr(metadata, "intrinsics", None)
    if intrinsics is None:
        raise Log123dError(f"{log_dir}: camera {name!r} has no pinhole intrinsics ({type(metadata).__name__}); "
                           "redlight needs a pinhole camera")
    pose = metadata.camera_to_imu_se3
    return {"name": name, "width": int(metadata.width), "height": int(metadata.height),
            "intrinsics": [float(intrinsics.fx), float(intrinsics.fy), float(intrinsics.cx), float(intrinsics.cy)],
            "camera_to_imu": [float(v) for v in np.asarray(pose.array, dtype=np.float64).reshape(-1)]}


def _map_content(map_api, log_dir: Path) -> tuple[Lanes | None, StopLines, dict[str, np.ndarray], set[str]]:
    """The map's lanes, its stop lines (each stop zone's entry edge), each lane's stop point, and the lanes a
    stop zone controls; the lane and line indexes built."""
    from py123d.datatypes.map_objects.map_layer_types import MapLayer

    if map_api is None:
        return None, StopLines([]), {}, set()
    polylines, exits = {}, {}
    for lane in map_api.get_all_map_objects_in_layer(MapLayer.LANE):
        polylines[str(lane.object_id)] = np.asarray(lane.centerline.array, dtype=np.float64)[:, :2]
        exits[str(lane.object_id)] = [str(s) for s in lane.successor_ids]
    lanes = Lanes(polylines, exits)
    stop_lines, stop_points, light_points = [], {}, {}
    for zone in map_api.get_all_map_objects_in_layer(MapLayer.STOP_ZONE):
        kind = zone.stop_zone_type.name
        if kind not in LINE_ZONE_TYPES:
            continue
        ring = np.asarray(zone.outline.array, dtype=np.float64)[:, :2]
        controlled = [str(i) for i in zone.lane_ids if str(i) in lanes.polylines]
        if controlled:
            heading = lanes.heading_at(controlled[0], ring.mean(axis=0))
        else:  # a zone that names no lane: the heading of the lane nearest it, if one is near
            near = lanes.locate(ring.mean(axis=0), 0.0, any_heading=True)
            heading = lanes.heading_at(near[0], ring.mean(axis=0)) if near else None
        try:
            edge = entry_edge(ring, heading)
        except ValueError as err:
            raise Log123dError(f"{log_dir}: stop zone {zone.object_id}: {err}") from err
        stop_lines.append(edge)
        for lane_id in controlled:  # a light's stop point: its traffic-light zone first
            (light_points if kind == "TRAFFIC_LIGHT" else stop_points).setdefault(lane_id, edge.mean(axis=0))
    zoned = set(stop_points) | set(light_points)
    stop_points.update(light_points)
    for lane_id, poly in lanes.polylines.items():
        stop_points.setdefault(lane_id, poly[0])
    lanes.build_index()
    return lanes, StopLines(stop_lines).build(), stop_points, zoned


def light_lines(lanes: Lanes, lit: set[str], zoned: set[str]) -> list[np.ndarray]:
    """Stop lines for the lights whose lane no stop zone controls (py123d's WOMD maps draw zones for stop signs
    only): a line across the lane at its entry, the light's stop point, as the ScenarioNet adapter draws a
    light's line through its stop point (``lane_graph.stop_line_at``). World (2, 2) m each, by lane id."""
    return [stop_line_at(lanes.polylines[lane_id][0], lanes.heading_at(lane_id, lanes.polylines[lane_id][0]))
            for lane_id in sorted(lit - zoned) if lane_id in lanes.polylines]


MAP_CACHE_SIZE = 4
"""Maps kept per process: a city's lanes, zones and their indexes are built once for all its logs (a worker
converting logs of several cities keeps the last few)."""
_MAPS: dict[tuple, tuple] = {}


def _cached_map_content(map_api, scene, maps_root, log_dir: Path):
    """``_map_content``, once per map and process for a dataset's map (a city that thousands of logs share), keyed
    by its maps root, dataset and location; a per-log map is read with its log, as nothing else shares it."""
    meta = scene.log_metadata.map_metadata
    if map_api is None or meta is None or meta.map_is_per_log:
        return _map_content(map_api, log_dir)
    key = (str(maps_root), str(meta.dataset), str(meta.location), str(getattr(meta, "version", "")))
    if key not in _MAPS:
        while len(_MAPS) >= MAP_CACHE_SIZE:
            _MAPS.pop(next(iter(_MAPS)))
        _MAPS[key] = _map_content(map_api, log_dir)
    return _MAPS[key]


def read_log(log_dir: str | Path, maps_root: str | Path | None, camera: str | None = DEFAULT_CAMERA) -> LogContent:
    """Read one 123D log (its ego track, map, detections and camera index). ``camera`` None: camera-less.

    Raises:
        Log123dError: a corrupt Arrow file (named), a log without ego states, a missing camera (naming the ones
            present) or a camera without intrinsics.
    """
    require_py123d()
    from py123d.api.scene.arrow.arrow_scene_api import ArrowSceneAPI

    began = time.perf_counter()
    log_dir = Path(log_dir)
    check_arrow_files(log_dir)
    scene = ArrowSceneAPI(log_dir=log_dir, maps_root=Path(maps_root) if maps_root else None)
    stamps = scene.get_all_iteration_timestamps()
    if len(stamps) < 2:
        raise Log123dError(f"{log_dir}: fewer than 2 synchronised frames")
    egos = list(scene.get_modality_between_timestamps(stamps[0], stamps[-1], "ego_state_se3", inclusive="both"))
    if not egos:
        raise Log123dError(f"{log_dir}: no ego states (ego_state_se3.arrow)")
    ts_us = np.array([e.timestamp.time_us for e in egos], dtype=np.int64)
    pose = np.array([[e.rear_axle_se2.x, e.rear_axle_se2.y, e.rear_axle_se2.yaw] for e in egos], dtype=np.float64)
    map_api = scene.get_map_api()
    if map_api is None and scene.log_metadata.map_metadata is not None:
        meta = scene.log_metadata.map_metadata
        raise Log123dError(f"{log_dir}: the log names a map (dataset {meta.dataset!r}, location {meta.location!r}, "
                           f"per log: {meta.map_is_per_log}) that py123d finds neither in the log folder nor under "
                           f"the maps root {maps_root}; pass --maps DIR (a 123D maps/ folder)")
    started = time.perf_counter()
    lanes, stop_lines, stop_points, zoned = _cached_map_content(map_api, scene, maps_root, log_dir)
    map_seconds = time.perf_counter() - started
    detections = list(scene.get_modality_between_timestamps(stamps[0], stamps[-1], "traffic_light_detections",
                                                            inclusive="both"))
    light_ts = np.array([d.timestamp.time_us for d in detections], dtype=np.int64)
    lights = [[(str(d.lane_id), d.status.name) for d in frame] for frame in detections]
    own = light_lines(lanes, {lane for frame in lights for lane, _ in frame}, zoned) if lanes is not None else []
    offset = float(egos[0].metadata.rear_axle_to_center_longitudinal)
    content = LogContent(log_dir.name, str(scene.dataset), ts_us, pose[:, :2], pose[:, 2], lanes,
                         StopLines(own, base=stop_lines), stop_points, light_ts, lights,
                         rear_axle_behind_centre_m=offset, scene=scene, log_dir=log_dir,
                         stages={"map": map_seconds, "read": time.perf_counter() - began - map_seconds},
                         has_lights="traffic_light_detections" in scene.get_all_modality_metadatas())
    if camera is not None:
        content.camera_id = _camera_id(scene, camera, log_dir)
        content.camera = camera_record(scene.get_camera_metadatas()[content.camera_id], camera, log_dir)
        content.camera_ts_us = np.array([t.time_us for t in scene.get_all_camera_timestamps(content.camera_id)],
                                        dtype=np.int64)
    return content


def nearest_frames(frame_ts_us: np.ndarray, wanted_us: np.ndarray, tolerance_s: float) -> np.ndarray:
    """For each wanted time (µs), the index of the nearest frame in the sorted ``frame_ts_us`` (µs) if it lies
    within ``tolerance_s``, else -1."""
    frame_ts_us, wanted_us = np.asarray(frame_ts_us, dtype=np.int64), np.asarray(wanted_us, dtype=np.int64)
    if not len(frame_ts_us):
        return np.full(len(wanted_us), -1)
    right = np.clip(np.searchsorted(frame_ts_us, wanted_us), 0, len(frame_ts_us) - 1)
    left = np.clip(right - 1, 0, len(frame_ts_us) - 1)
    pick = np.where(np.abs(frame_ts_us[left] - wanted_us) <= np.abs(frame_ts_us[right] - wanted_us), left, right)
    ok = np.abs(frame_ts_us[pick] - wanted_us) <= int(round(tolerance_s * 1e6))
    return np.where(ok, pick, -1)


STORED_SIGNATURES = {"jpeg": b"\xff\xd8\xff", "png": b"\x89PNG\r\n\x1a\n"}
"""How a stored camera frame's bytes begin, per codec."""


class StoredFrames:
    """A log's camera frames as py123d stored them (its ``jpeg_binary`` or ``png_binary`` camera codecs), so a
    frame already in the dataset's codec at the wanted size is copied, not decoded and encoded again (a
    second JPEG encoding would lose quality a second time). None for a frame stored otherwise (a file path,
    an MP4 frame index) or in another format."""

    def __init__(self, content: LogContent, codec: FrameCodec, image_size: tuple[int, int]):
        from py123d.api.scene.arrow.modalities.sync_utils import get_modality_table
        from py123d.datatypes import ModalityType, get_modality_key

        self.content, self.signature = content, STORED_SIGNATURES.get(codec.name)
        self.format, self.size = codec.name.upper(), (int(image_size[1]), int(image_size[0]))
        self.key = get_modality_key(ModalityType.CAMERA, content.camera_id)
        self.table = get_modality_table(content.log_dir, self.key) if self.signature else None
        column = f"{self.key}.timestamp_us"
        self.stamps = (None if self.table is None or column not in self.table.column_names
                       else self.table[column].to_numpy())

    def at(self, stamp_us: int) -> bytes | None:
        if self.stamps is None or f"{self.key}.data" not in self.table.column_names:
            return None
        row = int(np.searchsorted(self.stamps, stamp_us))
        if row >= len(self.stamps) or int(self.stamps[row]) != stamp_us:
            return None
        data = self.table[f"{self.key}.data"][row].as_py()
        if not isinstance(data, bytes) or not data.startswith(self.signature):
            return None
        if self.format == "JPEG" and not data.rstrip(b"\x00").endswith(b"\xff\xd9"):
            return None  # truncated: decode it the usual way, which names the frame if it fails
        from PIL import Image

        try:
            with Image.open(io.BytesIO(data)) as image:
                header = (image.format, image.mode, image.size)
        except Exception:  # noqa: BLE001 (unreadable stored bytes: decode the usual way)
            return None
        return data if header == (self.format, "RGB", self.size) else None


def resize_image(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) uint8 -> (3, h, w) uint8 at ``size`` = (h, w): bilinear, and untouched at the native size."""
    if image.shape[:2] != tuple(size):
        from PIL import Image

        image = np.asarray(Image.fromarray(image).resize((size[1], size[0]), Image.BILINEAR))
    return np.ascontiguousarray(image.transpose(2, 0, 1))


@dataclass
class LogResult:
    """One log's samples and what converting it found (counts by reason)."""

    samples: list
    track: TrackReport
    unknown_statuses: Counter
    frames: int = 0
    missing_camera: int = 0
    passed_through: int = 0
    rules_unknown: int = 0
    detections_off_map: int = 0
    stages: dict = field(default_factory=dict)


def _detections(content: LogContent, time_us: int, result: LogResult) -> list[LightDetection]:
    """The light detections nearest ``time_us`` (within ``LIGHT_TOLERANCE_S``), each at its lane's stop point;
    a detection on a lane the map lacks and an unknown status are counted in ``result``."""
    if content.lanes is None or not len(content.light_ts_us):
        return []
    k = int(np.abs(content.light_ts_us - time_us).argmin())
    if abs(int(content.light_ts_us[k]) - time_us) > LIGHT_TOLERANCE_S * 1e6:
        return []
    out = []
    for lane_id, status in content.lights[k]:
        stop = content.stop_points.get(lane_id)
        if stop is None:  # a detection on a lane the map lacks (another map version?): counted
            result.detections_off_map += 1
            continue
        if status not in KNOWN_STATUSES:
            result.unknown_statuses[status] += 1
        out.append(LightDetection(lane_id, stop, STATUS_TABLE.get(status, TL_NONE), amber=status == "YELLOW",
                                  resolved=status in KNOWN_STATUSES))
    return out


PHASE_TOLERANCE_S = 0.005
"""A camera whose frames fall within this of the ego's 0.1 s grid keeps the grid; one further off moves it."""


def on_camera_phase(content: LogContent, with_camera: bool):
    """The ego track to condition, on a 0.1 s grid in phase with the camera: a 10 Hz camera 45 ms off the ego's
    first stamp would leave every wanted time at the edge of ``CAMERA_TOLERANCE_S``. The camera's phase is the
    circular mean offset of its frames from the ego's grid. Returns (grid origin µs,
    timestamps µs, positions, headings, whether the track was resampled here); the log's own
    samples unchanged when the camera is in phase, or absent."""
    ts_us = content.ts_us
    unchanged = (int(ts_us[0]), ts_us, content.pos, content.heading, False)
    if not with_camera or not len(content.camera_ts_us):
        return unchanged
    period = int(round(DT * 1e6))
    angle = 2.0 * np.pi * ((content.camera_ts_us.astype(np.int64) - int(ts_us[0])) % period) / period
    # The circular mean: an offset near half a period must not average out across the wrap, and jitter or one
    # late frame hardly moves it.
    phase = int(round(math.atan2(float(np.sin(angle).mean()), float(np.cos(angle).mean())) * period / (2 * np.pi)))
    if abs(phase) <= PHASE_TOLERANCE_S * 1e6:
        return unchanged
    phase %= period
    keep, _ = repair_timestamps(ts_us)
    ts_us, xy, yaw = ts_us[keep], content.pos[keep], np.unwrap(content.heading[keep])
    origin = int(ts_us[0]) + phase
    grid = origin + period * np.arange(int((int(ts_us[-1]) - origin) // period) + 1)
    if len(grid) < 2:
        return unchanged
    valid = np.ones(len(ts_us), dtype=bool)
    t, g = ts_us.astype(np.float64), grid.astype(np.float64)
    return origin, grid, resample(t, xy, valid, g)[0], resample(t, yaw, valid, g)[0], True


def convert_log(content: LogContent, frame_stride: int = 10, image_size: tuple[int, int] | None = DEFAULT_IMAGE_SIZE,
                targets: TargetConfig = TargetConfig(),
                conditioning: TrackConditioning = TrackConditioning(), codec: FrameCodec | None = None) -> LogResult:
    """Contract samples of one log, every ``frame_stride`` steps of the 0.1 s grid (``image_size`` None:
    camera-less). With ``codec`` (the dataset's), a frame the log stores in that codec at ``image_size`` is
    handed on encoded (the sample's ``images_encoded``: five bytes objects) instead of decoded."""
    began = time.perf_counter()
    with_camera = image_size is not None and content.camera_ts_us is not None
    origin_us, ts_us, xy, yaw, phased = on_camera_phase(content, with_camera)
    ts = (ts_us - origin_us) / 1e6
    pos, heading, valid, report = condition_track(ts, xy, yaw, np.ones(len(ts), dtype=bool), conditioning)
    report.resampled = report.resampled or phased
    sequence_id = f"{content.dataset}-{content.name}"
    result = LogResult([], report, Counter())
    result.stages = {"track": time.perf_counter() - began, "camera": 0.0}
    images = with_camera
    cache: dict[int, np.ndarray | bytes] = {}
    native = with_camera and (content.camera.get("height"), content.camera.get("width")) == tuple(image_size)
    stored = StoredFrames(content, codec, image_size) if native and codec is not None else None
    passed_frames: set[int] = set()
    for t0 in frame_steps(valid, frame_stride):
        result.frames += 1
        time_us = origin_us + int(round(t0 * DT * 1e6))
        fields, passed = {}, None
        if images:
            wanted = time_us - np.arange(IMAGE_FRAMES - 1, -1, -1) * int(round(IMAGE_STRIDE_S * 1e6))
            picks = nearest_frames(content.camera_ts_us, wanted, CAMERA_TOLERANCE_S)
            if (picks < 0).any():
                result.missing_camera += 1
                continue
            for old in [k for k in cache if k < int(picks[0])]:  # frames no later t0 needs
                del cache[old]
            camera_began = time.perf_counter()
            for i in picks:
                if int(i) not in cache:
                    cache[int(i)] = _camera_frame(content, int(content.camera_ts_us[i]), image_size, stored)
            frames = [cache[int(i)] for i in picks]
            if all(isinstance(f, bytes) for f in frames):
                passed = frames
                passed_frames.update(int(i) for i in picks)
            else:
                fields["images"] = np.stack([_decoded(f, image_size) for f in frames])
            result.stages["camera"] += time.perf_counter() - camera_began
        frame = ego_frame(pos, heading, valid, t0, content.lanes, path_length=WINDOW.light_ahead_m + 20.0)
        observations, lines = perceive(frame, _detections(content, time_us, result), content.stop_lines, WINDOW,
                                       targets.corridor_half_width)
        if content.unknown_rules is not None:
            fields["rules_known"] = False
            result.rules_unknown += 1
        sample = make_sample(
            f"{sequence_id}-t{t0:04d}", sequence_id, ego_history=frame.ego_history, future_delta=frame.future_delta,
            future_mask=frame.future_mask, route=frame.route, goal=frame.goal,
            **perception_targets(observations, lines, targets), **fields)
        if images and "images" not in fields:
            sample["images_encoded"] = passed
        result.samples.append(sample)
    result.passed_through = len(passed_frames)  # distinct camera frames, as the manifest's camera_frames
    result.stages["frames"] = time.perf_counter() - began - sum(result.stages.values())
    return result


def _camera_frame(content: LogContent, stamp: int, image_size, stored: StoredFrames | None) -> np.ndarray | bytes:
    """One camera frame: its stored bytes where they can be handed on, else (3, h, w) uint8 at ``image_size``."""
    data = stored.at(stamp) if stored is not None else None
    if data is not None:
        return data
    from py123d.datatypes import Timestamp

    cam = content.scene.get_camera_at_timestamp(Timestamp.from_us(stamp), content.camera_id, criteria="exact")
    if cam is None or cam.image is None:
        raise Log123dError(f"{content.name}: camera {content.camera.get('name')!r} has no image at {stamp} us")
    return resize_image(np.asarray(cam.image, dtype=np.uint8), image_size)


def _decoded(frame: np.ndarray | bytes, image_size) -> np.ndarray:
    """A frame as pixels: stored bytes are decoded (a sample whose five frames are not all stored bytes)."""
    if isinstance(frame, bytes):
        from redlight.data.codecs import decode_frame

        return decode_frame(frame, *image_size)
    return frame


def find_logs(src: Path, maps: Path | None = None) -> tuple[list[Path], Path | None]:
    """The log folders under ``src`` (those holding ``sync.arrow``, sorted) and the maps root: ``maps``, else
    ``src/maps`` when ``src`` is a 123D data root with ``logs/`` and ``maps/`` (py123d finds a per-log map in the
    log folder either way)."""
    if not src.is_dir():
        raise InputNotFoundError(f"--src {src}: no such directory")
    if maps is not None and not Path(maps).is_dir():
        raise InputNotFoundError(f"--maps {maps}: no such directory")
    logs = sorted(p.parent for p in src.rglob("sync.arrow"))
    if not logs:
        raise InputNotFoundError(f"--src {src}: no 123D logs (folders with sync.arrow)")
    return logs, Path(maps) if maps is not None else (src / "maps" if (src / "maps").is_dir() else None)


def convert_one_log(job: LogJob, options: dict) -> LogOutput:
    """The engine's task for one 123D log (``conversion.convert_logs``): read it, convert it, and say what it
    found. ``options``: camera, image_size, frame_stride, targets, conditioning, codec, maps_root.

    Raises:
        Log123dError: naming the log, for any log that cannot be read or converted.
    """
    log_dir, camera = Path(job.source), options["camera"]
    try:
        content = read_log(log_dir, options["maps_root"], camera)
        result = convert_log(content, options["frame_stride"], options["image_size"] if camera else None,
                             options["targets"], options["conditioning"], options["codec"])
    except Log123dError:
        raise
    except Exception as err:  # noqa: BLE001 (py123d's own errors on a bad log: name the log)
        raise Log123dError(f"{log_dir}: {type(err).__name__}: {err}") from err
    summary = {"name": content.name, "dataset": content.dataset, "camera": content.camera or None,
               "unknown_rules": content.unknown_rules, "unknown_statuses": dict(result.unknown_statuses),
               "offset": content.rear_axle_behind_centre_m, "track": result.track.to_record(),
               "counts": {"frames": result.frames, "missing_camera": result.missing_camera,
                          "rules_unknown": result.rules_unknown, "detections_off_map": result.detections_off_map,
                          "passed_through": result.passed_through}}
    return LogOutput(result.samples, summary, {**content.stages, **result.stages})


def convert_directory(src: str | Path, out: str | Path, camera: str | None = DEFAULT_CAMERA,
                      image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE, frame_stride: int = 10,
                      val_fraction: float = 0.2, test_fraction: float = 0.2, seed: int = 0,
                      targets: TargetConfig = TargetConfig(),
                      conditioning: TrackConditioning = TrackConditioning(), maps: str | Path | None = None,
                      codec: FrameCodec | None = None, workers: int = 1, ray: str | None = None,
                      progress: bool = True) -> dict:
    """Convert every 123D log under ``src`` into a dataset at ``out`` (a folder or a URI; ``camera`` None:
    camera-less), its frames stored with ``codec`` (JPEG q95 by default), through the conversion engine
    (``redlight.data.conversion``: one log a task, in ``workers`` local processes or as Ray tasks with ``ray``;
    resumable). Logs go to splits by the ScenarioNet adapter's seeded rule over the sorted logs. Returns the
    summary: counts, frames skipped for a missing camera frame, the camera coverage, unknown light statuses by
    name, the logs whose rules are unknown (by reason) and their frames, the ego-track quality, the trigger
    rates and the per-log timings.

    Raises:
        Log123dError: naming the first log that cannot be read or converted (after converting the others; all
            are named in the failures file).
    """
    from redlight.data.quality import batch_from_columns, noisy_trigger_warnings, track_quality, trigger_rates

    src, out, codec = Path(src), Location.of(out), codec or FrameCodec("jpeg")
    if image_size is not None and (len(image_size) != 2 or min(image_size) < 1):
        raise ConfigError(f"--image-size {image_size}: expected two positive integers H W")
    logs, maps_root = find_logs(src, None if maps is None else Path(maps))
    require_py123d()
    from py123d.api.scene.arrow.arrow_scene_api import ArrowSceneAPI  # noqa: F401 (imported once, before workers fork)

    split_of = {i: split for split, indices in split_logs(len(logs), seed, val_fraction, test_fraction).items()
                for i in indices}
    jobs = [LogJob(log.relative_to(src).as_posix(), str(log.resolve()), split_of[i]) for i, log in enumerate(logs)]
    options = {"camera": camera, "image_size": tuple(image_size) if image_size is not None else None,
               "frame_stride": frame_stride, "targets": targets, "conditioning": conditioning, "codec": codec,
               "maps_root": None if maps_root is None else str(Path(maps_root).resolve())}
    splits, done = convert_logs(jobs, convert_one_log, options, out, codec, workers, ray, progress, Log123dError)
    records = [d.summary for d in done]
    counts: Counter = Counter()
    unknown: Counter = Counter()
    rules_unknown: dict[str, list[str]] = {}
    for record in records:
        counts.update(record["counts"])
        unknown.update(record["unknown_statuses"])
        if record["unknown_rules"] is not None:
            rules_unknown.setdefault(record["unknown_rules"], []).append(record["name"])
    kept = [d.summary["name"] for d in done if d.samples]
    written = sum(d.samples for d in done)
    if not written:
        raise Log123dError(f"{src}: no log gives a frame ({counts['frames']} candidate frames, "
                           f"{counts['missing_camera']} without all {IMAGE_FRAMES} camera frames)")
    coverage = {"camera": camera, "image_size": list(image_size) if camera else None,
                "tolerance_s": CAMERA_TOLERANCE_S, "frames": counts["frames"],
                "with_images": written if camera else 0, "skipped_missing_camera": counts["missing_camera"],
                "camera_frames_passed_through": counts["passed_through"]}
    offsets = {}
    for record in records:
        offsets.setdefault(record["dataset"], record["offset"])
    rates = trigger_rates(batch_from_columns([c for d in done if d.samples
                                              for c in [part_columns(out, d)] if c is not None]))
    write_manifest(out, splits, {"name": "redlight.py123d", "src": str(src), "frame_stride": frame_stride,
                                 "logs": kept, "seed": seed, "targets": asdict(targets),
                                 "perception_window": asdict(WINDOW),
                                 "ego_reference": ego_reference.record("rear_axle", offsets),
                                 "conditioning": asdict(conditioning), "camera_coverage": coverage,
                                 "cameras": {r["name"]: r["camera"] for r in records if r["camera"]},
                                 "image_size": coverage["image_size"]}, codec)
    remove_parts(out)
    quality = track_quality([(r["dataset"], TrackReport.from_record(r["track"])) for r in records], conditioning)
    return {"logs": len(logs), "converted": len(kept), "logs_without_frames": len(logs) - len(kept),
            "frames": {k: v["frames"] for k, v in splits.items()}, "camera_coverage": coverage,
            "unknown_light_statuses": dict(sorted(unknown.items())),
            "detections_on_lanes_not_in_the_map": counts["detections_off_map"],
            "logs_without_map": rules_unknown.get("no map", []), "logs_with_rules_unknown": rules_unknown,
            "frames_rules_unknown": counts["rules_unknown"], "out": str(out),
            "quality": quality, "trigger_rates": rates, "warnings": noisy_trigger_warnings(rates),
            "timings": timing_summary(done)}
