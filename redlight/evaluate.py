"""``redlight evaluate``: score any planner's predictions file on a split, exactly as ``test`` does.

A predictions file is an npz with ``sample_id`` (N,) str and ``future_delta`` (N, 50, 2) float, plus the aux
head outputs when the model has them (``tl_presence_logit``, ``tl_color_logit``, ``sl_presence_logit``,
``sl_rho_hat``, ``sl_orient_hat``). Its ids must be exactly the split's: missing and unknown ids are listed,
nothing is silently dropped.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from redlight.data.schema import FUTURE_STEPS
from redlight.data.split import SplitData
from redlight.data.stats import split_batch
from redlight.data.targets import check_target_rules, recorded_target_rules
from redlight.errors import RedlightError
from redlight.metrics.bootstrap import BootstrapConfig, paired_bootstrap
from redlight.metrics.collection import metric_template
from redlight.metrics.functional.config import MetricConfig
from redlight.metrics.results import collection_results

AUX_KEYS = {"tl_presence_logit": (), "tl_color_logit": (), "sl_presence_logit": (), "sl_rho_hat": (),
            "sl_orient_hat": (2,), "swapped_future_delta": (FUTURE_STEPS, 2), "swapped_tl_color_logit": (),
            "sensitivity_rows": (), "route_shifted_future_delta": (FUTURE_STEPS, 2),
            "history_bent_future_delta": (FUTURE_STEPS, 2)}
"""Optional prediction arrays and their per-sample shapes (``swapped_*``: the counterfactual probe's;
``sensitivity_rows`` and the two after it: the plan-sensitivity probe's)."""


class PredictionsError(RedlightError, ValueError):
    """A predictions file does not fit the split; the message names the file and what is wrong."""


def _listing(ids: list[str], limit: int = 10) -> str:
    shown = ", ".join(ids[:limit])
    return f"{len(ids)} ids ({shown}{', ...' if len(ids) > limit else ''})"


def load_predictions(path: str | Path, data: SplitData) -> dict[str, torch.Tensor]:
    """Predictions aligned to the split's row order. Raises PredictionsError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise PredictionsError(f"{path}: no such predictions file")
    try:
        npz = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as err:
        raise PredictionsError(f"{path}: not a readable npz ({err})") from err
    if "sample_id" not in npz or "future_delta" not in npz:
        raise PredictionsError(f"{path}: needs arrays 'sample_id' and 'future_delta', has {sorted(npz.files)}")
    ids = [str(x) for x in npz["sample_id"]]
    n = len(ids)
    delta = npz["future_delta"]
    if delta.shape != (n, FUTURE_STEPS, 2) or delta.dtype.kind != "f":
        raise PredictionsError(f"{path}: future_delta has shape {delta.shape} {delta.dtype}, expected "
                               f"({n}, {FUTURE_STEPS}, 2) float")
    if not np.isfinite(delta).all():
        bad = [ids[i] for i in np.nonzero(~np.isfinite(delta).all(axis=(1, 2)))[0]]
        raise PredictionsError(f"{path}: non-finite future_delta for {_listing(bad)}")
    if len(set(ids)) != n:
        seen, dup = set(), []
        for i in ids:
            if i in seen:
                dup.append(i)
            seen.add(i)
        raise PredictionsError(f"{path}: duplicate sample ids: {_listing(sorted(set(dup)))}")
    split_ids = [str(x) for x in data.sample_ids]
    missing = sorted(set(split_ids) - set(ids))
    unknown = sorted(set(ids) - set(split_ids))
    if missing or unknown:
        parts = []
        if missing:
            parts.append(f"missing {_listing(missing)} of split {data.split!r}")
        if unknown:
            parts.append(f"{_listing(unknown)} not in split {data.split!r}")
        raise PredictionsError(f"{path}: sample ids do not match the split: " + "; ".join(parts))
    position = {sid: i for i, sid in enumerate(ids)}
    order = np.asarray([position[sid] for sid in split_ids])
    out = {"future_delta": torch.from_numpy(delta[order].astype(np.float32))}
    for key, shape in AUX_KEYS.items():
        if key in npz:
            arr = npz[key]
            if arr.shape != (n, *shape):
                raise PredictionsError(f"{path}: {key} has shape {arr.shape}, expected {(n, *shape)}")
            if not np.isfinite(arr).all():
                raise PredictionsError(f"{path}: non-finite {key}")
            out[key] = torch.from_numpy(arr[order].astype(np.float32))
    return out


def evaluate(data_dir: str | Path, split: str, predictions: str | Path, cfg: MetricConfig = MetricConfig(),
             bootstrap: BootstrapConfig | None = BootstrapConfig()) -> dict:
    """Results ``{f'{split}/key': {"value", "n", "ci95"}}`` of one predictions file."""
    collection, _ = _scored(data_dir, split, predictions, cfg)
    return collection_results(collection, bootstrap)


def _scored(data_dir, split, predictions, cfg):
    data = SplitData(data_dir, split)
    check_target_rules({"metrics.targets": cfg.targets}, recorded_target_rules(data.manifest),
                       str(data.root / "manifest.json"))
    preds = load_predictions(predictions, data)
    batch = split_batch(data)
    collection = metric_template(cfg).clone(prefix=f"{split}/")
    collection.update(preds, batch)
    return collection, data


def compare(data_dir: str | Path, split: str, a: str | Path, b: str | Path, cfg: MetricConfig = MetricConfig(),
            bootstrap: BootstrapConfig = BootstrapConfig()) -> dict:
    """Paired bootstrap of B - A per key: ``{key: {"delta", "low", "high", "p_b_better"}}``."""
    col_a, _ = _scored(data_dir, split, a, cfg)
    col_b, _ = _scored(data_dir, split, b, cfg)
    out = {}
    for (name, metric_a), (_, metric_b) in zip(col_a.items(keep_base=True), col_b.items(keep_base=True)):
        if name == "coverage":
            continue  # model-free: identical for A and B
        result = paired_bootstrap(metric_a.gathered(), metric_b.gathered(), metric_a.spec_list, bootstrap)
        out.update({f"{split}/{k}": v for k, v in result.items()})
    return out


def format_comparison(result: dict, a: str, b: str) -> str:
    lines = [f"Paired bootstrap, B - A (A = {a}, B = {b}); p(B better) = share of resamples", "",
             "| metric | delta | 95% CI | p(B better) |", "|---|---|---|---|"]
    for key, r in result.items():
        if r["delta"] != r["delta"]:
            continue
        p = "n/a (tie)" if r["p_b_better"] != r["p_b_better"] else f"{r['p_b_better']:.3f}"
        lines.append(f"| {key} | {r['delta']:+.4f} | [{r['low']:+.4f}, {r['high']:+.4f}] | {p} |")
    return "\n".join(lines)
