"""Lightning datamodules over the on-disk format: any dataset directory, or the synthetic world cached by
config hash.

Training batches are a pure function of (seed, epoch, batch within the epoch, rank): ``StepIndexedBatchSampler``
starts each pass where Lightning's fit loop stands (the batches it has taken, restored from a checkpoint on
resume, split into Lightning epochs), so a run resumed from any checkpoint, at an epoch boundary or
mid-epoch, sees exactly the batches an uninterrupted run would (Lightning's own mid-epoch restart does not
fast-forward a plain DataLoader; this sampler makes it unnecessary). Optimizer steps never enter the count:
with gradient accumulation that does not divide an epoch Lightning also steps on its last batch, and
``limit_train_batches`` shortens every epoch. Evaluation shards rows round-robin
without padding, so metrics gathered across ranks see each frame once. The trainer must run with
``use_distributed_sampler: false`` (``experiments/base.yaml`` sets it) so Lightning keeps these samplers.
"""

from __future__ import annotations

import copy
import fcntl
import math
from dataclasses import asdict
from pathlib import Path

import lightning as L
import numpy as np
import torch
from torch.utils.data import ConcatDataset, DataLoader, Dataset, Sampler

from redlight.data.decode import decode_batch_frames
from redlight.data.schema import collate
from redlight.data.split import DEFAULT_CACHE_BYTES, VERIFY_MODES, SplitData
from redlight.data.storage import Location, is_uri
from redlight.data.synthetic.generate import (
    DEFAULT_SEQUENCES,
    DEFAULT_TEST_FRACTION,
    DEFAULT_VAL_FRACTION,
    config_hash,
    generate_dataset,
)
from redlight.data.synthetic.world import WorldConfig
from redlight.errors import ConfigError

SEED_MODULUS = 2**40
"""Data-order seeds are reduced modulo this, so ``seed * 1_000_003 + epoch`` stays within a signed 64-bit seed."""


class FrameDataset(Dataset):
    """Map-style view of a split restricted to ``indices`` (rows of the split). Frames decode here, in the
    DataLoader's workers, unless ``decode`` is False (they then travel encoded, for ``decode_device``)."""

    def __init__(self, data: SplitData, indices: np.ndarray | None = None, drop_images: bool = False,
                 decode: bool = True):
        self.data = data
        self.indices = np.arange(len(data)) if indices is None else np.asarray(indices)
        self.drop_images = drop_images
        self.decode = decode

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> dict:
        if self.drop_images:
            sample = self.data.sample(int(self.indices[i]), frames=False)
        else:
            sample = self.data.sample(int(self.indices[i]), decode=self.decode)
        return sample


class StepIndexedBatchSampler(Sampler[list[int]]):
    """Batches of a seeded, per-epoch permutation, addressed by (epoch, batch within the epoch).

    Epoch e holds n = length // (B·W) batches (the remainder dropped); rank r of W takes rows
    [(j·W + r)·B, (j·W + r + 1)·B) of permutation(seed, e) for batch j. Each ``__iter__`` asks ``position()``
    for the (epoch, batch) to start at and runs to the end of that epoch (Lightning stops earlier under
    ``limit_train_batches``), so iteration after a restore continues exactly where the interrupted run stopped.
    """

    def __init__(self, length: int, batch_size: int, rank: int = 0, world_size: int = 1, seed: int = 0,
                 position=None):
        self.length, self.batch_size, self.rank, self.world = length, batch_size, rank, world_size
        self.seed = seed
        self.position = position or (lambda: (0, 0))
        self.per_epoch = length // (batch_size * world_size)
        if self.per_epoch == 0:
            raise ConfigError(f"{length} training frames cannot fill one batch of {batch_size} x {world_size} ranks")

    def batch(self, epoch: int, slot: int) -> list[int]:
        """Row indices of batch ``slot`` of ``epoch`` on this rank."""
        perm = torch.randperm(self.length, generator=torch.Generator().manual_seed(self.seed * 1_000_003 + epoch))
        start = (slot * self.world + self.rank) * self.batch_size
        return perm[start : start + self.batch_size].tolist()

    def __iter__(self):
        epoch, slot = (int(v) for v in self.position())
        for j in range(slot, self.per_epoch):
            yield self.batch(epoch, j)

    def __len__(self) -> int:
        return self.per_epoch


