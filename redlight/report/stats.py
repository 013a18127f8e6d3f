"""Paired comparisons across seeds: within-seed differences, a calibrated seed-level interval, sign counts,
verdicts and power. The tables and figures of the report read these; nothing here formats text.

Why paired: every condition of one seed shares its initial weights module by module (``model/init.py``),
its data order and its test frames, so most of the seed-to-seed spread is shared and cancels in the
within-seed difference. Reading conditions as unpaired means ± std over seeds throws that away.

The hierarchical bootstrap follows the two sources of variation a rerun would redraw: each resample draws S
seeds with replacement out of the S both conditions have, then, within each drawn seed, the test sequences
with replacement (the same draw for both conditions: they were scored on the same sequences), and averages
the drawn seeds' differences of the ratio estimates Σ value·mask / Σ denominator (the mask, or weight·mask
for a ``Spec.weight`` ratio), with the sequence (not the frame) as the inner unit because frames of one
sequence are correlated. It gives each seed's within-seed spread σ_w and the one-seed interval. Following
Bouthillier et al., a seed redraws the initial weights and the data order together; the dataset itself
(world seed) is held fixed, so the verdicts are about training randomness and test-sequence sampling, not
about other worlds. A run on another kind of CPU is another draw of the training noise (the kernels round
differently): the report pools such runs as (seed, machine) draws, each paired within its machine.

The interval of the mean over seeds (``StatsConfig.interval = "t"``, the default) is Student's t on the S
per-seed differences: mean ± t_{1-α/2, S-1} · sd / sqrt(S). It is a random-effects interval: each seed's
difference is d_s = Δ + b_s + e_s, with b_s the seed's own effect (variance σ_b², what a rerun redraws) and
e_s its within-seed estimation error (variance σ_w², the test sequences). The sample variance of the d_s
estimates σ_b² + σ_w², the whole variance of one seed's difference, so the within-seed uncertainty is carried
in without a separate estimate, and the t quantile with S - 1 degrees of freedom pays for estimating that
variance from S points. With normal b_s and e_s it covers exactly its level at every S ≥ 2;
``tests/test_stats_coverage.py`` simulates grids through ``paired_comparison`` and checks 0.93-0.97 at S = 3,
5 and 10, and records the bimodal case (b_s = ±σ_b). The hierarchical bootstrap's percentile interval
(``interval = "bootstrap"``, what the report used before) is kept for comparison only: its seed level
resamples S values with replacement, which at S = 3 has 10 distinct draws and under-covers (about 0.73 at a
nominal 0.95; the same test shows it). The bootstrap still gives each seed's within-seed spread (σ_w below)
and the one-seed interval. The verdict (better / worse) is the calibrated interval excluding 0; k of n seeds
better is a description only (3/3 has probability 1/8 with no effect at all).

Power: the paired mean over S seeds has variance (σ_b² + σ_w²) / S, with σ_w² the within-seed
(sequence-bootstrap) variance of one seed's difference and σ_b² the between-seed variance of the true
difference (the spread of the per-seed differences beyond what σ_w² explains). The minimum detectable
difference at power 1 - β and two-sided level α is λ_S · sqrt((σ_b² + σ_w²) / S), with λ_S the noncentrality
at which the verdict's t test has power 1 - β (about t_{1-α/2, S-1} + t_{1-β, S-1}; 5.65 at S = 3 against the
normal quantiles' 2.80, which claim about half the MDD the verdict can actually detect at three seeds).
"""

from __future__ import annotations

import functools
import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from statistics import NormalDist
from typing import Literal

import numpy as np
from scipy import integrate as scipy_integrate
from scipy import optimize as scipy_optimize
from scipy import stats as scipy_stats

from redlight.metrics.results import SEQUENCE_SUMS_FILE

PAPER_EFFECTS = {"rule/red_overshoot": (0.073, 0.068), "tl/ade@3s": (0.274, 0.247)}
"""The paper's own effects (Baseline -> Full): red-light overshoot 7.3% -> 6.8%, TL ADE@3s 0.274 -> 0.247 m.
The report says how many seeds would resolve each at this project's measured variances."""


@dataclass(frozen=True)
class StatsConfig:
    """Attributes:
    resamples: hierarchical bootstrap resamples.
    seed: the bootstrap's generator seed (results are deterministic).
    level: two-sided confidence level of the CIs and of the verdicts.
    power: the power at which the minimum detectable difference is stated.
    min_seeds: the fewest paired seeds that give a verdict. The t interval is calibrated from two seeds on,
        but with one degree of freedom its quantile is 12.7: a project policy, not a statistical limit.
    interval: the seed-level interval of the mean difference: ``t`` (Student's t on the per-seed
        differences, calibrated at few seeds; the default) or ``bootstrap`` (the hierarchical bootstrap's
        percentile interval, which under-covers at few seeds; kept to compare).
    """

    resamples: int = 2000
    seed: int = 0
    level: float = 0.95
    power: float = 0.80
    min_seeds: int = 3
    interval: Literal["t", "bootstrap"] = "t"


