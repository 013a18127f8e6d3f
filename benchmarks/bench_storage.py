"""Data at fleet scale: the on-disk format and the streaming loader, measured on photographs at 480x960.

- bytes per sample, format v2 (five raw frames a row under zlib) against v3 (each frame once, JPEG q95 4:2:0),
  at frame strides 1, 4 and 10 (targets: v3 <= 1/10 of v2 at stride 1, <= 1/5 at stride 10), and the PSNR
  of q95 against the eight originals (target >= 40 dB);
- samples/s one core decodes, v3 JPEG against v2 zlib, in random order (target: v3 >= 25);
- peak RSS of a full pass of the train loader over a split and over one 8 times larger, both larger than
  the loader's cache (target <= 1.2x), v3 against v2's load-everything reader;
- the time to the first batch from a local S3 server (moto) against local disk;
- the tiny model's training step with the main job's loader (batch 32, one worker) on v3 against v2, the
  same samples (target <= 1.05x), in alternating rounds.

Frames are "drives" into scikit-image's photographs (``photographs.py``): each step zooms a little further
in, so every frame differs from the last, as a moving camera's do."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from common import ROOT, write_result
from legacy_v2 import V2Split, write_v2_shard
from photographs import HEIGHT, WIDTH, drive, photographs, psnr

STRIDES = (1, 4, 10)
PER_SEQUENCE = 32


def photo_samples(stride: int, sequences: int, per_sequence: int = PER_SEQUENCE, first_photo: int = 0):
    """Contract samples whose five frames (0.4 s apart, oldest first) come from a drive into a photograph,
    one drive per sequence, a sample every ``stride`` steps; the numeric fields from the synthetic world."""
    from redlight.data.synthetic.generate import make_samples
    from redlight.data.synthetic.world import WorldConfig

    numeric = [s for i in range(4) for s in make_samples(0, i, WorldConfig(render_images=False))]
    out = []
    for q in range(sequences):
        t0s = [16 + k * stride for k in range(per_sequence)]
        frames = drive(first_photo + q, [t - 4 * j for t in t0s for j in range(5)])
        for k, t0 in enumerate(t0s):
            s = dict(numeric[(q * per_sequence + k) % len(numeric)])
            s["sequence_id"] = f"photo-{first_photo + q}"
            s["sample_id"] = f"photo-{first_photo + q}-t{t0:04d}"
            s["images"] = np.stack([frames[t0 - 4 * j] for j in range(4, -1, -1)])
            out.append(s)
    return out


def write_v3(root: Path, samples, codec) -> int:
    from redlight.data.shards import stored_bytes, write_manifest, write_split

    entry = write_split(root, "train", samples, codec=codec)
    write_manifest(root, {"train": entry}, None, codec)
    return stored_bytes(entry)


def storage(tmp: Path, codec) -> dict:
    out = {}
    for stride in STRIDES:
        samples = photo_samples(stride, sequences=2)
        v2 = write_v2_shard(tmp / f"v2-{stride}" / "train" / "shard-00000.parquet", samples) / len(samples)
        v3 = write_v3(tmp / f"v3-{stride}", samples, codec) / len(samples)
        out[f"stride_{stride}"] = {"v2_bytes_per_sample": round(v2), "v3_bytes_per_sample": round(v3),
                                   "v3_over_v2": round(v3 / v2, 4)}
    originals = photographs()
    values = [psnr(f, codec.decode(codec.encode(f), HEIGHT, WIDTH)) for f in originals]
    out["psnr_q95_db"] = {"mean": round(float(np.mean(values)), 2), "min": round(float(np.min(values)), 2),
                          "per_photo": [round(v, 2) for v in values]}
    return out


def decode_rate(tmp: Path) -> dict:
    """Samples/s of one core decoding in random order: in this process, and in one DataLoader worker (batch 8,
    collated there, as training reads), v3 JPEG against v2 zlib."""
    from torch.utils.data import DataLoader

    from redlight.data.datamodule import FrameDataset
    from redlight.data.schema import collate
    from redlight.data.split import SplitData

    v3 = SplitData(tmp / "v3-4", "train", cache_bytes=8 * 2**20)
    v2 = V2Split([tmp / "v2-4" / "train" / "shard-00000.parquet"])
    order = np.random.default_rng(0).permutation(len(v3)).tolist()
    rates = {}
    for name, get in (("v3_jpeg", lambda i: v3.sample(int(i))), ("v2_zlib", lambda i: v2[int(i)])):
        get(order[0])
        t = time.perf_counter()
        for i in order:
            get(i)
        rates[f"{name}_in_process"] = len(order) / (time.perf_counter() - t)
    for name, dataset in (("v3_jpeg", FrameDataset(v3)), ("v2_zlib", v2)):
        loader = DataLoader(dataset, sampler=order, batch_size=8, num_workers=1, collate_fn=collate)
        t = time.perf_counter()
        n = sum(len(b["sample_id"]) for b in loader)
        rates[f"{name}_one_worker"] = n / (time.perf_counter() - t)
    return {"samples_per_s_one_core": {k: round(v, 1) for k, v in rates.items()},
            "v3_over_v2_one_worker": round(rates["v3_jpeg_one_worker"] / rates["v2_zlib_one_worker"], 3)}


RSS_SCRIPT = """
import sys
sys.path.insert(0, {bench!r})
from torch.utils.data import DataLoader
kind, path = sys.argv[1], sys.argv[2]
if kind == "v3":
    from redlight.data.datamodule import DrivingDataModule
    loader = DrivingDataModule(path, batch_size=8, num_workers=0, cache_mib=16).train_dataloader()
