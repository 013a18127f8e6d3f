"""W&B logging that works without credentials: offline when none are configured, the same code online."""

from __future__ import annotations

import netrc
import os

from lightning.pytorch.loggers import WandbLogger


def wandb_credentials_present() -> bool:
    """True when W&B could authenticate: WANDB_API_KEY, or an api.wandb.ai entry in ~/.netrc."""
    if os.environ.get("WANDB_API_KEY"):
        return True
    try:
        return netrc.netrc().authenticators("api.wandb.ai") is not None
    except (FileNotFoundError, netrc.NetrcParseError, OSError):
        return False


class RedLightWandbLogger(WandbLogger):
    """Lightning's WandbLogger with auto-offline and the dashboard fields redlight uses.

    Args:
        project: W&B project.
        name: run name.
        save_dir: parent folder of the ``wandb/`` run directory.
        offline: None = offline exactly when no credentials are configured (sync later with
            ``wandb sync DIR/wandb/offline-run-*``).
        group: W&B group (the sweep name); None leaves it to ``WANDB_RUN_GROUP`` (``redlight sweep`` sets it).
        job_type: W&B job type (the condition); None leaves it to ``WANDB_JOB_TYPE``.
        tags: W&B tags; None leaves them to ``WANDB_TAGS``. A None ``name`` likewise reads ``WANDB_NAME``.
        log_model: upload checkpoints as artifacts (see WandbLogger).
    """

    def __init__(
        self,
        project: str = "redlight",
        name: str | None = None,
        save_dir: str = ".",
        offline: bool | None = None,
        group: str | None = None,
        job_type: str | None = None,
        tags: list[str] | None = None,
        log_model: bool = False,
    ):
        if offline is None:
            offline = not wandb_credentials_present()
        self.is_offline = offline
        os.makedirs(save_dir, exist_ok=True)
        super().__init__(project=project, name=name, save_dir=save_dir, offline=offline, group=group,
                         job_type=job_type, tags=tags, log_model=log_model)
