"""The world's expert from any state (it reproduces the log from logged states, returns to the lane centre
within its documented distance and lateral-acceleration limit, deterministically) and the recovery frames it
labels (rendered from the perturbed pose, train only, at the configured share)."""

import math

import numpy as np
import pytest
import torch

from redlight.data.synthetic.expert import ExpertConfig, controller_states, expert_plan, return_distance
from redlight.data.synthetic.generate import make_samples_with_visibility
from redlight.data.synthetic.recovery import draw_perturbation
from redlight.data.synthetic.render import render_view
from redlight.data.synthetic.world import (
    Driver,
    LongitudinalController,
    RecoveryConfig,
    Road,
    Sequence,
    WorldConfig,
    cut_frames,
    simulate_sequence,
)
from redlight.kinematics import DT
from redlight.losses import LossConfig, PrimaryLossConfig, total_loss

WORLD = WorldConfig(render_images=False)
RECOVERY = WorldConfig(render_images=False, recovery=RecoveryConfig(share=0.5))


def test_from_the_logged_states_the_expert_reproduces_the_log():
    for index in range(12):
        seq = simulate_sequence(0, index, WORLD)
        states = controller_states(seq)
        for t0, sample in cut_frames(seq, np.random.default_rng([0, index, 1]), "x", WORLD):
            delta, mask = expert_plan(seq, t0, float(seq.ego_s[t0]), 0.0, 0.0, float(seq.ego_v[t0]), states[t0])
            np.testing.assert_allclose(delta, sample["future_delta"], atol=1e-5, err_msg=f"{index} t0={t0}")
            assert np.array_equal(mask, sample["future_mask"])


def _straight(speed=12.0, length=800.0):
    n = int(length / 0.5) + 1
    road = Road(xy=np.stack([np.arange(n) * 0.5, np.zeros(n)], -1), heading=np.zeros(n), kappa=np.zeros(n),
                speed_limit=speed)
    driver = Driver(a_max=1.5, b_comf=2.0, headway=1.4, min_gap=2.0, speed_factor=1.0, a_lat=2.0)
    steps = 200
    seq = Sequence(road=road, intersections=[], ego_s=10.0 + speed * DT * np.arange(steps),
                   ego_v=np.full(steps, speed), ego_a=np.zeros(steps), others_s=[], others_valid=[],
                   ego_driver=driver)
    return seq, LongitudinalController(road, [], driver)


@pytest.mark.parametrize(("offset", "heading_deg"), [(1.0, 0.0), (-1.0, 5.0), (0.5, -5.0), (0.0, 4.0)])
def test_from_an_offset_the_expert_returns_to_the_centre_within_its_distance_and_limit(offset, heading_deg):
    seq, controller = _straight()
    speed, psi = 12.0, math.radians(heading_deg)
    delta, mask = expert_plan(seq, 40, float(seq.ego_s[40]), offset, psi, speed, controller)
    assert mask.all()
    # Back in road coordinates: the pose sits `offset` left of the centre with heading error psi.
    local = np.concatenate([[[0.0, 0.0]], np.cumsum(delta, axis=0)])
    c, s = math.cos(psi), math.sin(psi)
    along = local[:, 0] * c - local[:, 1] * s
    lateral = offset + local[:, 0] * s + local[:, 1] * c
    length = return_distance(offset, psi, speed)
    assert np.abs(lateral[along >= length]).max() < 1e-6  # on the centre from the return distance on
    assert np.abs(lateral[along < length * 0.5]).max() > 0.01 or offset == 0.0
    # Lateral acceleration v² y'' along the plan (second differences over arc length) within the limit.
    x, y = along[1:-1], lateral
    curvature = np.abs(np.diff(y, 2)) / np.diff(along)[1:] ** 2
    assert (speed**2 * curvature[x < length]).max() <= ExpertConfig().lateral_accel_max * 1.05
    # Deterministic: the same call, the same bytes; the controller passed in is not changed.
    again, _ = expert_plan(seq, 40, float(seq.ego_s[40]), offset, psi, speed, controller)
    assert np.array_equal(delta, again) and not controller.going and not controller.stopping


