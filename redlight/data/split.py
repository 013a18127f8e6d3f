"""Reading one split of a v3 dataset, streamed: memory bounded by a cache, not by the split's size.

``SplitData(root, split)`` opens a split of a local or remote dataset (``redlight.data.storage``). Opening reads
the manifest and checks each listed file's size (``verify="full"`` also checks every SHA-256, reading the
whole split once; ``redlight data verify`` does that on its own). ``sample(i)`` then reads only what sample i
needs: the Parquet row group of its numeric columns (``SAMPLE_ROW_GROUP`` samples) and the row groups of its
frames file that hold its five frames, each verified by Parquet's page checksums, and decodes the frames.
Decoded numeric row groups and encoded frame row groups stay in a least-recently-used cache of at most
``cache_bytes`` per process (each DataLoader worker has its own), so a split that fits is read once and one
larger than the cache streams. Decoding happens in the process that calls ``sample``: the DataLoader's workers.

Random access is by row: the training sampler keeps its step-indexed permutation over the whole split, so
batches stay a pure function of the step, and a resumed run or any DDP rank sees what it would have.

Whole-split analytics (``columns``: every numeric field as one numpy array, for ``data stats``, calibration and
evaluation) read the numeric columns only, never a frame.
"""

from __future__ import annotations

import bisect
import json
import os
from collections import OrderedDict

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from redlight.data.codecs import FrameCodec, FrameDecodeError
from redlight.data.schema import FIELDS, FIELDS_BY_NAME
from redlight.data.shards import FRAME_KEY_COLUMNS, MANIFEST, DatasetError, check_file, read_manifest, shard_files
from redlight.data.storage import Location, StorageError

DEFAULT_CACHE_BYTES = 2 * 2**30
"""Per process. The main job's whole training split fits (50,953 raw 64x128 frames, 1.25 GB decoded, and its
numeric rows), so it is read once; with 512 MiB its tiny-model step was 1.10x v2's (docs/storage.md). A
fleet's split streams through it."""
VERIFY_MODES = ("size", "full", "none")


M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
"""glibc's ``mallopt`` parameters."""
WORKER_MALLOC_BYTES = 256 * 2**20
_TUNED: set[int] = set()


