"""The motion-token decoder: what each training mode feeds the motion tokens, that the rollout follows the
same mode, the kinematic integration on hand-computed profiles, and its smoothness bound."""

import math

import pytest
import torch

from redlight.kinematics import DT, step_speeds
from redlight.model.action_decoder import (
    ACCEL_TARGET_SCALE,
    CURVATURE_TARGET_SCALE,
    ActionDecoder,
    DecoderConfig,
    chunk_ends,
    integrate_kinematic,
    start_state,
)

MODES = ("teacher_forcing", "noisy_teacher", "rollout", "context_only")


def decoder(**kw):
    # The rollout's mechanics are tested on the regression's plans; the rest-mode choice has tests of its own.
    kw.setdefault("rest_mode", "regressed")
    torch.manual_seed(0)
    return ActionDecoder(DecoderConfig(**kw), memory_dim=16).eval()


def inputs(b=3):
    gen = torch.Generator().manual_seed(1)
    memory = torch.randn(b, 4, 16, generator=gen)
    v0 = torch.tensor([3.0, 8.0, 0.0])[:b]
    history = torch.zeros(b, 16, 4)
    history[:, :, 0] = v0[:, None]
    expert = torch.zeros(b, 50, 2)
    expert[..., 0] = (v0[:, None] + 0.05 * torch.arange(1, 51)) * DT
    return memory, v0, history, expert


@pytest.mark.parametrize("output", ["delta", "kinematic"])
def test_teacher_forcing_feeds_the_expert_and_its_rollout_feeds_back_its_own_output(output):
    dec = decoder(training="teacher_forcing", output=output)
    memory, v0, history, expert = inputs()
    assert torch.equal(dec.training_inputs(memory, expert, v0, history), expert)
    rolled = dec.rollout(memory, v0, history)
    # Fed its own rollout as the "expert", the parallel pass reproduces it: the rollout is autoregressive.
    assert torch.allclose(dec(memory, rolled, v0, history)["delta"], rolled, atol=1e-5)
    assert not torch.allclose(dec(memory, expert, v0, history)["delta"], rolled, atol=1e-3)


def test_rollout_mode_trains_on_its_own_rollout():
    dec = decoder(training="rollout")
    memory, v0, history, expert = inputs()
    own = dec.rollout(memory, v0, history)
    assert torch.equal(dec.training_inputs(memory, expert, v0, history), own)
    assert torch.allclose(dec(memory, expert, v0, history)["delta"], own, atol=1e-5)


def test_context_only_sees_no_motion_and_rolls_out_in_one_identical_pass():
    dec = decoder(training="context_only")
    memory, v0, history, expert = inputs()
    assert torch.equal(dec.training_inputs(memory, expert, v0, history), torch.zeros_like(expert))
    train = dec(memory, expert, v0, history)["delta"]
    assert torch.equal(train, dec(memory, expert * 3 + 1, v0, history)["delta"])  # the expert never enters
    assert torch.allclose(dec.rollout(memory, v0, history), train, atol=1e-6)


def test_noisy_teacher_perturbs_only_the_speed_of_the_expert_chunks():
    dec = decoder(training="noisy_teacher", input_noise=0.5)
    memory, v0, history, expert = inputs()
    noisy = dec.training_inputs(memory, expert, v0, history)
    moving = step_speeds(expert) > 0.5
    assert torch.allclose(noisy[..., 1], expert[..., 1])  # the expert moves along x: direction kept
    speed_noise = (step_speeds(noisy) - step_speeds(expert))[moving]
    assert 0.4 < speed_noise.std().item() < 0.6 and abs(speed_noise.mean().item()) < 0.1


def test_an_unknown_training_mode_names_the_key():
    with pytest.raises(ValueError, match="decoder.training='scheduled'"):
        DecoderConfig(training="scheduled")


