"""The report's opening section: paired comparisons across seeds (``stats.py``), as verdict tables, the
power lines and the paired-differences figure.

Each condition is compared with the Baseline of the same seed, and every condition with the blind floor
and the oracle ceiling of the same seed; a condition trained with recovery frames, or fine-tuned with
DAgger, with the same condition without. Runs are grouped by condition (the run name without ``-seedN``);
a seed one side lacks is named and left out of that pair.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

from redlight.report import figures
from redlight.report.stats import (
    PAPER_EFFECTS,
    PairedComparison,
    SequenceSums,
    StatsConfig,
    paired_comparison,
    same_seed_spread,
)

PREFIX = "test/"
PAIRED_KEYS = [("red-light overshoot", "rule/red_overshoot"), ("TL ADE@3s (m)", "tl/ade@3s"),
               ("non-TL ADE@3s (m)", "nontl/ade@3s"), ("green false stop", "rule/green_false_stop"),
               ("probe: travel green - red @5s (m)", "probe/travel_delta@5s"),
               ("decision frames: red overshoot", "rule/decision/red_overshoot"),
               ("decision frames at red (not amber): red overshoot", "rule/decision/red/red_overshoot"),
               ("red-wait creep", "rule/red_wait_creep"),
               ("curve lateral error @2s (over the expert's)", "path/curve_lateral_error@2s"),
               ("curve entries: lateral error @2s", "path/curve_entry_lateral_error@2s")]
"""The headline metrics the paired section resolves: the statistics issue's five, then the decision-slice
metrics, where only the light tells a policy what to do (the red decision frames also at red alone: at amber
every condition goes, the ceiling included), then curve following (what predicts leaving the road in
closed loop; its gain's direction is not one-sided, so the error is paired), overall and on curve entries, where
continuing the vehicle's own curvature scores nothing."""


def condition_of(run) -> str:
    return re.sub(r"-seed\d+", "", run.name)


def _by_condition(runs) -> dict[str, dict[int, object]]:
    out: dict[str, dict[int, object]] = {}
    for r in runs:
        out.setdefault(condition_of(r), {})[r.draw] = r
    return out


VARIANT_SUFFIXES = ("_recovery", "_dagger", "_finetune")
"""A condition trained with recovery frames (``experiments/*_recovery``), fine-tuned with DAgger
(``redlight dagger --evaluate``) or by DAgger's control (``--fine_tune_only``) is named after its condition
plus one of these and compared with that condition; a DAgger run also with its control, which holds the
same extra training (DAgger's own effect)."""


def comparisons(runs) -> list[tuple[str, str]]:
    """(reference condition, condition) pairs: each method condition vs Baseline, every non-floor condition vs
    the floor, every non-ceiling condition vs the ceiling, and each variant (recovery-trained, DAgger
    fine-tuned) vs the same condition without."""
    groups = _by_condition(runs)
    first = {name: next(iter(g.values())) for name, g in groups.items()}
    plain = [n for n, r in first.items() if not r.is_variant]
    baseline = [n for n in plain if first[n].is_baseline]
    floor = [n for n in plain if first[n].is_blind]
    ceiling = [n for n in plain if first[n].is_oracle]
    method = [n for n in plain if not first[n].is_bound]
    out = []
    for ref in baseline[:1]:
        out += [(ref, n) for n in method if n != ref]
    for ref in floor[:1]:
        out += [(ref, n) for n in plain if n != ref and not first[n].is_blind]
    for ref in ceiling[:1]:
        out += [(n, ref) for n in plain if n != ref and not first[n].is_oracle]  # ceiling - condition
    for name, run in first.items():
        for suffix in VARIANT_SUFFIXES:
            without = name.removesuffix(suffix)
            if run.is_variant and without != name and without in groups:
                out.append((without, name))
        control = name.removesuffix("_dagger") + "_finetune"
        if name.endswith("_dagger") and run.is_dagger and control in groups:
            out.append((control, name))
    return list(dict.fromkeys(out))  # the floor-ceiling pair comes from both loops: once is enough


def _cell(value: float, digits: int = 3) -> str:
    return "n/a" if value is None or not math.isfinite(value) else f"{value:+.{digits}f}"


def paired_section(runs, out: Path, cfg: StatsConfig = StatsConfig()) -> list[str]:  # noqa: B008
    """Markdown lines of the paired section (empty when the sweep has no pair of conditions), and
    ``paired.png`` in ``out``."""
    pairs = comparisons(runs)
    if not pairs:
        return []
    groups = _by_condition(runs)
    sums = {name: {seed: SequenceSums.load(r.folder) for seed, r in g.items()} for name, g in groups.items()}
    lacking = sorted(r.name for name, g in groups.items() for seed, r in g.items() if sums[name][seed] is None)
    seeds = sorted({s for g in groups.values() for s in g})
    md = ["## Verdicts: paired comparisons across seeds", "",
          f"Seeds {', '.join(map(str, seeds))}. Each Δ is condition - reference within one seed (the same initial "
          "weights in every shared module, the same data order and test sequences); the mean's 95% CI is "
          "Student's t over the per-seed differences (calibrated at few seeds; each seed's difference carries its "
          "test sequences' noise in); the verdict is better / worse when that CI excludes 0, else unresolved, and "
          "fewer than three seeds give none. k/n counts the seeds on which the condition is better: a "
          "description, not evidence (3/3 happens 1 time in 8 with no effect). MDD: the smallest difference "
          "these seeds detect with 80% power (t test).", ""]
    missing_lines = []
    for ref, name in pairs:
        for side, other in ((ref, name), (name, ref)):
            for seed in sorted(set(groups[other]) - set(groups[side])):
                missing_lines.append(f"- {side} has no seed {seed} (run {groups[other][seed].name} has no partner): "
                                     f"{ref} vs {name} pairs only the seeds both have.")
    md += sorted(set(missing_lines))
    if lacking:
        md.append(f"- no per-sequence sums (tested before they were written, rerun `redlight test`): "
                  f"{', '.join(lacking)}; their pairs are left out.")
    if missing_lines or lacking:
        md.append("")
    head = md
    md, panels = verdict_tables(pairs, groups, sums, PAIRED_KEYS, PREFIX, cfg)
    if panels:  # the figure first, then the tables it was drawn from
        figures.paired_figure(panels, out / "paired.png")
        head += [PAIRED_FIGURE, ""]
    return head + md


def verdict_tables(pairs: list[tuple[str, str]], groups: dict, sums: dict[str, dict[int, SequenceSums | None]],
                   keys: list[tuple[str, str]], prefix: str = PREFIX, cfg: StatsConfig = StatsConfig(),  # noqa: B008
                   level: str = "###") -> tuple[list[str], list[tuple[str, list]]]:
    """One verdict table per metric of ``keys`` ((label, key) pairs; ``prefix`` + key is the column of
    ``sums``, condition -> seed -> per-unit sums) over the (reference, condition) ``pairs``, with the power
    line where the paper states the effect; and the paired figure's panels. Metrics no pair reports are
    left out."""
    md, panels = [], []
    for label, key in keys:
        rows, panel, power = [], [], None
        for ref, name in pairs:
            a = {s: v for s, v in sums[ref].items() if v is not None}
            b = {s: v for s, v in sums[name].items() if v is not None}
            result = paired_comparison(a, b, prefix + key, cfg)
            if result is None:
                continue
            title = f"{name} - {ref}"
            per_seed = ", ".join(f"{_cell(result.per_seed[s])}" for s in sorted(result.per_seed))
            rows.append(f"| {title} | {per_seed} | {_cell(result.mean)} [{_cell(result.low)}, {_cell(result.high)}] "
                        f"| {result.better}/{result.n} | {result.verdict} | {result.mdd:.3f} |")
            panel.append((title, result.per_seed, result.mean, result.low, result.high))
            if key in PAPER_EFFECTS and _all(groups[ref], "is_baseline") and _all(groups[name], "is_full"):
                power = _power_line(label, key, result, cfg)  # the paper's effect is Full vs Baseline
        if not rows:
            continue
        md += [f"{level} {label}", "",
               "| comparison | Δ per seed | mean Δ [95% CI] | k/n better | verdict | MDD (80%) |",
               "|---|---|---|---|---|---|", *rows, ""]
        if power:
            md += [power, ""]
        panels.append((label, panel))
    return md, panels


PAIRED_FIGURE = "![paired differences](paired.png)"

MATRIX_KEYS = [("decision: red overshoot", "rule/decision/red_overshoot"), ("red overshoot", "rule/red_overshoot"),
               ("probe: travel green - red @5s (m)", "probe/travel_delta@5s"), ("TL ADE@3s (m)", "tl/ade@3s"),
               ("non-TL ADE@3s (m)", "nontl/ade@3s"), ("curve lateral error @2s", "path/curve_lateral_error@2s")]
"""The verdict matrix's columns: what the report answers first (the light at decision points, the probe, the
displacement and curve following that decide closed loop)."""


def verdict_matrix(runs, cfg: StatsConfig = StatsConfig()) -> list[str]:  # noqa: B008
    """The report's first table: every condition against Baseline (of the same seeds) on ``MATRIX_KEYS``, each
    cell the mean paired difference, its 95% CI and the verdict (better, worse, unresolved, or one seed);
    empty without a Baseline and another condition."""
    groups = _by_condition(runs)
    pairs = [(ref, name) for ref, name in comparisons(runs) if _all(groups[ref], "is_baseline")]
    if not pairs:
        return []
    sums = {name: {seed: SequenceSums.load(r.folder) for seed, r in g.items()} for name, g in groups.items()}
    seeds = sorted({s for g in groups.values() for s in g})
    pooled = any(isinstance(s, str) for s in seeds)
    rows, spread_rows = [], []
    for ref, name in pairs:
        cells, spreads = [], []
        for _, key in MATRIX_KEYS:
            a = {s: v for s, v in sums[ref].items() if v is not None}
            b = {s: v for s, v in sums[name].items() if v is not None}
            result = paired_comparison(a, b, PREFIX + key, cfg) if a and b else None
            cells.append("n/a" if result is None else f"{_cell(result.mean)} [{_cell(result.low)}, "
                         f"{_cell(result.high)}] {result.verdict}")
            if pooled:
                within, overall, shared = same_seed_spread(result.per_seed) if result else (math.nan,) * 2 + (0,)
                spreads.append("n/a" if not shared else f"{within:.3f} / {overall:.3f}")
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
        spread_rows.append(f"| {name} | " + " | ".join(spreads) + " |")
    draws = "draws (seed@machine)" if pooled else "Seeds"
    md = ["## Verdicts against Baseline", "",
          f"{draws} {', '.join(map(str, seeds))}: each cell is the condition's mean paired difference from Baseline "
          "(condition - Baseline within a seed) with its 95% CI and the verdict; lower is better but for the "
          "probe's travel difference. The tables below give every comparison and seed.", "",
          "| condition | " + " | ".join(label for label, _ in MATRIX_KEYS) + " |",
          "|---" * (len(MATRIX_KEYS) + 1) + "|", *rows, ""]
    if pooled:
        md += ["Same seed on other machines: the sd of the per-draw differences among draws of one seed "
               "(pooled over the seeds that ran on several machines) / the sd over all draws. Near-equal sds say "
               "another machine redraws the training noise as another seed does; a same-seed sd well below the "
               "other says draws of one seed are correlated and the pooled verdicts overstate the evidence.", "",
               "| condition | " + " | ".join(label for label, _ in MATRIX_KEYS) + " |",
               "|---" * (len(MATRIX_KEYS) + 1) + "|", *spread_rows, ""]
    return md


def _all(group: dict, flag: str) -> bool:
    return all(getattr(r, flag) for r in group.values())


def _power_line(label: str, key: str, result: PairedComparison, cfg: StatsConfig) -> str:
    before, after = PAPER_EFFECTS[key]
    effect = after - before
    needed = result.seeds_needed(effect, cfg)
    seeds = ("cannot be sized from one seed (no between-seed variance)" if math.isnan(needed)
             else f"needs {needed:.0f} seed(s) at {100 * cfg.power:.0f}% power")
    return (f"Power, {label}: σ within a seed {result.sigma_within:.4f}, between seeds "
            f"{'n/a' if math.isnan(result.sigma_between) else f'{result.sigma_between:.4f}'}; the paper's effect "
            f"({before:g} -> {after:g}, Δ {effect:+.3f}) {seeds}; these {result.n} seed(s) detect "
            f"|Δ| >= {result.mdd:.3f}.")
