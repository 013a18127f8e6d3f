"""Real driving logs: ScenarioNet's unified scenario format (WOMD, nuScenes, nuPlan, Argoverse 2, Lyft ...)
converted into the project's on-disk format, camera-less.

A ScenarioNet scenario is a pickled dict of numpy arrays: ``tracks[sdc_id]['state']`` (position, heading,
velocity, valid), ``dynamic_map_states[id]`` (per-step ``object_state``, a ``stop_point`` and the controlled
``lane``; both the integer-code layout of older converters and the ``LANE_STATE_*`` string layout are read),
``map_features`` (lanes with ``polyline`` and ``exit_lanes``, road lines by type, ...) and ``metadata``
(``sdc_id``, ``ts``, ``dataset``).

Per ego frame (t0 every ``frame_stride`` steps from 17, with the positions its history is measured from):

- The ego's box centre is moved to the contract's point, the rear axle (``redlight.data.ego_reference``:
  py123d's vehicle parameter for ``metadata.dataset``, or ``rear_axle_offset``), before anything is measured.
- The ego track is then conditioned (``redlight.data.ego_track``): timestamps to an exact 0.1 s grid (a step
  stamped at or before its predecessor is dropped and counted), and under ``--smooth auto`` an RTS smoother
  for a track that fails the plausibility rule. Clean tracks pass through untouched.
- ``ego_history``, ``future_delta``/``future_mask``, ``route`` and ``goal``: ``log_frames.ego_frame``, shared
  with the py123d adapter (velocities from the positions, the logged future, the lane-graph route from the
  lane the log drives, taking at a fork the exit it enters, always the full 95 m).
- ``tl_state`` and the stop-line fields: ``log_frames.perceive`` through the contract's perception window
  (``targets.PerceptionWindow``), as the py123d adapter and the world see: a light on a lane of the route,
  from 3 m behind its stop point to 110 m before it along the route, by ``TL_STATE_TABLE``; stop lines across
  the lane at each light's ``stop_point`` and at each stop sign's lanes, put through the world's target
  builder (corridor 6 m, 30 deg, capped at 40 m).
"""

from __future__ import annotations

import pickle
import time
from collections import Counter
from dataclasses import asdict, dataclass, replace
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
from redlight.data.ego_track import TrackConditioning, TrackReport, condition_track
from redlight.data.lane_graph import Lanes, StopLines, stop_line_at
from redlight.data.log_frames import LightDetection, ego_frame, frame_steps, perceive, split_logs
from redlight.data.schema import (
    TL_GREEN,
    TL_NONE,
    TL_RED,
    make_sample,
)
from redlight.data.shards import write_manifest
from redlight.data.storage import Location
from redlight.data.targets import PerceptionWindow, TargetConfig, perception_targets
from redlight.errors import InputNotFoundError, RedlightError
from redlight.kinematics import DT

# Dataset light states -> (contract state, is an arrow). An arrow governs the lane it is on, as a plain light does:
# the route says whether the ego takes that lane (py123d reads WOMD's arrows the same way).
# Three encodings occur: WOMD's integer codes, its LANE_STATE_* names, and MetaDrive's TRAFFIC_LIGHT_* type
# names (ScenarioNet's nuPlan converter, among others). Yellow is amber: red, like CAUTION.
TL_STATE_TABLE: dict[str, tuple[int, bool]] = {
    "TRAFFIC_LIGHT_GREEN": (TL_GREEN, False),
    "TRAFFIC_LIGHT_RED": (TL_RED, False),
    "TRAFFIC_LIGHT_YELLOW": (TL_RED, False),
    "TRAFFIC_LIGHT_UNKNOWN": (TL_NONE, False),
    "TRAFFIC_LIGHT_ARROW_GREEN": (TL_GREEN, True),
    "TRAFFIC_LIGHT_ARROW_RED": (TL_RED, True),
    "TRAFFIC_LIGHT_ARROW_YELLOW": (TL_RED, True),
    "TRAFFIC_LIGHT_FLASHING_RED": (TL_RED, False),
    "TRAFFIC_LIGHT_FLASHING_YELLOW": (TL_NONE, False),
    "LANE_STATE_UNKNOWN": (TL_NONE, False),
    "LANE_STATE_ARROW_STOP": (TL_RED, True),
    "LANE_STATE_ARROW_CAUTION": (TL_RED, True),
    "LANE_STATE_ARROW_GO": (TL_GREEN, True),
    "LANE_STATE_STOP": (TL_RED, False),
    "LANE_STATE_CAUTION": (TL_RED, False),
    "LANE_STATE_GO": (TL_GREEN, False),
    "LANE_STATE_FLASHING_STOP": (TL_RED, False),
    "LANE_STATE_FLASHING_CAUTION": (TL_NONE, False),  # proceed with caution: no stop required
}
WOMD_INT_CODES = ["LANE_STATE_UNKNOWN", "LANE_STATE_ARROW_STOP", "LANE_STATE_ARROW_CAUTION", "LANE_STATE_ARROW_GO",
                  "LANE_STATE_STOP", "LANE_STATE_CAUTION", "LANE_STATE_GO", "LANE_STATE_FLASHING_STOP",
                  "LANE_STATE_FLASHING_CAUTION"]
