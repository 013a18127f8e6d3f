"""Report generation: 18 runs (the 2x2 with its bounds, three seeds, with the paired verdicts and the
hierarchical bootstrap) vs the single-seed report of 6 runs, on run folders with realistic metric sizes
(1,500 test sequences per run, every reported key)."""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml
from common import write_result

CONDITIONS = {"blind": ({"vision": {"enabled": False}, "aux": {"tl": False, "sl": False}}, []),
              "baseline": ({"aux": {"tl": False, "sl": False}}, []),
              "br": ({"aux": {"tl": False, "sl": False}}, ["dccl", "accl"]),
              "aux": ({"aux": {"tl": True, "sl": True}}, []),
              "full": ({"aux": {"tl": True, "sl": True}}, ["dccl", "accl"]),
              "oracle": ({"aux": {"tl": False, "sl": False}, "oracle": {"enabled": True}}, [])}


def fake_sweep(root: Path, seeds: list[int], sequences: int = 1500, keys: int = 160) -> Path:
    rng = np.random.default_rng(0)
    names = [f"test/metric_{k}" for k in range(keys - 7)] + [
        "test/rule/red_overshoot", "test/tl/ade@3s", "test/nontl/ade@3s", "test/rule/green_false_stop",
        "test/probe/travel_delta@5s", "test/rule/decision/red_overshoot", "test/rule/red_wait_creep"]
    for name, (vla, weighters) in CONDITIONS.items():
        for seed in seeds:
            folder = root / f"{name}-seed{seed}"
            folder.mkdir(parents=True)
            counts = rng.integers(0, 8, size=(sequences, len(names))).astype(np.float64)
            sums = counts * rng.random((sequences, len(names)))
            np.savez(folder / "metrics_sequences.npz", groups=np.arange(sequences), keys=np.array(names), sums=sums,
                     counts=counts, higher_is_better=np.zeros(len(names), bool))
            means = sums.sum(0) / counts.sum(0)
            (folder / "metrics.json").write_text(json.dumps({k: {"value": float(m), "n": 100, "ci95": [m, m]}
                                                             for k, m in zip(names, means)}))
            (folder / "run.json").write_text(json.dumps({"status": "finished"}))
            (folder / "config.yaml").write_text(yaml.safe_dump({"seed_everything": seed, "model": {
                "vla": vla, "loss": {"reweighting": {"weighters": weighters}}}}))
    return root


def main() -> dict:
    from redlight.report.build import build_report

    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for label, seeds in (("one_seed_6_runs", [0]), ("three_seeds_18_runs", [0, 1, 2])):
            root = fake_sweep(Path(tmp) / label, seeds)
            t = time.perf_counter()
            build_report(root)
            out[f"{label}_s"] = round(time.perf_counter() - t, 2)
    out["ratio_18_vs_6"] = round(out["three_seeds_18_runs_s"] / out["one_seed_6_runs_s"], 2)
    return write_result("report", out)


if __name__ == "__main__":
    main()
