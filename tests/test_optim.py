import math

import pytest
import torch

from redlight.model.vla import VLA
from redlight.optim import OptimConfig, build_optimizer, parameter_groups, scaled_lr, warmup_hold_cosine


def test_schedule_shape():
    cfg = OptimConfig(warmup_steps=10, hold_steps=5, min_lr_ratio=0.1)
    assert warmup_hold_cosine(0, 100, cfg) == pytest.approx(0.1)
    assert warmup_hold_cosine(9, 100, cfg) == pytest.approx(1.0)
    assert warmup_hold_cosine(12, 100, cfg) == 1.0
    expected = 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * 42 / 85))
    assert warmup_hold_cosine(15 + 85 // 2, 100, cfg) == pytest.approx(expected)
    assert warmup_hold_cosine(100, 100, cfg) == pytest.approx(0.1)
    assert warmup_hold_cosine(500, 100, cfg) == pytest.approx(0.1)


def test_lr_scaling_rules():
    assert scaled_lr(OptimConfig(lr=1e-3, reference_batch_size=32, lr_scaling="linear"), 128) == pytest.approx(4e-3)
    assert scaled_lr(OptimConfig(lr=1e-3, reference_batch_size=32, lr_scaling="sqrt"), 128) == pytest.approx(2e-3)
    assert scaled_lr(OptimConfig(lr=1e-3, lr_scaling="none"), 128) == 1e-3


def tiny_full():
    """The CPU default's shape: both towers random and fully trained."""
    from redlight.model.backbone import TowerConfig
    from redlight.model.encoders import VisionConfig
    from redlight.model.vla import VLAConfig, _tiny_qwen3

    vision = VisionConfig()
    vision.tower.train_mode = "full"
    model = torch.nn.Module()
    model.vla = VLA(VLAConfig(vision=vision, llm=TowerConfig(config=_tiny_qwen3(), train_mode="full")))
    return model


def _groups_by_name(model, cfg, lr=1e-3):
    names = {id(p): n for n, p in model.named_parameters()}
    return {names[id(p)]: g for g in parameter_groups(model, cfg, lr) for p in g["params"]}


def test_weight_decay_follows_the_layer_type_not_the_name():
    model = tiny_full()
    by_name = _groups_by_name(model, OptimConfig(weight_decay=0.05))
    decayed = {n for n, g in by_name.items() if g["weight_decay"] == 0.05}
    # Linear layers whose names contain "embed" are weight matrices: they decay.
    assert {"vla.decoder.motion_embed.weight", "vla.decoder.start_embed.weight", "vla.vision.proj.weight"} <= decayed
    # Biases, norms, embedding tables, learned tokens and positions do not.
    for name in ("vla.decoder.motion_embed.bias", "vla.decoder.norm.weight", "vla.queries", "vla.rules.placeholders",
                 "vla.decoder.position", "vla.segment_embedding", "vla.vision.frame_embedding",
                 "vla.vision.tower.embeddings.position_embedding.weight"):
        assert name in by_name and name not in decayed, name
    # Qwen3's RMSNorm weights are 1-D; the SigLIP patch embedding is a convolution (it decays).
    assert not any("norm" in n.lower() and n in decayed for n in by_name)
    conv = [n for n in by_name if "patch_embedding.weight" in n]
    assert conv and all(n in decayed for n in conv)
    assert sum(1 for _ in by_name) == sum(1 for p in model.parameters() if p.requires_grad)


def test_the_longest_matching_prefix_wins_whatever_the_order():
    model = torch.nn.Module()
    model.vla = VLA()
    for multipliers in ({"vla": 0.5, "vla.vision": 0.1}, {"vla.vision": 0.1, "vla": 0.5}):
        by_name = _groups_by_name(model, OptimConfig(lr_multipliers=multipliers))
        assert by_name["vla.vision.proj.weight"]["lr"] == pytest.approx(1e-4)
        assert by_name["vla.decoder.position"]["lr"] == pytest.approx(5e-4)
    # Prefixes match on module boundaries: "vla.vis" names no module.
    by_name = _groups_by_name(model, OptimConfig(lr_multipliers={"vla.vis": 0.1}))
    assert by_name["vla.vision.proj.weight"]["lr"] == pytest.approx(1e-3)


def test_the_default_trains_the_random_tiny_towers_at_the_full_rate():
    model = torch.nn.Module()
    model.vla = VLA()
    assert {g["lr"] for g in _groups_by_name(model, OptimConfig()).values()} == {1e-3}
    opt = build_optimizer(model, OptimConfig(), 32, 100)
    assert isinstance(opt["optimizer"], torch.optim.AdamW) and opt["lr_scheduler"]["interval"] == "step"
