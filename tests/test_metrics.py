"""Metric definitions by hand-built known answers, class == functional twin, DDP == one process, bootstrap."""

import math

import pytest
import torch
from ddp_helpers import run_on_ranks

from redlight.data.schema import collate, concat_batches
from redlight.data.split import SplitData
from redlight.metrics.bootstrap import BootstrapConfig, bootstrap_intervals, paired_bootstrap
from redlight.metrics.collection import metric_template, stage_collections
from redlight.metrics.displacement import DisplacementMetrics
from redlight.metrics.functional import (
    RULE_SPECS,
    aux_agreement,
    comfort,
    coverage,
    displacement,
    rule_columns,
    rule_compliance,
)
from redlight.metrics.functional.config import MetricConfig
from redlight.metrics.functional.displacement import displacement_columns
from redlight.metrics.rules import RuleComplianceMetrics

DT = 0.1


def deltas(speeds, steps=50):
    d = torch.zeros(steps, 2)
    d[: len(speeds), 0] = torch.tensor(speeds, dtype=torch.float32) * DT
    return d


def frame(gt_speeds, tl_state=0, rho=0.0, present=False, valid=50, sid="s", seq=None, v0=None):
    gt = deltas(gt_speeds)
    mask = torch.arange(50) < valid
    v0 = float(gt_speeds[0]) if v0 is None else v0
    hist = torch.zeros(16, 4)
    hist[:, 0] = v0
    return {"future_delta": gt * mask[:, None], "future_mask": mask, "v0": torch.tensor(v0),
            "ego_history": hist, "route": torch.stack([5.0 * torch.arange(20.0), torch.zeros(20)], -1),
            "tl_state": torch.tensor(tl_state), "stop_line_present": torch.tensor(present),
            "stop_line_rho": torch.tensor(rho), "stop_line_sincos": torch.tensor([0.0, 1.0]),
            "tl_any_raw": torch.tensor(tl_state > 0), "tl_ego_relevant_raw": torch.tensor(tl_state > 0),
            "sample_id": sid, "sequence_id": seq or sid}


def batch_of(frames):
    out = {k: torch.stack([f[k] for f in frames]) for k in frames[0] if k not in ("sample_id", "sequence_id")}
    out["sample_id"] = [f["sample_id"] for f in frames]
    out["sequence_id"] = [f["sequence_id"] for f in frames]
    return out


def test_ade_fde_known_answer_and_padding():
    batch = batch_of([frame([10.0] * 50, sid="a"), frame([10.0] * 50, valid=20, sid="short")])
    pred = torch.stack([deltas([11.0] * 50)] * 2)
    res = displacement(pred, batch)
    # Error grows 0.1 m per step: ADE@3s = mean(0.1 .. 3.0) = 1.55 m, FDE@3s = 3.0 m.
    assert res["nontl/ade@3s"].item() == pytest.approx(1.55, abs=1e-5)
    assert res["nontl/fde@3s"].item() == pytest.approx(3.0, abs=1e-5)
    assert res["nontl/ade@3s/n"].item() == 1  # the 20-step sample is not eligible at 3 s
    assert math.isnan(res["tl/ade@3s"].item()) and res["tl/ade@3s/n"].item() == 0
    assert res["bucket/nontl/high_speed/ade@5s"].item() == pytest.approx(2.55, abs=1e-5)
    assert res["bucket/nontl/stationary/ade@5s/n"].item() == 0


def _sideways(f, lateral_per_step):
    """Frame ``f`` with a constant lateral displacement per step (m) added to its expert future."""
    f["future_delta"][:, 1] = lateral_per_step * f["future_mask"].float()
    return f


