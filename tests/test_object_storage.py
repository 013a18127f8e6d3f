"""Datasets in object storage, against a real S3 API: moto's standalone server on a loopback port.

A dataset is uploaded to (or written straight into) a bucket; fit, test, ``data stats`` and both converters
read or write it there, and give what they give on local disk."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import lightning as L
import numpy as np
import pyarrow.fs as pafs
import pytest

from redlight.data.datamodule import DrivingDataModule
from redlight.data.shards import DatasetError, read_manifest
from redlight.data.split import SplitData
from redlight.data.storage import Location, StorageError
from redlight.module import RedLightModule

moto_server = pytest.importorskip("moto.server", reason="moto[server] is a dev dependency (make test installs it)")
BUCKET = "redlight-test"
SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "scenarionet-womd"


@pytest.fixture(scope="module")
def endpoint():
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    yield f"http://{host}:{port}"
    server.stop()


@pytest.fixture
def s3(endpoint, monkeypatch):
    """The AWS variables every client (pyarrow, boto3, a subprocess) reads; a fresh bucket per test."""
    import boto3

    env = {"AWS_ACCESS_KEY_ID": "test", "AWS_SECRET_ACCESS_KEY": "test", "AWS_DEFAULT_REGION": "us-east-1",
           "AWS_ENDPOINT_URL": endpoint, "AWS_EC2_METADATA_DISABLED": "true"}
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    client = boto3.client("s3")
    client.create_bucket(Bucket=BUCKET)
    yield f"s3://{BUCKET}"
    for page in client.get_paginator("list_objects_v2").paginate(Bucket=BUCKET):
        for item in page.get("Contents", []):
            client.delete_object(Bucket=BUCKET, Key=item["Key"])
    client.delete_bucket(Bucket=BUCKET)


def upload(local: Path, uri: str) -> str:
    fs, path = Location.of(uri).resolve()
    pafs.copy_files(str(local), path, source_filesystem=pafs.LocalFileSystem(), destination_filesystem=fs)
    return uri


class LossRecorder(L.Callback):
    def __init__(self):
        self.losses = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        self.losses.append(outputs["loss"].item())


def fit_losses(path, root, workers=0) -> tuple[list[float], dict]:
    L.seed_everything(0)
    recorder = LossRecorder()
    trainer = L.Trainer(max_steps=4, limit_val_batches=2, val_check_interval=4, logger=False, callbacks=[recorder],
                        enable_progress_bar=False, enable_checkpointing=False, use_distributed_sampler=False,
                        default_root_dir=root, enable_model_summary=False)
    data = DrivingDataModule(str(path), batch_size=4, num_workers=workers, eval_batch_size=16)
    module = RedLightModule()
    trainer.fit(module, datamodule=data)
    tested = trainer.test(module, datamodule=data, verbose=False)[0]
    return recorder.losses, tested


def test_fit_and_test_from_s3_equal_local_disk(tiny_dataset, s3, tmp_path):
    uri = upload(tiny_dataset, f"{s3}/tiny")
    local, local_test = fit_losses(tiny_dataset, tmp_path / "local")
    remote, remote_test = fit_losses(uri, tmp_path / "remote", workers=2)
    assert len(local) == 4 and remote == local
    assert remote_test.keys() == local_test.keys()
    assert all(remote_test[k] == local_test[k] or (np.isnan(remote_test[k]) and np.isnan(local_test[k]))
               for k in local_test)


def test_a_streamed_remote_split_gives_the_local_samples(tiny_dataset, s3):
    uri = upload(tiny_dataset, f"{s3}/tiny")
    local, remote = SplitData(tiny_dataset, "val"), SplitData(uri, "val", verify="full", cache_bytes=50_000)
    assert len(local) == len(remote) and remote.swapped_frames == local.swapped_frames > 0
    for i in np.random.default_rng(1).permutation(len(local))[:40]:
        a, b = local.sample(int(i)), remote.sample(int(i))
        assert all(np.array_equal(a[k], b[k]) if isinstance(a[k], np.ndarray) else a[k] == b[k] for k in a)


def test_a_remote_shard_whose_checksum_differs_is_named(tiny_dataset, s3):
    uri = upload(tiny_dataset, f"{s3}/tiny")
    shard = Location.of(uri) / "val" / "shard-00000.parquet"
    data = bytearray(shard.read_bytes())
    data[len(data) // 3] ^= 0xFF
    shard.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match=f"{uri}/val/shard-00000.parquet: shard is corrupt .*SHA-256"):
        SplitData(uri, "val", verify="full")
    shard.write_bytes(bytes(data[:-10]))
    with pytest.raises(DatasetError, match=f"{uri}/val/shard-00000.parquet: shard is corrupt or truncated"):
        SplitData(uri, "val")


def test_a_remote_write_that_fails_leaves_no_object(s3):
    target = Location.of(f"{s3}/half.bin")
    with pytest.raises(RuntimeError), target.atomic_output() as out:
        out.write(b"partial")
        raise RuntimeError("interrupted")
    assert not target.is_file() and Location.of(s3).listdir() == []


def test_a_missing_bucket_or_key_names_the_uri(s3):
    with pytest.raises(DatasetError, match="s3://no-such-bucket-x/data.*does not exist"):
        read_manifest("s3://no-such-bucket-x/data")
    with pytest.raises(DatasetError, match=f"{s3}/nothing-here.*does not exist"):
        SplitData(f"{s3}/nothing-here", "train")
    with pytest.raises(StorageError, match="s3://no-such-bucket-x/m.json: cannot write .*bucket"):
        Location.of("s3://no-such-bucket-x/m.json").write_json({})


def _redlight(*args, cwd):
    result = subprocess.run([sys.executable, "-m", "redlight", *args], capture_output=True, text=True,
                            timeout=600, cwd=cwd, env=dict(os.environ))
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result.stdout


def test_data_stats_and_verify_read_a_remote_dataset(tiny_dataset, s3, tmp_path):
    uri = upload(tiny_dataset, f"{s3}/tiny")
    remote = _redlight("data", "stats", uri, cwd=tmp_path)
    local = _redlight("data", "stats", str(tiny_dataset), cwd=tmp_path)
    assert remote == local and "Table 1" in remote
    assert "sizes and SHA-256 as listed" in _redlight("data", "verify", uri, cwd=tmp_path)


def test_convert_123d_writes_to_s3_the_dataset_it_writes_locally(s3, tmp_path):
    pytest.importorskip("py123d")
    from redlight.data.synthetic.export_123d import export_world
    from redlight.data.synthetic.world import WorldConfig

    export_world(tmp_path / "logs", 3, 0, WorldConfig())
    args = ["data", "convert-123d", "--src", str(tmp_path / "logs"), "--frame-stride", "20"]
    _redlight(*args, "--out", f"{s3}/c123", cwd=tmp_path)
    _redlight(*args, "--out", str(tmp_path / "c123"), cwd=tmp_path)
    _same_dataset(f"{s3}/c123", tmp_path / "c123")


@pytest.mark.skipif(not SHARED.is_dir(), reason="the shared WOMD scenes are absent (../shared/data)")
def test_convert_scenarionet_writes_to_s3_the_dataset_it_writes_locally(s3, tmp_path):
    args = ["data", "convert-scenarionet", "--src", str(SHARED)]
    _redlight(*args, "--out", f"{s3}/womd", cwd=tmp_path)
    _redlight(*args, "--out", str(tmp_path / "womd"), cwd=tmp_path)
    _same_dataset(f"{s3}/womd", tmp_path / "womd")


def _same_dataset(remote, local) -> None:
    """Every file the two manifests list is byte-identical (same SHA-256), and each split reads."""
    a, b = read_manifest(remote), read_manifest(local)
    assert a["splits"].keys() == b["splits"].keys()
    for split in a["splits"]:
        assert a["splits"][split]["shards"] == b["splits"][split]["shards"]
        assert len(SplitData(remote, split, verify="full")) == a["splits"][split]["frames"]


def test_evaluate_scores_predictions_on_a_remote_split_as_on_local_disk(tiny_dataset, s3, tmp_path):
    from redlight.evaluate import evaluate
    from redlight.metrics.bootstrap import BootstrapConfig

    uri = upload(tiny_dataset, f"{s3}/tiny")
    data = SplitData(tiny_dataset, "val")
    rng = np.random.default_rng(0)
    delta = data.columns["future_delta"] + rng.normal(0, 0.05, data.columns["future_delta"].shape).astype(np.float32)
    np.savez(tmp_path / "p.npz", sample_id=np.asarray(data.sample_ids, dtype=str), future_delta=delta)
    boot = BootstrapConfig(resamples=50, seed=0)
    local, remote = (evaluate(p, "val", tmp_path / "p.npz", bootstrap=boot) for p in (tiny_dataset, uri))
    # NaN (an empty slice) is not equal to itself; the JSON of the two results must be the same text.
    assert json.dumps(remote, sort_keys=True) == json.dumps(local, sort_keys=True) and len(local) > 10
