"""DAgger rounds: drive, label, aggregate, fine-tune; resumable per round.

Round r (1..N) drives the round's policy (the checkpoint given for round 1, round r - 1's fine-tuned model
after it) through ``scenarios`` train-split sequences the earlier rounds did not drive, in the full loop
(``lateral`` "policy": the covariate shift is in the path), records every replan's observation with the
expert's plan from the driven state (``labeller.py``), writes those frames as a dataset
(``OUT/round-r/data``, a ``train`` split; its manifest names the policy, the round and the source dataset),
then fine-tunes the round's policy on the run's training set plus every round's frames so far (DAgger's
aggregation) and saves ``OUT/round-r/model.ckpt``. ``OUT/round-r/round.json`` is written last: a round with
it is done and is skipped on a rerun; any other round folder is redone from scratch, so an interruption
repeats no finished round and leaves no half-written one behind. ``fine_tune_only`` is the control that
separates DAgger's labels from its extra training: the same rounds of fine-tuning with no frames.

The fine-tuning budget follows CAT-K (closed-loop supervised fine-tuning of a pretrained SMART): a short
fine-tune from the trained policy at a reduced learning rate, not a retrain. The defaults spend per round a
third of the CPU sweep's fit (200 of 600 steps) at 0.3x its peak LR, with the run's own warm-up and cosine.
"""

from __future__ import annotations

import copy
import json
import shutil
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from redlight import progress
from redlight.atomic import atomic_write_json, file_sha256
from redlight.errors import ConfigError, InputNotFoundError

ROUND_FILE = "round.json"
REST_AT_RED = ("hold", "move_up")


@dataclass(frozen=True)
class DaggerConfig:
    """DAgger's knobs (``redlight dagger --help`` names each flag).

    Attributes:
        rounds: iterations (drive, label, aggregate, fine-tune).
        scenarios: train-split sequences driven per round; round r drives sequences (r-1)N .. rN - 1 of the
            split, so no two rounds drive the same scenario.
        steps: fine-tuning optimizer steps per round.
        lr_scale: the fine-tune's peak LR as a fraction of the run's.
        lateral: closed-loop mode of the collection drives (policy: the full loop; lane: speed only).
        replan_s: replanning period of the collection drives (s); every replan is one recorded frame.
        batch_size: scenarios driven together.
        rest_at_red: what the riding expert plans below the closed loop's at-rest speed (``stop_speed``, 0.3
            m/s) while it stops for a light. "hold": it stops where it is and stays until its reaction to
            green (``HoldAtRest``: from rest it never moves up; an approach ends a few cm short);
            "move_up": it moves up to the line, as the IDM's gap to the line has it. The logged expert is
            never at rest short of a line, so the log does not decide; "move_up" labels teach a policy that
            stopped short to move at red, and a policy that cannot judge the distance from the camera then
            creeps (docs/results.md, DAgger), so "hold" is the default.
        fine_tune_only: the control: the same rounds of fine-tuning (steps, LR, seeds) on the training set
            alone, with no drives and no frames. DAgger's effect is its difference from this control; its
            difference from the trained policy also holds the extra training (docs/results.md). Any dataset
            will do: no expert is asked.
    """

    rounds: int = 2
    scenarios: int = 100
    steps: int = 200
    lr_scale: float = 0.3
    lateral: str = "policy"
    replan_s: float = 0.5
    batch_size: int = 64
    rest_at_red: str = "hold"
    fine_tune_only: bool = False

    def __post_init__(self):
        for name in ("rounds", "scenarios", "steps", "batch_size"):
            if getattr(self, name) < 1:
                raise ConfigError(f"dagger --{name} must be at least 1, got {getattr(self, name)}")
        if self.lr_scale <= 0:
            raise ConfigError(f"dagger --lr_scale must be > 0, got {self.lr_scale}")
        if self.lateral not in ("policy", "lane"):
            raise ConfigError(f"dagger --lateral must be policy or lane, got {self.lateral!r}")
        if self.rest_at_red not in REST_AT_RED:
            raise ConfigError(f"dagger --rest_at_red must be one of {', '.join(REST_AT_RED)}, got {self.rest_at_red!r}")

    @property
    def hold_below(self) -> float | None:
        """The labeller's ``hold_below`` (m/s): the closed loop's at-rest speed for "hold", else None."""
        from redlight.closed_loop.config import ClosedLoopMetricConfig

        return ClosedLoopMetricConfig().stop_speed if self.rest_at_red == "hold" else None


