"""The report from run folders (fake metrics): tables with Δ vs Baseline, data-scaling and w_max figures,
and one self-contained HTML page."""

import json

import numpy as np
import pytest
import yaml

from redlight.report.build import build_report, collect_runs


def fake_run(root, name, weighters, aux, fraction=1.0, w_max=15.0, ade=1.0, overshoot=0.2):
    folder = root / name
    folder.mkdir(parents=True)
    metrics = {"test/tl/ade@3s": {"value": ade, "n": 100, "ci95": [ade - 0.1, ade + 0.1]},
               "test/nontl/ade@3s": {"value": ade + 0.5, "n": 300, "ci95": [ade + 0.4, ade + 0.6]},
               "test/rule/red_overshoot": {"value": overshoot, "n": 50, "ci95": [overshoot - 0.05, overshoot + 0.05]},
               "test/rule/stopline_vel_err": {"value": 1.0, "n": 80, "ci95": [0.9, 1.1]},
               "test/bucket/tl/future_decel/ade@5s": {"value": ade * 2, "n": 30,
                                                      "ci95": [ade * 2 - 0.2, ade * 2 + 0.2]},
               "test/aux/tl_color_acc": {"value": None, "n": 0, "ci95": [None, None]},
               "test/coverage/all/dccl": {"value": 0.1, "n": 400, "ci95": [0.09, 0.11]}}
    (folder / "metrics.json").write_text(json.dumps(metrics))
    (folder / "run.json").write_text(json.dumps({"status": "finished"}))
    config = {"model": {"loss": {"reweighting": {"weighters": weighters, "w_max": w_max}},
                        "vla": {"aux": {"tl": aux, "sl": aux}}},
              "data": {"init_args": {"train_fraction": fraction}}}
    (folder / "config.yaml").write_text(yaml.safe_dump(config))
    frames = {"sample_id": np.array(["a", "b"]), "gt_delta": np.full((2, 50, 2), 0.5),
              "pred_delta": np.full((2, 50, 2), 0.6),
              "future_mask": np.ones((2, 50), bool), "v0": np.array([5.0, 5.0]), "tl_state": np.array([2, 1]),
              "stop_line_rho": np.array([10.0, 20.0]), "stop_line_sincos": np.array([[0.0, 1.0], [0.1, 0.995]]),
              "stop_line_capped": np.array([True, True])}
    np.savez(folder / "qualitative.npz", **frames)


def test_data_scaling_report(tmp_path):
    for f, ade in ((0.25, 1.6), (0.5, 1.3), (0.75, 1.1), (1.0, 1.0)):
        fake_run(tmp_path, f"full_f{int(f * 100):03d}-seed0", ["dccl", "accl"], True, fraction=f, ade=ade)
    fake_run(tmp_path, "baseline_f100-seed0", [], False, ade=1.2, overshoot=0.4)
    md, page, text = build_report(tmp_path)
    assert "Δ -0.200" in text  # full at 1.0 vs baseline: 1.0 - 1.2
    assert "n/a (n=0)" in text
    assert (tmp_path / "report" / "data_scaling.png").is_file() and (tmp_path / "report" / "coverage.png").is_file()
    assert "![data scaling](data_scaling.png)" in text and "w_max.png" not in text
    html = page.read_text()
    assert html.count("data:image/png;base64,") == 2 + 5 and "<table>" in html and "src=\"data_scaling" not in html


def test_w_max_curve_and_run_selection(tmp_path):
    for w in (1.0, 5.0, 15.0):
        fake_run(tmp_path, f"full-wmax{w:g}-seed0", ["dccl", "accl"], True, w_max=w, ade=1.0 + 0.01 * w)
    build_report(tmp_path, tmp_path / "out")
    assert (tmp_path / "out" / "w_max.png").is_file()
    runs = collect_runs(tmp_path)
    assert [r.w_max for r in runs] and all(r.is_full for r in runs)


def test_missing_sweep_folder_is_an_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such sweep folder"):
        build_report(tmp_path / "nope")


