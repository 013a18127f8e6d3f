import math

import torch

from redlight.kinematics import (
    DT,
    has_run,
    headings,
    history_curvature,
    positions,
    speeds_with_v0,
    step_accelerations,
    step_curvature,
)


def test_speeds_and_accelerations_known_answer():
    # Speeds 1, 2, 4 m/s -> displacements 0.1, 0.2, 0.4 m along x; accelerations (2-1)/0.1 and (4-2)/0.1.
    delta = torch.tensor([[[0.1, 0.0], [0.2, 0.0], [0.4, 0.0]]])
    mask = torch.tensor([[True, True, True]])
    speeds = speeds_with_v0(delta, torch.tensor([0.5]))
    assert torch.allclose(speeds, torch.tensor([[0.5, 1.0, 2.0, 4.0]]))
    accel, valid = step_accelerations(delta, mask)
    assert torch.allclose(accel, torch.tensor([[10.0, 20.0]]))
    assert valid.all()


def test_acceleration_valid_only_where_both_steps_valid():
    delta = torch.tensor([[[0.1, 0.0], [0.2, 0.0], [0.0, 0.0]]])
    mask = torch.tensor([[True, True, False]])
    _, valid = step_accelerations(delta, mask)
    assert valid.tolist() == [[True, False]]


def test_has_run_counts_consecutive_entries():
    cond = torch.tensor([[1, 1, 1, 0, 1, 1, 1, 1], [1, 0, 1, 0, 1, 0, 1, 0]], dtype=torch.bool)
    assert has_run(cond, 4).tolist() == [True, False]
    assert has_run(cond, 5).tolist() == [False, False]
    assert has_run(cond[:, :2], 3).tolist() == [False, False]


def test_positions_and_heading_carry_through_stops():
    delta = torch.tensor([[[0.0, 1.0], [0.0, 0.0], [1.0, 0.0]]])
    assert torch.allclose(positions(delta)[0, -1], torch.tensor([1.0, 1.0]))
    psi = headings(delta)
    assert torch.allclose(psi, torch.tensor([[math.pi / 2, math.pi / 2, 0.0]]))


def test_curvature_of_a_circle():
    radius, speed = 50.0, 10.0
    step = speed * DT
    angles = torch.arange(31) * step / radius
    pts = torch.stack([radius * torch.sin(angles), radius * (1 - torch.cos(angles))], -1)
    delta = (pts[1:] - pts[:-1])[None]
    kappa, valid = step_curvature(delta, torch.ones(1, 30, dtype=torch.bool))
    assert valid.all()
    assert torch.allclose(kappa, torch.full_like(kappa, 1 / radius), rtol=1e-3)
    hist = torch.zeros(1, 16, 4)
    hist[0, -1] = torch.tensor([speed, 0.0, 0.0, speed**2 / radius])
    assert torch.allclose(history_curvature(hist), torch.tensor([1 / radius]))
    hist[0, -1, 0] = 0.5  # below 1 m/s counts as low curvature
    assert history_curvature(hist).item() == 0.0