def check_source(datamodule, module) -> Path:
    """The run's dataset, if DAgger can ask an expert there: the synthetic world, with a camera if the
    policy has one.

    Raises:
        ConfigError: real logs (no expert to ask), naming the dataset's generator.
        ConfigKeyError: a camera policy on a camera-less world, naming both keys (``check_camera``).
    """
    from redlight.closed_loop.command import check_camera
    from redlight.closed_loop.scenario import world_config_from_manifest
    from redlight.data.shards import read_manifest

    datamodule.prepare_data()
    path = Path(datamodule.dataset_path())
    generator = read_manifest(path).get("generator") or {}
    if generator.get("name") != "redlight.synthetic":
        raise ConfigError(f"{path / 'manifest.json'}: DAgger needs the synthetic world's expert to label the "
                          f"driven states; this dataset was made by {generator.get('name')!r} (real logs have "
                          "no expert to ask)")
    check_camera(module.vla_config, datamodule, world_config_from_manifest(generator["config"]), str(path))
    return path


DRIVE_KNOBS = ("scenarios", "lateral", "replan_s", "rest_at_red")
"""The knobs of the collection drives and their labels, which the control (``fine_tune_only``) never runs."""


def _record(cfg: DaggerConfig, policy: Path, round_index: int, configs: list[str]) -> dict:
    """What makes a round the same round: its policy (path and bytes, so a redone round r invalidates r + 1),
    the run's configs and every knob that changes its frames or its fine-tune (not ``rounds``: asking for
    more rounds keeps the finished ones; not ``batch_size``: scenarios driven together give the same drives;
    for the control, not ``DRIVE_KNOBS``: it drives nowhere)."""
    ignored = ("rounds", "batch_size") + (DRIVE_KNOBS if cfg.fine_tune_only else ())
    knobs = {k: v for k, v in asdict(cfg).items() if k not in ignored}
    return {"round": round_index, "policy": str(policy), "policy_sha256": file_sha256(policy),
            "configs": [str(c) for c in configs], "dagger": knobs}


_ABSENT = object()


def _stored_record(folder: Path) -> dict | None:
    """The round's ``round.json`` (written last: the round finished its fine-tune), or None."""
    path = folder / ROUND_FILE
    return json.loads(path.read_text()) if path.is_file() else None


def _finished(folder: Path, done: dict | None, expected: dict) -> bool:
    """The round's model and record (``done``) are there, and the record holds every expected value. Its
    knobs are compared one by one, so a control round recorded with the drive knobs it ignores still counts,
    while a round recorded before a knob existed (the knob absent) is redone."""
    if done is None or not (folder / "model.ckpt").is_file():
        return False
    knobs = done.get("dagger") or {}
    return (all(done.get(k) == v for k, v in expected.items() if k != "dagger")
            and all(knobs.get(k, _ABSENT) == v for k, v in expected["dagger"].items()))


def _refuse_the_other_kind(folder: Path, done: dict | None, cfg: DaggerConfig) -> None:
    """A finished round of DAgger (its record ``done``) is never deleted to make room for a control round, nor
    the reverse."""
    if done is None:
        return
    stored = bool((done.get("dagger") or {}).get("fine_tune_only"))
    if stored != cfg.fine_tune_only:
        kinds = {True: "a --fine_tune_only control round", False: "a DAgger round"}
        raise ConfigError(f"{folder / ROUND_FILE}: {kinds[stored]} is there; this run would replace it "
                          f"with {kinds[cfg.fine_tune_only]}: give --out another folder")


def collect(module, dataset: Path, cfg: DaggerConfig, round_index: int, policy: Path, out: Path) -> dict:
    """Drive ``module`` through the round's scenarios, label every replan, write ``out`` as a dataset.
    Returns the collection's summary (frames, simulated and wall seconds, how the policy drove)."""
    from redlight.closed_loop.config import ClosedLoopConfig
    from redlight.closed_loop.policies import ModulePolicy
    from redlight.closed_loop.runner import run_closed_loop
    from redlight.closed_loop.scenario import load_scenarios
    from redlight.dagger.labeller import ExpertLabeller
    from redlight.data.codecs import RENDERED
    from redlight.data.shards import read_manifest, write_manifest, write_split

    first = (round_index - 1) * cfg.scenarios
    scenarios = load_scenarios(dataset, "train", first + cfg.scenarios)[first:]
    if len(scenarios) < cfg.scenarios:
        raise ConfigError(f"dagger round {round_index}: the train split of {dataset} has {first + len(scenarios)} "
                          f"sequences; {cfg.rounds} rounds of --scenarios {cfg.scenarios} need "
                          f"{cfg.rounds * cfg.scenarios}")
    labeller = ExpertLabeller(f"dagger-r{round_index}", hold_below=cfg.hold_below)
    wall = time.perf_counter()
    result = run_closed_loop(ModulePolicy(module), scenarios,
                             ClosedLoopConfig(replan_s=cfg.replan_s, batch_size=cfg.batch_size, lateral=cfg.lateral),
                             keep_frames=0, recorder=labeller)
    wall = time.perf_counter() - wall
    entry = write_split(out, "train", labeller.samples, codec=RENDERED)
    source = read_manifest(dataset).get("generator") or {}
    write_manifest(out, {"train": entry}, {
        "name": "redlight.dagger", "policy": str(policy), "round": round_index, "source_dataset": str(dataset),
        "world_version": source.get("world_version"), "lateral": cfg.lateral, "replan_s": cfg.replan_s,
        "rest_at_red": cfg.rest_at_red, "ego_reference": source.get("ego_reference"),
        "perception_window": source.get("perception_window"),
        "scenarios": [sc.scenario_id for sc in scenarios]}, RENDERED)
    drove = {k: result.summary[k]["value"] for k in ("driving_score", "failure_rate", "red_violation_rate",
                                                     "collision_rate")}
    return {"frames": labeller.frames, "sim_seconds": result.sim_seconds, "collect_wall_seconds": wall,
            "sim_seconds_per_wall_second": result.sim_seconds / max(wall, 1e-9), "policy_drove": drove,
            "ended": result.summary["ended"]}


