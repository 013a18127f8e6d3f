"""The plan-sensitivity probe: does a lateral plan follow the road, or continue the vehicle's own motion?

On a sample of moving test frames the policy is run twice more, each time with one input changed:

- ``route shifted``: the route and the goal moved ``ROUTE_SHIFT_M`` to the left (as if the ego had drifted
  that far right of its lane). A plan that follows the road moves left with them;
- ``history bent``: the last ``ego_history`` row given a curvature ``HISTORY_CURVATURE`` more (its lateral
  acceleration raised by κ·v²; the row the kinematic decoder starts from). A plan that continues the
  vehicle's current motion curves with it.

``probe/route_follow@3s`` is the plan's lateral move at 3 s over the shift (1: it follows the route
entirely; 0: it ignores it). ``probe/history_continuation@3s`` is its lateral move at 3 s over what
continuing the extra curvature along the plan's own 3 s path would give, κ·d²/2 (1: pure continuation;
0: it ignores the history). The expert's future is the same whatever the input, so neither has a label; they
say what the plan *depends on*. A closed loop feeds a policy's own curvature back as the next history: a
plan that continues it and ignores the route drifts off the road (measured: docs/decoder.md).

Frames: v0 at least ``MIN_SPEED`` (m/s), and one in ``every`` by a hash of the sample id, so the sample is
the same whatever the batch, the rank count or the order. Predictions ``route_shifted_future_delta`` and
``history_bent_future_delta`` (B, 50, 2) m with ``sensitivity_rows`` (B,) bool; a batch without them (or a
run with the probe off) reports n = 0.
"""

from __future__ import annotations

import zlib

import torch
from torch import Tensor

from redlight.kinematics import DT, step_speeds
from redlight.metrics.functional.config import MetricConfig
from redlight.metrics.functional.summary import SAMPLED, Spec, sampled_frames, summarize

ROUTE_SHIFT_M = 1.0
"""m: the route and goal move this far to the ego's left."""
HISTORY_CURVATURE = 0.005
"""1/m: the extra curvature given to the last history row (a 200 m radius)."""
MIN_SPEED = 5.0
"""m/s: frames slower than this are not probed (κ·d²/2 is too small to measure)."""
HORIZON_S = 3.0
"""s: both ratios read the plan's lateral position at this time."""
EVERY = 16
"""One frame in this many (by a hash of its sample id) is probed: at 4 the two extra rollouts cost a third of
the test stage's rollouts (measured: 1.35 against 1.02 s per 256 frames), at 16 about a twelfth; about 350 of
the 11,424 test frames of the default world, enough for a mean of a smooth response."""

SENSITIVITY_SPECS = [
    Spec("probe/route_follow@3s", "route_follow", ("sensitivity_valid",), higher_is_better=True),
    Spec("probe/history_continuation@3s", "history_continuation", ("sensitivity_valid",)),
]


def sensitivity_rows(batch: dict, every: int = EVERY) -> Tensor:
    """(B,) bool: the frames the probe perturbs (v0 >= ``MIN_SPEED`` and crc32(sample_id) % every == 0)."""
    v0 = batch["v0"]
    picked = torch.tensor([zlib.crc32(str(s).encode()) % every == 0 for s in batch["sample_id"]],
                          dtype=torch.bool, device=v0.device)
    return picked & (v0 >= MIN_SPEED)


def perturbed_inputs(sub: dict) -> tuple[dict, dict]:
    """The two perturbed copies of the model inputs ``sub`` (tensors with a leading row dim): the route and goal
    shifted left by ``ROUTE_SHIFT_M``, and the last history row bent by ``HISTORY_CURVATURE``."""
    shifted = dict(sub)
    left = torch.tensor([0.0, ROUTE_SHIFT_M], dtype=sub["route"].dtype, device=sub["route"].device)
    shifted["route"] = sub["route"] + left
    shifted["goal"] = sub["goal"] + left
    bent = dict(sub)
    history = sub["ego_history"].clone()
    speed_sq = history[:, -1, 0] ** 2 + history[:, -1, 1] ** 2
    history[:, -1, 3] = history[:, -1, 3] + HISTORY_CURVATURE * speed_sq
    bent["ego_history"] = history
    return shifted, bent


def _lateral_at(delta: Tensor, steps: int) -> Tensor:
    return delta[:, :steps, 1].sum(dim=1)


def sensitivity_columns(preds: dict[str, Tensor], batch: dict, cfg: MetricConfig = MetricConfig()) -> dict[str, Tensor]:
    """Per-sample columns ``route_follow``, ``history_continuation`` and the mask ``sensitivity_valid``: all
    (B,)."""
    original = preds["future_delta"].float()
    b, device = original.shape[0], original.device
    rows = preds.get("sensitivity_rows")
    valid = torch.zeros(b, dtype=torch.bool, device=device) if rows is None else rows.bool().to(device)
    steps = int(round(HORIZON_S / DT))
    lateral = _lateral_at(original, steps)
    shifted = preds.get("route_shifted_future_delta", original).float()
    bent = preds.get("history_bent_future_delta", original).float()
    travel = step_speeds(original[:, :steps]).sum(dim=1) * DT
    continuation = 0.5 * HISTORY_CURVATURE * travel ** 2
    valid = valid & (continuation > 0)
    return {
        "sensitivity_valid": valid,
        "route_follow": (_lateral_at(shifted, steps) - lateral) / ROUTE_SHIFT_M,
        "history_continuation": (_lateral_at(bent, steps) - lateral) / continuation.clamp_min(1e-9),
        SAMPLED: sampled_frames(batch, original),
    }


def plan_sensitivity(preds: dict[str, Tensor], batch: dict, cfg: MetricConfig = MetricConfig()) -> dict[str, Tensor]:
    """Functional twin of ``PlanSensitivity``: each key with ``/n``; n = 0 without the perturbed predictions."""
    return summarize(sensitivity_columns(preds, batch, cfg), SENSITIVITY_SPECS)
