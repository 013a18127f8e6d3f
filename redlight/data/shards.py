"""The on-disk format (version 3): writing it, and its manifest.

Layout of a dataset (a local folder or an object-storage prefix, ``redlight.data.storage``)::

    DIR/manifest.json                  schema version, frame codec, generator config, per-split shards and ids
    DIR/<split>/shard-00000.parquet    one row per sample: the low-dimensional fields, and frame keys
    DIR/<split>/frames-00000.parquet   one row per distinct camera frame of those samples: (sequence_id, frame) -> image

A sample's camera history is five frames, and neighbouring samples of one sequence share most of them; v3
stores each distinct frame once, encoded with the dataset's codec (``redlight.data.codecs``: rendered
frames are ``raw`` pixels left to the frames file's zstd pages, real cameras' are JPEG), and the sample row
references its frames by key:

- ``image_frames`` (5 int32, oldest first): the frames' numbers within the sample's sequence, so
  ``(sequence_id, image_frames[k])`` is the key of a row of the split's frames tables;
- ``swapped_frames`` (5 int32 or null): the same for the counterfactual (light-swapped) frames;
- ``image_rows`` / ``swapped_rows``: the rows of those frames in the shard's own frames file (how the reader
  finds them without a join; it checks that the row holds the key).

Frames are deduplicated by content within a shard (a frame several samples show is written once). Numeric
fields are Arrow fixed-size lists (flattened; shapes in ``schema.FIELDS``), scalars primitive columns. Any
Arrow reader (pyarrow, pandas, polars, DuckDB) joins a sample to its frames without this package
(docs/storage.md shows how).

Writes are atomic: each file appears whole or not at all (``storage.Location.atomic_output``), and the
manifest, written last, lists every file's size and SHA-256, so a reader never accepts a dataset or a shard
from an interrupted run. Reading is ``redlight.data.split.SplitData``.
"""

from __future__ import annotations

import hashlib
import io
import json
from collections.abc import Iterable
from contextlib import ExitStack
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from redlight.data.codecs import FrameCodec
from redlight.data.ego_reference import check_ego_reference
from redlight.data.schema import FIELDS, IMAGE_FRAMES, SCHEMA_VERSION, validate_sample
from redlight.data.storage import Location
from redlight.errors import RedlightError

MANIFEST = "manifest.json"
SPLITS = ("train", "val", "test")
SAMPLE_ROW_GROUP = 256
"""Samples per Parquet row group: the unit a streaming reader decodes (about 0.3 MB of numeric columns)."""
FRAME_ROW_GROUP = 16
"""Frames per row group of a frames file at most, and about ``FRAME_GROUP_BYTES`` of encoded frames (a group
closes with the frame that reaches it): a streaming reader reads a whole row group to get one frame, so 480x960
JPEG frames (about 140 kB) go two to a row group, while small rendered frames share one by 10 or 16 (their zstd
pages compress neighbours together)."""
FRAME_GROUP_BYTES = 256 * 2**10
FRAME_KEY_COLUMNS = {"images": ("image_frames", "image_rows"), "images_swapped": ("swapped_frames", "swapped_rows")}


class DatasetError(RedlightError, RuntimeError):
    """A dataset, manifest, shard or frame is missing, corrupt or of another schema version."""


class _HashingSink(io.RawIOBase):
    """Forwards writes to a pyarrow stream while counting and hashing them: a file's size and SHA-256 for the
    manifest without reading it back (from object storage, that would download it again)."""

    def __init__(self, stream):
        self.stream, self.sha, self.count = stream, hashlib.sha256(), 0

    def writable(self) -> bool:
        return True

    def write(self, data) -> int:
        data = bytes(data)
        if self.stream is None:  # aborted: the file is being discarded
            return len(data)
        self.stream.write(data)
        self.sha.update(data)
        self.count += len(data)
        return len(data)

    def tell(self) -> int:
        return self.count


