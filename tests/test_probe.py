"""The counterfactual probe: known answers on hand-built predictions, n = 0 without swapped frames, and the
module's second rollout on the counterfactual rows only (with perception's colour swapped for the oracle)."""

import math

import pytest
import torch
from test_metrics import batch_of, deltas, frame

from redlight.data.schema import TL_GREEN, TL_RED
from redlight.metrics.functional.probe import PROBE_SPECS, counterfactual_probe
from redlight.metrics.probe import CounterfactualProbe

STOP_AT_15 = [10.0] * 10 + [5.0] * 10 + [0.0] * 30  # 15 m, never reaching a line at 20 m
CRUISE = [10.0] * 50                               # 50 m in 5 s


def probe_batch():
    frames = [frame(STOP_AT_15, tl_state=TL_RED, rho=20.0, present=True, sid="red"),
              frame(CRUISE, tl_state=TL_GREEN, sid="green"),
              frame(CRUISE, tl_state=TL_GREEN, sid="no_counterfactual")]
    batch = batch_of(frames)
    batch["has_swapped"] = torch.tensor([True, True, False])
    return batch


def test_known_answers_of_a_policy_that_follows_the_light():
    batch = probe_batch()
    # As rendered: stop at red (15 m), go at green (50 m). Swapped: go through the red-turned-green
    # (50 m, crossing the line), stop at the green-turned-red (15 m).
    preds = {"future_delta": torch.stack([deltas(STOP_AT_15), deltas(CRUISE), deltas(CRUISE)]),
             "swapped_future_delta": torch.stack([deltas(CRUISE), deltas(STOP_AT_15), deltas(CRUISE)]),
             "tl_color_logit": torch.tensor([2.0, -2.0, -2.0]),
             "swapped_tl_color_logit": torch.tensor([-1.0, 1.0, 0.0])}
    res = counterfactual_probe(preds, batch)
    assert res["probe/travel_delta@5s"].item() == pytest.approx(35.0, abs=1e-4)  # (50-15) on both frames
    assert res["probe/travel_delta@5s/n"].item() == 2  # the frame without a counterfactual is left out
    assert res["probe/red_overshoot/original"].item() == 0.0 and res["probe/red_overshoot/swapped"].item() == 1.0
    assert res["probe/red_overshoot/original/n"].item() == 1
    assert res["probe/decision_flip"].item() == 1.0
    assert res["probe/aux_color_flip"].item() == 1.0
    assert res["probe/aux_p_red/red"].item() == pytest.approx(torch.sigmoid(torch.tensor(2.0)).item())
    assert res["probe/aux_p_red/red_swapped"].item() == pytest.approx(torch.sigmoid(torch.tensor(-1.0)).item())
    assert res["probe/aux_p_red/green_swapped"].item() == pytest.approx(torch.sigmoid(torch.tensor(1.0)).item())


def test_a_policy_blind_to_the_light_scores_zero():
    batch = probe_batch()
    same = torch.stack([deltas(STOP_AT_15), deltas(CRUISE), deltas(CRUISE)])
    res = counterfactual_probe({"future_delta": same, "swapped_future_delta": same.clone()}, batch)
    assert res["probe/travel_delta@5s"].item() == 0.0 and res["probe/decision_flip"].item() == 0.0
    assert res["probe/red_overshoot/original"].item() == res["probe/red_overshoot/swapped"].item() == 0.0
    assert math.isnan(res["probe/aux_color_flip"].item()) and res["probe/aux_color_flip/n"].item() == 0  # no head


def test_data_without_swapped_frames_reports_n_zero_and_never_fails():
    batch = probe_batch()
    del batch["has_swapped"]  # real logs: no counterfactual at all
    preds = {"future_delta": torch.stack([deltas(CRUISE)] * 3)}
    res = counterfactual_probe(preds, batch)
    for spec in PROBE_SPECS:
        assert math.isnan(res[spec.key].item()) and res[f"{spec.key}/n"].item() == 0
    metric = CounterfactualProbe()
    metric.update(preds, batch)
    assert metric.compute()["probe/travel_delta@5s/n"].item() == 0


