"""The on-disk format: Parquet shards per split plus a JSON manifest.

Layout of a dataset directory::

    DIR/manifest.json                 schema version, generator config and seed, per-split shards and ids
    DIR/<split>/shard-00000.parquet   one row per frame

Numeric fields are Arrow fixed-size lists (flattened; shapes in the schema below), scalars are primitive
columns, and ``images`` is a binary column of zlib-compressed uint8 bytes (measured: 73x smaller than raw on
the synthetic world, 0.14 ms to decode a 5-frame sample). Any Arrow reader (pyarrow, pandas, polars, DuckDB)
reads the shards without this package. Writes are atomic: each shard and the manifest go to a temporary file
and are renamed into place, and the manifest, written last, lists each shard's size and SHA-256, so a reader
never accepts a shard from an interrupted run.
"""

from __future__ import annotations

import hashlib
import json
import zlib
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from redlight.atomic import atomic_path, atomic_write_bytes, atomic_write_json  # noqa: F401 (re-exported)
from redlight.data.schema import FIELDS, FIELDS_BY_NAME, SCHEMA_VERSION, validate_sample
from redlight.errors import RedlightError

MANIFEST = "manifest.json"
SPLITS = ("train", "val", "test")
IMAGE_ENCODING = "zlib"


class DatasetError(RedlightError, RuntimeError):
    """A dataset directory, manifest or shard is missing, corrupt or of another schema version."""


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _numeric_shape(name: str) -> tuple[int, ...]:
    return tuple(int(d) for d in FIELDS_BY_NAME[name].shape)


def samples_to_table(samples: list[dict]) -> pa.Table:
    """Validate samples and pack them into an Arrow table (one row per frame)."""
    for s in samples:
        validate_sample(s)
    columns: dict[str, pa.Array] = {
        "sample_id": pa.array([s["sample_id"] for s in samples], pa.string()),
        "sequence_id": pa.array([s["sequence_id"] for s in samples], pa.string()),
    }
    metadata = {"schema_version": str(SCHEMA_VERSION)}
    for f in FIELDS:
        if f.name == "images_swapped":
            if any("images_swapped" in s for s in samples):
                shape = next(s["images_swapped"].shape for s in samples if "images_swapped" in s)
                if any(s["images_swapped"].shape != shape for s in samples if "images_swapped" in s):
                    raise DatasetError("all swapped images in a shard must share one shape")
                columns["images_swapped"] = pa.array(
                    [zlib.compress(s["images_swapped"].tobytes(), 6) if "images_swapped" in s else None
                     for s in samples], pa.binary())
                metadata["images_swapped_shape"] = json.dumps(list(shape))
            continue
        if f.name == "images":
            if not all("images" in s for s in samples):
                if any("images" in s for s in samples):
                    raise DatasetError("either every sample in a shard has images or none does")
                continue
            shape = samples[0]["images"].shape
            if any(s["images"].shape != shape for s in samples):
                raise DatasetError("all images in a shard must share one shape")
            columns["images"] = pa.array([zlib.compress(s["images"].tobytes(), 6) for s in samples], pa.binary())
            metadata["images_shape"] = json.dumps(list(shape))
            metadata["images_encoding"] = IMAGE_ENCODING
            continue
        if f.optional and not all(f.name in s for s in samples):
            if not any(f.name in s for s in samples):
                continue
            if f.default is None:
                raise DatasetError(f"either every sample in a shard has {f.name} or none does")
        values = np.stack([np.asarray(s.get(f.name, f.default), dtype=f.dtype) for s in samples])
        arrow_type = pa.from_numpy_dtype(f.dtype)
        if values.ndim == 1:
            columns[f.name] = pa.array(values, arrow_type)
        else:
            flat = pa.array(values.reshape(-1), arrow_type)
            columns[f.name] = pa.FixedSizeListArray.from_arrays(flat, int(np.prod(values.shape[1:])))
    table = pa.table(columns)
    return table.replace_schema_metadata({k.encode(): v.encode() for k, v in metadata.items()})


def write_shard(path: Path, samples: list[dict]) -> dict:
    """Write one shard atomically; return its manifest entry (file name, rows, bytes, sha256)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        pq.write_table(samples_to_table(samples), tmp, compression="zstd", write_page_checksum=True,
                       row_group_size=1024)
    return {"file": path.name, "rows": len(samples), "bytes": path.stat().st_size, "sha256": file_sha256(path)}


def write_manifest(root: Path, splits: dict[str, dict], generator: dict | None) -> None:
    """Write DIR/manifest.json last: its presence marks the dataset complete."""
    atomic_write_json(
        Path(root) / MANIFEST,
        {"schema_version": SCHEMA_VERSION, "generator": generator, "splits": splits},
    )


def clear_incomplete(root: Path) -> None:
    """Remove a stale manifest and leftover temporary files before (re)writing a dataset in place."""
    root = Path(root)
    (root / MANIFEST).unlink(missing_ok=True)
    for tmp in root.glob("**/.*.tmp*"):
        tmp.unlink(missing_ok=True)


def read_manifest(root: Path) -> dict:
    """Load and check DIR/manifest.json. Raises DatasetError naming the path on any problem."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"dataset directory {str(root)!r} does not exist")
    path = root / MANIFEST
    if not path.is_file():
        raise DatasetError(f"{path}: no manifest; the directory is not a complete redlight dataset "
                           "(an interrupted write leaves none; rerun the command that made it)")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise DatasetError(f"{path}: corrupt manifest ({err})") from err
    version = manifest.get("schema_version")
    if version != SCHEMA_VERSION:
        generator = manifest.get("generator") or {}
        made_by = (f"made by world version {generator['world_version']} (schema {version})"
                   if "world_version" in generator else f"schema version {version}")
        why = (" Before schema 2 the last ego_history row of a synthetic frame carried the expert's next "
               "command; the sample contract now measures the history from the past only, and datasets of the "
               "two definitions must not be mixed." if isinstance(version, int) and version < 2 else "")
        raise DatasetError(f"{path}: {made_by}; this redlight reads schema version {SCHEMA_VERSION}.{why} "
                           "Regenerate (synthetic) or convert (real logs) the dataset")
    return manifest


