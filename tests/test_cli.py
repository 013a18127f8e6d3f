"""End-to-end: every shipped config parses, every condition trains (fast_dev_run), DDP, bad input,
exact resume, and what an offline W&B run holds."""

import math
import subprocess
import sys
from pathlib import Path

import lightning as L
import pytest
import torch
import yaml

from redlight.cli import lightning_cli
from redlight.data.datamodule import DrivingDataModule
from redlight.module import NonFiniteError, RedLightModule

ROOT = Path(__file__).resolve().parents[1]
EXPERIMENTS = ROOT / "experiments"
BASE = [str(EXPERIMENTS / "base.yaml"), str(EXPERIMENTS / "model" / "tiny.yaml")]
CONDITIONS = ["baseline", "br", "aux", "full", "dccl", "accl", "aux_tl", "aux_sl", "blind", "oracle"]


def config_args(*names):
    args = []
    for path in BASE + [str(EXPERIMENTS / f"{n}.yaml") for n in names]:
        args += ["--config", path]
    return args


def data_args(path, batch_size=4):
    return ["--data", "redlight.data.datamodule.DrivingDataModule", "--data.path", str(path),
            "--data.batch_size", str(batch_size), "--data.num_workers", "0"]


def print_config(args, capsys):
    with pytest.raises(SystemExit) as exit_info:
        lightning_cli(["fit", *args, "--print_config"])
    assert exit_info.value.code in (0, None)
    return yaml.safe_load(capsys.readouterr().out)


@pytest.mark.parametrize("path", sorted(p.relative_to(EXPERIMENTS).as_posix() for p in EXPERIMENTS.rglob("*.yaml")))
def test_every_shipped_config_parses(path, capsys):
    cfg = print_config(["--config", str(EXPERIMENTS / "base.yaml"), "--config", str(EXPERIMENTS / path)], capsys)
    assert cfg["model"]["loss"]["reweighting"]["w_max"] == 15.0


def test_conditions_set_what_they_say(capsys):
    full = print_config(config_args("full"), capsys)["model"]
    assert full["loss"]["reweighting"]["weighters"] == ["dccl", "accl"]
    assert full["vla"]["aux"]["tl"] and full["vla"]["aux"]["sl"]
    base = print_config(config_args("baseline"), capsys)["model"]
    assert base["loss"]["reweighting"]["weighters"] == [] and not base["vla"]["aux"]["tl"]
    mixed = print_config(config_args("dccl", "aux_sl"), capsys)["model"]  # a 4x4 cell composes
    assert mixed["loss"]["reweighting"]["weighters"] == ["dccl"]
    assert mixed["vla"]["aux"]["sl"] and not mixed["vla"]["aux"]["tl"]


