"""Real driving logs: ScenarioNet's unified scenario format (WOMD, nuScenes, nuPlan, Argoverse 2, Lyft ...)
converted into the project's on-disk format, camera-less.

A ScenarioNet scenario is a pickled dict of numpy arrays: ``tracks[sdc_id]['state']`` (position, heading,
velocity, valid), ``dynamic_map_states[id]`` (per-step ``object_state``, a ``stop_point`` and the controlled
``lane``; both the integer-code layout of older converters and the ``LANE_STATE_*`` string layout are read),
``map_features`` (lanes with ``polyline`` and ``exit_lanes``, road lines by type, ...) and ``metadata``
(``sdc_id``, ``ts``, ``dataset``).

Per ego frame (t0 every ``frame_stride`` steps with a full 1.6 s history):

- The ego track is first conditioned (``redlight.data.ego_track``): timestamps to an exact 0.1 s grid (a
  step stamped at or before its predecessor is dropped and counted), and under ``--smooth auto`` an RTS
  smoother for a track that fails the plausibility rule. Clean tracks pass through untouched.
- ``ego_history``: ``redlight.data.history.measured_history`` of the logged velocity (the smoother's for a
  smoothed track) and heading: velocity in the t0 ego frame, acceleration by backward differences of speed
  and heading (the definition the world and the closed loop share).
- ``future_delta``/``future_mask``: from logged positions and valid flags (a valid prefix).
- ``route``: the lane-graph path from the ego's lane at t0, 20 points 5 m apart. At a fork it takes the exit
  lane the logged trajectory enters (what a navigation route knows), and it always runs the full 95 m,
  continuing straight past the map's end, so it says where the road goes but nothing about how fast or how
  far the ego drives (no speed leak). With no usable lane, the proxy is the ego's logged path over the whole
  scenario, extended straight along its last heading to 95 m; it is coarse (5 m) and length-normalised for
  the same reason. ``goal`` is the route point 100 m ahead.
- ``tl_state``: the light controlling the ego's lane or the next lanes of its route, by ``TL_STATE_TABLE``.
- stop-line fields: a line through each light's ``stop_point``, transverse to its lane, put through the same
  target builder as the synthetic world (corridor 6 m, 30 deg, capped at 40 m).
"""

from __future__ import annotations

import math
import pickle
from collections import Counter
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from redlight.data.ego_track import TrackConditioning, TrackReport, condition_track
from redlight.data.lane_graph import Lanes, to_ego_frame
from redlight.data.log_frames import ego_frame, frame_steps, split_logs
from redlight.data.schema import (
    TL_GREEN,
    TL_NONE,
    TL_RED,
    make_sample,
)
from redlight.data.shards import clear_incomplete, write_manifest, write_split
from redlight.data.storage import Location
from redlight.data.targets import LightObservation, RoadLine, TargetConfig, perception_targets
from redlight.errors import InputNotFoundError, RedlightError
from redlight.kinematics import DT

# Dataset light states -> (contract state, is an arrow). Arrows apply only when the ego turns (see below).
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
TURN_THRESHOLD_DEG = 30.0
"""The route turns (so arrow states apply) if its heading changes by more than this within 40 m."""
LIGHT_RANGE_M = 80.0
DATABASE_INDEX_FILES = {"dataset_summary.pkl", "dataset_mapping.pkl"}
"""A ScenarioNet database's index files (not scenarios); skipped when walking ``--src``."""
STOP_LINE_HALF_M = 2.0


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


def map_light_state(value, ego_turns: bool) -> int:
    state, arrow = TL_STATE_TABLE.get(decode_state(value), (TL_NONE, False))
    return TL_NONE if arrow and not ego_turns else state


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


def convert_scenario(scenario: dict, source: str, frame_stride: int = 10, targets: TargetConfig = TargetConfig(),
                     conditioning: TrackConditioning = TrackConditioning()) -> list[dict]:
    """Contract samples (camera-less) of one scenario; [] if it is too short for one frame."""
    return convert_scenario_with_report(scenario, source, frame_stride, targets, conditioning).samples


