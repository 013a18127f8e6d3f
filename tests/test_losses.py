import pytest
import torch
from ddp_helpers import run_on_ranks

from redlight.losses import AuxLossConfig, LossConfig, aux_losses, primary_losses, total_loss
from redlight.model.action_decoder import DecoderConfig, motion_targets
from redlight.model.rule_tokens import AuxTaskConfig, RuleTokens
from redlight.reweighting import ReweightingConfig, weighted_masked_mean


def fake_batch(b=6, gen=None, positives=True):
    gen = gen or torch.Generator().manual_seed(0)
    delta = torch.rand(b, 50, 2, generator=gen) * 0.5
    mask = torch.arange(50)[None] < torch.randint(5, 51, (b, 1), generator=gen)
    delta = delta * mask[..., None]
    angle = torch.rand(b, generator=gen)
    return {
        "future_delta": delta, "future_mask": mask, "v0": delta[:, 0].norm(dim=-1) / 0.1,
        "tl_state": torch.tensor([2, 1, 0, 0, 2, 1][:b]) if positives else torch.zeros(b, dtype=torch.long),
        "stop_line_present": torch.ones(b, dtype=torch.bool) if positives else torch.zeros(b, dtype=torch.bool),
        "stop_line_rho": torch.linspace(5, 45, b),
        "stop_line_sincos": torch.stack([torch.sin(angle), torch.cos(angle)], -1),
        "sample_id": [f"s{i}" for i in range(b)],
    }


def fake_outputs(batch, gen, aux=True):
    b = batch["future_delta"].shape[0]
    dec = DecoderConfig()
    out = {"delta": torch.randn(b, 50, 2, generator=gen, requires_grad=True),
           "accel_logits": torch.randn(b, 50, dec.accel_bins, generator=gen),
           "heading_logits": torch.randn(b, 50, dec.heading_bins, generator=gen)}
    if aux:
        out.update({"tl_presence_logit": torch.randn(b, generator=gen), "tl_color_logit": torch.randn(b, generator=gen),
                    "sl_presence_logit": torch.randn(b, generator=gen), "sl_rho_hat": torch.rand(b, generator=gen),
                    "sl_orient_hat": torch.randn(b, 2, generator=gen)})
    return out


def test_total_is_exactly_the_primary_masked_mean_with_br_and_aux_off():
    gen = torch.Generator().manual_seed(1)
    batch = fake_batch(gen=gen)
    out = fake_outputs(batch, gen, aux=False)
    cfg = LossConfig(reweighting=ReweightingConfig(weighters=[]))
    total = total_loss(out, batch, cfg, DecoderConfig())
    parts = primary_losses(out, batch, torch.ones(6), cfg.primary, DecoderConfig())
    expected = (cfg.primary.displacement * parts["displacement"] + cfg.primary.accel_ce * parts["accel_ce"]
                + cfg.primary.heading_ce * parts["heading_ce"])
    assert torch.equal(total["loss"], expected)
    assert not any(k.startswith("aux_") for k in total)
    reg = torch.nn.functional.smooth_l1_loss(out["delta"], batch["future_delta"], reduction="none", beta=0.1).sum(-1)
    m = batch["future_mask"].float()
    assert torch.equal(parts["displacement"], (reg * m).sum() / m.sum())


def test_behavior_weights_touch_only_trajectory_terms():
    gen = torch.Generator().manual_seed(2)
    batch = fake_batch(gen=gen)
    out = fake_outputs(batch, gen)
    on = total_loss(out, batch, LossConfig(), DecoderConfig())
    off = total_loss(out, batch, LossConfig(reweighting=ReweightingConfig(weighters=[])), DecoderConfig())
    for k in on:
        if k.startswith("aux_"):
            assert torch.equal(on[k], off[k])


def test_aux_gated_terms_known_answers():
    batch = fake_batch()
    b = 6
    out = {"tl_presence_logit": torch.zeros(b), "tl_color_logit": torch.zeros(b),
           "sl_presence_logit": torch.zeros(b), "sl_rho_hat": batch["stop_line_rho"] / 40,
           "sl_orient_hat": batch["stop_line_sincos"].clone()}
    losses = aux_losses(out, batch, AuxLossConfig(), LossConfig().targets)
    assert losses["tl_presence"].item() == pytest.approx(torch.log(torch.tensor(2.0)).item())
    assert losses["sl_distance"].item() == 0.0 and losses["sl_orientation"].item() == 0.0
    assert losses["sl_circle"].item() == pytest.approx(0.0, abs=1e-10)


