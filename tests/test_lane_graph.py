"""The lane lookup's spatial index: the same lane and point as a scan over every lane, on any map."""

from __future__ import annotations

import math

import numpy as np
import pytest

from redlight.data.lane_graph import LANE_MATCH_DEG, LANE_MATCH_M, Lanes


def scan(lanes: Lanes, xy, heading, any_heading=False):
    """What ``Lanes.locate`` answered before its index: every lane's nearest point, in map order."""
    best, best_d = None, LANE_MATCH_M
    for fid, poly in lanes.polylines.items():
        d = np.linalg.norm(poly - xy, axis=1)
        i = int(d.argmin())
        if d[i] >= best_d:
            continue
        j = min(i + 1, len(poly) - 1)
        direction = poly[j] - poly[max(j - 1, 0)]
        lane = math.atan2(direction[1], direction[0])
        diff = abs(math.degrees(math.atan2(math.sin(lane - heading), math.cos(lane - heading))))
        if any_heading or diff <= LANE_MATCH_DEG:
            best, best_d = (fid, i), d[i]
    return best


def city(n_lanes: int, rng) -> Lanes:
    """Random lanes: straight and curved polylines with points 0.5-7 m apart (sparser than a cell, too), some
    overlapping (ties), some reversed."""
    polylines = {}
    for k in range(n_lanes):
        start, heading = rng.uniform(-150, 150, 2), rng.uniform(-math.pi, math.pi)
        steps = rng.uniform(0.5, 7.0, rng.integers(2, 30)).cumsum()
        bend = rng.uniform(-0.02, 0.02)
        angles = heading + bend * steps
        polylines[f"lane-{k}"] = start + np.stack([steps * np.cos(angles), steps * np.sin(angles)], axis=-1)
    polylines["twin"] = polylines["lane-0"].copy()  # an exact duplicate: the first in map order must win
    return Lanes(polylines, {})


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_index_answers_what_a_scan_of_every_lane_answers(seed):
    rng = np.random.default_rng(seed)
    lanes = city(300, rng)
    points = np.concatenate(list(lanes.polylines.values()))
    matched = 0
    for _ in range(600):
        xy = points[rng.integers(len(points))] + rng.normal(0, 2.5, 2)
        heading = rng.uniform(-math.pi, math.pi)
        for any_heading in (False, True):
            got = lanes.locate(xy, heading, any_heading)
            assert got == scan(lanes, xy, heading, any_heading), (xy, heading, any_heading)
            matched += got is not None
    assert matched > 300  # the queries land near lanes, not only in empty space
    far = lanes.locate(np.array([1e4, 1e4]), 0.0, any_heading=True)
    assert far is None and scan(lanes, np.array([1e4, 1e4]), 0.0, True) is None


def _fork() -> Lanes:
    """Lane "a" (x 0..50) forks into "b", straight on, and "c", a branch bending right (y = -0.05 (x - 50)²)."""
    xs = np.arange(50.0, 150.0, 0.5)
    return Lanes({"a": np.stack([np.arange(0.0, 50.5, 0.5), np.zeros(101)], 1),
                  "b": np.stack([xs, np.zeros(len(xs))], 1),
                  "c": np.stack([xs[:40], -0.05 * (xs[:40] - 50.0) ** 2], 1)},
                 {"a": ["b", "c"], "b": [], "c": []})


def test_just_past_a_fork_the_lane_is_the_one_the_log_drives():
    lanes = _fork()
    driven = np.stack([np.arange(53.0, 140.0, 1.0), np.full(87, -0.6)], 1)  # straight on, 0.6 m right of "b"
    here = driven[0]
    # The nearest point lies on the branch: c at x = 53 is at y = -0.45, 0.15 m away; b is 0.6 m away.
    assert lanes.locate(here, 0.0)[0] == "c"
    fid, i = lanes.locate_driven(here, 0.0, driven)
    assert (fid, i) == ("b", 6)
    path, route = lanes.route((fid, i), driven, 50.0)
    assert route == ["b"] and np.abs(path[:, 1]).max() == 0.0
    # Had the log taken the branch, the branch it is.
    branch = np.stack([np.arange(53.0, 69.0, 0.5), -0.05 * (np.arange(53.0, 69.0, 0.5) - 50.0) ** 2], 1)
    assert lanes.locate_driven(branch[0], math.atan2(-0.3, 1.0), branch)[0] == "c"
    # A parked ego keeps the nearest point.
    assert lanes.locate_driven(here, 0.0, np.tile(here, (20, 1)))[0] == "c"


def test_the_frames_route_follows_the_driven_branch():
    from redlight.data.log_frames import ego_frame

    steps = 120
    pos = np.stack([44.5 + np.arange(steps) * 0.5, np.full(steps, -0.6)], 1)  # 5 m/s straight on
    frame = ego_frame(pos, np.zeros(steps), np.ones(steps, bool), 17, _fork())  # at x = 53: c 0.15 m away, b 0.6 m
    assert frame.route_lanes[0] == "b" and np.abs(frame.route[:, 1] - 0.6).max() < 1e-9


def test_stop_lines_read_around_the_ego_give_the_scans_targets():
    """A city's 5,000 stop lines behind a grid: at 300 random poses the stop-line targets equal those of the
    scan over every line (the window and the corridor are applied after either)."""
    from redlight.data.lane_graph import StopLines, to_ego_frame
    from redlight.data.targets import PerceptionWindow, RoadLine, stop_line_fields

    rng = np.random.default_rng(3)
    centres = rng.uniform(0.0, 3000.0, (5000, 2))
    angle = rng.uniform(0.0, np.pi, 5000)
    half = rng.uniform(1.0, 12.0, 5000)[:, None]
    along = np.stack([np.cos(angle), np.sin(angle)], 1)
    lines = np.stack([centres - half * along, centres + half * along], 1)
    index, window = StopLines(lines), PerceptionWindow()
    reach = math.hypot(window.line_ahead_m, 6.0) + 1.0
    hits = 0
    for _ in range(300):
        xy, heading = rng.uniform(0.0, 3000.0, 2), float(rng.uniform(-np.pi, np.pi))

        def fields(candidates, xy=xy, heading=heading):
            edges = to_ego_frame(candidates, xy, heading)
            seen = edges[window.sees_line(edges[:, :, 0].mean(axis=1))]
            return stop_line_fields([RoadLine(e, "solid") for e in seen])

        scan, grid = fields(lines), fields(index.around(xy, reach))
        assert scan[0] == grid[0] and scan[1] == grid[1] and np.array_equal(scan[2], grid[2])
        hits += int(scan[0])
    assert hits > 20  # the poses do meet lines
