"""Read an offline W&B run file (``offline-run-*/run-*.wandb``) without a server.

The file is a LevelDB-style log of protobuf ``Record`` messages: a 7-byte header, then 32 KiB blocks of
chunks, each with a 7-byte header (CRC32, little-endian length, type FULL/FIRST/MIDDLE/LAST). Used by the
tests and by ``redlight report`` to check what a dashboard will show after ``wandb sync``.
"""

from __future__ import annotations

import struct
from pathlib import Path

from redlight.errors import ConfigError, InputNotFoundError

BLOCK = 32768
HEADER = 7
FULL, FIRST, MIDDLE, LAST = 1, 2, 3, 4


def read_records(path: str | Path) -> list:
    """All protobuf records of a run file, in order."""
    from wandb.proto import wandb_internal_pb2 as pb

    data = Path(path).read_bytes()
    if data[:4] != b":W&B":
        raise ConfigError(f"{path}: not a W&B run file")
    pos, pending, records = HEADER, b"", []
    while pos + HEADER <= len(data):
        left = BLOCK - pos % BLOCK
        if left < HEADER:
            pos += left
            continue
        _, length, kind = struct.unpack("<IHB", data[pos : pos + HEADER])
        pos += HEADER
        if kind == 0 and length == 0:
            pos += left - HEADER
            continue
        chunk, pos = data[pos : pos + length], pos + length
        if kind == FULL:
            pending, whole = b"", chunk
        elif kind == FIRST:
            pending, whole = chunk, None
        elif kind == MIDDLE:
            pending, whole = pending + chunk, None
        else:
            pending, whole = b"", pending + chunk
        if whole is not None:
            record = pb.Record()
            record.ParseFromString(whole)
            records.append(record)
    return records


def logged_keys(run_dir: str | Path) -> set[str]:
    """Every history and summary key logged in an offline run directory (media such as tables and images
    under their own key too)."""
    files = list(Path(run_dir).glob("run-*.wandb"))
    if not files:
        raise InputNotFoundError(f"{run_dir}: no run-*.wandb file")
    keys: set[str] = set()
    for record in read_records(files[0]):
        kind = record.WhichOneof("record_type")
        if kind == "history":
            items = record.history.item
        elif kind == "summary":
            items = record.summary.update
        else:
            continue
        for item in items:
            if item.key:
                keys.add(item.key)
            else:
                keys.add("/".join(item.nested_key))
                if item.nested_key[-1] == "_type":  # a media value (table, image): report its own key
                    keys.add("/".join(item.nested_key[:-1]))
    return keys


def run_config(run_dir: str | Path) -> dict:
    """The run's group, job type and tags as recorded in its run record."""
    files = list(Path(run_dir).glob("run-*.wandb"))
    for record in read_records(files[0]):
        if record.WhichOneof("record_type") == "run":
            run = record.run
            return {"group": run.run_group, "job_type": run.job_type, "tags": list(run.tags)}
    return {}