@dataclass
class SequenceSums:
    """One run's test metrics as per-sequence sums: ``groups`` (G,) sequence ids, ``sums``/``counts`` (G, M)
    for the keys ``keys`` (M,), with each key's direction ``higher_is_better``. ``counts`` are each key's
    denominators: frame counts for a mean, sums of the weight for a ``Spec.weight`` ratio."""

    groups: np.ndarray
    keys: list[str]
    sums: np.ndarray
    counts: np.ndarray
    higher_is_better: list[bool]

    @classmethod
    def load(cls, folder: str | Path) -> SequenceSums | None:
        """The run folder's ``metrics_sequences.npz``, or None for a run tested before it existed."""
        path = Path(folder) / SEQUENCE_SUMS_FILE
        if not path.is_file():
            return None
        with np.load(path, allow_pickle=False) as data:
            return cls(data["groups"], [str(k) for k in data["keys"]], data["sums"], data["counts"],
                       [bool(h) for h in data["higher_is_better"]])

    def column(self, key: str) -> tuple[np.ndarray, np.ndarray] | None:
        """(sums, counts) of ``key`` per sequence, or None if this run does not report it."""
        if key not in self.keys:
            return None
        j = self.keys.index(key)
        return self.sums[:, j].astype(np.float64), self.counts[:, j].astype(np.float64)


