"""Which training batches Lightning receives: the sampler's (epoch, batch) addressing under gradient
accumulation that does not divide an epoch, under ``limit_train_batches``, across a resume, and across ranks.

A module that only records sample ids keeps these fast; the expected batches come from the sampler's own
definition (batch j of epoch e = rows [j·B, (j+1)·B) of permutation(seed, e)), not from a run."""

import lightning as L
import pytest
import torch

from redlight.data.datamodule import DrivingDataModule, StepIndexedBatchSampler


class Killed(RuntimeError):
    pass


class Recorder(L.LightningModule):
    def __init__(self, kill_at_step=None):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(1))
        self.seen, self.kill_at_step = [], kill_at_step

    def on_train_batch_start(self, batch, batch_idx):
        if self.trainer.global_step == self.kill_at_step:
            raise Killed  # a crash: the checkpoints written so far stay

    def training_step(self, batch, batch_idx):
        self.seen.append(tuple(batch["sample_id"]))
        return (self.w * batch["v0"].float().mean()).pow(2).sum() + self.w.sum()

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.01)


def expected(dm, epochs, per_epoch):
    data = dm.split("train")
    sampler = StepIndexedBatchSampler(len(data), dm.batch_size, seed=dm.order_seed())
    return [tuple(str(data.sample_ids[i]) for i in sampler.batch(e, j))
            for e in range(epochs) for j in range(per_epoch)]


def fit(dm, root, ckpt=None, **trainer_kw):
    module = Recorder(trainer_kw.pop("kill_at_step", None))
    checkpoint = L.pytorch.callbacks.ModelCheckpoint(dirpath=root, save_last=True, every_n_train_steps=1)
    trainer = L.Trainer(limit_val_batches=0, logger=False, enable_progress_bar=False, enable_model_summary=False,
                        use_distributed_sampler=False, default_root_dir=root, callbacks=[checkpoint], **trainer_kw)
    try:
        trainer.fit(module, datamodule=dm, ckpt_path=ckpt)
    except Killed:
        pass
    return module.seen


def datamodule(tiny_dataset, batch_size):
    return DrivingDataModule(str(tiny_dataset), batch_size=batch_size, camera_less=True)


def test_accumulation_that_does_not_divide_an_epoch_keeps_every_epoch_whole(tiny_dataset, tmp_path):
    dm = datamodule(tiny_dataset, 40)
    per_epoch = len(dm.split("train")) // 40
    assert per_epoch % 3 != 0, "the fixture must leave an incomplete accumulation at each epoch's end"
    seen = fit(dm, tmp_path, max_epochs=3, accumulate_grad_batches=3)
    # On main the position was global_step x 3: epoch 1 started mid-permutation and skipped batches.
    assert seen == expected(dm, 3, per_epoch)


def test_limit_train_batches_starts_each_epoch_on_a_fresh_permutation(tiny_dataset, tmp_path):
    dm = datamodule(tiny_dataset, 8)
    seen = fit(dm, tmp_path, max_epochs=3, limit_train_batches=2)
    assert seen == expected(dm, 3, 2)


@pytest.mark.slow
def test_resume_under_accumulation_continues_with_the_same_batches(tiny_dataset, tmp_path):
    dm = datamodule(tiny_dataset, 40)
    per_epoch = len(dm.split("train")) // 40
    straight = fit(datamodule(tiny_dataset, 40), tmp_path / "a", max_epochs=3, accumulate_grad_batches=3)
    first = fit(datamodule(tiny_dataset, 40), tmp_path / "b", max_epochs=3, accumulate_grad_batches=3,
                kill_at_step=3)
    resumed = fit(datamodule(tiny_dataset, 40), tmp_path / "c", ckpt=str(tmp_path / "b" / "last.ckpt"),
                  max_epochs=3, accumulate_grad_batches=3)
    assert straight == expected(dm, 3, per_epoch)
    assert 0 < len(first) < len(straight) and first + resumed == straight


@pytest.mark.parametrize("world", [2, 3])
def test_ranks_split_each_global_batch_without_overlap(world):
    single = StepIndexedBatchSampler(100, 4 * world, seed=5)
    ranks = [StepIndexedBatchSampler(100, 4, rank=r, world_size=world, seed=5) for r in range(world)]
    assert all(r.per_epoch == single.per_epoch for r in ranks)
    for epoch in (0, 1):
        for slot in range(single.per_epoch):
            parts = [r.batch(epoch, slot) for r in ranks]
            assert sum(parts, []) == single.batch(epoch, slot)  # rank r holds the r-th quarter, in order
            assert len({i for p in parts for i in p}) == 4 * world
    positioned = StepIndexedBatchSampler(100, 4, seed=5, position=lambda: (1, 3))
    assert list(positioned) == [positioned.batch(1, j) for j in range(3, positioned.per_epoch)]
