"""``redlight sweep``: expand a W&B-format sweep YAML and run it locally, resumably, or write SLURM scripts.

The same YAML runs under ``wandb sweep`` + ``wandb agent`` (its ``command`` uses ``${env}``/``${args}``) and
here, with no server: every grid combination becomes one run folder ``runs/<sweep>/<run-name>/`` holding
``run.json`` (command, parameters, status), ``fit.log``/``test.log``, the resolved config, checkpoints and
``metrics.json`` (test on the final weights, ``last.ckpt``, with CIs; ``tested.json`` names the step and
weights). A run with ``metrics.json`` is finished and skipped; one with ``checkpoints/last.ckpt`` resumes
from it; a failed run is listed at the end with its log path and the sweep exits non-zero. SIGTERM stops the
children, keeps finished runs, and a rerun picks up the rest.
"""

from __future__ import annotations

import itertools
import json
import os
import re
import shlex
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from redlight import progress
from redlight.atomic import atomic_write_bytes, atomic_write_json
from redlight.closed_loop.modes import MODE_FOLDERS, DriveRequest, missing_modes
from redlight.errors import RedlightError

SHORT_NAMES = {
    "model.loss.reweighting.w_max": "wmax",
    "model.loss.reweighting.weighters": "br",
    "model.loss.reweighting.dccl.sustained_accel": "sus",
    "model.loss.reweighting.dccl.hard_brake_accel": "hb",
    "model.loss.reweighting.accl.hard_accel": "ha",
    "model.vla.aux.tl": "tl",
    "model.vla.aux.sl": "sl",
    "model.vla.aux.n_tl": "ntl",
    "model.vla.aux.n_sl": "nsl",
    "model.loss.aux.tl_presence": "ltlp",
    "model.loss.aux.tl_color": "ltlc",
    "model.loss.aux.sl_presence": "lslp",
    "model.loss.aux.sl_distance": "lsld",
    "data.init_args.train_fraction": "frac",
    "seed_everything": "seed",
}
"""Short labels of common keys in run names; other keys use their last dotted component."""


class SweepError(RedlightError, ValueError):
    """A sweep YAML is malformed; the message names the file and the key."""


@dataclass
class Run:
    """One grid point: its name, parameters and folder."""

    name: str
    params: dict
    folder: Path
    condition: str
    test_checkpoint: str = "final"
    """Which checkpoint test, closed loop and DAgger evaluate: ``final`` (``last.ckpt``: the weights at the
    fit's last step, averaged when the fit averages them; every run of a grid at the same budget) or ``best``
    (``best.ckpt``, each run's best validation, so runs of one grid may be tested at different steps)."""

    @property
    def finished(self) -> bool:
        return (self.folder / "metrics.json").is_file()

    @property
    def last_checkpoint(self) -> Path:
        return self.folder / "checkpoints" / "last.ckpt"

    @property
    def best_checkpoint(self) -> Path:
        return self.folder / "checkpoints" / "best.ckpt"

    @property
    def tested_checkpoint(self) -> Path:
        """What test and closed loop evaluate: ``last.ckpt``; with ``test_checkpoint: best``, ``best.ckpt`` (or
        ``last.ckpt`` when there is no best)."""
        if self.test_checkpoint == "best" and self.best_checkpoint.is_file():
            return self.best_checkpoint
        return self.last_checkpoint


@dataclass
class Sweep:
    name: str
    path: Path
    command: list[str]
    parameters: dict[str, list]
    runs: list[Run] = field(default_factory=list)
    seeds: list[int] | None = None
    closed_loop: int | None = None
    """Scenarios each run drives in closed loop after its test (``--closed-loop N``); None = no closed loop."""
    dagger: int | None = None
    """DAgger rounds each run is fine-tuned with after its test (``--dagger ROUNDS``); None = none."""
    dagger_control: bool = False
    """With ``dagger``: also the same rounds of fine-tuning without DAgger's frames (``redlight dagger
    --fine_tune_only``), evaluated as ``<condition>_finetune-...`` (``--dagger-control``), so the report can
    tell DAgger's frames from its extra training."""


def drive_request(sweep: Sweep) -> DriveRequest:
    """What every run of the sweep drives after its test: the first ``--closed-loop N`` test scenarios, in
    both lateral modes."""
    return DriveRequest(split="test", scenarios=sweep.closed_loop, lateral=tuple(MODE_FOLDERS))


