"""Cost of the decoder training modes and the kinematic output against plain teacher forcing with the
free-delta output (main's decoder): Baseline training step on the tiny config, batch 32. Single steps of
each variant alternate with the reference, so the machine's drift cancels in the ratios."""

from __future__ import annotations

import statistics
import time

import torch
from bench_train import _batches
from common import tiny_config, write_result

VARIANTS = [("teacher_forcing", "kinematic"), ("noisy_teacher", "kinematic"), ("rollout", "kinematic"),
            ("context_only", "kinematic"), ("rollout", "delta")]


def _step(training: str, output: str, batches):
    from redlight.losses import LossConfig, total_loss
    from redlight.model.vla import VLA
    from redlight.reweighting import ReweightingConfig

    cfg = tiny_config(False)
    cfg.decoder.training, cfg.decoder.output = training, output
    torch.manual_seed(0)
    model = VLA(cfg)
    loss_cfg = LossConfig(reweighting=ReweightingConfig(weighters=[]))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    state = {"i": 0}

    def step():
        batch = batches[state["i"] % len(batches)]
        state["i"] += 1
        opt.zero_grad(set_to_none=True)
        total_loss(model(batch), batch, loss_cfg, model.cfg.decoder)["loss"].backward()
        opt.step()

    return step


def main(pairs: int = 20) -> dict:
    batches = _batches(6)
    reference = _step("teacher_forcing", "delta", batches)
    result = {"batch_size": 32}
    for training, output in VARIANTS:
        variant = _step(training, output, batches)
        for _ in range(2):
            reference(), variant()
        t_ref, t_var = [], []
        for _ in range(pairs):
            t = time.perf_counter()
            reference()
            t_ref.append(time.perf_counter() - t)
            t = time.perf_counter()
            variant()
            t_var.append(time.perf_counter() - t)
        result[f"{training}+{output}_over_teacher_forcing+delta"] = round(
            statistics.median(t_var) / statistics.median(t_ref), 3)
    return write_result("decoder", result)


if __name__ == "__main__":
    print(main())
