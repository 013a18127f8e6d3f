"""The project's own verbs (argparse): data, calibrate, evaluate, sweep, report, closed-loop, dagger."""

from __future__ import annotations

import argparse
import json
import sys

from redlight.errors import ConfigError, RedlightError


def _data_parser(sub) -> None:
    data = sub.add_parser("data", help="generate, convert and describe datasets")
    dsub = data.add_subparsers(dest="data_verb", required=True)
    synth = dsub.add_parser("synth", help="generate the synthetic world into the on-disk format")
    from redlight.data.synthetic.generate import DEFAULT_SEQUENCES, DEFAULT_TEST_FRACTION, DEFAULT_VAL_FRACTION

    synth.add_argument("--out", required=True, help="dataset directory to write")
    synth.add_argument("--sequences", type=int, default=DEFAULT_SEQUENCES, help="total sequences (all splits)")
    synth.add_argument("--seed", type=int, default=0)
    synth.add_argument("--val-fraction", type=float, default=DEFAULT_VAL_FRACTION)
    synth.add_argument("--test-fraction", type=float, default=DEFAULT_TEST_FRACTION)
    synth.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    synth.add_argument("--image-size", type=int, nargs=2, metavar=("H", "W"), default=None,
                       help="rendered frame size (default 64 128)")
    synth.add_argument("--no-images", action="store_true", help="camera-less dataset")
    stats = dsub.add_parser("stats", help="print Table 1, target figures and trigger coverage")
    stats.add_argument("dir", help="dataset: a directory or a URI (s3://, gs://, file://)")
    stats.add_argument("--json", help="also write the statistics as JSON here")
    verify = dsub.add_parser("verify", help="check every file of a dataset against its manifest's sizes and SHA-256 "
                                            "(reads the whole dataset once)")
    verify.add_argument("dir", help="dataset: a directory or a URI")
    upgrade = dsub.add_parser("upgrade", help="convert a format-v2 dataset (raw frames under zlib) to v3 (each frame "
                                              "stored once, in an image codec); the samples stay the same")
    upgrade.add_argument("src", help="the v2 dataset directory")
    upgrade.add_argument("out", help="the v3 dataset to write: a directory or a URI")
    _codec_arguments(upgrade, default="raw")
    conv = dsub.add_parser("convert-scenarionet", help="convert ScenarioNet pickles into the on-disk format")
    conv.add_argument("--src", required=True, help="folder of ScenarioNet scenario .pkl files")
    conv.add_argument("--out", required=True, help="dataset to write: a directory or a URI (s3://, gs://, file://)")
    conv.add_argument("--val-fraction", type=float, default=0.2)
    conv.add_argument("--test-fraction", type=float, default=0.2)
    conv.add_argument("--seed", type=int, default=0)
    conv.add_argument("--frame-stride", type=int, default=10, help="steps between frames cut from a scenario")
    conv.add_argument("--smooth", choices=("auto", "none", "rts"), default="auto",
                      help="ego-track smoothing: auto = only tracks that fail the plausibility rule (more than 2%% of "
                           "steps with |a| > 8 m/s² or |jerk| > 50 m/s³); none; rts = always (RTS smoother)")
    _engine_arguments(conv)
    conv.add_argument("--rear-axle-offset", type=float, default=None, metavar="METRES",
                      help="metres from the ego's rear axle forward to its box centre (default: py123d's vehicle "
                           "parameter for the scenario's metadata.dataset; needed for a dataset without one)")
    c123 = dsub.add_parser("convert-123d", help="convert 123D logs (py123d: nuPlan, nuScenes, Waymo, AV2, CARLA, ...) "
                                             "with their front camera into the on-disk format")
    c123.add_argument("--src", required=True, help="a 123D data root (logs/ and maps/) or any folder of 123D logs")
    c123.add_argument("--out", required=True, help="dataset to write: a directory or a URI (s3://, gs://, file://)")
    c123.add_argument("--maps", default=None, help="the 123D maps folder (default: SRC/maps when SRC is a data root; "
                                                   "per-log maps are found in their log folders)")
    c123.add_argument("--camera", default="pcam_f0", help="the camera, as py123d names it (pcam_f0: the front one)")
    c123.add_argument("--image-size", type=int, nargs=2, metavar=("H", "W"), default=[64, 128],
                      help="frames are resized to this (bilinear; untouched at their native size); the paper's is "
                           "480 960")
    c123.add_argument("--no-images", action="store_true", help="camera-less dataset (no camera needed)")
    _codec_arguments(c123, default="jpeg")
    c123.add_argument("--frame-stride", type=int, default=10, help="steps of 0.1 s between frames cut from a log")
    c123.add_argument("--val-fraction", type=float, default=0.2)
    c123.add_argument("--test-fraction", type=float, default=0.2)
    c123.add_argument("--seed", type=int, default=0)
    c123.add_argument("--smooth", choices=("auto", "none", "rts"), default="auto",
                      help="ego-track smoothing, as for convert-scenarionet")
    _engine_arguments(c123)
    e123 = dsub.add_parser("export-123d", help="write synthetic-world sequences as 123D logs (py123d's writers), "
                                             "e.g. to view them in py123d's viewer")
    e123.add_argument("--out", required=True, help="123D data root to write (logs/ inside)")
    e123.add_argument("--sequences", type=int, default=10)
    e123.add_argument("--seed", type=int, default=0)
    e123.add_argument("--split", default="redlight_test", help="py123d split name of the logs")
    e123.add_argument("--image-size", type=int, nargs=2, metavar=("H", "W"), default=None,
                      help="rendered frame size (default 64 128)")


