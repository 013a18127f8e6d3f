"""Seed variance of a grid's headline metrics, for choosing variance reducers and seed counts.

``python -m redlight.report.variance runs/2x2 [--variant raw]`` prints, per condition and headline metric, the
mean and the sample sd over seeds of the metric (what a rerun of one condition redraws), and per comparison
with Baseline the between-seed σ_b of the paired difference (``stats.paired_comparison``: the spread of the
per-seed differences beyond the test sequences' noise) with the seeds its effect would need. ``--variant
NAME`` reads each run's ``<run>/NAME/`` test instead of the run's own (``redlight test ... --model.metrics_path
<run>/NAME/metrics.json``, e.g. the trained weights of a fit that averages them), so two ways of testing the
same fits compare on the same seeds.
"""

from __future__ import annotations

import argparse
import json
import math
import re
from pathlib import Path

import numpy as np

from redlight.report.stats import SequenceSums, StatsConfig, paired_comparison

HEADLINE = [("decision frames: red overshoot", "test/rule/decision/red_overshoot"),
            ("red overshoot", "test/rule/red_overshoot"),
            ("probe: travel green - red @5s (m)", "test/probe/travel_delta@5s"),
            ("TL ADE@3s (m)", "test/tl/ade@3s")]
"""The headline metrics whose seed variance the grid's verdicts depend on (issue 43's four)."""


def grid_folders(sweep_dir: Path, variant: str | None = None) -> dict[str, dict[int, Path]]:
    """condition -> seed -> the folder holding that run's test (``<run>`` or ``<run>/<variant>``), for runs
    named ``<condition>-seed<N>`` with a ``metrics.json`` there."""
    out: dict[str, dict[int, Path]] = {}
    for run in sorted(p for p in Path(sweep_dir).iterdir() if p.is_dir()):
        match = re.fullmatch(r"(.+)-seed(\d+)", run.name)
        folder = run / variant if variant else run
        if match and (folder / "metrics.json").is_file():
            out.setdefault(match.group(1), {})[int(match.group(2))] = folder
    return out


def seed_spread(folders: dict[str, dict[int, Path]], seeds: list[int] | None = None) -> dict:
    """{condition: {key: (mean, sd over seeds, n)}} over ``seeds`` (default: each condition's own)."""
    out = {}
    for condition, runs in folders.items():
        chosen = [s for s in sorted(runs) if seeds is None or s in seeds]
        row = {}
        for _, key in HEADLINE:
            values = [v for s in chosen if (v := _value(runs[s], key)) is not None]
            arr = np.asarray(values, dtype=np.float64)
            row[key] = (float(arr.mean()) if len(arr) else math.nan,
                        float(arr.std(ddof=1)) if len(arr) > 1 else math.nan, len(arr))
        out[condition] = row
    return out


def paired_spread(folders: dict[str, dict[int, Path]], reference: str = "baseline",
                  seeds: list[int] | None = None, cfg: StatsConfig = StatsConfig()) -> dict:  # noqa: B008
    """{condition: {key: PairedComparison}} of each condition against ``reference`` over ``seeds``."""
    def sums(condition):
        return {s: v for s, f in folders[condition].items() if (seeds is None or s in seeds)
                and (v := SequenceSums.load(f)) is not None}

    if reference not in folders:
        return {}
    ref = sums(reference)
    return {c: {key: paired_comparison(ref, sums(c), key, cfg) for _, key in HEADLINE}
            for c in folders if c != reference}


def _value(folder: Path, key: str) -> float | None:
    value = json.loads((folder / "metrics.json").read_text()).get(key, {}).get("value")
    return None if value is None or not math.isfinite(value) else float(value)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("sweep_dir", type=Path)
    parser.add_argument("--variant", help="read <run>/VARIANT/metrics.json instead of the run's own")
    parser.add_argument("--seeds", help="comma-separated seeds (default: every seed each condition has)")
    args = parser.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")] if args.seeds else None
    folders = grid_folders(args.sweep_dir, args.variant)
    print(f"## {args.sweep_dir} ({args.variant or 'as tested'}): mean ± sd over seeds (n)\n")
    print("| condition | " + " | ".join(label for label, _ in HEADLINE) + " |")
    print("|---" * (len(HEADLINE) + 1) + "|")
    for condition, row in seed_spread(folders, seeds).items():
        print(f"| {condition} | " + " | ".join(f"{m:.3f} ± {sd:.3f} ({n})" for m, sd, n in row.values()) + " |")
    print("\n## paired with baseline: mean Δ [95% CI], σ_b of Δ, σ_w\n")
    print("| condition | " + " | ".join(label for label, _ in HEADLINE) + " |")
    print("|---" * (len(HEADLINE) + 1) + "|")
    for condition, row in paired_spread(folders, seeds=seeds).items():
        cells = ["n/a" if r is None else f"{r.mean:+.3f} [{r.low:+.3f}, {r.high:+.3f}] σ_b {r.sigma_between:.3f} "
                 f"σ_w {r.sigma_within:.3f}" for r in row.values()]
        print(f"| {condition} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
