"""Sweeps: every shipped YAML expands, names say what runs are, the runner resumes, SIGTERM loses nothing."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from redlight.closed_loop.modes import SCORING_VERSION
from redlight.sweep import SweepError, format_arg, load_sweep, run_name, stage_command, write_slurm

ROOT = Path(__file__).resolve().parents[1]
SWEEPS = sorted((ROOT / "sweeps").glob("*.yaml"))
EXPECTED_RUNS = {"2x2": 6, "toggles_4x4": 16, "w_max": 6, "triggers": 27, "aux_lambda": 9, "rule_tokens": 9,
                 "data_scaling": 5, "weighters": 8, "decoder": 16,
                 "oracle_decision_train": 2, "oracle_budget": 2, "aux_slot": 3, "budget_4x": 4, "decoder_rollout": 6,
                 "decoder_rollout_4x": 4, "history_dropout": 6,
                 "history_dropout_4x": 4}


@pytest.mark.parametrize("path", SWEEPS, ids=[p.stem for p in SWEEPS])
def test_every_shipped_sweep_expands_into_parseable_commands(path, capsys):
    from redlight.cli import lightning_cli

    sweep = load_sweep(path, "runs")
    assert len(sweep.runs) == EXPECTED_RUNS[sweep.name]
    spec = yaml.safe_load(path.read_text())
    assert spec["method"] == "grid" and "${args}" in spec["command"] and spec["command"][0] == "${env}"
    cmd = stage_command(sweep, sweep.runs[-1], "fit")
    os.chdir(ROOT)
    with pytest.raises(SystemExit) as exit_info:  # the LightningCLI accepts every key the sweep sets
        lightning_cli(cmd[cmd.index("fit"):] + ["--print_config"])
    assert exit_info.value.code in (0, None)
    capsys.readouterr()


def test_run_names_say_what_they_are():
    assert run_name({"config": "experiments/full.yaml", "model.loss.reweighting.w_max": 15.0,
                     "seed_everything": 0}) == "full-wmax15-seed0"
    assert run_name({"model.loss.reweighting.weighters": [], "model.vla.aux.tl": True}) == "brnone-tlon"
    assert format_arg("model.loss.reweighting.weighters", ["dccl"]) == '--model.loss.reweighting.weighters=["dccl"]'
    names = [r.name for r in load_sweep(ROOT / "sweeps" / "2x2.yaml", "runs", seeds=[0, 1]).runs]
    assert names == [f"{c}-seed{s}" for c in ("blind", "baseline", "br", "aux", "full", "oracle") for s in (0, 1)]


def test_bad_sweep_yaml_names_the_problem(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("method: random\nparameters: {a: {values: [1]}}\ncommand: [redlight, fit]\n")
    with pytest.raises(SweepError, match="method must be 'grid'"):
        load_sweep(bad)
    bad.write_text("method: grid\nparameters: {a: {min: 1, max: 2}}\ncommand:\n  - redlight\n  - fit\n  - ${args}\n")
    with pytest.raises(SweepError, match="parameters.a"):
        load_sweep(bad)


def test_slurm_script_is_an_array_over_the_runs(tmp_path):
    sweep = load_sweep(ROOT / "sweeps" / "w_max.yaml", tmp_path)
    script = write_slurm(sweep, tmp_path / "w.sbatch", gpus_per_run=4, nodes=2)
    text = script.read_text()
    assert "#SBATCH --array=0-5" in text and "--ntasks-per-node=4" in text and "--nodes=2" in text
    assert "srun" in text and "--only ${SLURM_ARRAY_TASK_ID}" in text and "--devices 4" in text
    assert "--dagger" not in text
    staged = load_sweep(ROOT / "sweeps" / "w_max.yaml", tmp_path, closed_loop=7, dagger=2, dagger_control=True)
    text = write_slurm(staged, tmp_path / "d.sbatch").read_text()  # each task runs its run's later stages too
    assert "--closed-loop 7 --dagger 2 --dagger-control" in text


def tiny_sweep(tmp_path, data, conditions=("baseline", "full"), extra=()):
    spec = {
        "name": "tiny", "method": "grid",
        "parameters": {"config": {"values": [str(ROOT / "experiments" / f"{c}.yaml") for c in conditions]}},
        "command": ["${env}", "redlight", "fit", "--config", str(ROOT / "experiments" / "base.yaml"),
                    "--config", str(ROOT / "experiments" / "model" / "tiny.yaml"),
                    "--data", "redlight.data.datamodule.DrivingDataModule", "--data.path", str(data),
                    "--data.batch_size", "4", "--data.num_workers", "0", "--data.val_max_frames", "200",
                    "--trainer.max_steps", "4", "--trainer.val_check_interval", "2",
                    "--trainer.enable_progress_bar", "false", *extra, "${args}"],
    }
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(spec))
    return path


def sweep_cmd(path, runs):
    return [sys.executable, "-m", "redlight", "sweep", str(path), "--runs", str(runs)]


STUB = """import json, os, sys, time
from redlight.closed_loop.modes import SCORING_VERSION
args = dict(a.split("=", 1) for a in sys.argv[1:] if a.startswith("--") and "=" in a)
root, stage = args["--trainer.default_root_dir"], sys.argv[1]
os.makedirs(os.path.join(root, "checkpoints"), exist_ok=True)
open(os.path.join(root, "pid"), "w").write(str(os.getpid()))
with open(os.path.join(root, "stages.log"), "a") as fh:
    fh.write(stage + (" resume" if "--ckpt_path" in args and stage == "fit" else "") + "\\n")
