"""The conversion engine both real-log adapters run on: many logs, one log a task, in this process, in local
worker processes (``--workers N``) or as Ray tasks on a local Ray or a cluster (``--ray [ADDRESS]``).

- **A part per log.** Each log converts into ``OUT/_parts/<key>/``, a small dataset of the on-disk format whose
  manifest, written last with its files' sizes and SHA-256, commits it. A part with a manifest is done; one
  without never counts. The task writes it, wherever it runs (a local folder or object storage).
- **Resume.** A rerun skips the logs whose part is done and converts the rest. A log that fails is named with
  its error in ``OUT/_parts/failures.json`` and retried on the next run; no dataset is assembled while one
  fails.
- **Assembly.** With every log done, each split is written from its logs' parts in log order (samples streamed
  through the split writer, camera frames handed on as stored, not encoded again), the manifest follows, and
  the parts are removed.

A part depends only on its log and the options, and assembly only on the parts in log order, so one process,
N workers and Ray write the same bytes (tested). Which split a log goes to is decided before any task runs,
from the sorted log ids alone.
"""

from __future__ import annotations

import hashlib
import json
import re
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field

from redlight.data.codecs import FrameCodec
from redlight.data.shards import SPLITS, DatasetError, clear_incomplete, read_manifest, write_manifest, write_split
from redlight.data.storage import Location
from redlight.errors import ConfigError, RedlightError

PARTS_DIR = "_parts"
FAILURES = "failures.json"
SHARD_SAMPLES = 2048
"""Samples per shard of the assembled splits."""


class ConversionError(RedlightError, RuntimeError):
    """One or more logs failed to convert; the message names the first and the failures file."""


@dataclass(frozen=True)
class LogJob:
    """One log to convert: its name (unique among the run's logs), what the adapter reads (a path), and the
    split it goes to (``train``, ``val`` or ``test``)."""

    name: str
    source: str
    split: str

    @property
    def key(self) -> str:
        """The part's folder name: the log's name made safe for any filesystem, and a digest of its source."""
        safe = re.sub(r"[^A-Za-z0-9._-]+", "_", self.name)[:80]
        return f"{safe}-{hashlib.blake2b(self.source.encode(), digest_size=6).hexdigest()}"


@dataclass
class LogOutput:
    """What an adapter's task returns for one log: its samples (an iterable, consumed once, while they are
    written), extra sample sets the summary needs (by name: written as further splits of the part), a JSON record
    for the summary, and the seconds it spent per stage."""

    samples: Iterable[dict]
    summary: dict
    stages: dict[str, float] = field(default_factory=dict)
    extra: dict[str, Iterable[dict]] = field(default_factory=dict)


@dataclass
class LogDone:
    """A log's outcome: its job, the samples its part holds, the seconds per stage (``write`` included), the
    adapter's record, its error (a failed log) and whether an earlier run had converted it."""

    job: LogJob
    samples: int = 0
    stages: dict[str, float] = field(default_factory=dict)
    summary: dict = field(default_factory=dict)
    error: str | None = None
    resumed: bool = False

    @property
    def seconds(self) -> float:
        return float(sum(self.stages.values()))


def part_of(out: Location, job: LogJob) -> Location:
    return out / PARTS_DIR / job.key


def fingerprint(options: dict, codec: FrameCodec) -> str:
    """A digest of everything a part's samples depend on beside its log: the task's options, the codec and the
    schema version. A part made with other options is not reused (it is converted again)."""
    from dataclasses import asdict, is_dataclass

    from redlight.data.schema import SCHEMA_VERSION

    def plain(value):
        return asdict(value) if is_dataclass(value) else str(value)

    text = json.dumps({"options": options, "codec": codec.manifest(), "schema": SCHEMA_VERSION}, sort_keys=True,
                      default=plain)
    return hashlib.sha256(text.encode()).hexdigest()


def _done_part(out: Location, job: LogJob, digest: str) -> LogDone | None:
    """The outcome recorded in a committed part made with the same options (``digest``), or None when the part
    is missing, incomplete or made otherwise."""
    part = part_of(out, job)
    if not (part / "manifest.json").is_file():
        return None
    try:
        manifest = read_manifest(part)
    except DatasetError:
        return None
    generator = manifest["generator"]
    if generator.get("source") != job.source or generator.get("fingerprint") != digest:
        return None
    return LogDone(job, samples=int(manifest["splits"]["samples"]["frames"]), stages=generator["stages"],
                   summary=generator["summary"], resumed=True)