def test_curve_gain_and_lateral_error_are_ratios_of_sums_over_curve_frames():
    # Expert lateral at 3 s (30 steps): 0.1 x 30 = 3.0 m left, 0.05 x 30 = 1.5 m right, 0.01 x 30 = 0.3 m
    # (below the 0.5 m curve threshold: not a curve frame).
    batch = batch_of([_sideways(frame([10.0] * 50, sid="a"), 0.1), _sideways(frame([10.0] * 50, sid="b"), -0.05),
                      _sideways(frame([10.0] * 50, sid="c"), 0.01)])
    pred = torch.stack([deltas([10.0] * 50)] * 3)
    pred[0, :, 1] = 0.05   # 1.5 m left: half the curve
    pred[1, :, 1] = -0.05  # 1.5 m right: all of it
    pred[2, :, 1] = 0.5    # far off, but not a curve frame
    res = displacement(pred, batch)
    assert res["path/curve_gain@3s/n"].item() == 2
    # Σ signed lateral / Σ |expert lateral| = (1.5 + 1.5) / (3.0 + 1.5); a mean of ratios would be 0.75.
    assert res["path/curve_gain@3s"].item() == pytest.approx(3.0 / 4.5, abs=1e-5)
    assert res["path/curve_lateral_error@3s"].item() == pytest.approx(1.5 / 4.5, abs=1e-5)
    # A plan that turns the wrong way scores a negative gain.
    assert displacement(-pred, batch)["path/curve_gain@3s"].item() == pytest.approx(-3.0 / 4.5, abs=1e-5)
    # Curve entries: only frames whose history drives straight. Frame b's last history row now curves at
    # κ = a_y / v² = 1.0 / 100 = 0.01 1/m (above the 0.005 entry threshold), so only frame a is an entry.
    batch["ego_history"][1, -1, 3] = 1.0
    res = displacement(pred, batch)
    assert res["path/curve_gain@3s/n"].item() == 2 and res["path/curve_entry_gain@3s/n"].item() == 1
    assert res["path/curve_entry_gain@3s"].item() == pytest.approx(1.5 / 3.0, abs=1e-5)
    assert res["path/curve_entry_lateral_error@3s"].item() == pytest.approx(1.5 / 3.0, abs=1e-5)


def test_a_ratio_key_keeps_its_weights_through_the_collection_and_the_sequence_sums():
    from torchmetrics import MetricCollection

    from redlight.metrics.results import collection_results, collection_sequence_sums

    batch = batch_of([_sideways(frame([10.0] * 50, sid="a"), 0.1), _sideways(frame([10.0] * 50, sid="b"), -0.05)])
    pred = torch.stack([deltas([10.0] * 50)] * 2)
    pred[0, :, 1], pred[1, :, 1] = 0.05, -0.05
    collection = MetricCollection({"displacement": DisplacementMetrics()}, prefix="test/")
    collection.update({"future_delta": pred}, batch)
    result = collection_results(collection)["test/path/curve_gain@3s"]
    assert result["value"] == pytest.approx(3.0 / 4.5, abs=1e-5) and result["n"] == 2
    sums = collection_sequence_sums(collection)
    j = sums["keys"].index("test/path/curve_gain@3s")
    # One sequence per frame: numerators 1.5 and 1.5, denominators |expert lateral| 3.0 and 1.5 (not 1 and 1).
    assert sorted(sums["sums"][:, j].round(5).tolist()) == [1.5, 1.5]
    assert sorted(sums["counts"][:, j].round(5).tolist()) == [1.5, 3.0]


def test_ratio_specs_bootstrap_numerator_and_denominator_together():
    from redlight.metrics.bootstrap import sequence_sums
    from redlight.metrics.functional.summary import Spec, summarize

    columns = {"v": torch.tensor([1.0, 2.0, 3.0]), "w": torch.tensor([2.0, 2.0, 4.0]),
               "m": torch.tensor([True, True, False]), "groups": torch.tensor([0, 1, 1])}
    spec = Spec("ratio", "v", ("m",), weight="w", population="all")
    out = summarize(columns, [spec])
    assert out["ratio"].item() == pytest.approx(3.0 / 4.0) and out["ratio/n"].item() == 2
    sums = sequence_sums(columns, [spec])
    assert sums["sums"][:, 0].tolist() == [1.0, 2.0] and sums["counts"][:, 0].tolist() == [2.0, 2.0]
    low, high = bootstrap_intervals(columns, [spec], BootstrapConfig(resamples=200))["ratio"]
    # Every resample is a ratio of the two sequences' sums: 1/2 (sequence 0 only), 3/4 or 2/2 (sequence 1 only).
    assert 0.5 - 1e-9 <= low <= 0.75 <= high <= 1.0 + 1e-9


