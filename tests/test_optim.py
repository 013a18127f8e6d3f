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


def test_parameter_groups_decay_and_multipliers():
    model = torch.nn.Module()
    model.vla = VLA()
    groups = parameter_groups(model, OptimConfig(weight_decay=0.05, lr_multipliers={"vla.vision": 0.1}), 1e-3)
    names = {id(p): n for n, p in model.named_parameters()}
    for g in groups:
        for p in g["params"]:
            n = names[id(p)]
            parts = ("embed", "position", "placeholders", "queries", "norm")
            no_decay = p.ndim < 2 or any(k in n.lower() for k in parts)
            assert g["weight_decay"] == (0.0 if no_decay else 0.05), n
            assert g["lr"] == pytest.approx(1e-4 if n.startswith("vla.vision") else 1e-3), n
    covered = sum(len(g["params"]) for g in groups)
    assert covered == sum(1 for p in model.parameters() if p.requires_grad)
    opt = build_optimizer(model, OptimConfig(), 32, 100)
    assert isinstance(opt["optimizer"], torch.optim.AdamW) and opt["lr_scheduler"]["interval"] == "step"