def closed_loop_command(sweep: Sweep, run: Run, modes: list[str], threads: int | None = None) -> list[str]:
    """``redlight closed-loop`` on the run's fit config and tested checkpoint, on the test split, for the
    ``--lateral`` modes still missing (one process; each mode writes its folder in the run folder). Used when
    a run was tested before (a resumed sweep); a fresh run drives inside its test stage
    (``ClosedLoopAfterTest``)."""
    cmd = [sys.executable, "-m", "redlight", "closed-loop", "--config", str(run.folder / "config.yaml"),
           "--ckpt_path", str(run.tested_checkpoint), "--split", "test", "--scenarios", str(sweep.closed_loop),
           "--lateral", *modes, "--out", str(run.folder), "--device", "auto"]
    return cmd + (["--threads", str(threads)] if threads else [])


def closed_loop_callback_args(sweep: Sweep) -> list[str]:
    """The test stage's arguments that add ``ClosedLoopAfterTest`` (jsonargparse's list append, ``+=``), so the
    test's process and checkpoint load also serve the closed loop."""
    request = drive_request(sweep)
    return ["--trainer.callbacks+=redlight.closed_loop.callback.ClosedLoopAfterTest",
            f"--trainer.callbacks.scenarios={request.scenarios}",
            f"--trainer.callbacks.lateral={json.dumps(list(request.lateral))}",
            f"--trainer.callbacks.split={request.split}"]


def dagger_folder(run: Run, suffix: str = "_dagger") -> Path:
    """Where a run's DAgger-fine-tuned model is evaluated: the run beside it named with ``suffix`` before its
    seed (``full-seed0`` -> ``full_dagger-seed0``; ``aux-max_steps2400-seed1`` ->
    ``aux-max_steps2400_dagger-seed1``), the name the report pairs with the run (``report.paired``: a
    variant is its condition plus the suffix; a run named without its condition gets it in front:
    ``seed0`` of the sweep ``stub`` -> ``stub_dagger-seed0``). ``suffix`` ``_finetune``: where its
    fine-tune-only control is."""
    if not run.name.startswith(run.condition):
        return run.folder.parent / f"{run.condition}{suffix}-{run.name}"
    seed = re.search(r"-seed\d+$", run.name)
    head, tail = (run.name[:seed.start()], seed.group()) if seed else (run.name, "")
    return run.folder.parent / f"{head}{suffix}{tail}"


def control_folder(run: Run) -> Path:
    """Where a run's DAgger control (fine-tuning alone) is evaluated: ``<condition>_finetune-...`` beside it,
    the name the report pairs with both the run and its DAgger run."""
    return dagger_folder(run, "_finetune")


def _evaluated_folder(run: Run, control: bool) -> Path:
    """The run folder DAgger's model (``control``: its control's) is evaluated into."""
    return control_folder(run) if control else dagger_folder(run)


def dagger_drive_request(sweep: Sweep) -> DriveRequest:
    """What a DAgger (or control) run is driven with after its rounds: ``--closed-loop N`` test scenarios, else
    100 (``redlight dagger``'s default), in both modes."""
    return DriveRequest(split="test", scenarios=sweep.closed_loop or 100, lateral=tuple(MODE_FOLDERS))


def dagger_command(sweep: Sweep, run: Run, control: bool = False, fitted: bool = False) -> list[str]:
    """``redlight dagger`` on the run's fit config and tested checkpoint: rounds into ``<run>/dagger``, the
    final model tested and driven (``--closed-loop`` scenarios, else 100) as the run ``dagger_folder``.
    ``control``: the same with ``--fine_tune_only``, rounds into ``<run>/dagger_control``, evaluated as the run
    ``control_folder``."""
    return [sys.executable, "-m", "redlight", "dagger", "--config", str(run.folder / "config.yaml"),
            "--ckpt_path", str(_tested(run, fitted)), "--rounds", str(sweep.dagger),
            "--out", str(run.folder / ("dagger_control" if control else "dagger")),
            "--evaluate", str(_evaluated_folder(run, control)),
            "--closed-loop", str(dagger_drive_request(sweep).scenarios)] + (["--fine_tune_only"] if control else [])


def _dagger_done(sweep: Sweep, run: Run, control: bool = False) -> bool:
    """Not asked for (``--dagger``; ``control``: ``--dagger-control``), or its run folder complete
    (``dagger.json`` is written after test and closed loop)."""
    from redlight.dagger.command import DAGGER_MARKER

    asked = sweep.dagger_control if control else sweep.dagger
    if not asked:
        return True
    folder = _evaluated_folder(run, control)
    # Its closed loop must answer the request the evaluation makes (dagger_command's --closed-loop) under the
    # current scoring; otherwise the stage reruns, keeping the rounds: only the evaluation is redone.
    return (folder / DAGGER_MARKER).is_file() and not missing_modes(folder, dagger_drive_request(sweep))


