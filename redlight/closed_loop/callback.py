"""``ClosedLoopAfterTest``: the closed loop at the end of ``redlight test``, in the same process.

The sweep's combined stage: the test has just built the datamodule and loaded the checkpoint into the model,
so driving it right after costs neither a second interpreter start (torch, Lightning, transformers) nor a
second checkpoint load. It runs on global rank 0 only, after ``metrics.json`` exists, and drives only the
modes whose result is absent or answers another request (``modes.missing_modes``).
"""

from __future__ import annotations

from pathlib import Path

import lightning as L

from redlight.closed_loop.modes import MODE_FOLDERS, DriveRequest, missing_modes


class ClosedLoopAfterTest(L.Callback):
    """Drive the tested model in closed loop when ``trainer.test`` ends.

    Args:
        scenarios: the first N sequences of ``split`` (None: all of them).
        lateral: the lateral modes to drive (``policy``, ``lane``), each into its folder under ``out``.
        split: the split whose sequences are the scenarios.
        out: the folder holding the modes' folders (None: ``trainer.default_root_dir``, the run folder).
        replan_s: the replanning period (s).
        batch_size: scenarios simulated together.
        resamples: bootstrap resamples of the closed-loop CIs.
    """

    def __init__(self, scenarios: int | None = None, lateral: list[str] | None = None, split: str = "test",
                 out: str | None = None, replan_s: float = 0.5, batch_size: int = 64, resamples: int = 1000):
        self.request = DriveRequest(split=split, scenarios=scenarios, lateral=tuple(lateral or MODE_FOLDERS),
                                    replan_s=replan_s, batch_size=batch_size, resamples=resamples)
        self.out = out
        self.written: dict[str, Path] = {}

    def on_test_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not trainer.is_global_zero or trainer.sanity_checking:
            return
        from dataclasses import replace

        from redlight.closed_loop.command import drive_module

        folder = Path(self.out or trainer.default_root_dir)
        todo = missing_modes(folder, self.request)
        if not todo:
            return
        logger = trainer.logger
        experiment = getattr(logger, "experiment", None) if type(logger).__name__.endswith("WandbLogger") else None
        self.written = drive_module(pl_module, trainer.datamodule, replace(self.request, lateral=tuple(todo)),
                                    lambda mode: folder / MODE_FOLDERS[mode], experiment=experiment)
