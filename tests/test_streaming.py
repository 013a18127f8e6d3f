"""A split streamed through a cache smaller than itself: the same batches as one held whole, an exact resume,
and DDP ranks that see disjoint rows whose union is every batch of the epoch."""

from __future__ import annotations

import lightning as L
import numpy as np
import pytest
from ddp_helpers import run_on_ranks
from torch.utils.data import DataLoader

from redlight.data.datamodule import DrivingDataModule, FrameDataset, StepIndexedBatchSampler
from redlight.data.schema import collate
from redlight.data.shards import stored_bytes
from redlight.data.split import SplitData
from redlight.module import RedLightModule

STREAMED_MIB = 0.05
"""50 kB: a few row groups of the tiny dataset's train split (about 1 MB), so reading streams."""


class Killed(RuntimeError):
    pass


class Recorder(L.Callback):
    def __init__(self, kill_at=None):
        self.losses, self.ids, self.kill_at = [], [], kill_at

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        if trainer.global_step == self.kill_at:
            raise Killed
        self.ids.append(list(batch["sample_id"]))

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        self.losses.append(outputs["loss"].item())


def train(path, root, cache_mib, ckpt=None, kill_at=None):
    L.seed_everything(0)
    recorder = Recorder(kill_at)
    trainer = L.Trainer(max_steps=6, limit_train_batches=3, limit_val_batches=0, logger=False, callbacks=[
        recorder, L.pytorch.callbacks.ModelCheckpoint(dirpath=root, save_last=True, every_n_train_steps=1)],
        enable_progress_bar=False, use_distributed_sampler=False, default_root_dir=root, enable_model_summary=False)
    data = DrivingDataModule(str(path), batch_size=4, num_workers=1, cache_mib=cache_mib)
    try:
        trainer.fit(RedLightModule(), datamodule=data, ckpt_path=ckpt)
    except Killed:
        pass
    return recorder


def split_bytes(path, split="train") -> int:
    return stored_bytes(SplitData(path, split).manifest["splits"][split])


@pytest.mark.slow
def test_a_streamed_split_trains_and_resumes_as_one_held_whole(tiny_dataset, tmp_path):
    assert split_bytes(tiny_dataset) > 4 * STREAMED_MIB * 2**20  # the cache holds a fraction of the split
    whole = train(tiny_dataset, tmp_path / "whole", cache_mib=512)
    streamed = train(tiny_dataset, tmp_path / "streamed", cache_mib=STREAMED_MIB)
    assert streamed.ids == whole.ids and streamed.losses == whole.losses and len(whole.losses) == 6
    first = train(tiny_dataset, tmp_path / "b", STREAMED_MIB, kill_at=2)
    resumed = train(tiny_dataset, tmp_path / "c", STREAMED_MIB, ckpt=str(tmp_path / "b" / "last.ckpt"))
    assert first.ids == whole.ids[:2] and resumed.ids == whole.ids[2:]
    assert resumed.losses == pytest.approx(whole.losses[2:], rel=1e-6, abs=1e-7)


def _rank_ids(rank, world, path):
    data = SplitData(path, "train", cache_bytes=int(STREAMED_MIB * 2**20))
    assert split_bytes(path) > 4 * data.cache.capacity
    sampler = StepIndexedBatchSampler(len(data), 4, rank=rank, world_size=world, seed=3)
    loader = DataLoader(FrameDataset(data), batch_sampler=sampler, num_workers=1, collate_fn=collate)
    return [list(batch["sample_id"]) for batch in loader]


@pytest.mark.ddp
def test_streamed_ddp_ranks_are_disjoint_and_cover_each_global_batch(tiny_dataset):
    ranks = run_on_ranks(_rank_ids, str(tiny_dataset))
    data = SplitData(tiny_dataset, "train")
    whole = StepIndexedBatchSampler(len(data), 8, seed=3)
    ids = np.asarray(data.sample_ids)
    assert len(ranks[0]) == len(ranks[1]) == whole.per_epoch
    for slot, (a, b) in enumerate(zip(*ranks)):
        assert not set(a) & set(b)
        assert a + b == list(ids[whole.batch(0, slot)])  # rank r holds the r-th half of the global batch


def test_frames_decoded_after_the_transfer_equal_those_decoded_in_the_workers(tiny_dataset):
    workers = DrivingDataModule(str(tiny_dataset), batch_size=8, num_workers=1, eval_batch_size=8)
    later = DrivingDataModule(str(tiny_dataset), batch_size=8, num_workers=0, eval_batch_size=8, decode_device="cpu")
    for a, b in ((next(iter(workers.train_dataloader())), next(iter(later.train_dataloader()))),
                 (next(iter(workers.val_dataloader())), next(iter(later.val_dataloader())))):
        assert "images_encoded" in b and "images" not in b
        b = later.on_after_batch_transfer(b, 0)
        assert b.keys() == a.keys()
        assert all(np.array_equal(a[k], b[k]) for k in ("images", "ego_history", "has_swapped") if k in a)
        assert "images_swapped" not in a or np.array_equal(a["images_swapped"], b["images_swapped"])


def test_decoding_on_the_gpu_is_refused_for_lossless_frames_naming_the_key(tiny_dataset):
    from redlight.errors import ConfigError

    with pytest.raises(ConfigError, match="decode_device='cuda' decodes JPEG frames, but .* stores raw"):
        DrivingDataModule(str(tiny_dataset), decode_device="cuda").train_dataloader()
    with pytest.raises(ConfigError, match="data.init_args.decode_device='gpu'"):
        DrivingDataModule(str(tiny_dataset), decode_device="gpu")