def run_complete(sweep: Sweep, run: Run) -> bool:
    """Tested, driven in closed loop when the sweep asks for it (with this ``--closed-loop N``), and
    fine-tuned with DAgger (and its control) when it asks for that."""
    if not run.finished:
        return False
    return ((sweep.closed_loop is None or not _missing_modes(sweep, run)) and _dagger_done(sweep, run)
            and _dagger_done(sweep, run, control=True))


def _missing_modes(sweep: Sweep, run: Run) -> list[str]:
    """The closed-loop modes whose results the run folder lacks, or holds for another request (another N)."""
    return missing_modes(run.folder, drive_request(sweep)) if sweep.closed_loop else []


def global_rank() -> int:
    """This process's global rank under SLURM (``SLURM_PROCID``) or torchrun (``RANK``); 0 elsewhere."""
    return int(os.environ.get("SLURM_PROCID", os.environ.get("RANK", "0")) or 0)


def _value_label(value) -> str:
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, (list, tuple)):
        return "+".join(str(v) for v in value) if value else "none"
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def run_name(params: dict) -> str:
    """e.g. ``full-wmax15-seed0``: the condition file's stem first, then short key labels."""
    parts = []
    for key, value in params.items():
        if key == "config":
            parts.insert(0, Path(str(value)).stem)
        else:
            label = SHORT_NAMES.get(key, key.split(".")[-1])
            parts.append(f"{label}{_value_label(value)}")
    return "-".join(parts).replace("/", "_") or "run"


def format_arg(key: str, value) -> str:
    """``--key=value`` as W&B's ``${args}`` writes it (lists and bools in YAML form jsonargparse reads)."""
    if isinstance(value, bool):
        text = "true" if value else "false"
    elif isinstance(value, (list, tuple, dict)):
        text = json.dumps(value)
    else:
        text = str(value)
    return f"--{key}={text}"


def load_sweep(path: str | Path, runs_root: str | Path = "runs", seeds: list[int] | None = None,
               closed_loop: int | None = None, dagger: int | None = None, dagger_control: bool = False,
               test_checkpoint: str = "final") -> Sweep:
    """Parse and expand a sweep YAML. ``seeds`` adds (or replaces) a ``seed_everything`` axis; ``closed_loop``
    (scenarios) adds the closed-loop stages after test, ``dagger`` (rounds) the DAgger stage after those, and
    ``dagger_control`` its fine-tune-only control after that; ``test_checkpoint`` (``final`` or ``best``) is
    what every run is tested on (``Run.test_checkpoint``).
    They are flags, not YAML keys: W&B validates sweep YAMLs against its schema, which allows no additional
    top-level keys."""
    path = Path(path)
    try:
        spec = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as err:
        raise SweepError(f"{path}: cannot read sweep YAML ({err})") from err
    if not isinstance(spec, dict):
        raise SweepError(f"{path}: a sweep YAML is a mapping")
    if spec.get("method") != "grid":
        raise SweepError(f"{path}: method must be 'grid' (got {spec.get('method')!r})")
    command = spec.get("command")
    if not isinstance(command, list) or "${args}" not in command:
        raise SweepError(f"{path}: 'command' must be a list containing '${{args}}'")
    params = spec.get("parameters")
    if not isinstance(params, dict) or not params:
        raise SweepError(f"{path}: 'parameters' must be a non-empty mapping")
    axes: dict[str, list] = {}
    for key, body in params.items():
        if isinstance(body, dict) and "values" in body and isinstance(body["values"], list) and body["values"]:
            axes[key] = body["values"]
        elif isinstance(body, dict) and "value" in body:
            axes[key] = [body["value"]]
        else:
            raise SweepError(f"{path}: parameters.{key} needs 'values: [...]' (or 'value') for a grid")
    if seeds is not None:
        axes["seed_everything"] = list(seeds)
    name = str(spec.get("name") or path.stem)
    if closed_loop is not None and closed_loop < 1:
        raise SweepError(f"{path}: --closed-loop needs a positive number of scenarios, got {closed_loop}")
    if dagger is not None and dagger < 1:
        raise SweepError(f"{path}: --dagger needs a positive number of rounds, got {dagger}")
    if dagger_control and not dagger:
        raise SweepError(f"{path}: --dagger-control is DAgger's control: it needs --dagger ROUNDS")
    if test_checkpoint not in ("final", "best"):
        raise SweepError(f"{path}: --test-checkpoint is 'final' or 'best', got {test_checkpoint!r}")
    sweep = Sweep(name=name, path=path, command=[str(c) for c in command], parameters=axes,
                  seeds=list(seeds) if seeds is not None else None, closed_loop=closed_loop, dagger=dagger,
                  dagger_control=dagger_control)
    root = Path(runs_root) / name
    keys = list(axes)
    seen = set()
    for combo in itertools.product(*(axes[k] for k in keys)):
        p = dict(zip(keys, combo))
        rn = run_name(p)
        if rn in seen:
            raise SweepError(f"{path}: two grid points share the run name {rn!r}")
        seen.add(rn)
        condition = Path(str(p["config"])).stem if "config" in p else name
        sweep.runs.append(Run(name=rn, params=p, folder=root / rn, condition=condition,
                              test_checkpoint=test_checkpoint))
    return sweep


