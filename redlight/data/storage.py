"""Where a dataset lives: a local folder or an object-storage URI, behind one pyarrow filesystem.

Every dataset path the project takes (``fit``/``test``'s ``data.init_args.path``, ``evaluate``, ``data stats``,
the converters' ``--out``) may be a local path or a URI:

- ``s3://bucket/prefix`` (credentials, region and endpoint from the usual AWS variables: ``AWS_ACCESS_KEY_ID``,
  ``AWS_SECRET_ACCESS_KEY``, ``AWS_DEFAULT_REGION``, ``AWS_ENDPOINT_URL`` for a MinIO or other S3-compatible
  server; or as URI options, ``s3://bucket/prefix?endpoint_override=host:port&scheme=http``);
- ``gs://bucket/prefix`` (Google Cloud Storage, with the ambient credentials);
- ``file:///abs/path`` or a plain path;
- any other scheme fsspec knows (``az://``, ``hf://``, ...), when fsspec and that scheme's package are installed.

S3, GCS and local files use pyarrow's own filesystems (no dependency beyond pyarrow); other schemes go through
fsspec wrapped in pyarrow's ``FSSpecHandler``. A ``Location`` holds the URI, not the filesystem object, and
opens the filesystem lazily in each process: the DataLoader's workers fork after the parent has opened its own,
and a forked S3 client is not safe to reuse.

Writes are atomic: a local file goes to a temporary name beside it and is renamed into place; an object store
makes an object visible only once its upload completes, so a remote file is written to its final key directly
(a process killed mid-upload leaves no object). A write that fails with an exception deletes its key, since
pyarrow's output streams can only complete an upload, not abandon it; until then the partial object is listed
by no manifest, and readers trust only what the manifest, written last, lists.
"""

from __future__ import annotations

import hashlib
import json
import os
import posixpath
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import unquote, urlsplit

import pyarrow as pa
import pyarrow.fs as pafs

from redlight.atomic import atomic_path
from redlight.errors import RedlightError

PYARROW_SCHEMES = ("s3", "gs", "gcs", "file", "hdfs", "viewfs")


class StorageError(RedlightError, OSError):
    """A dataset location cannot be read or written; the message names the URI."""


def is_uri(path: str | Path) -> bool:
    """True for ``scheme://...`` (not for a plain local path)."""
    return "://" in str(path)


def _open_filesystem(uri: str) -> tuple[pafs.FileSystem, str]:
    """(filesystem, path inside it) for a URI, opened anew."""
    scheme = urlsplit(uri).scheme.lower()
    try:
        if scheme in PYARROW_SCHEMES:
            return pafs.FileSystem.from_uri(uri)
        import fsspec
        from pyarrow.fs import FSSpecHandler, PyFileSystem

        fs, path = fsspec.core.url_to_fs(uri)
        return PyFileSystem(FSSpecHandler(fs)), path
    except ImportError as err:
        raise StorageError(f"{uri}: scheme {scheme!r} needs fsspec and its {scheme} package ({err})") from err
    except (pa.ArrowException, ValueError, OSError) as err:
        raise StorageError(f"{uri}: cannot open this location ({err})") from err


_FILESYSTEMS: dict[tuple, tuple[pafs.FileSystem, str]] = {}
"""Per process and per (scheme, bucket, options): one filesystem object (one S3 client) for every file of a
dataset. Keyed by the process id, so a forked DataLoader worker opens its own."""


def _resolve(uri: str) -> tuple[pafs.FileSystem, str]:
    if not is_uri(uri):
        return pafs.LocalFileSystem(), os.path.abspath(uri)
    parts = urlsplit(uri)
    if parts.scheme.lower() == "file":
        if parts.netloc not in ("", "localhost"):
            raise StorageError(f"{uri}: a file:// URI names no host other than localhost")
        if parts.query or parts.fragment:
            raise StorageError(f"{uri}: a file:// URI takes no '?' or '#' part (percent-encode them in the path)")
        return pafs.LocalFileSystem(), unquote(parts.path)
    key = (os.getpid(), parts.scheme.lower(), parts.netloc, parts.query)
    root_uri = f"{parts.scheme}://{parts.netloc}" + (f"?{parts.query}" if parts.query else "")
    if key not in _FILESYSTEMS:
        _FILESYSTEMS[key] = _open_filesystem(root_uri)
    fs, root = _FILESYSTEMS[key]
    path = unquote(parts.path).strip("/")
    return fs, posixpath.join(root.rstrip("/"), path) if path else root.rstrip("/")