"""WOMD's TrafficSignalLaneState enum: integer code i means WOMD_INT_CODES[i]."""
DATABASE_INDEX_FILES = {"dataset_summary.pkl", "dataset_mapping.pkl"}
"""A ScenarioNet database's index files (not scenarios); skipped when walking ``--src``."""
WINDOW = PerceptionWindow()
"""What perception sees: the world's and the py123d adapter's window (``targets.PerceptionWindow``)."""


class ScenarioError(RedlightError, ValueError):
    """An unreadable, foreign or inconsistent scenario file; the message names the file."""


def load_scenario(path: str | Path) -> dict:
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            scenario = pickle.load(fh)
    except Exception as err:  # noqa: BLE001 (any unpickling failure is the same user error)
        raise ScenarioError(f"{path}: not a readable pickle ({type(err).__name__}: {err})") from err
    required = {"tracks", "metadata", "dynamic_map_states", "map_features"}
    if not isinstance(scenario, dict) or not required <= set(scenario):
        raise ScenarioError(f"{path}: not a ScenarioNet scenario (expected a dict with tracks, metadata, "
                            "dynamic_map_states and map_features)")
    sdc = scenario["metadata"].get("sdc_id")
    if sdc not in scenario["tracks"]:
        raise ScenarioError(f"{path}: metadata.sdc_id {sdc!r} is not among the tracks")
    return scenario


UNKNOWN_STATES = {"LANE_STATE_UNKNOWN", "TRAFFIC_LIGHT_UNKNOWN"}


def decode_state(value) -> str:
    """A light state in any encoding (int code, ``LANE_STATE_*`` or ``TRAFFIC_LIGHT_*``) as its string name.
    A string in no table comes back as it is (``map_light_state`` maps it to none; the summary counts it)."""
    if value is None:
        return "LANE_STATE_UNKNOWN"
    if isinstance(value, (int, np.integer)):
        return WOMD_INT_CODES[int(value)] if 0 <= int(value) < len(WOMD_INT_CODES) else f"WOMD_CODE_{int(value)}"
    text = str(value)
    if text.isdigit():
        return decode_state(int(text))
    return text


def is_known_state(name: str) -> bool:
    return name in TL_STATE_TABLE


AMBER_STATES = frozenset({"TRAFFIC_LIGHT_YELLOW", "TRAFFIC_LIGHT_ARROW_YELLOW", "LANE_STATE_ARROW_CAUTION",
                          "LANE_STATE_CAUTION"})
"""The states that map to red because they are amber (``tl_amber``); flashing amber maps to no light."""


def map_light_state(value) -> int:
    """The contract state of a light state in any encoding (TL_NONE for one in no table)."""
    return TL_STATE_TABLE.get(decode_state(value), (TL_NONE, False))[0]


def _light_entries(scenario: dict):
    """Yield (lane id, states (T,), stop points (T, 3) or (3,)) for each dynamic map state, either layout."""
    for entry in scenario["dynamic_map_states"].values():
        state = entry.get("state", {})
        states = state.get("object_state")
        if states is None:
            continue
        lane = entry.get("lane", state.get("lane"))
        stop = entry.get("stop_point", state.get("stop_point"))
        yield lane, np.asarray(states, dtype=object), None if stop is None else np.asarray(stop, dtype=np.float64)