def test_kinematic_integration_known_answers():
    z = torch.zeros(1)
    # From rest at a constant 1 m/s² and no curvature: v_t = 0.1 t m/s, so step t covers 0.01 t metres.
    delta = integrate_kinematic(torch.ones(1, 10), torch.zeros(1, 10), z, torch.ones(1), z, chunk_len=5)
    assert torch.allclose(delta[0, :, 0], 0.01 * torch.arange(1, 51.0), atol=1e-6)
    assert torch.equal(delta[0, :, 1], torch.zeros(50))
    # 1 m/s braking at -2 m/s²: 0.8, 0.6, 0.4, 0.2, 0 m/s, then standing (not reversing), then a launch at
    # +1 m/s² from chunk 3 onwards restarts from 0 (the clamp is the sequential max(v + a·DT, 0)).
    accel_end = torch.tensor([[-2.0, -2.0, -2.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]])
    a0 = torch.tensor([-2.0])
    delta = integrate_kinematic(accel_end, torch.zeros(1, 10), torch.ones(1), a0, z, chunk_len=5)
    accel = torch.cat([torch.full((15,), -2.0), -2.0 + 3.0 * torch.arange(1, 6) / 5, torch.ones(30)])
    v, expected = 1.0, []
    for a in accel.tolist():
        v = max(v + a * DT, 0.0)
        expected.append(v * DT)
    assert torch.allclose(delta[0, :, 0], torch.tensor(expected), atol=1e-6)
    assert delta[0, 4:15, 0].abs().max() < 1e-6
    # Constant speed 10 m/s on a constant curvature 0.02 1/m: the heading after step t is 0.02 t rad.
    kappa = torch.full((1, 10), 0.02)
    delta = integrate_kinematic(torch.zeros(1, 10), kappa, torch.tensor([10.0]), z, torch.tensor([0.02]), 5)
    psi = 0.02 * torch.arange(1, 51.0)
    assert torch.allclose(delta[0], torch.stack([torch.cos(psi), torch.sin(psi)], -1), atol=1e-5)
    assert math.isclose(float(delta[0, :, 1].sum()), float(torch.sin(psi).sum()), rel_tol=1e-5)


@pytest.mark.parametrize("targets", ["residual", "absolute"])
def test_kinematic_output_is_jerk_bounded_whatever_the_network_says(targets):
    dec = decoder(training="teacher_forcing", output="kinematic", jerk_max=4.0, kinematic_targets=targets)
    with torch.no_grad():
        dec.out.bias.normal_(0, 50.0)  # saturate the tanh with wild outputs
        dec.out.weight.normal_(0, 50.0)
    memory, v0, history, expert = inputs()
    delta = dec.rollout(memory, v0, history)
    speeds = torch.cat([v0[:, None], step_speeds(delta)], 1)
    accel = torch.diff(speeds, dim=1) / DT
    jerk = torch.diff(accel, dim=1) / DT
    moving = (speeds[:, 2:] > 1e-3) & (speeds[:, 1:-1] > 1e-3)  # a stop ends the deceleration at once
    assert jerk[moving].abs().max() <= 4.0 + 1e-3
    assert accel.min() >= -8.0 - 1e-4 and accel.max() <= 4.0 + 1e-4


def test_rest_hold_turns_a_slow_roll_from_rest_into_a_hold_and_nothing_else():
    from redlight.errors import ConfigError

    roll = torch.zeros(3, 50, 2)
    roll[:, :, 0] = 0.014  # 0.14 m/s: 0.7 m in 5 s
    roll[2, :, 0] = 0.5  # a launch: 25 m
    v0 = torch.tensor([0.0, 5.0, 0.0])  # at rest, moving, at rest
    off = ActionDecoder(DecoderConfig(), memory_dim=8)
    assert torch.equal(off.hold_at_rest(roll, v0), roll)  # the default keeps every plan
    on = ActionDecoder(DecoderConfig(rest_hold_m=1.0), memory_dim=8)
    held = on.hold_at_rest(roll, v0)
    assert torch.equal(held[0], torch.zeros(50, 2))  # the roll from rest holds
    assert torch.equal(held[1], roll[1]) and torch.equal(held[2], roll[2])  # moving, or launching: unchanged
    with pytest.raises(ConfigError, match="rest_hold_m"):
        DecoderConfig(rest_hold_m=-1.0)


def test_launch_probability_counts_the_bins_of_moving_off():
    dec = ActionDecoder(DecoderConfig(), memory_dim=8)  # 24 bins over [-8, 4): lower edges -8, -7.5, ..., 3.5
    rest_bin, first_moving_bin = 16, 17  # [0, 0.5) holds a logged vehicle at rest; [0.5, 1) is moving off
    logits = torch.full((3, 5, 24), -1e4)
    logits[0, :, rest_bin] = 0.0
    logits[1, :, first_moving_bin] = 0.0
    logits[2] = 0.0  # uniform: 7 of the 24 bins have a lower edge of at least 0.5 m/s²
    assert torch.allclose(dec.launch_probability(logits), torch.tensor([0.0, 1.0, 7 / 24]))
    half = torch.full((1, 4, 24), -1e4)
    half[0, :2, first_moving_bin] = 0.0
    half[0, 2:, rest_bin] = 0.0
    assert torch.allclose(dec.launch_probability(half), torch.tensor([0.5]))  # the mean over the steps