if stage == "fit":
    if os.environ["WANDB_RUN_GROUP"] != "stub" or os.environ["WANDB_NAME"] != os.path.basename(root):
        sys.exit(3)
    open(os.path.join(root, "checkpoints", "last.ckpt"), "w").write("x")
    time.sleep(float(os.environ.get("STUB_FIT_SECONDS", "0")) if "seed1" in root else 0)
    open(os.path.join(root, "checkpoints", "best.ckpt"), "w").write("x")
else:
    json.dump({"test/tl/ade@3s": {"value": 1.0, "n": 1, "ci95": [0.9, 1.1]}},
              open(args["--model.metrics_path"], "w"))
    if "--trainer.callbacks+" in args:  # the combined stage: ClosedLoopAfterTest drives after the test
        n = int(args["--trainer.callbacks.scenarios"])
        for mode in json.loads(args["--trainer.callbacks.lateral"]):
            out = os.path.join(root, {"policy": "closed_loop", "lane": "closed_loop_lane"}[mode])
            os.makedirs(out, exist_ok=True)
            json.dump({"summary": {}, "request": {"split": "test", "scenarios": n, "ids": None, "replan_s": 0.5},
                       "scoring": SCORING_VERSION}, open(os.path.join(out, "closed_loop.json"), "w"))
        with open(os.path.join(root, "stages.log"), "a") as fh:
            fh.write(f"test drove {n}\\n")
"""


def stub_sweep(tmp_path):
    """Two runs whose fit and test are a stub script (no training): the runner's logic, fast."""
    script = tmp_path / "stub.py"
    script.write_text(STUB)
    spec = {"name": "stub", "method": "grid", "parameters": {"seed_everything": {"values": [0, 1]}},
            "command": [sys.executable, str(script), "fit", "${args}"]}
    path = tmp_path / "stub.yaml"
    path.write_text(yaml.safe_dump(spec))
    return path