def _at(values, t: int):
    arr = np.asarray(values)
    if arr.ndim >= 1 and arr.dtype != object and arr.ndim == 2:
        return arr[min(t, len(arr) - 1)]
    if arr.ndim == 1 and arr.dtype == object:
        return arr[min(t, len(arr) - 1)]
    if arr.ndim == 1 and len(arr) not in (2, 3):
        return arr[min(t, len(arr) - 1)]
    return arr


@dataclass
class ScenarioResult:
    """One scenario's samples and what converting it found."""

    samples: list
    track: TrackReport
    unknown_states: Counter
    skipped: str | None = None  # "no valid steps" or "too short"
    offset: float = 0.0  # metres from the rear axle forward to the box centre, as used


def convert_scenario(scenario: dict, source: str, frame_stride: int = 10, targets: TargetConfig = TargetConfig(),
                     conditioning: TrackConditioning = TrackConditioning(),
                     rear_axle_offset: float | None = None) -> list[dict]:
    """Contract samples (camera-less) of one scenario; [] if it is too short for one frame."""
    return convert_scenario_with_report(scenario, source, frame_stride, targets, conditioning,
                                        rear_axle_offset).samples


def stop_sign_lines(scenario: dict, lanes: Lanes) -> list[np.ndarray]:
    """A stop line at the entry of each lane a ``STOP_SIGN`` map feature controls (``lane_graph.stop_line_at``):
    where py123d's WOMD parser draws the sign's stop zone. World (2, 2) m each."""
    out = []
    for feature in scenario["map_features"].values():
        if str(feature.get("type", "")) != "STOP_SIGN":
            continue
        for lane in feature.get("lane", []):
            lane_id = str(int(lane)) if not isinstance(lane, str) else lane
            if lane_id in lanes.polylines:
                entry = lanes.polylines[lane_id][0]
                out.append(stop_line_at(entry, lanes.heading_at(lane_id, entry)))
    return out


def _detections(lights: list, t0: int, unknown: Counter) -> tuple[list[LightDetection], list[tuple[str, np.ndarray]]]:
    """The lights of step ``t0`` as detections at their stop points, and (lane id, stop point) of each light with
    a stop point; unknown states are counted by name in ``unknown``."""
    detections, points = [], []
    for lane, states, stop in lights:
        stop_xy = None if stop is None else np.asarray(_at(stop, t0), dtype=np.float64)[:2]
        if stop_xy is None or not np.isfinite(stop_xy).all() or lane is None:
            continue
        lane_id = str(int(_at(lane, t0))) if not isinstance(lane, str) else lane
        name = decode_state(states[min(t0, len(states) - 1)])
        if not is_known_state(name):
            unknown[name] += 1
        points.append((lane_id, stop_xy))
        detections.append(LightDetection(lane_id, stop_xy, map_light_state(name), amber=name in AMBER_STATES,
                                         resolved=name not in UNKNOWN_STATES))
    return detections, points


