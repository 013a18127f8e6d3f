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
    from redlight.data.synthetic.generate import generate_dataset
    from redlight.data.synthetic.world import WORLD_VERSION

    path = ROOT / "benchmarks" / ".cache" / f"synth-{sequences}-{seed}-v{WORLD_VERSION}"
    if not (path / "manifest.json").is_file():
        generate_dataset(path, sequences=sequences, seed=seed, workers=2, progress=False, val_fraction=0.25,
                         test_fraction=0.25)
    return path


def tiny_config(full: bool):
    from redlight.model.backbone import TowerConfig
    from redlight.model.encoders import VisionConfig
    from redlight.model.rule_tokens import AuxTaskConfig
    from redlight.model.vla import VLAConfig, _tiny_qwen3

    vision = VisionConfig(pool="max")  # experiments/model/tiny.yaml
    vision.tower.train_mode = "full"
    vision.tower.config.update(patch_size=8, num_hidden_layers=1)
    return VLAConfig(vision=vision, llm=TowerConfig(config=_tiny_qwen3(), train_mode="full"),
                     aux=AuxTaskConfig(tl=full, sl=full))


def write_result(name: str, result: dict) -> dict:
    RESULTS.mkdir(parents=True, exist_ok=True)
    result = {"benchmark": name, "threads": int(os.environ.get("OMP_NUM_THREADS", "0")) or None, **result}
    (RESULTS / f"{name}.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return result