def select_runs(sweep: Sweep, only: str | None) -> list[int] | None:
    """The run indices ``--only`` names: a comma-separated list of grid indices (``3``) or run names
    (``aux-seed0``), mixed as the user likes; None selects every run. A name or index the grid does not have
    is a ``SweepError`` that lists what it has."""
    if only is None:
        return None
    names = {run.name: i for i, run in enumerate(sweep.runs)}
    chosen = []
    for token in (t.strip() for t in only.split(",")):
        if not token:
            continue
        if token.isdigit() and int(token) < len(sweep.runs):
            chosen.append(int(token))
        elif token in names:
            chosen.append(names[token])
        else:
            shown = ", ".join(f"{i}: {name}" for name, i in names.items())
            raise SweepError(f"{sweep.path}: --only {token!r} is neither a run name nor an index of this grid of "
                             f"{len(sweep.runs)} runs ({shown})")
    return chosen


def base_command(sweep: Sweep, run: Run) -> list[str]:
    """The YAML's command with ``${env}`` dropped, ``redlight`` bound to this interpreter, ``${args}`` filled."""
    out: list[str] = []
    for part in sweep.command:
        if part in ("${env}", "${interpreter}"):
            continue
        if part == "${program}":
            continue
        if part == "${args}" or part == "${args_no_hyphens}":
            out += [format_arg(k, v) for k, v in run.params.items()]
        elif part == "redlight" and not out:
            out += [sys.executable, "-m", "redlight"]
        else:
            out.append(part)
    return out


def _tested(run: Run, fitted: bool) -> Path:
    """The checkpoint test and DAgger load: ``run.tested_checkpoint``, or for a fit still to come (``fitted``)
    the one it leaves: ``last.ckpt``, or with ``test_checkpoint: best`` the ``best.ckpt`` (``base.yaml``'s
    ``RunCheckpoint`` monitors ``val/tl/ade@3s``; a config that drops it would test ``last.ckpt``, which the dry
    run cannot know before the fit)."""
    if fitted:
        return run.best_checkpoint if run.test_checkpoint == "best" else run.last_checkpoint
    return run.tested_checkpoint


def stage_command(sweep: Sweep, run: Run, stage: str, devices: int | None = None,
                  num_nodes: int | None = None, fitted: bool = False) -> list[str]:
    """The fit or test command of a run, with its folder and checkpoint wired in (``fitted``: the test command
    as it will run after a fit still to come, which leaves ``last.ckpt`` and ``best.ckpt``).

    Only logger-independent arguments are added (every Lightning logger has ``save_dir``), so a sweep runs
    with W&B, CSV or TensorBoard alike; W&B's run fields travel as environment variables
    (``run_environment``).
    """
    cmd = base_command(sweep, run)
    if "fit" not in cmd:
        raise SweepError(f"{sweep.path}: the command must run 'redlight fit'")
    cmd[cmd.index("fit")] = stage
    folder = str(run.folder)
    cmd += [f"--trainer.default_root_dir={folder}", f"--trainer.logger.init_args.save_dir={folder}"]
    if devices:
        cmd += [f"--trainer.devices={devices}", "--trainer.strategy=ddp"]
    if num_nodes and num_nodes > 1:
        cmd.append(f"--trainer.num_nodes={num_nodes}")
    if stage == "fit":
        if run.last_checkpoint.is_file():
            cmd.append(f"--ckpt_path={run.last_checkpoint}")
    else:
        cmd += [f"--ckpt_path={_tested(run, fitted)}", f"--model.metrics_path={run.folder / 'metrics.json'}"]
        if stage == "test" and sweep.closed_loop and _missing_modes(sweep, run):
            cmd += closed_loop_callback_args(sweep)
    return cmd