@pytest.mark.slow
@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)], ids=["sigterm", "ctrl_c"])
def test_a_signal_stops_the_runs_keeps_finished_ones_and_a_rerun_duplicates_none(tmp_path, sig, code):
    path, runs = stub_sweep(tmp_path), tmp_path / "runs"
    first, second = runs / "stub" / "seed0", runs / "stub" / "seed1"
    env = {**os.environ, "STUB_FIT_SECONDS": "60"}
    proc = subprocess.Popen(sweep_cmd(path, runs), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env)
    deadline = time.monotonic() + 60
    while not (second / "checkpoints" / "last.ckpt").is_file():  # seed1 is fitting (sleeping)
        assert proc.poll() is None, proc.stdout.read()
        assert time.monotonic() < deadline, "the second run did not start"
        time.sleep(0.1)
    stamp = (first / "metrics.json").stat().st_mtime_ns
    child = int((second / "pid").read_text())
    proc.send_signal(sig)  # SIGINT is what a terminal's Ctrl-C sends to the runner
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == code, out
    time.sleep(0.5)
    with pytest.raises(ProcessLookupError):  # the run stopped too (on main, after Ctrl-C it kept training)
        os.kill(child, 0)
    assert json.loads((second / "run.json").read_text())["status"] == "interrupted"
    assert not (second / "metrics.json").is_file()
    rerun = subprocess.run(sweep_cmd(path, runs), capture_output=True, text=True, timeout=60)
    assert rerun.returncode == 0, rerun.stdout + rerun.stderr
    assert "[skip] seed0: finished" in rerun.stdout
    assert (first / "metrics.json").stat().st_mtime_ns == stamp  # untouched
    assert (first / "stages.log").read_text().split("\n")[:-1] == ["fit", "test"]  # trained once
    # The interrupted run resumes from its last.ckpt, then tests.
    assert (second / "stages.log").read_text().split("\n")[:-1] == ["fit", "fit resume", "test"]
    assert json.loads((second / "run.json").read_text())["status"] == "finished"


def test_only_runs_the_named_grid_points(tmp_path):
    from redlight.sweep import run_sweep

    path, runs = stub_sweep(tmp_path), tmp_path / "runs"
    sweep = load_sweep(path, runs)
    assert run_sweep(sweep, only=[1], out=open(os.devnull, "w")) == 0
    assert not (runs / "stub" / "seed0").exists() and (runs / "stub" / "seed1" / "metrics.json").is_file()


def test_only_takes_run_names_or_indices_and_names_a_wrong_one(tmp_path, capfd):
    from redlight.commands import run_project_verb
    from redlight.sweep import select_runs

    sweep = load_sweep(stub_sweep(tmp_path), tmp_path / "runs", seeds=[0, 1, 2])
    assert [r.name for r in sweep.runs] == ["seed0", "seed1", "seed2"]
    assert select_runs(sweep, "seed2,0") == [2, 0] and select_runs(sweep, None) is None
    with pytest.raises(ValueError, match=r"--only 'aux-seed0' is neither a run name nor an index of this grid of 3 "
                                         r"runs \(0: seed0, 1: seed1, 2: seed2\)"):
        select_runs(sweep, "seed1,aux-seed0")
    with pytest.raises(ValueError, match="--only '3' is neither"):
        select_runs(sweep, "3")
    # From the command line: the dry run of a name, and a clear error (no traceback) for a wrong one.
    path = str(sweep.path)
    assert run_project_verb(["sweep", path, "--runs", str(tmp_path / "runs"), "--seeds", "0,1,2", "--dry-run",
                             "--only", "seed1"]) == 0
    assert "# seed1 (new)" in capfd.readouterr().out
    assert run_project_verb(["sweep", path, "--runs", str(tmp_path / "runs"), "--dry-run", "--only", "seed7"]) != 0
    assert "--only 'seed7' is neither a run name nor an index" in capfd.readouterr().err


@pytest.mark.slow
def test_failed_runs_are_listed_and_the_sweep_exits_non_zero(tiny_dataset, tmp_path):
    path = tiny_sweep(tmp_path, tiny_dataset, conditions=("baseline",), extra=("--data.path=/nonexistent/dir",))
    result = subprocess.run(sweep_cmd(path, tmp_path / "runs"), capture_output=True, text=True, timeout=300)
    assert result.returncode == 1
    assert "failed runs:" in result.stdout and "fit.log" in result.stdout
    # ... with the last lines the failing stage wrote (its error names the missing dataset).
    assert "    | " in result.stdout and "/nonexistent/dir" in result.stdout.split("failed runs:")[1]