def test_red_overshoot_known_answers():
    stop_at_15 = [10.0] * 10 + [5.0] * 10 + [0.0] * 30  # never reaches the line at 20 m
    frames = [
        frame(stop_at_15, tl_state=2, rho=20.0, present=True, sid="eligible"),
        frame([10.0] * 50, tl_state=2, rho=5.0, present=True, sid="gt_crosses"),   # not eligible
        frame(stop_at_15, tl_state=2, rho=45.0, present=True, sid="beyond_cap"),   # not capped
        frame(stop_at_15, tl_state=1, rho=20.0, present=True, sid="green"),        # not red
    ]
    batch = batch_of(frames)
    pred = torch.stack([deltas([8.0] * 50)] * 4)  # 8 m/s: crosses 20 m after 2.5 s
    res = rule_compliance(pred, batch)
    assert res["rule/red_overshoot"].item() == 1.0 and res["rule/red_overshoot/n"].item() == 1
    cols = rule_columns(pred, batch)
    assert cols["red_overshoot_eligible"].tolist() == [True, False, False, False]
    # Crossing is strict: a prediction that stops with its front exactly on the line (x = 20 m) has not
    # crossed; one that ends 5 cm past it has.
    on_line = torch.stack([deltas([10.0] * 10 + [5.0] * 20 + [0.0] * 20)] * 4)     # 10 + 10 = 20.0 m
    past = torch.stack([deltas([10.0] * 10 + [5.0] * 20 + [0.5] * 1 + [0.0] * 19)] * 4)  # 20.05 m
    assert rule_compliance(on_line, batch)["rule/red_overshoot"].item() == 0.0
    assert rule_compliance(past, batch)["rule/red_overshoot"].item() == 1.0


def test_stop_line_velocity_error_uses_closest_approach_or_first_crossing():
    stop_at_15 = [10.0] * 10 + [5.0] * 10 + [0.0] * 30
    frames = [
        frame(stop_at_15, tl_state=2, rho=20.0, present=True, sid="no_cross"),
        # Crosses 12 m at step 15 (10 m after 10 steps at 10 m/s, then 0.5 m per step): speed there 5 m/s.
        frame([10.0] * 10 + [5.0] * 40, tl_state=2, rho=12.0, present=True, sid="cross"),
    ]
    # The prediction's speed is 0.2 (k + 1) m/s at step index k, so every index gives a different error.
    pred = torch.stack([deltas([0.2 * (k + 1) for k in range(50)])] * 2)
    cols = rule_columns(pred, batch_of(frames))
    # no_cross: GT reaches 15 m at index 19 and stays there; the closest approach is the first such index,
    # 19, where GT moves at 5 m/s and the prediction at 4.0: error 1.0 (index 20 would give |4.2 - 0| = 4.2).
    # cross: GT is at 10 m after index 9, then +0.5 m per step: 12.0 m at index 13 (on the line, not past),
    # 12.5 m at index 14, the first crossing: |3.0 - 5| = 2.0 (index 13 would give 2.2, index 15 1.8).
    assert cols["stopline_vel_err"].tolist() == pytest.approx([1.0, 2.0], abs=1e-4)
    assert cols["stopline_vel_eligible"].tolist() == [True, True]


def test_green_false_stop_known_answers():
    frames = [frame([10.0] * 50, tl_state=1, sid="go"),
              frame([10.0] * 20 + [0.5] * 30, tl_state=1, sid="gt_stops")]  # GT stops: not eligible
    pred = torch.stack([deltas([10.0] * 25 + [0.5] * 25), deltas([10.0] * 50)])
    res = rule_compliance(pred, batch_of(frames))
    assert res["rule/green_false_stop"].item() == 1.0 and res["rule/green_false_stop/n"].item() == 1


