"""Data quality of trajectories: per source, the distribution of per-step |acceleration| and |jerk|, the
share of physically implausible steps, and a warning when a behaviour trigger fires so often that the
trajectories look noisy (the paper reports hard braking on about 1.5% of frames; noise makes it 65%).

Used by ``redlight data convert-scenarionet`` (per source, before and after ego-track conditioning) and by
``redlight data stats`` (per source, from the dataset's own ``future_delta``).
"""

from __future__ import annotations

import numpy as np
import torch

from redlight.data.ego_track import TrackConditioning, TrackReport, implausible_fraction
from redlight.kinematics import DT
from redlight.reweighting import ReweightingConfig, trigger_masks

NOISY_TRIGGER_SHARE = 0.20
"""A trigger firing on more than this share of frames gets a warning."""
PERCENTILES = (50, 95, 99)


def distribution(values: np.ndarray) -> dict[str, float]:
    """``p50``, ``p95``, ``p99`` and ``max`` of a 1-D array (NaN when empty)."""
    if len(values) == 0:
        return {**{f"p{q}": float("nan") for q in PERCENTILES}, "max": float("nan")}
    return {**{f"p{q}": float(np.percentile(values, q)) for q in PERCENTILES}, "max": float(values.max())}


def source_of(sequence_id: str) -> str:
    """The source dataset of a sequence id (``womd-...`` -> ``womd``; synthetic ids -> ``synth``)."""
    return sequence_id.split("-", 1)[0]


def track_quality(reports: list[tuple[str, TrackReport]], cfg: TrackConditioning = TrackConditioning()) -> dict:
    """Per source: tracks, how many were smoothed or had timestamps repaired, the glitches repaired (tracks,
    outliers rejected, frozen poses, trailing steps dropped; ``ego_track.find_glitches``), the implausible
    share of steps before and after conditioning, and the |a| / |jerk| distributions after it."""
    out: dict[str, dict] = {}
    for source in sorted({s for s, _ in reports}):
        mine = [r for s, r in reports if s == source]
        steps = np.asarray([max(len(r.abs_accel), 1) for r in mine], dtype=float)
        accel = np.concatenate([r.abs_accel for r in mine]) if mine else np.zeros(0)
        jerk = np.concatenate([r.abs_jerk for r in mine]) if mine else np.zeros(0)
        out[source] = {
            "tracks": len(mine), "smoothed": sum(r.smoothed for r in mine),
            "repaired_timestamps": sum(r.repaired_timestamps for r in mine),
            "resampled": sum(r.resampled for r in mine),
            "repaired_tracks": sum(bool(r.outliers_rejected or r.frozen_steps or r.trailing_dropped) for r in mine),
            "outliers_rejected": sum(r.outliers_rejected for r in mine),
            "frozen_steps": sum(r.frozen_steps for r in mine),
            "trailing_dropped": sum(r.trailing_dropped for r in mine),
            "implausible_before": float(np.average([r.implausible_before for r in mine], weights=steps)),
            "implausible_after": float(np.average([r.implausible_after for r in mine], weights=steps)),
            "abs_accel": distribution(accel), "abs_jerk": distribution(jerk),
        }
    return out


def frame_quality(batch: dict, cfg: TrackConditioning = TrackConditioning()) -> dict:
    """Per source, from frames' own futures (v0 then the valid steps of ``future_delta``): the |a| and |jerk|
    distributions and the implausible share of steps."""
    out: dict[str, dict] = {}
    sources = np.asarray([source_of(s) for s in batch["sequence_id"]])
    mask = batch["future_mask"].bool().numpy()
    speed = np.concatenate([batch["v0"].double().numpy()[:, None],
                            np.linalg.norm(batch["future_delta"].double().numpy(), axis=-1) / DT], axis=1)
    accel = np.diff(speed, axis=1) / DT  # accel[:, t] needs future step t valid
    jerk = np.diff(accel, axis=1) / DT  # jerk[:, t] needs steps t and t + 1 valid
    jerk_ok = mask[:, 1:] & mask[:, :-1]
    for source in sorted(set(sources.tolist())):
        rows = sources == source
        accel_all = np.abs(accel[rows][mask[rows]])
        jerk_all = np.abs(jerk[rows][jerk_ok[rows]])
        out[source] = {"frames": int(rows.sum()), "abs_accel": distribution(accel_all),
                       "abs_jerk": distribution(jerk_all),
                       "implausible": implausible_fraction(accel_all, jerk_all, cfg)}
    return out


