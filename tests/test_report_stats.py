"""Paired statistics across seeds (report/stats.py): the hierarchical bootstrap on known answers, shared seed
noise cancelling, missing seeds, and the power formula against a simulation."""

import math

import numpy as np
import pytest

from redlight.report.stats import (
    SequenceSums,
    StatsConfig,
    minimum_detectable_difference,
    paired_comparison,
    seeds_needed,
    unpaired_summary,
)

KEY = "test/rule/red_overshoot"


def sums(values_per_sequence: list[list[float]], higher: bool = False, groups=None) -> SequenceSums:
    """A run whose metric has these per-frame values in each sequence."""
    s = np.array([[sum(v)] for v in values_per_sequence], dtype=np.float64)
    c = np.array([[len(v)] for v in values_per_sequence], dtype=np.float64)
    g = np.arange(len(values_per_sequence)) if groups is None else np.asarray(groups)
    return SequenceSums(g, [KEY], s, c, [higher])


def test_a_constant_difference_gives_that_difference_with_a_zero_width_ci():
    rng = np.random.default_rng(0)
    ref, cond = {}, {}
    for seed, offset in ((0, 0.05), (1, 0.60), (2, 0.30)):  # very different seeds: noise both sides share
        frames = [list(offset + 0.1 * rng.random(rng.integers(1, 6))) for _ in range(40)]
        ref[seed] = sums(frames)
        cond[seed] = sums([[v - 0.03 for v in f] for f in frames])
    result = paired_comparison(ref, cond, KEY, StatsConfig(resamples=500))
    assert result.per_seed == pytest.approx({0: -0.03, 1: -0.03, 2: -0.03})
    assert result.mean == pytest.approx(-0.03)
    assert result.low == pytest.approx(-0.03) and result.high == pytest.approx(-0.03)
    assert result.better == 3 and result.n == 3 and result.verdict == "better"  # lower overshoot is better
    two = paired_comparison({s: ref[s] for s in (0, 1)}, {s: cond[s] for s in (0, 1)}, KEY,
                            StatsConfig(resamples=100))
    assert two.verdict == "2 seeds: no verdict" and two.mean == pytest.approx(-0.03)
    # Read unpaired, the same numbers look unresolved: the seed spread swamps the effect.
    _, std = unpaired_summary([ref[0].sums[:, 0].sum() / ref[0].counts[:, 0].sum(),
                               ref[1].sums[:, 0].sum() / ref[1].counts[:, 0].sum()])
    assert std > 10 * 0.03


def test_between_seed_spread_widens_the_ci_and_is_estimated():
    frames = [[0.5] * 3 for _ in range(30)]
    ref = {s: sums(frames) for s in range(4)}
    shifts = {0: 0.10, 1: -0.10, 2: 0.12, 3: -0.08}
    cond = {s: sums([[0.5 + d] * 3 for _ in range(30)]) for s, d in shifts.items()}
    result = paired_comparison(ref, cond, KEY, StatsConfig(resamples=2000))
    assert result.mean == pytest.approx(0.01)
    assert result.low < 0 < result.high and result.verdict == "unresolved" and result.better == 2
    assert result.sigma_within == pytest.approx(0.0, abs=1e-12)  # no within-seed noise here
    assert result.sigma_between == pytest.approx(np.std(list(shifts.values()), ddof=1))


def test_pairs_use_only_the_seeds_both_conditions_have():
    frames = [[0.2, 0.4] for _ in range(10)]
    ref = {0: sums(frames), 1: sums(frames), 2: sums(frames)}
    cond = {0: sums([[0.3, 0.5]] * 10), 1: sums([[0.3, 0.5]] * 10)}
    result = paired_comparison(ref, cond, KEY, StatsConfig(resamples=200))
    assert sorted(result.per_seed) == [0, 1] and result.missing == {"reference": [], "condition": [2]}
    one = paired_comparison({0: ref[0]}, {0: cond[0]}, KEY, StatsConfig(resamples=200))
    assert one.verdict == "one seed" and math.isnan(one.sigma_between)
    assert paired_comparison({3: ref[0]}, {4: cond[0]}, KEY) is None


