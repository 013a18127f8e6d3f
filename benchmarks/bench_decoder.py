"""Cost of the decoder training modes and the kinematic output against plain teacher forcing with the
free-delta output (main's decoder): Baseline training step on the tiny config, batch 32. Single steps of
each variant alternate with the reference, so the machine's drift cancels in the ratios. Also the default
kinematic targets (absolute) against residual ones, teacher forcing + kinematic."""

from __future__ import annotations

from bench_train import _batches, _step_fn
from common import alternating_medians, write_result

VARIANTS = [("teacher_forcing", "kinematic"), ("noisy_teacher", "kinematic"), ("rollout", "kinematic"),
            ("context_only", "kinematic"), ("rollout", "delta")]


def main(pairs: int = 12) -> dict:
    batches = _batches(6)
    reference = _step_fn(False, batches, ("teacher_forcing", "delta"))
    result = {"batch_size": 32}
    for training, output in VARIANTS:
        t_ref, t_var = alternating_medians(reference, _step_fn(False, batches, (training, output)), pairs)
        result[f"{training}+{output}_over_teacher_forcing+delta"] = round(t_var / t_ref, 3)
    residual = _step_fn(False, batches, ("teacher_forcing", "kinematic"), "residual")
    t_res, t_abs = alternating_medians(residual, _step_fn(False, batches, ("teacher_forcing", "kinematic"), "absolute"),
                                       pairs)
    result["absolute_over_residual_targets"] = round(t_abs / t_res, 3)
    return write_result("decoder", result)


if __name__ == "__main__":
    print(main())
