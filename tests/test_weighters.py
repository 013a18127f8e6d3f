"""The rule-conditioned and lateral weighters, the read-declaring registry, and composition with DCCL/ACCL.

Every expected value is worked out by hand from the trajectory built in the test."""

import hashlib
import math

import pytest
import torch

from redlight.data.schema import TL_GREEN, TL_NONE, TL_RED
from redlight.kinematics import DT, polyline_signed_offset, turning_angle
from redlight.losses import LossConfig, total_loss
from redlight.reweighting import ReweightingConfig, behavior_weights, trigger_masks

ALL = ["dccl", "accl", "rule", "lateral"]


def path(headings, speeds, steps=50):
    """(1, steps, 2) displacements driving ``speeds`` (m/s) along per-step ``headings`` (rad)."""
    h = torch.tensor(headings, dtype=torch.float64)
    s = torch.tensor(speeds, dtype=torch.float64)
    delta = torch.zeros(1, steps, 2, dtype=torch.float64)
    n = len(h)
    delta[0, :n, 0], delta[0, :n, 1] = s * DT * torch.cos(h), s * DT * torch.sin(h)
    mask = torch.zeros(1, steps, dtype=torch.bool)
    mask[0, :n] = True
    return delta, mask


def straight_route(points=20, spacing=5.0):
    route = torch.zeros(1, points, 2, dtype=torch.float64)
    route[0, :, 0] = spacing * torch.arange(points)
    return route


def along_path_route(delta):
    """A route that follows the driven path: every 5th position (5 m apart at 10 m/s), from the origin."""
    pts = torch.cat([torch.zeros(1, 1, 2, dtype=delta.dtype), torch.cumsum(delta, 1)], 1)
    return pts[:, ::5][:, :20]


def fields(tl=TL_NONE, present=False, rho=0.0, route=None):
    return {"tl_state": torch.tensor([tl]), "stop_line_present": torch.tensor([present]),
            "stop_line_rho": torch.tensor([rho]), "route": straight_route() if route is None else route}


def fired(delta, mask, v0, f, cfg=None):
    masks = trigger_masks(delta, mask, torch.tensor([v0], dtype=torch.float64), cfg or ReweightingConfig(), ALL,
                          fields=f)
    return {k for k, v in masks.items() if "/" in k and v.item()}


def s_curve(kappa=0.05):
    """10 m/s: 10 straight steps, 20 steps turning left at kappa, 20 steps turning back right."""
    dpsi = kappa * 1.0  # 1 m per step
    turns = [0.0] * 10 + [dpsi] * 20 + [-dpsi] * 20
    headings = torch.cumsum(torch.tensor(turns, dtype=torch.float64), 0).tolist()
    return path(headings, [10.0] * 50)


def test_constant_speed_s_curve_fires_only_sustained_curvature():
    delta, mask = s_curve(0.05)
    # |κ| = 0.05 > 0.02 on 20 consecutive moving steps; the heading peaks at 20 x 0.05 rad = 57.3 deg < 60 deg;
    # the route follows the path, so the offset never moves; the speed is a constant 10 m/s.
    assert fired(delta, mask, 10.0, fields(route=along_path_route(delta))) == {"lateral/sustained_curvature"}
    w = behavior_weights(delta, mask, torch.tensor([10.0], dtype=torch.float64),
                         ReweightingConfig(weighters=ALL), fields=fields(route=along_path_route(delta)))
    assert w.item() == ReweightingConfig().lateral.w_curvature
    # The same s-curve measured against a straight route: it drifts about 9 m sideways (a lane change).
    assert "lateral/lane_change" in fired(delta, mask, 10.0, fields())


def test_curvature_threshold_and_duration():
    # Just below the threshold never fires; just above for exactly 0.5 s (5 curvature steps) fires, 4 does not.
    below, mask = s_curve(0.019)
    assert "lateral/sustained_curvature" not in fired(below, mask, 10.0, fields(route=along_path_route(below)))
    for turning_steps, fires in ((6, True), (5, True), (4, False)):
        # Heading increments of 0.03 rad per 1 m step on `turning_steps` consecutive steps: κ_t = Δψ_t / 1 m is
        # 0.03 > 0.02 on exactly that many curvature steps, and 0.5 s needs 5.
        turns = [0.0] * 10 + [0.03] * turning_steps + [0.0] * (40 - turning_steps)
        headings = torch.cumsum(torch.tensor(turns, dtype=torch.float64), 0).tolist()
        delta, mask = path(headings, [10.0] * 50)
        got = "lateral/sustained_curvature" in fired(delta, mask, 10.0, fields(route=along_path_route(delta)))
        assert got is fires, turning_steps


