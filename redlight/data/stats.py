"""Dataset statistics: the paper's Table 1 columns, the synthetic world's target figures, and trigger
coverage by split and TL relevance."""

from __future__ import annotations

from pathlib import Path

import torch

from redlight.data.quality import format_quality, frame_quality, noisy_trigger_warnings, trigger_rates
from redlight.data.schema import concat_batches
from redlight.data.shards import read_manifest, shard_files, stored_bytes
from redlight.data.split import SplitData
from redlight.data.targets import capped_stop_line
from redlight.metrics.functional.config import MetricConfig
from redlight.metrics.functional.coverage import coverage
from redlight.metrics.functional.rules import rule_columns, rule_compliance
from redlight.reweighting import trigger_masks


def split_batch(data: SplitData) -> dict:
    """A whole split as one batch of tensors (no images), for vectorised statistics."""
    batch = {k: torch.from_numpy(v) for k, v in data.columns.items()}
    if data.has_swapped_column:
        batch["has_swapped"] = torch.from_numpy(data.has_swapped())
    batch["sample_id"] = list(data.sample_ids)
    batch["sequence_id"] = list(data.sequence_ids)
    return batch


def _rows(batch: dict, keep: torch.Tensor) -> dict:
    index = torch.nonzero(keep).flatten()
    return {k: v[index] if isinstance(v, torch.Tensor) else [v[i] for i in index.tolist()] for k, v in batch.items()}


def split_statistics(batch: dict, cfg: MetricConfig = MetricConfig()) -> dict:
    """Table 1 columns, target figures and coverage for one split (fractions in [0, 1]), over the evenly
    spread, logged frames; ``decision_frames`` counts the extra frames left out (decision frames of val/test,
    recovery frames of train), and ``decision_slices`` the frames of each decision slice with the decision
    frames (what the decision metrics' n will be)."""
    everything = batch
    extra = torch.zeros(len(batch["sample_id"]), dtype=torch.bool)
    for name in ("decision_frame", "recovery_frame"):  # neither is a logged, evenly spread frame
        if name in batch:
            extra |= batch[name].bool()
    if bool(extra.any()):
        batch = _rows(batch, ~extra)
    slices = rule_compliance(everything["future_delta"], everything, cfg)
    decision = {name: int(slices[f"{key}/n"]) for name, key in (
        ("red_decision", "rule/decision/red_overshoot"), ("green_launch", "rule/decision/green_false_stop"),
        ("red_wait", "rule/red_wait_creep"))}
    n = len(batch["sample_id"])
    frac = lambda mask: float(mask.float().mean()) if n else float("nan")  # noqa: E731
    capped = capped_stop_line(batch["stop_line_present"], batch["stop_line_rho"], cfg.targets)
    fired = trigger_masks(batch["future_delta"], batch["future_mask"], batch["v0"], cfg.triggers, fields=batch)
    rules = rule_columns(batch["future_delta"], batch, cfg)  # GT as prediction: eligibility only
    return {
        "sequences": len(set(batch["sequence_id"])),
        "frames": n,
        "decision_frames": len(everything["sample_id"]) - n,
        "decision_slices": decision,
        "any_tl_raw": frac(batch["tl_any_raw"]),
        "ego_relevant_tl_raw": frac(batch["tl_ego_relevant_raw"]),
        "resolved_tl": frac(batch["tl_state"] != 0),
        "stop_line": frac(capped),
        "hard_brake": frac(fired["dccl/hard_brake"]),
        "launch_from_rest": frac(fired["accl/launch_from_rest"]),
        "red_overshoot_eligible": frac(rules["red_overshoot_eligible"]),
        "eligible_counts": {
            "red_overshoot": int(rules["red_overshoot_eligible"].sum()),
            "green_false_stop": int(rules["green_false_stop_eligible"].sum()),
            "stopline_vel_err": int(rules["stopline_vel_eligible"].sum()),
        },
        "coverage": {k: float(v) for k, v in coverage(batch, cfg).items() if not k.endswith("/n")},
    }


def dataset_statistics(root: str | Path, cfg: MetricConfig = MetricConfig()) -> dict:
    """Statistics of every split of a dataset directory, plus all splits together."""
    manifest = read_manifest(root)
    visibility = (manifest.get("generator") or {}).get("lamp_visibility") or {}
    out, batches = {}, []
    for split in manifest["splits"]:
        data = SplitData(root, split)
        batch = split_batch(data)
        batches.append(batch)
        out[split] = split_statistics(batch, cfg)
        out[split]["swapped_frames"] = data.swapped_frames
        entry = manifest["splits"][split]
        out[split]["storage"] = {"samples": int(entry["frames"]), "bytes": stored_bytes(entry),
                                 "camera_frames": int(entry.get("camera_frames") or 0),
                                 "files": sum(len(shard_files(shard)) for shard in entry["shards"])}
        known = data.columns.get("rules_known")
        out[split]["frames_rules_unknown"] = 0 if known is None else int((~known.astype(bool)).sum())
        quality = out[split]["quality"] = frame_quality(batch)
        implausible = sum(q["implausible"] * q["frames"] for q in quality.values()) / max(len(data), 1)
        out[split]["warnings"] = noisy_trigger_warnings(trigger_rates(batch), implausible=implausible)
        if split in visibility:
            out[split]["lamp_visibility"] = dict(visibility[split])
    out["all"] = split_statistics(concat_batches(batches), cfg)
    out["all"]["frames_rules_unknown"] = sum(out[s]["frames_rules_unknown"] for s in manifest["splits"])
    coverage = (manifest.get("generator") or {}).get("camera_coverage")
    if coverage:
        out["all"]["camera_coverage"] = dict(coverage)
    out["all"]["swapped_frames"] = sum(out[s]["swapped_frames"] for s in manifest["splits"])
    out["all"]["storage"] = {k: sum(out[s]["storage"][k] for s in manifest["splits"])
                             for k in ("samples", "camera_frames", "bytes", "files")}
    out["all"]["storage"]["codec"] = (manifest.get("format") or {}).get("frames")
    if visibility:
        out["all"]["lamp_visibility"] = {k: sum(v[k] for v in visibility.values()) for k in ("frames", "visible")}
    return out