else:
    from pathlib import Path
    from legacy_v2 import V2Split
    from redlight.data.schema import collate
    loader = DataLoader(V2Split(sorted(Path(path).glob("*.parquet"))), batch_size=8, collate_fn=collate)
n = sum(len(b["sample_id"]) for b in loader)
# VmHWM, not ru_maxrss: Linux keeps ru_maxrss across exec, so a child would report its parent's peak.
hwm = [line for line in open("/proc/self/status") if line.startswith("VmHWM")][0].split()[1]
print(n, int(hwm) / 1024.0)
"""


def _rss_split(tmp: Path, factor: int, codec, small: list[dict]) -> None:
    """A v3 split of ``factor`` times ``small``'s sequences (new drives into other photographs, so new frames),
    and a v2 split of as many rows."""
    from redlight.data.shards import write_manifest, write_split

    def samples():
        yield from small
        for copy in range(1, factor):
            yield from photo_samples(4, sequences=16, per_sequence=8, first_photo=copy)

    root = tmp / f"rss-{factor}"
    entry = write_split(root, "train", samples(), codec=codec, shard_size=64)
    write_manifest(root, {"train": entry}, None, codec)
    # v2's reader holds every row it has, whatever they hold: the small split's shard, ``factor`` times.
    first = tmp / "rss-v2-1" / "shard-00000.parquet"
    if not first.is_file():
        write_v2_shard(first, small)
    for copy in range(factor):
        target = tmp / f"rss-v2-{factor}" / f"shard-{copy:05d}.parquet"
        target.parent.mkdir(parents=True, exist_ok=True)
        if target != first:
            shutil.copyfile(first, target)


def peak_rss(tmp: Path, codec) -> dict:
    """A full pass over a split and over one 8x larger (16 vs 128 sequences of 8 samples at stride 4)."""
    out = {}
    small = photo_samples(4, sequences=16, per_sequence=8)
    for factor in (1, 8):
        _rss_split(tmp, factor, codec, small)
        for kind, path in (("v3", tmp / f"rss-{factor}"), ("v2", tmp / f"rss-v2-{factor}")):
            result = subprocess.run([sys.executable, "-c", RSS_SCRIPT.format(bench=str(ROOT / "benchmarks")), kind,
                                     str(path)], capture_output=True, text=True, check=True, cwd=ROOT)
            n, rss = result.stdout.split()
            out[f"{kind}_x{factor}"] = {"samples": int(n), "peak_rss_mib": round(float(rss), 1)}
    for kind in ("v3", "v2"):
        out[f"{kind}_x8_over_x1"] = round(out[f"{kind}_x8"]["peak_rss_mib"] / out[f"{kind}_x1"]["peak_rss_mib"], 3)
    from redlight.data.shards import stored_bytes

    manifest = json.loads((tmp / "rss-8" / "manifest.json").read_text())
    out["v3_x8_encoded_mib"] = round(stored_bytes(manifest["splits"]["train"]) / 2**20, 1)
    out["loader_cache_mib"] = 16
    return out


def first_batch(tmp: Path) -> dict:
    """Seconds from opening the dataset to the first training batch, local disk against moto's S3 server."""
    try:
        from moto.server import ThreadedMotoServer
    except ImportError:
        return {"skipped": "moto[server] is not installed"}
    import boto3
    import pyarrow.fs as pafs

    from redlight.data.datamodule import DrivingDataModule
    from redlight.data.storage import Location

    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    saved = dict(os.environ)
    os.environ.update(AWS_ACCESS_KEY_ID="bench", AWS_SECRET_ACCESS_KEY="bench", AWS_DEFAULT_REGION="us-east-1",
                      AWS_ENDPOINT_URL=f"http://{host}:{port}", AWS_EC2_METADATA_DISABLED="true")
    try:
        boto3.client("s3").create_bucket(Bucket="redlight-bench")
        uri = "s3://redlight-bench/v3-4"
        fs, path = Location.of(uri).resolve()
        pafs.copy_files(str(tmp / "v3-4"), path, source_filesystem=pafs.LocalFileSystem(), destination_filesystem=fs)
        times = {"local": [], "s3": []}
        for _ in range(3):
            for name, where in (("local", str(tmp / "v3-4")), ("s3", uri)):
                t = time.perf_counter()
                next(iter(DrivingDataModule(where, batch_size=8, num_workers=0).train_dataloader()))
                times[name].append(time.perf_counter() - t)
        med = {k: statistics.median(v) for k, v in times.items()}
        return {"seconds": {k: round(v, 3) for k, v in med.items()},
                "s3_over_local": round(med["s3"] / med["local"], 2)}
    finally:
        os.environ.clear()
        os.environ.update(saved)
        server.stop()


