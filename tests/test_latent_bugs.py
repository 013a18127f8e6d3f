"""Regression tests for the defects found by reading main (94677c7), each failing there: W&B tables of the
current validation, SLURM arrays over seeded grids and several nodes (Ctrl-C stopping a sweep's runs is in
test_sweep.py),
per-seed report deltas, target rules read from the manifest, logger-independent sweeps, the global batch
without a datamodule, and one error base class for bad input."""

import json
import os
from pathlib import Path
from types import SimpleNamespace

import lightning as L
import pytest
import torch
import yaml

from redlight.data.targets import TargetConfig, check_target_rules, recorded_target_rules
from redlight.errors import ConfigError, RedlightError
from redlight.sweep import load_sweep, run_environment, slot_environment, stage_command, write_slurm

ROOT = Path(__file__).resolve().parents[1]


# ----- 2. W&B tables belong to the validation that just ran ------------------------------------------------
class FakeExperiment:
    def __init__(self):
        self.logged = []

    def log(self, payload):
        self.logged.append(payload)


@pytest.mark.slow
def test_wandb_tables_are_those_of_the_current_validation(tiny_dataset, tmp_path, monkeypatch):
    from lightning.pytorch.loggers import WandbLogger

    from redlight.callbacks import WandbDashboard
    from redlight.data.datamodule import DrivingDataModule
    from redlight.module import RedLightModule

    experiment = FakeExperiment()
    logger = WandbLogger(save_dir=str(tmp_path), offline=True)
    monkeypatch.setattr(WandbLogger, "experiment", property(lambda self: experiment))
    monkeypatch.setattr(WandbLogger, "log_metrics", lambda self, *a, **k: None)
    monkeypatch.setattr(WandbLogger, "log_hyperparams", lambda self, *a, **k: None)
    seen = []

    class Snapshot(L.Callback):  # what the module computed at the end of each validation
        def on_validation_end(self, trainer, pl_module):
            seen.append(dict(pl_module.last_val_results))

    trainer = L.Trainer(max_steps=4, val_check_interval=2, limit_val_batches=2, logger=logger,
                        callbacks=[WandbDashboard(), Snapshot()], enable_checkpointing=False,
                        enable_progress_bar=False, use_distributed_sampler=False, num_sanity_val_steps=0,
                        default_root_dir=tmp_path)
    trainer.fit(RedLightModule(), datamodule=DrivingDataModule(str(tiny_dataset), batch_size=4))
    payloads = [p for p in experiment.logged if "val/tables/rules" in p]
    assert len(payloads) == len(seen) == 2  # on main the first validation logged nothing
    for payload, results in zip(payloads, seen):
        rows = {row[0]: row[1] for row in payload["val/tables/rules"].data}
        assert rows["stopline_vel_err"] == pytest.approx(results["val/rule/stopline_vel_err"], nan_ok=True)
    assert "val/tables/probe" in payloads[0]


# ----- 3. SLURM -----------------------------------------------------------------------------------------------
def test_slurm_tasks_expand_the_seeded_grid_and_multi_node_runs_pass_num_nodes(tmp_path):
    sweep = load_sweep(ROOT / "sweeps" / "2x2.yaml", tmp_path, seeds=[0, 1, 2])
    text = write_slurm(sweep, tmp_path / "s.sbatch", gpus_per_run=4, nodes=2).read_text()
    assert "#SBATCH --array=0-17" in text  # 6 conditions x 3 seeds
    assert "--seeds 0,1,2" in text  # each task expands the same 18-run grid it indexes
    assert "--nodes 2" in text and "--devices 4" in text
    cmd = stage_command(sweep, sweep.runs[0], "fit", devices=4, num_nodes=2)
    assert "--trainer.num_nodes=2" in cmd and "--trainer.devices=4" in cmd
    assert not any(c.startswith("--trainer.num_nodes") for c in stage_command(sweep, sweep.runs[0], "fit", 4, 1))


# ----- 4. Ctrl-C stops the runs, not only the runner: test_sweep.py (SIGTERM and SIGINT, one test) -----------
def test_gpu_slots_are_handed_out_round_robin():
    assert slot_environment(0, ["0", "1", "2"]) == {"CUDA_VISIBLE_DEVICES": "0"}
    assert slot_environment(4, ["0", "1", "2"]) == {"CUDA_VISIBLE_DEVICES": "1"}
    assert slot_environment(3, None) == {}


