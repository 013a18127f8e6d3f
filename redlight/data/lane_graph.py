"""Lane graphs of real logs: lanes as polylines with their exits, the lane the ego drives, and the route a
navigation system knows (the lane-graph path ahead, taking at a fork the exit the log takes). The ScenarioNet
and the py123d adapters share this, so both build routes, and find the ego's lane, by the same rules.

Also the geometry both need: world points into the t0 ego frame, a polyline resampled at a fixed spacing, the
route's turn, and a point's signed arc length along a path.
"""

from __future__ import annotations

import math

import numpy as np

from redlight.data.schema import ROUTE_SPACING_M

LANE_MATCH_M, LANE_MATCH_DEG = 3.0, 45.0
"""The ego's lane: the nearest lane point within this distance (m) whose direction is within this angle."""
DRIVEN_MATCH_M, DRIVEN_TIE_M = 30.0, 0.25
"""The ego's lane follows the driven path: the route of each lane in reach is compared with the next 30 m the
log drives (mean distance), and another lane beats the nearest one only by more than 0.25 m."""
FORK_REACHED_M = 5.0
"""At a fork the route follows the exit the logged path takes once the path comes within this of the fork;
a log that never gets there leaves the straightest exit."""


def first_metres(path: np.ndarray, length: float) -> np.ndarray:
    """The first ``length`` metres of a polyline (N, 2): its points up to that arc length."""
    if len(path) < 2:
        return path
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    return path[along <= length]


def distances_to_path(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Distance (m) from each of ``points`` (K, 2) to the polyline ``path`` (N, 2): to its nearest segment."""
    points, path = np.asarray(points, dtype=np.float64), np.asarray(path, dtype=np.float64)
    if len(path) < 2:
        return np.linalg.norm(points - path[:1], axis=1)
    a, seg = path[:-1], np.diff(path, axis=0)
    length2 = np.maximum(np.einsum("ij,ij->i", seg, seg), 1e-12)
    t = np.clip(np.einsum("kij,ij->ki", points[:, None] - a[None], seg) / length2, 0.0, 1.0)
    foot = a[None] + t[..., None] * seg[None]
    return np.linalg.norm(points[:, None] - foot, axis=-1).min(axis=1)


STOP_LINE_HALF_M = 2.0
"""A stop line drawn at a stop point runs this far to either side of the lane's centre (m)."""


def stop_line_at(point: np.ndarray, heading: float, half_m: float = STOP_LINE_HALF_M) -> np.ndarray:
    """A stop line across a lane: (2, 2) world points ``half_m`` either side of ``point`` (2,) m, perpendicular to
    the lane's ``heading`` (rad) there. Both adapters draw a light's (and a stop sign's) line this way where the
    map gives only a point."""
    across = np.array([-math.sin(heading), math.cos(heading)])
    point = np.asarray(point, dtype=np.float64)[:2]
    return np.stack([point - across * half_m, point + across * half_m])


class StopLines:
    """Stop lines, (L, 2, 2) world m, with a grid over their centres so that a frame reads the lines around the
    ego, not a city's every line; ``base``: a map's lines (their grid built once for all its logs) that these
    add to (a log's own lines).

    ``around`` keeps every line that could reach within ``reach`` of a point (its centre within ``reach`` plus
    the longest line's half-length): a superset of what a window and a corridor of that size accept, so the
    targets equal those of a scan over all lines (tested). Small sets skip the grid.
    """

    CELL_M = 50.0
    GRID_FROM = 64

    def __init__(self, lines, base: StopLines | None = None):
        self.lines = np.asarray(lines, dtype=np.float64).reshape(-1, 2, 2)
        self.base = base
        self.centres = self.lines.mean(axis=1)
        self.half = float((np.linalg.norm(self.lines[:, 1] - self.lines[:, 0], axis=1) / 2).max(initial=0.0))
        self._cells: dict[tuple[int, int], np.ndarray] | None = None

    def __len__(self) -> int:
        return len(self.lines) + (len(self.base) if self.base is not None else 0)

    def build(self) -> StopLines:
        """Build the grid now (a map's, with the map) rather than at the first lookup; returns self."""
        if self._cells is None and len(self.lines) >= self.GRID_FROM:
            keys = np.floor(self.centres / self.CELL_M).astype(np.int64)
            cells: dict[tuple[int, int], list[int]] = {}
            for i, key in enumerate(map(tuple, keys.tolist())):
                cells.setdefault(key, []).append(i)
            self._cells = {k: np.asarray(v) for k, v in cells.items()}
        return self

    def around(self, xy: np.ndarray, reach: float) -> np.ndarray:
        """The lines (K, 2, 2) whose centre lies within ``reach`` + the longest half-length of ``xy`` (2,) m: the
        base's, then these."""
        xy = np.asarray(xy, dtype=np.float64)[:2]
        radius = reach + self.half
        if len(self.lines) < self.GRID_FROM:
            mine = self.lines[np.linalg.norm(self.centres - xy, axis=1) <= radius]
        else:
            self.build()
            cx, cy = (int(v) for v in np.floor(xy / self.CELL_M))
            span = int(math.ceil(radius / self.CELL_M))
            found = [self._cells[(cx + dx, cy + dy)] for dx in range(-span, span + 1)
                     for dy in range(-span, span + 1) if (cx + dx, cy + dy) in self._cells]
            index = np.sort(np.concatenate(found)) if found else np.zeros(0, dtype=np.int64)
            mine = self.lines[index[np.linalg.norm(self.centres[index] - xy, axis=1) <= radius]]
        if self.base is None:
            return mine
        return np.concatenate([self.base.around(xy, reach), mine])


def to_ego_frame(points: np.ndarray, origin: np.ndarray, heading: float) -> np.ndarray:
    c, s = math.cos(heading), math.sin(heading)
    d = np.asarray(points, dtype=np.float64)[..., :2] - origin[:2]
    return np.stack([d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c], axis=-1)


def resample_polyline(path: np.ndarray, spacing: float, count: int) -> np.ndarray:
    """Points every ``spacing`` m along a polyline (N, 2), extended straight past its end."""
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-6])
    path = path[keep]
    if len(path) < 2:
        path = np.stack([path[0], path[0] + np.array([1.0, 0.0])])
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    direction = path[-1] - path[-2]
    direction = direction / max(np.linalg.norm(direction), 1e-9)
    targets = spacing * np.arange(count)
    out = np.stack([np.interp(targets, cum, path[:, 0]), np.interp(targets, cum, path[:, 1])], axis=-1)
    beyond = targets > cum[-1]
    out[beyond] = path[-1] + (targets[beyond] - cum[-1])[:, None] * direction
    return out


