"""One CLI: ``redlight fit|validate|test|predict --config ...`` (LightningCLI) and the project's own verbs
``data``, ``calibrate``, ``evaluate``, ``sweep``, ``report``.

Lightning >= 2.5.1 ships no ``lightning fit`` command (that name belongs to lightning-sdk), so the
project's form of ``lightning fit --config X`` is ``redlight fit --config X``.
"""

from __future__ import annotations

import sys

PROJECT_VERBS = ("data", "calibrate", "evaluate", "sweep", "report")


def lightning_cli(args: list[str] | None = None, run: bool = True):
    """The LightningCLI over RedLightModule and any DrivingDataModule subclass."""
    from lightning.pytorch.cli import LightningCLI

    from redlight.data.datamodule import DrivingDataModule
    from redlight.module import RedLightModule

    return LightningCLI(
        RedLightModule,
        DrivingDataModule,
        subclass_mode_data=True,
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
