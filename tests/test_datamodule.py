import numpy as np
import pytest
import torch

from redlight.data.datamodule import DrivingDataModule, EvalShardSampler, SyntheticDataModule, nested_fraction_indices
from redlight.data.shards import read_manifest
from redlight.data.split import SplitData
from redlight.data.synthetic.generate import split_assignment
from redlight.data.synthetic.world import WorldConfig


def test_splits_are_disjoint_by_sequence(tiny_dataset):
    manifest = read_manifest(tiny_dataset)
    ids = {s: set(manifest["splits"][s]["sequence_ids"]) for s in ("train", "val", "test")}
    assert not ids["train"] & ids["val"] and not ids["train"] & ids["test"] and not ids["val"] & ids["test"]
    for split in ids:
        assert set(SplitData(tiny_dataset, split).sequence_ids) == ids[split]
    parts = split_assignment(100, 3, 0.2, 0.3)
    assert sorted(parts["train"] + parts["val"] + parts["test"]) == list(range(100))
    assert (len(parts["val"]), len(parts["test"])) == (20, 30)


def test_train_fractions_are_nested(tiny_dataset):
    index = SplitData(tiny_dataset, "train").sequence_index()
    subsets = [set(nested_fraction_indices(index, f, seed=0).tolist()) for f in (0.25, 0.5, 0.75, 1.0)]
    assert subsets[0] < subsets[1] < subsets[2] < subsets[3]
    assert len(subsets[3]) == sum(len(v) for v in index.values())
    # Whole sequences only.
    data = SplitData(tiny_dataset, "train")
    chosen = {data.sequence_ids[i] for i in subsets[0]}
    assert subsets[0] == {i for sid in chosen for i in index[sid]}
    with pytest.raises(ValueError, match="train_fraction"):
        nested_fraction_indices(index, 0.0, seed=0)


def test_eval_sharding_covers_every_row_once():
    parts = [list(EvalShardSampler(11, r, 3)) for r in range(3)]
    assert sorted(sum(parts, [])) == list(range(11))


def test_loaders_deliver_contract_batches_deterministically(tiny_dataset):
    dm = DrivingDataModule(str(tiny_dataset), batch_size=8)
    a = next(iter(dm.train_dataloader()))
    b = next(iter(DrivingDataModule(str(tiny_dataset), batch_size=8).train_dataloader()))
    assert a["sample_id"] == b["sample_id"] and torch.equal(a["images"], b["images"])
    assert a["images"].dtype == torch.uint8 and a["future_delta"].shape == (8, 50, 2)
    val_ids = [sid for batch in dm.val_dataloader() for sid in batch["sample_id"]]
    assert val_ids == list(SplitData(tiny_dataset, "val").sample_ids)
    assert "images" not in next(iter(DrivingDataModule(str(tiny_dataset), camera_less=True).val_dataloader()))


def test_synthetic_datamodule_generates_once_into_a_config_keyed_cache(tmp_path):
    dm = SyntheticDataModule(cache_dir=str(tmp_path), sequences=6, seed=2, val_fraction=0.34,
                             test_fraction=0.34, world=WorldConfig(render_images=False), generate_workers=1)
    dm.prepare_data()
    path = dm.dataset_path()
    stamp = (path / "manifest.json").stat().st_mtime_ns
    dm.prepare_data()
    assert (path / "manifest.json").stat().st_mtime_ns == stamp
    other = SyntheticDataModule(cache_dir=str(tmp_path), sequences=6, seed=3, val_fraction=0.34,
                                test_fraction=0.34, world=WorldConfig(render_images=False))
    assert other.dataset_path() != path
    assert len(np.unique(SplitData(path, "train").sequence_ids)) == 2


def test_a_process_that_was_never_seeded_still_loads_batches(tiny_dataset):
    # torch.initial_seed() of an unseeded process can be any 64-bit number (before: an overflow in the sampler).
    from redlight.data.datamodule import DrivingDataModule

    torch.manual_seed(2**64 - 5)
    loader = DrivingDataModule(str(tiny_dataset), batch_size=4).train_dataloader()
    assert len(next(iter(loader))["sample_id"]) == 4
    torch.manual_seed(7)
    seeded = DrivingDataModule(str(tiny_dataset), batch_size=4)
    assert seeded.order_seed() == 7  # a seed_everything seed is used as it is


def test_eval_batch_size_batches_evaluation_only_and_changes_no_metric(tiny_dataset):
    """Validation in batches of 48 instead of the training batch of 8 gives the same metrics (each is a per-frame
    column and a row does not depend on its neighbours; the CPU's batched kernels may round a row differently,
    at float32's last digit, which the jerk's third difference amplifies to 1e-7 relative), and training
    batches keep 8."""
    import torch

    from redlight.errors import ConfigError
    from redlight.metrics.collection import stage_collections
    from redlight.module import RedLightModule

    torch.manual_seed(0)
    module = RedLightModule().eval()
    results = []
    for eval_batch in (None, 48):
        dm = DrivingDataModule(str(tiny_dataset), batch_size=8, eval_batch_size=eval_batch)
        loader = dm.val_dataloader()
        sizes = [len(b["sample_id"]) for b in loader]
        assert max(sizes) == (eval_batch or 8)
        assert len(next(iter(dm.train_dataloader()))["sample_id"]) == 8
        metrics = stage_collections(stages=("val",))["val"]
        with torch.no_grad():
            for batch in loader:
                module._eval_step(batch, metrics)
        results.append({k: float(v) for k, v in metrics.compute().items()})
    import math

    assert results[0].keys() == results[1].keys()
    for key, value in results[0].items():
        other = results[1][key]
        assert math.isclose(value, other, rel_tol=1e-5, abs_tol=1e-6) or (math.isnan(value) and math.isnan(other)), key
    with pytest.raises(ConfigError, match="eval_batch_size"):
        DrivingDataModule(str(tiny_dataset), eval_batch_size=0)