def test_zero_eligible_is_nan_with_n_zero_never_a_crash():
    batch = batch_of([frame([10.0] * 50)])
    res = rule_compliance(deltas([10.0] * 50)[None], batch)
    for spec in RULE_SPECS:
        assert math.isnan(res[spec.key].item()) and res[f"{spec.key}/n"].item() == 0
    metric = RuleComplianceMetrics()
    out = metric.compute()  # before any update
    assert math.isnan(out["rule/red_overshoot"].item()) and out["rule/red_overshoot/n"].item() == 0


def test_aux_agreement_known_answers():
    frames = [frame([10.0] * 50, tl_state=2, rho=10.0, present=True, sid="a"),
              frame([10.0] * 50, tl_state=1, sid="b"), frame([10.0] * 50, tl_state=0, sid="c")]
    batch = batch_of(frames)
    outputs = {"tl_presence_logit": torch.tensor([1.0, 1.0, 1.0]),   # 2 of 3 right
               "tl_color_logit": torch.tensor([1.0, 1.0, 0.0]),      # red right, green wrong
               "sl_presence_logit": torch.tensor([1.0, -1.0, -1.0]),  # all right
               "sl_rho_hat": torch.tensor([0.3, 0.0, 0.0]),           # 12 m vs 10 m
               "sl_orient_hat": torch.tensor([[math.sin(0.1), math.cos(0.1)], [0, 1], [0, 1]])}
    res = aux_agreement(outputs, batch)
    assert res["aux/tl_presence_acc"].item() == pytest.approx(2 / 3)
    assert res["aux/tl_color_acc"].item() == pytest.approx(0.5) and res["aux/tl_color_acc/n"].item() == 2
    assert res["aux/sl_presence_acc"].item() == 1.0
    assert res["aux/sl_rho_mae"].item() == pytest.approx(2.0, abs=1e-5)
    assert res["aux/sl_orient_mae_deg"].item() == pytest.approx(math.degrees(0.1), abs=1e-3)
    absent = aux_agreement({}, batch)
    assert math.isnan(absent["aux/tl_presence_acc"].item()) and absent["aux/tl_presence_acc/n"].item() == 0


def test_comfort_and_coverage_known_answers():
    batch = batch_of([frame([10.0] * 25 + [7.0] * 25, sid="brake"), frame([10.0] * 50, sid="cruise")])
    res = comfort(batch["future_delta"], batch)
    assert res["comfort/nontl/gt_max_decel"].item() == pytest.approx((30.0 + 0.0) / 2, abs=1e-3)
    cov = coverage(batch)
    assert cov["coverage/all/dccl/hard_brake"].item() == 0.5
    assert math.isnan(cov["coverage/tl_relevant/dccl"].item())


def real_batches(root, n_batches=4, size=16):
    data = SplitData(root, "val")
    return [collate([data.sample(i) for i in range(k * size, min((k + 1) * size, len(data)))])
            for k in range(n_batches) if k * size < len(data)]


def fake_predictions(batch, seed):
    gen = torch.Generator().manual_seed(seed)
    b = batch["future_delta"].shape[0]
    out = {"future_delta": batch["future_delta"] * (1 + 0.3 * torch.rand(b, 1, 1, generator=gen))}
    out.update({"tl_presence_logit": torch.randn(b, generator=gen), "tl_color_logit": torch.randn(b, generator=gen),
                "sl_presence_logit": torch.randn(b, generator=gen), "sl_rho_hat": torch.rand(b, generator=gen),
                "sl_orient_hat": torch.randn(b, 2, generator=gen)})
    return out


def assert_same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        x, y = a[k].double(), b[k].double()
        assert (torch.isnan(x) and torch.isnan(y)) or torch.allclose(x, y, atol=1e-5), (k, x, y)


