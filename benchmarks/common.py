"""Shared helpers for the ratio benchmarks: timing, a cached dataset, tiny-model batches."""

from __future__ import annotations

import json
import os
import resource
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
sys.path.insert(0, str(ROOT))


def timeit(fn, repeat: int = 5, warmup: int = 1) -> float:
    """Median seconds of ``fn()`` over ``repeat`` calls after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def alternating_medians(a, b, pairs: int, warmup: int = 2) -> tuple[float, float]:
    """Median seconds of ``a()`` and ``b()`` timed in alternating single calls (after ``warmup`` of each), so
    slow drifts of the machine hit both alike and cancel in their ratio."""
    for _ in range(warmup):
        a(), b()
    t_a, t_b = [], []
    for _ in range(pairs):
        t = time.perf_counter()
        a()
        t_a.append(time.perf_counter() - t)
        t = time.perf_counter()
        b()
        t_b.append(time.perf_counter() - t)
    return statistics.median(t_a), statistics.median(t_b)


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def bench_dataset(sequences: int = 120, seed: int = 99) -> Path:
    """A small synthetic dataset cached under benchmarks/.cache (generated once)."""
    from redlight.data.schema import SCHEMA_VERSION
    from redlight.data.synthetic.generate import generate_dataset
    from redlight.data.synthetic.world import WORLD_VERSION

    path = ROOT / "benchmarks" / ".cache" / f"synth-{sequences}-{seed}-v{WORLD_VERSION}-s{SCHEMA_VERSION}"
    if not (path / "manifest.json").is_file():
        generate_dataset(path, sequences=sequences, seed=seed, workers=2, progress=False, val_fraction=0.25,
                         test_fraction=0.25)
    return path


def tiny_config(full: bool):
    """The shipped CPU model, ``experiments/model/tiny.yaml``, parsed with jsonargparse (so a benchmark never
    drifts from the config users run), with AUX's TL and SL tasks on (Full) or off (Baseline)."""
    import yaml
    from jsonargparse import ArgumentParser

    from redlight.model.vla import VLAConfig

    vla = yaml.safe_load((ROOT / "experiments" / "model" / "tiny.yaml").read_text())["model"]["vla"]
    vla["aux"] = {"tl": full, "sl": full}
    parser = ArgumentParser(exit_on_error=False)
    parser.add_argument("--vla", type=VLAConfig)
    instantiate = getattr(parser, "instantiate", None) or parser.instantiate_classes  # jsonargparse >= 4.49
    return instantiate(parser.parse_object({"vla": vla})).vla


def write_result(name: str, result: dict) -> dict:
    RESULTS.mkdir(parents=True, exist_ok=True)
    result = {"benchmark": name, "threads": int(os.environ.get("OMP_NUM_THREADS", "0")) or None, **result}
    (RESULTS / f"{name}.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return result