class EvalShardSampler(Sampler[int]):
    """Rows rank, rank + world, ... in order: every row exactly once across ranks, no padding."""

    def __init__(self, length: int, rank: int = 0, world_size: int = 1):
        self.indices = list(range(rank, length, world_size))

    def __iter__(self):
        return iter(self.indices)

    def __len__(self) -> int:
        return len(self.indices)


def nested_fraction_indices(sequence_index: dict[str, list[int]], fraction: float, seed: int) -> np.ndarray:
    """Rows of a seeded, nested subset of sequences: the first ceil(fraction * n) of one fixed order.

    The order depends only on ``seed`` and the sequence ids, so 0.25 ⊂ 0.5 ⊂ 0.75 ⊂ 1.0.
    """
    if not 0.0 < fraction <= 1.0:
        raise ConfigError(f"train_fraction={fraction}: must lie in (0, 1]")
    ids = sorted(sequence_index)
    order = np.random.default_rng([seed, 0x5EED]).permutation(len(ids))
    keep = sorted(ids[j] for j in order[: math.ceil(fraction * len(ids))])
    return np.asarray(sorted(i for sid in keep for i in sequence_index[sid]), dtype=np.int64)


class DrivingDataModule(L.LightningDataModule):
    """Reads any redlight dataset (synthetic or converted real logs), local or in object storage, streamed.

    Args:
        path: the dataset holding ``manifest.json``: a local folder or a URI (``s3://bucket/prefix``,
            ``gs://...``, ``file://...``; docs/storage.md, "Datasets in object storage").
        batch_size: samples per batch and per device.
        num_workers: DataLoader worker processes.
        train_fraction: keep a nested, seeded subset of training sequences (0.25 ⊂ 0.5 ⊂ 0.75 ⊂ 1.0).
        fraction_seed: seed of that subset's order.
        shuffle_seed: seed of the per-epoch shuffle (combined with the epoch number). None: the run's seed
            (``seed_everything``), so the data order varies with the seed as the initial weights do, and is
            the same for every condition of one seed (common random numbers). Seed 0 keeps the order it
            always had.
        val_split: split used by ``validate`` and during ``fit``.
        test_split: split used by ``test``.
        predict_split: split used by ``predict``.
        camera_less: drop ``images`` even when the dataset has them.
        val_max_frames: use only the first N validation frames during fit (None = all); ``test`` always
            uses the whole split.
        extra_train: dataset directories whose ``train`` splits join the training set (``redlight dagger``'s
            aggregated rounds); their frames are appended after this dataset's, ``train_fraction`` does not
            apply to them.
        image_size: the camera frames' [H, W] this config expects (None: whatever the dataset holds). A dataset
            whose frames have another size is refused, naming both (``convert-123d --image-size`` sets it).
        eval_batch_size: samples per batch and per device for ``validate``, ``test`` and ``predict`` (None: the
            training ``batch_size``). Every metric is a per-frame column, so it changes numbers only by the
            float rounding of batched kernels (measured: within 1e-7 relative); on the tiny CPU model 256
            instead of 32 saves 0-10% of a rollout (docs/benchmarks.md; the sweeps use 256).
        cache_mib: each loading process's cache of read row groups (MiB): a split that fits is read once, a
            larger one streams through it (memory stays bounded whatever the split's size).
        verify: what opening a split checks: ``size`` (every file the manifest lists, with its size; Parquet
            page checksums on every read), ``full`` (also each file's SHA-256, reading the split once) or ``none``.
        decode_device: None: frames decode in the DataLoader's workers (pillow). ``cuda`` (or ``cuda:N``):
            they travel encoded and decode on the device after the batch moves there (torchvision's nvJPEG;
            JPEG datasets only, torchvision needed); ``cpu``: the same path decoding with pillow (any codec).
    """

    def __init__(
        self,
        path: str = "data/synthetic",
        batch_size: int = 32,
        num_workers: int = 0,
        train_fraction: float = 1.0,
        fraction_seed: int = 0,
        shuffle_seed: int | None = None,
        val_split: str = "val",
        test_split: str = "test",
        predict_split: str = "test",
        camera_less: bool = False,
        val_max_frames: int | None = None,
        extra_train: list[str] | None = None,
        image_size: list[int] | None = None,
        eval_batch_size: int | None = None,
        cache_mib: float = DEFAULT_CACHE_BYTES // 2**20,
        verify: str = "size",
        decode_device: str | None = None,
    ):
        super().__init__()
        if verify not in VERIFY_MODES:
            raise ConfigError(f"data.init_args.verify={verify!r}: expected one of {', '.join(VERIFY_MODES)}")
        if not cache_mib > 0:
            raise ConfigError(f"data.init_args.cache_mib={cache_mib}: expected a positive number of MiB")
        if decode_device is not None and not (decode_device == "cpu" or decode_device.startswith("cuda")):
            raise ConfigError(f"data.init_args.decode_device={decode_device!r}: expected null, 'cpu' or 'cuda[:N]'")
        self.cache_mib, self.verify, self.decode_device = float(cache_mib), verify, decode_device
        if eval_batch_size is not None and eval_batch_size < 1:
            raise ConfigError(f"data.init_args.eval_batch_size={eval_batch_size}: expected a positive integer")
        self.eval_batch_size = eval_batch_size
        if image_size is not None and (len(image_size) != 2 or min(image_size) < 1):
            raise ConfigError(f"data.init_args.image_size={image_size}: expected [H, W], two positive integers")
        self.image_size = None if image_size is None else [int(v) for v in image_size]
        self.extra_train = list(extra_train or [])
        self.path = path
        self.batch_size = batch_size
        self.num_workers = num_workers
        self.train_fraction = train_fraction
        self.fraction_seed = fraction_seed
        self.shuffle_seed = shuffle_seed
        self.val_split, self.test_split, self.predict_split = val_split, test_split, predict_split
        self.camera_less = camera_less
        self.val_max_frames = val_max_frames
        self._splits: dict[str, SplitData] = {}

    def dataset_path(self) -> Path | Location:
        """The dataset: a local ``Path``, or a ``Location`` for a URI (both take ``/`` and ``str``)."""
        return Location.of(self.path) if is_uri(self.path) else Path(self.path)

    def open_split(self, path, name: str) -> SplitData:
        """A split of ``path`` read with this datamodule's cache and checks."""
        return SplitData(path, name, verify=self.verify, cache_bytes=int(self.cache_mib * 2**20))

    def target_rules(self):
        """The target rules recorded in the dataset's manifest (``TargetConfig``), or None if not recorded."""
        from redlight.data.shards import read_manifest
        from redlight.data.targets import recorded_target_rules

        return recorded_target_rules(read_manifest(self.dataset_path()))

    def split(self, name: str) -> SplitData:
        if name not in self._splits:
            data = self.open_split(self.dataset_path(), name)
            if self.image_size is not None and data.has_images and not self.camera_less:
                size = [int(v) for v in data.image_shape[-2:]]
                if size != self.image_size:
                    raise ConfigError(f"data.init_args.image_size={self.image_size} but {self.dataset_path()} "
                                      f"({name} split) holds {size[0]}x{size[1]} frames; convert the logs again "
                                      f"with --image-size {self.image_size[0]} {self.image_size[1]}, or set "
                                      f"data.init_args.image_size: {size}")
            self._splits[name] = data
        return self._splits[name]

    def _world(self) -> tuple[int, int]:
        trainer = getattr(self, "trainer", None)
        if trainer is None:
            return 0, 1
        return trainer.global_rank, trainer.world_size

    def _loader(self, dataset: Dataset, sampler: Sampler | None = None, batch_sampler: Sampler | None = None):
        eval_batch = self.eval_batch_size or self.batch_size
        batching = {"batch_sampler": batch_sampler} if batch_sampler is not None else {
            "batch_size": eval_batch, "sampler": sampler}
        # An own generator: creating an iterator must not draw from the global RNG that dropout uses, or a
        # resumed run (which creates iterators at other points) would draw different dropout masks.
        return DataLoader(dataset, num_workers=self.num_workers, collate_fn=collate,
                          persistent_workers=self.num_workers > 0,
                          generator=torch.Generator().manual_seed(self.order_seed()), **batching)

    def order_seed(self) -> int:
        """The data order's seed: ``shuffle_seed``, else the run's (``torch.initial_seed()``, which
        ``seed_everything`` sets; the model's build restores it, ``model/init.py``)."""
        from redlight.model.init import run_seed

        # torch.initial_seed() of an unseeded process is any 64-bit number; the samplers' seed arithmetic and
        # torch.Generator take at most 2^63 - 1. Every seed_everything seed (< 2^32) passes through unchanged.
        return run_seed(self.shuffle_seed) % SEED_MODULUS

    def _train_position(self, per_epoch: int) -> tuple[int, int]:
        """(epoch, batch within it) of the next training batch, from Lightning's own loop state.

        The fit loop's ``batch_progress.total.ready`` counts the training batches it has taken (restored on
        resume); each Lightning epoch takes ``per_epoch`` batches, or fewer under ``limit_train_batches``.
        """
        trainer = getattr(self, "trainer", None)
        if trainer is None:
            return 0, 0
        taken = int(trainer.fit_loop.epoch_loop.batch_progress.total.ready)
        limit = trainer.limit_train_batches
        if isinstance(limit, int):
            per_lightning_epoch = min(per_epoch, limit)
        else:  # a fraction, as Lightning parses it
            per_lightning_epoch = per_epoch if float(limit) >= 1.0 else int(per_epoch * float(limit))
        return divmod(taken, max(1, per_lightning_epoch))

    def train_dataset(self) -> Dataset:
        data = self.split("train")
        indices = None
        if self.train_fraction < 1.0:
            indices = nested_fraction_indices(data.sequence_index(), self.train_fraction, self.fraction_seed)
        own = self._frames(data, indices)
        if not self.extra_train:
            return own
        return ConcatDataset([own] + [self._frames(self.open_split(p, "train")) for p in self.extra_train])

    def _frames(self, data: SplitData, indices: np.ndarray | None = None) -> FrameDataset:
        cuda = (self.decode_device or "").startswith("cuda")
        if cuda and data.has_images and data.codec.name != "jpeg" and not self.camera_less:
            raise ConfigError(f"data.init_args.decode_device={self.decode_device!r} decodes JPEG frames, but "
                              f"{data.root} stores {data.codec.name}: leave decode_device null")
        return FrameDataset(data, indices, drop_images=self.camera_less, decode=self.decode_device is None)

    def on_after_batch_transfer(self, batch, dataloader_idx: int):
        """Frames that travelled encoded (``decode_device``) decode here, on the batch's device."""
        if self.decode_device is not None:
            data = self._camera_split()
            batch = decode_batch_frames(batch, self.decode_device, data.image_shape, data.codec)
        return batch

    def _camera_split(self) -> SplitData:
        for data in self._splits.values():
            if data.image_shape is not None:
                return data
        raise ConfigError(f"{self.dataset_path()}: no split with camera frames is open")

    def train_dataloader(self) -> DataLoader:
        dataset = self.train_dataset()
        rank, world = self._world()
        sampler = StepIndexedBatchSampler(len(dataset), self.batch_size, rank, world, self.order_seed())
        sampler.position = lambda: self._train_position(sampler.per_epoch)
        return self._loader(dataset, batch_sampler=sampler)

    def _eval_loader(self, split: str, max_frames: int | None = None) -> DataLoader:
        data = self.split(split)
        indices = np.arange(len(data) if max_frames is None else min(max_frames, len(data)))
        dataset = self._frames(data, indices)
        rank, world = self._world()
        return self._loader(dataset, sampler=EvalShardSampler(len(dataset), rank, world))

    def val_dataloader(self) -> DataLoader:
        return self._eval_loader(self.val_split, self.val_max_frames)

    def test_dataloader(self) -> DataLoader:
        return self._eval_loader(self.test_split)

    def predict_dataloader(self) -> DataLoader:
        return self._eval_loader(self.predict_split)


