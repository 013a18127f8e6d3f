import math

import numpy as np
import pytest
import torch

from redlight.data.schema import TL_GREEN, TL_NONE, TL_RED
from redlight.data.targets import (
    LightObservation,
    RoadLine,
    capped_stop_line,
    crosses_stop_line,
    resolve_traffic_light,
    stop_line_fields,
)


def transverse_line(x, y=0.0, angle_deg=0.0, half=5.0, kind="solid"):
    """A line through (x, y) whose forward normal makes ``angle_deg`` with the ego x-axis."""
    a = math.radians(angle_deg)
    direction = np.array([-math.sin(a), math.cos(a)])
    c = np.array([x, y])
    return RoadLine(np.stack([c - half * direction, c + half * direction]), kind)


def capped(line):
    present, rho, _ = stop_line_fields([line])
    return bool(capped_stop_line(torch.tensor([present]), torch.tensor([rho]))[0])


def test_straight_line_ahead_counts_with_exact_geometry():
    present, rho, sincos = stop_line_fields([transverse_line(20.0, angle_deg=10.0)])
    assert present and rho == pytest.approx(20.0)
    assert sincos == pytest.approx([math.sin(math.radians(10)), math.cos(math.radians(10))], abs=1e-6)
    assert capped(transverse_line(20.0))


@pytest.mark.parametrize("line", [
    transverse_line(20.0, angle_deg=31.0),           # past 30 deg of perpendicular
    transverse_line(20.0, y=11.5, half=5.0),         # nearest point 6.5 m to the side
    transverse_line(41.0),                           # beyond 40 m
    transverse_line(-3.0),                           # behind the ego
    transverse_line(20.0, kind="dashed"),            # not a solid line
])
def test_lines_that_do_not_count_for_the_capped_target(line):
    assert not capped(line)


@pytest.mark.parametrize("angle", [30.0, -30.0, 0.0, 29.999])
def test_the_angle_boundary_is_inclusive_at_exactly_30_degrees(angle):
    assert capped(transverse_line(20.0, angle_deg=angle))


@pytest.mark.parametrize("angle", [30.001, -30.001])
def test_just_past_30_degrees_does_not_count(angle):
    assert not capped(transverse_line(20.0, angle_deg=angle))


def test_the_corridor_boundary_is_inclusive_at_exactly_6_metres():
    assert capped(transverse_line(20.0, y=11.0, half=5.0))  # nearest point exactly 6.0 m to the left
    assert capped(transverse_line(20.0, y=-11.0, half=5.0))  # and to the right
    assert not capped(transverse_line(20.0, y=11.001, half=5.0))


def test_nearest_line_ahead_wins_over_one_behind():
    present, rho, _ = stop_line_fields([transverse_line(-2.0), transverse_line(35.0), transverse_line(15.0)])
    assert present and rho == pytest.approx(15.0)


def test_crossing_definition():
    pts = torch.tensor([[[9.0, 0.0], [10.0, 0.0], [10.5, 0.0]]])
    crossed = crosses_stop_line(pts, torch.tensor([10.0]), torch.tensor([[0.0, 1.0]]))
    assert crossed.tolist() == [[False, False, True]]


def test_traffic_light_resolution():
    lights = [LightObservation(TL_GREEN, ego_relevant=False, distance=5.0),
              LightObservation(TL_NONE, ego_relevant=True, distance=10.0),
              LightObservation(TL_RED, ego_relevant=True, distance=30.0)]
    assert resolve_traffic_light(lights) == (TL_RED, True, True)
    assert resolve_traffic_light(lights[:2]) == (TL_NONE, True, True)
    assert resolve_traffic_light(lights[:1]) == (TL_NONE, True, False)
    assert resolve_traffic_light([]) == (TL_NONE, False, False)


def test_tl_amber_is_the_reported_lights_phase():
    from redlight.data.targets import LightObservation, perception_targets, resolved_amber

    amber_near = LightObservation(TL_RED, True, distance=20.0, amber=True)
    red_far = LightObservation(TL_RED, True, distance=60.0)
    assert resolved_amber([red_far, amber_near]) and perception_targets([red_far, amber_near], [])["tl_amber"]
    # The nearest resolved ego-relevant light decides: a nearer red, or an amber that is not ego-relevant.
    assert not resolved_amber([LightObservation(TL_RED, True, distance=10.0), amber_near])
    assert not resolved_amber([LightObservation(TL_RED, False, distance=5.0, amber=True), red_far])
    assert not resolved_amber([])


def test_every_amber_state_of_the_adapters_is_a_red_state():
    from redlight.data.py123d_logs import STATUS_TABLE
    from redlight.data.scenarionet import AMBER_STATES, TL_STATE_TABLE

    assert {TL_STATE_TABLE[name][0] for name in AMBER_STATES} == {TL_RED}
    assert STATUS_TABLE["YELLOW"] == TL_RED