def shard_files(entry: dict) -> list[dict]:
    """The manifest records of a shard's files: its samples file, and its frames file where it has one."""
    return [entry] + ([entry["frames"]] if entry.get("frames") else [])


def stored_bytes(split_entry: dict) -> int:
    """Bytes of every file of a split, as its manifest entry lists them."""
    return sum(record["bytes"] for shard in split_entry["shards"] for record in shard_files(shard))


def _numeric_columns(samples: list[dict], where: str = "a shard") -> dict[str, pa.Array]:
    """The low-dimensional contract fields of ``samples`` as Arrow arrays (fixed-size lists for arrays)."""
    columns: dict[str, pa.Array] = {
        "sample_id": pa.array([s["sample_id"] for s in samples], pa.string()),
        "sequence_id": pa.array([s["sequence_id"] for s in samples], pa.string()),
    }
    for f in FIELDS:
        if f.name in FRAME_KEY_COLUMNS:
            continue
        if f.optional and not all(f.name in s for s in samples):
            if not any(f.name in s for s in samples):
                continue
            if f.default is None:
                raise DatasetError(f"{where}: either every sample has {f.name} or none does")
        values = np.stack([np.asarray(s.get(f.name, f.default), dtype=f.dtype) for s in samples])
        arrow_type = pa.from_numpy_dtype(f.dtype)
        if values.ndim == 1:
            columns[f.name] = pa.array(values, arrow_type)
        else:
            flat = pa.array(values.reshape(-1), arrow_type)
            columns[f.name] = pa.FixedSizeListArray.from_arrays(flat, int(np.prod(values.shape[1:])))
    return columns


def _key_array(rows: list[list[int] | None]) -> pa.Array:
    """(n, 5) frame numbers or rows, null where a sample has none, as a fixed-size list<int32>[5]."""
    flat = pa.array([v for r in rows for v in (r if r is not None else [0] * IMAGE_FRAMES)], pa.int32())
    mask = pa.array([r is None for r in rows])
    return pa.FixedSizeListArray.from_arrays(flat, IMAGE_FRAMES, mask=mask)


FRAMES_SCHEMA = pa.schema([("sequence_id", pa.string()), ("frame", pa.int32()), ("image", pa.binary())])