def convert_scenario_with_report(scenario: dict, source: str, frame_stride: int = 10,
                                 targets: TargetConfig = TargetConfig(),
                                 conditioning: TrackConditioning = TrackConditioning()) -> ScenarioResult:
    """``convert_scenario`` plus the track-conditioning report and the unknown light states it met."""
    meta = scenario["metadata"]
    track = scenario["tracks"][meta["sdc_id"]]["state"]
    pos = np.asarray(track["position"], dtype=np.float64)[:, :2]
    heading = np.asarray(track["heading"], dtype=np.float64).reshape(-1)
    vel = np.asarray(track["velocity"], dtype=np.float64)[:, :2]
    valid = np.asarray(track["valid"], dtype=bool).reshape(-1)
    unknown: Counter = Counter()
    if not valid.any():
        return ScenarioResult([], TrackReport(steps=len(valid)), unknown, skipped="no valid steps")
    ts = meta.get("ts")
    ts = None if ts is None else np.asarray(ts, dtype=np.float64).reshape(-1)
    if ts is not None and len(ts) > 1:
        increasing = np.diff(ts)[np.diff(ts) > 0]
        median = float(np.median(increasing)) if len(increasing) else 0.0
        if abs(median - DT) > 0.01:
            raise ScenarioError(f"{source}: steps of {median:.3f} s; redlight needs {DT} s (resample with "
                                "ScenarioNet first)")
    pos, heading, vel, valid, report = condition_track(ts, pos, heading, vel, valid, conditioning)
    lanes = Lanes.from_scenarionet(scenario["map_features"])
    lights = list(_light_entries(scenario))
    scenario_id = str(scenario.get("id", meta.get("scenario_id", Path(source).stem)))
    dataset = str(meta.get("dataset", "scenarionet"))
    sequence_id = f"{dataset}-{scenario_id}"
    samples = []
    for t0 in frame_steps(valid, frame_stride):
        frame = ego_frame(pos, heading, vel, valid, t0, lanes)
        origin, h0, route_lanes = frame.origin, frame.heading, frame.route_lanes
        ego_turns = abs(frame.turn_deg) > TURN_THRESHOLD_DEG
        observations, lines = [], []
        controlled = set(route_lanes[:3])
        for lane, states, stop in lights:
            stop_xy = None if stop is None else np.asarray(_at(stop, t0))[:2]
            if stop_xy is None or not np.isfinite(stop_xy).all():
                continue
            stop_ego = to_ego_frame(stop_xy, origin, h0)
            distance = float(np.hypot(*stop_ego))
            state_value = states[min(t0, len(states) - 1)]
            if not is_known_state(decode_state(state_value)):
                unknown[decode_state(state_value)] += 1
            lane_id = None if lane is None else str(int(_at(lane, t0)) if not isinstance(lane, str) else lane)
            relevant = lane_id in controlled
            if distance <= LIGHT_RANGE_M and (decode_state(state_value) not in UNKNOWN_STATES or relevant):
                observations.append(LightObservation(map_light_state(state_value, ego_turns), relevant,
                                                     distance=float(stop_ego[0]),
                                                     amber=decode_state(state_value) in AMBER_STATES))
            if lane_id in lanes.polylines:
                lane_heading = lanes.heading_at(lane_id, stop_xy) - h0
                along = np.array([-math.sin(lane_heading), math.cos(lane_heading)])
                seg = np.stack([stop_ego - along * STOP_LINE_HALF_M, stop_ego + along * STOP_LINE_HALF_M])
                lines.append(RoadLine(seg, "solid"))
        visible = [o for o in observations if not o.ego_relevant or o.distance >= -2.0]
        samples.append(make_sample(
            f"{sequence_id}-t{t0:03d}", sequence_id, ego_history=frame.ego_history,
            future_delta=frame.future_delta, future_mask=frame.future_mask, route=frame.route, goal=frame.goal,
            **perception_targets(visible, lines, targets),
        ))
    return ScenarioResult(samples, report, unknown, skipped=None if samples else "too short")