def run_environment(sweep: Sweep, run: Run, stage: str) -> dict[str, str]:
    """W&B's own environment variables for a run's stage: name, group (the sweep), job type (the condition)
    and tags. Other loggers ignore them."""
    return {"WANDB_NAME": run.name if stage == "fit" else f"{run.name}-{stage}", "WANDB_RUN_GROUP": sweep.name,
            "WANDB_JOB_TYPE": run.condition, "WANDB_TAGS": f"{sweep.name},{run.condition}"}


def _read_status(run: Run) -> dict:
    try:
        return json.loads((run.folder / "run.json").read_text())
    except (OSError, ValueError):
        return {}


def _write_status(run: Run, status: str, **extra) -> None:
    if global_rank() != 0:
        return  # under srun with several tasks only the first writes
    kept = {k: v for k, v in _read_status(run).items() if k in ("stages", "machine")}
    tested = tested_record(run)
    if tested is not None:
        kept["tested"] = tested
    info = {"name": run.name, "condition": run.condition, "params": run.params, **kept, "status": status,
            "updated": time.strftime("%Y-%m-%dT%H:%M:%S"), **extra}
    atomic_write_json(run.folder / "run.json", info)


def tested_record(run: Run) -> dict | None:
    """What the run's test evaluated (``tested.json`` beside ``metrics.json``, written by the test: the step,
    ``ema`` or ``raw`` weights, the checkpoint), or None before its test."""
    from redlight.metrics.results import TESTED_FILE

    try:
        return json.loads((run.folder / TESTED_FILE).read_text())
    except (OSError, ValueError):
        return None


def _record_stage(run: Run, stage: str, start: float, end: float, code: int, child: dict | None) -> None:
    """Add a stage's times to run.json: its start, end and seconds (summed over attempts: an interrupted fit and
    its resumption), and what its process reported of the stages inside it, as ``<stage>/<name>`` (data
    generation in the fit, the closed-loop modes in the test or in DAgger) beside the fit's steps and their
    rate."""
    if global_rank() != 0:
        return
    info = _read_status(run)
    stages = info.setdefault("stages", {})
    prior = stages.get(stage)
    record = {"start": _iso(start), "end": _iso(end), "seconds": round(end - start, 3), "returncode": code}
    if prior:  # an earlier attempt of this stage (interrupted or failed): its time counts too
        record.update(start=prior["start"], seconds=round(prior["seconds"] + end - start, 3),
                      attempts=prior.get("attempts", 1) + 1)
    stages[stage] = record
    for name, rec in ((child or {}).get("stages") or {}).items():
        if "start" not in rec:
            continue
        spent = progress.seconds(rec, end)
        sub = {"start": _iso(rec["start"]), "end": _iso(rec.get("end", end)), "seconds": round(spent, 3),
               "done": rec.get("done"), "total": rec.get("total"), "unit": rec.get("unit")}
        if name == stage:  # the stage's own count (the fit's steps), beside the stage's wall time
            record.update({k: sub[k] for k in ("done", "total", "unit")})
            steps = (rec.get("done") or 0) - (rec.get("first") or 0)  # a resumed fit's restored steps excluded
            if sub["unit"] == "steps" and spent > 0 and steps > 0:
                record["steps_per_s"] = round(steps / spent, 3)
        else:
            stages[f"{stage}/{name}"] = sub
    atomic_write_json(run.folder / "run.json", info)


def machine_record(env: dict) -> dict:
    """The machine a run's stages ran on (``sweep_progress.machine``), with the torch threads and the GPU its
    processes get (the slot's ``OMP_NUM_THREADS`` and ``CUDA_VISIBLE_DEVICES``)."""
    from redlight.sweep_progress import machine

    record = machine(env.get("CUDA_VISIBLE_DEVICES"))
    if env.get("OMP_NUM_THREADS"):
        record["torch_threads"] = int(env["OMP_NUM_THREADS"])
    return record


def _iso(t: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(t)) + f".{int(t % 1 * 1000):03d}"


class _Stop(Exception):
    pass


def _run_stage(cmd: list[str], log: Path, env: dict, children: list) -> int:
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as fh:
        fh.write(f"\n$ {shlex.join(cmd)}\n")
        fh.flush()
        proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        children.append(proc)
        try:
            return proc.wait()
        finally:
            children.remove(proc)