def test_the_module_reruns_only_counterfactual_rows_and_swaps_perception_for_the_oracle(tiny_dataset):
    from redlight.data.schema import collate
    from redlight.data.split import SplitData
    from redlight.model.oracle import OracleConfig
    from redlight.model.vla import VLAConfig
    from redlight.module import RedLightModule

    data = SplitData(tiny_dataset, "val")
    has = data.has_swapped()
    with_cf = [i for i in range(len(data)) if has[i]][:8]
    without = [i for i in range(len(data)) if not has[i]][:8]
    batch = collate([data.sample(i) for i in sorted(with_cf + without)])
    assert batch["has_swapped"].any() and not batch["has_swapped"].all()
    torch.manual_seed(0)
    module = RedLightModule(vla=VLAConfig(oracle=OracleConfig(enabled=True))).eval()
    calls = []
    original = module.vla.rollout
    module.vla.rollout = lambda b: calls.append(b) or original(b)
    out = module.rollout_with_probe(batch)
    rows = batch["has_swapped"]
    # The original pass, the plan-sensitivity pass where it has rows (test_plan_sensitivity.py), the swapped one.
    assert len(calls) == 2 + int(bool(out["sensitivity_rows"].any()))
    assert calls[-1]["images"].shape[0] == int(rows.sum())
    assert torch.equal(calls[-1]["images"], batch["images_swapped"][rows])
    swapped_tl = calls[-1]["tl_state"]
    assert torch.equal(swapped_tl, torch.where(batch["tl_state"][rows] == TL_RED, TL_GREEN, TL_RED))
    assert torch.equal(out["swapped_future_delta"][~rows], out["future_delta"][~rows])
    # The oracle reads perception, so it responds to the counterfactual; its rows differ.
    assert not torch.allclose(out["swapped_future_delta"][rows], out["future_delta"][rows])


def test_a_red_wait_that_launches_only_when_shown_green_is_a_decision_flip():
    # At rest 2 m before a red line; as rendered the plan waits, shown green it launches. Before the fix "stop"
    # meant "below 1 m/s at some step", which a plan from rest always is: the flip read 0.
    wait = frame([0.0] * 50, tl_state=TL_RED, rho=2.0, present=True, sid="wait")
    batch = batch_of([wait])
    batch["has_swapped"] = torch.tensor([True])
    launch = [0.0] * 10 + [min(0.2 * k, 8.0) for k in range(40)]
    preds = {"future_delta": deltas([0.0] * 50)[None], "swapped_future_delta": deltas(launch)[None]}
    res = counterfactual_probe(preds, batch)
    assert res["probe/decision_flip"].item() == 1.0
    same = counterfactual_probe({"future_delta": deltas([0.0] * 50)[None],
                                 "swapped_future_delta": deltas([0.0] * 50)[None]}, batch)
    assert same["probe/decision_flip"].item() == 0.0


def test_keep_speed_share_on_the_decision_slice():
    # Moving without braking toward red lines that the expert stops for: keeping 10 m/s for 5 s (50 m) crosses
    # a line 30 m ahead; keeping 6 m/s (30 m) does not reach one 35 m ahead.
    fast = frame([10.0] * 10 + [5.0] * 10 + [0.0] * 30, tl_state=TL_RED, rho=30.0, present=True, sid="fast")
    slow = frame([6.0] * 10 + [3.0] * 10 + [0.0] * 30, tl_state=TL_RED, rho=35.0, present=True, sid="slow")
    batch = batch_of([fast, slow])
    batch["has_swapped"] = torch.tensor([True, True])
    plans = torch.stack([fast["future_delta"], slow["future_delta"]])
    res = counterfactual_probe({"future_delta": plans, "swapped_future_delta": plans}, batch)
    assert res["probe/decision/keep_speed_crosses/n"].item() == 2
    assert res["probe/decision/keep_speed_crosses"].item() == pytest.approx(0.5)