def test_sequences_are_paired_by_id_not_by_position():
    ref = sums([[0.1], [0.9]], groups=[7, 8])
    cond = sums([[0.9], [0.1]], groups=[8, 7])  # the same values, listed in the other order
    result = paired_comparison({0: ref}, {0: cond}, KEY, StatsConfig(resamples=100))
    assert result.mean == 0.0 and result.low == 0.0 and result.high == 0.0


def test_the_minimum_detectable_difference_has_the_stated_power_in_simulation():
    cfg = StatsConfig()
    sigma_w, sigma_b, seeds = 0.02, 0.03, 5
    for seeds, multiplier in ((3, 5.653), (5, 3.761), (10, 3.150)):
        mdd = minimum_detectable_difference(sigma_w, sigma_b, seeds, cfg)
        # t_{0.975, S-1} + t_{0.80, S-1} is 5.36, 3.72 and 3.14: the exact noncentral-t answer is a little wider.
        assert mdd == pytest.approx(multiplier * math.sqrt((sigma_w ** 2 + sigma_b ** 2) / seeds), rel=2e-3)
        # The verdict's own test (the t interval excludes 0) at that difference rejects 80% of the time.
        rng = np.random.default_rng(seeds)
        per_seed = mdd + rng.normal(0, sigma_b, (40_000, seeds)) + rng.normal(0, sigma_w, (40_000, seeds))
        se = per_seed.std(axis=1, ddof=1) / math.sqrt(seeds)
        critical = {3: 4.302653, 5: 2.776445, 10: 2.262157}[seeds]
        power = float(np.mean(np.abs(per_seed.mean(axis=1)) > critical * se))
        assert power == pytest.approx(0.80, abs=0.01), seeds
    # Normal quantiles (what the power model used before) would claim 2.80: half the MDD at three seeds.
    assert minimum_detectable_difference(sigma_w, sigma_b, 3) > 2 * 2.8016 * math.sqrt(
        (sigma_w ** 2 + sigma_b ** 2) / 3)


def test_seeds_needed_is_the_fewest_whose_detectable_difference_reaches_the_effect():
    sigma_w, sigma_b, effect = 0.01, 0.02, 0.027
    n = int(seeds_needed(effect, sigma_w, sigma_b))
    assert minimum_detectable_difference(sigma_w, sigma_b, n) <= effect
    assert n == 1 or minimum_detectable_difference(sigma_w, sigma_b, n - 1) > effect
    assert math.isnan(seeds_needed(effect, sigma_w, math.nan))  # one seed: no between-seed estimate


def paired_run(root, name, vla, weighters, seed, shift, base_values):
    """A run folder with per-sequence sums: red overshoot = base_values + shift on each sequence's 4 frames."""
    import json

    import yaml

    folder = root / name
    folder.mkdir(parents=True)
    values = np.asarray(base_values, dtype=np.float64) + shift
    counts = np.full(len(values), 4.0)
    keys = ["test/rule/red_overshoot", "test/tl/ade@3s"]
    np.savez(folder / "metrics_sequences.npz", groups=np.arange(len(values)), keys=np.array(keys),
             sums=np.stack([values * counts, (1.0 + values) * counts], axis=1),
             counts=np.stack([counts, counts], axis=1), higher_is_better=np.array([False, False]))
    mean = float(values.mean())
    (folder / "metrics.json").write_text(json.dumps({k: {"value": mean, "n": 40, "ci95": [mean, mean]} for k in keys}))
    (folder / "run.json").write_text(json.dumps({"status": "finished"}))
    (folder / "config.yaml").write_text(yaml.safe_dump({"seed_everything": seed, "model": {
        "vla": vla, "loss": {"reweighting": {"weighters": weighters}}}}))


