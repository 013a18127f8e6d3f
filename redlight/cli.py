"""One CLI: ``redlight fit|validate|test|predict --config ...`` (LightningCLI) and the project's own verbs
``data``, ``calibrate``, ``evaluate``, ``sweep``, ``report``, ``closed-loop``, ``dagger``.

Lightning >= 2.5.1 ships no ``lightning fit`` command (that name belongs to lightning-sdk), so the
project's form of ``lightning fit --config X`` is ``redlight fit --config X``.
"""

from __future__ import annotations

import sys

PROJECT_VERBS = ("data", "calibrate", "evaluate", "sweep", "report", "closed-loop", "dagger")


def stage_config_name(stage) -> str:
    """The file a stage's resolved config is saved to in the run folder: ``config.yaml`` for fit (the run's
    config, what ``predict`` and ``test`` start from), ``<stage>_config.yaml`` for the others. ``stage`` is a
    name or Lightning's ``TrainerFn``."""
    name = str(getattr(stage, "value", stage))
    return "config.yaml" if name == "fit" else f"{name}_config.yaml"


def _run_config_callback():
    from lightning.pytorch.cli import SaveConfigCallback

    from redlight.atomic import atomic_write_bytes

    class RunConfigCallback(SaveConfigCallback):
        """Saves each stage's resolved config into ``trainer.default_root_dir`` (the run folder) whatever the
        logger, as ``stage_config_name(stage)``: the test stage never overwrites the fit config."""

        def __init__(self, *args, **kwargs):
            kwargs["save_to_log_dir"] = False
            super().__init__(*args, **kwargs)

        def save_config(self, trainer, pl_module, stage: str) -> None:
            if trainer.is_global_zero:
                from pathlib import Path

                text = self.parser.dump(self.config, skip_none=False)
                atomic_write_bytes(Path(trainer.default_root_dir) / stage_config_name(stage), text.encode())

    return RunConfigCallback


def lightning_cli(args: list[str] | None = None, run: bool = True):
    """The LightningCLI over RedLightModule and any DrivingDataModule subclass."""
    from lightning.pytorch.cli import LightningCLI

    from redlight.data.datamodule import DrivingDataModule
    from redlight.module import RedLightModule

    return LightningCLI(
        RedLightModule,
        DrivingDataModule,
        subclass_mode_data=True,
        save_config_callback=_run_config_callback(),
        save_config_kwargs={"overwrite": True},
        args=args,
        run=run,
        auto_configure_optimizers=False,
    )


def main(argv: list[str] | None = None) -> None:
    words = list(sys.argv[1:] if argv is None else argv)
    if words and words[0] in PROJECT_VERBS:
        from redlight.commands import run_project_verb

        sys.exit(run_project_verb(words))
    lightning_cli(argv)


if __name__ == "__main__":
    main()
