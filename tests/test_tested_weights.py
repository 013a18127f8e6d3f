"""Every run of a grid is tested at the same budget: the sweep tests ``last.ckpt`` (the weights at the last
step, their EMA under ``base.yaml``), names the step and weights in ``tested.json`` and ``run.json``, and keeps
``best.ckpt`` as an option. The EMA rides beside training without moving it: the trained weights of a fit
with the average are those of the same fit without it, bit for bit. In-process, the commands the sweep runs."""

from __future__ import annotations

import io
import json
import os
from pathlib import Path

import pytest
import torch
import yaml

from redlight.cli import lightning_cli
from redlight.sweep import _write_status, dry_run, load_sweep, stage_command

ROOT = Path(__file__).resolve().parents[1]


def tiny_sweep(tmp_path: Path, data: Path, base: Path, test_checkpoint: str = "final"):
    spec = {"name": "tiny", "method": "grid",
            "parameters": {"config": {"values": [str(ROOT / "experiments" / "aux.yaml")]}},
            "command": ["${env}", "redlight", "fit", "--config", str(base),
                        "--config", str(ROOT / "experiments" / "model" / "tiny.yaml"),
                        "--data", "redlight.data.datamodule.DrivingDataModule", "--data.path", str(data),
                        "--data.batch_size", "8", "--data.num_workers", "0", "--data.val_max_frames", "32",
                        "--trainer.max_steps", "6", "--trainer.val_check_interval", "2",
                        "--trainer.enable_progress_bar", "false", "${args}"]}
    tmp_path.mkdir(parents=True, exist_ok=True)
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(spec))
    return load_sweep(path, tmp_path / "runs", test_checkpoint=test_checkpoint)


def run_stage(cmd: list[str], stage: str, *extra: str) -> None:
    os.environ.update({"WANDB_MODE": "offline"})
    lightning_cli([stage, *cmd[cmd.index(stage) + 1:], *extra])


def base_without_ema(tmp_path: Path) -> Path:
    spec = yaml.safe_load((ROOT / "experiments" / "base.yaml").read_text())
    callbacks = spec["trainer"]["callbacks"]
    spec["trainer"]["callbacks"] = [c for c in callbacks if not c["class_path"].endswith("EMAWeightAveraging")]
    assert len(spec["trainer"]["callbacks"]) == len(callbacks) - 1, "base.yaml averages the weights"
    path = tmp_path / "base_no_ema.yaml"
    path.write_text(yaml.safe_dump(spec))
    return path


def weights(path: Path, key: str) -> dict[str, torch.Tensor]:
    return torch.load(path, map_location="cpu", weights_only=True)[key]


@pytest.mark.slow
def test_the_final_weights_are_tested_and_named_and_the_ema_does_not_move_training(tiny_dataset, tmp_path):
    os.chdir(ROOT)
    sweep = tiny_sweep(tmp_path / "ema", tiny_dataset, ROOT / "experiments" / "base.yaml")
    (run,) = sweep.runs
    run_stage(stage_command(sweep, run, "fit"), "fit")
    test_cmd = stage_command(sweep, run, "test")
    assert f"--ckpt_path={run.last_checkpoint}" in test_cmd
    run_stage(test_cmd, "test")
    tested = json.loads((run.folder / "tested.json").read_text())
    assert tested == {"step": 6, "weights": "ema", "checkpoint": str(run.last_checkpoint)}
    _write_status(run, "finished")
    assert json.loads((run.folder / "run.json").read_text())["tested"] == tested

    # The trained weights ride along in the checkpoint; `eval_weights: raw` tests them instead.
    raw = run.folder / "raw"
    run_stage(test_cmd, "test", "--model.eval_weights", "raw", f"--model.metrics_path={raw / 'metrics.json'}")
    assert json.loads((raw / "tested.json").read_text())["weights"] == "raw"
    ema_metrics = json.loads((run.folder / "metrics.json").read_text())
    raw_metrics = json.loads((raw / "metrics.json").read_text())
    assert ema_metrics["test/tl/ade@3s"]["value"] != raw_metrics["test/tl/ade@3s"]["value"]

    # The same fit without the average: its weights are the EMA fit's trained weights, bit for bit.
    plain = tiny_sweep(tmp_path / "plain", tiny_dataset, base_without_ema(tmp_path))
    (plain_run,) = plain.runs
    run_stage(stage_command(plain, plain_run, "fit"), "fit")
    trained = weights(run.last_checkpoint, "current_model_state")
    without = weights(plain_run.last_checkpoint, "state_dict")
    assert trained.keys() == without.keys()
    assert all(torch.equal(trained[k], without[k]) for k in trained)
    averaged = weights(run.last_checkpoint, "state_dict")
    assert any(not torch.equal(averaged[k], trained[k]) for k in trained if averaged[k].is_floating_point())
    # Without an average a checkpoint has one set of weights, and the test names them raw.
    run_stage(stage_command(plain, plain_run, "test"), "test")
    assert json.loads((plain_run.folder / "tested.json").read_text())["weights"] == "raw"


def test_best_is_an_option_and_the_dry_run_says_which(tmp_path):
    data = tmp_path / "data"
    final = tiny_sweep(tmp_path / "a", data, ROOT / "experiments" / "base.yaml")
    best = tiny_sweep(tmp_path / "b", data, ROOT / "experiments" / "base.yaml", test_checkpoint="best")
    for sweep, name in ((final, "last.ckpt"), (best, "best.ckpt")):
        text = io.StringIO()
        dry_run(sweep, out=text)
        test_line = next(line for line in text.getvalue().splitlines() if " test " in line)
        assert f"checkpoints/{name}" in test_line
    with pytest.raises(ValueError, match="--test-checkpoint is 'final' or 'best'"):
        load_sweep(final.path, tmp_path / "c", test_checkpoint="latest")