def execute_run(sweep: Sweep, run: Run, devices: int | None, env: dict, children: list, stopping,
                num_nodes: int | None = None) -> str:
    """Fit (resuming if possible), then test on the tested checkpoint (``Run.test_checkpoint``), then
    (``sweep.closed_loop``) drive it in closed loop. Returns the final status."""
    if run_complete(sweep, run):
        return "finished"
    if run.finished:
        return _closed_loop_stages(sweep, run, env, children, stopping, [], [])
    run.folder.mkdir(parents=True, exist_ok=True)
    fit_cmd = stage_command(sweep, run, "fit", devices, num_nodes)
    machine = {"machine": machine_record(env)} if global_rank() == 0 else {}  # rank 0 writes run.json
    _write_status(run, "running", fit_command=fit_cmd, **machine)
    ended = _stage(sweep, run, "fit", fit_cmd, env, children, stopping)
    if ended:
        return ended
    test_cmd = stage_command(sweep, run, "test", devices, num_nodes)
    # Only global rank 0 writes metrics.json (and drives), so only it can check them.
    ended = _stage(sweep, run, "test", test_cmd, env, children, stopping,
                   done=lambda: run.finished or global_rank() != 0)
    if ended:
        return ended
    return _closed_loop_stages(sweep, run, env, children, stopping, fit_cmd, test_cmd)


def _stage(sweep: Sweep, run: Run, stage: str, cmd: list[str], env: dict, children: list, stopping,
           done=lambda: True) -> str | None:
    """Run one stage into ``<stage>.log``; None when it succeeded (exit 0 and ``done()``), else the run's final
    status ("interrupted" or "failed"), already written to run.json."""
    log = run.folder / f"{stage.replace('-', '_')}.log"
    progress_file = run.folder / "progress.json"
    progress_file.unlink(missing_ok=True)
    start = time.time()
    code = _run_stage(cmd, log, {**env, **run_environment(sweep, run, stage),
                                 progress.PROGRESS_ENV: str(progress_file)}, children)
    _record_stage(run, stage, start, time.time(), code, progress.read(progress_file))
    if stopping():
        _write_status(run, "interrupted")
        return "interrupted"
    if code != 0 or not done():
        _write_status(run, "failed", stage=stage, returncode=code, log=str(log))
        return "failed"
    return None


def _closed_loop_stages(sweep: Sweep, run: Run, env: dict, children: list, stopping, fit_cmd, test_cmd) -> str:
    """The closed-loop modes the test stage did not drive (a run tested before, or a stage that failed in the
    closed loop). Under SLURM with several tasks only global rank 0 drives, after its test wrote metrics.json."""
    missing = _missing_modes(sweep, run) if global_rank() == 0 else []
    extra = {}
    if missing:
        threads = env.get("OMP_NUM_THREADS")
        cmd = extra["closed_loop_command"] = closed_loop_command(sweep, run, missing, int(threads) if threads else None)
        ended = _stage(sweep, run, "closed-loop", cmd, env, children, stopping,
                       done=lambda: not _missing_modes(sweep, run))
        if ended:
            return ended
    for control in (False, True):  # DAgger, then its control
        if global_rank() == 0 and not _dagger_done(sweep, run, control):
            stage = "dagger-control" if control else "dagger"
            cmd = extra[f"{stage.replace('-', '_')}_command"] = dagger_command(sweep, run, control)
            ended = _stage(sweep, run, stage, cmd, env, children, stopping,
                           done=lambda control=control: _dagger_done(sweep, run, control))
            if ended:
                return ended
    _write_status(run, "finished", **({"fit_command": fit_cmd, "test_command": test_cmd} if fit_cmd else {}), **extra)
    return "finished"