def _brute_force(preds: torch.Tensor, batch: dict) -> dict[str, float]:
    """TL ADE@3s and the red-overshoot rate from the README's definitions, frame by frame in plain Python (no
    redlight metric code): an independent reference for the torchmetrics classes."""
    ade, overshoot = [], []
    curve_turn = curve_expert = curve_n = 0.0  # path/curve_gain@2s: lateral (y) positions at step 20
    for i in range(len(batch["sample_id"])):
        gt, pr = batch["future_delta"][i].double(), preds[i].double()
        mask, rho = batch["future_mask"][i], float(batch["stop_line_rho"][i])
        sin, cos = (float(v) for v in batch["stop_line_sincos"][i])
        capped = bool(batch["stop_line_present"][i]) and 0.0 <= rho <= 40.0
        tl = int(batch["tl_state"][i]) != 0 or capped
        gx = gy = px = py = 0.0
        errors, gt_cross, pr_cross = [], False, False
        for t in range(50):
            gx, gy, px, py = gx + float(gt[t, 0]), gy + float(gt[t, 1]), px + float(pr[t, 0]), py + float(pr[t, 1])
            if t < 30:
                errors.append(math.hypot(px - gx, py - gy))
            sampled = "decision_frame" not in batch or not bool(batch["decision_frame"][i])
            if t == 19 and bool(mask[:20].all()) and abs(gy) >= 0.5 and sampled:
                curve_turn += py * math.copysign(1.0, gy)
                curve_expert += abs(gy)
                curve_n += 1
            gt_cross |= (gx - rho) * cos + gy * sin > 0
            pr_cross |= (px - rho) * cos + py * sin > 0
        if tl and bool(mask[:30].all()):
            ade.append(sum(errors) / 30)
        if int(batch["tl_state"][i]) == 2 and capped and rho > 0 and bool(mask.all()) and not gt_cross:
            overshoot.append(float(pr_cross))
    return {"tl/ade@3s": sum(ade) / len(ade), "rule/red_overshoot": sum(overshoot) / len(overshoot),
            "n_ade": len(ade), "n_overshoot": len(overshoot),
            "path/curve_gain@2s": curve_turn / curve_expert if curve_expert else math.nan, "n_curve": curve_n}


def test_classes_accumulated_batch_by_batch_match_a_frame_by_frame_reference(tiny_dataset):
    batches = real_batches(tiny_dataset)
    preds = [fake_predictions(b, i) for i, b in enumerate(batches)]
    displacement_metric, rules_metric = DisplacementMetrics(), RuleComplianceMetrics()
    for order in (range(len(batches)), reversed(range(len(batches)))):  # order of updates must not matter
        displacement_metric.reset()
        rules_metric.reset()
        for i in order:
            displacement_metric.update(preds[i], batches[i])
            rules_metric.update(preds[i], batches[i])
        whole = concat_batches(batches)
        reference = _brute_force(torch.cat([p["future_delta"] for p in preds]), whole)
        d, r = displacement_metric.compute(), rules_metric.compute()
        assert d["tl/ade@3s/n"].item() == reference["n_ade"] > 0
        assert d["tl/ade@3s"].item() == pytest.approx(reference["tl/ade@3s"], rel=1e-5)
        assert r["rule/red_overshoot/n"].item() == reference["n_overshoot"] > 0
        assert r["rule/red_overshoot"].item() == pytest.approx(reference["rule/red_overshoot"], abs=1e-6)
        assert d["path/curve_gain@2s/n"].item() == reference["n_curve"] > 0
        assert d["path/curve_gain@2s"].item() == pytest.approx(reference["path/curve_gain@2s"], rel=1e-5)
    assert_same(displacement_metric.compute(), displacement(torch.cat([p["future_delta"] for p in preds]), whole))


def _ddp_metrics(rank, world, batches):
    collection = metric_template()
    for i, b in enumerate(batches):
        if i % world == rank:  # ranks hold different data (and different amounts of it)
            collection.update(fake_predictions(b, i), b)
    return {k: v.clone() for k, v in collection.compute().items()}


@pytest.mark.ddp
def test_two_ranks_equal_one_rank_on_all_the_data(tiny_dataset):
    batches = real_batches(tiny_dataset, n_batches=5, size=13)
    ranks = run_on_ranks(_ddp_metrics, batches, timeout_s=120)
    single = metric_template()
    for i, b in enumerate(batches):
        single.update(fake_predictions(b, i), b)
    expected = single.compute()
    for result in ranks:
        assert_same(result, expected)


