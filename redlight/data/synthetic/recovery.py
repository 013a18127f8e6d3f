"""Recovery frames: a training frame whose ego starts from a perturbed pose (off the lane centre, with a
heading error and a speed error), seen through the camera from the poses it drove through, and labelled with
the expert's plan back to the lane centre (``expert.py``). A policy trained only on the log never sees a
correction, so small errors compound in closed loop (the covariate shift of ChauffeurNet and DAgger).

The perturbation at t0 is drawn from ``RecoveryConfig``; the 1.6 s history blends into it with a smoothstep
from the logged state at t0 - 16 (weight 0) to the perturbed one at t0 (weight 1), so the history, the camera
frames and the route all show one consistent past that ends at the perturbed pose. Every input is built the
way the closed loop builds its observation at a driven pose: route and goal from the road ahead of where the
pose projects, perception at the pose, the history by ``redlight.data.history``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from redlight.data.history import STATES_NEEDED, history_from_speeds
from redlight.data.schema import make_sample
from redlight.data.synthetic.expert import expert_plan
from redlight.data.synthetic.world import (
    LongitudinalController,
    RecoveryConfig,
    Sequence,
    WorldConfig,
    perceive_at,
    route_and_goal_at,
)
from redlight.data.targets import perception_targets
from redlight.kinematics import DT


@dataclass(frozen=True)
class Perturbation:
    """Offset (m, left of the centre), heading error (rad) and speed error (m/s) at t0."""

    offset: float
    heading_error: float
    speed_error: float


@dataclass
class Pose:
    """Where the camera was at one step: arc length ``s`` (m), world ``origin`` (2,) m, ``heading`` rad."""

    s: float
    origin: np.ndarray
    heading: float


def draw_perturbation(rng: np.random.Generator, v0: float, cfg: RecoveryConfig) -> Perturbation:
    """U[-lateral_m, lateral_m] m, U[-heading_deg, heading_deg] deg and U[-f, f] x v0 m/s (three draws)."""
    offset = rng.uniform(-cfg.lateral_m, cfg.lateral_m)
    heading = math.radians(rng.uniform(-cfg.heading_deg, cfg.heading_deg))
    speed = rng.uniform(-cfg.speed_fraction, cfg.speed_fraction) * v0
    return Perturbation(offset, heading, speed)


def blend_weights(count: int) -> np.ndarray:
    """Smoothstep weights (count,) from 0 (the oldest state) to 1 (t0), with zero slope at both ends."""
    x = np.linspace(0.0, 1.0, count)
    return x * x * (3.0 - 2.0 * x)


def perturbed_poses(seq: Sequence, t0: int, p: Perturbation) -> tuple[list[Pose], np.ndarray, np.ndarray]:
    """The blended past of steps t0 - 16 .. t0: poses (17,), speeds (17,) m/s and headings (17,) rad."""
    k = np.arange(t0 - STATES_NEEDED + 1, t0 + 1)
    w = blend_weights(len(k))
    centre, road_heading, _ = seq.road.at(seq.ego_s[k])
    normal = np.stack([-np.sin(road_heading), np.cos(road_heading)], axis=-1)
    origins = centre + normal * (p.offset * w)[:, None]
    headings = road_heading + p.heading_error * w
    speeds = np.maximum(seq.ego_v[k] + p.speed_error * w, 0.0)
    poses = [Pose(float(seq.ego_s[j]), origins[i], float(headings[i])) for i, j in enumerate(k)]
    return poses, speeds, headings


def recovery_sample(seq: Sequence, t0: int, p: Perturbation, controller: LongitudinalController,
                    rng: np.random.Generator, sample_id: str, sequence_id: str,
                    config: WorldConfig) -> tuple[dict, list[Pose]]:
    """The contract sample of step t0 seen from the perturbed pose (no images), and the 17 poses of its
    past (the renderer draws the camera frames at ``poses[-1 - 4 j]``).

    Args:
        controller: the logged expert's controller before t0 (``expert.controller_states(seq)[t0]``).
        rng: perception noise.
    """
    poses, speeds, headings = perturbed_poses(seq, t0, p)
    now = poses[-1]
    future_delta, future_mask = expert_plan(seq, t0, now.s, p.offset, p.heading_error, float(speeds[-1]),
                                            controller)
    route, goal = route_and_goal_at(seq, now.s, now.origin, now.heading)
    lights, lines = perceive_at(seq, now.s, now.origin, now.heading, t0 * DT, rng, config)
    sample = make_sample(sample_id, sequence_id, ego_history=history_from_speeds(speeds, headings),
                         future_delta=future_delta, future_mask=future_mask, route=route, goal=goal,
                         recovery_frame=True, **perception_targets(lights, lines, config.targets))
    return sample, poses