def test_no_positives_gives_a_zero_that_stays_in_the_graph():
    gen = torch.Generator().manual_seed(3)
    heads = RuleTokens(AuxTaskConfig(), d_model=8)
    states = torch.randn(4, 3, 8, generator=gen)
    out = heads(states)
    losses = aux_losses(out, fake_batch(4, positives=False), AuxLossConfig(), LossConfig().targets)
    assert losses["tl_color"].item() == 0.0 and losses["sl_distance"].item() == 0.0
    assert losses["tl_color"].requires_grad and losses["sl_distance"].requires_grad
    sum(losses.values()).backward()
    assert all(p.grad is not None for p in [*heads.tl_head.parameters(), *heads.sl_head.parameters()])


def test_negative_coefficient_is_rejected():
    with pytest.raises(ValueError, match="aux_loss.sl_circle"):
        AuxLossConfig(sl_circle=-1.0)


def test_motion_targets_known_bins():
    cfg = DecoderConfig(accel_bins=12, accel_range=(-6.0, 6.0), heading_bins=3, heading_range=(-0.03, 0.03))
    delta = torch.tensor([[[1.0, 0.0], [1.1, 0.0], [1.1, 0.022]]])  # 10 -> 11 m/s (+10 m/s²: top bin)
    acc, head = motion_targets(delta, torch.tensor([10.0]), cfg)
    assert acc.tolist() == [[6, 11, 6]]  # 0 m/s² -> bin 6; +10 clamps to 11; ~0 -> 6
    assert head.tolist() == [[1, 1, 2]]  # heading change 0.02 rad -> top bin


class TinyRuleModel(torch.nn.Module):
    """Context -> bus with the rule placeholders -> a mixing layer -> rule heads (stands in for the LLM)."""

    def __init__(self):
        super().__init__()
        self.rules = RuleTokens(AuxTaskConfig(), d_model=8)
        self.mix = torch.nn.Linear(8, 8)

    def forward(self, context):
        bus = torch.cat([context, self.rules.tokens(context.shape[0])], dim=1)
        hidden = torch.tanh(self.mix(bus)).cumsum(dim=1)  # causal-ish mixing: rule slots see the context
        return self.rules(hidden[:, -self.rules.count :])


def _aux_ddp_step(rank, world):
    from torch.nn.parallel import DistributedDataParallel as DDP

    torch.manual_seed(0)
    model = DDP(TinyRuleModel())
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    batch = fake_batch(4, positives=(rank == 1))  # rank 0 has no TL and no SL positives
    for step in range(3):  # DDP raises on the next step if a parameter went unused
        context = torch.randn(4, 5, 8, generator=torch.Generator().manual_seed(step + 10 * rank))
        loss = sum(aux_losses(model(context), batch, AuxLossConfig(), LossConfig().targets).values())
        opt.zero_grad()
        loss.backward()
        opt.step()
    return [p.detach().clone() for p in model.parameters()]


@pytest.mark.ddp
def test_ddp_rank_without_positives_completes_and_stays_in_sync():
    params = run_on_ranks(_aux_ddp_step, timeout_s=90)
    for a, b in zip(*params):
        assert torch.equal(a, b)


@pytest.mark.ddp
def test_weighted_mean_is_global_under_ddp_for_gated_terms():
    # Positives on only one rank: the gated term must equal the single-process mean over all positives.
    results = run_on_ranks(_gated_term, timeout_s=60)
    full = weighted_masked_mean(torch.tensor([1.0, 2.0, 3.0, 4.0]), torch.tensor([False, False, True, True]))
    assert torch.allclose(sum(results) / 2, full)


def _gated_term(rank, world):
    loss = torch.tensor([[1.0, 2.0], [3.0, 4.0]][rank])
    mask = torch.tensor([[False, False], [True, True]][rank])
    return weighted_masked_mean(loss, mask)