def test_stage_collections_are_prefixed_clones():
    cols = stage_collections()
    assert set(cols) == {"val", "test"} and cols["val"] is not cols["test"]
    batch = batch_of([frame([10.0] * 50)])
    cols["val"].update({"future_delta": batch["future_delta"]}, batch)
    keys = cols["val"].compute().keys()
    for key in ("val/tl/ade@3s", "val/rule/red_overshoot/n", "val/bucket/tl/future_decel/ade@5s"):
        assert key in keys


def synthetic_columns(n_groups, per_group=5, seed=0):
    gen = torch.Generator().manual_seed(seed)
    g = torch.arange(n_groups).repeat_interleave(per_group)
    group_effect = torch.randn(n_groups, generator=gen)[g]
    value = 1.0 + group_effect + 0.5 * torch.randn(len(g), generator=gen)
    return {"groups": g, "value": value, "ok": torch.ones(len(g), dtype=torch.bool)}


def test_bootstrap_ci_contains_point_estimate_and_shrinks_with_n():
    from redlight.metrics.functional.summary import Spec, summarize

    spec = [Spec("m", "value", ("ok",), population="all")]
    widths = []
    for n in (20, 80, 320):
        cols = synthetic_columns(n)
        point = summarize(cols, spec)["m"].item()
        low, high = bootstrap_intervals(cols, spec, BootstrapConfig(resamples=500, seed=1))["m"]
        assert low <= point <= high
        widths.append(high - low)
    assert widths[0] > widths[1] > widths[2]
    # Deterministic for a seed.
    cols = synthetic_columns(50)
    again = bootstrap_intervals(cols, spec, BootstrapConfig(seed=3))
    assert bootstrap_intervals(cols, spec, BootstrapConfig(seed=3)) == again


def test_bootstrap_resamples_sequences_not_frames():
    from redlight.metrics.functional.summary import Spec

    spec = [Spec("m", "value", ("ok",), population="all")]
    cols = synthetic_columns(30, per_group=10)
    seq_ci = bootstrap_intervals(cols, spec, BootstrapConfig(seed=0))["m"]
    frames = dict(cols, groups=torch.arange(len(cols["groups"])))  # pretend every frame is independent
    frame_ci = bootstrap_intervals(frames, spec, BootstrapConfig(seed=0))["m"]
    assert (seq_ci[1] - seq_ci[0]) > 1.5 * (frame_ci[1] - frame_ci[0])  # correlated frames: wider CI


def test_paired_bootstrap_detects_a_real_difference():
    from redlight.metrics.functional.summary import Spec

    spec = [Spec("err", "value", ("ok",), population="all")]
    a = synthetic_columns(100)
    b = dict(a, value=a["value"] - 0.2)  # B is 0.2 better on every frame
    out = paired_bootstrap(a, b, spec, BootstrapConfig(seed=0))["err"]
    assert out["delta"] == pytest.approx(-0.2, abs=1e-6)
    assert out["high"] < 0 and out["p_b_better"] == 1.0
    with pytest.raises(ValueError, match="not aligned"):
        paired_bootstrap(a, dict(a, groups=a["groups"].flip(0)), spec)


def _bucket_frame(v0, kappa=0.0, tl_state=0, present=False, rho=0.0, speeds=None, sid="x"):
    f = frame(speeds or [v0] * 50, tl_state=tl_state, rho=rho, present=present, v0=v0, sid=sid)
    # History: constant speed v0 along x with lateral acceleration v0² κ, so history_curvature = κ.
    f["ego_history"][:, 0], f["ego_history"][:, 3] = v0, v0 * v0 * kappa
    return f


def test_speed_buckets_at_their_edges():
    from redlight.metrics.functional.displacement import scenario_buckets

    frames = [_bucket_frame(v, sid=str(v)) for v in (0.999, 1.0, 4.999, 5.0, 9.999, 10.0)]
    b = scenario_buckets(batch_of(frames), MetricConfig())
    # stationary v0 < 1; low 1 <= v0 < 5; medium 5 <= v0 < 10; high v0 >= 10 (README).
    assert b["stationary"].tolist() == [True, False, False, False, False, False]
    assert b["low_speed"].tolist() == [False, True, True, False, False, False]
    assert b["medium_speed"].tolist() == [False, False, False, True, True, False]
    assert b["high_speed"].tolist() == [False, False, False, False, False, True]