class ShardWriter:
    """One shard of a split: its frames file is streamed as frames arrive (a row group every
    ``FRAME_ROW_GROUP`` frames or ``FRAME_GROUP_BYTES``), its samples are written when the shard closes.
    ``shape``: the (5, 3, H, W) every sample's frames must have (the split's, once its first shard saw one)."""

    def __init__(self, folder: Location, index: int, codec: FrameCodec, frame_numbers: dict[str, int],
                 shape: tuple[int, ...] | None = None):
        self.samples_at = folder / f"shard-{index:05d}.parquet"
        self.frames_at = folder / f"frames-{index:05d}.parquet"
        self.codec, self.frame_numbers = codec, frame_numbers
        self.rows: list[dict] = []
        self.keys: dict[str, list] = {name: [] for name in FRAME_KEY_COLUMNS}
        self.seen: dict[tuple[str, bytes], tuple[int, int]] = {}  # (sequence, digest) -> (frame number, row)
        self.pending: list[tuple[str, int, bytes]] = []
        self.pending_bytes = 0
        self.frames = 0
        self.shape = shape
        self._stack = ExitStack()
        self._frames_writer = None
        self._frames_sink = None

    def __len__(self) -> int:
        return len(self.rows)

    def add(self, sample: dict) -> None:
        """Add one contract sample. Its frames are ``images`` (and ``images_swapped``) arrays, or
        ``images_encoded``: five frames already in this split's codec (a converter's stored camera frames),
        written as they are."""
        validate_sample(sample)
        if "images_swapped_encoded" in sample:
            raise DatasetError(f"{self.samples_at}: sample {sample['sample_id']!r}: encoded swapped frames are not "
                               "written as they are; give images_swapped as pixels")
        if "images_encoded" in sample and len(sample["images_encoded"]) != IMAGE_FRAMES:
            raise DatasetError(f"{self.samples_at}: sample {sample['sample_id']!r}: {len(sample['images_encoded'])} "
                               f"encoded frames, expected {IMAGE_FRAMES}")
        for name in FRAME_KEY_COLUMNS:
            images = sample.get(name)
            if images is None and name == "images" and "images_encoded" in sample:
                self.keys[name].append([self._encoded_frame(sample, data) for data in sample["images_encoded"]])
                continue
            if images is None:
                self.keys[name].append(None)
                continue
            if self.shape is None:
                self.shape = tuple(images.shape)
            elif tuple(images.shape) != self.shape:
                raise DatasetError(f"{self.samples_at}: sample {sample['sample_id']!r}: {name} of shape "
                                   f"{tuple(images.shape)}, but this split's frames are {self.shape}")
            self.keys[name].append([self._frame(sample["sequence_id"], frame) for frame in images])
        self.rows.append({k: v for k, v in sample.items() if k not in FRAME_KEY_COLUMNS and k != "images_encoded"})

    def _frame(self, sequence_id: str, frame: np.ndarray) -> tuple[int, int]:
        """(frame number in its sequence, row in this frames file) of one (3, H, W) frame, stored once."""
        digest = hashlib.blake2b(np.ascontiguousarray(frame).data, digest_size=16).digest()
        return self._store(sequence_id, digest, lambda: self.codec.encode(frame))

    def _encoded_frame(self, sample: dict, data: bytes) -> tuple[int, int]:
        """The same for a frame already encoded: checked to be an RGB image of this codec and size."""
        from PIL import Image

        try:
            with Image.open(io.BytesIO(data)) as image:
                fmt, mode, (width, height) = image.format, image.mode, image.size
        except Exception as err:  # noqa: BLE001 (pillow's many errors on bad bytes)
            raise DatasetError(f"{self.samples_at}: sample {sample['sample_id']!r}: an encoded frame that is no "
                               f"image ({type(err).__name__}: {err})") from err
        shape = (IMAGE_FRAMES, 3, height, width)
        if fmt != self.codec.name.upper() or mode != "RGB" or (self.shape or shape) != shape:
            raise DatasetError(f"{self.samples_at}: sample {sample['sample_id']!r}: an encoded {fmt} {mode} frame "
                               f"of {height}x{width}, but this split stores {self.codec.name} RGB frames of "
                               f"{(self.shape or shape)[2]}x{(self.shape or shape)[3]}")
        self.shape = shape
        return self._store(sample["sequence_id"], hashlib.blake2b(data, digest_size=16).digest(), lambda: data)

    def _store(self, sequence_id: str, digest: bytes, encode) -> tuple[int, int]:
        hit = self.seen.get((sequence_id, digest))
        if hit is not None:
            return hit
        number = self.frame_numbers.get(sequence_id, 0)
        self.frame_numbers[sequence_id] = number + 1
        hit = self.seen[(sequence_id, digest)] = (number, self.frames)
        self.frames += 1
        encoded = encode()
        self.pending.append((sequence_id, number, encoded))
        self.pending_bytes += len(encoded)
        if len(self.pending) >= FRAME_ROW_GROUP or self.pending_bytes >= FRAME_GROUP_BYTES:
            self._flush_frames()
        return hit

    def _flush_frames(self) -> None:
        if not self.pending:
            return
        if self._frames_writer is None:
            stream = self._stack.enter_context(self.frames_at.atomic_output())
            self._frames_sink = _HashingSink(stream)
            # Encoded images do not compress further; raw frames compress well together (zstd 9: a third of
            # level 3's bytes on rendered frames, and no slower to read).
            compression = self.codec.page_compression
            self._frames_writer = pq.ParquetWriter(
                self._frames_sink, FRAMES_SCHEMA, compression={"sequence_id": "zstd", "frame": "zstd",
                                                               "image": compression},
                compression_level={"sequence_id": 3, "frame": 3, **({"image": 9} if compression == "zstd" else {})},
                write_page_checksum=True)
        seq, number, data = zip(*self.pending)
        self._frames_writer.write_table(pa.table([pa.array(seq, pa.string()), pa.array(number, pa.int32()),
                                                  pa.array(data, pa.binary())], schema=FRAMES_SCHEMA))
        self.pending, self.pending_bytes = [], 0

    def close(self) -> dict:
        """Write the frames file, then the samples file; return the shard's manifest entry."""
        with self._stack:
            self._flush_frames()
            frames_entry = None
            if self._frames_writer is not None:
                self._frames_writer.close()
                frames_entry = {"file": self.frames_at.name, "rows": self.frames,
                                "bytes": self._frames_sink.count, "sha256": self._frames_sink.sha.hexdigest()}
        table = self._samples_table()
        with self.samples_at.atomic_output() as stream:
            sink = _HashingSink(stream)
            pq.write_table(table, sink, compression="zstd", write_page_checksum=True, row_group_size=SAMPLE_ROW_GROUP)
        return {"file": self.samples_at.name, "rows": len(self.rows), "bytes": sink.count,
                "sha256": sink.sha.hexdigest(), "frames": frames_entry, "columns": table.column_names}

    def abort(self) -> None:
        """Drop a shard that will not be completed (its partial frames file is never made visible)."""
        if self._frames_writer is not None and self._frames_sink.stream is not None:
            self._frames_sink.stream = None
            self._frames_writer.close()
        error = RuntimeError("shard aborted")
        self._stack.__exit__(type(error), error, None)

    def _samples_table(self) -> pa.Table:
        columns = _numeric_columns(self.rows, str(self.samples_at))
        metadata = {"schema_version": str(SCHEMA_VERSION)}
        for name, (number_col, row_col) in FRAME_KEY_COLUMNS.items():
            keys = self.keys[name]
            if all(k is None for k in keys):
                continue
            if name == "images" and any(k is None for k in keys):
                raise DatasetError(f"{self.samples_at}: either every sample has images or none does")
            columns[number_col] = _key_array([None if k is None else [n for n, _ in k] for k in keys])
            columns[row_col] = _key_array([None if k is None else [r for _, r in k] for k in keys])
        if self.shape is not None:
            metadata["images_shape"] = json.dumps(list(self.shape))
        table = pa.table(columns)
        return table.replace_schema_metadata({k.encode(): v.encode() for k, v in metadata.items()})