def _engine_arguments(parser) -> None:
    parser.add_argument("--workers", type=int, default=1, metavar="N",
                        help="convert logs in N local processes (default 1: this process); with --ray, the CPUs of "
                             "the local Ray it starts")
    parser.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                        help="convert logs as Ray tasks, one a log: on a local Ray (no ADDRESS) or the cluster at "
                             "ADDRESS (e.g. ray://head:10001 or auto); the tasks write the output")


def _codec_arguments(parser, default: str) -> None:
    from redlight.data.codecs import CODECS, DEFAULT_JPEG_QUALITY, SUBSAMPLING

    parser.add_argument("--image-codec", choices=CODECS, default=default,
                        help=f"how camera frames are stored (default {default}; raw and png are lossless)")
    parser.add_argument("--jpeg-quality", type=int, default=DEFAULT_JPEG_QUALITY, help="JPEG quality 1-100")
    parser.add_argument("--jpeg-subsampling", choices=tuple(SUBSAMPLING), default="4:2:0",
                        help="JPEG chroma subsampling")


def _codec(args):
    from redlight.data.codecs import FrameCodec

    return FrameCodec(args.image_codec, args.jpeg_quality, args.jpeg_subsampling)


def _print_conversion(summary: dict, smooth: str) -> int:
    """A real-log conversion's summary as JSON, its ego-track quality table, and its warnings on stderr."""
    from redlight.data.quality import format_quality

    print(json.dumps(summary, indent=2))
    print("\n".join(format_quality(summary["quality"], f"\nEgo-track quality per source (--smooth {smooth})")))
    timings = summary.get("timings")
    if timings:
        shares = ", ".join(f"{stage} {100 * share:.0f}%" for stage, share in timings["stage_share"].items())
        slowest = ", ".join(f"{t['log']} ({t['seconds']:.1f} s)" for t in timings["slowest_logs"][:3])
        print(f"\nTime per stage ({timings['log_seconds']:.1f} s over the logs): {shares}\nSlowest logs: {slowest}")
    for warning in summary["warnings"]:
        print(f"warning: {warning}", file=sys.stderr)
    return 0