def run_job(job: LogJob, task: Callable[[LogJob, dict], LogOutput], options: dict, out: str,
            codec: FrameCodec) -> LogDone:
    """Convert one log into its part, unless an earlier run did with the same options (a worker process's or a
    Ray task's body). Any error is returned, not raised, so that the other logs go on."""
    root = Location.of(out)
    digest = fingerprint(options, codec)
    part = part_of(root, job)
    try:
        done = _done_part(root, job, digest)
        if done is not None:
            return done
        part.mkdir()
        clear_incomplete(part)
        output = task(job, options)
        start = time.perf_counter()
        splits = {"samples": write_split(part, "samples", output.samples, SHARD_SAMPLES, codec)}
        for name, samples in output.extra.items():
            splits[name] = write_split(part, name, samples, SHARD_SAMPLES, codec)
        stages = {**output.stages, "write": time.perf_counter() - start}
        write_manifest(part, splits, {"name": "redlight.part", "log": job.name, "source": job.source,
                                      "split": job.split, "summary": output.summary, "stages": stages,
                                      "fingerprint": digest}, codec)
    except Exception as err:  # noqa: BLE001 (a log's failure of any kind is named and the run goes on)
        return LogDone(job, error=f"{type(err).__name__}: {err}")
    return LogDone(job, samples=int(splits["samples"]["frames"]), stages=stages, summary=output.summary)


def _serial(jobs, task, options, out, codec) -> Iterator[LogDone]:
    for job in jobs:
        yield run_job(job, task, options, out, codec)