def test_curvature_buckets_at_the_edge_and_for_a_stationary_frame():
    from redlight.metrics.functional.displacement import scenario_buckets

    frames = [_bucket_frame(10.0, kappa=0.02, sid="edge"), _bucket_frame(10.0, kappa=0.0201, sid="above"),
              _bucket_frame(10.0, kappa=-0.0201, sid="left"), _bucket_frame(0.5, kappa=0.5, sid="stationary")]
    b = scenario_buckets(batch_of(frames), MetricConfig())
    # |κ| = 0.02 is low (high needs > 0.02); a frame slower than 1 m/s counts as low curvature.
    assert b["high_curvature"].tolist() == [False, True, True, False]
    assert b["low_curvature"].tolist() == [True, False, False, True]


def test_future_trigger_buckets_follow_the_dccl_and_accl_triggers():
    from redlight.metrics.functional.displacement import scenario_buckets

    brake = [10.0] * 5 + [max(10.0 - 0.4 * k, 0.0) for k in range(1, 46)]  # -4 m/s²: hard brake
    launch = [0.1 * k for k in range(1, 51)]  # from rest at +1 m/s²
    frames = [_bucket_frame(10.0, speeds=brake, sid="brake"), _bucket_frame(0.0, speeds=launch, sid="launch"),
              _bucket_frame(10.0, sid="cruise")]
    b = scenario_buckets(batch_of(frames), MetricConfig())
    assert b["future_decel"].tolist() == [True, False, False]
    assert b["future_accel"].tolist() == [False, True, False]


def test_a_frame_with_only_a_stop_line_is_on_the_tl_slice():
    frames = [frame([10.0] * 50, tl_state=0, present=True, rho=30.0, sid="line_only"),
              frame([10.0] * 50, tl_state=0, present=True, rho=41.0, sid="line_beyond_cap"),
              frame([10.0] * 50, tl_state=0, sid="nothing")]
    cols = displacement_columns(deltas([11.0] * 50)[None].expand(3, -1, -1), batch_of(frames))
    assert cols["tl"].tolist() == [True, False, False] and cols["nontl"].tolist() == [False, True, True]


def test_paired_ties_have_no_better_side():
    from redlight.metrics.functional.summary import Spec

    cols = synthetic_columns(40)
    specs = [Spec("same", "value", ("ok",), population="all"), Spec("better", "value", ("ok",), population="all")]
    b = dict(cols)
    result = paired_bootstrap(cols, {**b, "value": cols["value"]}, specs[:1], BootstrapConfig(resamples=200))
    assert result["same"]["delta"] == 0.0 and math.isnan(result["same"]["p_b_better"])  # on main: p = 0
    lower = paired_bootstrap(cols, {**b, "value": cols["value"] - 0.5}, specs[1:], BootstrapConfig(resamples=200))
    assert lower["better"]["p_b_better"] == 1.0  # lower is better by default