def test_the_return_distance_grows_with_speed_and_offset():
    assert return_distance(1.0, 0.0, 12.0) == pytest.approx(12.0 * math.sqrt(6 * 1.0 / 2.0), rel=0.06)
    assert return_distance(1.0, 0.0, 16.0) > return_distance(1.0, 0.0, 8.0) > return_distance(0.3, 0.0, 8.0)
    assert return_distance(0.1, 0.0, 0.5) == ExpertConfig().return_min_m  # a crawling car does not swerve


def test_recovery_frames_are_train_only_at_the_configured_share():
    recovered = total = 0
    for index in range(150):
        train, _ = make_samples_with_visibility(0, index, RECOVERY, counterfactual=False)
        total += len(train)
        recovered += sum(bool(s["recovery_frame"]) for s in train)
        evaluation, _ = make_samples_with_visibility(0, index, RECOVERY, counterfactual=True)
        assert not any(s["recovery_frame"] for s in evaluation)
    share, sd = recovered / total, math.sqrt(0.25 / total)
    assert abs(share - 0.5) < 3 * sd, (recovered, total)


def test_a_recovery_frame_is_rendered_from_its_perturbed_pose_and_labelled_by_the_expert():
    world = WorldConfig(recovery=RecoveryConfig(share=1.0))
    index = 4
    samples, _ = make_samples_with_visibility(0, index, world)
    seq = simulate_sequence(0, index, world)
    rng = np.random.default_rng([0, index, 4])  # the generator's recovery stream, replayed
    states = controller_states(seq)
    for t0, logged in cut_frames(seq, np.random.default_rng([0, index, 1]), "x", world):
        assert rng.random() < 1.0
        p = draw_perturbation(rng, float(logged["v0"]), world.recovery)
        sample = next(s for s in samples if s["sample_id"].endswith(f"t{t0:03d}"))
        assert sample["recovery_frame"]
        centre, heading, _ = seq.road.at(seq.ego_s[t0])
        origin = centre + p.offset * np.array([-math.sin(heading), math.cos(heading)])
        others = [o[t0] for o, v in zip(seq.others_s, seq.others_valid) if v[t0]]
        newest = render_view(seq, world, t0 * DT, float(seq.ego_s[t0]), origin, heading + p.heading_error, others)
        assert np.array_equal(sample["images"][-1], newest)
        assert sample["v0"] == pytest.approx(float(seq.ego_v[t0]) + p.speed_error, abs=1e-4)
        plan, _ = expert_plan(seq, t0, float(seq.ego_s[t0]), p.offset, p.heading_error,
                              float(seq.ego_v[t0]) + p.speed_error, states[t0])
        np.testing.assert_allclose(sample["future_delta"], plan, atol=1e-5)
        break


def test_the_recovery_weight_scales_only_recovery_frames_and_one_changes_nothing():
    samples = []
    for index in range(6):
        samples += make_samples_with_visibility(0, index, RECOVERY)[0]
    from test_losses import fake_outputs

    from redlight.data.schema import collate
    from redlight.model.action_decoder import DecoderConfig
    from redlight.reweighting import ReweightingConfig

    batch = collate(samples)
    assert 0 < int(batch["recovery_frame"].sum()) < len(samples)
    out = fake_outputs(batch, torch.Generator().manual_seed(0), aux=False)
    off = ReweightingConfig(weighters=[])
    plain = total_loss(out, batch, LossConfig(reweighting=off), DecoderConfig())
    one = total_loss(out, batch, LossConfig(reweighting=off, primary=PrimaryLossConfig(recovery_weight=1.0)),
                     DecoderConfig())
    tenth = total_loss(out, batch, LossConfig(reweighting=off, primary=PrimaryLossConfig(recovery_weight=0.1)),
                       DecoderConfig())
    assert torch.equal(plain["loss"], one["loss"]) and not torch.equal(plain["loss"], tenth["loss"])
    rec = batch["recovery_frame"]
    assert torch.allclose(tenth["weights"][rec], torch.full((int(rec.sum()),), 0.1))
    assert torch.equal(tenth["weights"][~rec], torch.ones(int((~rec).sum())))


