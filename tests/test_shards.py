import hashlib
import json
import zlib

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from redlight.data import shards
from redlight.data.codecs import FrameCodec
from redlight.data.shards import DatasetError, read_manifest, verify_dataset, write_manifest, write_split
from redlight.data.split import ByteLRU, SplitData
from redlight.data.synthetic.generate import generate_dataset, make_samples
from redlight.data.synthetic.world import WorldConfig
from redlight.data.upgrade import upgrade_dataset


def small_samples(n_seq=3, images=True, counterfactual=False):
    cfg = WorldConfig(image_height=32, image_width=64, render_images=images)
    return [s for i in range(n_seq) for s in make_samples(0, i, cfg, counterfactual=counterfactual)]


def write(root, samples, shard_size=8, codec=None):
    entry = write_split(root, "train", samples, shard_size=shard_size, codec=codec)
    write_manifest(root, {"train": entry}, generator=None, codec=codec)
    return entry


def assert_same_samples(got, want):
    assert set(got) == set(want)
    for k, v in want.items():
        if isinstance(v, np.ndarray):
            assert np.array_equal(got[k], v) and got[k].dtype == v.dtype, k
        else:
            assert got[k] == v


@pytest.mark.parametrize("images", [True, False])
def test_write_read_round_trip(tmp_path, images):
    samples = small_samples(images=images, counterfactual=True)
    entry = write(tmp_path, samples)
    assert entry["frames"] == len(samples) and len(entry["shards"]) == -(-len(samples) // 8)
    data = SplitData(tmp_path, "train")
    assert len(data) == len(samples) and data.has_images is images
    assert data.swapped_frames == sum("images_swapped" in s for s in samples) > (0 if images else -1)
    for i, s in enumerate(samples):
        assert_same_samples(data.sample(i), s)


def test_each_distinct_frame_is_stored_once_per_shard(tmp_path):
    samples = small_samples(2, counterfactual=True)
    entry = write(tmp_path, samples, shard_size=10**6)  # one shard: dedup over the whole split
    distinct = {(s["sequence_id"], f.tobytes()) for s in samples for name in ("images", "images_swapped")
                if name in s for f in s[name]}
    referenced = sum(5 * (("images_swapped" in s) + 1) for s in samples)
    assert entry["camera_frames"] == len(distinct) < referenced
    assert entry["shards"][0]["frames"]["rows"] == len(distinct)


@pytest.mark.parametrize("codec", ["raw", "png"])
def test_a_sample_joins_to_its_frames_with_plain_pyarrow(tmp_path, codec):
    """The docs' recipe: no redlight reader, only pyarrow and an image decoder (numpy for raw frames)."""
    import io

    from PIL import Image

    samples = small_samples(1)
    write(tmp_path, samples, shard_size=10**6, codec=FrameCodec(codec))
    shape = json.loads((tmp_path / "manifest.json").read_text())["splits"]["train"]["image_shape"]
    decode = ((lambda b: np.frombuffer(b, np.uint8).reshape(shape[1:])) if codec == "raw" else
              (lambda b: np.asarray(Image.open(io.BytesIO(b))).transpose(2, 0, 1)))
    table = pq.read_table(tmp_path / "train" / "shard-00000.parquet")
    assert {"sample_id", "future_delta", "image_frames", "tl_state"} <= set(table.column_names)
    assert len(table.column("future_delta")[0]) == 100  # (50, 2) flattened
    frames = pq.read_table(tmp_path / "train" / "frames-00000.parquet")
    columns = (frames.column(c).to_pylist() for c in ("sequence_id", "frame", "image"))
    keyed = {(s, f): img for s, f, img in zip(*columns)}
    row = table.slice(3, 1).to_pylist()[0]
    pixels = np.stack([decode(keyed[(row["sequence_id"], k)]) for k in row["image_frames"]])
    assert np.array_equal(pixels, samples[3]["images"])


def test_jpeg_frames_are_close_to_the_originals_and_smaller(tmp_path):
    samples = small_samples(1)
    write(tmp_path / "png", samples)
    write(tmp_path / "jpeg", samples, codec=FrameCodec("jpeg", 95))
    manifest = read_manifest(tmp_path / "jpeg")
    assert manifest["format"]["frames"] == {"codec": "jpeg", "quality": 95, "subsampling": "4:2:0"}
    got = SplitData(tmp_path / "jpeg", "train").sample(0)["images"].astype(float)
    err = np.abs(got - samples[0]["images"]).mean()
    assert 0 < err < 4.0  # lossy, but a few grey levels at most on average


def _rewrite(path, table, root, split="train"):
    """Replace a shard file by ``table`` and re-list its size and SHA-256, so file-level checks pass and only
    what is inside it is wrong."""
    pq.write_table(table, path, write_page_checksum=True, row_group_size=shards.FRAME_ROW_GROUP)
    manifest = json.loads((root / "manifest.json").read_text())
    for shard in manifest["splits"][split]["shards"]:
        for record in (shard, shard["frames"]):
            if record and record["file"] == path.name:
                record["bytes"] = path.stat().st_size
                record["sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
    (root / "manifest.json").write_text(json.dumps(manifest))


@pytest.mark.parametrize("damage", ["truncated", "garbage"])
def test_a_truncated_or_corrupt_frame_names_the_sample(tmp_path, damage):
    samples = small_samples(1)
    write(tmp_path, samples, shard_size=10**6, codec=FrameCodec("jpeg"))
    path = tmp_path / "train" / "frames-00000.parquet"
    table = pq.read_table(path)
    images = table.column("image").to_pylist()
    images[0] = images[0][: len(images[0]) // 2] if damage == "truncated" else b"\xff\xd8" + b"\x00" * 50
    _rewrite(path, table.set_column(2, "image", pa.array(images, pa.binary())), tmp_path)
    data = SplitData(tmp_path, "train", verify="full")
    with pytest.raises(DatasetError, match=rf"sample {samples[0]['sample_id']!r}, images\[0\]: corrupt or truncated"):
        data.sample(0)


def test_a_sample_that_references_a_missing_frame_is_named(tmp_path):
    samples = small_samples(1)
    write(tmp_path, samples, shard_size=10**6)
    path = tmp_path / "train" / "shard-00000.parquet"
    table = pq.read_table(path)
    frames = read_manifest(tmp_path)["splits"]["train"]["shards"][0]["frames"]["rows"]
    rows = table.column("image_rows").to_pylist()
    rows[2] = [frames + 3] * 5
    column = pa.FixedSizeListArray.from_arrays(pa.array([v for r in rows for v in r], pa.int32()), 5)
    _rewrite(path, table.set_column(table.column_names.index("image_rows"), "image_rows", column), tmp_path)
    data = SplitData(tmp_path, "train")
    assert np.array_equal(data.sample(1)["images"], samples[1]["images"])
    missing = rf"sample {samples[2]['sample_id']!r} references frame .* not in its frames"
    with pytest.raises(DatasetError, match=missing):
        data.sample(2)


def test_corrupt_shard_is_named(tmp_path):
    write(tmp_path, small_samples(1), shard_size=10**6)
    shard = tmp_path / "train" / "shard-00000.parquet"
    data = bytearray(shard.read_bytes())
    data[len(data) // 3] ^= 0xFF
    shard.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match="shard-00000.parquet.*SHA-256 differs"):
        SplitData(tmp_path, "train", verify="full")
    with pytest.raises(DatasetError, match="shard-00000.parquet.*SHA-256 differs"):
        verify_dataset(tmp_path)
    # Same size, so the default check passes at open; the page checksums catch it on reading.
    data = SplitData(tmp_path, "train")
    with pytest.raises(DatasetError, match="shard-00000.parquet"):
        [data.sample(i) for i in range(len(data))]


def test_truncated_shard_is_named_even_without_checksums(tmp_path):
    write(tmp_path, small_samples(1))
    shard = tmp_path / "train" / "frames-00000.parquet"
    shard.write_bytes(shard.read_bytes()[:-100])
    with pytest.raises(DatasetError, match="frames-00000.parquet: shard is corrupt or truncated"):
        SplitData(tmp_path, "train")
    with pytest.raises(DatasetError, match="frames-00000.parquet.*unreadable"):
        SplitData(tmp_path, "train", verify="none").sample(0)


def test_a_listed_file_that_is_missing_is_named(tmp_path):
    write(tmp_path, small_samples(1))
    (tmp_path / "train" / "frames-00000.parquet").unlink()
    with pytest.raises(DatasetError, match="frames-00000.parquet: file listed in the manifest is missing"):
        SplitData(tmp_path, "train")


def test_schema_version_mismatch(tmp_path):
    write(tmp_path, small_samples(1))
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    manifest["schema_version"] = 999
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match="schema version 999"):
        read_manifest(tmp_path)


def write_v2(root, samples):
    """A format-v2 dataset as the previous writer made it: one row per sample, five raw frames under zlib."""
    columns = {"sample_id": [s["sample_id"] for s in samples], "sequence_id": [s["sequence_id"] for s in samples]}
    table = pa.table({**columns, **shards._numeric_columns(samples),
                      "images": pa.array([zlib.compress(s["images"].tobytes(), 6) for s in samples], pa.binary())})
    shape = json.dumps(list(samples[0]["images"].shape))
    table = table.replace_schema_metadata({b"schema_version": b"2", b"images_shape": shape.encode(),
                                           b"images_encoding": b"zlib"})
    (root / "train").mkdir(parents=True)
    pq.write_table(table, root / "train" / "shard-00000.parquet")
    path = root / "train" / "shard-00000.parquet"
    entry = {"file": path.name, "rows": len(samples), "bytes": path.stat().st_size,
             "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}
    (root / "manifest.json").write_text(json.dumps({"schema_version": 2, "generator": {"world_version": 5}, "splits": {
        "train": {"shards": [entry], "sequence_ids": sorted({s["sequence_id"] for s in samples}),
                  "frames": len(samples), "sequences": 1}}}))


def test_a_v2_dataset_is_refused_with_the_upgrade_command_and_upgrades_to_the_same_samples(tmp_path):
    samples = small_samples(2)
    write_v2(tmp_path / "v2", samples)
    with pytest.raises(DatasetError, match=r"format v2 .*redlight data upgrade .*v2 NEW_DIR"):
        SplitData(tmp_path / "v2", "train")
    summary = upgrade_dataset(tmp_path / "v2", tmp_path / "v3")
    assert summary["train"]["samples"] == len(samples) and summary["train"]["v3_bytes"] < summary["train"]["v2_bytes"]
    data = SplitData(tmp_path / "v3", "train")
    for i, s in enumerate(samples):
        assert_same_samples(data.sample(i), s)
    assert read_manifest(tmp_path / "v3")["generator"]["upgraded_from"]["schema_version"] == 2
    with pytest.raises(DatasetError, match="give another OUT"):
        upgrade_dataset(tmp_path / "v2", tmp_path / "v2")
    shard = tmp_path / "v2" / "train" / "shard-00000.parquet"
    shard.write_bytes(shard.read_bytes()[:-1] + b"\0")
    with pytest.raises(DatasetError, match="shard-00000.parquet: shard is corrupt"):
        upgrade_dataset(tmp_path / "v2", tmp_path / "v3b")


def test_missing_directory_and_missing_split(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        SplitData(tmp_path / "nope", "train")
    write(tmp_path, small_samples(1))
    with pytest.raises(DatasetError, match="no split 'val'"):
        SplitData(tmp_path, "val")


def test_an_interrupted_generation_leaves_nothing_a_reader_accepts_and_a_rerun_completes(tmp_path, monkeypatch):
    calls = {"n": 0}
    real = shards.ShardWriter.close

    def dying(self):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt("simulated interruption")
        return real(self)

    monkeypatch.setattr(shards.ShardWriter, "close", dying)
    with pytest.raises(KeyboardInterrupt):
        generate_dataset(tmp_path / "d", sequences=6, seed=1, workers=1, progress=False,
                         val_fraction=0.34, test_fraction=0.34)
    with pytest.raises(DatasetError, match="no manifest"):
        SplitData(tmp_path / "d", "train")
    monkeypatch.setattr(shards.ShardWriter, "close", real)
    generate_dataset(tmp_path / "d", sequences=6, seed=1, workers=1, progress=False,
                     val_fraction=0.34, test_fraction=0.34)
    clean = generate_dataset(tmp_path / "clean", sequences=6, seed=1, workers=1, progress=False,
                             val_fraction=0.34, test_fraction=0.34)
    for split in ("train", "val", "test"):
        a, b = SplitData(tmp_path / "d", split), SplitData(clean, split)
        assert len(a) == len(b)
        assert_same_samples(a.sample(len(a) - 1), b.sample(len(b) - 1))
    assert not list((tmp_path / "d").rglob(".*tmp*"))


def test_writer_rejects_invalid_samples_naming_them(tmp_path):
    samples = small_samples(1)
    samples[2]["tl_state"] = np.int64(7)
    with pytest.raises(ValueError, match=samples[2]["sample_id"]):
        write(tmp_path, samples)
    assert not list((tmp_path / "train").glob("*.parquet")) or not (tmp_path / "manifest.json").exists()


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
    assert data.sample(3)["recovery_frame"] == np.False_


def test_a_cache_smaller_than_the_split_streams_it_with_the_same_samples(tmp_path):
    samples = small_samples(3, counterfactual=True)
    write(tmp_path, samples, shard_size=10**6)
    data = SplitData(tmp_path, "train", cache_bytes=20_000)  # a few row groups at most
    order = np.random.default_rng(0).permutation(len(samples))
    for i in order:
        assert_same_samples(data.sample(int(i)), samples[int(i)])
        assert data.cache.used <= 20_000 or len(data.cache.items) == 1
    whole = SplitData(tmp_path, "train")
    [whole.sample(i) for i in range(len(whole))]
    assert data.cache.used < whole.cache.used


def test_byte_lru_keeps_the_most_recent_within_its_capacity():
    cache = ByteLRU(10)
    cache.put("a", 1, 4)
    cache.put("b", 2, 4)
    assert cache.get("a") == 1  # a is now the most recent
    cache.put("c", 3, 4)  # over capacity: b, the least recent, goes
    assert cache.get("b") is None and cache.get("a") == 1 and cache.get("c") == 3 and cache.used == 8
    cache.put("huge", 4, 50)  # alone over capacity: kept (it is needed now), everything else goes
    assert list(cache.items) == ["huge"]


def test_frames_of_another_size_in_a_later_shard_are_refused_naming_it(tmp_path):
    small, large = small_samples(1), [s for s in make_samples(0, 5, WorldConfig())]
    with pytest.raises(DatasetError, match=r"shard-00001.parquet: sample .* of shape \(5, 3, 64, 128\), but this "
                                           r"split's frames are \(5, 3, 32, 64\)"):
        write(tmp_path, small + large, shard_size=len(small))


def test_encoded_frames_are_written_as_they_are_only_when_they_fit_the_split(tmp_path):
    import io

    from PIL import Image

    samples = small_samples(1)[:3]

    def png(frame):
        out = io.BytesIO()
        Image.fromarray(frame.transpose(1, 2, 0)).save(out, format="PNG")
        return out.getvalue()

    encoded = [dict(s, images_encoded=[png(f) for f in s.pop("images")]) for s in samples]
    write(tmp_path / "ok", encoded, codec=FrameCodec("png"))
    frames = pq.read_table(tmp_path / "ok" / "train" / "frames-00000.parquet").column("image").to_pylist()
    assert set(frames) <= {b for s in encoded for b in s["images_encoded"]}  # the bytes themselves
    with pytest.raises(DatasetError, match=r"an encoded PNG RGB frame of 32x64, but this split stores jpeg"):
        write(tmp_path / "jpeg", encoded, codec=FrameCodec("jpeg"))
    short = [dict(encoded[0], images_encoded=encoded[0]["images_encoded"][:4])]
    with pytest.raises(DatasetError, match="4 encoded frames, expected 5"):
        write(tmp_path / "short", short, codec=FrameCodec("png"))
    garbage = [dict(encoded[0], images_encoded=[b"not an image"] * 5)]
    with pytest.raises(DatasetError, match="an encoded frame that is no image"):
        write(tmp_path / "garbage", garbage, codec=FrameCodec("png"))


def test_data_stats_reports_what_the_dataset_stores(tmp_path):
    from redlight.data.stats import dataset_statistics, format_statistics

    samples = small_samples(2)
    entry = write(tmp_path, samples, shard_size=10**6)
    storage = dataset_statistics(tmp_path)["all"]["storage"]
    on_disk = sum(p.stat().st_size for p in (tmp_path / "train").glob("*.parquet"))
    assert storage["bytes"] == on_disk and storage["files"] == 2 and storage["samples"] == len(samples)
    assert storage["camera_frames"] == entry["camera_frames"] and storage["codec"]["codec"] == "raw"
    assert f"train {len(samples)} samples, {entry['camera_frames']} camera frames" in format_statistics(
        dataset_statistics(tmp_path))
