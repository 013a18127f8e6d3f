"""The report's explanations: what the numbers are made of.

- Rule metrics broken down by the ego's state at t0 (at rest; moving and braking; moving, not braking: the
  decision frames), per condition, so a reader sees where a difference comes from.
- Trigger coverage on the training split by the light's state at t0, with each trigger's share of the total
  behaviour weight under the sweep's BR settings: what BR actually up-weights.
- A "why" line per pattern the data supports, each marked as a measured share or as an untested reading.
"""

from __future__ import annotations

import math
import re
import statistics

import torch

from redlight.data.schema import TL_GREEN, TL_NONE, TL_RED
from redlight.data.storage import Location
from redlight.metrics.functional.config import MetricConfig
from redlight.metrics.functional.rules import EGO_STATES
from redlight.reweighting import ReweightingConfig, behavior_weights, trigger_masks

PREFIX = "test/"
LIGHTS = {"none": TL_NONE, "green": TL_GREEN, "red": TL_RED}
STATE_LABELS = {"at_rest": "at rest", "braking": "moving, braking", "decision": "moving, not braking (decision)"}


def weight_coverage(batch: dict, config: ReweightingConfig) -> dict:
    """Per trigger and light state at t0: frames, share of frames, mean weight and share of the total
    behaviour weight, over one split (``data.stats.split_batch``).

    Returns ``{"rows": [(trigger, light, frames, frame_share, mean_weight, weight_share)], "total_weight",
    "frames"}``. Besides each trigger of ``config.weighters``, ``any`` and ``none`` (no trigger fired) rows
    partition the frames, so for every light ``any`` + ``none`` shares add up to that light's share, and over
    the three lights to 1. ``red wait, launches`` and ``red wait, stays`` split the red frames at rest by
    whether the expert launches within 5 s (ACCL's launch-from-rest trigger)."""
    fields = batch
    weights = behavior_weights(batch["future_delta"], batch["future_mask"], batch["v0"], config, fields=fields).double()
    fired = trigger_masks(batch["future_delta"], batch["future_mask"], batch["v0"], config,
                          weighters=sorted(set(config.weighters) | {"dccl", "accl"}), fields=fields)
    groups = {k: v for k, v in fired.items() if "/" in k}
    any_fired = torch.zeros_like(weights, dtype=torch.bool)
    for name in config.weighters:
        any_fired |= fired[name]
    groups["any"] = any_fired
    groups["none"] = ~any_fired
    at_rest = batch["v0"].float() < MetricConfig().stop_speed  # the rule metrics' "at rest"
    launch = fired["accl/launch_from_rest"]
    groups["red wait, launches"] = at_rest & launch
    groups["red wait, stays"] = at_rest & ~launch
    total, n = float(weights.sum()), len(weights)
    rows = []
    for name, mask in groups.items():
        for light, code in LIGHTS.items():
            if name.startswith("red wait") and light != "red":
                continue
            sel = mask & (batch["tl_state"] == code)
            count = int(sel.sum())
            rows.append((name, light, count, count / max(n, 1),
                         float(weights[sel].mean()) if count else math.nan,
                         float(weights[sel].sum()) / total if total else math.nan))
    return {"rows": rows, "total_weight": total, "frames": n}


def _seed_mean(runs, key: str) -> str:
    vals = [r.metrics.get(PREFIX + key, {}).get("value") for r in runs]
    vals = [v for v in vals if v is not None and math.isfinite(v)]
    ns = [r.metrics.get(PREFIX + key, {}).get("n", 0) for r in runs]
    if not vals:
        return "n/a"
    return f"{statistics.mean(vals):.3f} (n={round(statistics.mean(ns))})"


