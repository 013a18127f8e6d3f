"""What the weight average costs the main job: a training step of the tiny AUX model (forward, backward, clip,
AdamW) with and without the EMA update that ``base.yaml``'s ``EMAWeightAveraging`` runs after it (torch's
``AveragedModel`` with ``get_ema_avg_fn(0.99)``, over the parameters and buffers), timed in alternating single
steps in one process. The step ratio bounds the main job's: the EMA adds nothing to test or closed loop, which
evaluate one set of weights either way (target: main job <= 1.10x).
"""

from __future__ import annotations

import torch
from bench_train import _batches, _step_fn
from common import alternating_medians, timeit, tiny_config, write_result
from torch.optim.swa_utils import AveragedModel, get_ema_avg_fn

from redlight.model.vla import VLA


def main() -> dict:
    batches = _batches(8)
    step, other = _step_fn(True, batches), _step_fn(True, batches)
    # _step_fn keeps its model in its closure: the update averages a model of the same shape, at the same cost.
    model = VLA(tiny_config(True))
    average = AveragedModel(model, avg_fn=get_ema_avg_fn(0.99), use_buffers=True)

    def with_ema():
        other()
        average.update_parameters(model)

    plain, averaged = alternating_medians(step, with_ema, pairs=40)
    # The update alone, the only work the callback adds to a step: its share of a step bounds the cost even
    # on a loaded machine, where whole steps vary more than the update costs.
    update = timeit(lambda: average.update_parameters(model), repeat=50, warmup=5)
    params = sum(p.numel() for p in model.parameters())
    return write_result("ema", {"step_s": round(plain, 5), "step_with_ema_s": round(averaged, 5),
                                "ratio": round(averaged / plain, 4), "update_s": round(update, 6),
                                "update_share_of_step": round(update / plain, 5), "parameters": params,
                                "torch_threads": torch.get_num_threads()})


if __name__ == "__main__":
    main()