def _ratio(weights: np.ndarray, sums: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Σ w·S / Σ w·C along the last axis of ``weights`` (NaN where the denominator is 0)."""
    num, den = weights @ sums, weights @ counts
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)


@dataclass
class PairedSeed:
    """One seed's paired difference (condition - reference) on the sequences both were scored on."""

    seed: int
    difference: float
    a: tuple[np.ndarray, np.ndarray]  # reference (sums, counts) per shared sequence
    b: tuple[np.ndarray, np.ndarray]  # condition


def pair_seed(seed: int, reference: SequenceSums, condition: SequenceSums, key: str) -> PairedSeed | None:
    """The two runs of one seed aligned on their shared sequences; None when either lacks ``key``."""
    ra, rb = reference.column(key), condition.column(key)
    if ra is None or rb is None:
        return None
    shared, ia, ib = np.intersect1d(reference.groups, condition.groups, return_indices=True)
    if len(shared) == 0:
        return None
    a = (ra[0][ia], ra[1][ia])
    b = (rb[0][ib], rb[1][ib])
    ones = np.ones(len(shared))
    return PairedSeed(seed, float(_ratio(ones, *b) - _ratio(ones, *a)), a, b)


@dataclass
class PairedComparison:
    """condition - reference over seeds for one metric.

    ``per_seed``: {seed: difference}; ``mean`` with its CI (``low``, ``high``): Student's t over the seeds
    (``StatsConfig.interval``), or with one seed the within-seed bootstrap's percentile interval;
    ``better`` / ``n``: seeds on which the condition is better (by the metric's direction) / seeds paired;
    ``verdict``: ``better``, ``worse`` or ``unresolved`` at the CI's level, given at least ``min_seeds``
    seeds (``one seed`` when n = 1: its CI is the within-seed one only); ``sigma_within`` and
    ``sigma_between``: the standard deviations of the power model (between is NaN with one seed); ``mdd``:
    the minimum detectable difference at the configured power for these seeds and frames; ``missing``: seeds only one
    side has.
    """

    key: str
    per_seed: dict[int, float]
    mean: float
    low: float
    high: float
    better: int
    n: int
    verdict: str
    sigma_within: float
    sigma_between: float
    mdd: float
    missing: dict[str, list[int]]

    def seeds_needed(self, effect: float, cfg: StatsConfig = StatsConfig()) -> float:  # noqa: B008
        """Seeds that would detect ``effect`` at ``cfg.power`` (NaN when the between-seed variance is
        unknown, i.e. from one seed)."""
        return seeds_needed(effect, self.sigma_within, self.sigma_between, cfg)


def z_sum(cfg: StatsConfig) -> float:
    """z_{1-α/2} + z_{power}: 1.96 + 0.84 = 2.80 at the defaults (the large-S limit of ``t_sum``)."""
    normal = NormalDist()
    return normal.inv_cdf(1.0 - (1.0 - cfg.level) / 2.0) + normal.inv_cdf(cfg.power)


@functools.lru_cache(maxsize=1024)
def t_sum(seeds: int, cfg: StatsConfig = StatsConfig()) -> float:  # noqa: B008
    """The MDD's multiplier of sqrt((σ_b² + σ_w²) / S): the noncentrality at which the two-sided t test on S
    per-seed differences (the verdict's interval) rejects with probability ``cfg.power``. About
    t_{1-α/2, S-1} + t_{power, S-1} (that sum gives only 0.76 power at S = 3), exactly solved on the noncentral
    t: 5.65 at S = 3, 3.76 at S = 5 and 3.15 at S = 10 at the defaults, against ``z_sum``'s 2.80 (its large-S
    limit). ``z_sum`` for S < 2 (no degrees of freedom: a lower bound)."""
    if seeds < 2:
        return z_sum(cfg)
    df = seeds - 1
    critical = scipy_stats.t.ppf(1.0 - (1.0 - cfg.level) / 2.0, df)

    def shortfall(ncp: float) -> float:
        # P(|Z + ncp| > c·sqrt(V/df)) with V ~ χ²(df): the noncentral t's two tails, integrated over V (scipy's
        # nct returns NaN at one degree of freedom).
        # V's quantile u in (0, 1) is the variable: a finite range whatever df.
        def rejects(u: float) -> float:
            edge = critical * math.sqrt(scipy_stats.chi2.ppf(u, df) / df)
            return scipy_stats.norm.sf(edge - ncp) + scipy_stats.norm.cdf(-edge - ncp)

        return scipy_integrate.quad(rejects, 0.0, 1.0, limit=200)[0] - cfg.power

    return float(scipy_optimize.brentq(shortfall, 0.0, 200.0, xtol=1e-8))


def t_interval(differences: np.ndarray, level: float) -> tuple[float, float]:
    """Student's t interval (low, high) of the mean of ``differences`` (S,), S ≥ 2: mean ± t_{(1+level)/2, S-1}
    · sd / sqrt(S), with the sample sd (ddof 1)."""
    d = np.asarray(differences, dtype=np.float64)
    half = float(scipy_stats.t.ppf(0.5 + level / 2.0, len(d) - 1) * d.std(ddof=1) / math.sqrt(len(d)))
    return float(d.mean()) - half, float(d.mean()) + half


def minimum_detectable_difference(sigma_within: float, sigma_between: float, seeds: int,
                                  cfg: StatsConfig = StatsConfig()) -> float:  # noqa: B008
    """``t_sum(S)`` · sqrt((σ_b² + σ_w²) / S), in the metric's unit: the difference the verdict's t test detects
    with probability ``cfg.power``. σ_b NaN (one seed) counts as 0 and S < 2 uses normal quantiles: the result
    is then a lower bound."""
    between = 0.0 if math.isnan(sigma_between) else sigma_between
    return t_sum(seeds, cfg) * math.sqrt((between ** 2 + sigma_within ** 2) / max(seeds, 1))


def seeds_needed(effect: float, sigma_within: float, sigma_between: float,
                 cfg: StatsConfig = StatsConfig()) -> float:  # noqa: B008
    """The fewest seeds S (at least 2) whose minimum detectable difference (the t test's, at S - 1 degrees of
    freedom) is at most ``|effect|``; NaN without a between-seed estimate, inf for a zero effect."""
    if math.isnan(sigma_between):
        return math.nan
    if effect == 0:
        return math.inf
    variance = sigma_between ** 2 + sigma_within ** 2
    # The normal answer is a lower bound (t quantiles only shrink towards z as S grows): start there.
    seeds = max(2, math.ceil(z_sum(cfg) ** 2 * variance / effect ** 2))
    while t_sum(seeds, cfg) * math.sqrt(variance / seeds) > abs(effect):
        seeds += 1
    return float(seeds)


def hierarchical_bootstrap(pairs: list[PairedSeed], cfg: StatsConfig = StatsConfig()  # noqa: B008
                           ) -> tuple[np.ndarray, list[np.ndarray]]:
    """The resampled mean differences (R,) and, per seed, its within-seed resampled differences.

    Resample r draws S seed slots with replacement; each slot draws that seed's sequences with replacement
    (one draw for both sides) and contributes its difference; the resample is the mean over slots."""
    rng = np.random.default_rng(cfg.seed)
    s, r = len(pairs), cfg.resamples
    slots = rng.integers(s, size=(r, s))
    diffs = np.full((r, s), np.nan)
    within = []
    for k, pair in enumerate(pairs):
        g = len(pair.a[0])
        where = np.nonzero(slots == k)
        total = len(where[0]) + r  # the slots that drew this seed, plus r draws for its own variance
        draws = rng.integers(g, size=(total, g)) + g * np.arange(total)[:, None]
        weights = np.bincount(draws.ravel(), minlength=total * g).reshape(total, g).astype(np.float64)
        d = _ratio(weights, *pair.b) - _ratio(weights, *pair.a)
        diffs[where] = d[: len(where[0])]
        within.append(d[len(where[0]):])
    with warnings.catch_warnings():  # a resample whose slots are all NaN (a key with no frame) stays NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        means = np.nanmean(diffs, axis=1)
    return means, within


def paired_comparison(reference: dict[int, SequenceSums], condition: dict[int, SequenceSums], key: str,
                      cfg: StatsConfig = StatsConfig()) -> PairedComparison | None:  # noqa: B008
    """``condition - reference`` for ``key`` over the seeds both have (a seed only one side has is listed in
    ``missing``, never paired). None when no seed pairs."""
    seeds = sorted(set(reference) & set(condition))
    missing = {"reference": sorted(set(condition) - set(reference)),
               "condition": sorted(set(reference) - set(condition))}
    pairs = [p for s in seeds if (p := pair_seed(s, reference[s], condition[s], key)) is not None
             and math.isfinite(p.difference)]
    if not pairs:
        return None
    higher = condition[pairs[0].seed].higher_is_better[condition[pairs[0].seed].keys.index(key)]
    means, within = hierarchical_bootstrap(pairs, cfg)
    d = np.array([p.difference for p in pairs])
    n = len(pairs)
    if n >= 2 and cfg.interval == "t":
        low, high = t_interval(d, cfg.level)
    else:  # one seed: its within-seed (sequence) interval; or the bootstrap's percentile interval, to compare
        finite = means[np.isfinite(means)]
        alpha = (1.0 - cfg.level) / 2.0
        low, high = (float(np.quantile(finite, alpha)), float(np.quantile(finite, 1.0 - alpha))) if len(
            finite) else (math.nan, math.nan)
    better = int(np.sum(d > 0) if higher else np.sum(d < 0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        var_within = float(np.nanmean([np.nanvar(w) for w in within]))
    var_between = max(float(np.var(d, ddof=1)) - var_within, 0.0) if n > 1 else math.nan
    if n < cfg.min_seeds:
        verdict = "one seed" if n == 1 else f"{n} seeds: no verdict"
    elif low > 0 or high < 0:
        verdict = "better" if (low > 0) == higher else "worse"
    else:
        verdict = "unresolved"
    sigma_w, sigma_b = math.sqrt(var_within), (math.sqrt(var_between) if n > 1 else math.nan)
    return PairedComparison(key, {p.seed: p.difference for p in pairs}, float(d.mean()), low, high, better, n,
                            verdict, sigma_w, sigma_b, minimum_detectable_difference(sigma_w, sigma_b, n, cfg),
                            missing)


def same_seed_spread(per_draw: dict) -> tuple[float, float, int]:
    """For draws keyed ``<seed>@<machine>``: the spread of one comparison's per-draw differences among draws of
    the same seed on different machines (the pooled within-seed sd) against the sd over all draws, and how many
    seeds ran on several machines. If machines redraw the training noise as seeds do, the two sds agree; a
    same-seed sd well below the overall one says same-seed draws are correlated, and pooling them as
    independent overstates the evidence. NaN where no seed ran on two machines."""
    by_seed: dict[str, list[float]] = {}
    for key, value in per_draw.items():
        by_seed.setdefault(str(key).split("@")[0], []).append(float(value))
    shared = [np.asarray(v) for v in by_seed.values() if len(v) > 1]
    values = np.asarray([float(v) for v in per_draw.values()])
    overall = float(values.std(ddof=1)) if len(values) > 1 else math.nan
    if not shared:
        return math.nan, overall, 0
    dof = sum(len(v) - 1 for v in shared)
    within = math.sqrt(sum(float(((v - v.mean()) ** 2).sum()) for v in shared) / dof)
    return within, overall, len(shared)


def unpaired_summary(values: list[float]) -> tuple[float, float]:
    """Mean and sample std over seeds (what main's report showed per condition)."""
    arr = np.array([v for v in values if v is not None and math.isfinite(v)], dtype=np.float64)
    if not len(arr):
        return math.nan, math.nan
    return float(arr.mean()), float(arr.std(ddof=1)) if len(arr) > 1 else math.nan
