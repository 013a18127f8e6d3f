import math

import pytest
import torch
from ddp_helpers import run_on_ranks

from redlight.kinematics import DT
from redlight.reweighting import (
    WEIGHTERS,
    ACCLConfig,
    DCCLConfig,
    ReweightingConfig,
    behavior_weights,
    register_weighter,
    trigger_masks,
    weighted_masked_mean,
)


def trajectory(speeds, heading=0.0, steps=50, dtype=torch.float32):
    """(1, steps, 2) displacements for per-step speeds (m/s) along ``heading``; the rest is masked."""
    s = torch.tensor(speeds, dtype=dtype)
    delta = torch.zeros(1, steps, 2, dtype=dtype)
    n = len(speeds)
    delta[0, :n, 0] = s * DT * math.cos(heading)
    delta[0, :n, 1] = s * DT * math.sin(heading)
    mask = torch.zeros(1, steps, dtype=torch.bool)
    mask[0, :n] = True
    return delta, mask


def decel_profile(k):
    """10 m/s, then k steps of -2 m/s² (−0.2 m/s per step), then constant."""
    speeds = [10.0] * 5 + [10.0 - 0.2 * (i + 1) for i in range(k)]
    return speeds + [speeds[-1]] * (50 - len(speeds))


@pytest.mark.parametrize("k, fires", [(4, False), (5, True)])
def test_sustained_deceleration_needs_half_a_second(k, fires):
    delta, mask = trajectory(decel_profile(k))
    masks = trigger_masks(delta, mask, torch.tensor([10.0]))
    assert masks["dccl/sustained_decel"].item() is fires
    assert not masks["dccl/hard_brake"].item() and not masks["dccl/general_slowing"].item()


def test_padded_steps_never_fire():
    # 20 valid steps cruising at 10 m/s, then padding that would read as a -100 m/s² brake and a launch.
    delta, mask = trajectory([10.0] * 20)
    delta[0, 20:, 0] = torch.tensor([0.0, 5.0] * 15)
    masks = trigger_masks(delta, mask, torch.tensor([10.0]))
    assert not any(v.item() for v in masks.values())
    assert behavior_weights(delta, mask, torch.tensor([10.0])).item() == 1.0


def test_rotation_leaves_every_weight_unchanged():
    gen = torch.Generator().manual_seed(0)
    b = 64
    speeds = (torch.rand(b, 1, generator=gen, dtype=torch.float64) * 15
              + torch.cumsum(torch.randn(b, 50, generator=gen, dtype=torch.float64) * 0.3, dim=1)).clamp_min(0)
    turn = torch.cumsum(torch.randn(b, 50, generator=gen, dtype=torch.float64) * 0.02, dim=1)
    delta = torch.stack([speeds * DT * torch.cos(turn), speeds * DT * torch.sin(turn)], -1)
    mask = torch.arange(50)[None] < torch.randint(10, 51, (b, 1), generator=gen)
    v0 = speeds[:, 0] + torch.randn(b, generator=gen, dtype=torch.float64) * 0.1
    base = behavior_weights(delta, mask, v0)
    assert (base > 1).any(), "the random set must exercise some triggers"
    for angle in (0.3, math.pi / 2, 2.0, -math.pi):
        rot = torch.tensor([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]],
                           dtype=torch.float64)
        assert torch.equal(behavior_weights(delta @ rot.T, mask, v0), base)


def test_stationary_frame_never_fires_general_slowing():
    delta, mask = trajectory([0.0] * 50)
    masks = trigger_masks(delta, mask, torch.tensor([0.0]))
    assert not masks["dccl/general_slowing"].item()
    assert behavior_weights(delta, mask, torch.tensor([0.0])).item() == 1.0


def test_general_slowing_threshold():
    cfg = ReweightingConfig()
    v0 = torch.tensor([10.0])
    for floor, fires in ((7.1, False), (6.9, True)):
        speeds = torch.linspace(10.0, floor, 50).tolist()  # gentle: never below -1.5 m/s² for long
        delta, mask = trajectory(speeds)
        assert trigger_masks(delta, mask, v0, cfg)["dccl/general_slowing"].item() is fires


def test_stop_then_launch_gets_the_product_of_both_factors():
    cfg = ReweightingConfig(dccl=DCCLConfig(w_hard_brake=3.0), accl=ACCLConfig(w_launch=4.0), w_max=15.0)
    # Creeping at 0.5 m/s, stop in one step (-5 m/s²: hard brake), wait, then +1 m/s² for 2 s (launch).
    speeds = [0.5, 0.0, 0.0, 0.0] + [0.1 * (i + 1) for i in range(20)]
    speeds += [speeds[-1]] * (50 - len(speeds))
    delta, mask = trajectory(speeds)
    v0 = torch.tensor([0.5])
    masks = trigger_masks(delta, mask, v0, cfg)
    assert masks["dccl/hard_brake"].item() and masks["accl/launch_from_rest"].item()
    assert behavior_weights(delta, mask, v0, cfg).item() == pytest.approx(3.0 * 4.0)
    clipped = ReweightingConfig(dccl=cfg.dccl, accl=cfg.accl, w_max=10.0)
    assert behavior_weights(delta, mask, v0, clipped).item() == 10.0
    only_dccl = ReweightingConfig(weighters=["dccl"], dccl=cfg.dccl, accl=cfg.accl)
    assert behavior_weights(delta, mask, v0, only_dccl).item() == 3.0


