"""Data: generation time of the default-size dataset, with the counterfactual (light-swapped) frames against
without (target <= 1.5x), with world v4's decision frames against without them, with recovery frames
(half the training frames perturbed) against without, and the loader's rate.

Generation is timed on ``--sequences`` (default 2,000) with 2 workers; the loader rate is samples/s of the
training DataLoader (batch 32) including decoding and collation."""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time

from common import bench_dataset, write_result


def main(sequences: int = 2000) -> dict:
    from redlight.data.datamodule import DrivingDataModule
    from redlight.data.synthetic.generate import generate_dataset
    from redlight.data.synthetic.world import DecisionFrameConfig, RecoveryConfig, WorldConfig

    times = {}
    tmp = tempfile.mkdtemp()
    no_decision = WorldConfig(decision_frames=DecisionFrameConfig(0, 0, 0))
    try:
        for name, world in (("without", WorldConfig(counterfactual_frames=False)), ("with", WorldConfig()),
                            ("without_decision_frames", no_decision),
                            ("with_recovery_frames", WorldConfig(recovery=RecoveryConfig(share=0.5)))):
            t = time.perf_counter()
            generate_dataset(f"{tmp}/{name}", sequences=sequences, seed=5, config=world, workers=2, progress=False)
            times[name] = time.perf_counter() - t
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    gen_s = times["with"]
    dm = DrivingDataModule(str(bench_dataset()), batch_size=32, num_workers=0)
    loader = dm.train_dataloader()
    t, n = time.perf_counter(), 0
    for _ in range(3):
        for batch in loader:
            n += len(batch["sample_id"])
    rate = n / (time.perf_counter() - t)
    return write_result("data", {"sequences": sequences, "generate_seconds": round(gen_s, 2),
                                 "generate_without_counterfactual_seconds": round(times["without"], 2),
                                 "counterfactual_over_without": round(gen_s / times["without"], 3),
                                 "generate_without_decision_frames_seconds": round(times["without_decision_frames"], 2),
                                 "decision_frames_over_without": round(gen_s / times["without_decision_frames"], 3),
                                 "generate_with_recovery_frames_seconds": round(times["with_recovery_frames"], 2),
                                 "recovery_frames_over_without": round(times["with_recovery_frames"] / gen_s, 3),
                                 "generate_under_2_min": gen_s < 120, "loader_samples_per_s": round(rate, 1)})


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--sequences", type=int, default=2000)
    main(parser.parse_args().sequences)
