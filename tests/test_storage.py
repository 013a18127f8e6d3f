"""Dataset locations: local paths and URIs, joined, resolved and written atomically."""

from __future__ import annotations

import os

import pyarrow.fs as pafs
import pytest

from redlight.data.storage import Location, StorageError, is_uri


def test_joining_keeps_a_uris_options_and_names_the_last_part():
    loc = Location.of("s3://bucket/data/?endpoint_override=localhost:9000&scheme=http")
    shard = loc / "train" / "shard-00000.parquet"
    assert shard.uri == "s3://bucket/data/train/shard-00000.parquet?endpoint_override=localhost:9000&scheme=http"
    assert shard.name == "shard-00000.parquet" and not shard.is_local
    assert Location.of("/tmp/a?b").name == "a?b"  # a local path may hold a '?'
    assert is_uri("gs://b/x") and not is_uri("relative/path")


def test_file_uris_resolve_to_local_paths_with_percent_decoding(tmp_path):
    folder = tmp_path / "my data"
    loc = Location.of(f"file://{folder.as_posix().replace(' ', '%20')}")
    fs, path = loc.resolve()
    assert isinstance(fs, pafs.LocalFileSystem) and path == str(folder) and loc.is_local
    (loc / "x.json").write_json({"a": 1})
    assert (folder / "x.json").is_file() and Location.of(f"file://localhost{folder}/x.json").is_file()
    with pytest.raises(StorageError, match="no host other than localhost"):
        Location.of("file://elsewhere/tmp/x").resolve()
    with pytest.raises(StorageError, match="takes no '\\?' or '#' part"):
        Location.of("file:///tmp/x?y").resolve()


def test_a_local_write_that_fails_leaves_neither_the_file_nor_a_temporary(tmp_path):
    target = Location.of(tmp_path / "f.bin")
    with pytest.raises(RuntimeError), target.atomic_output() as out:
        out.write(b"partial")
        raise RuntimeError("interrupted")
    assert os.listdir(tmp_path) == []
    target.write_bytes(b"whole")
    assert (tmp_path / "f.bin").read_bytes() == b"whole" and os.listdir(tmp_path) == ["f.bin"]


def test_a_missing_local_file_is_named(tmp_path):
    with pytest.raises(StorageError, match=f"{tmp_path}/nope.json: no such file"):
        Location.of(tmp_path / "nope.json").read_bytes()
