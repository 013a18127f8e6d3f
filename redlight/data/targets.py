"""Perception outputs turned into the aux targets: the resolved ego-relevant light and the stop-line fields.

The synthetic world and every real-log adapter call this one builder, so the target rules (corridor,
angle, distance cap) are defined once.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from torch import Tensor

from redlight.data.schema import TL_GREEN, TL_NONE, TL_RED
from redlight.errors import ConfigError


@dataclass(frozen=True)
class TargetConfig:
    """Rules that turn perception into targets.

    Attributes:
        corridor_half_width: a stop line counts only if it comes within this lateral distance of the ego
            x-axis (m; paper: 6 m).
        max_angle_deg: ...and its forward normal lies within this angle of the ego x-axis (deg; paper: 30).
        cap_distance: the capped-presence target needs 0 <= rho <= this (m; paper: 40). Also the scale of the
            normalised distance target rho / cap_distance.
    """

    corridor_half_width: float = 6.0
    max_angle_deg: float = 30.0
    cap_distance: float = 40.0


@dataclass(frozen=True)
class PerceptionWindow:
    """What perception sees of the lights and stop lines around the ego: one window for the synthetic world and
    both real-log adapters, so the same scene gives the same targets from any source.

    Distances are along the ego's route (the world's road; a log's lane-graph route), positive ahead, from the
    contract's ego reference point (the rear axle, ``redlight.data.ego_reference``).

    Attributes:
        light_behind_m, light_ahead_m: a light is perceived while its stop point lies between this far behind
            and this far ahead (m): a light just passed still governs the junction, and 110 m is where a
            480x960 front camera still resolves a lamp.
        light_lateral_m: a light on a lane off the route counts as seen (``tl_any_raw``) only if its stop point
            lies within this of the route (m).
        line_behind_m, line_ahead_m: a stop line is perceived from this far behind to this far ahead (m; for a
            log, the line centre's distance ahead in the ego frame). Lines are painted on the road, so they are
            seen nearer than lamps.
    """

    light_behind_m: float = 3.0
    light_ahead_m: float = 110.0
    light_lateral_m: float = 40.0
    line_behind_m: float = 10.0
    line_ahead_m: float = 60.0

    def sees_light(self, ahead_m: float) -> bool:
        """A light whose stop point is ``ahead_m`` along the route (m; negative: passed) is in the window."""
        return -self.light_behind_m <= ahead_m <= self.light_ahead_m

    def sees_line(self, ahead_m) -> bool | np.ndarray:
        """A stop line ``ahead_m`` ahead (m; a float or an array) is in the window."""
        return (ahead_m >= -self.line_behind_m) & (ahead_m <= self.line_ahead_m)


@dataclass(frozen=True)
class LightObservation:
    """One perceived traffic light. ``state`` is TL_NONE when perception could not resolve its colour;
    ``amber``: a light whose red ``state`` is amber (YELLOW, CAUTION), which the contract's ``tl_state`` folds
    into red."""

    state: int
    ego_relevant: bool
    distance: float = 0.0
    amber: bool = False


@dataclass(frozen=True)
class RoadLine:
    """One perceived road line: an (N, 2) polyline in the ego frame (m) and its type ('solid', 'dashed', ...)."""

    points: np.ndarray
    kind: str


def resolve_traffic_light(lights: Sequence[LightObservation]) -> tuple[int, bool, bool]:
    """``(tl_state, tl_any_raw, tl_ego_relevant_raw)`` from the perceived lights.

    ``tl_state`` is the state of the nearest ego-relevant light whose colour is resolved, else TL_NONE.
    """
    nearest = _nearest_resolved(lights)
    state = nearest.state if nearest is not None else TL_NONE
    return state, len(lights) > 0, any(light.ego_relevant for light in lights)


def _nearest_resolved(lights: Sequence[LightObservation]) -> LightObservation | None:
    """The nearest ego-relevant light whose colour is resolved (the one ``tl_state`` reports), or None."""
    resolved = [light for light in lights if light.ego_relevant and light.state in (TL_GREEN, TL_RED)]
    return min(resolved, key=lambda x: x.distance) if resolved else None


def resolved_amber(lights: Sequence[LightObservation]) -> bool:
    """``tl_amber``: the light ``tl_state`` reports is red because it is amber."""
    nearest = _nearest_resolved(lights)
    return nearest is not None and nearest.state == TL_RED and nearest.amber


def _line_geometry(points: np.ndarray) -> tuple[float, float, float] | None:
    """(rho, phi, lateral offset) of a straight line through the polyline's end points, or None if degenerate."""
    p0, p1 = np.asarray(points[0], dtype=np.float64), np.asarray(points[-1], dtype=np.float64)
    d = p1 - p0
    length = float(np.hypot(*d))
    if length < 1e-6 or abs(d[1]) < 1e-9:
        return None
    d = d / length
    normal = np.array([d[1], -d[0]])
    if normal[0] < 0:
        normal = -normal
    phi = math.atan2(normal[1], normal[0])
    rho = float(p0[0] - p0[1] * d[0] / d[1])
    ys = np.asarray(points, dtype=np.float64)[:, 1]
    lateral = 0.0 if ys.min() <= 0.0 <= ys.max() else float(np.abs(ys).min())
    return rho, phi, lateral


def stop_line_fields(lines: Sequence[RoadLine], config: TargetConfig = TargetConfig()):
    """The contract's stop-line fields from perceived road lines.

    Candidates are solid lines within ``corridor_half_width`` of the ego x-axis whose forward normal is
    within ``max_angle_deg`` of it. The nearest candidate ahead (smallest rho >= 0) wins; with none ahead,
    the nearest behind.

    Returns:
        ``(stop_line_present, stop_line_rho, stop_line_sincos)``: bool, float metres, (2,) float32. With no
        line: (False, 0.0, (0, 1)).
    """
    max_angle = math.radians(config.max_angle_deg)
    candidates = []
    for line in lines:
        if line.kind != "solid":
            continue
        geom = _line_geometry(line.points)
        if geom is None:
            continue
        rho, phi, lateral = geom
        if lateral <= config.corridor_half_width and abs(phi) <= max_angle:
            candidates.append((rho, phi))
    if not candidates:
        return False, 0.0, np.array([0.0, 1.0], dtype=np.float32)
    ahead = [c for c in candidates if c[0] >= 0.0]
    rho, phi = min(ahead) if ahead else max(candidates)
    return True, float(rho), np.array([math.sin(phi), math.cos(phi)], dtype=np.float32)


def recorded_target_rules(manifest: dict) -> TargetConfig | None:
    """The target rules a dataset was made with, as its manifest records them (``generator.targets``, or the
    synthetic world's ``generator.config.targets``); None for a manifest that predates the record."""
    generator = manifest.get("generator") or {}
    rules = generator.get("targets") or (generator.get("config") or {}).get("targets")
    return None if rules is None else TargetConfig(**rules)


def check_target_rules(configured: dict[str, TargetConfig], recorded: TargetConfig | None, source: str) -> None:
    """Every configured copy of the target rules (by config key) must equal the dataset's record.

    Raises:
        ConfigError: naming the key, both values and the manifest, for the first disagreement.
    """
    if recorded is None:
        return
    for key, rules in configured.items():
        for name in ("corridor_half_width", "max_angle_deg", "cap_distance"):
            mine, theirs = getattr(rules, name), getattr(recorded, name)
            if float(mine) != float(theirs):
                raise ConfigError(f"{key}.{name}={mine} disagrees with the dataset's {name}={theirs} (recorded in "
                                  f"{source}); the targets were built with the dataset's rules, so set {key}."
                                  f"{name}: {theirs} or regenerate the data")


def capped_stop_line(present: Tensor, rho: Tensor, config: TargetConfig = TargetConfig()) -> Tensor:
    """The capped-presence target: present and 0 <= rho <= cap_distance. (B,) bool."""
    return present.bool() & (rho >= 0.0) & (rho <= config.cap_distance)


def crosses_stop_line(points: Tensor, rho: Tensor, sincos: Tensor) -> Tensor:
    """Whether each point has crossed the stop line: (p - (rho, 0)) · (cos phi, sin phi) > 0.

    Args:
        points: (B, T, 2) positions in metres.
        rho: (B,) metres. sincos: (B, 2) (sin phi, cos phi).

    Returns:
        (B, T) bool.
    """
    return signed_distance_past_line(points, rho, sincos) > 0.0


def signed_distance_past_line(points: Tensor, rho: Tensor, sincos: Tensor) -> Tensor:
    """(p - (rho, 0)) · (cos phi, sin phi): metres past the line (negative before it). (B, T)."""
    cos, sin = sincos[:, 1:2], sincos[:, 0:1]
    return (points[..., 0] - rho[:, None]) * cos + points[..., 1] * sin


def tl_presence(tl_state: Tensor) -> Tensor:
    """A resolved light is present: (B,) bool."""
    return tl_state != TL_NONE


def tl_is_red(tl_state: Tensor) -> Tensor:
    """Colour target (1 = red, 0 = green); meaningful only where a light is present. (B,) float."""
    return (tl_state == TL_RED).float()



def perception_targets(lights: Sequence[LightObservation], lines: Sequence[RoadLine],
                       config: TargetConfig = TargetConfig()) -> dict:
    """All target fields of the contract from perception: the resolved light, the raw flags and the stop line."""
    tl_state, tl_any, tl_relevant = resolve_traffic_light(lights)
    present, rho, sincos = stop_line_fields(lines, config)
    return {"tl_state": tl_state, "tl_amber": resolved_amber(lights), "tl_any_raw": tl_any,
            "tl_ego_relevant_raw": tl_relevant, "stop_line_present": present, "stop_line_rho": rho,
            "stop_line_sincos": sincos}