class Lanes:
    """A map's lanes: centreline polylines (world, (N, 2) m) by lane id, and each lane's exit (successor) ids.

    Args:
        polylines: lane id -> (N >= 2, 2) centreline points in driving order.
        exits: lane id -> successor lane ids.
    """

    def __init__(self, polylines: dict[str, np.ndarray], exits: dict[str, list[str]]):
        self.polylines = {str(k): np.asarray(v, dtype=np.float64)[:, :2] for k, v in polylines.items()
                          if len(v) >= 2}
        self.exits = {str(k): [str(e) for e in exits.get(k, [])] for k in polylines}
        self._cells: dict[tuple[int, int], list[int]] | None = None

    def _near(self, xy: np.ndarray) -> list[str]:
        """The lanes with a point within LANE_MATCH_M of ``xy``, and perhaps a few more, in map order: a grid of
        LANE_MATCH_M cells over every lane point, built once, so a lookup reads the 3 x 3 cells around ``xy``
        whatever the map's size, where a scan over a city's lanes grew with it."""
        self.build_index()
        cx, cy = (int(v) for v in np.floor(np.asarray(xy[:2], dtype=np.float64) / LANE_MATCH_M))
        found = {o for dx in (-1, 0, 1) for dy in (-1, 0, 1) for o in self._cells.get((cx + dx, cy + dy), ())}
        return [self._ids[o] for o in sorted(found)]

    def build_index(self) -> Lanes:
        """Build the lookup grid now (with the map) rather than at the first lookup; returns self."""
        if self._cells is None:
            cells: dict[tuple[int, int], set[int]] = {}
            for order, poly in enumerate(self.polylines.values()):
                for key in set(map(tuple, np.floor(poly / LANE_MATCH_M).astype(np.int64).tolist())):
                    cells.setdefault(key, set()).add(order)
            self._cells = {k: sorted(v) for k, v in cells.items()}
            self._ids = list(self.polylines)
        return self

    @classmethod
    def from_scenarionet(cls, map_features: dict) -> Lanes:
        """The lanes of a ScenarioNet scenario's ``map_features`` (features whose type starts with LANE)."""
        polylines, exits = {}, {}
        for fid, feat in map_features.items():
            if str(feat.get("type", "")).startswith("LANE") and "polyline" in feat:
                poly = np.asarray(feat["polyline"], dtype=np.float64)[:, :2]
                if len(poly) >= 2:
                    polylines[str(fid)] = poly
                    exits[str(fid)] = [str(e) for e in feat.get("exit_lanes", [])]
        return cls(polylines, exits)

    def _matches(self, xy: np.ndarray, heading: float, any_heading: bool) -> list[tuple[str, int, float]]:
        """(lane id, nearest point index, its distance m) of each lane in reach (a point within LANE_MATCH_M)
        whose direction there matches ``heading`` within LANE_MATCH_DEG (``any_heading``: any), in map order."""
        out = []
        for fid in self._near(xy):
            poly = self.polylines[fid]
            d = np.linalg.norm(poly - xy, axis=1)
            i = int(d.argmin())
            if d[i] >= LANE_MATCH_M:
                continue
            j = min(i + 1, len(poly) - 1)
            k = max(j - 1, 0)
            direction = poly[j] - poly[k]
            lane_heading = math.atan2(direction[1], direction[0])
            diff = abs(math.degrees(math.atan2(math.sin(lane_heading - heading), math.cos(lane_heading - heading))))
            if any_heading or diff <= LANE_MATCH_DEG:
                out.append((fid, i, float(d[i])))
        return out

    def locate(self, xy: np.ndarray, heading: float, any_heading: bool = False) -> tuple[str, int] | None:
        """(lane id, point index) of the nearest lane point within LANE_MATCH_M whose direction matches
        ``heading`` (rad) within LANE_MATCH_DEG (``any_heading``: in any direction); the first in map order
        among equals."""
        matches = self._matches(xy, heading, any_heading)
        if not matches:
            return None
        fid, i, _ = min(matches, key=lambda m: m[2])
        return fid, i

    def locate_driven(self, xy: np.ndarray, heading: float, driven: np.ndarray) -> tuple[str, int] | None:
        """The lane the log drives at ``xy``: of the lanes ``locate`` accepts, the one whose route stays nearest
        the driven path ``driven`` ((N, 2) world positions from ``xy`` on) over its next ``DRIVEN_MATCH_M``.

        Just past a fork both branches lie within reach, and the nearest point can be the branch the log does
        not take; the route built from it then runs off by up to the branch's length. The nearest point still
        wins unless another lane follows the driven path better by more than ``DRIVEN_TIE_M`` (parallel lanes
        of one road, a lane and its continuation), and whenever the log barely moves."""
        matches = self._matches(xy, heading, any_heading=False)
        if not matches:
            return None
        nearest = min(matches, key=lambda m: m[2])
        ahead = first_metres(np.asarray(driven, dtype=np.float64), DRIVEN_MATCH_M)
        if len(matches) == 1 or len(ahead) < 2 or np.linalg.norm(ahead[-1] - ahead[0]) < LANE_MATCH_M:
            return nearest[0], nearest[1]
        ahead = ahead[:: max(1, len(ahead) // 30)]  # about 1 m apart at most: the score needs no more
        reach = DRIVEN_MATCH_M * 1.5
        scores = {(fid, i): float(distances_to_path(ahead, first_metres(self.route((fid, i), driven, reach)[0],
                                                                    reach + LANE_MATCH_M)).mean())
                  for fid, i, _ in matches}
        best = min(scores, key=scores.get)
        return (nearest[0], nearest[1]) if scores[nearest[:2]] <= scores[best] + DRIVEN_TIE_M else best

    def heading_at(self, fid: str, xy: np.ndarray) -> float:
        poly = self.polylines[fid]
        i = int(np.linalg.norm(poly - xy, axis=1).argmin())
        j, k = min(i + 1, len(poly) - 1), max(min(i + 1, len(poly) - 1) - 1, 0)
        d = poly[j] - poly[k]
        return math.atan2(d[1], d[0])

    @staticmethod
    def _turn(lane: np.ndarray, exit_lane: np.ndarray) -> float:
        """|heading change| (rad) from a lane's last segment to an exit's first 30 m."""
        a = lane[-1] - lane[-2]
        far = exit_lane[min(len(exit_lane) - 1, int(np.searchsorted(np.concatenate([[0.0], np.cumsum(
            np.linalg.norm(np.diff(exit_lane, axis=0), axis=1))]), 30.0)))] - exit_lane[0]
        return abs(math.atan2(a[0] * far[1] - a[1] * far[0], a[0] * far[0] + a[1] * far[1]))

    @staticmethod
    def _divergence(lane: np.ndarray, driven: np.ndarray, near: float = 5.0, far: float = 30.0) -> float:
        """How far a lane's stretch from ``near`` to ``far`` metres after its start strays from the driven path:
        the mean distance of those lane points to the nearest driven position (m). Every exit of a fork starts
        at the fork, so their nearest points tie; their stretches beyond it tell them apart."""
        along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(lane, axis=0), axis=1))])
        stretch = lane[(along >= near) & (along <= far)]
        stretch = stretch if len(stretch) else lane[-1:]
        return float(np.linalg.norm(stretch[:, None] - driven[None], axis=-1).min(axis=1).mean())

    def route(self, start: tuple[str, int], driven: np.ndarray, length: float) -> tuple[np.ndarray, list[str]]:
        """Lane-graph path from ``start`` (world, (N, 2)) and its lane ids; forks follow ``driven``."""
        fid, i = start
        pieces, lanes, total = [self.polylines[fid][i:]], [fid], 0.0
        total += float(np.linalg.norm(np.diff(pieces[0], axis=0), axis=1).sum())
        while total < length:
            exits = [e for e in self.exits.get(fid, []) if e in self.polylines]
            if not exits:
                break
            if len(exits) > 1 and len(driven):
                fork = self.polylines[exits[0]][0]
                if float(np.linalg.norm(driven - fork, axis=1).min()) <= FORK_REACHED_M:
                    fid = min(exits, key=lambda e: self._divergence(self.polylines[e], driven))
                else:  # the log never reaches the fork: carry on as straight as the map allows
                    fid = min(exits, key=lambda e, here=self.polylines[fid]: self._turn(here, self.polylines[e]))
            else:
                fid = exits[0]
            if fid in lanes:
                break
            lanes.append(fid)
            pieces.append(self.polylines[fid])
            total += float(np.linalg.norm(np.diff(self.polylines[fid], axis=0), axis=1).sum())
        return np.concatenate(pieces), lanes


