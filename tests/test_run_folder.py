"""A sweep's run folder loads back (issue: the test stage overwrote the run's config): the README's
``redlight predict --config runs/<sweep>/<run>/config.yaml --ckpt_path .../best.ckpt`` -> ``redlight evaluate``
-> ``--compare`` path, and predict + evaluate equal to ``test`` on the same checkpoint. In-process: the same
commands the sweep runs, without subprocesses."""

import json
import math
import os
from pathlib import Path

import pytest
import yaml

from redlight.cli import lightning_cli
from redlight.commands import run_project_verb
from redlight.sweep import load_sweep, stage_command

ROOT = Path(__file__).resolve().parents[1]


def tiny_sweep(tmp_path, data):
    spec = {"name": "tiny", "method": "grid",
            "parameters": {"config": {"values": [str(ROOT / "experiments" / "aux.yaml")]}},
            "command": ["${env}", "redlight", "fit", "--config", str(ROOT / "experiments" / "base.yaml"),
                        "--config", str(ROOT / "experiments" / "model" / "tiny.yaml"),
                        "--data", "redlight.data.datamodule.DrivingDataModule", "--data.path", str(data),
                        "--data.batch_size", "8", "--data.num_workers", "0", "--data.val_max_frames", "64",
                        "--trainer.max_steps", "2", "--trainer.val_check_interval", "2",
                        "--trainer.enable_progress_bar", "false", "${args}"]}
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(spec))
    return load_sweep(path, tmp_path / "runs")


def run_stage(cmd, stage):
    os.environ.update({"WANDB_MODE": "offline"})
    lightning_cli([stage, *cmd[cmd.index(stage) + 1:]])


@pytest.mark.slow
def test_predict_evaluate_and_compare_from_a_sweep_run_folder(tiny_dataset, tmp_path, capsys):
    os.chdir(ROOT)
    sweep = tiny_sweep(tmp_path, tiny_dataset)
    for run in sweep.runs:
        run_stage(stage_command(sweep, run, "fit"), "fit")
        fit_config = (run.folder / "config.yaml").read_text()
        run_stage(stage_command(sweep, run, "test"), "test")
        assert (run.folder / "config.yaml").read_text() == fit_config, "the test stage must not touch it"
    (baseline,) = sweep.runs
    ckpt = baseline.best_checkpoint if baseline.best_checkpoint.is_file() else baseline.last_checkpoint
    # The README's command, verbatim in shape.
    lightning_cli(["predict", "--config", str(baseline.folder / "config.yaml"), "--ckpt_path", str(ckpt)])
    preds = baseline.folder / "predictions.npz"
    assert preds.is_file()
    out = tmp_path / "eval.json"
    assert run_project_verb(["evaluate", "--data", str(tiny_dataset), "--split", "test", "--predictions",
                             str(preds), "--out", str(out)]) == 0
    evaluated = json.loads(out.read_text())["metrics"]
    tested = json.loads((baseline.folder / "metrics.json").read_text())
    keys = [k for k in tested if not k.startswith("test/coverage")]
    assert "test/tl/ade@3s" in keys and "test/probe/travel_delta@5s" in keys
    for key in keys:
        a, b = tested[key]["value"], evaluated[key]["value"]
        assert (a is None and b is None) or (a is not None and b is not None and math.isclose(a, b, rel_tol=1e-4,
                                                                                               abs_tol=1e-6)), key
        assert tested[key]["n"] == evaluated[key]["n"], key
    assert evaluated["test/probe/travel_delta@5s"]["n"] > 0  # the swapped rollouts travel through predict too
    import numpy as np

    with np.load(preds) as npz:  # a second "model": the same predictions, 10% faster
        other = {k: npz[k] for k in npz.files}
    other["future_delta"] = other["future_delta"] * 1.1
    np.savez(tmp_path / "other.npz", **other)
    capsys.readouterr()
    assert run_project_verb(["evaluate", "--data", str(tiny_dataset), "--split", "test", "--compare", str(preds),
                             str(tmp_path / "other.npz")]) == 0
    table = capsys.readouterr().out
    assert "| test/tl/ade@3s |" in table
    # The aux heads and the GT-only comfort columns did not change: ties, shown n/a rather than p = 0.
    tie_rows = [line for line in table.splitlines() if line.startswith(("| test/aux/", "| test/comfort/tl/gt_"))]
    assert tie_rows and all("n/a (tie)" in line for line in tie_rows)
    # The report reads the run folder: its condition from config.yaml, its numbers from metrics.json.
    from redlight.report.build import build_report

    _, page, text = build_report(baseline.folder.parent)
    assert "| aux | ? | 2, ema | off | 1/1 |" in text and "Counterfactual probe" in text  # no run.json: in-process
    assert page.read_text().count("data:image/png;base64,") >= 1
