"""What every real-log adapter cuts from a conditioned ego track at one t0: the measured history, the logged
future, and the route with the lane ids it follows. The ScenarioNet and the py123d adapters both call this, so
a frame's inputs and its label are defined once for real logs (the synthetic world cuts its own from the
simulation, by the same definitions: ``redlight.data.history`` and the contract).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from redlight.data.history import STATES_NEEDED, measured_history
from redlight.data.lane_graph import Lanes, resample_polyline, route_turn_deg, to_ego_frame
from redlight.data.schema import FUTURE_STEPS, HISTORY_STEPS, ROUTE_POINTS, ROUTE_SPACING_M
from redlight.data.synthetic.generate import split_assignment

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
    """The t0 steps (every ``frame_stride`` from 16) with a valid 17-state history and a valid next step."""
    for t0 in range(HISTORY_STEPS, len(valid) - 1, frame_stride):
        if valid[t0 - HISTORY_STEPS: t0 + 2].all():
            yield t0


def ego_frame(pos: np.ndarray, heading: np.ndarray, vel: np.ndarray, valid: np.ndarray, t0: int,
              lanes: Lanes | None, path_length: float = ROUTE_LENGTH_M) -> EgoFrame:
    """The frame at step ``t0`` of a conditioned track (``ego_track.condition_track``'s output on the 0.1 s grid:
    pos (T, 2) m, heading (T,) rad, vel (T, 2) m/s world frame, valid (T,) bool).

    The route follows the lane graph from the ego's lane (``Lanes.route``: at a fork, the exit the log takes)
    for ``path_length`` metres (at least the route's 105 m; an adapter asks for more when its lights need the
    lanes further ahead); with no lane (or no map) it is the driven path, extended straight.
    """
    steps = len(valid)
    origin, h0 = pos[t0], float(heading[t0])
    measured = np.arange(t0 - STATES_NEEDED + 1, t0 + 1)
    ego_history = measured_history(vel[measured], heading[measured])
    fut = np.arange(t0, min(t0 + FUTURE_STEPS, steps - 1) + 1)
    ok = np.cumprod(valid[fut]).astype(bool)
    pts = to_ego_frame(pos[fut], origin, h0)
    n_valid = int(ok.sum()) - 1
    future_delta = np.zeros((FUTURE_STEPS, 2))
    future_delta[:n_valid] = np.diff(pts[: n_valid + 1], axis=0)
    future_mask = np.arange(FUTURE_STEPS) < n_valid
    driven = pos[t0:][valid[t0:]]
    start = lanes.locate(origin, h0) if lanes is not None else None
    if start is not None:
        path, route_lanes = lanes.route(start, driven, max(path_length, ROUTE_LENGTH_M))
    else:
        path, route_lanes = driven, []
    route = to_ego_frame(resample_polyline(path, ROUTE_SPACING_M, ROUTE_POINTS + 1), origin, h0)
    return EgoFrame(t0, origin, h0, ego_history, future_delta, future_mask, route[:ROUTE_POINTS],
                    route[ROUTE_POINTS], path, route_lanes, route_turn_deg(route))


def split_logs(logs: int, seed: int, val_fraction: float, test_fraction: float) -> dict[str, list[int]]:
    """Log indices of each split: the synthetic world's seeded rule (``generate.split_assignment``), except that
    3 or more logs always give every split at least one (the last two logs become val and test)."""
    assignment = split_assignment(logs, seed, val_fraction, test_fraction)
    if logs >= 3 and not all(assignment.values()):
        assignment = {"val": [logs - 2], "test": [logs - 1], "train": list(range(logs - 2))}
    return assignment