def test_a_negative_recovery_weight_is_refused_naming_the_key():
    from redlight.errors import ConfigError

    with pytest.raises(ConfigError, match="loss.primary.recovery_weight"):
        PrimaryLossConfig(recovery_weight=-1.0)


def test_a_manifests_world_config_round_trips_with_its_nested_configs():
    import json
    from dataclasses import asdict

    from redlight.closed_loop.scenario import world_config_from_manifest
    from redlight.data.synthetic.world import DecisionFrameConfig

    world = WorldConfig(recovery=RecoveryConfig(share=0.5), decision_frames=DecisionFrameConfig(3, 2, 1))
    assert world_config_from_manifest(json.loads(json.dumps(asdict(world)))) == world


def _red_ahead(line=100.0, red_for_s=8.0):
    """A straight road whose only light, at ``line`` m, is red for the first ``red_for_s`` s, then green."""
    from redlight.data.synthetic.world import Intersection

    seq, _ = _straight(speed=12.0)
    light = Intersection(s_line=line, skew=0.0, dark=False, green_s=30.0, red_s=red_for_s, phase_s=30.0,
                         cross_light=False, offset_decoy=None)
    seq.intersections = [light]
    return seq, LongitudinalController(seq.road, [light], seq.ego_driver)


def test_at_rest_short_of_a_red_line_the_holding_expert_stays_until_green_and_the_other_moves_up():
    seq, controller = _red_ahead()
    travel = {}
    for hold in (None, 0.3):  # at rest 30 m short of the line, red for another 8 s
        delta, _ = expert_plan(seq, 0, 70.0, 0.0, 0.0, 0.0, controller, hold_below=hold)
        travel[hold] = np.cumsum(np.linalg.norm(delta, axis=-1))
    assert travel[None][-1] > 5.0  # the IDM's gap to the line moves it up at red
    assert travel[0.3][-1] == 0.0  # held: not a centimetre within the 5 s of red
    # Red for 2 s, then green: the holding expert launches like the other.
    seq, controller = _red_ahead(red_for_s=2.0)
    held = np.cumsum(np.linalg.norm(expert_plan(seq, 0, 70.0, 0.0, 0.0, 0.0, controller, hold_below=0.3)[0], axis=-1))
    assert held[15] == 0.0 and held[-1] > 3.0  # 2 s of red held, then it drives off on green
    assert controller.going == set() and controller.stopping == set()  # the given controller is unchanged


def test_the_holding_expert_changes_nothing_where_it_is_not_at_rest_for_a_light():
    seq, controller = _red_ahead()
    for s0, speed in ((20.0, 12.0), (60.0, 6.0), (99.0, 0.5)):  # approaching the red line, moving
        moving = [expert_plan(seq, 0, s0, 0.0, 0.0, speed, controller, hold_below=h)[0] for h in (None, 0.3)]
        speeds = [np.linalg.norm(d, axis=-1) / DT for d in moving]
        # The same approach up to the first step below 0.3 m/s; from there the holding one stops (a crawl of
        # at most 0.3 m/s less).
        slow = int(np.argmax(speeds[0] < 0.3)) if (speeds[0] < 0.3).any() else len(speeds[0])
        np.testing.assert_array_equal(moving[0][:slow], moving[1][:slow])
        assert np.all(speeds[0][slow:] - speeds[1][slow:] <= 0.3 + 1e-6) and np.all(speeds[1][slow + 1:] < 1e-6)
    seq, _ = _straight()  # no light: at rest it drives off either way, identically
    free = [expert_plan(seq, 0, 20.0, 0.0, 0.0, 0.0, LongitudinalController(seq.road, [], seq.ego_driver),
                        hold_below=h)[0] for h in (None, 0.3)]
    np.testing.assert_array_equal(free[0], free[1])