def state_table(runs) -> list[str]:
    """Red overshoot and green false stop by the ego's state at t0, per condition (mean over seeds)."""
    groups: dict[str, list] = {}
    for r in runs:
        groups.setdefault(re.sub(r"-seed\d+", "", r.name), []).append(r)
    if not any(PREFIX + "rule/state/at_rest/red_overshoot" in r.metrics for r in runs):
        return []
    names = list(groups)
    md = ["### Rule metrics by the ego's state at t0", "",
          "The same frames as the rule table, split by what the ego's own history shows at t0 (mean over seeds; "
          "n = frames). Only the decision frames need the light: at rest or already braking, the history "
          "alone predicts the outcome. The last two rows are decision slices, which also count the extra "
          "decision frames of synthetic val/test (so their n is larger than the state rows').", "",
          "| metric | state | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    for metric, states in (("red overshoot", EGO_STATES), ("green false stop", EGO_STATES[1:])):
        key = "red_overshoot" if metric == "red overshoot" else "green_false_stop"
        for state in states:
            cells = [_seed_mean(groups[n], f"rule/state/{state}/{key}") for n in names]
            md.append(f"| {metric} | {STATE_LABELS[state]} | " + " | ".join(cells) + " |")
    for label, key in (("red-wait creep", "rule/red_wait_creep"),
                       ("green launch missed", "rule/decision/green_false_stop")):
        md.append(f"| {label} | at rest | " + " | ".join(_seed_mean(groups[n], key) for n in names) + " |")
    return md + [""]


def coverage_lines(coverage: dict, config: ReweightingConfig, source: str) -> list[str]:
    md = ["### What BR up-weights: trigger coverage by the light at t0 (training split)", "",
          f"{coverage['frames']} training frames of {source}; weights as the BR conditions train them "
          f"(weighters {'+'.join(config.weighters)}, w_max {config.w_max:g}). Shares of all frames and of the "
          "total behaviour weight; `any` and `none` partition the frames.", "",
          "| trigger | light at t0 | frames | share of frames | mean weight | share of weight |",
          "|---|---|---|---|---|---|"]
    for name, light, count, share, mean_w, w_share in coverage["rows"]:
        if count == 0 and name not in ("any", "none"):
            continue
        mean_text = "n/a" if math.isnan(mean_w) else f"{mean_w:.2f}"
        md.append(f"| {name} | {light} | {count} | {100 * share:.2f}% | {mean_text} | {100 * w_share:.2f}% |")
    return md + [""]


def why_lines(coverage: dict) -> list[str]:
    """Readings the coverage supports, with their numbers; causal readings are marked untested."""
    rows = {(name, light): (count, share, mean_w, w_share) for name, light, count, share, mean_w, w_share
            in coverage["rows"]}
    launch, stay = rows.get(("red wait, launches", "red")), rows.get(("red wait, stays", "red"))
    out = []
    if launch and stay and launch[0] and stay[0]:
        out.append(f"- Measured: red waits that end in a launch within 5 s are {launch[0]} frames "
                   f"({100 * launch[1]:.1f}% of frames, mean weight {launch[2]:.2f}) and carry {100 * launch[3]:.1f}% "
                   f"of the behaviour weight; red waits that hold are {stay[0]} frames ({100 * stay[1]:.1f}%, mean "
                   f"weight {stay[2]:.2f}) with {100 * stay[3]:.1f}%.")
        if launch[3] > stay[3] and launch[0] < stay[0]:
            out.append("- Reading (untested): BR then teaches \"at a red wait, launch soon\" more than \"hold\", which "
                       "a policy cannot time from a red lamp; it predicts more creep at red waits for BR and Full "
                       "than for Baseline and AUX (compare rule/red_wait_creep above).")
    return out + ([""] if out else [])


def explanations(runs, dataset, config: ReweightingConfig | None) -> list[str]:
    """The explanations section: the state breakdown always, the coverage and the readings when the sweep's
    dataset is on disk and some run trains with BR."""
    md = ["## Explanations", ""]
    md += state_table(runs)
    if dataset is not None and config is not None and Location.of(dataset / "manifest.json").is_file():
        from redlight.data.split import SplitData
        from redlight.data.stats import split_batch

        coverage = weight_coverage(split_batch(SplitData(dataset, "train", verify=False)), config)
        md += coverage_lines(coverage, config, str(dataset))
        md += why_lines(coverage)
    elif config is not None:
        md += [f"(The coverage by light state needs the sweep's dataset, {dataset}, which is not on disk.)", ""]
    return md if len(md) > 2 else []