def test_lane_change_needs_more_than_2_5_metres_of_offset():
    for shift, fires in ((3.0, True), (2.0, False)):
        # 10 m/s along x while y follows a smooth step of `shift` metres over 3 s (a cosine ramp).
        t = torch.arange(1, 51, dtype=torch.float64) * DT
        y = shift * 0.5 * (1 - torch.cos(math.pi * (t - 0.5).clamp(0, 3) / 3))
        x = 1.0 * torch.arange(1, 51, dtype=torch.float64)
        pts = torch.stack([x, y], -1)
        delta = torch.diff(torch.cat([torch.zeros(1, 2, dtype=torch.float64), pts]), dim=0)[None]
        mask = torch.ones(1, 50, dtype=torch.bool)
        got = fired(delta, mask, 10.0, fields())
        assert ("lateral/lane_change" in got) is fires
        assert not any(k.startswith(("dccl", "accl")) for k in got), got


def test_heading_change_of_a_turn():
    for degrees, fires in ((90.0, True), (50.0, False)):
        # 5 m/s (0.5 m per step), 10 straight steps then a constant-rate turn over 30 steps.
        rate = math.radians(degrees) / 30
        turns = [0.0] * 10 + [rate] * 30 + [0.0] * 10
        headings = torch.cumsum(torch.tensor(turns, dtype=torch.float64), 0).tolist()
        delta, mask = path(headings, [5.0] * 50)
        got = fired(delta, mask, 5.0, fields(route=along_path_route(delta)))
        assert ("lateral/heading_change" in got) is fires


def test_turning_angle_ignores_the_standing_start():
    # At rest for 10 steps (heading undefined), then 10 m/s along +y: no turn at all.
    delta, mask = path([math.pi / 2] * 50, [0.0] * 10 + [10.0] * 40)
    assert turning_angle(delta, mask).abs().max().item() == 0.0


def test_signed_offset_from_a_polyline():
    route = torch.tensor([[[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]])
    pts = torch.tensor([[[5.0, 2.0], [5.0, -3.0], [12.0, 5.0], [-4.0, 1.0], [9.0, 20.0]]])
    # Left of the first leg +2; right of it -3; right of the second leg (heading +y) by 2 m; behind the
    # start on the extended first leg: +1; past the end on the extended second leg: 1 m left of it (x = 9).
    assert torch.allclose(polyline_signed_offset(pts, route), torch.tensor([[2.0, -3.0, -2.0, 1.0, 1.0]]))


def launch():
    """From rest at 1 m/s² for 5 s."""
    return path([0.0] * 50, [0.1 * (k + 1) for k in range(50)])


def brake_to_stop():
    """10 m/s, then -2 m/s² to a stop, then standing."""
    speeds = [max(10.0 - 0.2 * k, 0.0) for k in range(50)]
    return path([0.0] * 50, speeds)


def test_green_launch_fires_only_under_green():
    delta, mask = launch()
    assert "rule/green_launch" in fired(delta, mask, 0.0, fields(TL_GREEN))
    for tl in (TL_RED, TL_NONE):
        assert "rule/green_launch" not in fired(delta, mask, 0.0, fields(tl))
    assert "accl/launch_from_rest" in fired(delta, mask, 0.0, fields(TL_NONE))


@pytest.mark.parametrize("tl, present, rho, fires", [
    (TL_RED, True, 25.0, True), (TL_RED, True, 40.0, True), (TL_RED, True, 45.0, False),
    (TL_RED, True, -3.0, False), (TL_RED, False, 25.0, False), (TL_GREEN, True, 25.0, False),
])
def test_red_stop_needs_red_and_a_stop_line_ahead(tl, present, rho, fires):
    delta, mask = brake_to_stop()
    assert ("rule/red_stop" in fired(delta, mask, 10.0, fields(tl, present, rho))) is fires


def test_green_go_fires_while_the_expert_keeps_moving():
    cruise, mask = path([0.0] * 50, [10.0] * 50)
    assert "rule/green_go" in fired(cruise, mask, 10.0, fields(TL_GREEN))
    assert "rule/green_go" not in fired(cruise, mask, 10.0, fields(TL_RED))
    stop, mask = brake_to_stop()
    assert "rule/green_go" not in fired(stop, mask, 10.0, fields(TL_GREEN))


def test_composition_max_within_product_across_clip():
    cfg = ReweightingConfig(weighters=ALL)
    delta, mask = launch()
    # accl: launch (5) and speed-up (2) -> 5; rule: green launch 5 -> 25, clipped to w_max 15.
    w = behavior_weights(delta, mask, torch.tensor([0.0], dtype=torch.float64), cfg, fields(TL_GREEN))
    assert w.item() == 15.0
    cfg = ReweightingConfig(weighters=ALL, w_max=100.0)
    assert behavior_weights(delta, mask, torch.tensor([0.0], dtype=torch.float64), cfg,
                            fields(TL_GREEN)).item() == 25.0
    delta, mask = brake_to_stop()
    # dccl: sustained (3), general slowing (2) -> 3; rule: red stop 3 -> 9.
    assert behavior_weights(delta, mask, torch.tensor([10.0], dtype=torch.float64), cfg,
                            fields(TL_RED, True, 20.0)).item() == 9.0


def random_batch(b=64, seed=0):
    gen = torch.Generator().manual_seed(seed)
    speeds = (torch.rand(b, 1, generator=gen, dtype=torch.float64) * 15
              + torch.cumsum(torch.randn(b, 50, generator=gen, dtype=torch.float64) * 0.2, 1)).clamp_min(0)
    turn = torch.cumsum(torch.randn(b, 50, generator=gen, dtype=torch.float64)
                        * torch.rand(b, 1, generator=gen, dtype=torch.float64) * 0.12, 1)
    delta = torch.stack([speeds * DT * torch.cos(turn), speeds * DT * torch.sin(turn)], -1)
    mask = torch.arange(50)[None] < torch.randint(10, 51, (b, 1), generator=gen)
    v0 = speeds[:, 0]
    bend = torch.cumsum(torch.randn(b, 20, generator=gen, dtype=torch.float64) * 0.05, 1)
    route = torch.cumsum(torch.stack([5 * torch.cos(bend), 5 * torch.sin(bend)], -1), 1) - 5 * torch.stack(
        [torch.cos(bend[:, :1]), torch.sin(bend[:, :1])], -1)
    f = {"tl_state": torch.randint(0, 3, (b,), generator=gen), "stop_line_present": torch.rand(b, generator=gen) > 0.5,
         "stop_line_rho": torch.rand(b, generator=gen, dtype=torch.float64) * 60 - 10, "route": route}
    return delta, mask, v0, f


def test_all_four_weighters_are_rotation_invariant():
    delta, mask, v0, f = random_batch()
    cfg = ReweightingConfig(weighters=ALL)
    base = trigger_masks(delta, mask, v0, cfg, ALL, fields=f)
    for name in ("lateral/sustained_curvature", "lateral/heading_change", "lateral/lane_change", "rule/red_stop",
                 "rule/green_go"):
        assert base[name].any(), f"the random batch must exercise {name}"
    for angle in (0.4, math.pi / 2, -2.5):
        rot = torch.tensor([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]],
                           dtype=torch.float64)
        turned = {**f, "route": f["route"] @ rot.T}
        got = trigger_masks(delta @ rot.T, mask, v0, cfg, ALL, fields=turned)
        for name in base:
            assert torch.equal(got[name], base[name]), (name, angle)