def tune_allocator() -> None:
    """In a DataLoader worker, let glibc keep freed memory up to ``WORKER_MALLOC_BYTES`` instead of returning it
    to the system at once: every decoded 480x960 frame is a few MB allocated and freed, and glibc's defaults
    hand such blocks back and fault them in again, which made JPEG decoding 1.5 times slower per core
    (docs/storage.md). Workers only; the training process keeps its allocator as it is. A no-op without glibc."""
    import ctypes

    from torch.utils.data import get_worker_info

    pid = os.getpid()
    if pid in _TUNED or get_worker_info() is None:
        return
    _TUNED.add(pid)
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(M_MMAP_THRESHOLD, WORKER_MALLOC_BYTES // 4)
        libc.mallopt(M_TRIM_THRESHOLD, WORKER_MALLOC_BYTES)
    except (OSError, AttributeError):
        pass


class ByteLRU:
    """A least-recently-used map bounded by the summed sizes of its values (bytes, as the caller counts)."""

    def __init__(self, capacity: int):
        self.capacity, self.used = int(capacity), 0
        self.items: OrderedDict = OrderedDict()

    def get(self, key):
        value = self.items.get(key)
        if value is not None:
            self.items.move_to_end(key)
        return None if value is None else value[0]

    def put(self, key, value, size: int) -> None:
        self.items[key] = (value, size)
        self.used += size
        while self.used > self.capacity and len(self.items) > 1:
            _, (_, old) = self.items.popitem(last=False)
            self.used -= old


class _Shard:
    """One shard's files, opened lazily in each process (the Parquet footers read once there)."""

    def __init__(self, folder: Location, entry: dict):
        self.samples_at = folder / entry["file"]
        frames = entry.get("frames")
        self.frames_at = None if not frames else folder / frames["file"]
        self.rows = int(entry["rows"])
        self._pid, self._samples, self._frames = None, None, None

    def _open(self, at: Location) -> pq.ParquetFile:
        try:
            return pq.ParquetFile(at.open_input(), page_checksum_verification=True)
        except (pa.ArrowException, OSError) as err:
            raise DatasetError(f"{at}: unreadable shard ({err})") from err

    def files(self) -> tuple[pq.ParquetFile, pq.ParquetFile | None]:
        if self._pid != os.getpid():
            self._samples = self._open(self.samples_at)
            self._frames = None if self.frames_at is None else self._open(self.frames_at)
            self._pid = os.getpid()
            self.sample_group_starts = _group_starts(self._samples)
            self.frame_group_starts = None if self._frames is None else _group_starts(self._frames)
        return self._samples, self._frames

    def __getstate__(self):  # a pickled shard (spawned workers, Ray) reopens its files
        return {**self.__dict__, "_pid": None, "_samples": None, "_frames": None}


def _group_starts(file: pq.ParquetFile) -> list[int]:
    starts, at = [], 0
    for g in range(file.metadata.num_row_groups):
        starts.append(at)
        at += file.metadata.row_group(g).num_rows
    return starts


class SplitData:
    """One split of a dataset, read on demand (see the module docstring).

    Args:
        root: the dataset: a local folder or a URI (``s3://``, ``gs://``, ``file://``, ...).
        split: ``train``, ``val``, ``test`` or any split the manifest lists.
        verify: ``size`` (every listed file present with its manifest size; page checksums on every read),
            ``full`` (also every file's SHA-256, reading the split once) or ``none``.
        cache_bytes: the per-process cache of decoded numeric row groups and encoded frame row groups.
    """

    def __init__(self, root, split: str, verify: str | bool = "size", cache_bytes: int = DEFAULT_CACHE_BYTES):
        verify = {True: "full", False: "none"}.get(verify, verify)
        if verify not in VERIFY_MODES:
            raise DatasetError(f"verify={verify!r}: expected one of {', '.join(VERIFY_MODES)}")
        root = Location.of(root)
        manifest = read_manifest(root)
        if split not in manifest["splits"]:
            raise DatasetError(f"{root / MANIFEST}: no split {split!r}; has {sorted(manifest['splits'])}")
        self.root, self.split, self.manifest = root, split, manifest
        entry = manifest["splits"][split]
        if not entry["shards"]:
            raise DatasetError(f"{root / MANIFEST}: split {split!r} has no shards")
        folder = root / split
        if verify != "none":
            for shard in entry["shards"]:
                for record in shard_files(shard):
                    check_file(folder / record["file"], record, full=verify == "full")
        self.shards = [_Shard(folder, s) for s in entry["shards"]]
        self.starts = list(np.cumsum([0] + [s.rows for s in self.shards[:-1]]))
        self.length = int(sum(s.rows for s in self.shards))
        self.codec = FrameCodec.from_manifest((manifest.get("format") or {}).get("frames"))
        shape = entry.get("image_shape")
        self.image_shape = None if shape is None else tuple(int(v) for v in shape)
        self.cache = ByteLRU(cache_bytes)
        self._schema_fields()
        if int(entry.get("frames", self.length)) != self.length:
            raise DatasetError(f"{folder}: {self.length} rows in the shards, the manifest says {entry['frames']}")

    def _schema_fields(self) -> None:
        """Which fields the split has: from each samples file's schema (footers only). A field some shards
        lack is filled with its default where it has one, else absent for the whole split (unknown on some
        frames is unknown for the split, never read as a default)."""
        listed = [s.get("columns") for s in self.manifest["splits"][self.split]["shards"]]
        present = [set(c) if c is not None else set(shard.files()[0].schema_arrow.names)
                   for c, shard in zip(listed, self.shards)]
        self.fields = []
        for f in FIELDS:
            if f.name in FRAME_KEY_COLUMNS:
                continue
            has = [f.name in names for names in present]
            if all(has) or (any(has) and f.default is not None):
                self.fields.append(f)
        self.has_images = all("image_frames" in names for names in present)
        self.has_swapped_column = any("swapped_frames" in names for names in present)
        if any("image_frames" in names for names in present) and not self.has_images:
            raise DatasetError(f"{self.root / self.split}: some shards have camera frames and some do not")
        if self.has_images and self.image_shape is None:
            meta = self.shards[0].files()[0].schema_arrow.metadata or {}
            self.image_shape = tuple(json.loads(meta[b"images_shape"]))

    def __len__(self) -> int:
        return self.length

    def __getstate__(self):  # a worker's copy starts with an empty cache
        state = dict(self.__dict__)
        state["cache"] = ByteLRU(self.cache.capacity)
        state.pop("_columns", None)
        return state

    # -- one sample ---------------------------------------------------------------------------------------------
    def locate(self, i: int) -> tuple[int, int]:
        """(shard, row within it) of row i of the split (negative i counts from the end)."""
        if not -self.length <= i < self.length:
            raise IndexError(f"{self.root / self.split}: row {i} of {self.length}")
        i %= self.length
        k = bisect.bisect_right(self.starts, i) - 1
        return k, i - int(self.starts[k])

    def _group(self, kind: str, k: int, g: int):
        """Row group g of shard k's samples (``kind`` 0) or frames (1) file, converted and cached."""
        key = (kind, k, g)
        group = self.cache.get(key)
        if group is None:
            shard = self.shards[k]
            try:
                table = shard.files()[kind].read_row_group(g, use_threads=False)
            except (pa.ArrowException, OSError) as err:
                where = shard.frames_at if kind else shard.samples_at
                raise DatasetError(f"{where}: unreadable shard, row group {g} ({err})") from err
            if kind == 0:
                group = _table_columns(table, self.fields)
                size = sum(_nbytes(v) for v in group.values())
            else:
                group = (table.column("image").combine_chunks(), table.column("sequence_id").to_numpy(False),
                         table.column("frame").to_numpy(False))
                size = group[0].nbytes + _nbytes(group[1]) + group[2].nbytes
            self.cache.put(key, group, size)
        return group

    def _sample_group(self, k: int, g: int) -> dict:
        return self._group(0, k, g)

    def _frame_group(self, k: int, g: int) -> tuple[pa.Array, np.ndarray, np.ndarray]:
        return self._group(1, k, g)

    def _row(self, i: int) -> tuple[_Shard, int, dict, int]:
        """(shard, its index, the cached numeric row group holding row i, i's place in it)."""
        k, r = self.locate(i)
        shard = self.shards[k]
        shard.files()  # opened in this process: its row groups' first rows are known
        g = bisect.bisect_right(shard.sample_group_starts, r) - 1
        return shard, k, self._sample_group(k, g), r - shard.sample_group_starts[g]

    def _encoded(self, shard: _Shard, k: int, group: dict, j: int, name: str) -> list[bytes] | None:
        numbers, rows = (group.get(c) for c in FRAME_KEY_COLUMNS[name])
        if rows is None or rows[j, 0] < 0:
            return None
        sid, out = group["sequence_id"][j], []
        for number, row in zip(numbers[j], rows[j]):
            fg = bisect.bisect_right(shard.frame_group_starts, int(row)) - 1
            data, seqs, frames = self._frame_group(k, fg) if fg >= 0 else (None, None, None)
            at = int(row) - shard.frame_group_starts[fg] if fg >= 0 else -1
            if data is None or not 0 <= at < len(data) or seqs[at] != sid or int(frames[at]) != int(number):
                raise DatasetError(f"{shard.frames_at}: sample {group['sample_id'][j]!r} references frame "
                                   f"({sid!r}, {int(number)}), which is not in its frames file")
            out.append(data[at].as_py())
        return out

    def sample(self, i: int, decode: bool = True, frames: bool = True) -> dict:
        """Row i as a contract sample (numpy arrays, ids as str). ``decode`` False: the frames as encoded bytes
        (``images_encoded``, ``images_swapped_encoded``: five bytes objects each), for decoding elsewhere;
        ``frames`` False: no frames at all (nothing of the frames files is read)."""
        shard, k, group, j = self._row(i)
        out = {"sample_id": str(group["sample_id"][j]), "sequence_id": str(group["sequence_id"][j])}
        for f in self.fields:
            out[f.name] = group[f.name][j]
        if self.has_images and frames:
            for name in FRAME_KEY_COLUMNS:
                encoded = self._encoded(shard, k, group, j, name)
                if encoded is not None:
                    out[name if decode else f"{name}_encoded"] = (self._decode(encoded, out["sample_id"], name)
                                                                  if decode else encoded)
        return out

    def _decode(self, encoded: list[bytes], sample_id: str, name: str) -> np.ndarray:
        _, _, height, width = self.image_shape
        tune_allocator()
        frames = np.empty((len(encoded), 3, height, width), np.uint8)
        for slot, data in enumerate(encoded):
            try:
                self.codec.decode(data, height, width, out=frames[slot])
            except FrameDecodeError as err:
                raise DatasetError(f"{self.root / self.split}: sample {sample_id!r}, {name}[{slot}]: corrupt or "
                                   f"truncated frame ({err})") from err
        return frames

    # -- whole-split views (numeric columns only) -------------------------------------------------------------
    def _read_column(self, names: list[str]) -> dict[str, np.ndarray]:
        parts: dict[str, list] = {n: [] for n in names}
        for shard in self.shards:
            samples_file, _ = shard.files()
            table = _read(shard, [n for n in names if n in samples_file.schema_arrow.names])
            cols = _table_columns(table, [f for f in self.fields if f.name in names], rows=shard.rows)
            for n in names:
                parts[n].append(cols[n])
        return {n: np.concatenate(v) for n, v in parts.items()}

    @property
    def columns(self) -> dict[str, np.ndarray]:
        """Every numeric field of the split as one array (leading dimension: rows). Read once, then kept."""
        if getattr(self, "_columns", None) is None:
            self._columns = self._read_column([f.name for f in self.fields])
        return self._columns

    @property
    def sample_ids(self) -> np.ndarray:
        return self._ids("sample_id")

    @property
    def sequence_ids(self) -> np.ndarray:
        return self._ids("sequence_id")

    def _ids(self, name: str) -> np.ndarray:
        cached = self.__dict__.get(f"_{name}")
        if cached is None:
            cached = np.concatenate([_read(shard, [name]).column(name).to_numpy(False)
                                     for shard in self.shards]).astype(object)
            self.__dict__[f"_{name}"] = cached
        return cached

    def has_swapped(self) -> np.ndarray:
        """(rows,) bool: which samples carry counterfactual frames."""
        if not self.has_swapped_column:
            return np.zeros(self.length, dtype=bool)
        parts = []
        for shard in self.shards:
            samples_file, _ = shard.files()
            if "swapped_frames" not in samples_file.schema_arrow.names:
                parts.append(np.zeros(shard.rows, dtype=bool))
                continue
            col = _read(shard, ["swapped_frames"]).column("swapped_frames")
            parts.append(~np.asarray(col.is_null().to_numpy(zero_copy_only=False), dtype=bool))
        return np.concatenate(parts)

    @property
    def swapped_frames(self) -> int:
        """How many samples carry counterfactual (light-swapped) frames."""
        return int(self.has_swapped().sum())

    def sequence_index(self) -> dict[str, list[int]]:
        """Row indices of each sequence."""
        index: dict[str, list[int]] = {}
        for i, sid in enumerate(self.sequence_ids):
            index.setdefault(str(sid), []).append(i)
        return index


def _read(shard: _Shard, columns: list[str]) -> pa.Table:
    """Some columns of a shard's samples file, whole; DatasetError naming it when unreadable."""
    try:
        return shard.files()[0].read(columns=columns)
    except (pa.ArrowException, OSError) as err:
        raise DatasetError(f"{shard.samples_at}: unreadable shard ({err})") from err


def _nbytes(value) -> int:
    """What a cached column holds: its buffer, plus the strings of an object array of ids."""
    if isinstance(value, np.ndarray) and value.dtype == object:
        return value.nbytes + sum(len(v) + 49 for v in value)
    return value.nbytes


def _table_columns(table: pa.Table, fields, rows: int | None = None) -> dict:
    """numpy columns of a samples table: ids (object arrays), the contract fields in ``fields`` (shaped, with
    the field's default where the table lacks it), and the frame key columns ((n, 5) int32, -1 where a sample
    has none)."""
    n = table.num_rows if rows is None else rows
    out: dict = {}
    for name in ("sample_id", "sequence_id"):
        if name in table.column_names:
            out[name] = table.column(name).to_numpy(zero_copy_only=False)
    for f in fields:
        if f.name not in table.column_names:
            out[f.name] = np.broadcast_to(np.asarray(f.default, dtype=f.dtype), (n, *_shape(f.name))).copy()
            continue
        col = table.column(f.name).combine_chunks()
        if f.shape:
            values = col.values.to_numpy(zero_copy_only=False)
            out[f.name] = values.astype(f.dtype).reshape(len(col), *_shape(f.name))
        else:
            out[f.name] = col.to_numpy(zero_copy_only=False).astype(f.dtype)
    for columns in FRAME_KEY_COLUMNS.values():
        for name in columns:
            if name in table.column_names:
                col = table.column(name).combine_chunks()
                size = col.type.list_size  # .values keeps the slots of null lists, which .flatten() drops
                keys = col.values.slice(col.offset * size, len(col) * size).fill_null(-1)  # Parquet nulls them
                keys = keys.to_numpy(zero_copy_only=False)
                keys = keys.astype(np.int32).reshape(len(col), size)
                keys[~np.asarray(col.is_valid().to_numpy(zero_copy_only=False), dtype=bool)] = -1
                out[name] = keys
    return out


def _shape(name: str) -> tuple[int, ...]:
    return tuple(int(d) for d in FIELDS_BY_NAME[name].shape)


__all__ = ["SplitData", "DatasetError", "StorageError", "DEFAULT_CACHE_BYTES"]