@dataclass(frozen=True)
class Location:
    """A folder of a dataset, local or remote: ``Location.of("s3://b/d") / "train" / "shard-00000.parquet"``."""

    uri: str
    """What the user gave, extended by ``/`` parts; shown in every error message."""

    @classmethod
    def of(cls, path: str | Path | Location) -> Location:
        if isinstance(path, Location):
            return path
        text = str(path)
        return cls(text.rstrip("/") if is_uri(text) and not text.endswith("://") else text)

    def __truediv__(self, part: str) -> Location:
        if is_uri(self.uri):
            base, sep, query = self.uri.partition("?")
            return Location(posixpath.join(base, part) + (sep + query if sep else ""))
        return Location(os.path.join(self.uri, part))

    def __str__(self) -> str:
        return self.uri

    @property
    def name(self) -> str:
        path = self.uri.partition("?")[0] if is_uri(self.uri) else self.uri
        return posixpath.basename(path.rstrip("/"))

    @property
    def is_local(self) -> bool:
        return not is_uri(self.uri) or urlsplit(self.uri).scheme.lower() == "file"

    def local_path(self) -> Path:
        """The local path (only for a local location)."""
        return Path(self.resolve()[1])

    def resolve(self) -> tuple[pafs.FileSystem, str]:
        """(filesystem, path inside it); the filesystem is opened once per process and bucket."""
        return _resolve(self.uri)

    # -- queries ---------------------------------------------------------------------------------------------
    def info(self) -> pafs.FileInfo:
        fs, path = self.resolve()
        try:
            return fs.get_file_info(path)
        except (pa.ArrowException, OSError) as err:
            raise StorageError(f"{self}: cannot read ({err})") from err

    def is_file(self) -> bool:
        return self.info().type == pafs.FileType.File

    def is_dir(self) -> bool:
        info = self.info()
        if info.type == pafs.FileType.Directory:
            return True
        # An object store has no directories: a prefix exists when something lies under it.
        return not self.is_local and info.type == pafs.FileType.NotFound and bool(self.listdir())

    def listdir(self) -> list[str]:
        """Names directly under this folder ([] if none)."""
        fs, path = self.resolve()
        try:
            infos = fs.get_file_info(pafs.FileSelector(path, allow_not_found=True))
        except (pa.ArrowException, OSError):
            return []
        return sorted(posixpath.basename(i.path.rstrip("/")) for i in infos)

    # -- reading -----------------------------------------------------------------------------------------------
    def open_input(self):
        """A random-access pyarrow file. Raises StorageError naming the URI when missing or unreadable."""
        fs, path = self.resolve()
        try:
            return fs.open_input_file(path)
        except FileNotFoundError as err:
            raise StorageError(f"{self}: no such file (or its bucket does not exist)") from err
        except (pa.ArrowException, OSError) as err:
            raise StorageError(f"{self}: cannot open ({err})") from err

    def read_bytes(self) -> bytes:
        with self.open_input() as fh:
            return fh.read()

    def sha256(self) -> str:
        h = hashlib.sha256()
        with self.open_input() as fh:
            while chunk := fh.read(1 << 22):
                h.update(chunk)
        return h.hexdigest()

    # -- writing -----------------------------------------------------------------------------------------------
    def mkdir(self) -> None:
        fs, path = self.resolve()
        try:
            fs.create_dir(path, recursive=True)
        except (pa.ArrowException, OSError) as err:
            raise StorageError(f"{self}: cannot create ({err})") from err

    @contextmanager
    def atomic_output(self) -> Iterator:
        """A pyarrow output stream; the file appears whole, on success only."""
        fs, path = self.resolve()
        if self.is_local:
            with atomic_path(path) as tmp, pa.OSFile(str(tmp), "wb") as out:
                yield out
            return
        try:
            stream = fs.open_output_stream(path)
        except (pa.ArrowException, OSError) as err:
            raise StorageError(f"{self}: cannot write ({err}); does the bucket exist?") from err
        try:
            yield stream
        except BaseException:
            _abandon(stream, fs, path)
            raise
        try:
            stream.close()
        except (pa.ArrowException, OSError) as err:
            raise StorageError(f"{self}: upload failed ({err}); does the bucket exist?") from err

    def write_bytes(self, data: bytes) -> None:
        with self.atomic_output() as out:
            out.write(data)

    def write_json(self, obj) -> None:
        self.write_bytes((json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())

    def delete(self) -> None:
        """Remove this file if present."""
        fs, path = self.resolve()
        try:
            if fs.get_file_info(path).type == pafs.FileType.File:
                fs.delete_file(path)
        except (pa.ArrowException, OSError) as err:
            raise StorageError(f"{self}: cannot delete ({err})") from err

    def delete_tree(self) -> None:
        """Remove this folder and everything below it, if present."""
        fs, path = self.resolve()
        try:
            if fs.get_file_info(path).type == pafs.FileType.Directory:
                fs.delete_dir(path)
        except (pa.ArrowException, OSError) as err:
            raise StorageError(f"{self}: cannot delete ({err})") from err

    def delete_temporaries(self) -> None:
        """Remove leftover temporary files of interrupted local writes below this folder."""
        if self.is_local and os.path.isdir(self.local_path()):
            for tmp in self.local_path().glob("**/.*.tmp*"):
                tmp.unlink(missing_ok=True)


def _abandon(stream, fs: pafs.FileSystem, path: str) -> None:
    """Give up a failed remote write: close the stream (pyarrow's only way to end an upload) and delete
    whatever that made visible."""
    try:
        stream.close()
        fs.delete_file(path)
    except Exception as err:  # noqa: BLE001 (already failing: keep the original error, but say what is left)
        import warnings

        warnings.warn(f"{path}: a failed write left a partial object that could not be deleted ({err}); no "
                      "manifest lists it", RuntimeWarning, stacklevel=3)