def trigger_rates(batch: dict, config: ReweightingConfig | None = None) -> dict[str, float]:
    """The firing share of every sub-trigger of every weighter the batch can feed."""
    fired = trigger_masks(batch["future_delta"].float(), batch["future_mask"].bool(), batch["v0"].float(),
                          config or ReweightingConfig(), fields=batch)
    return {k: float(v.float().mean()) for k, v in fired.items() if "/" in k}


KINEMATIC_WEIGHTERS = ("dccl", "accl")
"""The warning watches the triggers that read only the trajectory, which noise inflates; the rule and lateral
triggers fire on whole classes of frames by design (green_go on most green frames)."""


def noisy_trigger_warnings(rates: dict[str, float], share: float = NOISY_TRIGGER_SHARE,
                           implausible: float | None = None) -> list[str]:
    """One warning per DCCL/ACCL trigger that fires on more than ``share`` of frames. ``implausible`` (the
    share of physically implausible steps) is quoted so a reader can tell noise (high) from behaviour (low)."""
    rates = {k: v for k, v in rates.items() if k.split("/")[0] in KINEMATIC_WEIGHTERS}
    quoted = "" if implausible is None else f"; {100 * implausible:.2f}% of steps are implausible"
    return [f"trajectories look noisy: {name} fires on {100 * rate:.1f}% of frames (more than {100 * share:.0f}%"
            f"{quoted}; check the ego track's timestamps, or convert with --smooth rts)"
            for name, rate in sorted(rates.items()) if rate > share]


def format_quality(quality: dict, title: str) -> list[str]:
    """Markdown-ish lines: one row per source."""
    lines = [title, "| source | n | abs accel p50/p95/p99 (m/s²) | abs jerk p50/p95/p99 (m/s³) | implausible steps "
                    "| repaired: tracks, outliers, frozen, tail steps dropped |", "|---|---|---|---|---|---|"]
    for source, q in quality.items():
        n = q.get("frames", q.get("tracks"))
        a, j = q["abs_accel"], q["abs_jerk"]
        share = q.get("implausible", q.get("implausible_after"))
        before = f" (before conditioning {100 * q['implausible_before']:.1f}%)" if "implausible_before" in q else ""
        repaired = (f"{q['repaired_tracks']}, {q['outliers_rejected']}, {q['frozen_steps']}, {q['trailing_dropped']}"
                    if "repaired_tracks" in q else "-")
        lines.append(f"| {source} | {n} | {a['p50']:.2f} / {a['p95']:.2f} / {a['p99']:.2f} | "
                     f"{j['p50']:.1f} / {j['p95']:.1f} / {j['p99']:.1f} | {100 * share:.2f}%{before} | {repaired} |")
    return lines


def batch_from_columns(parts: list[dict]) -> dict:
    """``as_tensors`` of samples stored in splits: the same batch from their numeric columns (each part's
    ``SplitData.columns`` and ``sequence_id``), concatenated in order."""
    keys = ("future_delta", "future_mask", "v0", "tl_state", "stop_line_present", "stop_line_rho", "route")
    batch = {k: torch.from_numpy(np.concatenate([np.asarray(p[k]) for p in parts])) for k in keys}
    batch["sequence_id"] = [s for p in parts for s in p["sequence_id"]]
    return batch


def as_tensors(samples: list[dict]) -> dict:
    """The trajectory and rule fields of samples as one batch (no images)."""
    keys = ("future_delta", "future_mask", "v0", "tl_state", "stop_line_present", "stop_line_rho", "route")
    batch = {k: torch.from_numpy(np.stack([s[k] for s in samples])) for k in keys}
    batch["sequence_id"] = [s["sequence_id"] for s in samples]
    return batch