def fine_tune(module, datamodule, cfg: DaggerConfig, folder: Path, seed: int) -> float:
    """Fine-tune ``module`` for ``cfg.steps`` steps on the datamodule's training set (with its
    ``extra_train``) at ``lr_scale`` x its LR; save ``folder/model.ckpt`` atomically. Returns the seconds."""
    import lightning as L

    L.seed_everything(seed, verbose=False)
    module.train()  # the collection drive left it in eval mode, and Lightning keeps each module's mode
    module.optim_config = replace(module.optim_config, lr=module.optim_config.lr * cfg.lr_scale)
    trainer = L.Trainer(max_steps=cfg.steps, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, num_sanity_val_steps=0, limit_val_batches=0,
                        gradient_clip_val=1.0, use_distributed_sampler=False, devices=1,
                        default_root_dir=str(folder))
    start = time.perf_counter()
    trainer.fit(module, datamodule=datamodule)
    seconds = time.perf_counter() - start
    module.optim_config = replace(module.optim_config, lr=module.optim_config.lr / cfg.lr_scale)
    tmp = folder / ".model.ckpt.tmp"
    trainer.save_checkpoint(str(tmp))
    tmp.replace(folder / "model.ckpt")
    return seconds


def run_dagger(configs: list[str], ckpt: str | Path, cfg: DaggerConfig, out: str | Path, seed: int = 0,
               log=print) -> Path:
    """Every round not yet finished, in order. Returns the last round's checkpoint."""
    from redlight.closed_loop.command import load_datamodule
    from redlight.module import RedLightModule

    ckpt, out = Path(ckpt), Path(out)
    if not ckpt.is_file():
        raise InputNotFoundError(f"checkpoint {str(ckpt)!r} not found")
    datamodule = load_datamodule(configs)
    policy = ckpt
    for r in range(1, cfg.rounds + 1):
        progress.report("dagger", r - 1, cfg.rounds, "rounds")
        folder = out / f"round-{r}"
        expected = _record(cfg, policy, r, configs)
        done = _stored_record(folder)
        if _finished(folder, done, expected):
            log(f"dagger round {r}: finished, skipped ({folder / ROUND_FILE})")
            policy = folder / "model.ckpt"
            continue
        _refuse_the_other_kind(folder, done, cfg)
        if folder.exists():
            shutil.rmtree(folder)  # an interrupted round: redo it whole
        folder.mkdir(parents=True)
        module = RedLightModule.load_from_checkpoint(str(policy), map_location="cpu")
        if cfg.fine_tune_only:
            collected, rounds_data = {"frames": 0}, []
        else:
            dataset = check_source(datamodule, module)
            collected = collect(module, dataset, cfg, r, policy, folder / "data")
            log(f"dagger round {r}: {collected['frames']} frames from {cfg.scenarios} train scenarios "
                f"({collected['sim_seconds_per_wall_second']:.1f} sim-s per wall-s)")
            rounds_data = [str(out / f"round-{k}" / "data") for k in range(1, r + 1)]
        tuning = copy.copy(datamodule)
        tuning.extra_train = rounds_data
        tuning._splits = {}
        fit_seconds = fine_tune(module, tuning, cfg, folder, seed + r)
        atomic_write_json(folder / ROUND_FILE, {**expected, **collected, "fit_seconds": fit_seconds,
                                                "aggregated_frames": len(tuning.train_dataset())})
        log(f"dagger round {r}: fine-tuned {cfg.steps} steps in {fit_seconds:.0f} s -> {folder / 'model.ckpt'}")
        policy = folder / "model.ckpt"
    progress.report("dagger", cfg.rounds, cfg.rounds, "rounds")
    return policy