def test_decision_slices_and_the_state_breakdown_on_hand_built_frames():
    stop_at_15 = [10.0] * 10 + [5.0] * 10 + [0.0] * 30  # the expert stops short of a line 20 m ahead
    braking = frame(stop_at_15, tl_state=2, rho=20.0, present=True, sid="braking")
    braking["ego_history"][:, 0] = torch.linspace(13.0, 10.0, 16)  # -2 m/s² over the last 1.5 s
    frames = [
        frame(stop_at_15, tl_state=2, rho=20.0, present=True, sid="decision"),  # 10 m/s, constant history
        braking,
        frame([0.0] * 50, tl_state=2, rho=3.0, present=True, sid="red_wait"),  # waits; the expert holds
        frame([0.0] * 10 + [2.0] * 40, tl_state=1, sid="green_launch", v0=0.0),  # launches after 1 s
        frame([0.0] * 50, tl_state=1, sid="green_stays", v0=0.0),  # the expert does not launch: no slice
        # Below 1 m/s throughout, but the expert rolls 4.5 m to its line: it does not hold, so no red wait
        # (counted, it would make the expert itself a creeper).
        frame([0.9] * 50, tl_state=2, rho=6.0, present=True, sid="rolling_up", v0=0.9),
    ]
    batch = batch_of(frames)
    # The leaked command of main's last history row must not decide the state: braking only from velocities.
    batch["ego_history"][0, -1, 2] = -6.0
    pred = torch.stack([deltas([10.0] * 50), deltas([10.0] * 50), deltas([0.3] * 50), deltas([0.0] * 50),
                        deltas([0.0] * 50), deltas([0.9] * 50)])
    cols = rule_columns(pred, batch)
    assert cols["state_decision"].tolist() == [True, False, False, False, False, False]
    assert cols["state_braking"].tolist() == [False, True, False, False, False, False]
    assert cols["state_at_rest"].tolist() == [False, False, True, True, True, True]
    assert cols["red_wait_eligible"].tolist() == [False, False, True, False, False, False]
    assert cols["green_launch_eligible"].tolist() == [False, False, False, True, False, False]
    # Driving on at v0 for 5 s: 50 m crosses the lines 20 m ahead; 4.5 m does not reach the one 6 m ahead.
    assert cols["keep_speed_crosses"].tolist() == [1.0, 1.0, 0.0, 0.0, 0.0, 0.0]
    res = rule_compliance(pred, batch)
    assert res["rule/decision/red_overshoot"].item() == 1.0 and res["rule/decision/red_overshoot/n"].item() == 1
    assert res["rule/state/braking/red_overshoot/n"].item() == 1
    assert res["rule/state/at_rest/red_overshoot/n"].item() == 2  # the red wait and the roll-up
    # The wait's plan travels 0.3 m/s x 5 s = 1.5 m > 0.5 m: a creep, though it stays short of the line 3 m ahead.
    assert res["rule/red_wait_creep"].item() == 1.0 and res["rule/red_wait_creep/n"].item() == 1
    assert res["rule/decision/green_false_stop"].item() == 1.0  # the plan never launches
    stay = rule_compliance(torch.zeros_like(pred), batch)
    assert stay["rule/red_wait_creep"].item() == 0.0 and stay["rule/decision/red_overshoot"].item() == 0.0


def test_the_red_decision_frames_split_by_the_lights_phase():
    stop_at_15 = [10.0] * 10 + [5.0] * 10 + [0.0] * 30  # the expert stops short of a line 20 m ahead
    frames = [frame(stop_at_15, tl_state=2, rho=20.0, present=True, sid=sid) for sid in ("amber", "red", "red2")]
    green = frame([10.0] * 50, tl_state=1, sid="green")
    batch = batch_of([*frames, green])
    pred = torch.stack([deltas([10.0] * 50), deltas([10.0] * 50), deltas(stop_at_15), deltas([10.0] * 50)])
    # Without tl_amber the phase is unknown: both slices are empty, the decision slice is unchanged.
    res = rule_compliance(pred, batch)
    assert res["rule/decision/amber/red_overshoot/n"].item() == 0
    assert res["rule/decision/red/red_overshoot/n"].item() == 0
    assert res["rule/decision/red_overshoot"].item() == pytest.approx(2 / 3)
    batch["tl_amber"] = torch.tensor([True, False, False, False])
    cols = rule_columns(pred, batch)
    assert cols["phase_amber"].tolist() == [True, False, False, False]
    assert cols["phase_red"].tolist() == [False, True, True, False]  # green is neither
    res = rule_compliance(pred, batch)
    assert res["rule/decision/amber/red_overshoot"].item() == 1.0 and res["rule/decision/amber/red_overshoot/n"] == 1
    assert res["rule/decision/red/red_overshoot"].item() == 0.5 and res["rule/decision/red/red_overshoot/n"] == 2
    assert res["rule/decision/red_overshoot"].item() == pytest.approx(2 / 3)  # the union of the two
