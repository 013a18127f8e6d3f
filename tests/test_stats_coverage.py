"""Coverage of the report's seed-level interval at few seeds, simulated through the code the report runs
(``paired_comparison`` on per-sequence sums): grids with a known mean difference, a between-seed effect of
spread σ_b and within-seed noise from the test sequences.

The t interval must cover the known difference 0.93-0.97 of the time at 3, 5 and 10 seeds with normal seed
effects; the hierarchical bootstrap's percentile interval (the report's interval before) must fail the same
check at 3 seeds, which is what makes this test able to fail. The bimodal case (every seed's effect ±σ_b) is
recorded beside it with a looser floor: at 3 seeds all three land on one side a quarter of the time, their
spread then shows only the within-seed noise, and the interval covers about 0.90 (0.94 at 5, 0.95 at 10).
"""

from __future__ import annotations

import numpy as np
import pytest

from redlight.report.stats import SequenceSums, StatsConfig, paired_comparison

KEY = "test/rule/decision/red_overshoot"
TRUE_DIFFERENCE = -0.10
SIGMA_BETWEEN = 0.08
SEQUENCES, FRAMES = 16, 4
NOISE = 0.25  # per-frame noise of each side; σ_w of a seed's difference is about NOISE·sqrt(2/64) = 0.044


def _grid(rng: np.random.Generator, seeds: int, bimodal: bool) -> tuple[dict, dict]:
    """One grid: ``seeds`` paired (reference, condition) runs on the same test sequences."""
    counts = np.full((SEQUENCES, 1), float(FRAMES))
    groups = np.arange(SEQUENCES)
    reference, condition = {}, {}
    for s in range(seeds):
        effect = SIGMA_BETWEEN * (rng.choice([-1.0, 1.0]) if bimodal else rng.normal())
        base = rng.uniform(0.2, 0.8)  # the seed's level, shared by both conditions (it cancels in the pair)
        ref = base + NOISE * rng.normal(size=(SEQUENCES, FRAMES))
        cond = base + TRUE_DIFFERENCE + effect + NOISE * rng.normal(size=(SEQUENCES, FRAMES))
        reference[s] = SequenceSums(groups, [KEY], ref.sum(axis=1, keepdims=True), counts, [False])
        condition[s] = SequenceSums(groups, [KEY], cond.sum(axis=1, keepdims=True), counts, [False])
    return reference, condition


def coverage(seeds: int, grids: int, interval: str, bimodal: bool = False, seed: int = 0) -> float:
    """The share of ``grids`` simulated grids whose 95% interval holds ``TRUE_DIFFERENCE``."""
    rng = np.random.default_rng([seed, seeds, int(bimodal)])
    cfg = StatsConfig(resamples=200, interval=interval)
    hits = 0
    for _ in range(grids):
        result = paired_comparison(*_grid(rng, seeds, bimodal), KEY, cfg)
        hits += result.low <= TRUE_DIFFERENCE <= result.high
    return hits / grids


@pytest.mark.parametrize("seeds", [3, 5, 10])
def test_the_t_interval_holds_its_level_at_few_seeds(seeds):
    observed = coverage(seeds, grids=1000, interval="t")
    assert 0.93 <= observed <= 0.97, f"{seeds} seeds: the 95% interval covered {observed:.3f}"


@pytest.mark.parametrize("seeds", [3, 5, 10])
def test_bimodal_seed_effects_do_not_make_the_t_interval_short(seeds):
    observed = coverage(seeds, grids=600, interval="t", bimodal=True)
    print(f"bimodal seed effects, {seeds} seeds: t interval coverage {observed:.3f}")
    floor = 0.88 if seeds == 3 else 0.92
    assert floor <= observed <= 0.99, f"{seeds} seeds, bimodal: the 95% interval covered {observed:.3f}"


def test_the_bootstrap_percentile_interval_fails_the_same_check_at_three_seeds():
    observed = coverage(3, grids=400, interval="bootstrap")
    print(f"hierarchical bootstrap percentile interval, 3 seeds: coverage {observed:.3f}")
    assert observed < 0.90, f"the bootstrap interval covered {observed:.3f}: the coverage check cannot fail"


def test_the_verdict_follows_the_interval_not_the_sign_count():
    """3 of 3 seeds better, but so spread that the t interval holds 0: unresolved, whatever k/n says."""
    counts = np.full((4, 1), 1.0)
    groups = np.arange(4)
    ref = {s: SequenceSums(groups, [KEY], np.full((4, 1), 0.5), counts, [False]) for s in range(3)}
    cond = {s: SequenceSums(groups, [KEY], np.full((4, 1), 0.5 + d), counts, [False])
            for s, d in enumerate((-0.01, -0.02, -0.30))}
    result = paired_comparison(ref, cond, KEY, StatsConfig(resamples=100))
    # By hand: mean -0.11, sd 0.16462, t_{0.975, 2} = 4.3027 -> half width 0.40893.
    assert result.better == 3 and result.verdict == "unresolved"
    assert result.low == pytest.approx(-0.11 - 0.40893, abs=1e-4)
    assert result.high == pytest.approx(-0.11 + 0.40893, abs=1e-4)
    old = paired_comparison(ref, cond, KEY, StatsConfig(resamples=2000, interval="bootstrap"))
    assert old.verdict == "better"  # the percentile interval's seed level spans only the three points
