"""``redlight closed-loop``: drive a trained checkpoint through scenarios of its dataset's split.

The run's config (``runs/<sweep>/<run>/config.yaml``, or any ``--config`` list composed left to right)
names the data; the checkpoint holds the model (its hyperparameters and weights). Results go to ``--out``
(default: ``closed_loop/`` beside the config, ``closed_loop_lane/`` with ``--lateral lane``; with both modes
``--out`` holds both folders) as ``closed_loop.json`` and ``closed_loop_traces.npz``; with a W&B logger in
the config, a table goes to W&B.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

from redlight.closed_loop.modes import MODE_FOLDERS, DriveRequest
from redlight.errors import ConfigError, ConfigKeyError, InputNotFoundError

if TYPE_CHECKING:
    import torch


def add_parser(sub) -> None:
    cl = sub.add_parser("closed-loop", help="drive a checkpoint through the synthetic world's scenarios")
    cl.add_argument("--config", action="append", required=True,
                    help="run config YAML(s), composed left to right (the data section is read)")
    cl.add_argument("--ckpt_path", required=True, help="checkpoint to drive")
    cl.add_argument("--split", default="test", help="split whose sequences are the scenarios")
    cl.add_argument("--scenarios", type=int, default=None, help="the first N sequences of the split (default all)")
    cl.add_argument("--ids", nargs="+", default=None, help="exactly these sequence ids instead")
    cl.add_argument("--out", default=None, help="output folder (default: closed_loop/ beside the first config)")
    cl.add_argument("--replan_s", type=float, default=0.5, help="replanning period (s)")
    cl.add_argument("--batch_size", type=int, default=64, help="scenarios simulated together")
    cl.add_argument("--lateral", choices=("policy", "lane"), nargs="+", default=["policy"],
                    help="policy: follow the plan's path; lane: follow the lane, the policy sets the speed only; "
                         "both (one process): each into its folder under --out")
    cl.add_argument("--threads", type=int, default=None,
                    help="torch CPU threads (1 avoids oversubscription when other jobs share the cores)")
    cl.add_argument("--device", default="auto",
                    help="where the policy runs: auto (a visible CUDA device, else the CPU), cpu, cuda, cuda:1, ...")
    cl.add_argument("--resamples", type=int, default=1000, help="bootstrap resamples")
    cl.add_argument("--wandb", choices=("auto", "off"), default="auto",
                    help="auto: log a table to W&B when the run's config logs to W&B (offline without credentials)")


def load_datamodule(configs: list[str]):
    """The run's datamodule, parsed from its config(s) with jsonargparse (LightningCLI's own parser)."""
    import yaml
    from jsonargparse import ArgumentParser

    from redlight.data.datamodule import DrivingDataModule

    merged: dict = {}
    for path in configs:
        if not Path(path).is_file():
            raise InputNotFoundError(f"config {path!r} not found")
        text = yaml.safe_load(Path(path).read_text()) or {}
        if "data" in text:
            merged["data"] = text["data"]
    if "data" not in merged:
        raise ConfigKeyError(f"none of the configs {configs} has a 'data' section")
    parser = ArgumentParser(exit_on_error=False)
    parser.add_subclass_arguments(DrivingDataModule, "data")
    cfg = parser.parse_object(merged)
    instantiate = getattr(parser, "instantiate", None) or parser.instantiate_classes  # jsonargparse >= 4.49
    return instantiate(cfg)["data"]


def wandb_settings(configs: list[str]) -> dict | None:
    """The W&B logger's init args of the run's config (last config wins), or None if it logs elsewhere."""
    import yaml

    found = None
    for path in configs:
        logger = ((yaml.safe_load(Path(path).read_text()) or {}).get("trainer") or {}).get("logger")
        if isinstance(logger, dict) and "class_path" in logger:
            found = (logger.get("init_args") or {}) if "Wandb" in str(logger["class_path"]) else None
        elif logger is False:
            found = None
    return found


def log_to_wandb(settings: dict, result, out: Path, name: str) -> None:
    """A ``closed_loop`` table (metric, value, CI, n) and the values as summary scalars, in a W&B run of its
    own (job type ``closed-loop``; group and tags from ``WANDB_*`` as ``redlight sweep`` sets them)."""
    from redlight.loggers import RedLightWandbLogger

    logger = RedLightWandbLogger(project=settings.get("project", "redlight"), name=name, save_dir=str(out),
                                 offline=settings.get("offline"), job_type="closed-loop")
    log_result(logger.experiment, result)
    logger.experiment.finish()


def log_result(experiment, result, prefix: str = "closed_loop") -> None:
    """Log ``result``'s summary into a W&B run: ``<prefix>/table`` (metric, value, CI, n) and one scalar per
    metric."""
    import wandb

    table = wandb.Table(columns=["metric", "value", "low", "high", "n"])
    scalars = {}
    for key, entry in result.summary.items():
        if isinstance(entry, dict) and "low" in entry:
            table.add_data(key, entry["value"], entry["low"], entry["high"], entry["n"])
            scalars[f"{prefix}/{key}"] = entry["value"]
    experiment.log({f"{prefix}/table": table, **scalars})


def check_camera(vla_config, datamodule, world, source: str) -> None:
    """A policy with a camera needs a world that renders one.

    Raises:
        ConfigKeyError: naming ``model.vla.vision.enabled`` and the data key that turns the camera off.
    """
    if not vla_config.vision.enabled:
        return  # camera-less policies (the blind bound) drive any world: its frames are just not rendered
    if not world.render_images:
        raise ConfigKeyError(f"the checkpoint's model.vla.vision.enabled is true but the dataset {source} was "
                             "made with world.render_images false (data.init_args.world.render_images): the "
                             "world renders no camera")
    if getattr(datamodule, "camera_less", False):
        raise ConfigKeyError("the checkpoint's model.vla.vision.enabled is true but data.init_args.camera_less "
                             "is true: the policy would drive blind")


def resolve_device(name: str) -> torch.device:
    """``--device``: ``auto`` is the first CUDA device when one is visible (the sweep's ``CUDA_VISIBLE_DEVICES``
    slot), else the CPU; anything else is passed to ``torch.device``.

    Raises:
        ConfigError: a CUDA device asked for where none is available, naming ``--device``.
    """
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError as err:
        raise ConfigError(f"--device {name!r}: {err}") from err
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"--device {name!r}: no CUDA device is available on this machine")
    return device


def drive_module(module, datamodule, request: DriveRequest, out_for, wandb: dict | None = None,
                 experiment=None, log=print) -> dict:
    """Drive a trained model (``RedLightModule`` or ``VLA``, on whatever device it sits) through the scenarios
    of ``datamodule``'s dataset, in each mode of ``request.lateral``, and save each result into
    ``out_for(mode)``. The one implementation behind ``redlight closed-loop`` and the sweep's combined
    test + closed-loop stage (``ClosedLoopAfterTest``). ``wandb``: a W&B logger's init args, each mode then
    logs into a W&B run of its own; ``experiment``: an open W&B run to log into instead (the test's).
    Returns {mode: path of its closed_loop.json}."""
    from redlight.closed_loop.config import ClosedLoopConfig
    from redlight.closed_loop.policies import ModulePolicy
    from redlight.closed_loop.runner import run_closed_loop
    from redlight.closed_loop.scenario import load_scenarios
    from redlight.metrics.bootstrap import BootstrapConfig
    from redlight.report.closed_loop import closed_loop_table

    if not hasattr(datamodule, "dataset_path"):
        raise ConfigError("closed loop: the run's data section is not a redlight datamodule")
    datamodule.prepare_data()
    scenarios = load_scenarios(datamodule.dataset_path(), request.split, request.scenarios,
                               list(request.ids) if request.ids else None)
    vla_config = getattr(module, "vla_config", None) or module.cfg
    check_camera(vla_config, datamodule, scenarios[0].world, str(datamodule.dataset_path()))
    policy = ModulePolicy(module)
    written = {}
    for lateral in dict.fromkeys(request.lateral):
        config = ClosedLoopConfig(replan_s=request.replan_s, batch_size=request.batch_size, lateral=lateral,
                                  bootstrap=BootstrapConfig(resamples=request.resamples))
        result = run_closed_loop(policy, scenarios, config)
        result.request = request.record()
        out = Path(out_for(lateral))
        path = written[lateral] = result.save(out)
        if experiment is not None:
            log_result(experiment, result, MODE_FOLDERS[lateral])
        elif wandb is not None:
            base = os.environ.get("WANDB_NAME") or f"{out.parent.name}-closed-loop"
            log_to_wandb(wandb, result, out, base if lateral == "policy" else f"{base}-lane")
        log(f"closed loop, lateral = {lateral}:")
        log(closed_loop_table({"policy": result.summary}))
        excused = [r["scenario_id"] for r in result.scenarios if r.get("red_too_late_at_start")]
        if excused:
            log(f"not scored: {len(excused)} red light(s) too late to stop for at the drive's start, which the log's "
                f"expert runs too ({', '.join(excused)})")
        log(f"{result.sim_seconds:.0f} simulated s in {result.wall_seconds:.1f} s "
            f"({result.sim_seconds / max(result.wall_seconds, 1e-9):.0f} sim-s/s) on {policy.device}; wrote {path}")
    return written


def run(args) -> int:
    import torch

    from redlight.module import RedLightModule

    if args.threads:
        torch.set_num_threads(args.threads)
    if not Path(args.ckpt_path).is_file():
        raise InputNotFoundError(f"checkpoint {args.ckpt_path!r} not found")
    device = resolve_device(args.device)
    datamodule = load_datamodule(args.config)
    module = RedLightModule.load_from_checkpoint(args.ckpt_path, map_location=device)
    request = DriveRequest(split=args.split, scenarios=args.scenarios, ids=tuple(args.ids) if args.ids else None,
                           lateral=tuple(args.lateral), replan_s=args.replan_s, batch_size=args.batch_size,
                           resamples=args.resamples)
    settings = wandb_settings(args.config) if args.wandb == "auto" else None
    drive_module(module, datamodule, request, lambda lateral: output_folder(args, lateral), settings)
    return 0


def output_folder(args, lateral: str) -> Path:
    """``--out`` itself for one mode; with several, ``--out`` (default: the config's folder) holds each mode's
    folder (``MODE_FOLDERS``). Without ``--out`` a single mode also goes to its folder beside the config."""
    modes = list(dict.fromkeys(args.lateral))
    if args.out and len(modes) == 1:
        return Path(args.out)
    parent = Path(args.out) if args.out else Path(args.config[0]).parent
    return parent / MODE_FOLDERS[lateral]

