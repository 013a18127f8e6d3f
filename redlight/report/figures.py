"""Report figures (matplotlib, PNG): coverage, data scaling, the w_max curve, qualitative BEV overlays."""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from redlight.atomic import atomic_path  # noqa: E402

TL_COLORS = {0: "0.5", 1: "tab:green", 2: "tab:red"}
TL_NAMES = {0: "none", 1: "green", 2: "red"}


def save(fig, path: Path) -> Path:
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def coverage_figure(coverage: dict[str, dict[str, float]], path: Path) -> Path:
    """Grouped bars: firing fraction of each trigger (and red / near-stop-line) per TL-relevance group."""
    groups = list(coverage)
    names = list(next(iter(coverage.values())))
    x = np.arange(len(names))
    width = 0.8 / max(1, len(groups))
    fig, ax = plt.subplots(figsize=(10, 3.6))
    for i, g in enumerate(groups):
        vals = [100 * (coverage[g].get(n) or 0.0) for n in names]
        ax.bar(x + i * width, vals, width, label=g)
    ax.set_xticks(x + width * (len(groups) - 1) / 2, names, rotation=30, ha="right")
    ax.set_ylabel("% of frames")
    ax.set_title("Kinematic coverage (test split)")
    ax.legend()
    return save(fig, path)


def _errorbar(ax, xs, entries, label, **kw):
    ys = [e["value"] if e and e.get("value") is not None else np.nan for e in entries]
    lo = [e["ci95"][0] if e and e.get("ci95") and e["ci95"][0] is not None else np.nan for e in entries]
    hi = [e["ci95"][1] if e and e.get("ci95") and e["ci95"][1] is not None else np.nan for e in entries]
    ys, lo, hi = map(np.asarray, (ys, lo, hi))
    ax.errorbar(xs, ys, yerr=[np.nan_to_num(ys - lo), np.nan_to_num(hi - ys)], marker="o", capsize=3,
                label=label, **kw)


def curve_figure(xs: list[float], series: dict[str, list[dict]], path: Path, xlabel: str, title: str,
                 reference: dict[str, dict] | None = None, reference_label: str = "Baseline") -> Path:
    """One panel per metric: value with its 95% CI against x; an optional horizontal reference line."""
    keys = list(series)
    fig, axes = plt.subplots(1, len(keys), figsize=(4.2 * len(keys), 3.4), squeeze=False)
    for ax, key in zip(axes[0], keys):
        _errorbar(ax, xs, series[key], "Full")
        if reference and reference.get(key) and reference[key].get("value") is not None:
            ax.axhline(reference[key]["value"], color="k", ls="--", lw=1, label=reference_label)
        ax.set_xlabel(xlabel)
        ax.set_title(key, fontsize=9)
        ax.legend(fontsize=8)
    fig.suptitle(title)
    return save(fig, path)