def test_most_probable_rest_mode_holds_unless_the_head_expects_moving_off():
    from redlight.errors import ConfigError

    plan = torch.zeros(4, 50, 2)
    plan[:, :, 0] = 0.05  # 0.5 m/s: 2.5 m in 5 s
    v0 = torch.tensor([0.0, 0.0, 5.0, 0.5])  # at rest, at rest, moving, at rest
    logits = torch.full((4, 5, 24), -1e4)
    logits[:, :, 16] = 0.0  # the head expects a hold ...
    logits[1, -1, 18] = 1.0  # ... except at frame 1's last step: P(moving off by then) = e / (1 + e) = 0.73
    logits[3, :-1, 18] = 5.0  # frame 3 moves off in the chunk's early steps only: its end decides (a hold)
    regressed = ActionDecoder(DecoderConfig(rest_mode="regressed"), memory_dim=8)
    assert torch.equal(regressed.at_rest(plan, v0, logits), plan)  # keeps every plan
    chosen = ActionDecoder(DecoderConfig(), memory_dim=8).at_rest(plan, v0, logits)  # the default
    assert torch.equal(chosen[0], torch.zeros(50, 2))  # a hold from a standstill: no motion
    # From 0.5 m/s the hold is a stop at 2 m/s²: 0.3, 0.1 and then 0 m/s, so 0.03 + 0.01 m along x.
    assert torch.allclose(chosen[3, :3, 0], torch.tensor([0.03, 0.01, 0.0])) and chosen[3, 3:].abs().max() == 0
    assert chosen[3, :, 1].abs().max() == 0
    assert torch.equal(chosen[1], plan[1])  # moving off is the likelier mode: the regressed launch
    assert torch.equal(chosen[2], plan[2])  # not at rest: unchanged whatever the head says
    with pytest.raises(ConfigError, match="model.vla.decoder.rest_mode"):
        DecoderConfig(rest_mode="argmax")


@pytest.mark.parametrize("training", MODES)
def test_rollout_reads_the_first_chunks_logits_that_every_pass_gives(training, monkeypatch):
    dec = decoder(training=training, rest_mode="most_probable")
    memory, v0, history = inputs()[:3]
    seen = []
    original = ActionDecoder.at_rest
    def recording(self, delta, v0, logits):
        seen.append(logits)
        return original(self, delta, v0, logits)

    monkeypatch.setattr(ActionDecoder, "at_rest", recording)
    plan = dec.rollout(memory, v0, history)
    full = dec._decode(dec._embed(torch.cat([torch.zeros(3, 1, 5, 2), plan.reshape(3, 10, 5, 2)[:, :-1]], 1), v0),
                       dec.memory_proj(memory), v0, start_state(history))["accel_logits"][:, :5]
    assert torch.allclose(seen[0], full, atol=1e-5)  # chunk 0's logits do not depend on later chunks


def test_residual_targets_continue_the_start_state_and_absolute_targets_only_start_from_it():
    """The same network outputs from two start states 0.01 1/m and 1 m/s² apart: residual chunk ends keep the
    whole difference for the 5 s (the plan continues whatever the vehicle does), absolute ones approach the
    same targets and forget it. Known answers for the absolute limiter: from 0 towards 2 m/s² with a 2 m/s²
    step per chunk (4 m/s³ x 0.5 s), the first end is 2 tanh(1)."""
    motion = torch.zeros(2, 10, 2)
    motion[..., 0] = 2.0 / ACCEL_TARGET_SCALE
    motion[..., 1] = 0.004 / CURVATURE_TARGET_SCALE
    a0, k0 = torch.tensor([0.0, 1.0]), torch.tensor([0.0, 0.01])
    # Residual outputs of zero keep each start state for the whole 5 s.
    res_a, res_k = chunk_ends(DecoderConfig(kinematic_targets="residual"), torch.zeros(2, 10, 2), a0, k0)
    assert torch.equal(res_a, a0[:, None].expand(2, 10)) and torch.equal(res_k, k0[:, None].expand(2, 10))
    assert DecoderConfig().kinematic_targets == "absolute"
    abs_a, abs_k = chunk_ends(DecoderConfig(), motion, a0, k0)
    assert math.isclose(float(abs_a[0, 0]), 2.0 * math.tanh(1.0), rel_tol=1e-6)
    step = 4.0 * 0.5
    a, expected = 0.0, []
    for _ in range(10):
        a = a + step * math.tanh((2.0 - a) / step)
        expected.append(a)
    assert torch.allclose(abs_a[0], torch.tensor(expected), atol=1e-6)
    assert float((abs_a[1] - abs_a[0]).abs()[-1]) < 1e-3 and float((abs_k[1] - abs_k[0]).abs()[-1]) < 1e-4
    assert torch.allclose(abs_k[:, -1], torch.full((2,), 0.004), atol=1e-4)
    # Each chunk moves at most one limiter step from the previous end (the start state for chunk 0).
    for ends, start, limit in ((abs_a, a0, step), (abs_k, k0, 0.2 * 0.5)):
        moves = torch.diff(torch.cat([start[:, None], ends], 1), dim=1).abs()
        assert moves.max() <= limit + 1e-6