def test_a_weighter_names_the_field_it_lacks():
    delta, mask = launch()
    with pytest.raises(KeyError, match="'rule'.*'tl_state'"):
        behavior_weights(delta, mask, torch.tensor([0.0]), ReweightingConfig(weighters=["rule"]))
    with pytest.raises(KeyError, match="'lateral'.*'route'"):
        behavior_weights(delta, mask, torch.tensor([0.0]), ReweightingConfig(weighters=["lateral"]),
                         fields={"tl_state": torch.tensor([1])})


def test_total_loss_feeds_the_batch_to_the_rule_weighter():
    delta, mask = launch()
    batch = {"future_delta": delta.float(), "future_mask": mask, "v0": torch.tensor([0.0]), **fields(TL_GREEN)}
    out = {"delta": torch.zeros(1, 50, 2), "accel_logits": torch.zeros(1, 50, 24),
           "heading_logits": torch.zeros(1, 50, 17)}
    from redlight.model.action_decoder import DecoderConfig

    cfg = LossConfig(reweighting=ReweightingConfig(weighters=["rule"]))
    assert total_loss(out, batch, cfg, DecoderConfig())["weights"].item() == 5.0
    del batch["tl_state"]
    with pytest.raises(KeyError, match="tl_state"):
        total_loss(out, batch, cfg, DecoderConfig())


def test_default_weights_are_bit_identical_to_before_the_registry_took_fields():
    # The batch and the SHA-256 of the default [dccl, accl] weights were recorded on main (94677c7), before
    # weighters could read batch fields; the weights span 1, 2, 4, 8 and 15.
    gen = torch.Generator().manual_seed(1234)
    b = 256
    speeds = (torch.rand(b, 1, generator=gen) * 15 + torch.cumsum(
        torch.randn(b, 50, generator=gen) * torch.rand(b, 1, generator=gen) * 0.3, dim=1)).clamp_min(0)
    turn = torch.cumsum(torch.randn(b, 50, generator=gen) * 0.02, dim=1)
    delta = torch.stack([speeds * DT * torch.cos(turn), speeds * DT * torch.sin(turn)], -1)
    mask = torch.arange(50)[None] < torch.randint(10, 51, (b, 1), generator=gen)
    v0 = (speeds[:, 0] + torch.randn(b, generator=gen) * 0.1).clamp_min(0)
    _, _, _, f = random_batch(b)
    for w in (behavior_weights(delta, mask, v0), behavior_weights(delta, mask, v0, fields=f)):
        assert set(w.unique().tolist()) == {1.0, 2.0, 4.0, 8.0, 15.0}
        assert hashlib.sha256(w.numpy().tobytes()).hexdigest() == (
            "6a3feee9cf56302d041ccbcd0e928760c10c96ee069404aa0b0d0dfa5caa5538")
