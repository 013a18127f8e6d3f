"""Turn an updated metric collection into the stored results: value, n and a 95% bootstrap CI per key.

One function serves ``test`` (RedLightModule) and ``redlight evaluate``, so both write identical files.
"""

from __future__ import annotations

import math

from torch import Tensor
from torchmetrics import MetricCollection

from redlight.metrics.bootstrap import BootstrapConfig, bootstrap_intervals, sequence_sums
from redlight.metrics.functional.summary import Spec

SEQUENCE_SUMS_FILE = "metrics_sequences.npz"
TESTED_FILE = "tested.json"
"""Beside ``metrics.json``: what was tested, ``{"step": global step, "weights": "ema" | "raw", "checkpoint":
path}``."""
"""Written beside ``metrics.json`` by ``test``: the per-sequence sums and counts of every test metric
(``collection_sequence_sums``; the counts are each key's denominator, a sum of weights for a ratio spec),
which ``report/stats.py`` pairs across conditions and seeds."""


def collection_columns(collection: MetricCollection) -> tuple[dict[str, Tensor], list[Spec]]:
    """Every metric's gathered columns (``<metric>:<column>``, plus ``groups``) and its specs rewritten onto
    them. All metrics share the frames, hence the sequences. Under DDP every rank must call this."""
    columns, specs = {}, []
    for name, metric in collection.items(keep_base=True):
        with metric.sync_context():
            gathered = metric.gathered()
        columns["groups"] = gathered.pop("groups")
        columns.update({f"{name}:{k}": v for k, v in gathered.items()})
        specs += [Spec(s.key, f"{name}:{s.value}", tuple(f"{name}:{m}" for m in s.mask_columns), s.higher_is_better,
                       population="all",  # the population column is already among the rewritten masks
                       weight=None if s.weight is None else f"{name}:{s.weight}")
                  for s in metric.spec_list]
    return columns, specs


def collection_sequence_sums(collection: MetricCollection, gathered=None) -> dict:
    """``bootstrap.sequence_sums`` of every reported key (prefixed), with ``keys`` (M,) and
    ``higher_is_better`` (M,) bool: what ``report/stats.py`` needs to pair runs by seed and sequence.
    ``gathered``: ``collection_columns``'s result when the caller has it (one gather across ranks)."""
    columns, specs = gathered or collection_columns(collection)
    prefix = collection.prefix or ""
    out = {k: v.numpy() for k, v in sequence_sums(columns, specs).items()}
    out["keys"] = [prefix + s.key for s in specs]
    out["higher_is_better"] = [bool(s.higher_is_better) for s in specs]
    return out


def collection_results(collection: MetricCollection, bootstrap: BootstrapConfig | None = BootstrapConfig(),
                       gathered=None):
    """``{prefixed key: {"value", "n", "ci95": [low, high]}}``; ``bootstrap=None`` skips the CIs; ``gathered``
    as in ``collection_sequence_sums``.

    Under DDP every rank must call this (the columns are gathered); every rank gets the same answer.
    """
    values: dict[str, Tensor] = collection.compute()
    prefix = collection.prefix or ""
    intervals: dict[str, tuple[float, float]] = {}
    if bootstrap is not None:
        # One bootstrap over every spec draws the resamples once (and makes the CIs of different metrics use
        # the same resamples).
        columns, specs = gathered or collection_columns(collection)
        for key, ci in bootstrap_intervals(columns, specs, bootstrap).items():
            intervals[prefix + key] = ci
    out = {}
    for key, value in values.items():
        if key.endswith("/n"):
            continue
        out[key] = {"value": float(value), "n": int(values[f"{key}/n"]),
                    "ci95": list(intervals.get(key, (math.nan, math.nan)))}
    return out


def json_safe(obj):
    """NaN and inf become null, so the file is strict JSON."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