def slot_environment(slot: int, gpus: list[str] | None, parallel: int = 1,
                     cores: int | None = None) -> dict[str, str]:
    """Environment of parallel slot ``slot``: its GPU (ids handed out round-robin), if any were given, and with
    ``parallel`` > 1 its share of the CPU cores as ``OMP_NUM_THREADS`` (torch's intra-op threads: parallel runs
    would otherwise each start one thread per core and oversubscribe them). One run at a time keeps torch's
    default (every core), so its numbers stay those of a plain ``redlight fit``."""
    env = {"CUDA_VISIBLE_DEVICES": gpus[slot % len(gpus)]} if gpus else {}
    if parallel > 1:
        env["OMP_NUM_THREADS"] = str(max(1, (cores or os.cpu_count() or 1) // parallel))
    return env


def run_sweep(sweep: Sweep, parallel: int = 1, devices: int | None = None, gpus: list[str] | None = None,
              only: list[int] | None = None, out=sys.stdout, num_nodes: int | None = None) -> int:
    """Run (or resume) every run of the sweep; returns the exit code (non-zero if any run failed).

    SIGTERM and SIGINT (Ctrl-C) stop it the same way: the runs' process groups (started in their own
    sessions, so a terminal's Ctrl-C does not reach them directly) get SIGTERM, finished runs are kept and a
    rerun continues; the exit code is 128 + the signal.
    """
    runs = [r for i, r in enumerate(sweep.runs) if only is None or i in only]
    children: list[subprocess.Popen] = []
    state = {"stop": None}

    def on_signal(signum, frame):
        state["stop"] = signum
        for proc in list(children):
            try:
                os.killpg(proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
    results: dict[str, str] = {}
    from redlight.sweep_progress import SweepDisplay, busy_cores, busy_warning

    display = SweepDisplay(len(runs), out, slots=parallel)
    began = time.time()
    try:
        pending = [r for r in runs if not run_complete(sweep, r)]
        for r in runs:
            if run_complete(sweep, r):
                results[r.name] = "finished"
                display.skipped(r.name)
        active: list = []
        import threading

        lock = threading.Lock()

        def worker(run: Run, slot: int):
            env = {**os.environ, **slot_environment(slot, gpus, parallel)}
            status = execute_run(sweep, run, devices, env, children, lambda: state["stop"] is not None, num_nodes)
            with lock:
                results[run.name] = status
                display.done_run(run.name, status, _read_status(run).get("stages"))

        slots = list(range(max(1, parallel)))
        while pending and state["stop"] is None:
            while pending and len(active) < len(slots) and state["stop"] is None:
                if not active:  # the sweep's own runs idle: what is busy now is someone else's
                    warning = busy_warning(busy_cores(), os.cpu_count())
                    if warning:
                        display.message(warning)
                run = pending.pop(0)
                used = {s for _, s in active}
                slot = next(s for s in slots if s not in used)
                display.start(run.name, run.folder)
                t = threading.Thread(target=worker, args=(run, slot), daemon=True)
                t.start()
                active.append((t, slot))
            time.sleep(0.2)
            active = [(t, s) for t, s in active if t.is_alive()]
        for t, _ in active:
            t.join()
    finally:
        display.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if only is None:  # an array task (--only) covers one run: its wall time is not the sweep's
        _write_sweep_record(sweep, runs, began, time.time(), results)
    failed = [r for r in runs if results.get(r.name) == "failed"]
    if state["stop"] is not None:
        name = signal.Signals(state["stop"]).name
        print(f"sweep interrupted by {name}: its runs were stopped, finished runs are kept; rerun to continue",
              file=out, flush=True)
        return 128 + int(state["stop"])
    if failed:
        print("failed runs:", file=out)
        for r in failed:
            info = json.loads((r.folder / "run.json").read_text())
            print(f"  {r.name}: {info.get('stage')} exited {info.get('returncode')}; log {info.get('log')}", file=out)
            for line in _tail(info.get("log")):
                print(f"    | {line}", file=out)
        return 1
    print(f"sweep {sweep.name}: {len(runs)} runs finished under {sweep.runs[0].folder.parent}", file=out)
    return 0


def _tail(log: str | None, lines: int = 15) -> list[str]:
    """The last ``lines`` lines of a stage's log (what the failing process said last), or none."""
    try:
        return Path(log).read_text(errors="replace").splitlines()[-lines:] if log else []
    except OSError:
        return []


def _write_sweep_record(sweep: Sweep, runs: list[Run], began: float, ended: float, results: dict) -> None:
    """``runs/<sweep>/sweep.json``: this invocation's wall time and its runs' statuses (the report's cost table
    compares its stage times with it)."""
    if global_rank() != 0 or not runs:
        return
    atomic_write_json(runs[0].folder.parent / "sweep.json", {
        "name": sweep.name, "start": _iso(began), "end": _iso(ended), "seconds": round(ended - began, 3),
        "runs": {r.name: results.get(r.name) for r in runs}})


def planned_stages(sweep: Sweep, run: Run, devices: int | None = None, num_nodes: int | None = None,
                   env: dict | None = None) -> list[tuple[str, list[str]]]:
    """(stage, command) of what ``execute_run`` will run for ``run`` from its folder's state now: the fit and the
    test (with the closed loop inside it) of a run not tested, the closed-loop modes a tested run lacks, then the
    DAgger stages. ``env``: the slot's environment (its threads reach the closed loop's command)."""
    if run_complete(sweep, run):
        return []
    planned = []
    if not run.finished:
        planned += [("fit", stage_command(sweep, run, "fit", devices, num_nodes)),
                    ("test", stage_command(sweep, run, "test", devices, num_nodes, fitted=True))]
    elif _missing_modes(sweep, run):
        threads = (env or {}).get("OMP_NUM_THREADS")
        planned.append(("closed-loop", closed_loop_command(sweep, run, _missing_modes(sweep, run),
                                                           int(threads) if threads else None)))
    for control in (False, True):
        if sweep.dagger and not _dagger_done(sweep, run, control):
            planned.append(("dagger-control" if control else "dagger",
                            dagger_command(sweep, run, control, fitted=not run.finished)))
    return planned


def dry_run(sweep: Sweep, devices: int | None = None, out=None, only: list[int] | None = None,
            num_nodes: int | None = None, parallel: int = 1, gpus: list[str] | None = None) -> None:
    """Print what ``run_sweep`` with the same arguments would run: per selected run, its state and each stage's
    environment and command (``planned_stages``)."""
    out = out or sys.stdout  # the stream of the call, not of the import (a redirected or captured stdout)
    runs = [r for i, r in enumerate(sweep.runs) if only is None or i in only]
    for slot, run in enumerate(r for r in runs if not run_complete(sweep, r)):
        state = "tested" if run.finished else ("resume" if run.last_checkpoint.is_file() else "new")
        print(f"# {run.name} ({state})", file=out)
        slot_env = slot_environment(slot % max(1, parallel), gpus, parallel)
        for stage, cmd in planned_stages(sweep, run, devices, num_nodes, slot_env):
            env = " ".join(f"{k}={shlex.quote(v)}" for k, v in {**slot_env, **run_environment(sweep, run, stage)}
                           .items())
            print(f"{env} {shlex.join(cmd)}", file=out)
    for run in runs:
        if run_complete(sweep, run):
            print(f"# {run.name} (finished: nothing to run)", file=out)


def write_slurm(sweep: Sweep, script: Path, gpus_per_run: int = 1, nodes: int = 1, time_limit: str = "24:00:00",
                partition: str | None = None, extra: list[str] | None = None) -> Path:
    """An sbatch array script: task i runs ``redlight sweep YAML --only i`` (same resume logic), one DDP
    run over ``nodes`` x ``gpus_per_run`` GPUs, ranks started by srun (Lightning reads SLURM's variables)."""
    n = len(sweep.runs)
    lines = ["#!/bin/bash", f"#SBATCH --job-name=redlight-{sweep.name}", f"#SBATCH --array=0-{n - 1}",
             f"#SBATCH --nodes={nodes}", f"#SBATCH --ntasks-per-node={gpus_per_run}",
             f"#SBATCH --gpus-per-node={gpus_per_run}", "#SBATCH --cpus-per-task=8", f"#SBATCH --time={time_limit}",
             f"#SBATCH --output={sweep.runs[0].folder.parent}/slurm-%A_%a.out", "#SBATCH --signal=SIGTERM@120"]
    if partition:
        lines.append(f"#SBATCH --partition={partition}")
    lines += [f"#SBATCH {e}" for e in extra or []]
    devices = gpus_per_run if gpus_per_run > 1 or nodes > 1 else None
    cmd = [sys.executable, "-m", "redlight", "sweep", str(sweep.path), "--runs",
           str(sweep.runs[0].folder.parent.parent), "--only", "${SLURM_ARRAY_TASK_ID}"]
    if sweep.seeds is not None:  # the array spans the seeded grid: each task must expand the same one
        cmd += ["--seeds", ",".join(str(s) for s in sweep.seeds)]
    if sweep.closed_loop:
        cmd += ["--closed-loop", str(sweep.closed_loop)]
    if sweep.dagger:  # each task runs its run's later stages too
        cmd += ["--dagger", str(sweep.dagger)] + (["--dagger-control"] if sweep.dagger_control else [])
    if sweep.runs and sweep.runs[0].test_checkpoint != "final":
        cmd += ["--test-checkpoint", sweep.runs[0].test_checkpoint]
    if devices:
        cmd += ["--devices", str(devices)]
    if nodes > 1:
        cmd += ["--nodes", str(nodes)]
    lines += ["set -euo pipefail", f"cd {shlex.quote(os.getcwd())}",
              "srun " + " ".join(c if c.startswith("${") else shlex.quote(c) for c in cmd), ""]
    atomic_write_bytes(script, "\n".join(lines).encode())
    script.chmod(0o755)
    return script