def convert_scenario_with_report(scenario: dict, source: str, frame_stride: int = 10,
                                 targets: TargetConfig = TargetConfig(),
                                 conditioning: TrackConditioning = TrackConditioning(),
                                 rear_axle_offset: float | None = None) -> ScenarioResult:
    """``convert_scenario`` plus the track-conditioning report and the unknown light states it met.

    The ego's box centre moves to its rear axle (``ego_reference``: ``rear_axle_offset`` metres back along the
    heading, py123d's vehicle parameter for the dataset's ego vehicle when None) before anything is measured.

    Raises:
        EgoReferenceError: a dataset whose ego vehicle is unknown, without ``rear_axle_offset``.
    """
    meta = scenario["metadata"]
    track = scenario["tracks"][meta["sdc_id"]]["state"]
    heading = np.asarray(track["heading"], dtype=np.float64).reshape(-1)
    dataset = str(meta.get("dataset", "scenarionet"))
    offset = ego_reference.rear_axle_offset(dataset, rear_axle_offset, source)
    pos = ego_reference.centre_to_rear_axle(np.asarray(track["position"], dtype=np.float64)[:, :2], heading, offset)
    valid = np.asarray(track["valid"], dtype=bool).reshape(-1)
    unknown: Counter = Counter()
    if not valid.any():
        return ScenarioResult([], TrackReport(steps=len(valid)), unknown, skipped="no valid steps", offset=offset)
    ts = meta.get("ts")
    ts = None if ts is None else np.asarray(ts, dtype=np.float64).reshape(-1)
    if ts is not None and len(ts) > 1:
        increasing = np.diff(ts)[np.diff(ts) > 0]
        median = float(np.median(increasing)) if len(increasing) else 0.0
        if abs(median - DT) > 0.01:
            raise ScenarioError(f"{source}: steps of {median:.3f} s; redlight needs {DT} s (resample with "
                                "ScenarioNet first)")
    pos, heading, valid, report = condition_track(ts, pos, heading, valid, conditioning)
    lanes = Lanes.from_scenarionet(scenario["map_features"])
    lights = list(_light_entries(scenario))
    signs = stop_sign_lines(scenario, lanes)
    scenario_id = str(scenario.get("id", meta.get("scenario_id", Path(source).stem)))
    sequence_id = f"{dataset}-{scenario_id}"
    samples = []
    for t0 in frame_steps(valid, frame_stride):
        frame = ego_frame(pos, heading, valid, t0, lanes, path_length=WINDOW.light_ahead_m + 20.0)
        detections, points = _detections(lights, t0, unknown)
        # A light's stop line runs across its lane at its stop point (WOMD's stop point is the lane's entry).
        lines = signs + [stop_line_at(xy, lanes.heading_at(lane_id, xy)) for lane_id, xy in points
                         if lane_id in lanes.polylines]
        observations, seen = perceive(frame, detections, StopLines(lines), WINDOW, targets.corridor_half_width)
        samples.append(make_sample(
            f"{sequence_id}-t{t0:03d}", sequence_id, ego_history=frame.ego_history,
            future_delta=frame.future_delta, future_mask=frame.future_mask, route=frame.route, goal=frame.goal,
            **perception_targets(observations, seen, targets),
        ))
    return ScenarioResult(samples, report, unknown, skipped=None if samples else "too short", offset=offset)


def convert_one_scenario(job: LogJob, options: dict) -> LogOutput:
    """The engine's task for one scenario file (``conversion.convert_logs``): its samples, and for a track that
    conditioning changed, the same scenario's samples with ``--smooth none`` (the part's ``unconditioned`` set,
    for the summary's trigger rates before conditioning). ``options``: frame_stride, targets, conditioning,
    rear_axle_offset.

    Raises:
        ScenarioError: naming the file, for an unreadable, foreign or inconsistent scenario.
    """
    began = time.perf_counter()
    path = Path(job.source)
    scenario = load_scenario(path)
    read = time.perf_counter() - began
    args = (options["frame_stride"], options["targets"])
    result = convert_scenario_with_report(scenario, str(path), *args, options["conditioning"],
                                          options["rear_axle_offset"])
    extra = {}
    if not result.skipped and (result.track.smoothed or result.track.trailing_dropped):
        extra["unconditioned"] = convert_scenario_with_report(
            scenario, str(path), *args, replace(options["conditioning"], smooth="none"),
            options["rear_axle_offset"]).samples
    summary = {"file": path.name, "source": str(scenario["metadata"].get("dataset", "scenarionet")),
               "skipped": result.skipped, "unknown_states": dict(result.unknown_states), "offset": result.offset,
               "track": result.track.to_record()}
    return LogOutput(result.samples, summary, {"read": read, "convert": time.perf_counter() - began - read},
                     extra)