def write_split(root: str | Path | Location, split: str, samples: Iterable[dict], shard_size: int = 2048,
                codec: FrameCodec | None = None) -> dict:
    """Write a split from an iterable of samples (any order; one sample in memory at a time plus a shard's
    numeric rows); returns its manifest entry. ``codec``: how camera frames are encoded (``raw`` by default)."""
    codec = codec or FrameCodec()
    folder = Location.of(root) / split
    shards, sequence_ids, seen, samples_written, frames = [], [], set(), 0, 0
    frame_numbers: dict[str, int] = {}
    shape = None
    writer = ShardWriter(folder, 0, codec, frame_numbers)
    try:
        for s in samples:
            writer.add(s)
            samples_written += 1
            if s["sequence_id"] not in seen:
                seen.add(s["sequence_id"])
                sequence_ids.append(s["sequence_id"])
            if len(writer) >= shard_size:
                shards.append(writer.close())
                frames += writer.frames
                shape = shape or writer.shape
                writer = ShardWriter(folder, len(shards), codec, frame_numbers, shape)
        if len(writer):
            shards.append(writer.close())
            frames += writer.frames
            shape = shape or writer.shape
        else:
            writer.abort()
    except BaseException:
        writer.abort()
        raise
    return {"shards": shards, "sequence_ids": sequence_ids, "frames": samples_written,
            "sequences": len(sequence_ids), "camera_frames": frames,
            "image_shape": None if shape is None else list(shape)}


