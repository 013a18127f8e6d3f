"""BR overhead: behavior weights + weighted_masked_mean vs the tiny model's forward+backward, batch 64."""

from __future__ import annotations

import torch
from common import bench_dataset, timeit, tiny_config, write_result


def main() -> dict:
    from redlight.data.datamodule import DrivingDataModule
    from redlight.losses import LossConfig, total_loss
    from redlight.model.vla import VLA
    from redlight.reweighting import ReweightingConfig, behavior_weights, weighted_masked_mean

    torch.manual_seed(0)
    batch = next(iter(DrivingDataModule(str(bench_dataset()), batch_size=64).train_dataloader()))
    model = VLA(tiny_config(full=True))
    cfg = LossConfig()

    def step():
        model.zero_grad(set_to_none=True)
        total_loss(model(batch), batch, cfg, model.cfg.decoder)["loss"].backward()

    loss = torch.rand(64, 50)

    def reweight():
        w = behavior_weights(batch["future_delta"], batch["future_mask"], batch["v0"], ReweightingConfig())
        for _ in range(3):  # the three trajectory terms
            weighted_masked_mean(loss, batch["future_mask"], w)

    t_step, t_br = timeit(step, repeat=7), timeit(reweight, repeat=50)
    return write_result("reweighting", {"batch_size": 64, "fwd_bwd_ms": round(1e3 * t_step, 2),
                                        "weights_and_reduction_ms": round(1e3 * t_br, 3),
                                        "overhead_fraction": round(t_br / t_step, 5),
                                        "under_1_percent": t_br / t_step < 0.01})


if __name__ == "__main__":
    main()