def test_the_report_opens_with_paired_verdicts_names_missing_runs_and_draws_the_figure(tmp_path):
    from redlight.report.build import build_report

    rng = np.random.default_rng(3)
    method = {"aux": {"tl": False, "sl": False}}
    for seed in (0, 1, 2):
        base = 0.1 + 0.3 * seed + 0.05 * rng.random(10)  # a large seed effect every condition shares
        paired_run(tmp_path, f"baseline-seed{seed}", method, [], seed, 0.0, base)
        paired_run(tmp_path, f"full-seed{seed}", {"aux": {"tl": True, "sl": True}}, ["dccl", "accl"], seed,
                   -0.02, base)
        if seed < 2:
            paired_run(tmp_path, f"aux-seed{seed}", {"aux": {"tl": True, "sl": True}}, [], seed, 0.01, base)
        paired_run(tmp_path, f"blind-seed{seed}", {"vision": {"enabled": False}, "aux": {"tl": False, "sl": False}},
                   [], seed, 0.05, base)
    _, _, text = build_report(tmp_path)
    assert text.index("## Verdicts") < text.index("### TL / non-TL ADE")  # verdicts before the tables
    # ... and the two figures before any table: the paired differences, then the floor and the ceiling.
    assert text.index("## Verdicts") < text.index("(paired.png)") < text.index("(bounds.png)") < text.index(
        "| comparison |")
    assert "| full - baseline | -0.020, -0.020, -0.020 | -0.020 [-0.020, -0.020] | 3/3 | better |" in text
    assert "| aux - baseline | +0.010, +0.010 | +0.010 [+0.010, +0.010] | 0/2 | 2 seeds: no verdict |" in text
    assert "aux has no seed 2 (run baseline-seed2 has no partner)" in text
    assert "| baseline - blind | -0.050, -0.050, -0.050 |" in text
    # No noise here: the fewest seeds a t test can use.
    assert "Power, red-light overshoot:" in text and "needs 2 seed(s) at 80% power" in text
    assert (tmp_path / "report" / "paired.png").is_file()


def test_weight_shares_partition_the_frames_and_the_weight(tiny_dataset):
    from redlight.data.split import SplitData
    from redlight.data.stats import split_batch
    from redlight.report.explain import weight_coverage
    from redlight.reweighting import ReweightingConfig, behavior_weights

    batch = split_batch(SplitData(tiny_dataset, "train"))
    config = ReweightingConfig(weighters=["dccl", "accl"])
    cov = weight_coverage(batch, config)
    rows = {(name, light): row for name, light, *row in cov["rows"]}
    partition = [rows[(name, light)] for name in ("any", "none") for light in ("none", "green", "red")]
    assert sum(r[0] for r in partition) == cov["frames"] == len(batch["sample_id"])
    assert sum(r[1] for r in partition) == pytest.approx(1.0)
    assert sum(r[3] for r in partition) == pytest.approx(1.0)
    weights = behavior_weights(batch["future_delta"], batch["future_mask"], batch["v0"], config, fields=batch)
    assert cov["total_weight"] == pytest.approx(float(weights.double().sum()))
    assert rows[("none", "red")][2] == pytest.approx(1.0) or rows[("none", "red")][0] == 0  # unfired: weight 1
    red_rest = int(((batch["tl_state"] == 2) & (batch["v0"] < 1.0)).sum())
    assert rows[("red wait, launches", "red")][0] + rows[("red wait, stays", "red")][0] == red_rest


def test_recovery_conditions_are_paired_with_the_same_condition_without_recovery(tmp_path):
    from redlight.report.build import RunRecord
    from redlight.report.paired import comparisons

    def run(name, vla=None, weighters=(), recovery=0.0):
        model = {"vla": vla or {}, "loss": {"reweighting": {"weighters": list(weighters)}}}
        config = {"seed_everything": 0, "model": model,
                  "data": {"init_args": {"world": {"recovery": {"share": recovery}}}}}
        return RunRecord(f"{name}-seed0", tmp_path / name, {}, config, "finished")

    blind = {"vision": {"enabled": False}}
    runs = [run("blind", blind), run("baseline"), run("full", {"aux": {"tl": True, "sl": True}}, ["dccl", "accl"]),
            run("oracle", {"oracle": {"enabled": True}}),
            run("blind_recovery", blind, recovery=0.5), run("baseline_recovery", recovery=0.5),
            run("full_recovery", {"aux": {"tl": True, "sl": True}}, ["dccl", "accl"], recovery=0.5)]
    pairs = comparisons(runs)
    assert len(pairs) == len(set(pairs)) and ("blind", "oracle") in pairs  # once (it came from both loops)
    for name in ("blind", "baseline", "full"):
        assert (name, f"{name}_recovery") in pairs
    assert ("baseline", "full") in pairs and ("blind", "full") in pairs
    # A recovery-trained run is never the Baseline, the floor or compared with a plain reference.
    assert not any(ref.endswith("_recovery") for ref, _ in pairs)
    expected = [(n, f"{n}_recovery") for n in ("blind", "baseline", "full")]
    assert [p for p in pairs if p[1].endswith("_recovery")] == expected
    # A DAgger run folder (its marker file) pairs with the condition it was fine-tuned from.
    dagger = run("baseline_dagger")
    dagger.folder.mkdir(parents=True)
    (dagger.folder / "dagger.json").write_text("{}")
    pairs = comparisons([*runs, dagger])
    assert ("baseline", "baseline_dagger") in pairs and not any(ref == "baseline_dagger" for ref, _ in pairs)
    assert ("baseline_dagger", "full") not in pairs
    # DAgger's control (its marker says fine_tune_only) is no DAgger run: it pairs with the condition, and the
    # DAgger run with it.
    control = run("baseline_finetune")
    control.folder.mkdir(parents=True)
    (control.folder / "dagger.json").write_text('{"fine_tune_only": true}')
    assert control.is_fine_tune_control and not control.is_dagger and control.is_variant
    pairs = comparisons([*runs, dagger, control])
    assert ("baseline", "baseline_finetune") in pairs and ("baseline_finetune", "baseline_dagger") in pairs
    assert not any(ref == "baseline_finetune" for ref, name in pairs if name != "baseline_dagger")


