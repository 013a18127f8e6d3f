"""BR overhead: behavior weights + weighted_masked_mean vs the tiny model's forward+backward, batch 64, for the
paper's DCCL+ACCL and for all four weighters (DCCL, ACCL, rule, lateral)."""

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

    # Distinct tensors on every call, as in training: the event memo that `rule` shares with dccl/accl must
    # only help within one call, never across timing repeats.
    copies = [{k: v.clone() if isinstance(v, torch.Tensor) else v for k, v in batch.items()} for _ in range(7)]
    turn = iter(range(10**9))

    def reweighter(weighters):
        cfg = ReweightingConfig(weighters=weighters)

        def reweight():
            b = copies[next(turn) % len(copies)]
            w = behavior_weights(b["future_delta"], b["future_mask"], b["v0"], cfg, fields=b)
            for _ in range(3):  # the three trajectory terms
                weighted_masked_mean(loss, batch["future_mask"], w)

        return reweight

    t_step = timeit(step, repeat=7)
    t_br = timeit(reweighter(["dccl", "accl"]), repeat=50)
    t_all = timeit(reweighter(["dccl", "accl", "rule", "lateral"]), repeat=50)
    return write_result("reweighting", {"batch_size": 64, "fwd_bwd_ms": round(1e3 * t_step, 2),
                                        "weights_and_reduction_ms": round(1e3 * t_br, 3),
                                        "overhead_fraction": round(t_br / t_step, 5),
                                        "under_1_percent": t_br / t_step < 0.01,
                                        "all_four_weighters_ms": round(1e3 * t_all, 3),
                                        "all_four_overhead_fraction": round(t_all / t_step, 5),
                                        "all_four_under_1_percent": t_all / t_step < 0.01})


if __name__ == "__main__":
    main()