def test_across_seed_spread(tmp_path):
    for seed, ade in ((0, 1.0), (1, 1.2), (2, 1.4)):
        fake_run(tmp_path, f"full-seed{seed}", ["dccl", "accl"], True, ade=ade)
        fake_run(tmp_path, f"baseline-seed{seed}", [], False, ade=2.0)
    _, _, text = build_report(tmp_path)
    assert "Across seeds" in text and "full (k=3)" in text
    row = next(line for line in text.splitlines() if line.startswith("| TL ADE@3s (m) |") and "±" in line)
    assert "1.200 ± 0.200" in row and "2.000 ± 0.000" in row


def test_weighter_study_table_lists_each_condition_and_the_probe_when_present(tmp_path):
    fake_run(tmp_path, "br-brdccl+accl-seed0", ["dccl", "accl"], False, overshoot=0.3)
    fake_run(tmp_path, "full-brdccl+accl+rule-seed0", ["dccl", "accl", "rule"], True, overshoot=0.1)
    _, _, text = build_report(tmp_path)
    section = text[text.index("### Weighter study"):]
    rows = [line for line in section.splitlines()[4:] if line.startswith("| ")]
    assert rows[0].startswith("| br-brdccl+accl-seed0 | BR dccl+accl, aux off | - | 0.300 [0.250, 0.350] (n=50)")
    assert rows[1].startswith("| full-brdccl+accl+rule-seed0 | BR dccl+accl+rule, aux on | - | 0.100")
    assert "probe" not in section.split("\n\n")[1]
    metrics = json.loads((tmp_path / "br-brdccl+accl-seed0" / "metrics.json").read_text())
    metrics["test/probe/travel_delta@5s"] = {"value": 4.25, "n": 40, "ci95": [3.0, 5.5]}
    (tmp_path / "br-brdccl+accl-seed0" / "metrics.json").write_text(json.dumps(metrics))
    _, _, text = build_report(tmp_path)
    section = text[text.index("### Weighter study"):].split("\n\n")[1]
    assert "probe travel Δ@5s (m)" in section and "4.250 [3.000, 5.500] (n=40)" in section


def test_paper_only_sweeps_have_no_weighter_table(tmp_path):
    fake_run(tmp_path, "baseline-seed0", [], False)
    fake_run(tmp_path, "full-seed0", ["dccl", "accl"], True)
    assert "Weighter study" not in build_report(tmp_path)[2]


def test_closed_loop_section_table_figure_strip_and_seed_spread(tmp_path):
    from redlight.closed_loop import ConstantVelocityPolicy, ExpertReplayPolicy, Scenario, run_closed_loop
    from redlight.data.synthetic.world import WorldConfig, simulate_sequence

    world = WorldConfig()
    cases = [Scenario(f"synth-0-{i:06d}", 0, i, simulate_sequence(0, i, world), world) for i in range(8)]
    for name, policy in (("full-seed0", ExpertReplayPolicy()), ("full-seed1", ConstantVelocityPolicy()),
                         ("baseline-seed0", ConstantVelocityPolicy())):
        fake_run(tmp_path, name, ["dccl", "accl"] if name.startswith("full") else [], name.startswith("full"))
        policy.needs_images = True  # render, so the strip has camera frames
        run_closed_loop(policy, cases).save(tmp_path / name / "closed_loop")
    _, page, text = build_report(tmp_path)
    assert "## Closed loop (full closed loop" in text and "closed_loop_lane" not in text
    row = next(line for line in text.splitlines() if line.startswith("| red-light violations / red approach |"))
    assert row.count("(") >= 3  # a value with its n per run
    assert "| open loop: red-light overshoot | " in text
    assert any(line.startswith("| driving score |") and "±" in line for line in text.splitlines())
    assert (tmp_path / "report" / "closed_loop_violations.png").is_file()
    assert (tmp_path / "report" / "closed_loop_strip_full-seed0.png").is_file()