def step_ratio(tmp: Path, steps: int = 600, rounds: int = 1) -> dict:
    """The tiny Full model's training step fed by the main job's loader (batch 32, one worker, the default
    cache), v3 against v2 on the same samples: the main job's own training split (generated into its cache,
    ``data/synthetic``, if missing) and its 600 steps, so the v3 cache's first reads (the split's row groups,
    once each) count as they do in the job."""
    import torch
    from bench_train import _step_fn
    from torch.utils.data import DataLoader

    from redlight.data.datamodule import DrivingDataModule, SyntheticDataModule
    from redlight.data.schema import collate
    from redlight.data.split import SplitData

    synthetic = SyntheticDataModule(cache_dir=str(ROOT / "data" / "synthetic"))
    synthetic.prepare_data()
    path = synthetic.dataset_path()
    data = SplitData(path, "train")
    v2_path = tmp / "step-v2" / "shard-00000.parquet"
    write_v2_shard(v2_path, [data.sample(i) for i in range(len(data))])
    v2 = V2Split([v2_path])
    torch.set_num_threads(max(1, (os.cpu_count() or 2)))

    def run(loader) -> float:
        feed = [None]
        step = _step_fn(True, feed)
        batches = (b for _ in iter(int, 1) for b in loader)  # epoch after epoch
        for _ in range(3):
            feed[0] = next(batches)
            step()
        t = time.perf_counter()
        for _ in range(steps):
            feed[0] = next(batches)
            step()
        return (time.perf_counter() - t) / steps

    times = {"v2": [], "v3": []}
    for _ in range(rounds):
        for name in ("v2", "v3"):
            if name == "v3":
                loader = DrivingDataModule(str(path), batch_size=32, num_workers=1).train_dataloader()
            else:
                sampler = DrivingDataModule(str(path), batch_size=32, num_workers=1).train_dataloader().batch_sampler
                loader = DataLoader(v2, batch_sampler=sampler, num_workers=1, collate_fn=collate,
                                    persistent_workers=True)
            times[name].append(run(loader))
    med = {k: statistics.median(v) for k, v in times.items()}
    return {"step_ms": {k: round(1000 * v, 1) for k, v in med.items()}, "v3_over_v2": round(med["v3"] / med["v2"], 3),
            "steps_per_round": steps, "rounds": rounds}


PARTS = ("storage", "decode", "peak_rss", "first_batch", "train_step")


def main(parts: tuple[str, ...] = PARTS) -> dict:
    """Run the chosen parts (decode and first_batch read the stride-4 split that storage writes)."""
    from redlight.data.codecs import FrameCodec

    codec = FrameCodec("jpeg", 95, "4:2:0")
    tmp = Path(tempfile.mkdtemp())
    try:
        result = {"image_size": [HEIGHT, WIDTH], "codec": codec.manifest()}
        if {"storage", "decode", "first_batch"} & set(parts):
            result["storage"] = storage(tmp, codec)
        if "decode" in parts:
            result["decode"] = decode_rate(tmp)
        if "peak_rss" in parts:
            result["peak_rss"] = peak_rss(tmp, codec)
        if "first_batch" in parts:
            result["first_batch"] = first_batch(tmp)
        if "train_step" in parts:
            result["train_step"] = step_ratio(tmp)
        result["cpu"] = _cpu()
        return write_result("storage" if set(parts) == set(PARTS) else "storage_" + "_".join(parts), result)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--parts", nargs="+", choices=PARTS, default=list(PARTS), help="what to measure")
    main(tuple(parser.parse_args().parts))