class SyntheticDataModule(DrivingDataModule):
    """The synthetic world, generated into ``cache_dir/<config hash>`` only if missing, then read as usual.

    Args:
        cache_dir: parent directory of the cached datasets.
        sequences: total sequences over the three splits.
        seed: world seed.
        world: the world's knobs.
        val_fraction: share of sequences in the val split.
        test_fraction: share of sequences in the test split.
        generate_workers: processes used to generate.
        batch_size: see DrivingDataModule (and the other loader arguments).
    """

    def __init__(
        self,
        cache_dir: str = "data/synthetic",
        sequences: int = DEFAULT_SEQUENCES,
        seed: int = 0,
        world: WorldConfig = WorldConfig(),  # noqa: B008 (never mutated; copied below)
        val_fraction: float = DEFAULT_VAL_FRACTION,
        test_fraction: float = DEFAULT_TEST_FRACTION,
        generate_workers: int = 2,
        batch_size: int = 32,
        num_workers: int = 0,
        train_fraction: float = 1.0,
        fraction_seed: int = 0,
        shuffle_seed: int | None = None,
        camera_less: bool = False,
        val_max_frames: int | None = None,
        extra_train: list[str] | None = None,
        eval_batch_size: int | None = None,
        cache_mib: float = DEFAULT_CACHE_BYTES // 2**20,
        verify: str = "size",
    ):
        super().__init__(
            path=cache_dir, batch_size=batch_size, num_workers=num_workers, train_fraction=train_fraction,
            fraction_seed=fraction_seed, shuffle_seed=shuffle_seed, camera_less=camera_less,
            val_max_frames=val_max_frames, extra_train=extra_train, eval_batch_size=eval_batch_size,
            cache_mib=cache_mib, verify=verify,
        )
        self.cache_dir, self.sequences, self.seed, self.world = cache_dir, sequences, seed, copy.deepcopy(world)
        self.val_fraction, self.test_fraction = val_fraction, test_fraction
        self.generate_workers = generate_workers

    def dataset_path(self) -> Path:
        key = config_hash(self.sequences, self.seed, self.world, self.val_fraction, self.test_fraction)
        return Path(self.cache_dir) / key

    def prepare_data(self) -> None:
        """Generate the cached dataset if missing. A file lock serialises concurrent runs (``--parallel``
        sweeps): the first generates, the others wait and then find the manifest."""
        path = self.dataset_path()
        if (path / "manifest.json").is_file():
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path.parent / f".{path.name}.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            try:
                if not (path / "manifest.json").is_file():
                    generate_dataset(path, self.sequences, self.seed, self.world, self.val_fraction,
                                     self.test_fraction, workers=self.generate_workers)
            finally:
                fcntl.flock(lock, fcntl.LOCK_UN)

    def setup(self, stage: str) -> None:
        self.prepare_data()  # a no-op when cached; covers direct use without a Trainer

    def describe(self) -> dict:
        return {"path": str(self.dataset_path()), "world": asdict(self.world)}