def _run_data(args) -> int:
    if args.data_verb == "synth":
        from redlight.data.synthetic.generate import generate_dataset
        from redlight.data.synthetic.world import WorldConfig

        world = WorldConfig(render_images=not args.no_images)
        if args.image_size:
            world.image_height, world.image_width = args.image_size
        path = generate_dataset(args.out, args.sequences, args.seed, world, args.val_fraction,
                                args.test_fraction, workers=args.workers)
        print(f"wrote {path}")
        return 0
    if args.data_verb == "stats":
        from redlight.atomic import atomic_write_json
        from redlight.data.stats import dataset_statistics, format_statistics

        stats = dataset_statistics(args.dir)
        print(format_statistics(stats))
        if args.json:
            atomic_write_json(args.json, stats)
        return 0
    if args.data_verb == "verify":
        from redlight.data.shards import verify_dataset

        checked = verify_dataset(args.dir)
        for split, counts in checked.items():
            print(f"{split}: {counts['files']} files, {counts['bytes'] / 2**20:.1f} MiB: sizes and SHA-256 as listed")
        return 0
    if args.data_verb == "upgrade":
        from redlight.data.upgrade import upgrade_dataset

        summary = upgrade_dataset(args.src, args.out, _codec(args))
        print(json.dumps(summary, indent=2))
        return 0
    if args.data_verb == "convert-scenarionet":
        from redlight.data.ego_track import TrackConditioning
        from redlight.data.scenarionet import convert_directory

        summary = convert_directory(args.src, args.out, val_fraction=args.val_fraction,
                                    test_fraction=args.test_fraction, seed=args.seed,
                                    frame_stride=args.frame_stride, conditioning=TrackConditioning(smooth=args.smooth),
                                    rear_axle_offset=args.rear_axle_offset, workers=args.workers, ray=args.ray)
        return _print_conversion(summary, args.smooth)
    if args.data_verb == "convert-123d":
        from redlight.data.ego_track import TrackConditioning
        from redlight.data.py123d_logs import convert_directory as convert_123d

        summary = convert_123d(args.src, args.out, camera=None if args.no_images else args.camera,
                               image_size=tuple(args.image_size), frame_stride=args.frame_stride,
                               val_fraction=args.val_fraction, test_fraction=args.test_fraction, seed=args.seed,
                               conditioning=TrackConditioning(smooth=args.smooth), maps=args.maps,
                               codec=_codec(args), workers=args.workers, ray=args.ray)
        return _print_conversion(summary, args.smooth)
    if args.data_verb == "export-123d":
        from redlight.data.synthetic.export_123d import export_world
        from redlight.data.synthetic.world import WorldConfig

        world = WorldConfig()
        if args.image_size:
            world.image_height, world.image_width = args.image_size
        logs = export_world(args.out, args.sequences, args.seed, world, split=args.split)
        print(f"wrote {len(logs)} logs under {args.out}/logs/{args.split}")
        return 0
    raise AssertionError(args.data_verb)


def _calibrate_parser(sub) -> None:
    cal = sub.add_parser("calibrate", help="trigger frequencies on the training split -> trigger weights")
    cal.add_argument("--data", required=True, help="dataset directory")
    cal.add_argument("--beta", type=float, default=0.5, help="exponent of the rule clip((1/f)^beta, 1, w_max)")
    cal.add_argument("--w-max", type=float, default=15.0)
    cal.add_argument("--out", default="experiments/calibrated.yaml", help="config file to write")


def _run_calibrate(args) -> int:
    from redlight.calibrate import calibrate, calibration_yaml, write_calibration
    from redlight.data.stats import dataset_statistics
    from redlight.reweighting import ReweightingConfig

    freqs, weights = calibrate(args.data, args.beta, ReweightingConfig(w_max=args.w_max))
    print("| trigger | train firing fraction | weight |\n|---|---|---|")
    for name in freqs:
        print(f"| {name} | {100 * freqs[name]:.3f}% | {weights[name]:.3f} |")
    stats = dataset_statistics(args.data)
    columns = ("dccl/hard_brake", "accl/launch_from_rest", "dccl", "accl", "rule", "lateral")
    print("\nCoverage: hard brake, launch from rest and each weighter (any trigger), by split and TL relevance")
    print("| split | group | " + " | ".join(columns) + " |\n|---|---|" + "---|" * len(columns))
    fmt = lambda v: "n/a" if v != v else f"{100 * v:.2f}%"  # noqa: E731
    for split, s in stats.items():
        for group in ("all", "tl_relevant", "tl_not_relevant"):
            cells = [fmt(s["coverage"][f"coverage/{group}/{c}"]) for c in columns]
            print(f"| {split} | {group} | " + " | ".join(cells) + " |")
    write_calibration(args.out, calibration_yaml(weights, freqs, args.data, args.beta))
    print(f"\nwrote {args.out}")
    return 0