CLOSED_LOOP_STUB = """import json, os, sys
from redlight.closed_loop.modes import SCORING_VERSION
args = sys.argv[1:]
root = args[args.index("--out") + 1]
modes = args[args.index("--lateral") + 1 : args.index("--out")]
n = int(args[args.index("--scenarios") + 1])
with open(os.path.join(root, "stages.log"), "a") as fh:
    fh.write("closed-loop " + " ".join(modes) + f" {n} threads " + (args[args.index("--threads") + 1]
             if "--threads" in args else "default") + "\\n")
for mode in modes:
    out = os.path.join(root, {"policy": "closed_loop", "lane": "closed_loop_lane"}[mode])
    os.makedirs(out, exist_ok=True)
    json.dump({"summary": {}, "request": {"split": "test", "scenarios": n, "ids": None, "replan_s": 0.5},
               "scoring": SCORING_VERSION}, open(os.path.join(out, "closed_loop.json"), "w"))
"""


def stages(run):
    return (run / "stages.log").read_text().split("\n")[:-1]


def test_closed_loop_runs_inside_the_test_stage_in_both_modes_and_resumes(tmp_path, monkeypatch):
    import redlight.sweep as sweep_module

    script = tmp_path / "cl_stub.py"
    script.write_text(CLOSED_LOOP_STUB)
    real = sweep_module.closed_loop_command
    monkeypatch.setattr(sweep_module, "closed_loop_command",
                        lambda *a, **k: [sys.executable, str(script), *real(*a, **k)[4:]])
    path, runs = stub_sweep(tmp_path), tmp_path / "runs"
    sweep = load_sweep(path, runs, closed_loop=7)
    assert sweep_module.run_sweep(sweep, out=open(os.devnull, "w")) == 0
    seed0 = runs / "stub" / "seed0"
    # One process tests and drives (no third interpreter, no second checkpoint load).
    assert stages(seed0) == ["fit", "test", "test drove 7"]
    assert json.loads((seed0 / "closed_loop_lane" / "closed_loop.json").read_text())["request"]["scenarios"] == 7
    # A run tested before closed loop was asked for (or interrupted in it) only drives what is missing.
    (seed0 / "closed_loop_lane" / "closed_loop.json").unlink()
    assert sweep_module.run_sweep(load_sweep(path, runs, closed_loop=7), out=open(os.devnull, "w")) == 0
    assert stages(seed0)[-1] == "closed-loop lane 7 threads default"
    # Another --closed-loop N is another request: both modes drive again (main kept the old N silently).
    assert not sweep_module.run_complete(load_sweep(path, runs, closed_loop=9), sweep.runs[0])
    assert sweep_module.run_sweep(load_sweep(path, runs, closed_loop=9), parallel=2, out=open(os.devnull, "w")) == 0
    # Two runs at a time on this machine's cores: each drives with its share of them.
    share = max(1, (os.cpu_count() or 1) // 2)
    assert stages(seed0)[-1] == f"closed-loop policy lane 9 threads {share}"
    assert sum(s.startswith("fit") for s in stages(seed0)) == 1
    # Without --closed-loop a tested run is finished.
    assert sweep_module.run_complete(load_sweep(path, runs), sweep.runs[0])
    with pytest.raises(sweep_module.SweepError, match="closed-loop"):
        load_sweep(path, runs, closed_loop=0)


def test_under_slurm_only_global_rank_zero_drives(tmp_path, monkeypatch):
    import redlight.sweep as sweep_module

    commands = []
    monkeypatch.setattr(sweep_module, "_run_stage", lambda cmd, log, env, children: commands.append(cmd) or 0)
    path, runs = stub_sweep(tmp_path), tmp_path / "runs"
    sweep = load_sweep(path, runs, closed_loop=3)
    run = sweep.runs[0]
    run.folder.mkdir(parents=True)
    (run.folder / "metrics.json").write_text("{}")  # tested; both closed-loop modes missing
    monkeypatch.setenv("SLURM_PROCID", "1")
    assert sweep_module.execute_run(sweep, run, None, dict(os.environ), [], lambda: False) == "finished"
    assert commands == [] and not (run.folder / "run.json").exists()  # rank 1 neither drives nor writes
    monkeypatch.setenv("SLURM_PROCID", "0")
    assert sweep_module.execute_run(sweep, run, None, dict(os.environ), [], lambda: False) == "failed"
    assert commands and commands[0][3] == "closed-loop"  # rank 0 drives (the stub wrote nothing: failed)
    # A fresh run's test stage carries the closed loop on every rank; ClosedLoopAfterTest itself runs only on
    # global rank 0 (trainer.is_global_zero), after metrics.json is written.
    fresh = stage_command(sweep, sweep.runs[1], "test")
    assert "--trainer.callbacks+=redlight.closed_loop.callback.ClosedLoopAfterTest" in fresh
    assert "--trainer.callbacks.scenarios=3" in fresh


def drove(folder, scenarios, scoring=SCORING_VERSION):
    """What a closed loop of the first ``scenarios`` test scenarios leaves in run folder ``folder`` (both modes),
    scored under ``scoring`` (None: written before results recorded it)."""
    request = {"split": "test", "scenarios": scenarios, "ids": None, "replan_s": 0.5}
    for mode in ("closed_loop", "closed_loop_lane"):
        (folder / mode).mkdir(parents=True, exist_ok=True)
        stored = {"summary": {}, "request": request} | ({} if scoring is None else {"scoring": scoring})
        (folder / mode / "closed_loop.json").write_text(json.dumps(stored))


def test_the_dagger_stage_runs_after_test_into_a_sibling_run_and_resumes(tmp_path, monkeypatch):
    import redlight.sweep as sweep_module

    commands = []

    def fake_stage(cmd, log, env, children):
        commands.append(cmd)
        if "dagger" in cmd:  # what `redlight dagger --evaluate DIR` leaves: DIR as a finished run
            target = Path(cmd[cmd.index("--evaluate") + 1])
            target.mkdir(parents=True, exist_ok=True)
            (target / "metrics.json").write_text("{}")
            drove(target, int(cmd[cmd.index("--closed-loop") + 1]))
            (target / "dagger.json").write_text("{}")  # last: the folder is complete
        return 0

    monkeypatch.setattr(sweep_module, "_run_stage", fake_stage)
    path, runs = stub_sweep(tmp_path), tmp_path / "runs"
    sweep = load_sweep(path, runs, dagger=2)
    run = sweep.runs[0]
    run.folder.mkdir(parents=True)
    (run.folder / "metrics.json").write_text("{}")  # tested
    assert not sweep_module.run_complete(sweep, run)
    assert sweep_module.execute_run(sweep, run, None, dict(os.environ), [], lambda: False) == "finished"
    (cmd,) = commands
    assert cmd[3] == "dagger" and cmd[cmd.index("--rounds") + 1] == "2"
    assert cmd[cmd.index("--out") + 1] == str(run.folder / "dagger")
    target = sweep_module.dagger_folder(run)
    assert target.parent == run.folder.parent and target.name == "stub_dagger-seed0"
    named = sweep_module.Run("full-seed0", {}, tmp_path / "full-seed0", "full")
    assert sweep_module.dagger_folder(named).name == "full_dagger-seed0"
    assert sweep_module.run_complete(sweep, run)
    assert sweep_module.execute_run(sweep, run, None, dict(os.environ), [], lambda: False) == "finished"
    assert len(commands) == 1  # done: a rerun repeats nothing
    with pytest.raises(sweep_module.SweepError, match="--dagger"):
        load_sweep(path, runs, dagger=0)


def test_closed_loops_scored_under_an_older_definition_are_driven_again_in_the_run_and_its_dagger_run(tmp_path):
    import redlight.sweep as sweep_module
    from redlight.dagger.command import DAGGER_MARKER

    sweep = load_sweep(stub_sweep(tmp_path), tmp_path / "runs", closed_loop=7, dagger=2)
    run = sweep.runs[0]
    run.folder.mkdir(parents=True)
    (run.folder / "metrics.json").write_text("{}")
    drove(run.folder, 7, scoring=None)  # written before the scoring version existed
    assert sweep_module._missing_modes(sweep, run) == ["policy", "lane"]
    drove(run.folder, 7)
    assert sweep_module._missing_modes(sweep, run) == []
    target = sweep_module.dagger_folder(run)
    target.mkdir(parents=True)
    (target / DAGGER_MARKER).write_text("{}")
    drove(target, 7, scoring=SCORING_VERSION - 1)
    assert not sweep_module._dagger_done(sweep, run) and not sweep_module.run_complete(sweep, run)
    drove(target, 7)
    assert sweep_module._dagger_done(sweep, run) and sweep_module.run_complete(sweep, run)
    # Without --closed-loop the DAgger run is still driven, through `redlight dagger`'s 100 scenarios: those
    # are what its folder must hold, under the current scoring.
    unasked = load_sweep(stub_sweep(tmp_path), tmp_path / "runs", dagger=2)
    assert not sweep_module._dagger_done(unasked, unasked.runs[0])  # it holds 7
    drove(target, 100, scoring=None)
    assert not sweep_module._dagger_done(unasked, unasked.runs[0])
    drove(target, 100)
    assert sweep_module._dagger_done(unasked, unasked.runs[0])


def test_the_dagger_control_stage_runs_after_dagger_into_its_own_sibling_run_and_resumes(tmp_path, monkeypatch):
    import redlight.sweep as sweep_module

    commands = []

    def fake_stage(cmd, log, env, children):
        commands.append(cmd)
        target = Path(cmd[cmd.index("--evaluate") + 1])  # what `redlight dagger --evaluate DIR` leaves
        drove(target, int(cmd[cmd.index("--closed-loop") + 1]))
        target.mkdir(parents=True, exist_ok=True)
        (target / "metrics.json").write_text("{}")
        (target / "dagger.json").write_text("{}")
        return 0

    monkeypatch.setattr(sweep_module, "_run_stage", fake_stage)
    path, runs = stub_sweep(tmp_path), tmp_path / "runs"
    sweep = load_sweep(path, runs, dagger=2, dagger_control=True)
    run = sweep.runs[0]
    run.folder.mkdir(parents=True)
    (run.folder / "metrics.json").write_text("{}")
    sweep_module.dagger_folder(run).mkdir(parents=True)
    drove(sweep_module.dagger_folder(run), 100)
    (sweep_module.dagger_folder(run) / "dagger.json").write_text("{}")  # DAgger done before: only the control runs
    assert not sweep_module.run_complete(sweep, run)
    assert sweep_module.execute_run(sweep, run, None, dict(os.environ), [], lambda: False) == "finished"
    (cmd,) = commands
    assert cmd[3] == "dagger" and cmd[-1] == "--fine_tune_only" and cmd[cmd.index("--rounds") + 1] == "2"
    assert cmd[cmd.index("--out") + 1] == str(run.folder / "dagger_control")  # never DAgger's rounds
    target = Path(cmd[cmd.index("--evaluate") + 1])
    assert target == run.folder.parent / "stub_finetune-seed0"
    named = sweep_module.Run("full-seed0", {}, tmp_path / "full-seed0", "full")
    assert sweep_module.control_folder(named).name == "full_finetune-seed0"  # the name the report pairs
    # With more axes than the seed, the suffix goes before the seed, so the report's condition
    # (the name less its seed) is the run's plus the suffix: both pair with it.
    from redlight.report.paired import condition_of

    axes = sweep_module.Run("aux-max_steps2400-seed1", {}, tmp_path / "aux-max_steps2400-seed1", "aux")
    for folder in (sweep_module.dagger_folder(axes), sweep_module.control_folder(axes)):
        assert folder.name in ("aux-max_steps2400_dagger-seed1", "aux-max_steps2400_finetune-seed1")
        variant = condition_of(sweep_module.Run(folder.name, {}, folder, "aux"))
        assert variant.removesuffix("_dagger").removesuffix("_finetune") == condition_of(axes)
    assert json.loads((run.folder / "run.json").read_text())["dagger_control_command"] == cmd
    assert sweep_module.run_complete(sweep, run)
    assert sweep_module.execute_run(sweep, run, None, dict(os.environ), [], lambda: False) == "finished"
    assert len(commands) == 1  # done: a rerun repeats nothing
    with pytest.raises(sweep_module.SweepError, match="--dagger-control.*--dagger"):
        load_sweep(path, runs, dagger_control=True)