def _processes(jobs, task, options, out, codec, workers: int) -> Iterator[LogDone]:
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from multiprocessing import get_all_start_methods, get_context

    # Forked where the platform can (as the synthetic world's generator does): a worker inherits the imports
    # the adapter made (py123d's take 4.5 s to import), where a spawned one would pay them again.
    context = get_context("fork" if "fork" in get_all_start_methods() else "spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
        futures = {pool.submit(run_job, job, task, options, out, codec): job for job in jobs}
        for future in as_completed(futures):
            try:
                yield future.result()
            except Exception as err:  # noqa: BLE001 (a worker that died, e.g. killed for memory: that log failed)
                yield LogDone(futures[future], error=f"{type(err).__name__}: {err}")


def _ray(jobs, task, options, out, codec, address: str, workers: int | None) -> Iterator[LogDone]:
    try:
        import ray
    except ImportError as err:
        raise ConfigError(f"--ray needs Ray: pip install -e '.[123d]' (it brings ray) ({err})") from err
    started = False
    if not ray.is_initialized():
        local = address in ("", "local", None)
        ray.init(address=None if local else address, num_cpus=workers if local and workers else None,
                 include_dashboard=False, log_to_driver=False, configure_logging=False)
        started = True
    try:
        # Ray retries a task whose worker died (a node lost, the memory monitor); run_job returns its own errors.
        remote = ray.remote(num_cpus=1, max_retries=2, retry_exceptions=False)(run_job)
        refs = {remote.remote(job, task, options, out, codec): job for job in jobs}
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            try:
                yield ray.get(ready[0])
            except Exception as err:  # noqa: BLE001 (the task failed beyond its retries: that log failed)
                yield LogDone(refs[ready[0]], error=f"{type(err).__name__}: {err}")
    finally:
        if started:
            ray.shutdown()


def _bar(total: int, progress: bool):
    from tqdm import tqdm

    tty = sys.stderr.isatty()
    # A terminal gets one line updated in place; a log file (CI, SLURM) a line every 10 s at most.
    return tqdm(total=total, unit="log", desc="convert", disable=not progress, dynamic_ncols=tty,
                mininterval=0.5 if tty else 10.0, file=sys.stderr)


def convert_logs(jobs: list[LogJob], task: Callable[[LogJob, dict], LogOutput], options: dict,
                 out: str | Location, codec: FrameCodec, workers: int = 1, ray: str | None = None,
                 progress: bool = True, error: type[RedlightError] = ConversionError,
                 ) -> tuple[dict[str, dict], list[LogDone]]:
    """Convert every log into its part (skipping those done), then assemble the splits.

    Args:
        jobs: the logs, in log order (the order of the assembled splits).
        task: the adapter's module-level function (picklable by reference) that converts one log.
        options: the task's options (picklable).
        out: the dataset's folder or URI.
        workers: local processes (1: this process); with ``ray``, the local Ray's CPUs.
        ray: None (no Ray), ``"local"`` (start a local Ray) or a cluster's address.

    Returns:
        (the manifest entry of each split that has samples, every log's outcome in log order).

    Raises:
        ``error`` (the adapter's error class): naming the first failed log and the failures file, after every
        other log has been converted.
    """
    root = Location.of(out)
    if workers < 1:
        raise ConfigError(f"--workers {workers}: expected 1 or more")
    names = [job.name for job in jobs]
    if len(set(names)) != len(names):
        twice = sorted({n for n in names if names.count(n) > 1})
        raise ConfigError(f"two logs share the name {twice[0]!r}: log names must be unique within a conversion")
    if root.is_local:  # the tasks may run elsewhere (Ray): an absolute path means the same folder there
        root = Location.of(root.local_path().resolve())
    root.mkdir()
    (root / PARTS_DIR).mkdir()
    clear_incomplete(root)
    out_text = str(root)
    if ray is not None:
        runner = _ray(jobs, task, options, out_text, codec, ray, workers)
    elif workers > 1 and len(jobs) > 1:
        runner = _processes(jobs, task, options, out_text, codec, min(workers, len(jobs)))
    else:
        runner = _serial(jobs, task, options, out_text, codec)
    outcomes: dict[str, LogDone] = {}
    bar = _bar(len(jobs), progress)
    frames = 0
    with bar:
        for done in runner:
            outcomes[done.job.name] = done
            frames += done.samples
            bar.set_postfix(frames=frames, failed=sum(d.error is not None for d in outcomes.values()), refresh=False)
            bar.update(1)
    ordered = [outcomes[job.name] for job in jobs]
    for d in ordered:  # a part a task wrote where this process cannot see it (a Ray node's own disk) is no part
        if d.error is None and not (part_of(root, d.job) / "manifest.json").is_file():
            d.error = (f"its part {part_of(root, d.job)} is not visible here: on a Ray cluster, --out must be "
                       "shared by every node (object storage such as s3://, or a shared filesystem)")
    failures = [d for d in ordered if d.error is not None]
    failures_file = root / PARTS_DIR / FAILURES
    if failures:
        failures_file.write_json([{"log": d.job.name, "source": d.job.source, "error": d.error} for d in failures])
        first, kept = failures[0], len(jobs) - len(failures)
        raise error(f"{len(failures)} of {len(jobs)} logs failed; the first: {first.job.source}: {first.error} "
                    f"(all are named in {failures_file}; a rerun converts them and keeps the {kept} done)")
    failures_file.delete()
    splits = {}
    for split in SPLITS:
        mine = [d for d in ordered if d.job.split == split and d.samples]
        if mine:
            splits[split] = write_split(root, split, _part_samples(root, mine, codec), SHARD_SAMPLES, codec)
    return splits, ordered


def _part_samples(root: Location, done: list[LogDone], codec: FrameCodec) -> Iterator[dict]:
    """The samples of the parts, in order. Encoded frames go on as stored (the split writer checks them);
    lossless raw frames are handed on as pixels, which the writer stores as they were."""
    from redlight.data.split import SplitData

    for d in done:
        data = SplitData(part_of(root, d.job), "samples", verify="full")
        for i in range(len(data)):
            yield data.sample(i, decode=codec.name == "raw")


def part_columns(out: str | Location, done: LogDone, split: str = "samples") -> dict | None:
    """The numeric columns of one split of a log's part (``samples``, or an extra set), or None without one."""
    from redlight.data.split import SplitData

    part = part_of(Location.of(out), done.job)
    if split not in read_manifest(part)["splits"]:
        return None
    data = SplitData(part, split)
    if not len(data):
        return None
    return {**data.columns, "sequence_id": list(data.sequence_ids)}


def remove_parts(out: str | Location) -> None:
    """Delete the parts once the dataset's manifest is written (the dataset is complete; nothing resumes)."""
    root = Location.of(out)
    (root / PARTS_DIR).delete_tree()


def timing_summary(done: list[LogDone], slowest: int = 5) -> dict:
    """The run's per-log timings: the slowest logs (seconds) and each stage's share of the time spent converting
    (logs resumed from an earlier run count with the times they took then)."""
    totals: dict[str, float] = {}
    for d in done:
        for stage, seconds in d.stages.items():
            totals[stage] = totals.get(stage, 0.0) + float(seconds)
    spent = sum(totals.values()) or 1.0
    ranked = sorted(done, key=lambda d: -d.seconds)[:slowest]
    return {"slowest_logs": [{"log": d.job.name, "seconds": round(d.seconds, 3)} for d in ranked],
            "stage_share": {k: round(v / spent, 4) for k, v in sorted(totals.items(), key=lambda kv: -kv[1])},
            "log_seconds": round(spent, 3), "resumed_logs": sum(d.resumed for d in done)}
