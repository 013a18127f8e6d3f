"""What the policy receives in closed loop: the contract's model inputs, built from the ego's driven state.

For a drive at step t (``Drive``): ``ego_history`` is its driven velocity and backward-difference
acceleration over the last 1.6 s in its current frame (logged before the start, so the first observation
equals the open-loop sample of that step); ``route`` and ``goal`` run along the road from where it
projects, expressed in its actual pose (so a lateral offset or heading error shows); ``images`` are the 5
frames rendered from the poses it actually drove through; perception (``tl_state``, stop line) is computed
at its actual pose, for the oracle bound and for the records. The batch also carries ``closed_loop``: the
step, the drives' world poses and scenarios, for privileged reference policies (the expert replay).
"""

from __future__ import annotations

import numpy as np
import torch

from redlight.closed_loop.drive import Drive
from redlight.data.history import STATES_NEEDED, history_from_speeds
from redlight.data.schema import IMAGE_FRAMES
from redlight.data.synthetic.world import IMAGE_STRIDE, perceive_at, route_and_goal_at
from redlight.data.targets import perception_targets
from redlight.kinematics import DT

PERCEPTION_FIELDS = ("tl_state", "tl_amber", "tl_any_raw", "tl_ego_relevant_raw", "stop_line_present",
                     "stop_line_rho", "stop_line_sincos")


def ego_history(drive: Drive, t: int) -> np.ndarray:
    """(16, 4) [vx, vy, ax, ay] of the driven history in the ego frame at step t (m/s, m/s²), measured from
    the driven speeds and headings at steps t - 16 .. t (``redlight.data.history``, the world's definition):
    never the command the policy holds at t."""
    k = np.arange(t - STATES_NEEDED + 1, t + 1)
    return history_from_speeds(drive.v[k], drive.heading[k])


def route_and_goal(drive: Drive, t: int) -> tuple[np.ndarray, np.ndarray]:
    """The route polyline (20, 2) and goal (2,) in the ego frame at step t (m), from the road ahead of the
    ego's projection."""
    return route_and_goal_at(drive.seq, float(drive.s[t]), drive.xy[t], float(drive.heading[t]))


def perception(drive: Drive, t: int, rng: np.random.Generator | None) -> dict[str, np.ndarray]:
    """Perception's rule fields at the ego's actual pose at step t (``perception_targets``)."""
    lights, lines = perceive_at(drive.seq, float(drive.s[t]), drive.xy[t], float(drive.heading[t]), t * DT, rng,
                                drive.scenario.world)
    return perception_targets(lights, lines, drive.scenario.world.targets)


def build_batch(drives: list[Drive], t: int, with_images: bool, noise_seed: int | None = None) -> dict:
    """The policy's batch for ``drives`` at step t: tensors with leading dim len(drives), ids, and
    ``closed_loop`` = {"step", "pose" (B, 3) world x, y m and heading rad, "scenarios"}."""
    rows: dict[str, list] = {"ego_history": [], "route": [], "goal": []}
    for name in PERCEPTION_FIELDS:
        rows[name] = []
    images = []
    for drive in drives:
        rows["ego_history"].append(ego_history(drive, t))
        route, goal = route_and_goal(drive, t)
        rows["route"].append(route)
        rows["goal"].append(goal)
        rng = None if noise_seed is None else np.random.default_rng([noise_seed, drive.scenario.index, t])
        for name, value in perception(drive, t, rng).items():
            if name in rows:
                rows[name].append(value)
        if with_images:
            images.append(np.stack([drive.frame(t - IMAGE_STRIDE * k) for k in range(IMAGE_FRAMES - 1, -1, -1)]))
    dtypes = {"ego_history": np.float32, "route": np.float32, "goal": np.float32, "tl_state": np.int64,
              "tl_amber": np.bool_, "tl_any_raw": np.bool_, "tl_ego_relevant_raw": np.bool_,
              "stop_line_present": np.bool_, "stop_line_rho": np.float32, "stop_line_sincos": np.float32}
    batch: dict = {k: torch.from_numpy(np.stack(v).astype(dtypes[k])) for k, v in rows.items()}
    batch["v0"] = torch.linalg.vector_norm(batch["ego_history"][:, -1, :2], dim=-1)
    if with_images:
        batch["images"] = torch.from_numpy(np.stack(images))
    batch["sequence_id"] = [d.scenario.scenario_id for d in drives]
    batch["sample_id"] = [f"{d.scenario.scenario_id}-t{t:03d}" for d in drives]
    pose = np.array([[d.xy[t, 0], d.xy[t, 1], d.heading[t]] for d in drives])
    batch["closed_loop"] = {"step": t, "pose": pose, "scenarios": [d.scenario for d in drives]}
    return batch


def plan_to_world(future_delta: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Plan points (B, K+1, 2) in the world from per-step ego-frame displacements (B, K, 2) m and the poses
    (B, 3) they were planned from."""
    local = np.concatenate([np.zeros((len(future_delta), 1, 2)), np.cumsum(future_delta, axis=1)], axis=1)
    c, s = np.cos(pose[:, 2])[:, None], np.sin(pose[:, 2])[:, None]
    x = pose[:, None, 0] + local[..., 0] * c - local[..., 1] * s
    y = pose[:, None, 1] + local[..., 0] * s + local[..., 1] * c
    return np.stack([x, y], axis=-1)

