"""Lightning callbacks: the predictions writer, W&B tables/overlays at validation, and the progress file a sweep
watches."""

from __future__ import annotations

import os
from pathlib import Path

import lightning as L
import numpy as np
import torch
from lightning.pytorch.callbacks import BasePredictionWriter, ModelCheckpoint

from redlight.atomic import atomic_path

PREDICTION_KEYS = ("future_delta", "tl_presence_logit", "tl_color_logit", "sl_presence_logit", "sl_rho_hat",
                   "sl_orient_hat", "swapped_future_delta", "swapped_tl_color_logit", "sensitivity_rows",
                   "route_shifted_future_delta", "history_bent_future_delta")
"""What ``redlight predict`` writes; ``swapped_*`` are the counterfactual probe's rollouts (when the data has
light-swapped frames), ``sensitivity_rows`` and the two ``*_future_delta`` after it the plan-sensitivity
probe's (``metrics/functional/sensitivity.py``)."""


def save_predictions(path: str | Path, sample_ids: list[str], arrays: dict[str, np.ndarray]) -> None:
    """Atomically write a predictions npz: ``sample_id`` (N,) str, ``future_delta`` (N, 50, 2) float32,
    plus any aux outputs."""
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez(tmp, sample_id=np.asarray(sample_ids, dtype=str),
                 **{k: v.astype(np.float32) for k, v in arrays.items()})


class PredictionWriter(BasePredictionWriter):
    """Writes every prediction of ``redlight predict`` into one npz (gathered from all ranks).

    Args:
        output_path: the npz to write; None = ``<trainer.default_root_dir>/predictions.npz``.
    """

    def __init__(self, output_path: str | None = None):
        super().__init__(write_interval="epoch")
        self.output_path = output_path

    def write_on_epoch_end(self, trainer: L.Trainer, pl_module, predictions, batch_indices) -> None:
        batches = predictions[0] if predictions and isinstance(predictions[0], list) else predictions
        ids = [sid for b in batches for sid in b["sample_id"]]
        # A batch without counterfactual rows has no swapped_* keys: its rows repeat their own prediction,
        # exactly as rows without a counterfactual do inside a batch that has some.
        arrays = {k: torch.cat([b[k] if k in b else b[k.removeprefix("swapped_")] for b in batches]).numpy()
                  for k in PREDICTION_KEYS if any(k in b for b in batches)}
        if trainer.world_size > 1:
            gathered = [None] * trainer.world_size
            torch.distributed.all_gather_object(gathered, (ids, arrays))
            ids = [i for g in gathered for i in g[0]]
            arrays = {k: np.concatenate([g[1][k] for g in gathered]) for k in arrays}
        if trainer.is_global_zero:
            path = self.output_path or os.path.join(trainer.default_root_dir, "predictions.npz")
            order = np.argsort(np.asarray(ids, dtype=str), kind="stable")
            save_predictions(path, [ids[i] for i in order], {k: v[order] for k, v in arrays.items()})
            self.written = path


class RunCheckpoint(ModelCheckpoint):
    """ModelCheckpoint whose default folder is ``<trainer.default_root_dir>/checkpoints`` whatever the logger,
    so a sweep finds ``last.ckpt`` and ``best.ckpt`` of each run in one known place."""

    def setup(self, trainer, pl_module, stage):
        if self.dirpath is None:
            self.dirpath = os.path.join(trainer.default_root_dir, "checkpoints")
        super().setup(trainer, pl_module, stage)


class WandbDashboard(L.Callback):
    """At each validation end: per-bucket, rule and counterfactual-probe tables as ``wandb.Table`` and the
    BEV overlay image, all of the validation that just ran.

    Hooked on ``on_validation_end``: Lightning runs callbacks' ``on_validation_epoch_end`` before the
    module's, which is where this validation's results are computed. Does nothing unless the trainer logs to
    W&B (any WandbLogger). Runs on rank 0 only.
    """

    def on_validation_end(self, trainer, pl_module) -> None:
        from lightning.pytorch.loggers import WandbLogger

        loggers = [lg for lg in trainer.loggers if isinstance(lg, WandbLogger)]
        results = getattr(pl_module, "last_val_results", None)
        if not loggers or not results or not trainer.is_global_zero or trainer.sanity_checking:
            return
        import wandb

        from redlight.metrics.functional.displacement import BUCKETS
        from redlight.report.figures import overlay_figure

        buckets = wandb.Table(columns=["slice", "bucket", "ade@5s", "n"])
        for sl in ("tl", "nontl"):
            for b in (*BUCKETS, "overall"):
                key = f"val/bucket/{sl}/{b}/ade@5s"
                buckets.add_data(sl, b, results.get(key), int(results.get(f"{key}/n", 0)))
        rules = wandb.Table(columns=["metric", "value", "n"])
        for name in ("red_overshoot", "green_false_stop", "stopline_vel_err"):
            key = f"val/rule/{name}"
            rules.add_data(name, results.get(key), int(results.get(f"{key}/n", 0)))
        from redlight.metrics.functional.probe import PROBE_SPECS

        probe = wandb.Table(columns=["metric", "value", "n"])
        for spec in PROBE_SPECS:
            key = f"val/{spec.key}"
            probe.add_data(spec.key.removeprefix("probe/"), results.get(key), int(results.get(f"{key}/n", 0)))
        payload = {"val/tables/buckets": buckets, "val/tables/rules": rules, "val/tables/probe": probe}
        frames = pl_module.qualitative_frames()
        if frames is not None:
            import matplotlib.pyplot as plt

            fig = overlay_figure(frames)
            payload["val/overlays"] = wandb.Image(fig)
            plt.close(fig)
        for lg in loggers:
            lg.experiment.log({**payload, "trainer/global_step": trainer.global_step})


class ProgressFile(L.Callback):
    """Reports the fit's step and the test's batch to ``redlight.progress`` (the file a sweep watches for its
    progress display and its stage times); inert unless the sweep set ``REDLIGHT_PROGRESS_FILE``."""

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        from redlight import progress

        total = trainer.max_steps if trainer.max_steps and trainer.max_steps > 0 else None
        progress.report("fit", trainer.global_step, total, "steps")

    def on_train_end(self, trainer, pl_module) -> None:
        from redlight import progress

        progress.finish("fit")

    def on_test_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0) -> None:
        from redlight import progress

        batches = trainer.num_test_batches[dataloader_idx] if trainer.num_test_batches else None
        progress.report("test", batch_idx + 1, int(batches) if batches not in (None, float("inf")) else None,
                        "batches")

    def on_test_end(self, trainer, pl_module) -> None:
        from redlight import progress

        progress.finish("test")
