"""The streaming readers we could have used, measured on the same v3 split (photographs at 480x960, JPEG q95):
redlight's own ``SplitData`` (pyarrow row groups and a bounded cache), Hugging Face ``datasets`` (Parquet
converted to its memory-mapped Arrow cache) and LitData (its ``ParquetLoader`` over the Parquet as it is).

Each reads the split's samples in one random order (the step-indexed sampler's access pattern), joins each to
its five frames and decodes them: samples/s on one core, the time to the first sample (with any conversion
or indexing the library needs first), the extra disk it writes, and the process's peak RSS. A library that
is not installed is reported as such; ``make bench`` does not install them (``pip install datasets litdata``).
MosaicML ``streaming`` is not measured: it reads only its own MDS shards, a second copy of every dataset."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from common import ROOT, write_result

SCRIPT = r"""
import io, json, os, shutil, sys, time
sys.path.insert(0, {bench!r})
import numpy as np
kind, root, work = sys.argv[1], sys.argv[2], sys.argv[3]
from redlight.data.codecs import FrameCodec
codec = FrameCodec("jpeg")
H, W = 480, 960
order = np.random.default_rng(0).permutation(int(sys.argv[4]))
def joined(samples, frames, i):
    # sample i's five frames through its image_rows, decoded as SplitData decodes: into one array
    out = np.empty((5, 3, H, W), np.uint8)
    for k, r in enumerate(samples[int(i)]["image_rows"]):
        codec.decode(frames[int(r)]["image"], H, W, out=out[k])
    return out
import redlight.data.split  # every library's imports before the clock starts
if kind == "hf_datasets":
    import datasets
if kind == "litdata":
    import litdata
t0 = time.perf_counter()
if kind == "redlight":
    from redlight.data.split import SplitData
    data = SplitData(root, "train", cache_bytes=32 * 2**20)
    get = lambda i: data.sample(int(i))["images"]
elif kind == "hf_datasets":
    import datasets
    datasets.disable_progress_bars()
    split = os.path.join(root, "train")
    samples = datasets.Dataset.from_parquet(os.path.join(split, "shard-*.parquet"), cache_dir=work)
    frames = datasets.Dataset.from_parquet(os.path.join(split, "frames-*.parquet"), cache_dir=work)
    samples = samples.with_format("numpy", columns=["image_rows"])
    get = lambda i: joined(samples, frames, i)
elif kind == "litdata":
    import litdata
    from litdata.streaming.item_loader import ParquetLoader
    split = os.path.join(root, "train")
    for name in ("shard", "frames"):
        folder = os.path.join(work, name)
        os.makedirs(folder, exist_ok=True)
        for f in sorted(os.listdir(split)):
            if f.startswith(name + "-"):
                os.symlink(os.path.join(split, f), os.path.join(folder, f))
        litdata.index_parquet_dataset(folder)
    samples = litdata.StreamingDataset(os.path.join(work, "shard"), item_loader=ParquetLoader())
    frames = litdata.StreamingDataset(os.path.join(work, "frames"), item_loader=ParquetLoader())
    get = lambda i: joined(samples, frames, i)
first = get(order[0])
t_first = time.perf_counter() - t0
t = time.perf_counter()
for i in order:
    get(i)
rate = len(order) / (time.perf_counter() - t)
print(json.dumps({{"samples_per_s_one_core": round(rate, 1), "first_sample_s": round(t_first, 3),
                  "peak_rss_mib": round(int([l for l in open("/proc/self/status")
                                             if l.startswith("VmHWM")][0].split()[1]) / 1024.0, 1),
                  "shape": list(first.shape)}}))
"""


def main() -> dict:
    from bench_storage import photo_samples, write_v3

    from redlight.data.codecs import FrameCodec

    tmp = Path(tempfile.mkdtemp())
    try:
        samples = photo_samples(4, sequences=8, per_sequence=32)
        write_v3(tmp / "split", samples, FrameCodec("jpeg"))  # one shard: the libraries read a row's frames by row
        out = {"samples": len(samples)}
        for kind, module in (("redlight", None), ("hf_datasets", "datasets"), ("litdata", "litdata")):
            if module and subprocess.run([sys.executable, "-c", f"import {module}"], capture_output=True).returncode:
                out[kind] = "not installed"
                continue
            work = tmp / f"work-{kind}"
            work.mkdir()
            result = subprocess.run([sys.executable, "-c", SCRIPT.format(bench=str(ROOT / "benchmarks")), kind,
                                     str(tmp / "split"), str(work), str(len(samples))],
                                    capture_output=True, text=True, cwd=ROOT)
            if result.returncode:
                out[kind] = {"error": result.stderr.strip().splitlines()[-1][:300]}
                continue
            out[kind] = json.loads(result.stdout.strip().splitlines()[-1])
            out[kind]["extra_disk_mib"] = round(sum(p.stat().st_size for p in work.rglob("*") if p.is_file()
                                                    and not p.is_symlink()) / 2**20, 1)
        return write_result("streaming_libraries", out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