def convert_directory(src: str | Path, out: str | Path, val_fraction: float = 0.2, test_fraction: float = 0.2,
                      seed: int = 0, frame_stride: int = 10, targets: TargetConfig = TargetConfig(),
                      conditioning: TrackConditioning = TrackConditioning(),
                      rear_axle_offset: float | None = None, workers: int = 1, ray: str | None = None,
                      progress: bool = True) -> dict:
    """Convert every ``*.pkl`` under ``src`` (sorted) into a dataset at ``out`` through the conversion engine
    (``redlight.data.conversion``: one file a task, in ``workers`` local processes or as Ray tasks with ``ray``;
    resumable); files go to splits by the seeded rule over the sorted files. Returns a summary: counts, skipped
    files by reason, timestamp repairs, unknown light states by name, the per-source data quality (with the
    glitches repaired), the trigger rates after conditioning (over all sources, and per source as
    ``trigger_rates_after``) and per source before it (``trigger_rates_before``: the same scenarios with
    ``--smooth none``), any noisy-trigger warnings, and the per-file timings.

    Raises:
        ScenarioError: naming the first file that cannot be converted (after converting the others), or when no
            scenario gives a frame.
    """
    from redlight.data.quality import batch_from_columns, noisy_trigger_warnings, track_quality, trigger_rates

    src, out = Path(src), Location.of(out)
    if not src.is_dir():
        raise InputNotFoundError(f"--src {src}: no such directory")
    files = sorted(p for p in src.rglob("*.pkl") if p.name not in DATABASE_INDEX_FILES)
    if not files:
        raise InputNotFoundError(f"--src {src}: no .pkl scenario files")
    split_of = {i: split for split, indices in split_logs(len(files), seed, val_fraction, test_fraction).items()
                for i in indices}
    jobs = [LogJob(path.relative_to(src).as_posix(), str(path.resolve()), split_of[i]) for i, path in enumerate(files)]
    options = {"frame_stride": frame_stride, "targets": targets, "conditioning": conditioning,
               "rear_axle_offset": rear_axle_offset}
    splits, done = convert_logs(jobs, convert_one_scenario, options, out, FrameCodec(), workers, ray, progress,
                                ScenarioError)
    skipped = {"too short": [], "no valid steps": []}
    reports, unknown, repairs, offsets = [], Counter(), {}, {}
    before: dict[str, list[dict]] = {}
    after: dict[str, list[dict]] = {}
    converted = []
    for d in done:
        record = d.summary
        unknown.update(record["unknown_states"])
        track = TrackReport.from_record(record["track"])
        if track.repaired_timestamps:
            repairs[record["file"]] = track.repaired_timestamps
        if record["skipped"]:
            skipped[record["skipped"]].append(record["file"])
            continue
        source = record["source"]
        converted.append(record["file"])
        offsets.setdefault(source, record["offset"])
        reports.append((source, track))
        columns = part_columns(out, d)
        after.setdefault(source, []).append(columns)
        before.setdefault(source, []).append(part_columns(out, d, "unconditioned") or columns)
    if not converted:
        raise ScenarioError(f"{src}: no scenario gives a frame (too short: {len(skipped['too short'])}, no valid "
                            f"ego steps: {len(skipped['no valid steps'])})")
    write_manifest(out, splits, {"name": "redlight.scenarionet", "src": str(src), "frame_stride": frame_stride,
                                 "files": converted, "seed": seed, "targets": asdict(targets),
                                 "perception_window": asdict(WINDOW),
                                 "ego_reference": ego_reference.record("box_centre", offsets),
                                 "conditioning": asdict(conditioning)})
    remove_parts(out)
    rates = trigger_rates(batch_from_columns([c for parts in after.values() for c in parts]))
    quality = track_quality(reports, conditioning)
    steps = sum(max(len(r.abs_accel), 1) for _, r in reports)
    implausible = sum(r.implausible_after * max(len(r.abs_accel), 1) for _, r in reports) / steps
    return {"scenarios": len(files), "converted": len(converted), "skipped_too_short": len(skipped["too short"]),
            "skipped_no_valid_steps": len(skipped["no valid steps"]),
            "skipped_files": sorted(skipped["too short"] + skipped["no valid steps"]),
            "timestamp_repairs": {"repaired": "steps stamped at or before their predecessor were dropped",
                                  "files": repairs},
            "unknown_light_states": dict(sorted(unknown.items())),
            "frames": {k: v["frames"] for k, v in splits.items()}, "out": str(out),
            "quality": quality, "trigger_rates": rates,
            "trigger_rates_before": {source: trigger_rates(batch_from_columns(parts))
                                     for source, parts in sorted(before.items())},
            "trigger_rates_after": {source: trigger_rates(batch_from_columns(parts))
                                    for source, parts in sorted(after.items())},
            "warnings": noisy_trigger_warnings(rates, implausible=implausible), "timings": timing_summary(done)}