def _set_run(folder, machine: dict | None = None, tested: dict | None = None):
    import json

    status = json.loads((folder / "run.json").read_text())
    if machine is not None:  # the cost section lists the machines of runs with stage times
        status.update(machine=machine, stages={"fit": {"seconds": 10.0, "returncode": 0}})
    (folder / "run.json").write_text(json.dumps(status))
    if tested is not None:
        (folder / "tested.json").write_text(json.dumps(tested))


def test_runs_from_two_machines_pool_as_draws_paired_within_each_machine(tmp_path):
    """Seed s on machine A and seed s on machine B are two draws; Baseline of one machine never pairs with AUX of
    the other. Machine A's AUX is 0.10 below its Baseline on every seed, machine B's 0.30 below: pooled, the six
    draws' mean is -0.20 with the t interval over six values, and the same-seed spread check has its numbers."""
    from redlight.report.build import build_report

    a, b = tmp_path / "a" / "2x2", tmp_path / "b" / "2x2"
    kinds = {a: {"cpu": "AMD EPYC", "cpu_capability": "AVX2", "device": "cpu"},
             b: {"cpu": "AMD EPYC", "cpu_capability": "AVX512", "device": "cpu"}}
    shifts = {a: -0.10, b: -0.30}
    rng = np.random.default_rng(5)
    for root in (a, b):
        for seed in (0, 1, 2):
            # A level that differs by machine and seed, shared by both conditions of that machine and seed.
            base = 0.2 + 0.1 * seed + (0.3 if root == b else 0.0) + 0.01 * rng.random(10)
            for name, aux, shift in (("baseline", False, 0.0), ("aux", True, shifts[root])):
                paired_run(root, f"{name}-seed{seed}", {"aux": {"tl": aux, "sl": aux}}, [], seed, shift, base)
                _set_run(root / f"{name}-seed{seed}", machine=kinds[root],
                         tested={"step": 600, "weights": "ema", "checkpoint": "last.ckpt"})
    _, _, alone = build_report(a, tmp_path / "alone")
    assert "| aux - baseline | -0.100, -0.100, -0.100 | -0.100 [-0.100, -0.100] | 3/3 | better |" in alone
    assert "pooled" not in alone and "all at step 600, EMA weights" in alone
    _, _, text = build_report(a, tmp_path / "pooled", pool=[b])
    assert "m1 = AMD EPYC / AVX2 / cpu; m2 = AMD EPYC / AVX512 / cpu" in text
    assert "Each (seed, machine) pair is one draw" in text
    row = next(line for line in text.splitlines() if line.startswith("| aux - baseline | "))
    # Draws sort as 0@m1, 0@m2, 1@m1, ...: each machine's own difference, never across machines.
    assert row.startswith("| aux - baseline | -0.100, -0.300, -0.100, -0.300, -0.100, -0.300 | -0.200 [")
    # By hand: mean -0.2, sd 0.109545 (ddof 1), t_{0.975, 5} = 2.570582 -> half width 0.114960.
    assert "-0.200 [-0.315, -0.085] | 6/6 | better |" in row
    # Same seed, other machine: every seed's two draws differ by 0.2 (sd 0.141421); all six draws: 0.109545.
    assert "0.141 / 0.110" in text
    # The cost section's warning says what a run from another machine is.
    assert "each (seed, machine) pair is a draw, paired within its machine" in text