def closed_loop_json(folder, scores, off_road, km=0.5, scoring=None, too_late=()):
    """A stored closed loop of len(scores) scenarios (ids synth-0-00000i): driving score scores[i], off the road
    where off_road[i], each having driven ``km`` km; every other metric (0, 1). ``scoring``: its scoring version
    (None: the current one); scenarios at the indices ``too_late`` start inside a red too late to stop for."""
    from redlight.closed_loop.metrics import METRIC_NAMES
    from redlight.closed_loop.modes import SCORING_VERSION

    rows = []
    for i, (score, off) in enumerate(zip(scores, off_road)):
        metrics = {name: [0, 1.0] for name in METRIC_NAMES}
        metrics["driving_score"] = [score, 1.0]
        metrics["off_road_per_km"] = [int(off), km]
        rows.append({"scenario_id": f"synth-0-{i:06d}", "metrics": metrics, "ended": "off_road" if off else "completed",
                     "failure": "off_road" if off else None, "driven_km": km,
                     "red_too_late_at_start": int(i in too_late)})
    (folder / "closed_loop").mkdir()
    summary = {"driving_score": {"value": float(np.mean(scores)), "low": 0.0, "high": 1.0, "n": len(rows)},
               "scenarios": {"value": len(rows), "n": len(rows)}}
    (folder / "closed_loop" / "closed_loop.json").write_text(json.dumps({
        "summary": summary, "scenarios": rows, "config": {"replan_s": 0.5},
        "scoring": SCORING_VERSION if scoring is None else scoring}))


def test_the_report_names_unscored_reds_and_runs_scored_under_an_older_definition(tmp_path):
    fake_run(tmp_path, "baseline-seed0", [], False)
    closed_loop_json(tmp_path / "baseline-seed0", [0.5, 0.5, 0.5], [False] * 3, too_late=(1,))
    fake_run(tmp_path, "full-seed0", ["dccl", "accl"], True)
    closed_loop_json(tmp_path / "full-seed0", [0.5, 0.5, 0.5], [False] * 3, scoring=1)
    _, _, text = build_report(tmp_path)
    section = text[text.index("## Closed loop (full closed loop"):]
    assert "no drive can stop for (the log's expert runs it too), not scored: synth-0-000001." in section
    stale = next(line for line in section.splitlines() if line.startswith("**Scored under an older definition**"))
    assert "left out here: full-seed0." in stale and "baseline-seed0" not in stale
    per_run = section[section.index("### Per run"):]
    header = next(line for line in per_run.splitlines() if line.startswith("| metric |"))
    assert "baseline-seed0" in header and "full-seed0" not in header
    # All scored under the older definition: they stay, comparable among themselves.
    old = tmp_path / "old"
    old.mkdir()
    fake_run(old, "baseline-seed0", [], False)
    closed_loop_json(old / "baseline-seed0", [0.5, 0.5, 0.5], [False] * 3, scoring=1)
    _, _, text = build_report(old)
    assert "kept, comparable only among themselves: baseline-seed0." in text
    assert "not scored:" not in text


def test_closed_loop_verdicts_pair_conditions_on_the_same_scenarios_within_each_seed(tmp_path):
    for seed in (0, 1, 2):
        base = [0.2 + 0.2 * seed, 0.5, 0.9, 0.4]  # a seed effect both conditions share
        fake_run(tmp_path, f"baseline-seed{seed}", [], False)
        closed_loop_json(tmp_path / f"baseline-seed{seed}", base, [True, False, False, False])
        fake_run(tmp_path, f"full-seed{seed}", ["dccl", "accl"], True)
        # Full stores its scenarios in another order: pairing goes by scenario id, not by position.
        folder = tmp_path / f"full-seed{seed}"
        closed_loop_json(folder, [b + 0.1 for b in base], [True, True, False, False])
        stored = json.loads((folder / "closed_loop" / "closed_loop.json").read_text())
        stored["scenarios"].reverse()
        (folder / "closed_loop" / "closed_loop.json").write_text(json.dumps(stored))
    _, _, text = build_report(tmp_path)
    section = text[text.index("## Closed loop (full closed loop"):]
    assert section.index("### Paired verdicts") < section.index("### Per run")
    assert "| full - baseline | +0.100, +0.100, +0.100 | +0.100 [+0.100, +0.100] | 3/3 | better |" in section
    # Off the road per km: 1 exit / 2 km against 2 / 2 km on every seed; the summaries predate the key, so
    # the per-run table aggregates it from the scenario rows.
    verdicts = section[section.index("#### drives that left the road / km driven"):]
    assert verdicts.splitlines()[4].startswith("| full - baseline | +0.500, +0.500, +0.500 | +0.500 [")
    row = next(line for line in section.splitlines() if line.startswith("| drives that left the road / km driven |"))
    assert row.count("0.500 [") == 3 and row.count("1.000 [") == 3