def test_absolute_targets_keep_a_gradient_when_the_limiter_saturates():
    # Targets of 3 m/s² and 0.1 1/m, 1.5 and 1 limiter steps beyond chunk 0's reach from rest.
    motion = torch.tensor([[[3.0 / ACCEL_TARGET_SCALE, 0.1 / CURVATURE_TARGET_SCALE]]]).repeat(1, 10, 1)
    motion.requires_grad_(True)
    accel, kappa = chunk_ends(DecoderConfig(kinematic_targets="absolute"), motion, torch.zeros(1), torch.zeros(1))
    (accel.sum() + kappa.sum()).backward()
    assert (motion.grad[0, :, 0] > 0).all() and (motion.grad[0, :, 1] > 0).all()


def test_an_unknown_kinematic_target_names_the_key():
    from redlight.errors import ConfigError

    with pytest.raises(ConfigError, match="model.vla.decoder.kinematic_targets"):
        DecoderConfig(kinematic_targets="delta")


def test_the_rollout_training_mode_feeds_the_regressions_plans_not_the_choices_at_rest():
    dec = decoder(training="rollout", rest_mode="most_probable").train()
    memory, v0, history, expert = inputs()
    own, _ = dec.regressed_rollout(memory, v0, history)
    assert torch.equal(dec.training_inputs(memory, expert, v0, history), own)
    with torch.no_grad():
        chosen = dec.rollout(memory, v0, history)
    assert torch.equal(chosen[:2], own[:2])  # moving: no choice to make


def test_a_checkpoint_loaded_through_the_cli_path_gets_the_stored_defaults():
    """LightningCLI's --ckpt_path merges the stored hparams over the parsed config, so a field the checkpoint
    lacks keeps the parser's default; ``on_load_checkpoint`` sets what the checkpoint meant."""
    from dataclasses import asdict

    from redlight.model.encoders import VisionConfig
    from redlight.model.vla import VLAConfig
    from redlight.module import RedLightModule

    module = RedLightModule(vla=VLAConfig(vision=VisionConfig(enabled=False)))
    assert module.vla.decoder.cfg.rest_mode == "most_probable"
    stored = {"vla": asdict(module.vla_config)}
    module.on_load_checkpoint({"hyper_parameters": stored})  # a checkpoint of today: nothing changes
    assert (module.vla.decoder.cfg.rest_mode, module.vla.decoder.cfg.kinematic_targets) == ("most_probable", "absolute")
    del stored["vla"]["decoder"]["rest_mode"], stored["vla"]["decoder"]["kinematic_targets"]
    module.on_load_checkpoint({"hyper_parameters": stored})
    assert (module.vla.decoder.cfg.rest_mode, module.vla.decoder.cfg.kinematic_targets) == ("regressed", "residual")


def test_a_checkpoint_stored_before_kinematic_targets_or_rest_mode_existed_loads_as_it_was_trained():
    """A stored decoder config without the field was trained residual (the only behaviour then); one with it
    keeps what it says; a fresh config takes the new default."""
    from dataclasses import asdict

    from redlight.model.vla import VLAConfig
    from redlight.module import as_config

    stored = asdict(VLAConfig())
    del stored["decoder"]["kinematic_targets"]
    assert as_config(VLAConfig, stored).decoder.kinematic_targets == "residual"
    stored["decoder"]["kinematic_targets"] = "absolute"
    assert as_config(VLAConfig, stored).decoder.kinematic_targets == "absolute"
    assert VLAConfig().decoder.kinematic_targets == "absolute"
    del stored["decoder"]["rest_mode"]  # stored before rest_mode: its plans from rest were the regression's
    assert as_config(VLAConfig, stored).decoder.rest_mode == "regressed"
    stored["decoder"]["rest_mode"] = "most_probable"
    assert as_config(VLAConfig, stored).decoder.rest_mode == "most_probable"
    assert VLAConfig().decoder.rest_mode == "most_probable"
