"""Closed-loop scenarios: world sequences of a dataset's split, rebuilt from its manifest (the generator's
config, seed and split assignment), so a scenario is exactly the sequence its open-loop frames were cut from.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

from redlight.data.shards import SPLITS, read_manifest
from redlight.data.synthetic.generate import split_assignment
from redlight.data.synthetic.world import (
    WORLD_VERSION,
    DecisionFrameConfig,
    RecoveryConfig,
    Sequence,
    WorldConfig,
    simulate_sequence,
)
from redlight.data.targets import TargetConfig
from redlight.errors import ConfigError, ConfigKeyError


@dataclass(frozen=True)
class Scenario:
    """One closed-loop scenario: world sequence ``index`` of the world seeded ``seed``.

    Attributes:
        scenario_id: the sequence id its open-loop samples carry (``synth-<seed>-<index>``).
        seq: the simulated sequence (road, lights, the expert's log, the other vehicles' specs).
        world: the world's config (camera, perception, target rules).
    """

    scenario_id: str
    seed: int
    index: int
    seq: Sequence
    world: WorldConfig


def world_config_from_manifest(config: dict) -> WorldConfig:
    """The ``WorldConfig`` a manifest records (JSON lists back to tuples, the target rules to their class)."""
    fields = {f.name for f in dataclasses.fields(WorldConfig)}
    unknown = set(config) - fields
    if unknown:
        raise ConfigKeyError(f"the manifest's generator config has keys {sorted(unknown)} that WorldConfig lacks")
    nested = {"targets": TargetConfig, "decision_frames": DecisionFrameConfig, "recovery": RecoveryConfig}
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in config.items() if k not in nested}
    return WorldConfig(**values, **{k: cls(**config[k]) for k, cls in nested.items() if k in config})


def sequence_id(seed: int, index: int) -> str:
    return f"synth-{seed}-{index:06d}"


def load_scenarios(dataset: str | Path, split: str = "test", count: int | None = None,
                   ids: list[str] | None = None) -> list[Scenario]:
    """The first ``count`` sequences (by index) of ``split``, or exactly the sequences ``ids``.

    Raises:
        ConfigKeyError: an unknown split, or an id that is not a sequence of that split (both named).
        ConfigError: a dataset that is not the synthetic world, or one made by another world version.
    """
    root = Path(dataset)
    manifest = read_manifest(root)
    generator = manifest.get("generator") or {}
    source = root / "manifest.json"
    if generator.get("name") != "redlight.synthetic":
        raise ConfigError(f"{source}: closed loop needs a synthetic-world dataset (generator "
                          f"'redlight.synthetic'), this one was made by {generator.get('name')!r}")
    if generator.get("world_version") != WORLD_VERSION:
        raise ConfigError(f"{source}: made by world version {generator.get('world_version')}, this code simulates "
                          f"version {WORLD_VERSION}; the scenarios would not be the logged sequences")
    if split not in SPLITS:
        raise ConfigKeyError(f"unknown split {split!r}; expected one of {list(SPLITS)}")
    seed = int(generator["seed"])
    world = world_config_from_manifest(generator["config"])
    indices = split_assignment(int(generator["sequences"]), seed, float(generator["val_fraction"]),
                               float(generator["test_fraction"]))[split]
    if ids is not None:
        by_id = {sequence_id(seed, i): i for i in indices}
        missing = [i for i in ids if i not in by_id]
        if missing:
            raise ConfigKeyError(f"scenario ids {missing} are not sequences of the {split!r} split of {source}")
        chosen = [by_id[i] for i in ids]
    else:
        if count is not None and count < 1:
            raise ConfigError(f"--scenarios must be at least 1, got {count}")
        chosen = indices[:count] if count is not None else indices
    return [Scenario(sequence_id(seed, i), seed, i, simulate_sequence(seed, i, world), world) for i in chosen]
