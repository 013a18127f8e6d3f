"""Generate the synthetic world into the on-disk format: splits by sequence, parallel and deterministic."""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
from dataclasses import asdict
from functools import partial
from pathlib import Path

import numpy as np
from tqdm import tqdm

from redlight.data.schema import SCHEMA_VERSION
from redlight.data.shards import SPLITS, clear_incomplete, write_manifest, write_split
from redlight.data.synthetic.world import WORLD_VERSION, WorldConfig, make_samples

DEFAULT_SEQUENCES = 5000
"""Total sequences of the default dataset: 2,000 train and 1,500 each for val and test, so that every
rule-compliance metric has at least 300 eligible frames in the validation split."""
DEFAULT_VAL_FRACTION = 0.3
DEFAULT_TEST_FRACTION = 0.3


def split_assignment(sequences: int, seed: int, val_fraction: float, test_fraction: float) -> dict[str, list[int]]:
    """Sequence indices of each split: a seeded permutation cut by the fractions, each part sorted."""
    if not 0.0 <= val_fraction < 1.0 or not 0.0 <= test_fraction < 1.0 or val_fraction + test_fraction >= 1.0:
        raise ValueError(f"val_fraction={val_fraction} and test_fraction={test_fraction} must leave a train split")
    order = np.random.default_rng([seed, 0xC0FFEE]).permutation(sequences)
    n_val, n_test = int(round(sequences * val_fraction)), int(round(sequences * test_fraction))
    parts = {"val": order[:n_val], "test": order[n_val : n_val + n_test], "train": order[n_val + n_test :]}
    return {k: sorted(int(i) for i in v) for k, v in parts.items()}


def config_hash(sequences: int, seed: int, config: WorldConfig, val_fraction: float, test_fraction: float) -> str:
    """A short stable hash of everything that determines the dataset's bytes."""
    key = json.dumps(
        {"sequences": sequences, "seed": seed, "world": asdict(config), "val": val_fraction, "test": test_fraction,
         "world_version": WORLD_VERSION, "schema_version": SCHEMA_VERSION},
        sort_keys=True,
    )
    return hashlib.sha256(key.encode()).hexdigest()[:16]


def generate_dataset(
    out: str | Path,
    sequences: int = DEFAULT_SEQUENCES,
    seed: int = 0,
    config: WorldConfig | None = None,
    val_fraction: float = DEFAULT_VAL_FRACTION,
    test_fraction: float = DEFAULT_TEST_FRACTION,
    workers: int | None = None,
    progress: bool = True,
) -> Path:
    """Write train/val/test splits of the synthetic world to ``out``; return the path.

    The bytes depend only on the arguments (not on ``workers``): each sequence is seeded by (seed, index),
    results are consumed in index order, and the manifest is written last.
    """
    config = config or WorldConfig()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    clear_incomplete(out)
    assignment = split_assignment(sequences, seed, val_fraction, test_fraction)
    workers = workers if workers is not None else min(mp.cpu_count(), 8)
    bar = tqdm(total=sequences, desc=f"synth {out}", unit="seq", disable=not progress)
    splits = {}
    job = partial(make_samples, seed, config=config)
    pool = mp.get_context("fork").Pool(workers) if workers > 1 else None
    try:
        for split in SPLITS:
            indices = assignment[split]
            results = pool.imap(job, indices, chunksize=8) if pool else map(job, indices)

            def frames(results=results):
                for samples in results:
                    bar.update(1)
                    yield from samples

            splits[split] = write_split(out, split, frames())
    finally:
        if pool:
            pool.terminate()
        bar.close()
    generator = {
        "name": "redlight.synthetic",
        "world_version": WORLD_VERSION,
        "seed": seed,
        "sequences": sequences,
        "val_fraction": val_fraction,
        "test_fraction": test_fraction,
        "config": asdict(config),
    }
    write_manifest(out, splits, generator)
    return out