def write_manifest(root: str | Path | Location, splits: dict[str, dict], generator: dict | None,
                   codec: FrameCodec | None = None) -> None:
    """Write DIR/manifest.json last: its presence marks the dataset complete."""
    (Location.of(root) / MANIFEST).write_json({
        "schema_version": SCHEMA_VERSION, "format": {"frames": (codec or FrameCodec()).manifest()},
        "generator": generator, "splits": splits})


def clear_incomplete(root: str | Path | Location) -> None:
    """Remove a stale manifest and leftover temporary files before (re)writing a dataset in place."""
    root = Location.of(root)
    (root / MANIFEST).delete()
    root.delete_temporaries()


def read_manifest(root: str | Path | Location) -> dict:
    """Load and check DIR/manifest.json. Raises DatasetError naming the location on any problem."""
    root = Location.of(root)
    path = root / MANIFEST
    if not path.is_file():
        if not root.is_dir():
            raise DatasetError(f"dataset directory {str(root)!r} does not exist")
        raise DatasetError(f"{path}: no manifest; the directory is not a complete redlight dataset "
                           "(an interrupted write leaves none; rerun the command that made it)")
    try:
        manifest = json.loads(path.read_bytes())
    except json.JSONDecodeError as err:
        raise DatasetError(f"{path}: corrupt manifest ({err})") from err
    version = manifest.get("schema_version")
    if version != SCHEMA_VERSION:
        generator = manifest.get("generator") or {}
        made_by = (f"made by world version {generator['world_version']} (schema {version})"
                   if "world_version" in generator else f"schema version {version}")
        if version == 2:
            raise DatasetError(f"{path}: {made_by}, format v2 (raw frames under zlib, five per sample); this "
                               f"redlight reads schema version {SCHEMA_VERSION}. Convert it with `redlight data "
                               f"upgrade {root} NEW_DIR` (same samples, frames stored once), or regenerate it")
        why = (" Before schema 2 the last ego_history row of a synthetic frame carried the expert's next "
               "command; the sample contract now measures the history from the past only, and datasets of the "
               "two definitions must not be mixed." if isinstance(version, int) and version < 2 else "")
        raise DatasetError(f"{path}: {made_by}; this redlight reads schema version {SCHEMA_VERSION}.{why} "
                           "Regenerate (synthetic) or convert (real logs) the dataset")
    check_ego_reference(manifest, str(path))
    return manifest


def verify_dataset(root: str | Path | Location) -> dict[str, int]:
    """Check every file of a dataset against the manifest's size and SHA-256 (reads everything once).
    Returns files and bytes checked per split. Raises DatasetError naming the first file that differs."""
    root = Location.of(root)
    manifest = read_manifest(root)
    out = {}
    for split, entry in manifest["splits"].items():
        files, size = 0, 0
        for shard in entry["shards"]:
            for record in shard_files(shard):
                check_file(root / split / record["file"], record, full=True)
                files, size = files + 1, size + record["bytes"]
        out[split] = {"files": files, "bytes": size}
    return out


def check_file(path: Location, record: dict, full: bool) -> None:
    """A listed file exists with the manifest's size (and, ``full``, its SHA-256); else DatasetError."""
    info = path.info()
    if info.type.name != "File":
        raise DatasetError(f"{path}: file listed in the manifest is missing")
    if int(info.size) != int(record["bytes"]):
        raise DatasetError(f"{path}: shard is corrupt or truncated ({info.size} bytes, the manifest says "
                           f"{record['bytes']})")
    if full and path.sha256() != record["sha256"]:
        raise DatasetError(f"{path}: shard is corrupt (its SHA-256 differs from the manifest's)")