def test_help_documents_arguments(capsys):
    with pytest.raises(SystemExit):
        lightning_cli(["fit", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "--model.loss.reweighting.w_max" in out and "clipped to [1, w_max]" in out
    assert "the acceleration that counts as launching (m/s²)" in out


def test_config_typo_fails_at_parse_time_naming_the_key(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        lightning_cli(["fit", *config_args("full"), "--model.vla.aux.n_tll", "3"])
    assert exit_info.value.code != 0
    assert "n_tll" in capsys.readouterr().err
    bad = tmp_path / "bad.yaml"
    bad.write_text("model:\n  loss:\n    reweightin:\n      w_max: 3\n")
    with pytest.raises(SystemExit):
        lightning_cli(["fit", *config_args(), "--config", str(bad)])
    assert "reweightin" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.parametrize("condition", CONDITIONS)
def test_every_condition_runs_fast_dev_run(condition, tiny_dataset, tmp_path):
    cli = lightning_cli(["fit", *config_args(condition), *data_args(tiny_dataset),
                         "--trainer.fast_dev_run", "2", "--trainer.default_root_dir", str(tmp_path)])
    metrics = cli.trainer.callback_metrics
    assert math.isfinite(metrics["train/loss"].item())
    has_aux = condition in ("aux", "full", "aux_tl", "aux_sl")
    assert ("train/aux_tl_presence" in metrics) == (condition in ("aux", "full", "aux_tl"))
    assert ("train/aux_sl_presence" in metrics) == (condition in ("aux", "full", "aux_sl"))
    weighted = condition in ("br", "full", "dccl", "accl")
    assert metrics["train/weight_max"].item() >= 1.0
    if not weighted:
        assert metrics["train/weight_max"].item() == 1.0
    assert has_aux or "val/aux/tl_presence_acc" not in metrics or math.isnan(metrics["val/aux/tl_presence_acc"])
    assert "val/tl/ade@3s" in metrics and "val/rule/red_overshoot/n" in metrics


@pytest.mark.ddp
def test_ddp_two_process_fast_dev_run_of_full(tiny_dataset, tmp_path):
    cmd = [sys.executable, "-m", "redlight", "fit", *config_args("full"), *data_args(tiny_dataset),
           "--trainer.fast_dev_run", "2", "--trainer.accelerator", "cpu", "--trainer.devices", "2",
           "--trainer.strategy", "ddp", "--trainer.default_root_dir", str(tmp_path),
           "--trainer.enable_progress_bar", "false"]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-4000:]
    assert "world_size: 2" in result.stderr or "Initializing distributed: GLOBAL_RANK: 1" in result.stderr


class PoisonedData(DrivingDataModule):
    """Puts a NaN into sample 1 of the second training batch."""

    def on_after_batch_transfer(self, batch, dataloader_idx):
        if self.trainer.training and self.trainer.global_step == 1:
            batch["ego_history"][1, 0, 0] = float("nan")
        return batch


def poisoned_trainer(tmp_path, steps=3):
    return L.Trainer(max_steps=steps, limit_val_batches=0, logger=False, enable_checkpointing=False,
                     enable_progress_bar=False, use_distributed_sampler=False, default_root_dir=tmp_path)


def test_non_finite_batch_stops_naming_step_and_sample(tiny_dataset, tmp_path):
    data = PoisonedData(str(tiny_dataset), batch_size=4)
    with pytest.raises(NonFiniteError, match=r"step 1: batch field 'ego_history' is non-finite for samples \['synth"):
        poisoned_trainer(tmp_path).fit(RedLightModule(), datamodule=data)


def test_non_finite_can_be_skipped_and_counted(tiny_dataset, tmp_path):
    module = RedLightModule(on_nonfinite="skip")
    trainer = poisoned_trainer(tmp_path)
    trainer.fit(module, datamodule=PoisonedData(str(tiny_dataset), batch_size=4))
    assert module.skipped_nonfinite == 1
    assert all(torch.isfinite(p).all() for p in module.parameters())


class Killed(RuntimeError):
    pass


class LossRecorder(L.Callback):
    """Records each step's loss; ``kill_at`` simulates a crash just before that global step."""

    def __init__(self, kill_at=None):
        self.losses, self.kill_at = [], kill_at

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        if trainer.global_step == self.kill_at:
            raise Killed(f"killed before step {self.kill_at}")

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        self.losses.append(outputs["loss"].item())


def train(tiny_dataset, root, ckpt=None, kill_at=None, every_n_steps=None):
    """6 steps, epochs of 3 batches, default model (LoRA dropout on: RNG streams matter too)."""
    L.seed_everything(0)
    recorder = LossRecorder(kill_at)
    checkpoint = L.pytorch.callbacks.ModelCheckpoint(dirpath=root, save_last=True, every_n_train_steps=every_n_steps)
    trainer = L.Trainer(max_steps=6, limit_train_batches=3, limit_val_batches=0, logger=False,
                        callbacks=[recorder, checkpoint], enable_progress_bar=False,
                        use_distributed_sampler=False, default_root_dir=root, enable_model_summary=False)
    try:
        trainer.fit(RedLightModule(), datamodule=DrivingDataModule(str(tiny_dataset), batch_size=4), ckpt_path=ckpt)
    except Killed:
        pass
    return recorder.losses


@pytest.mark.slow
@pytest.mark.parametrize("kill_at, every_n_steps", [(3, None), (2, 1)], ids=["epoch_boundary", "mid_epoch"])
def test_resume_is_exact(tiny_dataset, tmp_path, kill_at, every_n_steps):
    straight = train(tiny_dataset, tmp_path / "a")
    first = train(tiny_dataset, tmp_path / "b", kill_at=kill_at, every_n_steps=every_n_steps)
    resumed = train(tiny_dataset, tmp_path / "c", ckpt=str(tmp_path / "b" / "last.ckpt"), every_n_steps=every_n_steps)
    assert len(straight) == 6 and first == straight[:kill_at]
    assert resumed == pytest.approx(straight[kill_at:], rel=1e-6, abs=1e-7)


@pytest.mark.slow
def test_offline_wandb_run_holds_the_metric_keys_tables_and_the_sweep_fields(tiny_dataset, tmp_path, monkeypatch):
    from redlight.report.wandb_offline import logged_keys, run_config

    # What `redlight sweep` sets for a run (W&B's own variables; other loggers ignore them).
    for key, value in {"WANDB_RUN_GROUP": "g1", "WANDB_JOB_TYPE": "full", "WANDB_TAGS": "g1,full",
                       "WANDB_NAME": "full-seed0"}.items():
        monkeypatch.setenv(key, value)
    cli = lightning_cli(["fit", *config_args("full"), *data_args(tiny_dataset),
                         "--trainer.max_steps", "4", "--trainer.val_check_interval", "2",
                         "--trainer.log_every_n_steps", "1", "--trainer.limit_val_batches", "12",
                         "--trainer.default_root_dir", str(tmp_path),
                         "--trainer.logger.init_args.save_dir", str(tmp_path),
                         "--trainer.enable_progress_bar", "false"])
    assert cli.trainer.logger.is_offline
    import wandb

    wandb.finish()
    run_dir = next((tmp_path / "wandb").glob("offline-run-*"))
    keys = logged_keys(run_dir)
    for key in ("train/loss", "train/weight_mean", "train/aux_tl_presence", "val/tl/ade@3s",
                "val/rule/red_overshoot", "val/bucket/tl/future_decel/ade@5s", "val/aux/tl_color_acc"):
        assert key in keys, key
    info = run_config(run_dir)
    assert info["group"] == "g1" and info["job_type"] == "full" and "g1" in info["tags"]
    assert {"val/tables/buckets", "val/tables/rules", "val/tables/probe", "val/overlays"} <= keys
    assert list((run_dir / "files" / "media" / "table").rglob("*.table.json"))
    assert (tmp_path / "checkpoints" / "last.ckpt").is_file()


@pytest.mark.parametrize("logger, pattern", [("csv", "csv/version_0/metrics.csv"),
                                             ("tensorboard", "tensorboard/version_0/events.out.tfevents.*")])
@pytest.mark.slow
def test_csv_and_tensorboard_loggers_are_one_config_away(logger, pattern, tiny_dataset, tmp_path):
    lightning_cli(["fit", *config_args("full"), "--config", str(EXPERIMENTS / "loggers" / f"{logger}.yaml"),
                   *data_args(tiny_dataset), "--trainer.max_steps", "2", "--trainer.limit_val_batches", "1",
                   "--trainer.val_check_interval", "2", "--trainer.log_every_n_steps", "1",
                   "--trainer.default_root_dir", str(tmp_path), "--trainer.logger.init_args.save_dir", str(tmp_path),
                   "--trainer.enable_progress_bar", "false"])
    files = list(tmp_path.glob(pattern))
    assert files, list(tmp_path.rglob("*"))
    if logger == "csv":
        header = files[0].read_text().splitlines()[0]
        assert "train/loss" in header and "val/tl/ade@3s" in header


@pytest.mark.slow
def test_a_checkpoint_loads_back_into_the_same_model(tiny_dataset, tmp_path):
    from redlight.data.schema import collate
    from redlight.data.split import SplitData
    from redlight.model.rule_tokens import AuxTaskConfig
    from redlight.model.vla import VLAConfig

    module = RedLightModule(vla=VLAConfig(aux=AuxTaskConfig(n_tl=2)))
    trainer = L.Trainer(max_steps=1, limit_val_batches=0, logger=False, enable_progress_bar=False,
                        use_distributed_sampler=False, default_root_dir=tmp_path, enable_model_summary=False,
                        callbacks=[L.pytorch.callbacks.ModelCheckpoint(dirpath=tmp_path, save_last=True)])
    trainer.fit(module, datamodule=DrivingDataModule(str(tiny_dataset), batch_size=4))
    loaded = RedLightModule.load_from_checkpoint(tmp_path / "last.ckpt", weights_only=True)
    assert loaded.vla_config == module.vla_config and loaded.vla.rules.n_tl == 2
    data = SplitData(tiny_dataset, "val")
    batch = collate([data.sample(i) for i in range(3)])
    module.eval()
    loaded.eval()
    assert torch.equal(module.vla.rollout(batch)["future_delta"], loaded.vla.rollout(batch)["future_delta"])
