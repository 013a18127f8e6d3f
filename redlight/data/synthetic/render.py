"""Front-camera frames of the synthetic world: a pinhole view of road, lane lines, stop lines, lights and
vehicles.

The light's colour exists only here, in the pixels: no non-image input carries it. The camera sits 1.5 m up
with a level horizon and a 60 deg horizontal field of view; the focal length scales with the width, so a
480x960 frame shows the same scene as the 64x128 default, only sharper.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from redlight.data.schema import TL_GREEN, TL_RED
from redlight.data.synthetic.world import Sequence, WorldConfig, _to_ego, stop_line_segments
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
LAMP = {TL_RED: np.array([235, 30, 30], np.uint8), TL_GREEN: np.array([30, 225, 70], np.uint8)}
LAMP_OFF = np.array([70, 70, 70], np.uint8)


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


def _fill(img: np.ndarray, u0: float, u1: float, v0: float, v1: float, color: np.ndarray, min_px: int = 1):
    h, w = img.shape[:2]
    if u1 - u0 < min_px:
        mid = 0.5 * (u0 + u1)
        u0, u1 = mid - min_px / 2.0, mid + min_px / 2.0
    if v1 - v0 < min_px:
        mid = 0.5 * (v0 + v1)
        v0, v1 = mid - min_px / 2.0, mid + min_px / 2.0
    a, b = max(int(round(u0)), 0), min(int(round(u1)), w)
    c, d = max(int(round(v0)), 0), min(int(round(v1)), h)
    if a < b and c < d:
        img[c:d, a:b] = color


def _draw_light(img, pos, state: int, f, cx, cy, min_lamp_px: int):
    x, y = pos
    if x < 3.0:
        return
    u0, v0 = _project(x, y + 0.4, LIGHT_HEIGHT_M + 0.8, f, cx, cy)
    u1, v1 = _project(x, y - 0.4, LIGHT_HEIGHT_M - 0.8, f, cx, cy)
    _fill(img, u0, u1, v0, v1, HOUSING, min_px=2 * min_lamp_px)
    vm = 0.5 * (v0 + v1)
    top = LAMP[TL_RED] if state == TL_RED else LAMP_OFF
    bottom = LAMP[TL_GREEN] if state == TL_GREEN else LAMP_OFF
    _fill(img, u0, u1, min(v0, vm - min_lamp_px), vm, top, min_px=min_lamp_px)
    _fill(img, u0, u1, vm, max(v1, vm + min_lamp_px), bottom, min_px=min_lamp_px)


def render_frame(seq: Sequence, t: int, config: WorldConfig) -> np.ndarray:
    """Render the ego camera at step t. Returns (3, H, W) uint8."""
    height, width = config.image_height, config.image_width
    f, cx, cy, horizon, forward, lateral = _camera(height, width)
    min_lamp_px = max(1, width // 64)
    img = np.empty((height, width, 3), np.uint8)
    img[:horizon] = SKY
    s_ego = seq.ego_s[t]
    origin, heading, _ = seq.road.at(s_ego)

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
    time = t * DT
    lights = []
    for inter in seq.intersections:
        to_line = inter.s_line - s_ego
        if to_line < -15.0 or to_line > 130.0:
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
        if -3.0 <= to_line <= config.light_range_m:
            base, head_l, _ = seq.road.at(inter.s_line + 2.0)
            ego_light = _to_ego(base[None], origin, heading)[0]
            lights.append((ego_light, inter.state(time)))
            if inter.cross_light:
                normal = np.array([-math.sin(head_l), math.cos(head_l)])
                cross = _to_ego((base + normal * CROSS_LIGHT_LATERAL_M)[None], origin, heading)[0]
                lights.append((cross, inter.cross_state(time)))
    img[horizon:] = ground

    for other_s, valid in zip(seq.others_s, seq.others_valid):
        if not valid[t]:
            continue
        p = _to_ego(seq.road.at(other_s[t])[0][None], origin, heading)[0]
        if not 2.0 < p[0] < 110.0:
            continue
        u0, v0 = _project(p[0], p[1] + 0.9, 1.5, f, cx, cy)
        u1, v1 = _project(p[0], p[1] - 0.9, 0.0, f, cx, cy)
        _fill(img, u0, u1, v0, v1, VEHICLE)

    for pos, state in sorted(lights, key=lambda item: -item[0][0]):
        _draw_light(img, pos, state, f, cx, cy, min_lamp_px)
    return np.ascontiguousarray(img.transpose(2, 0, 1))