class SplitData:
    """One split held in memory as numpy columns, with images kept compressed and decoded per sample.

    Random access (``sample(i)``) and any index subset make it suitable for DDP samplers and workers.
    """

    def __init__(self, root: Path, split: str, verify: bool = True):
        root = Path(root)
        manifest = read_manifest(root)
        if split not in manifest["splits"]:
            raise DatasetError(f"{root / MANIFEST}: no split {split!r}; has {sorted(manifest['splits'])}")
        self.root, self.split, self.manifest = root, split, manifest
        tables = []
        for entry in manifest["splits"][split]["shards"]:
            path = root / split / entry["file"]
            if not path.is_file():
                raise DatasetError(f"{path}: shard listed in the manifest is missing")
            if verify and (path.stat().st_size != entry["bytes"] or file_sha256(path) != entry["sha256"]):
                raise DatasetError(f"{path}: shard is corrupt or truncated (size or SHA-256 differs from the manifest)")
            try:
                tables.append(pq.read_table(path, page_checksum_verification=True))
            except (pa.ArrowException, OSError) as err:
                raise DatasetError(f"{path}: unreadable shard ({err})") from err
        if not tables:
            raise DatasetError(f"{root / MANIFEST}: split {split!r} has no shards")
        # Shards of one split may differ in whether they hold any counterfactual frame: missing -> nulls.
        table = pa.concat_tables(tables, promote_options="default")
        meta = {k.decode(): v.decode() for k, v in (tables[0].schema.metadata or {}).items()}
        self.sample_ids = np.asarray(table.column("sample_id").to_pylist(), dtype=object)
        self.sequence_ids = np.asarray(table.column("sequence_id").to_pylist(), dtype=object)
        self.columns: dict[str, np.ndarray] = {}
        for f in FIELDS:
            if f.name in ("images", "images_swapped") or f.name not in table.column_names:
                continue
            col = table.column(f.name).combine_chunks()
            if col.null_count and f.default is None:
                continue  # some shards were written without a field that has no default: unknown for the split
            if col.null_count:  # shards written without the field: its default
                col = col.fill_null(pa.scalar(f.default, pa.from_numpy_dtype(f.dtype)))
            if f.shape:
                values = col.values.to_numpy(zero_copy_only=False)
                self.columns[f.name] = values.astype(f.dtype).reshape(len(col), *_numeric_shape(f.name))
            else:
                self.columns[f.name] = col.to_numpy(zero_copy_only=False).astype(f.dtype)
        self.images: list[bytes] | None = None
        if "images" in table.column_names:
            self.images = table.column("images").to_pylist()
            self.image_shape = tuple(json.loads(meta["images_shape"]))
        self.images_swapped: list[bytes | None] | None = None
        if "images_swapped" in table.column_names:
            self.images_swapped = table.column("images_swapped").to_pylist()
        self._check_rows(root, split, manifest)

    def _check_rows(self, root, split, manifest):
        expected = sum(e["rows"] for e in manifest["splits"][split]["shards"])
        if len(self.sample_ids) != expected:
            raise DatasetError(f"{root / split}: {len(self.sample_ids)} rows, manifest says {expected}")

    def __len__(self) -> int:
        return len(self.sample_ids)

    @property
    def has_images(self) -> bool:
        return self.images is not None

    def sample(self, i: int) -> dict:
        """Frame i as a contract sample (numpy arrays, ids as str)."""
        out = {"sample_id": str(self.sample_ids[i]), "sequence_id": str(self.sequence_ids[i])}
        for name, col in self.columns.items():
            out[name] = col[i]
        if self.images is not None:
            raw = zlib.decompress(self.images[i])
            out["images"] = np.frombuffer(raw, np.uint8).reshape(self.image_shape)
            if self.images_swapped is not None and self.images_swapped[i] is not None:
                raw = zlib.decompress(self.images_swapped[i])
                out["images_swapped"] = np.frombuffer(raw, np.uint8).reshape(self.image_shape)
        return out

    @property
    def swapped_frames(self) -> int:
        """How many frames carry counterfactual (light-swapped) images."""
        return 0 if self.images_swapped is None else sum(v is not None for v in self.images_swapped)

    def sequence_index(self) -> dict[str, list[int]]:
        """Row indices of each sequence."""
        index: dict[str, list[int]] = {}
        for i, sid in enumerate(self.sequence_ids):
            index.setdefault(str(sid), []).append(i)
        return index


def write_split(root: Path, split: str, samples: Iterable[dict], shard_size: int = 2048) -> dict:
    """Write a split from an iterable of samples; returns its manifest entry."""
    shards, buffer, sequence_ids, frames = [], [], [], 0

    def flush():
        nonlocal buffer
        if buffer:
            shards.append(write_shard(Path(root) / split / f"shard-{len(shards):05d}.parquet", buffer))
            buffer = []

    for s in samples:
        buffer.append(s)
        frames += 1
        if not sequence_ids or sequence_ids[-1] != s["sequence_id"]:
            sequence_ids.append(s["sequence_id"])
        if len(buffer) >= shard_size:
            flush()
    flush()
    return {"shards": shards, "sequence_ids": sequence_ids, "frames": frames, "sequences": len(sequence_ids)}
