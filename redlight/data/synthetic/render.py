"""Front-camera frames of the synthetic world: a pinhole view of road, lane lines, stop lines, lights and
vehicles.

The light's colour exists only here, in the pixels: no non-image input carries it. The camera sits 1.5 m up
with a level horizon and a 60 deg horizontal field of view; the focal length scales with the width, so a
480x960 frame shows the same scene as the 64x128 default, only sharper. Signal heads have three lamps (red,
amber, green from the top); the primary head stands on the far side of the intersection, over the ego lane.
``render_frame(..., swap=i)`` draws intersection i's light with its colour swapped (red or amber <-> green),
the counterfactual frames of the probe; nothing else in the image changes.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from redlight.data.synthetic.world import (
    PHASE_AMBER,
    PHASE_GREEN,
    PHASE_RED,
    VEHICLE_LENGTH_M,
    Sequence,
    WorldConfig,
    _to_ego,
    stop_line_segments,
)
from redlight.kinematics import DT

CAMERA_HEIGHT_M = 1.5
HORIZONTAL_FOV_DEG = 60.0
ROAD_HALF_WIDTH_M = 5.25
LANE_HALF_WIDTH_M = 1.75
LIGHT_HEIGHT_M = 5.0
CROSS_LIGHT_LATERAL_M = -9.0

SKY = np.array([135, 170, 210], np.uint8)
GROUND = np.array([105, 100, 80], np.uint8)
ASPHALT = np.array([60, 60, 64], np.uint8)
PAINT = np.array([235, 235, 235], np.uint8)
VEHICLE = np.array([40, 70, 160], np.uint8)
HOUSING = np.array([20, 20, 20], np.uint8)
LAMP = {PHASE_RED: np.array([235, 30, 30], np.uint8), PHASE_AMBER: np.array([245, 175, 20], np.uint8),
        PHASE_GREEN: np.array([30, 225, 70], np.uint8)}
LAMP_ORDER = (PHASE_RED, PHASE_AMBER, PHASE_GREEN)
"""Lamps from the top of the head down."""
LAMP_OFF = np.array([70, 70, 70], np.uint8)
SWAPPED = {PHASE_RED: PHASE_GREEN, PHASE_AMBER: PHASE_GREEN, PHASE_GREEN: PHASE_RED, None: None}
"""The counterfactual colour: red and amber (both ``tl_state`` red) become green, green becomes red."""
HEAD_HALF_HEIGHT_M = 0.55
"""A three-lamp head of 30 cm lenses is about 1.1 m tall and 0.6 m wide; it is drawn at least 3 lamps tall."""
HEAD_HALF_WIDTH_M = 0.3


@lru_cache(maxsize=8)
def _camera(height: int, width: int):
    f = (width / 2.0) / math.tan(math.radians(HORIZONTAL_FOV_DEG / 2.0))
    cx, cy = width / 2.0, height / 2.0
    rows = np.arange(int(cy), height) + 0.5 - cy
    forward = CAMERA_HEIGHT_M * f / rows  # metres ahead for each ground row
    cols = np.arange(width) + 0.5 - cx
    lateral = -cols[None, :] * forward[:, None] / f  # metres left, (rows, width)
    return f, cx, cy, int(cy), forward, lateral


def _project(x: float, y: float, z: float, f: float, cx: float, cy: float) -> tuple[float, float]:
    return cx - f * y / x, cy - f * (z - CAMERA_HEIGHT_M) / x


def _pixel_box(u0: float, u1: float, v0: float, v1: float, min_px: int) -> tuple[float, float, float, float]:
    """A box widened about its centre to at least ``min_px`` pixels in each direction."""
    if u1 - u0 < min_px:
        mid = 0.5 * (u0 + u1)
        u0, u1 = mid - min_px / 2.0, mid + min_px / 2.0
    if v1 - v0 < min_px:
        mid = 0.5 * (v0 + v1)
        v0, v1 = mid - min_px / 2.0, mid + min_px / 2.0
    return u0, u1, v0, v1


def _clip(box, h: int, w: int) -> tuple[int, int, int, int]:
    u0, u1, v0, v1 = box
    return max(int(round(u0)), 0), min(int(round(u1)), w), max(int(round(v0)), 0), min(int(round(v1)), h)


def _fill(img: np.ndarray, u0: float, u1: float, v0: float, v1: float, color: np.ndarray, min_px: int = 1):
    a, b, c, d = _clip(_pixel_box(u0, u1, v0, v1, min_px), *img.shape[:2])
    if a < b and c < d:
        img[c:d, a:b] = color


def _lamp_boxes(pos, f, cx, cy, min_lamp_px: int):
    """Pixel boxes (u0, u1, v0, v1) of a head's housing and its three lamps (LAMP_ORDER), or None when the
    head is less than 3 m ahead."""
    x, y = pos
    if x < 3.0:
        return None
    u0, v0 = _project(x, y + HEAD_HALF_WIDTH_M, LIGHT_HEIGHT_M + HEAD_HALF_HEIGHT_M, f, cx, cy)
    u1, v1 = _project(x, y - HEAD_HALF_WIDTH_M, LIGHT_HEIGHT_M - HEAD_HALF_HEIGHT_M, f, cx, cy)
    housing = _pixel_box(u0, u1, v0, v1, 3 * min_lamp_px)
    hu0, hu1, hv0, hv1 = housing
    third = (hv1 - hv0) / 3.0
    lamps = [_pixel_box(hu0, hu1, hv0 + k * third, hv0 + (k + 1) * third, min_lamp_px) for k in range(3)]
    return housing, lamps


def _draw_light(img, pos, phase: int | None, f, cx, cy, min_lamp_px: int):
    boxes = _lamp_boxes(pos, f, cx, cy, min_lamp_px)
    if boxes is None:
        return
    housing, lamps = boxes
    _fill(img, *housing, HOUSING)
    for lamp_phase, box in zip(LAMP_ORDER, lamps):
        _fill(img, *box, LAMP[lamp_phase] if phase == lamp_phase else LAMP_OFF)


def _camera_pose(seq: Sequence, t: int):
    origin, heading, _ = seq.road.at(seq.ego_s[t])
    return origin, heading


def signal_head_position(seq: Sequence, index: int) -> np.ndarray:
    """World-frame (x, y) of intersection ``index``'s primary head: ``signal_offset`` past the line, over
    the ego lane (the road is straight there, see ``WorldConfig.approach_straight_m``)."""
    inter = seq.intersections[index]
    return seq.road.at(inter.s_line + inter.signal_offset)[0]


def lamp_in_view(seq: Sequence, t: int, index: int, config: WorldConfig) -> bool:
    """Whether all three lamps of intersection ``index``'s head (so the lit one, and the one a swapped frame
    lights) have at least one pixel inside the frame rendered at step t."""
    height, width = config.image_height, config.image_width
    f, cx, cy, *_ = _camera(height, width)
    origin, heading = _camera_pose(seq, t)
    pos = _to_ego(signal_head_position(seq, index)[None], origin, heading)[0]
    boxes = _lamp_boxes(pos, f, cx, cy, max(1, width // 64))
    if boxes is None:
        return False
    for box in boxes[1]:
        a, b, c, d = _clip(box, height, width)
        if not (a < b and c < d):
            return False
    return True


def render_frame(seq: Sequence, t: int, config: WorldConfig, swap: int | None = None) -> np.ndarray:
    """Render the ego camera at step t of the log. Returns (3, H, W) uint8.

    Args:
        swap: index of an intersection whose light is drawn with its colour swapped (``SWAPPED``).
    """
    s_ego = seq.ego_s[t]
    origin, heading, _ = seq.road.at(s_ego)
    others = [other_s[t] for other_s, valid in zip(seq.others_s, seq.others_valid) if valid[t]]
    return render_view(seq, config, t * DT, s_ego, origin, heading, others, swap)


def render_view(seq: Sequence, config: WorldConfig, time_s: float, s_ego: float, origin: np.ndarray,
                heading: float, others: list[float], swap: int | None = None) -> np.ndarray:
    """Render the ego camera from any pose: world position ``origin`` (2,) m and ``heading`` rad, which
    projects onto the road at arc length ``s_ego`` (m), at time ``time_s`` (s, the lights' phases), with
    other vehicles at arc lengths ``others`` (m, their fronts, on the centreline; each is drawn at its rear).
    Returns (3, H, W) uint8.

    ``render_frame`` is this at the logged pose; the closed loop calls it at the ego's driven pose.
    """
    height, width = config.image_height, config.image_width
    f, cx, cy, horizon, forward, lateral = _camera(height, width)
    min_lamp_px = max(1, width // 64)
    img = np.empty((height, width, 3), np.uint8)
    img[:horizon] = SKY

    centre_s = s_ego + np.arange(-5.0, 130.0, 1.0)
    centre = _to_ego(seq.road.at(centre_s)[0], origin, heading)
    cx_line = np.maximum.accumulate(centre[:, 0])
    y_centre = np.interp(forward, cx_line, centre[:, 1])
    off = lateral - y_centre[:, None]
    ground = np.empty((len(forward), width, 3), np.uint8)
    ground[:] = GROUND
    ground[np.abs(off) < ROAD_HALF_WIDTH_M] = ASPHALT
    dashes = ((forward % 6.0) < 3.0)[:, None]
    ground[(np.abs(np.abs(off) - LANE_HALF_WIDTH_M) < 0.12) & dashes] = PAINT
    ground[np.abs(np.abs(off) - ROAD_HALF_WIDTH_M) < 0.15] = PAINT

    gx = np.broadcast_to(forward[:, None], lateral.shape)
    time = time_s
    lights = []
    for index, inter in enumerate(seq.intersections):
        to_line = inter.s_line - s_ego
        if to_line < -15.0 - inter.signal_offset or to_line > 130.0:
            continue
        for line in stop_line_segments(seq, inter, None, config):
            p = _to_ego(line.points, origin, heading)
            c = 0.5 * (p[0] + p[1])
            d = p[1] - p[0]
            half = 0.5 * float(np.hypot(*d))
            d = d / (2 * half)
            along = (gx - c[0]) * d[0] + (lateral - c[1]) * d[1]
            across = -(gx - c[0]) * d[1] + (lateral - c[1]) * d[0]
            ground[(np.abs(across) < 0.3) & (np.abs(along) < half)] = PAINT
        if to_line <= config.light_range_m:
            phase = inter.phase(time)
            if index == swap:
                phase = SWAPPED[phase]
            ego_light = _to_ego(signal_head_position(seq, index)[None], origin, heading)[0]
            lights.append((ego_light, phase))
            if inter.cross_light and to_line >= -3.0:
                base, head_l, _ = seq.road.at(inter.s_line + 2.0)
                normal = np.array([-math.sin(head_l), math.cos(head_l)])
                cross = _to_ego((base + normal * CROSS_LIGHT_LATERAL_M)[None], origin, heading)[0]
                cross_phase = PHASE_GREEN if inter.phase(time) in (PHASE_RED, None) else PHASE_RED
                lights.append((cross, cross_phase))
    img[horizon:] = ground

    for other_s in others:
        # The camera sees a vehicle's rear, VEHICLE_LENGTH_M behind the front its arc length locates.
        p = _to_ego(seq.road.at(other_s - VEHICLE_LENGTH_M)[0][None], origin, heading)[0]
        if not 2.0 < p[0] < 110.0:
            continue
        u0, v0 = _project(p[0], p[1] + 0.9, 1.5, f, cx, cy)
        u1, v1 = _project(p[0], p[1] - 0.9, 0.0, f, cx, cy)
        _fill(img, u0, u1, v0, v1, VEHICLE)

    for pos, phase in sorted(lights, key=lambda item: -item[0][0]):
        _draw_light(img, pos, phase, f, cx, cy, min_lamp_px)
    return np.ascontiguousarray(img.transpose(2, 0, 1))
