"""``redlight data upgrade``: a format-v2 dataset (one row per sample, its five frames raw under zlib) rewritten
as v3 (each frame stored once, in an image codec), with the same samples.

v2 and v3 share the sample contract (schema 2 measured the history from the past only; 3 changed the storage
alone), so with the lossless PNG codec every sample reads back bit for bit, and every result computed from it
is unchanged. One v2 shard is in memory at a time.
"""

from __future__ import annotations

import json
import zlib
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from redlight.atomic import file_sha256
from redlight.data.codecs import FrameCodec
from redlight.data.schema import FIELDS
from redlight.data.shards import MANIFEST, DatasetError, clear_incomplete, stored_bytes, write_manifest, write_split
from redlight.data.storage import Location

V2 = 2


def read_v2_samples(root: Path, split: str, entry: dict):
    """The samples of one v2 split, shard by shard, as contract samples (numpy arrays). Each shard is checked
    against the manifest's SHA-256 first. A field some shards lack and that has no default is left out of the
    whole split, as the v2 reader did."""
    paths = [root / split / shard["file"] for shard in entry["shards"]]
    for path, shard in zip(paths, entry["shards"]):
        if not path.is_file():
            raise DatasetError(f"{path}: shard listed in the v2 manifest is missing")
        if file_sha256(path) != shard["sha256"]:
            raise DatasetError(f"{path}: shard is corrupt (its SHA-256 differs from the v2 manifest's)")
    names = [set(pq.read_schema(p).names) for p in paths]
    keep = {f.name for f in FIELDS if all(f.name in n for n in names) or f.default is not None}
    for path in paths:
        try:
            table = pq.read_table(path)
            yield from _v2_rows(path, table, keep)
        except (OSError, zlib.error, ValueError, KeyError, TypeError) as err:
            raise DatasetError(f"{path}: unreadable v2 shard ({type(err).__name__}: {err})") from err


def _v2_rows(path: Path, table, keep: set[str]):
    meta = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()}
    shape = tuple(json.loads(meta["images_shape"])) if "images_shape" in meta else None
    if shape is not None and meta.get("images_encoding", "zlib") != "zlib":
        raise DatasetError(f"{path}: images encoded as {meta['images_encoding']!r}; a v2 shard holds zlib")
    columns = {name: table.column(name).to_pylist() for name in table.column_names}
    for i in range(table.num_rows):
        sample = {"sample_id": columns["sample_id"][i], "sequence_id": columns["sequence_id"][i]}
        for f in FIELDS:
            if f.name not in keep or f.name not in columns or columns[f.name][i] is None:
                continue
            value = columns[f.name][i]
            if f.name in ("images", "images_swapped"):
                sample[f.name] = np.frombuffer(zlib.decompress(value), np.uint8).reshape(shape)
            else:
                sample[f.name] = np.asarray(value, dtype=f.dtype).reshape(
                    tuple(int(d) for d in f.shape) if f.shape else ())
        yield sample


def upgrade_dataset(src: str | Path, out: str | Path | Location, codec: FrameCodec | None = None) -> dict:
    """Rewrite the v2 dataset ``src`` as v3 at ``out``. Returns the bytes before and after per split."""
    src = Path(src)
    if Location.of(out).is_local and Path(Location.of(out).local_path()).resolve() == src.resolve():
        raise DatasetError(f"{src}: upgrade writes a new dataset; give another OUT (in place, an interruption "
                           "would lose the v2 manifest)")
    path = src / MANIFEST
    if not path.is_file():
        raise DatasetError(f"{path}: no manifest; not a complete redlight dataset")
    manifest = json.loads(path.read_text())
    if manifest.get("schema_version") != V2:
        raise DatasetError(f"{path}: schema version {manifest.get('schema_version')}; upgrade reads version {V2}")
    out = Location.of(out)
    out.mkdir()
    clear_incomplete(out)
    splits, summary = {}, {}
    for split, entry in manifest["splits"].items():
        splits[split] = write_split(out, split, read_v2_samples(src, split, entry), codec=codec)
        after = stored_bytes(splits[split])
        summary[split] = {"samples": splits[split]["frames"], "camera_frames": splits[split]["camera_frames"],
                          "v2_bytes": sum(s["bytes"] for s in entry["shards"]), "v3_bytes": after}
    generator = dict(manifest.get("generator") or {})
    generator["upgraded_from"] = {"schema_version": V2, "src": str(src)}
    write_manifest(out, splits, generator, codec)
    return summary