def _evaluate_parser(sub) -> None:
    ev = sub.add_parser("evaluate", help="score a predictions npz on a split (tables + JSON with CIs)")
    ev.add_argument("--data", required=True, help="dataset: a directory or a URI (s3://, gs://, file://)")
    ev.add_argument("--split", default="val")
    ev.add_argument("--predictions", help="predictions npz (sample_id, future_delta, aux outputs)")
    ev.add_argument("--compare", nargs=2, metavar=("A", "B"), help="paired bootstrap of B - A")
    ev.add_argument("--out", help="JSON file to write")
    ev.add_argument("--resamples", type=int, default=1000, help="bootstrap resamples")
    ev.add_argument("--seed", type=int, default=0, help="bootstrap seed")


def _run_evaluate(args) -> int:
    from redlight.atomic import atomic_write_json
    from redlight.evaluate import compare, evaluate, format_comparison
    from redlight.metrics.bootstrap import BootstrapConfig
    from redlight.metrics.results import json_safe
    from redlight.report.tables import run_tables

    boot = BootstrapConfig(resamples=args.resamples, seed=args.seed)
    if args.compare:
        result = compare(args.data, args.split, *args.compare, bootstrap=boot)
        print(format_comparison(result, *args.compare))
        payload = {"data": args.data, "split": args.split, "a": args.compare[0], "b": args.compare[1],
                   "comparison": result}
    elif args.predictions:
        result = evaluate(args.data, args.split, args.predictions, bootstrap=boot)
        print(run_tables(result, f"{args.split}/"))
        payload = {"data": args.data, "split": args.split, "predictions": args.predictions, "metrics": result}
    else:
        raise ConfigError("give --predictions FILE or --compare A B")
    if args.out:
        atomic_write_json(args.out, json_safe(payload))
        print(f"wrote {args.out}")
    return 0


def _sweep_parser(sub) -> None:
    sw = sub.add_parser("sweep", help="run a W&B-format sweep YAML locally (resumable), or write SLURM scripts")
    sw.add_argument("yaml", help="sweep YAML (method: grid)")
    sw.add_argument("--runs", default="runs", help="parent folder of runs/<sweep>/<run>")
    sw.add_argument("--dry-run", action="store_true", help="print the fit and test commands only")
    sw.add_argument("--parallel", type=int, default=1, help="runs at a time")
    sw.add_argument("--gpus", help="comma-separated GPU ids handed out one per parallel slot")
    sw.add_argument("--devices", type=int, help="devices per run (multi-GPU DDP)")
    sw.add_argument("--seeds", help="comma-separated seeds: adds a seed_everything axis to any sweep")
    sw.add_argument("--only", help="comma-separated run names (aux-seed0) or grid indices (3; SLURM array tasks "
                                   "use these), as --dry-run lists them")
    sw.add_argument("--closed-loop", type=int, default=None, metavar="N",
                    help="after test, drive each run's tested checkpoint through N test scenarios in closed loop "
                         "(both the full loop and --lateral lane)")
    sw.add_argument("--dagger", type=int, default=None, metavar="ROUNDS",
                    help="after test (and closed loop), fine-tune each run with ROUNDS of DAgger and evaluate it as "
                         "the run <condition>_dagger-seed<S> beside it (redlight dagger's defaults otherwise)")
    sw.add_argument("--dagger-control", action="store_true",
                    help="with --dagger: also DAgger's control, the same rounds of fine-tuning without its frames "
                         "(redlight dagger --fine_tune_only), evaluated as the run <condition>_finetune-seed<S>")
    sw.add_argument("--test-checkpoint", choices=("final", "best"), default="final",
                    help="what every run is tested, driven and fine-tuned on: final = last.ckpt, the weights at "
                         "the last step (their EMA under base.yaml), the same budget for every condition; best = "
                         "best.ckpt, each run's best validation (runs may then be tested at different steps)")
    sw.add_argument("--slurm", action="store_true", help="write runs/<sweep>/sweep.sbatch instead of running")
    sw.add_argument("--slurm-gpus", type=int, default=1, help="GPUs per run per node under SLURM")
    sw.add_argument("--slurm-nodes", type=int, default=1, help="nodes per run under SLURM")
    sw.add_argument("--nodes", type=int, default=None,
                    help="nodes per run (passed as --trainer.num_nodes; SLURM tasks set it themselves)")
    sw.add_argument("--slurm-time", default="24:00:00")
    sw.add_argument("--slurm-partition")


