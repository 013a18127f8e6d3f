"""Project verbs: data synth/stats, calibrate, evaluate (and its bad-input errors)."""

import json

import numpy as np
import pytest
import yaml

from redlight.calibrate import calibrated_weight
from redlight.commands import run_project_verb
from redlight.data.split import SplitData
from redlight.evaluate import PredictionsError, evaluate, load_predictions


def test_data_synth_and_stats(tmp_path, capsys):
    out = tmp_path / "d"
    assert run_project_verb(["data", "synth", "--out", str(out), "--sequences", "6", "--workers", "1",
                             "--no-images", "--val-fraction", "0.34", "--test-fraction", "0.34"]) == 0
    assert run_project_verb(["data", "stats", str(out), "--json", str(tmp_path / "s.json")]) == 0
    text = capsys.readouterr().out
    for column in ("sequences", "frames", "any_tl_raw", "ego_relevant_tl_raw", "resolved_tl", "stop_line"):
        assert column in text
    stats = json.loads((tmp_path / "s.json").read_text())
    assert stats["all"]["sequences"] == 6 and stats["all"]["frames"] == 42
    assert run_project_verb(["data", "stats", str(tmp_path / "missing")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_calibration_rule_and_file(tiny_dataset, tmp_path, capsys):
    assert calibrated_weight(0.01, 0.5, 15.0) == pytest.approx(10.0)
    assert calibrated_weight(0.0001, 0.5, 15.0) == 15.0
    assert calibrated_weight(0.9, 0.5, 15.0) == pytest.approx(1.054, abs=1e-3)
    assert calibrated_weight(0.0, 0.5, 15.0) == 15.0
    out = tmp_path / "cal.yaml"
    assert run_project_verb(["calibrate", "--data", str(tiny_dataset), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "dccl/hard_brake" in text and "tl_relevant" in text and "launch_from_rest" in text
    cfg = yaml.safe_load(out.read_text())["model"]["loss"]["reweighting"]
    assert set(cfg) == {"dccl", "accl", "rule", "lateral"} and 1.0 <= cfg["dccl"]["w_hard_brake"] <= 15.0
    assert "rule/green_launch" in text and "lateral/sustained_curvature" in text
    # The rule weighter's weights come from its own firing frequency on the training split.
    from redlight.data.split import SplitData
    from redlight.data.stats import split_batch
    from redlight.reweighting import trigger_masks

    batch = split_batch(SplitData(tiny_dataset, "train"))
    masks = trigger_masks(batch["future_delta"], batch["future_mask"], batch["v0"], weighters=["rule", "lateral"],
                          fields=batch)
    for trigger, (weighter, key) in {"rule/green_go": ("rule", "w_green_go"),
                                     "lateral/sustained_curvature": ("lateral", "w_curvature")}.items():
        f = float(masks[trigger].float().mean())
        assert 0 < f < 1, trigger
        assert cfg[weighter][key] == pytest.approx(min(max(f ** -0.5, 1.0), 15.0), abs=1e-4)


def write_preds(path, ids, delta=None, **extra):
    n = len(ids)
    np.savez(path, sample_id=np.asarray(ids), future_delta=np.zeros((n, 50, 2), np.float32) if delta is None else delta,
             **extra)


def test_evaluate_scores_the_expert_perfectly(tiny_dataset, tmp_path):
    data = SplitData(tiny_dataset, "val")
    ids = list(data.sample_ids)
    order = np.argsort(ids)[::-1]  # any order is fine
    write_preds(tmp_path / "p.npz", [ids[i] for i in order], data.columns["future_delta"][order])
    res = evaluate(tiny_dataset, "val", tmp_path / "p.npz")
    assert res["val/tl/ade@3s"]["value"] == pytest.approx(0.0, abs=1e-6)
    overshoot = res["val/rule/red_overshoot"]
    assert overshoot["n"] == 0 or overshoot["value"] == 0.0  # the expert never overshoots
    out = tmp_path / "m.json"
    assert run_project_verb(["evaluate", "--data", str(tiny_dataset), "--split", "val", "--predictions",
                             str(tmp_path / "p.npz"), "--out", str(out), "--resamples", "50"]) == 0
    payload = json.loads(out.read_text())
    assert payload["metrics"]["val/nontl/fde@3s"]["ci95"] == [0.0, 0.0]


def test_evaluate_compare_pairs_two_models(tiny_dataset, tmp_path, capsys):
    data = SplitData(tiny_dataset, "val")
    ids = list(data.sample_ids)
    write_preds(tmp_path / "a.npz", ids, data.columns["future_delta"] * 1.3)
    write_preds(tmp_path / "b.npz", ids, data.columns["future_delta"] * 1.1)
    assert run_project_verb(["evaluate", "--data", str(tiny_dataset), "--split", "val", "--compare",
                             str(tmp_path / "a.npz"), str(tmp_path / "b.npz"), "--resamples", "100"]) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("| val/nontl/ade@3s |"))
    assert "| 1.000 |" in line  # B better in every resample


def test_evaluate_rejects_mismatched_predictions(tiny_dataset, tmp_path):
    data = SplitData(tiny_dataset, "val")
    ids = list(data.sample_ids)
    write_preds(tmp_path / "missing.npz", ids[3:])
    with pytest.raises(PredictionsError, match=r"missing 3 ids .*" + ids[0]):
        load_predictions(tmp_path / "missing.npz", data)
    write_preds(tmp_path / "extra.npz", ids + ["ghost-1"], np.zeros((len(ids) + 1, 50, 2), np.float32))
    with pytest.raises(PredictionsError, match="ghost-1"):
        load_predictions(tmp_path / "extra.npz", data)
    write_preds(tmp_path / "shape.npz", ids, np.zeros((len(ids), 30, 2), np.float32))
    with pytest.raises(PredictionsError, match=r"shape.npz: future_delta has shape"):
        load_predictions(tmp_path / "shape.npz", data)
    write_preds(tmp_path / "dup.npz", ids[:-1] + ids[:1])
    with pytest.raises(PredictionsError, match="duplicate"):
        load_predictions(tmp_path / "dup.npz", data)
    write_preds(tmp_path / "aux.npz", ids, tl_presence_logit=np.zeros(3, np.float32))
    with pytest.raises(PredictionsError, match="tl_presence_logit has shape"):
        load_predictions(tmp_path / "aux.npz", data)
    with pytest.raises(PredictionsError, match="no such predictions file"):
        load_predictions(tmp_path / "none.npz", data)
