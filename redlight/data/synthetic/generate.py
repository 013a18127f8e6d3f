"""Generate the synthetic world into the on-disk format: splits by sequence, parallel and deterministic.

This is where the world (``world.py``: simulation and targets) meets the renderer (``render.py``): it cuts
each sequence's frames, renders their camera history, renders the counterfactual (light-swapped) frames of
val/test frames with a resolved light, and counts how often the ego-relevant lamp is in view.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
from dataclasses import asdict
from functools import partial
from pathlib import Path

import numpy as np
from tqdm import tqdm

from redlight import progress as run_progress
from redlight.data import ego_reference
from redlight.data.codecs import RENDERED
from redlight.data.schema import IMAGE_FRAMES, SCHEMA_VERSION, TL_NONE
from redlight.data.shards import SPLITS, clear_incomplete, write_manifest, write_split
from redlight.data.synthetic.decision_frames import decision_frames
from redlight.data.synthetic.expert import controller_states
from redlight.data.synthetic.recovery import draw_perturbation, recovery_sample
from redlight.data.synthetic.render import lamp_in_view, render_frame, render_view
from redlight.data.synthetic.world import (
    IMAGE_STRIDE,
    VISIBILITY_RANGE_M,
    WORLD_VERSION,
    Sequence,
    WorldConfig,
    cut_frames,
    ego_light_index,
    simulate_sequence,
)
from redlight.errors import ConfigError
from redlight.kinematics import DT

DEFAULT_SEQUENCES = 5000
"""Total sequences of the default dataset: 2,000 train and 1,500 each for val and test, so that every
rule-compliance metric has at least 300 eligible frames in the validation split."""
DEFAULT_VAL_FRACTION = 0.3
DEFAULT_TEST_FRACTION = 0.3


def render_history(seq: Sequence, t0: int, config: WorldConfig, swap: int | None = None) -> np.ndarray:
    """The 5 camera frames ending at t0, oldest first, 0.4 s apart: (5, 3, H, W) uint8."""
    return np.stack([render_frame(seq, t0 - IMAGE_STRIDE * k, config, swap=swap)
                     for k in range(IMAGE_FRAMES - 1, -1, -1)])


def make_samples_with_visibility(seed: int, index: int, config: WorldConfig,
                                 counterfactual: bool = False) -> tuple[list[dict], dict[str, int]]:
    """Simulate sequence ``index``, cut its samples and render their images (and, with ``counterfactual``, the
    val/test setting: the extra decision frames of ``decision_frames.py`` and ``images_swapped`` for frames
    with a resolved ego-relevant light).

    Returns the samples and the visibility counts ``{"frames": frames with a resolved ego-relevant light
    within VISIBILITY_RANGE_M, "visible": those whose head is in the newest camera frame}``, over the evenly
    spread frames only.
    """
    seq = simulate_sequence(seed, index, config)
    sequence_id = f"{seed}-{index:06d}"
    frames = cut_frames(seq, np.random.default_rng([seed, index, 1]), f"synth-{sequence_id}", config)
    if counterfactual or config.decision_frames.in_train:  # val/test (and the diagnostic's train): the decision
        # frames, from their own noise stream, so the others keep their bytes
        frames += decision_frames(seq, np.random.default_rng([seed, index, 3]), f"synth-{sequence_id}", config,
                                  taken={t0 for t0, _ in frames})
    poses = {}
    if not counterfactual and config.recovery.share > 0.0:  # train: recovery frames replace some frames
        frames, poses = _with_recovery_frames(seq, frames, np.random.default_rng([seed, index, 4]), config)
    counts = {"frames": 0, "visible": 0}
    for t0, sample in frames:
        light = ego_light_index(seq, t0, config)
        resolved = light is not None and int(sample["tl_state"]) != TL_NONE
        near = resolved and seq.intersections[light].s_line - seq.ego_s[t0] <= VISIBILITY_RANGE_M
        if near and not sample["decision_frame"] and t0 not in poses:  # the logged pose's view only
            counts["frames"] += 1
            counts["visible"] += int(lamp_in_view(seq, t0, light, config))
        if config.render_images:
            sample["images"] = (render_history(seq, t0, config) if t0 not in poses
                                else render_poses(seq, t0, poses[t0], config))
            if counterfactual and config.counterfactual_frames and resolved:
                sample["images_swapped"] = render_history(seq, t0, config, swap=light)
    return [sample for _, sample in frames], counts


def _with_recovery_frames(seq: Sequence, frames: list[tuple[int, dict]], rng: np.random.Generator,
                          config: WorldConfig) -> tuple[list[tuple[int, dict]], dict[int, list]]:
    """Replace each frame with probability ``recovery.share`` by its recovery frame (same t0 and id).
    Returns the frames and, per replaced t0, the poses its camera frames are rendered from."""
    states, out, poses = None, [], {}
    for t0, sample in frames:
        if rng.random() >= config.recovery.share:
            out.append((t0, sample))
            continue
        states = states or controller_states(seq)
        p = draw_perturbation(rng, float(sample["v0"]), config.recovery)
        perturbed, poses[t0] = recovery_sample(seq, t0, p, states[t0], rng, sample["sample_id"],
                                               sample["sequence_id"], config)
        out.append((t0, perturbed))
    return out, poses


def render_poses(seq: Sequence, t0: int, poses: list, config: WorldConfig) -> np.ndarray:
    """The 5 camera frames ending at t0 from the given 17 poses of steps t0 - 16 .. t0 (``recovery.Pose``):
    (5, 3, H, W) uint8, oldest first, with the other vehicles where the log has them."""
    images = []
    for k in range(IMAGE_FRAMES - 1, -1, -1):
        step, pose = t0 - IMAGE_STRIDE * k, poses[-1 - IMAGE_STRIDE * k]
        others = [other_s[step] for other_s, valid in zip(seq.others_s, seq.others_valid) if valid[step]]
        images.append(render_view(seq, config, step * DT, pose.s, pose.origin, pose.heading, others))
    return np.stack(images)


def make_samples(seed: int, index: int, config: WorldConfig, counterfactual: bool = False) -> list[dict]:
    """The contract samples of sequence ``index`` (images rendered when ``config.render_images``)."""
    return make_samples_with_visibility(seed, index, config, counterfactual)[0]


def split_assignment(sequences: int, seed: int, val_fraction: float, test_fraction: float) -> dict[str, list[int]]:
    """Sequence indices of each split: a seeded permutation cut by the fractions, each part sorted."""
    if not 0.0 <= val_fraction < 1.0 or not 0.0 <= test_fraction < 1.0 or val_fraction + test_fraction >= 1.0:
        raise ConfigError(f"val_fraction={val_fraction} and test_fraction={test_fraction} must leave a train split")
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
    splits, visibility, made = {}, {}, {"sequences": 0}
    pool = mp.get_context("fork").Pool(workers) if workers > 1 else None
    try:
        for split in SPLITS:
            indices = assignment[split]
            # Counterfactual frames only where the probe reads them: validation and test.
            job = partial(make_samples_with_visibility, seed, config=config, counterfactual=split != "train")
            results = pool.imap(job, indices, chunksize=8) if pool else map(job, indices)
            counts = visibility[split] = {"frames": 0, "visible": 0}

            def frames(results=results, counts=counts):
                for samples, seen in results:
                    bar.update(1)
                    made["sequences"] += 1
                    run_progress.report("data", made["sequences"], sequences, "sequences")
                    counts["frames"] += seen["frames"]
                    counts["visible"] += seen["visible"]
                    yield from samples

            splits[split] = write_split(out, split, frames(), codec=RENDERED)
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
        "perception_window": asdict(config.window()),
        "ego_reference": ego_reference.record("rear_axle"),  # the world simulates the rear axle
        # Frames with a resolved ego-relevant light within 60 m, and those whose signal head is in view.
        "lamp_visibility": visibility,
    }
    write_manifest(out, splits, generator, RENDERED)
    run_progress.finish("data")
    return out