def test_the_run_table_names_the_step_and_weights_each_run_was_tested_on(tmp_path):
    from redlight.report.build import build_report

    for seed in (0, 1, 2):
        for name, aux in (("baseline", False), ("aux", True)):
            paired_run(tmp_path, f"{name}-seed{seed}", {"aux": {"tl": aux, "sl": aux}}, [], seed, 0.0,
                       np.full(5, 0.3))
            step = 400 if (name, seed) == ("aux", 1) else 600
            _set_run(tmp_path / f"{name}-seed{seed}", tested={"step": step, "weights": "raw", "checkpoint": "x"})
    _, _, text = build_report(tmp_path)
    assert "| aux-seed1 | finished | 400, raw |" in text and "| aux-seed0 | finished | 600, raw |" in text
    assert "runs tested at different steps or weights" in text


def test_seed_spread_reads_a_variant_of_the_same_runs(tmp_path, capsys):
    """The variance study's table: mean and sd over seeds per condition, for the run's test or its variant's."""
    import json

    from redlight.report.variance import grid_folders, main, seed_spread

    key = "test/rule/decision/red_overshoot"
    for seed, (tested, raw) in enumerate(((0.2, 0.1), (0.4, 0.5), (0.9, 0.3))):
        run = tmp_path / f"aux-seed{seed}"
        (run / "raw").mkdir(parents=True)
        (run / "metrics.json").write_text(json.dumps({key: {"value": tested, "n": 5}}))
        (run / "raw" / "metrics.json").write_text(json.dumps({key: {"value": raw, "n": 5}}))
    (tmp_path / "aux-seed3").mkdir()  # not tested yet: left out
    mean, sd, n = seed_spread(grid_folders(tmp_path))["aux"][key]
    assert (mean, n) == (pytest.approx(0.5), 3) and sd == pytest.approx(np.std([0.2, 0.4, 0.9], ddof=1))
    mean, sd, n = seed_spread(grid_folders(tmp_path, "raw"), seeds=[0, 1])["aux"][key]
    assert (mean, n) == (pytest.approx(0.3), 2) and sd == pytest.approx(np.std([0.1, 0.5], ddof=1))
    assert main([str(tmp_path), "--variant", "raw"]) == 0
    assert "| aux | 0.300 ± 0.200 (3) |" in capsys.readouterr().out


def test_the_cost_table_columns_add_up_to_the_total(tmp_path):
    """A run tested before drives in a closed-loop stage of its own: it has its column, and fit + test + that
    stage + DAgger is the total."""
    import json

    from redlight.report.build import collect_runs
    from redlight.report.cost import cost_section

    paired_run(tmp_path, "baseline-seed0", {"aux": {"tl": False, "sl": False}}, [], 0, 0.0, np.full(3, 0.2))
    stages = {"fit": {"seconds": 100.0}, "test": {"seconds": 30.0}, "test/closed-loop (policy)": {"seconds": 10.0},
              "closed-loop": {"seconds": 40.0}, "dagger": {"seconds": 5.0}}
    (tmp_path / "baseline-seed0" / "run.json").write_text(json.dumps({"status": "finished", "stages": stages}))
    lines = cost_section(collect_runs(tmp_path), tmp_path)
    header = next(line for line in lines if line.startswith("| run |"))
    row = next(line for line in lines if line.startswith("| baseline-seed0 |"))
    cells = dict(zip(header.strip("|").split(" | "), row.strip("|").split(" | ")))
    cells = {k.strip(): v.strip() for k, v in cells.items()}
    assert cells["closed loop (own stage)"] == "40" and cells["of which closed loop"] == "10"
    added = sum(float(cells[k]) for k in ("fit", "test", "closed loop (own stage)", "DAgger"))
    assert added == float(cells["total"]) == 175.0
