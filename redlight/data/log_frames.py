"""What every real-log adapter cuts from a conditioned ego track at one t0: the measured history, the logged
future, and the route with the lane ids it follows. The ScenarioNet and the py123d adapters both call this, so
a frame's inputs and its label are defined once for real logs (the synthetic world cuts its own from the
simulation, by the same definitions: ``redlight.data.history`` and the contract).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from redlight.data.history import STATES_NEEDED, measured_history, velocity_from_positions
from redlight.data.lane_graph import (
    Lanes,
    StopLines,
    arc_position,
    first_metres,
    resample_polyline,
    route_turn_deg,
    to_ego_frame,
)
from redlight.data.schema import FUTURE_STEPS, ROUTE_POINTS, ROUTE_SPACING_M
from redlight.data.synthetic.generate import split_assignment
from redlight.data.targets import LightObservation, PerceptionWindow, RoadLine

ROUTE_LENGTH_M = ROUTE_SPACING_M * (ROUTE_POINTS + 1)
"""The lane path a route is resampled from: 20 points 5 m apart plus the goal 100 m ahead."""


@dataclass
class EgoFrame:
    """One frame's ego inputs and label, and the route's lane ids.

    Attributes:
        t0: the frame's step on the 0.1 s grid.
        origin: (2,) world position at t0 (m); heading: world heading at t0 (rad).
        ego_history: (16, 4) as the contract defines it; future_delta (50, 2) m; future_mask (50,) bool.
        route: (20, 2) ego-frame route (m); goal: (2,) ego-frame goal (m).
        path: (N, 2) world-frame lane path the route follows, from the ego's lane point (or the driven path).
        route_lanes: the lane ids of ``path`` in driving order ([] when the ego is on no lane).
        turn_deg: the route's heading change over its first 40 m (deg).
    """

    t0: int
    origin: np.ndarray
    heading: float
    ego_history: np.ndarray
    future_delta: np.ndarray
    future_mask: np.ndarray
    route: np.ndarray
    goal: np.ndarray
    path: np.ndarray
    route_lanes: list[str]
    turn_deg: float


def frame_steps(valid: np.ndarray, frame_stride: int) -> Iterator[int]:
    """The t0 steps (every ``frame_stride`` from 17) whose 17 history states have central differences: valid
    positions from t0 - 17 to t0 + 1 (``history.velocity_from_positions``)."""
    for t0 in range(STATES_NEEDED, len(valid) - 1, frame_stride):
        if valid[t0 - STATES_NEEDED: t0 + 2].all():
            yield t0


def ego_frame(pos: np.ndarray, heading: np.ndarray, valid: np.ndarray, t0: int, lanes: Lanes | None,
              path_length: float = ROUTE_LENGTH_M) -> EgoFrame:
    """The frame at step ``t0`` of a conditioned track (``ego_track.condition_track``'s output on the 0.1 s grid:
    pos (T, 2) m at the rear axle, heading (T,) rad, valid (T,) bool).

    The history's velocities come from the positions (``history.velocity_from_positions``). The route follows
    the lane graph from the lane the log drives (``Lanes.locate_driven``; at a fork, ``Lanes.route`` takes the
    exit the log takes) for ``path_length`` metres (at least the route's 105 m; an adapter asks for more when
    its lights need the lanes further ahead); with no lane (or no map) it is the driven path, extended straight.
    """
    steps = len(valid)
    origin, h0 = pos[t0], float(heading[t0])
    measured = np.arange(t0 - STATES_NEEDED + 1, t0 + 1)
    # Velocities from the positions, not the source's logged ones: one definition whatever the source logs.
    velocity = velocity_from_positions(pos[t0 - STATES_NEEDED: t0 + 2])[1:-1]  # central at every state
    ego_history = measured_history(velocity, heading[measured])
    fut = np.arange(t0, min(t0 + FUTURE_STEPS, steps - 1) + 1)
    ok = np.cumprod(valid[fut]).astype(bool)
    pts = to_ego_frame(pos[fut], origin, h0)
    n_valid = int(ok.sum()) - 1
    future_delta = np.zeros((FUTURE_STEPS, 2))
    future_delta[:n_valid] = np.diff(pts[: n_valid + 1], axis=0)
    future_mask = np.arange(FUTURE_STEPS) < n_valid
    driven = pos[t0:][valid[t0:]]
    start = lanes.locate_driven(origin, h0, driven) if lanes is not None else None
    if start is not None:
        length = max(path_length, ROUTE_LENGTH_M)
        path, route_lanes = lanes.route(start, driven, length)
        path = path[: len(first_metres(path, length + 20.0)) + 1]  # a long last lane: only what is read of it
    else:
        path, route_lanes = driven, []
    route = to_ego_frame(resample_polyline(path, ROUTE_SPACING_M, ROUTE_POINTS + 1), origin, h0)
    return EgoFrame(t0, origin, h0, ego_history, future_delta, future_mask, route[:ROUTE_POINTS],
                    route[ROUTE_POINTS], path, route_lanes, route_turn_deg(route))


@dataclass(frozen=True)
class LightDetection:
    """A traffic light a log reports at one time: the lane it controls, its stop point (2,) world m, the contract
    state it maps to, whether that red is amber, and whether the source resolved its colour at all."""

    lane_id: str
    stop_point: np.ndarray
    state: int
    amber: bool = False
    resolved: bool = True


def perceive(frame: EgoFrame, detections: list[LightDetection], stop_lines: StopLines,
             window: PerceptionWindow, corridor_m: float) -> tuple[list[LightObservation], list[RoadLine]]:
    """What perception reports at a frame of a log, by the one window of the world and every adapter.

    A light is seen while its stop point lies in the window along the route (``window.sees_light`` of its arc
    length past the ego's, on the frame's lane path). It is ego-relevant on a lane of the route (the lane the
    ego drives and those it will enter); off the route it counts only as a light seen, within
    ``window.light_lateral_m`` of the route and only with a resolved colour. A stop line (of the map's
    ``stop_lines``, read around the ego) is seen while its centre's ego-frame x lies in the line window; the
    lines read are every one that could also meet the target corridor (``corridor_m``, its half-width).

    Returns:
        (lights, lines) for ``targets.perception_targets``; lines in the ego frame.
    """
    ego_arc, _ = arc_position(frame.path, frame.origin)
    route = set(frame.route_lanes)
    lights = []
    for light in detections:
        arc, lateral = arc_position(frame.path, light.stop_point)
        relevant = light.lane_id in route
        if not window.sees_light(arc - ego_arc) or (not relevant and (lateral > window.light_lateral_m
                                                                      or not light.resolved)):
            continue
        lights.append(LightObservation(light.state, relevant, distance=arc - ego_arc, amber=light.amber))
    reach = math.hypot(max(window.line_ahead_m, window.line_behind_m), corridor_m) + 1.0
    edges = to_ego_frame(stop_lines.around(frame.origin, reach), frame.origin, frame.heading)
    lines = [RoadLine(e, "solid") for e in edges[window.sees_line(edges[:, :, 0].mean(axis=1))]]
    return lights, lines


def split_logs(logs: int, seed: int, val_fraction: float, test_fraction: float) -> dict[str, list[int]]:
    """Log indices of each split: the synthetic world's seeded rule (``generate.split_assignment``), except that
    3 or more logs always give every split at least one (the last two logs become val and test)."""
    assignment = split_assignment(logs, seed, val_fraction, test_fraction)
    if logs >= 3 and not all(assignment.values()):
        assignment = {"val": [logs - 2], "test": [logs - 1], "train": list(range(logs - 2))}
    return assignment
