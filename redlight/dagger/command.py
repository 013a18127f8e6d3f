"""``redlight dagger``: closed-loop fine-tuning of a trained run with the world's expert as labeller.

    redlight dagger --config runs/2x2/baseline-seed0/config.yaml \\
        --ckpt_path runs/2x2/baseline-seed0/checkpoints/last.ckpt --rounds 2

Rounds go to ``--out`` (default: ``dagger/`` beside the config; ``rounds.py`` describes them and how a rerun
resumes). With ``--evaluate DIR`` the last round's model is then tested on the run's test split and driven
through ``--closed-loop`` test scenarios in both modes, and DIR becomes a run folder of its own (its
``config.yaml``, ``dagger.json``, ``metrics.json``, ``closed_loop/``, ``closed_loop_lane/``): put it beside
the run in its sweep folder as ``<condition>_dagger-seed<S>`` and the report pairs it with the condition.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from redlight.atomic import atomic_write_json
from redlight.errors import InputNotFoundError

DAGGER_MARKER = "dagger.json"
"""A run folder made by ``--evaluate``, written after its test and both closed-loop modes (so it marks the
folder complete): the report reads the folder as the condition fine-tuned with DAgger."""


def add_parser(sub) -> None:
    from redlight.dagger.rounds import REST_AT_RED, DaggerConfig

    d = DaggerConfig()
    dp = sub.add_parser("dagger", help="closed-loop fine-tuning (DAgger) with the world's expert as labeller")
    dp.add_argument("--config", action="append", required=True, help="the run's config YAML(s), left to right")
    dp.add_argument("--ckpt_path", required=True, help="the trained checkpoint round 1 drives")
    dp.add_argument("--rounds", type=int, default=d.rounds, help="DAgger rounds")
    dp.add_argument("--scenarios", type=int, default=d.scenarios, help="train-split scenarios driven per round")
    dp.add_argument("--steps", type=int, default=d.steps, help="fine-tuning steps per round")
    dp.add_argument("--lr_scale", type=float, default=d.lr_scale, help="fine-tuning peak LR / the run's")
    dp.add_argument("--lateral", choices=("policy", "lane"), default=d.lateral, help="collection drive mode")
    dp.add_argument("--replan_s", type=float, default=d.replan_s, help="replanning period (s)")
    dp.add_argument("--batch_size", type=int, default=d.batch_size, help="scenarios driven together")
    dp.add_argument("--rest_at_red", choices=REST_AT_RED, default=d.rest_at_red,
                    help="the riding expert at rest short of a red line: hold there, or move up to the line")
    dp.add_argument("--fine_tune_only", action="store_true",
                    help="the control: the same fine-tuning rounds on the training set alone (no drives, no frames)")
    dp.add_argument("--seed", type=int, default=None, help="fine-tuning seed (default: the run's seed_everything)")
    dp.add_argument("--out", default=None,
                    help="rounds folder (default: dagger/ beside the first config, dagger_control/ for the control)")
    dp.add_argument("--evaluate", default=None, metavar="DIR",
                    help="test the last round's model and drive it; DIR becomes its run folder")
    dp.add_argument("--closed-loop", type=int, default=100, metavar="N", dest="closed_loop",
                    help="test scenarios driven by --evaluate (both modes)")
    dp.add_argument("--threads", type=int, default=None, help="torch CPU threads")


def _run_seed(configs: list[str]) -> int:
    import yaml

    seed = 0
    for path in configs:
        value = (yaml.safe_load(Path(path).read_text()) or {}).get("seed_everything")
        seed = seed if value is None else int(value)
    return seed


def evaluate(configs: list[str], ckpt: Path, rounds_folder: Path, folder: Path, scenarios: int, log=print) -> None:
    """Make ``folder`` the run folder of ``ckpt``: config, marker, test metrics, closed loop in both modes."""
    import lightning as L

    from redlight.closed_loop.command import drive_module, load_datamodule
    from redlight.closed_loop.modes import MODE_FOLDERS, DriveRequest
    from redlight.module import RedLightModule

    folder.mkdir(parents=True, exist_ok=True)
    (folder / DAGGER_MARKER).unlink(missing_ok=True)  # written last: its presence marks the folder complete
    shutil.copyfile(configs[0], folder / "config.yaml")
    datamodule = load_datamodule(configs)
    module = RedLightModule.load_from_checkpoint(str(ckpt), map_location="cpu")
    module.metrics_path = str(folder / "metrics.json")
    L.seed_everything(_run_seed(configs), verbose=False)
    trainer = L.Trainer(logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, use_distributed_sampler=False, devices=1,
                        default_root_dir=str(folder))
    trainer.test(module, datamodule=datamodule, verbose=False)
    request = DriveRequest(split="test", scenarios=scenarios, ids=None, lateral=("policy", "lane"))
    drive_module(module, datamodule, request, lambda lateral: folder / MODE_FOLDERS[lateral], log=log)
    rounds = sorted(rounds_folder.glob("round-*/round.json"), key=lambda p: int(p.parent.name.split("-")[1]))
    records = [json.loads(p.read_text()) for p in rounds]
    control = any(r.get("dagger", {}).get("fine_tune_only") for r in records)
    atomic_write_json(folder / DAGGER_MARKER, {"checkpoint": str(ckpt), "source_configs": configs,
                                               "fine_tune_only": control, "rounds": records})


def run(args) -> int:
    import torch

    from redlight.dagger.rounds import DaggerConfig, run_dagger

    if args.threads:
        torch.set_num_threads(args.threads)
    for path in args.config:
        if not Path(path).is_file():
            raise InputNotFoundError(f"config {path!r} not found")
    cfg = DaggerConfig(rounds=args.rounds, scenarios=args.scenarios, steps=args.steps, lr_scale=args.lr_scale,
                       lateral=args.lateral, replan_s=args.replan_s, batch_size=args.batch_size,
                       rest_at_red=args.rest_at_red, fine_tune_only=args.fine_tune_only)
    default_out = "dagger_control" if args.fine_tune_only else "dagger"  # the control never reuses DAgger's rounds
    out = Path(args.out) if args.out else Path(args.config[0]).parent / default_out
    seed = _run_seed(args.config) if args.seed is None else args.seed
    last = run_dagger(args.config, args.ckpt_path, cfg, out, seed)
    if args.evaluate:
        evaluate(args.config, last, out, Path(args.evaluate), args.closed_loop)
    return 0