def overlay_figure(frames: dict[str, np.ndarray], max_frames: int = 6):
    """BEV overlays of predicted vs reference futures with the stop line and light colour, a speed-profile
    inset and the TL state (GT and predicted). ``frames`` holds stacked arrays: ``sample_id``,
    ``gt_delta``/``pred_delta`` (K, 50, 2), ``future_mask`` (K, 50), ``v0``, ``tl_state``, ``stop_line_rho``,
    ``stop_line_sincos``, ``stop_line_capped`` and optionally ``pred_tl_present``/``pred_tl_red`` (probs)."""
    k = min(max_frames, len(frames["sample_id"]))
    cols = min(3, max(k, 1))
    rows = max(1, math.ceil(k / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4.4 * cols, 4.0 * rows), squeeze=False)
    for i in range(rows * cols):
        ax = axes[i // cols][i % cols]
        if i >= k:
            ax.axis("off")
            continue
        mask = frames["future_mask"][i].astype(bool)
        gt = np.cumsum(frames["gt_delta"][i], axis=0)[mask]
        pred = np.cumsum(frames["pred_delta"][i], axis=0)
        ax.plot(-gt[:, 1], gt[:, 0], "k-", lw=2, label="reference")
        ax.plot(-pred[:, 1], pred[:, 0], "-", color="tab:blue", lw=1.5, label="predicted")
        ax.plot([0], [0], "k^", ms=8)
        state = int(frames["tl_state"][i])
        if frames["stop_line_capped"][i]:
            rho = float(frames["stop_line_rho"][i])
            s, c = frames["stop_line_sincos"][i]
            along = np.array([-s, c])  # direction of the line
            p0, p1 = np.array([rho, 0.0]) - 6 * along, np.array([rho, 0.0]) + 6 * along
            ax.plot([-p0[1], -p1[1]], [p0[0], p1[0]], color=TL_COLORS[state], lw=4, alpha=0.8, label="stop line")
        top = max(10.0, float(np.abs(gt[:, 0]).max()) if len(gt) else 10.0, float(pred[:, 0].max()))
        ax.set_xlim(-top / 3, top / 3)
        ax.set_ylim(-2, top * 1.05)
        title = f"{frames['sample_id'][i]}\nTL GT: {TL_NAMES[state]}"
        if "pred_tl_present" in frames:
            p, r = float(frames["pred_tl_present"][i]), float(frames["pred_tl_red"][i])
            guess = "none" if p < 0.5 else ("red" if r >= 0.5 else "green")
            title += f" | PRED: {guess} (p={p:.2f}, red={r:.2f})"
        ax.set_title(title, fontsize=8)
        ax.set_xlabel("lateral (m, right +)")
        ax.set_ylabel("forward (m)")
        inset = ax.inset_axes([0.62, 0.05, 0.36, 0.3])
        t = np.arange(1, 51) * 0.1
        gs = np.linalg.norm(frames["gt_delta"][i], axis=1) / 0.1
        ps = np.linalg.norm(frames["pred_delta"][i], axis=1) / 0.1
        inset.plot(t[mask], gs[mask], "k-", lw=1)
        inset.plot(t, ps, "-", color="tab:blue", lw=1)
        inset.set_title("speed (m/s)", fontsize=6)
        inset.tick_params(labelsize=5)
        if i == 0:
            ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    return fig


def bounds_figure(metrics: list[tuple[str, str]], conditions: dict[str, list[dict]], path: Path,
                  floor: list[dict] | None = None, ceiling: list[dict] | None = None,
                  floor_label: str = "blind (floor)", ceiling_label: str = "oracle (ceiling)") -> Path:
    """Where each condition lies between the floor and the ceiling, one panel per headline metric.

    Args:
        metrics: (label, key) per panel.
        conditions: condition name -> one results dict per seed (``{key: {"value", "ci95", "n"}}``). One seed
            draws the value with its 95% CI; several draw one point per seed and their mean as a bar.
        floor, ceiling: the bounds' results per seed; each panel draws their (mean) value as a dashed line.
    """
    names = list(conditions)
    cols = min(4, len(metrics))
    rows = math.ceil(len(metrics) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 2.9 * rows), squeeze=False)
    x = np.arange(len(names))
    for ax, (label, key) in zip(axes.flat, metrics):
        for i, name in enumerate(names):
            runs = [r.get(key) for r in conditions[name] if r.get(key) and r[key].get("value") is not None]
            vals = [e["value"] for e in runs if not math.isnan(e["value"])]
            if len(runs) == 1 and vals:
                e = runs[0]
                lo, hi = (e.get("ci95") or [None, None])[:2]
                err = None if lo is None or hi is None else [[max(vals[0] - lo, 0)], [max(hi - vals[0], 0)]]
                ax.errorbar([i], vals, yerr=err, fmt="o", color="tab:blue", capsize=3)
            elif vals:
                jitter = np.linspace(-0.12, 0.12, len(vals)) if len(vals) > 1 else [0.0]
                ax.plot(i + np.asarray(jitter), vals, "o", color="tab:blue", alpha=0.8, ms=4)
                ax.hlines(np.mean(vals), i - 0.25, i + 0.25, color="tab:blue")
        for bound, style, blabel in ((floor, ("tab:gray", "--"), floor_label),
                                     (ceiling, ("tab:green", "--"), ceiling_label)):
            vals = [r[key]["value"] for r in bound or [] if r.get(key) and r[key].get("value") is not None
                    and not math.isnan(r[key]["value"])]
            if vals:
                ax.axhline(float(np.mean(vals)), color=style[0], linestyle=style[1], label=blabel)
        ax.set_xticks(x, names, rotation=30, ha="right", fontsize=8)
        ax.set_title(label, fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    for ax in list(axes.flat)[len(metrics):]:
        ax.axis("off")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="upper right", fontsize=8)
    fig.suptitle("Conditions between the floor (blind) and the ceiling (oracle): value and 95% CI, or one "
                 "point per seed", fontsize=10)
    fig.tight_layout()
    return save(fig, path)


def paired_figure(panels: list[tuple[str, list[tuple[str, dict[int, float], float, float, float]]]],
                  path: Path) -> Path:
    """Paired differences per metric: one panel per metric, one row per comparison, a dot per seed's
    within-seed difference, and the mean with its seed-level CI (Student's t; ``stats.py``) as a bar; 0 dashed.

    ``panels``: [(metric label, [(comparison label, {seed: difference}, mean, low, high), ...]), ...]."""
    rows = max(len(p[1]) for p in panels)
    # A grid of three columns, so that every label stays readable at a browser's width.
    ncols = min(3, len(panels))
    nrows = math.ceil(len(panels) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(5.6 * ncols, (0.45 * rows + 1.5) * nrows), squeeze=False)
    for ax in axes.flat[len(panels):]:
        ax.set_visible(False)
    for ax, (title, comparisons) in zip(axes.flat, panels):
        for i, (_, per_seed, mean, low, high) in enumerate(comparisons):
            y = len(comparisons) - 1 - i
            ax.scatter(list(per_seed.values()), [y] * len(per_seed), s=16, color="0.45", zorder=3)
            if math.isfinite(low) and math.isfinite(high):
                ax.plot([low, high], [y, y], color="tab:blue", linewidth=2.5, zorder=2)
            ax.plot([mean], [y], marker="D", color="tab:blue", markersize=6, zorder=4)
        ax.axvline(0.0, color="0.3", linestyle="--", linewidth=0.8)
        ax.set_yticks(range(len(comparisons)), [c[0] for c in comparisons][::-1], fontsize=10)
        ax.set_title(title, fontsize=11)
        ax.tick_params(axis="x", labelsize=9)
    fig.suptitle("Paired differences (condition - reference): dots = seeds, bar = mean with 95% CI", fontsize=11)
    fig.tight_layout(rect=(0.0, 0.0, 1.0, 1.0 - 0.45 / fig.get_figheight()))  # room for the title above the grid
    return save(fig, path)