# ----- 5. Δ against the same seed's Baseline ------------------------------------------------------------------
def test_report_deltas_are_against_the_same_seeds_baseline(tmp_path):
    from test_report import fake_run

    from redlight.report.build import build_report

    fake_run(tmp_path, "baseline-seed0", [], False, ade=1.0)
    fake_run(tmp_path, "baseline-seed1", [], False, ade=2.0)
    fake_run(tmp_path, "full-seed0", ["dccl", "accl"], True, ade=1.1)
    fake_run(tmp_path, "full-seed1", ["dccl", "accl"], True, ade=1.5)
    text = build_report(tmp_path)[2]
    row = next(line for line in text.splitlines() if line.startswith("| TL ADE@3s"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    header = next(line for line in text.splitlines() if line.startswith("| metric | baseline-seed0"))
    col = {name.strip(): i for i, name in enumerate(header.strip("|").split("|"))}
    assert cells[col["full-seed0"]].endswith("Δ +0.100")
    assert cells[col["full-seed1"]].endswith("Δ -0.500")  # on main: Δ +0.500 against baseline-seed0
    assert "Δ" not in cells[col["baseline-seed1"]]
    assert "Baseline of the same seed" in text


# ----- 6. Target rules come from the manifest ------------------------------------------------------------------
def test_target_rules_are_recorded_and_a_disagreement_names_both_values(tiny_dataset, tmp_path):
    from redlight.data.shards import read_manifest
    from redlight.evaluate import evaluate

    recorded = recorded_target_rules(read_manifest(tiny_dataset))
    assert recorded == TargetConfig()
    check_target_rules({"model.loss.targets": TargetConfig()}, recorded, "m.json")
    with pytest.raises(ConfigError, match=r"model.metrics.targets.cap_distance=30.0 disagrees with the dataset's "
                                          r"cap_distance=40.0 \(recorded in m.json\)"):
        check_target_rules({"model.loss.targets": TargetConfig(), "model.metrics.targets": TargetConfig(
            cap_distance=30.0)}, recorded, "m.json")
    from redlight.metrics.functional.config import MetricConfig

    preds = tmp_path / "p.npz"
    from redlight.callbacks import save_predictions
    from redlight.data.split import SplitData

    data = SplitData(tiny_dataset, "val")
    save_predictions(preds, list(data.sample_ids), {"future_delta": data.columns["future_delta"]})
    with pytest.raises(ConfigError, match="corridor_half_width=5.0 disagrees"):
        evaluate(tiny_dataset, "val", preds, MetricConfig(targets=TargetConfig(corridor_half_width=5.0)))


@pytest.mark.slow
def test_fit_refuses_loss_targets_that_disagree_with_the_dataset(tiny_dataset, tmp_path):
    from redlight.data.datamodule import DrivingDataModule
    from redlight.losses import LossConfig
    from redlight.module import RedLightModule

    module = RedLightModule(loss=LossConfig(targets=TargetConfig(cap_distance=25.0)))
    trainer = L.Trainer(max_steps=1, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        use_distributed_sampler=False, default_root_dir=tmp_path, limit_val_batches=0)
    with pytest.raises(ConfigError, match="model.loss.targets.cap_distance=25.0"):
        trainer.fit(module, datamodule=DrivingDataModule(str(tiny_dataset), batch_size=4))


# ----- 7. Any logger in a sweep; the run folder holds the configs -----------------------------------------------
def test_sweep_commands_carry_no_logger_specific_arguments():
    sweep = load_sweep(ROOT / "sweeps" / "2x2.yaml", "runs")
    run = sweep.runs[1]
    for stage in ("fit", "test"):
        cmd = stage_command(sweep, run, stage)
        assert not [c for c in cmd if c.startswith("--trainer.logger.init_args.") and "save_dir" not in c]
    env = run_environment(sweep, run, "test")
    assert env == {"WANDB_NAME": "baseline-seed0-test", "WANDB_RUN_GROUP": "2x2", "WANDB_JOB_TYPE": "baseline",
                   "WANDB_TAGS": "2x2,baseline"}


@pytest.mark.slow
def test_a_csv_logged_sweep_command_parses_and_its_configs_land_in_the_run_folder(tiny_dataset, tmp_path):
    from redlight.cli import lightning_cli

    sweep = load_sweep(ROOT / "sweeps" / "2x2.yaml", tmp_path)
    run = next(r for r in sweep.runs if r.condition == "full")
    cmd = stage_command(sweep, run, "fit")
    # The CSV logger composed after the sweep's configs (before its ${args}), as a user would.
    i = cmd.index("${args}") if "${args}" in cmd else next(j for j, c in enumerate(cmd) if c.startswith("--config="))
    extra = ["--config", str(ROOT / "experiments" / "loggers" / "csv.yaml"),
             "--data", "redlight.data.datamodule.DrivingDataModule", "--data.path", str(tiny_dataset),
             "--data.batch_size", "4", "--data.num_workers", "0", "--trainer.max_steps", "1",
             "--trainer.limit_val_batches", "1", "--trainer.limit_test_batches", "1",
             "--trainer.enable_progress_bar", "false"]
    os.chdir(ROOT)
    fit_args = cmd[cmd.index("fit") + 1:i] + extra + cmd[i:]
    lightning_cli(["fit", *fit_args])  # on main: the W&B-only logger keys made this fail to parse
    fit_config = (run.folder / "config.yaml").read_text()
    parsed = yaml.safe_load(fit_config)
    assert parsed["model"]["vla"]["aux"]["tl"] is True and parsed.get("ckpt_path") is None
    assert parsed["trainer"]["logger"]["class_path"].endswith("CSVLogger")
    test = stage_command(sweep, run, "test")
    lightning_cli(["test", *(test[test.index("test") + 1:i] + extra + test[i:])])
    assert (run.folder / "config.yaml").read_text() == fit_config  # on main the test stage overwrote it
    assert yaml.safe_load((run.folder / "test_config.yaml").read_text())["ckpt_path"].endswith(".ckpt")
    from redlight.report.build import collect_runs

    record = next(r for r in collect_runs(run.folder.parent) if r.name == run.name)
    assert record.is_full  # on main, read from the CSV logger's log_dir, every run was Baseline


# ----- smaller ones -----------------------------------------------------------------------------------------------
def test_the_global_batch_needs_a_stated_batch_size():
    from redlight.module import RedLightModule, per_device_batch_size

    dm = SimpleNamespace(batch_size=8)
    assert per_device_batch_size(SimpleNamespace(datamodule=dm)) == 8
    loader = torch.utils.data.DataLoader(list(range(10)), batch_size=5)
    trainer = SimpleNamespace(datamodule=None, fit_loop=SimpleNamespace(_data_source=SimpleNamespace(instance=loader)))
    assert per_device_batch_size(trainer) == 5
    batches = [{"future_delta": torch.zeros(7, 50, 2)}] * 3  # pre-collated batches, batch_size=None
    loader = torch.utils.data.DataLoader(batches, batch_size=None)
    trainer = SimpleNamespace(datamodule=None, fit_loop=SimpleNamespace(_data_source=SimpleNamespace(instance=loader)))
    assert per_device_batch_size(trainer) == 7
    unsized = torch.utils.data.DataLoader([1, 2, 3], batch_size=None)
    trainer = SimpleNamespace(datamodule=None, fit_loop=SimpleNamespace(_data_source=SimpleNamespace(instance=unsized)))
    with pytest.raises(ConfigError, match="batch_size"):
        per_device_batch_size(trainer)
    with pytest.raises(ConfigError, match="batch_size"):  # on main: silently 32
        per_device_batch_size(SimpleNamespace(datamodule=None, fit_loop=None))
    # 8 per device x 4 devices (2 nodes x 2) x accumulation 2 = 64: a linear-scaled peak of 1e-3 x 64 / 32.
    module = RedLightModule()
    trainer = SimpleNamespace(datamodule=dm, world_size=4, accumulate_grad_batches=2, estimated_stepping_batches=100)
    module.trainer = trainer
    opt = module.configure_optimizers()["optimizer"]
    assert all(g["initial_lr"] == pytest.approx(2e-3) for g in opt.param_groups)  # the peak, before warmup


def test_bad_input_errors_share_one_base_and_bugs_keep_their_traceback(tmp_path, capsys, monkeypatch):
    from redlight import commands
    from redlight.data.scenarionet import ScenarioError
    from redlight.data.schema import SampleError
    from redlight.data.shards import DatasetError
    from redlight.evaluate import PredictionsError
    from redlight.module import NonFiniteError
    from redlight.sweep import SweepError

    for cls in (SampleError, DatasetError, ScenarioError, PredictionsError, SweepError, NonFiniteError):
        assert issubclass(cls, RedlightError), cls
    assert commands.run_project_verb(["data", "stats", str(tmp_path / "missing")]) == 2
    assert "does not exist" in capsys.readouterr().err
    monkeypatch.setitem(commands.RUNNERS, "report", lambda args: {}["no such key"])  # a programming error
    with pytest.raises(KeyError):  # on main: printed as "redlight report: error: 'no such key'"
        commands.run_project_verb(["report", str(tmp_path)])


def test_vision_error_names_the_real_config_key():
    from redlight.model.vla import VLA

    with pytest.raises(KeyError, match=r"model\.vla\.vision\.enabled: false"):
        VLA().rollout({"ego_history": torch.zeros(1, 16, 4), "v0": torch.zeros(1), "route": torch.zeros(1, 20, 2),
                       "goal": torch.zeros(1, 2)})


def test_concurrent_atomic_writers_never_share_a_temporary_file(tmp_path):
    from concurrent.futures import ThreadPoolExecutor

    from redlight.atomic import atomic_write_json

    target = tmp_path / "same.json"
    with ThreadPoolExecutor(8) as pool:
        list(pool.map(lambda i: atomic_write_json(target, {"writer": i, "payload": "x" * 100_000}), range(32)))
    assert json.loads(target.read_text())["payload"] == "x" * 100_000
    assert sorted(p.name for p in tmp_path.iterdir()) == ["same.json"]
