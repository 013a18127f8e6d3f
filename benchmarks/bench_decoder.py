"""Cost of the decoder training modes and the kinematic output against plain teacher forcing with the
free-delta output (main's decoder): Baseline training step on the tiny config, batch 32. Single steps of
each variant alternate with the reference, so the machine's drift cancels in the ratios."""

from __future__ import annotations

import statistics
import time

from bench_train import _batches, _step_fn
from common import write_result

VARIANTS = [("teacher_forcing", "kinematic"), ("noisy_teacher", "kinematic"), ("rollout", "kinematic"),
            ("context_only", "kinematic"), ("rollout", "delta")]


def main(pairs: int = 12) -> dict:
    batches = _batches(6)
    reference = _step_fn(False, batches, ("teacher_forcing", "delta"))
    result = {"batch_size": 32}
    for training, output in VARIANTS:
        variant = _step_fn(False, batches, (training, output))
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
