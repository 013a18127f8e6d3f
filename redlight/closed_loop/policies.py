"""Policies for the closed loop. A policy is any callable ``policy(batch) -> plan``: ``batch`` is
``observation.build_batch``'s (the contract's model inputs as tensors, plus ``closed_loop``), and ``plan``
is the future as per-step ego-frame displacements (B, K, 2) m, 0.1 s apart (the contract's
``future_delta``), as a tensor or an array, or a dict holding it under ``future_delta`` (other entries,
such as ``tl_color_logit``, are recorded).

Reference policies calibrate the loop: the expert's own log replayed, constant speed along the route,
and always stopping.
"""

from __future__ import annotations

import numpy as np
import torch

from redlight.data.schema import FUTURE_STEPS
from redlight.data.synthetic.world import _to_ego
from redlight.kinematics import DT


class ExpertReplayPolicy:
    """The expert's logged future from the current step, expressed from the ego's actual pose (so the
    tracker also steers back onto the logged path). Past the log's end it continues at its last velocity.
    Privileged: it reads the scenario's log, not the observation."""

    needs_images = False  # the runner renders no frames for it (set True on an instance to keep a strip's)

    def __call__(self, batch: dict) -> np.ndarray:
        info = batch["closed_loop"]
        t, out = info["step"], []
        for scenario, pose in zip(info["scenarios"], info["pose"]):
            seq = scenario.seq
            last = len(seq.ego_s) - 1
            steps = np.arange(t + 1, t + FUTURE_STEPS + 1)
            s = seq.ego_s[np.minimum(steps, last)] + seq.ego_v[last] * DT * np.maximum(steps - last, 0)
            points = _to_ego(seq.road.at(s)[0], pose[:2], pose[2])
            out.append(np.diff(np.concatenate([np.zeros((1, 2)), points]), axis=0))
        return np.stack(out)


class ConstantVelocityPolicy:
    """Keeps the current speed along the route: it sees no light and no lead."""

    needs_images = False

    def __call__(self, batch: dict) -> np.ndarray:
        route = batch["route"].double().numpy()  # (B, 20, 2), the first point where the ego projects
        v0 = batch["v0"].double().numpy()
        out = []
        for b in range(len(route)):
            # The route, extended 500 m along its last direction, as a function of arc length.
            last_dir = route[b, -1] - route[b, -2]
            far = route[b, -1] + last_dir / max(float(np.linalg.norm(last_dir)), 1e-9) * 500.0
            pts = np.vstack([route[b], far])
            arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=-1))])
            travel = v0[b] * DT * np.arange(FUTURE_STEPS + 1)
            points = np.stack([np.interp(travel, arc, pts[:, 0]), np.interp(travel, arc, pts[:, 1])], axis=-1)
            points[0] = 0.0  # the plan starts at the ego, not at its projection
            out.append(np.diff(points, axis=0))
        return np.stack(out)


class AlwaysStopPolicy:
    """Plans to stand still from now on."""

    needs_images = False

    def __call__(self, batch: dict) -> np.ndarray:
        return np.zeros((len(batch["v0"]), FUTURE_STEPS, 2))


class ModulePolicy:
    """A trained ``RedLightModule`` (or its ``VLA``): its autoregressive rollout, in eval mode without
    gradients. Returns ``future_delta`` and, with AUX heads, ``tl_color_logit``."""

    def __init__(self, module: torch.nn.Module):
        self.vla = getattr(module, "vla", module)
        self.vla.eval()
        self.device = next(self.vla.parameters()).device
        self.needs_images = self.vla.vision is not None

    @torch.inference_mode()
    def __call__(self, batch: dict) -> dict:
        inputs = {k: v.to(self.device) for k, v in batch.items() if isinstance(v, torch.Tensor)}
        out = self.vla.rollout(inputs)
        return {k: v.float().cpu() for k, v in out.items() if k in ("future_delta", "tl_color_logit")}