def test_launch_needs_its_duration():
    v0 = torch.tensor([0.0])
    for steps, fires in ((9, False), (10, True)):  # tau_launch = 1.0 s = 10 accelerations > 0.5 m/s²
        speeds = [0.0] + [0.1 * (i + 1) for i in range(steps)]
        speeds += [speeds[-1]] * (50 - len(speeds))
        delta, mask = trajectory(speeds)
        assert trigger_masks(delta, mask, v0)["accl/launch_from_rest"].item() is fires


def test_weights_always_within_one_and_w_max():
    gen = torch.Generator().manual_seed(1)
    delta = torch.randn(256, 50, 2, generator=gen) * 2.0
    mask = torch.arange(50)[None] < torch.randint(0, 51, (256, 1), generator=gen)
    v0 = torch.rand(256, generator=gen) * 20
    for w_max in (1.0, 3.0, 15.0):
        w = behavior_weights(delta, mask, v0, ReweightingConfig(w_max=w_max))
        assert (w >= 1).all() and (w <= w_max).all()
    assert (behavior_weights(delta, mask, v0, ReweightingConfig(weighters=[])) == 1).all()


def test_unknown_weighter_names_the_config_key():
    delta, mask = trajectory([1.0] * 50)
    with pytest.raises(KeyError, match="reweighting.weighters.*curvy"):
        behavior_weights(delta, mask, torch.tensor([1.0]), ReweightingConfig(weighters=["curvy"]))


def test_a_new_weighter_plugs_in_through_the_registry():
    @register_weighter("always_two")
    def always_two(future_delta, future_mask, v0, config):
        return {"everything": (torch.ones(future_delta.shape[0], dtype=torch.bool), 2.0)}

    try:
        delta, mask = trajectory([10.0] * 50)
        cfg = ReweightingConfig(weighters=["dccl", "always_two"])
        assert behavior_weights(delta, mask, torch.tensor([10.0]), cfg).item() == 2.0
        assert trigger_masks(delta, mask, torch.tensor([10.0]), cfg, cfg.weighters)["always_two/everything"].item()
    finally:
        WEIGHTERS.pop("always_two")


def test_weighted_masked_mean_with_ones_is_bit_for_bit_the_plain_masked_mean():
    gen = torch.Generator().manual_seed(2)
    loss = torch.rand(37, 50, generator=gen) * 3
    mask = torch.arange(50)[None] < torch.randint(1, 51, (37, 1), generator=gen)
    plain = (loss * mask.float()).sum() / mask.float().sum()
    assert torch.equal(weighted_masked_mean(loss, mask, torch.ones(37)), plain)
    assert torch.equal(weighted_masked_mean(loss, mask, None), plain)


def test_weighted_masked_mean_known_answer_and_scale_invariance():
    loss = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
    mask = torch.tensor([[True, True], [True, False]])
    w = torch.tensor([1.0, 3.0])
    # Σ m·w·ℓ = 1 + 2 + 9 = 12, Σ m·w = 1 + 1 + 3 = 5.
    assert weighted_masked_mean(loss, mask, w).item() == pytest.approx(2.4)
    for c in (0.5, 7.0, 1e3):
        assert torch.allclose(weighted_masked_mean(loss, mask, c * w), weighted_masked_mean(loss, mask, w))
    assert weighted_masked_mean(loss, torch.zeros_like(mask), w).item() == 0.0


def _ddp_gradient(rank, world, xs, ys, ms, ws):
    from torch.nn.parallel import DistributedDataParallel as DDP

    torch.manual_seed(0)
    model = DDP(torch.nn.Linear(3, 1, bias=False))
    pred = model(xs[rank]).squeeze(-1)
    loss = weighted_masked_mean((pred - ys[rank]) ** 2, ms[rank], ws[rank])
    loss.backward()
    return loss.detach().clone(), model.module.weight.grad.clone()


@pytest.mark.ddp
def test_ddp_gradient_equals_single_process_on_the_concatenated_batch():
    gen = torch.Generator().manual_seed(3)
    sizes = (3, 5)  # ranks hold different batch sizes and different numbers of valid steps
    xs = [torch.randn(n, 4, 3, generator=gen) for n in sizes]
    ys = [torch.randn(n, 4, generator=gen) for n in sizes]
    ms = [torch.tensor([[1, 1, 0, 0], [1, 0, 0, 0], [1, 1, 1, 1]], dtype=torch.bool),
          torch.tensor([[1, 1, 1, 0]] * 2 + [[1, 0, 0, 0]] * 3, dtype=torch.bool)]
    ws = [torch.tensor([1.0, 4.0, 2.0]), torch.tensor([15.0, 1.0, 1.0, 3.0, 1.0])]
    results = run_on_ranks(_ddp_gradient, xs, ys, ms, ws)

    torch.manual_seed(0)
    model = torch.nn.Linear(3, 1, bias=False)
    pred = model(torch.cat(xs)).squeeze(-1)
    loss = weighted_masked_mean((pred - torch.cat(ys)) ** 2, torch.cat(ms), torch.cat(ws))
    loss.backward()
    for _rank_loss, rank_grad in results:
        assert torch.allclose(rank_grad, model.weight.grad, atol=1e-6)
    # The mean of the per-rank values (what sync_dist logs) is the global loss.
    assert torch.allclose(sum(r[0] for r in results) / 2, loss.detach(), atol=1e-6)
