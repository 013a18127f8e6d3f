"""Format v2, kept only to measure against: one Parquet row per sample holding its five raw frames under zlib,
read whole into memory (the reader redlight had before v3). Nothing in the package uses it."""

from __future__ import annotations

import json
import zlib
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from torch.utils.data import Dataset


def write_v2_shard(path: Path, samples: list[dict]) -> int:
    """Write ``samples`` as one v2 shard (zstd Parquet, images zlib level 6); return its bytes."""
    from redlight.data.shards import _numeric_columns

    columns = _numeric_columns(samples)
    columns["images"] = pa.array([zlib.compress(s["images"].tobytes(), 6) for s in samples], pa.binary())
    table = pa.table(columns).replace_schema_metadata(
        {b"images_shape": json.dumps(list(samples[0]["images"].shape)).encode()})
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path, compression="zstd", row_group_size=1024)
    return path.stat().st_size


class V2Split(Dataset):
    """The v2 reader: every shard read into memory, each sample's frames decompressed on access."""

    def __init__(self, paths: list[Path]):
        from redlight.data.schema import FIELDS

        table = pa.concat_tables([pq.read_table(p) for p in paths])
        self.shape = tuple(json.loads(table.schema.metadata[b"images_shape"]))
        self.ids = table.column("sample_id").to_pylist()
        self.sequences = table.column("sequence_id").to_pylist()
        self.images = table.column("images").to_pylist()
        self.columns = {}
        for f in FIELDS:
            if f.name in table.column_names and f.name not in ("images", "images_swapped"):
                col = table.column(f.name).combine_chunks()
                shape = tuple(int(d) for d in f.shape)
                values = col.values.to_numpy(zero_copy_only=False) if f.shape else col.to_numpy(zero_copy_only=False)
                self.columns[f.name] = values.astype(f.dtype).reshape(len(col), *shape)

    def __len__(self) -> int:
        return len(self.ids)

    def __getitem__(self, i: int) -> dict:
        out = {"sample_id": self.ids[i], "sequence_id": self.sequences[i]}
        out.update({k: v[i] for k, v in self.columns.items()})
        out["images"] = np.frombuffer(zlib.decompress(self.images[i]), np.uint8).reshape(self.shape)
        return out
