import json

import numpy as np
import pytest

from redlight.data import shards
from redlight.data.shards import DatasetError, SplitData, read_manifest, write_manifest, write_split
from redlight.data.synthetic.generate import generate_dataset, make_samples
from redlight.data.synthetic.world import WorldConfig


def small_samples(n_seq=3, images=True):
    cfg = WorldConfig(image_height=32, image_width=64, render_images=images)
    return [s for i in range(n_seq) for s in make_samples(0, i, cfg)]


def write(root, samples, shard_size=8):
    entry = write_split(root, "train", samples, shard_size=shard_size)
    write_manifest(root, {"train": entry}, generator=None)
    return entry


@pytest.mark.parametrize("images", [True, False])
def test_write_read_round_trip(tmp_path, images):
    samples = small_samples(images=images)
    entry = write(tmp_path, samples)
    assert entry["frames"] == len(samples) and len(entry["shards"]) == 3
    data = SplitData(tmp_path, "train")
    assert len(data) == len(samples) and data.has_images is images
    for i, s in enumerate(samples):
        got = data.sample(i)
        assert set(got) == set(s)
        for k, v in s.items():
            assert np.array_equal(got[k], v) if isinstance(v, np.ndarray) else got[k] == v
            if isinstance(v, np.ndarray):
                assert got[k].dtype == v.dtype


def test_shards_are_plain_parquet_readable_without_redlight(tmp_path):
    import pyarrow.parquet as pq

    write(tmp_path, small_samples(1))
    table = pq.read_table(tmp_path / "train" / "shard-00000.parquet")
    assert {"sample_id", "future_delta", "images", "tl_state"} <= set(table.column_names)
    assert len(table.column("future_delta")[0]) == 100  # (50, 2) flattened


def test_corrupt_shard_is_named(tmp_path):
    write(tmp_path, small_samples(1))
    shard = tmp_path / "train" / "shard-00000.parquet"
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match="shard-00000.parquet.*corrupt"):
        SplitData(tmp_path, "train")


def test_truncated_shard_is_named_even_without_checksums(tmp_path):
    write(tmp_path, small_samples(1))
    shard = tmp_path / "train" / "shard-00000.parquet"
    shard.write_bytes(shard.read_bytes()[:-100])
    with pytest.raises(DatasetError, match="shard-00000.parquet"):
        SplitData(tmp_path, "train")
    with pytest.raises(DatasetError, match="shard-00000.parquet.*unreadable"):
        SplitData(tmp_path, "train", verify=False)


def test_schema_version_mismatch(tmp_path):
    write(tmp_path, small_samples(1))
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    manifest["schema_version"] = 999
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match="schema version 999"):
        read_manifest(tmp_path)


def test_missing_directory_and_missing_split(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        SplitData(tmp_path / "nope", "train")
    write(tmp_path, small_samples(1))
    with pytest.raises(DatasetError, match="no split 'val'"):
        SplitData(tmp_path, "val")


def test_an_interrupted_generation_leaves_nothing_a_reader_accepts_and_a_rerun_completes(tmp_path, monkeypatch):
    calls = {"n": 0}
    real = shards.write_shard

    def dying(path, samples):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt("simulated interruption")
        return real(path, samples)

    monkeypatch.setattr(shards, "write_shard", dying)
    with pytest.raises(KeyboardInterrupt):
        generate_dataset(tmp_path / "d", sequences=6, seed=1, workers=1, progress=False,
                         val_fraction=0.34, test_fraction=0.34)
    with pytest.raises(DatasetError, match="no manifest"):
        SplitData(tmp_path / "d", "train")
    monkeypatch.setattr(shards, "write_shard", real)
    generate_dataset(tmp_path / "d", sequences=6, seed=1, workers=1, progress=False,
                     val_fraction=0.34, test_fraction=0.34)
    clean = generate_dataset(tmp_path / "clean", sequences=6, seed=1, workers=1, progress=False,
                             val_fraction=0.34, test_fraction=0.34)
    for split in ("train", "val", "test"):
        assert len(SplitData(tmp_path / "d", split)) == len(SplitData(clean, split))
    assert not list((tmp_path / "d").rglob(".*tmp*"))


def test_writer_rejects_invalid_samples_naming_them(tmp_path):
    samples = small_samples(1)
    samples[2]["tl_state"] = np.int64(7)
    with pytest.raises(ValueError, match=samples[2]["sample_id"]):
        write(tmp_path, samples)


def test_a_field_some_shards_lack_and_without_a_default_is_absent_for_the_split(tmp_path):
    samples = small_samples(images=False)
    for s in samples[:8]:  # the first shard written before tl_amber existed
        s.pop("tl_amber")
        s.pop("recovery_frame")
    write(tmp_path, samples)
    data = SplitData(tmp_path, "train")
    # Unknown on some frames is unknown for the split (never read as False); a field with a default gets it.
    assert "tl_amber" not in data.columns and "tl_amber" not in data.sample(9)
    assert data.columns["recovery_frame"].dtype == np.bool_ and not data.columns["recovery_frame"].any()