def route_turn_deg(route: np.ndarray, within: float = 40.0) -> float:
    """Heading change (deg) of an ego-frame route over its first ``within`` metres."""
    n = max(2, int(within / ROUTE_SPACING_M) + 1)
    d = route[n - 1] - route[n - 2]
    return math.degrees(math.atan2(d[1], d[0]))




def arc_position(path: np.ndarray, point: np.ndarray) -> tuple[float, float]:
    """Where ``point`` (2,) projects onto the polyline ``path`` (N, 2): (signed arc length from the path's
    start, m; distance from the path, m). Before the start or past the end the first or last segment is
    extended, so a point behind the start gets a negative arc length."""
    path = np.asarray(path, dtype=np.float64)
    seg = np.diff(path, axis=0)
    length = np.linalg.norm(seg, axis=1)
    keep = length > 1e-9
    if not keep.any():  # a path of one point (a parked ego's driven path): no direction to measure along
        return 0.0, float(np.linalg.norm(np.asarray(point, dtype=np.float64) - path[0]))
    starts, seg, length = path[:-1][keep], seg[keep], length[keep]
    cum = np.concatenate([[0.0], np.cumsum(length)])
    t = np.einsum("ij,ij->i", np.asarray(point, dtype=np.float64) - starts, seg) / length**2
    low = np.zeros_like(t)
    high = np.ones_like(t)
    low[0], high[-1] = -np.inf, np.inf
    t = np.clip(t, low, high)
    foot = starts + t[:, None] * seg
    dist = np.linalg.norm(foot - point, axis=1)
    j = int(dist.argmin())
    return float(cum[j] + t[j] * length[j]), float(dist[j])
