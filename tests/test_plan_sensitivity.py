"""The plan-sensitivity probe: known answers for a policy that continues its history and one that follows its
route, the frame sample (deterministic, moving frames only), and the module wiring at test."""

import math
import zlib

import torch

from redlight.kinematics import DT, history_curvature
from redlight.metrics.functional.sensitivity import (
    HISTORY_CURVATURE,
    MIN_SPEED,
    ROUTE_SHIFT_M,
    perturbed_inputs,
    plan_sensitivity,
    sensitivity_rows,
)
from redlight.metrics.sensitivity import PlanSensitivity


def _frames(speeds):
    b = len(speeds)
    v = torch.tensor(speeds, dtype=torch.float32)
    history = torch.zeros(b, 16, 4)
    history[:, :, 0] = v[:, None]
    route = torch.zeros(b, 20, 2)
    route[..., 0] = torch.arange(20.0) * 5.0  # a straight road ahead, the ego on its centre
    return {"ego_history": history, "route": route, "goal": route[:, -1].clone(), "v0": v,
            "sample_id": [f"s{i}" for i in range(b)], "sequence_id": [f"q{i}" for i in range(b)]}


def _continue_history(inputs):
    """Keeps v0 and the last history row's curvature: the plan a residual decoder gives with zero outputs."""
    v, kappa = inputs["v0"], history_curvature(inputs["ego_history"])
    psi = kappa[:, None] * v[:, None] * DT * torch.arange(1, 51.0)
    return torch.stack([v[:, None] * DT * torch.cos(psi), v[:, None] * DT * torch.sin(psi)], -1)


def _follow_route(inputs):
    """Drives at v0 on the route's lateral position (the route is straight here, so the plan is its line)."""
    v, offset = inputs["v0"], inputs["route"][:, 0, 1]
    delta = torch.zeros(len(v), 50, 2)
    delta[..., 0] = v[:, None] * DT
    delta[:, 0, 1] = offset  # step onto the route at once
    return delta


def _preds(policy, batch):
    rows = sensitivity_rows(batch, every=1)
    shifted, bent = perturbed_inputs(batch)
    return {"future_delta": policy(batch), "route_shifted_future_delta": policy(shifted),
            "history_bent_future_delta": policy(bent), "sensitivity_rows": rows}


def test_a_policy_that_continues_its_history_scores_one_continuation_and_no_route_following():
    batch = _frames([10.0, 8.0, 2.0])
    out = plan_sensitivity(_preds(_continue_history, batch), batch)
    assert int(out["probe/history_continuation@3s/n"]) == 2  # 2 m/s is below MIN_SPEED
    # This plan's lateral position after 30 steps is sum_k v DT sin(kappa v DT k), a little more than the arc's
    # kappa d^2 / 2 (its first step is already turned): 1.033 of it at 10 and at 8 m/s, computed here by hand.
    ratios = []
    for v in (10.0, 8.0):
        lateral = sum(v * DT * math.sin(HISTORY_CURVATURE * v * DT * k) for k in range(1, 31))
        ratios.append(lateral / (0.5 * HISTORY_CURVATURE * (v * 3.0) ** 2))
    assert math.isclose(float(out["probe/history_continuation@3s"]), sum(ratios) / 2, rel_tol=1e-4)
    assert 1.02 < sum(ratios) / 2 < 1.04
    assert abs(float(out["probe/route_follow@3s"])) < 1e-6


def test_a_policy_that_follows_its_route_scores_one_route_following_and_no_continuation():
    batch = _frames([10.0, 6.0])
    out = plan_sensitivity(_preds(_follow_route, batch), batch)
    assert math.isclose(float(out["probe/route_follow@3s"]), 1.0, abs_tol=1e-6)
    assert abs(float(out["probe/history_continuation@3s"])) < 1e-6
    shifted, bent = perturbed_inputs(batch)
    assert torch.allclose(shifted["route"][..., 1], torch.full((2, 20), ROUTE_SHIFT_M))
    assert torch.allclose(history_curvature(bent["ego_history"]), torch.full((2,), HISTORY_CURVATURE))
    assert torch.equal(bent["route"], batch["route"]) and torch.equal(shifted["ego_history"], batch["ego_history"])


def test_the_sample_is_moving_frames_chosen_by_their_ids():
    batch = _frames([MIN_SPEED - 0.01, MIN_SPEED] * 20)
    rows = sensitivity_rows(batch, every=4)
    expected = [zlib.crc32(s.encode()) % 4 == 0 and i % 2 == 1 for i, s in enumerate(batch["sample_id"])]
    assert rows.tolist() == expected and 0 < sum(expected) < 20
    # The same frame gets the same answer in any batch: membership reads only its id and speed.
    sub = {k: (v[::-1] if isinstance(v, list) else v.flip(0)) for k, v in batch.items()}
    assert sensitivity_rows(sub, every=4).tolist() == expected[::-1]


def test_without_perturbed_predictions_n_is_zero():
    batch = _frames([10.0])
    out = plan_sensitivity({"future_delta": _follow_route(batch)}, batch)
    assert int(out["probe/route_follow@3s/n"]) == 0 and math.isnan(float(out["probe/route_follow@3s"]))
    metric = PlanSensitivity()
    metric.update(_preds(_follow_route, batch), batch)
    assert int(metric.compute()["probe/route_follow@3s/n"]) == 1


def test_the_module_runs_both_rollouts_on_the_sampled_rows_only(tiny_dataset):
    from redlight.data.datamodule import collate
    from redlight.data.split import SplitData
    from redlight.module import RedLightModule

    data = SplitData(tiny_dataset, "val")
    batch = collate([data.sample(i) for i in range(min(len(data), 48))])
    rows = sensitivity_rows(batch)
    assert rows.any() and not rows.all()
    torch.manual_seed(0)
    module = RedLightModule().eval()
    calls = []
    original = module.vla.rollout
    module.vla.rollout = lambda b: calls.append(b) or original(b)
    with torch.no_grad():
        out = module.rollout_with_probe(batch)
    k = int(rows.sum())
    probed = calls[1]  # one call holds both perturbations of the sampled rows: shifted, then bent
    assert probed["route"].shape[0] == 2 * k
    assert torch.allclose(probed["route"][:k] - batch["route"][rows], torch.tensor([0.0, ROUTE_SHIFT_M]))
    assert torch.equal(probed["ego_history"][:k], batch["ego_history"][rows])
    assert torch.equal(probed["route"][k:], batch["route"][rows])
    assert torch.allclose(history_curvature(probed["ego_history"][k:]) - history_curvature(batch["ego_history"][rows]),
                          torch.full((k,), HISTORY_CURVATURE), atol=1e-6)
    for key in ("route_shifted_future_delta", "history_bent_future_delta"):
        assert torch.equal(out[key][~rows], out["future_delta"][~rows])
    assert not torch.equal(out["route_shifted_future_delta"][rows], out["future_delta"][rows])
    # Off (validation with the probe off): no extra rollout and no sensitivity keys.
    calls.clear()
    with torch.no_grad():
        plain = module.rollout_with_probe(batch, probe=False)
    assert len(calls) == 1 and "sensitivity_rows" not in plain