def convert_directory(src: str | Path, out: str | Path, val_fraction: float = 0.2, test_fraction: float = 0.2,
                      seed: int = 0, frame_stride: int = 10, targets: TargetConfig = TargetConfig(),
                      conditioning: TrackConditioning = TrackConditioning()) -> dict:
    """Convert every ``*.pkl`` under ``src`` (sorted) into a dataset at ``out``; returns a summary: counts,
    skipped files by reason, timestamp repairs, unknown light states by name, the per-source data quality
    (with the glitches repaired), the trigger rates after conditioning (over all sources, and per source as
    ``trigger_rates_after``) and per source before it (``trigger_rates_before``: the same scenarios with
    ``--smooth none``), and any noisy-trigger warnings."""
    src, out = Path(src), Location.of(out)
    if not src.is_dir():
        raise InputNotFoundError(f"--src {src}: no such directory")
    files = sorted(p for p in src.rglob("*.pkl") if p.name not in DATABASE_INDEX_FILES)
    if not files:
        raise InputNotFoundError(f"--src {src}: no .pkl scenario files")
    per_file, skipped, reports, unknown, repairs = [], {"too short": [], "no valid steps": []}, [], Counter(), {}
    before: dict[str, list[dict]] = {}
    after: dict[str, list[dict]] = {}
    for path in files:
        scenario = load_scenario(path)
        result = convert_scenario_with_report(scenario, str(path), frame_stride, targets, conditioning)
        unknown.update(result.unknown_states)
        if result.track.repaired_timestamps:
            repairs[path.name] = result.track.repaired_timestamps
        if result.skipped:
            skipped[result.skipped].append(path.name)
            continue
        source = str(scenario["metadata"].get("dataset", "scenarionet"))
        reports.append((source, result.track))
        per_file.append((path, result.samples))
        track = result.track
        after.setdefault(source, []).extend(result.samples)
        if track.smoothed or track.trailing_dropped:  # what the samples were before conditioning, for the report
            raw = convert_scenario_with_report(scenario, str(path), frame_stride, targets,
                                               replace(conditioning, smooth="none"))
            before.setdefault(source, []).extend(raw.samples)
        else:
            before.setdefault(source, []).extend(result.samples)
    if not per_file:
        raise ScenarioError(f"{src}: no scenario gives a frame (too short: {len(skipped['too short'])}, no valid "
                            f"ego steps: {len(skipped['no valid steps'])})")
    out.mkdir()
    clear_incomplete(out)
    assignment = split_logs(len(per_file), seed, val_fraction, test_fraction)
    splits = {}
    for split, indices in assignment.items():
        if not indices:
            continue
        splits[split] = write_split(out, split, (s for i in indices for s in per_file[i][1]))
    write_manifest(out, splits, {"name": "redlight.scenarionet", "src": str(src), "frame_stride": frame_stride,
                                 "files": [p.name for p, _ in per_file], "seed": seed, "targets": asdict(targets),
                                 "conditioning": asdict(conditioning)})
    from redlight.data.quality import as_tensors, noisy_trigger_warnings, track_quality, trigger_rates

    rates = trigger_rates(as_tensors([s for _, samples in per_file for s in samples]))
    quality = track_quality(reports, conditioning)
    steps = sum(max(len(r.abs_accel), 1) for _, r in reports)
    implausible = sum(r.implausible_after * max(len(r.abs_accel), 1) for _, r in reports) / steps
    return {"scenarios": len(files), "converted": len(per_file), "skipped_too_short": len(skipped["too short"]),
            "skipped_no_valid_steps": len(skipped["no valid steps"]),
            "skipped_files": sorted(skipped["too short"] + skipped["no valid steps"]),
            "timestamp_repairs": {"repaired": "steps stamped at or before their predecessor were dropped",
                                  "files": repairs},
            "unknown_light_states": dict(sorted(unknown.items())),
            "frames": {k: v["frames"] for k, v in splits.items()}, "out": str(out),
            "quality": quality, "trigger_rates": rates,
            "trigger_rates_before": {source: trigger_rates(as_tensors(samples)) if samples else {}
                                     for source, samples in sorted(before.items())},
            "trigger_rates_after": {source: trigger_rates(as_tensors(samples)) if samples else {}
                                    for source, samples in sorted(after.items())},
            "warnings": noisy_trigger_warnings(rates, implausible=implausible)}