def _ints(text):
    return [int(x) for x in text.split(",") if x.strip()] if text else None


def _run_sweep(args) -> int:
    from pathlib import Path

    from redlight.sweep import dry_run, load_sweep, run_sweep, select_runs, write_slurm

    sweep = load_sweep(args.yaml, args.runs, seeds=_ints(args.seeds), closed_loop=args.closed_loop,
                       dagger=args.dagger, dagger_control=args.dagger_control,
                       test_checkpoint=args.test_checkpoint)
    gpus = args.gpus.split(",") if args.gpus else None
    if args.dry_run:
        dry_run(sweep, args.devices, only=select_runs(sweep, args.only), num_nodes=args.nodes,
                parallel=args.parallel, gpus=gpus)
        return 0
    if args.slurm:
        script = write_slurm(sweep, Path(args.runs) / sweep.name / "sweep.sbatch", args.slurm_gpus,
                             args.slurm_nodes, args.slurm_time, args.slurm_partition)
        print(f"wrote {script}; submit with: sbatch {script}")
        return 0
    return run_sweep(sweep, args.parallel, args.devices, gpus, only=select_runs(sweep, args.only),
                     num_nodes=args.nodes)


def _report_parser(sub) -> None:
    rp = sub.add_parser("report", help="tables, figures and one HTML page from runs/<sweep>")
    rp.add_argument("sweep_dir", help="runs/<sweep>")
    rp.add_argument("--out", help="output folder (default: <sweep_dir>/report)")
    rp.add_argument("--pool", nargs="+", default=[], metavar="SWEEP_DIR",
                    help="the same sweep's folders from other machines, pooled: each (seed, machine kind) pair is "
                         "one draw, paired within its machine")
    rp.add_argument("--print", action="store_true", help="also print the Markdown tables")


def _run_report(args) -> int:
    from redlight.report.build import build_report

    md, page, text = build_report(args.sweep_dir, args.out, pool=args.pool)
    if args.print:
        print(text)
    print(f"wrote {md} and {page}")
    return 0


def _closed_loop_parser(sub) -> None:
    from redlight.closed_loop.command import add_parser

    add_parser(sub)


def _run_closed_loop(args) -> int:
    from redlight.closed_loop.command import run

    return run(args)


def _dagger_parser(sub) -> None:
    from redlight.dagger.command import add_parser

    add_parser(sub)


def _run_dagger(args) -> int:
    from redlight.dagger.command import run

    return run(args)


PARSERS = [_data_parser, _calibrate_parser, _evaluate_parser, _sweep_parser, _report_parser, _closed_loop_parser,
           _dagger_parser]
RUNNERS = {"data": _run_data, "calibrate": _run_calibrate, "evaluate": _run_evaluate, "sweep": _run_sweep,
           "report": _run_report, "closed-loop": _run_closed_loop, "dagger": _run_dagger}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="redlight", description="redlight project verbs")
    sub = parser.add_subparsers(dest="verb", required=True)
    for add in PARSERS:
        add(sub)
    return parser


def run_project_verb(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    try:
        return RUNNERS[args.verb](args)
    except RedlightError as err:  # bad input: one line; anything else is a bug and keeps its traceback
        print(f"redlight {args.verb}: error: {err}", file=sys.stderr)
        return 2