def visibility_fraction(counts: dict | None) -> float:
    """Visible / eligible frames of a ``lamp_visibility`` entry; NaN without one or with no eligible frame."""
    if not counts or not counts.get("frames"):
        return float("nan")
    return counts["visible"] / counts["frames"]


TABLE1 = ("sequences", "frames", "any_tl_raw", "ego_relevant_tl_raw", "resolved_tl", "stop_line")
TARGETS = {
    "resolved_tl": "ego-relevant resolved light (target 20-30%)",
    "stop_line": "capped stop line present (target 8-12%)",
    "hard_brake": "future decel < -3.0 m/s^2 (target 1-3%)",
    "launch_from_rest": "launch from rest (target 2-4%)",
    "red_overshoot_eligible": "red-overshoot eligible (target 3-8%)",
}


def format_statistics(stats: dict) -> str:
    """Plain-text tables: Table 1, target figures, eligible counts and trigger coverage."""
    splits = list(stats)
    lines = ["Table 1", "| split | " + " | ".join(TABLE1) + " |", "|---" * (len(TABLE1) + 1) + "|"]
    for s in splits:
        row = [str(stats[s][c]) if c in ("sequences", "frames") else f"{100 * stats[s][c]:.1f}%" for c in TABLE1]
        lines.append(f"| {s} | " + " | ".join(row) + " |")
    lines += ["", "Target figures", "| figure | " + " | ".join(splits) + " |", "|---" * (len(splits) + 1) + "|"]
    for key, label in TARGETS.items():
        lines.append(f"| {label} | " + " | ".join(f"{100 * stats[s][key]:.2f}%" for s in splits) + " |")
    if any(stats[s].get("decision_frames") for s in splits):
        lines += ["", "Decision slices (frames, with the extra decision frames that only these slices count; "
                  "Table 1 and the targets leave those out)",
                  "| split | decision frames | red decision | green launch | red wait |", "|---|---|---|---|---|"]
        for s in splits:
            d = stats[s]["decision_slices"]
            lines.append(f"| {s} | {stats[s]['decision_frames']} | {d['red_decision']} | {d['green_launch']} | "
                         f"{d['red_wait']} |")
    if any("lamp_visibility" in stats[s] for s in splits):
        lines += ["", "Signal visibility: frames with a resolved ego-relevant light within 60 m whose signal head is "
                  "in the newest camera frame (target >= 99%)", "| split | eligible frames | in view |",
                  "|---|---|---|"]
        for s in splits:
            counts = stats[s].get("lamp_visibility")
            frac = visibility_fraction(counts)
            lines.append(f"| {s} | {counts['frames'] if counts else 'n/a'} | "
                         + ("n/a" if frac != frac else f"{100 * frac:.2f}%") + " |")
    for s in splits:
        if "quality" in stats[s]:
            lines += [""] + format_quality(stats[s]["quality"], f"Trajectory quality, {s} split (frames' own futures)")
            lines += [f"warning: {w}" for w in stats[s]["warnings"]]
    coverage = stats.get("all", {}).get("camera_coverage")
    if coverage:
        lines += ["", f"Camera coverage ({coverage['camera']}): {coverage['with_images']} of {coverage['frames']} "
                  f"frames had all 5 camera frames within {1000 * coverage['tolerance_s']:.0f} ms; "
                  f"{coverage['skipped_missing_camera']} skipped"]
    if stats.get("all", {}).get("frames_rules_unknown"):
        lines += ["", "Frames converted without a map (light relevance and stop lines unknown, no aux target): "
                  + ", ".join(f"{s} {stats[s]['frames_rules_unknown']}" for s in splits)]
    storage = stats.get("all", {}).get("storage")
    if storage:
        codec = storage.get("codec") or {}
        per = [s for s in splits if "storage" in stats[s] and s != "all"]
        lines += ["", f"Storage (format v3, frames as {codec.get('codec', '?')}"
                  + (f" q{codec['quality']} {codec['subsampling']}" if codec.get("quality") else "") + "): "
                  + ", ".join(f"{s} {stats[s]['storage']['samples']} samples, "
                              f"{stats[s]['storage']['camera_frames']} camera frames, "
                              f"{stats[s]['storage']['bytes'] / 2**20:.1f} MiB" for s in per)]
    lines += ["", "Counterfactual (light-swapped) frames for the probe: "
              + ", ".join(f"{s} {stats[s].get('swapped_frames', 0)}" for s in splits)]
    lines += ["", "Rule-metric eligible frames", "| metric | " + " | ".join(splits) + " |",
              "|---" * (len(splits) + 1) + "|"]
    for key in stats[splits[0]]["eligible_counts"]:
        lines.append(f"| {key} | " + " | ".join(str(stats[s]["eligible_counts"][key]) for s in splits) + " |")
    lines += ["", "Trigger coverage (fraction of frames)", "| key | " + " | ".join(splits) + " |",
              "|---" * (len(splits) + 1) + "|"]
    for key in stats[splits[0]]["coverage"]:
        vals = [stats[s]["coverage"][key] for s in splits]
        lines.append(f"| {key.removeprefix('coverage/')} | " + " | ".join(
            "n/a" if v != v else f"{100 * v:.2f}%" for v in vals) + " |")
    return "\n".join(lines)
