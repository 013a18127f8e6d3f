"""Extra val/test frames at decision points, so that every decision slice of the rule metrics has a population
worth a confidence interval (world v4).

Seven evenly spread frames per 20 s sequence rarely land where the light alone decides: on world v4's test
split they give 22 frames in ``rule/decision/red_overshoot``'s slice (moving, not braking, a red light and a
line ahead that the expert stops for) and 120 in ``rule/decision/green_false_stop``'s. So each val/test
sequence also gets, per slice, up to a configured number of frames spread evenly over the steps that belong
to that slice. Membership is decided by the metric's own column function (``rule_columns`` with the default
``MetricConfig``, the ground truth standing in for the prediction; slice membership never reads it), so the
sampler and the metric cannot disagree.

These frames carry ``decision_frame`` True. Only the decision slices count them (``Spec.population`` "all");
every other metric keeps the evenly spread frames as its population. Frames of one event are close in time
and alike: the bootstrap resamples sequences, so their CI is that of the events, not of the frame count.
"""

from __future__ import annotations

import numpy as np

from redlight.data.schema import HISTORY_STEPS, collate
from redlight.data.synthetic.world import Sequence, WorldConfig, cut_frames_at, ego_light_index
from redlight.kinematics import DT
from redlight.metrics.functional.config import MetricConfig
from redlight.metrics.functional.rules import rule_columns

SLICES = ("red_decision", "green_launch", "red_wait")
"""The fields of ``world.DecisionFrameConfig``, one per decision slice."""


def _slice_members(samples: list[dict]) -> dict[str, np.ndarray]:
    batch = collate(samples)
    cols = rule_columns(batch["future_delta"], batch, MetricConfig())
    return {
        "red_decision": (cols["red_overshoot_eligible"] & cols["state_decision"]).numpy(),
        "green_launch": cols["green_launch_eligible"].numpy(),
        "red_wait": cols["red_wait_eligible"].numpy(),
    }


def spread(count: int, k: int) -> np.ndarray:
    """Up to ``k`` indices into ``range(count)`` spread evenly, first and last included: (min(k, count),) int."""
    if k <= 0 or count == 0:
        return np.zeros(0, dtype=np.int64)
    if count <= k:
        return np.arange(count)
    return np.unique(np.round(np.linspace(0, count - 1, k)).astype(np.int64))


def decision_frames(seq: Sequence, rng: np.random.Generator, sequence_id: str, config: WorldConfig,
                    taken: set[int]) -> list[tuple[int, dict]]:
    """``(t0, sample)`` of the extra decision frames of one sequence, each with ``decision_frame`` True, in
    step order; no step of ``taken`` (the evenly spread frames) and no step without a full rule horizon.

    Candidates are the steps with a resolved light ahead whose line is within reach of the slices (at most
    ``cap_distance`` + 5 m ahead) or with the ego at rest; ``rng`` draws their perception noise.
    """
    counts = config.decision_frames
    steps = len(seq.ego_s)
    metric = MetricConfig()
    horizon = int(round(metric.rule_horizon_s / DT))
    reach = config.targets.cap_distance + 5.0
    candidates = []
    for t0 in range(HISTORY_STEPS, steps - horizon):
        if t0 in taken:
            continue
        light = ego_light_index(seq, t0, config)
        if light is None:
            continue
        if seq.ego_v[t0] < metric.stop_speed or seq.intersections[light].s_line - seq.ego_s[t0] <= reach:
            candidates.append(t0)
    if not candidates or not any(getattr(counts, name) > 0 for name in SLICES):
        return []
    cut = cut_frames_at(seq, candidates, rng, sequence_id, config)
    members = _slice_members([sample for _, sample in cut])
    chosen: set[int] = set()
    for name in SLICES:
        rows = np.flatnonzero(members[name])
        chosen.update(int(rows[i]) for i in spread(len(rows), getattr(counts, name)))
    out = []
    for row in sorted(chosen):
        t0, sample = cut[row]
        sample["decision_frame"] = np.bool_(True)
        out.append((t0, sample))
    return out
