"""Metric cost: update + compute of every metric over 100,000 samples with the bootstrap (target < 5 s),
and an evaluation epoch with metrics vs without (target <= 1.10x)."""

from __future__ import annotations

import time

import torch
from common import bench_dataset, tiny_config, write_result


def _synthetic_batches(total: int, batch_size: int = 1000):
    from redlight.data.schema import collate
    from redlight.data.split import SplitData

    data = SplitData(bench_dataset(), "train")
    base = collate([data.sample(i) for i in range(min(batch_size, len(data)))])
    gen = torch.Generator().manual_seed(0)
    out = []
    for k in range(total // batch_size):
        b = dict(base)
        reps = -(-batch_size // len(base["sample_id"]))
        for key, v in base.items():
            if torch.is_tensor(v):
                b[key] = v.repeat(reps, *([1] * (v.dim() - 1)))[:batch_size]
        b["sample_id"] = [f"b{k}-{i}" for i in range(batch_size)]
        b["sequence_id"] = [f"b{k}-seq{i // 7}" for i in range(batch_size)]
        pred = {"future_delta": b["future_delta"] * (1 + 0.2 * torch.rand(batch_size, 1, 1, generator=gen)),
                "tl_presence_logit": torch.randn(batch_size, generator=gen),
                "tl_color_logit": torch.randn(batch_size, generator=gen),
                "sl_presence_logit": torch.randn(batch_size, generator=gen),
                "sl_rho_hat": torch.rand(batch_size, generator=gen), "sl_orient_hat": torch.randn(batch_size, 2)}
        out.append((pred, b))
    return out


def _decision_slice_cost(batches) -> dict:
    """Rule metrics over the batches with and without the decision and state specs, update + compute."""
    from redlight.metrics.functional.rules import RULE_SPECS
    from redlight.metrics.rules import RuleComplianceMetrics

    class OverallRules(RuleComplianceMetrics):
        def specs(self, cfg):
            return [s for s in RULE_SPECS if not s.key.startswith(("rule/decision/", "rule/state/", "rule/red_wait"))]

    def run(metric_class) -> float:
        metric = metric_class()
        t = time.perf_counter()
        for pred, batch in batches:
            metric.update(pred, batch)
        metric.compute()
        return time.perf_counter() - t

    run(RuleComplianceMetrics)  # warm-up
    with_s, without_s = min(run(RuleComplianceMetrics) for _ in range(3)), min(run(OverallRules) for _ in range(3))
    return {"rules_with_decision_slices_seconds": round(with_s, 3), "rules_without_seconds": round(without_s, 3),
            "decision_slices_over_without": round(with_s / without_s, 3)}


def _curve_cost(batches) -> dict:
    """Displacement metrics over the batches with and without the curve-following keys, update + compute."""
    from redlight.metrics.displacement import DisplacementMetrics
    from redlight.metrics.functional.config import MetricConfig

    def run(cfg) -> float:
        metric = DisplacementMetrics(cfg)
        t = time.perf_counter()
        for pred, batch in batches:
            metric.update(pred, batch)
        metric.compute()
        return time.perf_counter() - t

    run(MetricConfig())  # warm-up
    with_s = min(run(MetricConfig()) for _ in range(3))
    without_s = min(run(MetricConfig(curve_horizons_s=())) for _ in range(3))
    return {"displacement_with_curve_keys_seconds": round(with_s, 3),
            "displacement_without_seconds": round(without_s, 3),
            "curve_keys_over_without": round(with_s / without_s, 3)}


def main(samples: int = 100_000) -> dict:
    from redlight.data.datamodule import DrivingDataModule
    from redlight.metrics.bootstrap import BootstrapConfig
    from redlight.metrics.collection import metric_template
    from redlight.metrics.results import collection_results
    from redlight.model.vla import VLA

    batches = _synthetic_batches(samples)
    slices = {**_decision_slice_cost(batches), **_curve_cost(batches)}
    collection = metric_template().clone(prefix="test/")
    t = time.perf_counter()
    for pred, batch in batches:
        collection.update(pred, batch)
    t_update = time.perf_counter() - t
    t = time.perf_counter()
    results = collection_results(collection, BootstrapConfig(resamples=1000))
    t_compute = time.perf_counter() - t

    torch.manual_seed(0)
    model = VLA(tiny_config(True)).eval()
    # A realistic evaluation epoch (1,400 frames): with a handful of batches the fixed cost of compute()
    # would dominate the ratio.
    loader = DrivingDataModule(str(bench_dataset(sequences=800)), batch_size=64).val_dataloader()
    eval_batches = list(loader)

    def epoch(with_metrics: bool):
        metrics = metric_template().clone(prefix="val/")
        t = time.perf_counter()
        with torch.no_grad():
            for b in eval_batches:
                out = model.rollout(b)
                if with_metrics:
                    metrics.update(out, b)
            if with_metrics:
                metrics.compute()
        return time.perf_counter() - t

    epoch(False)
    without = min(epoch(False) for _ in range(3))
    with_m = min(epoch(True) for _ in range(3))
    return write_result("metrics", {
        "samples": samples, "keys": len(results), **slices, "update_seconds": round(t_update, 2),
        "compute_with_bootstrap_seconds": round(t_compute, 2), "total_seconds": round(t_update + t_compute, 2),
        "under_5_s": t_update + t_compute < 5.0,
        "eval_epoch_frames": sum(len(b["sample_id"]) for b in eval_batches),
        "eval_epoch_without_metrics_s": round(without, 3), "eval_epoch_with_metrics_s": round(with_m, 3),
        "with_over_without": round(with_m / without, 3),
    })


if __name__ == "__main__":
    main()
