"""One scenario being driven: the ego's driven state per step, the other vehicles around it, the camera
frames it saw, and how it ended. ``runner.py`` steps many of these together.

Steps up to ``start_step`` hold the log (the ego starts in its logged state with its logged history); later
steps hold what the closed loop drove. Arc lengths ``s`` are where the ego projects onto the road centreline
(its lane) and ``offset`` its signed distance left of it (m).
"""

from __future__ import annotations

import math

import numpy as np

from redlight.closed_loop.scenario import Scenario
from redlight.data.schema import IMAGE_FRAMES
from redlight.data.synthetic.render import render_view
from redlight.data.synthetic.world import IMAGE_STRIDE, VEHICLE_LENGTH_M, LongitudinalController
from redlight.kinematics import DT

ENDED_OK = "completed"
CAMERA_SPAN_STEPS = (IMAGE_FRAMES - 1) * IMAGE_STRIDE
"""Steps between the oldest and the newest camera frame of one observation (16: 5 frames 0.4 s apart)."""


class Drive:
    """The closed-loop state of one scenario. Arrays are indexed by world step (0.1 s); NaN = not reached."""

    def __init__(self, scenario: Scenario, start_step: int, end_step: int, render: bool, keep_frames: bool = False):
        seq = scenario.seq
        steps = len(seq.ego_s)
        if not 16 <= start_step < end_step <= steps - 1:
            raise ValueError(f"closed loop: start_step {start_step} and end_step {end_step} must satisfy "
                             f"16 <= start < end <= {steps - 1} (sequence {scenario.scenario_id})")
        self.scenario, self.seq, self.start, self.end_step, self.render = scenario, seq, start_step, end_step, render
        self.xy = np.full((steps, 2), np.nan)
        self.heading, self.v, self.a, self.kappa, self.s, self.offset = (np.full(steps, np.nan) for _ in range(6))
        logged = np.arange(start_step + 1)
        xy, heading, kappa = seq.road.at(seq.ego_s[logged])
        self.xy[logged], self.heading[logged], self.kappa[logged] = xy, heading, kappa
        self.v[logged], self.a[logged] = seq.ego_v[logged], seq.ego_a[logged]
        self.s[logged], self.offset[logged] = seq.ego_s[logged], 0.0
        self.frames: dict[int, np.ndarray] = {}
        self.keep_frames = keep_frames  # keep every rendered frame (the report's strip); else evict_frames drops
        self.peak_frames = 0  # the most frames held at once (memory per scenario: this x 3 x H x W bytes)
        self.failure: str | None = None
        self.collisions = 0  # collision onsets; a collision does not end the drive
        self.colliding = False
        self.last_step = start_step  # the last step with a recorded state
        self._init_others(steps)

    # ----- other vehicles ---------------------------------------------------------------------------------
    def _init_others(self, steps: int) -> None:
        """Replay each other vehicle up to the start step exactly as the world made it; from then on it is
        driven against the closed-loop ego (``step_others``)."""
        seq, start = self.seq, self.start
        self.others_s = np.full((len(seq.agents), steps), np.nan)
        self.others_v = np.full((len(seq.agents), steps), np.nan)
        self.controllers: list[LongitudinalController | None] = []
        for j, spec in enumerate(seq.agents):
            if spec.kind == "idm":
                ctrl = LongitudinalController(seq.road, seq.intersections, spec.driver, spec.hard_brake)
                s, v = spec.s0, spec.v0
                for t in range(start):
                    a = ctrl.accel(t, s, v, [])
                    self.others_s[j, t], self.others_v[j, t] = s, v
                    v_next = v + a * DT
                    s += 0.5 * (v + v_next) * DT
                    v = v_next
                self.others_s[j, start], self.others_v[j, start] = s, v
                self.controllers.append(ctrl)
            else:  # a cut-in keeps its speed from when it appears
                self.controllers.append(None)
                t_c = spec.appear_step
                if t_c <= start:
                    speed = max(float(seq.ego_v[t_c]) - spec.dv, 2.0)
                    span = np.arange(t_c, start + 1)
                    self.others_s[j, span] = (seq.ego_s[t_c] + spec.gap + VEHICLE_LENGTH_M
                                              + speed * DT * (span - t_c))
                    self.others_v[j, span] = speed

    def step_others(self, t: int) -> None:
        """Advance the other vehicles from step t to t + 1. An IDM vehicle follows the ego where the ego is
        ahead of it in its lane, and no other vehicle: in the log it follows none (a lead that followed the
        cut-in car here diverged from its log in 5 of 2,000 sequences with the ego replaying the log)."""
        for j, spec in enumerate(self.seq.agents):
            s, v = self.others_s[j, t], self.others_v[j, t]
            if spec.kind == "cut_in":
                if t + 1 == spec.appear_step:
                    # At the world's gap ahead of wherever the ego is, at the speed it had in the log (so a
                    # replay of the log meets the cut-in it reacted to).
                    self.others_s[j, t + 1] = self.s[t + 1] + spec.gap + VEHICLE_LENGTH_M
                    self.others_v[j, t + 1] = max(float(self.seq.ego_v[t + 1]) - spec.dv, 2.0)
                elif not math.isnan(s):
                    self.others_s[j, t + 1], self.others_v[j, t + 1] = s + v * DT, v
                continue
            ahead = []
            if abs(self.offset[t]) < 2.0:  # the ego is in this lane
                ahead.append((self.s[t] - s - VEHICLE_LENGTH_M, self.v[t]))
            a = self.controllers[j].accel(t, s, v, ahead)
            v_next = v + a * DT
            self.others_s[j, t + 1], self.others_v[j, t + 1] = s + 0.5 * (v + v_next) * DT, v_next

    def others_at(self, t: int) -> list[float]:
        """Arc lengths (m) of the vehicles present at step t."""
        col = self.others_s[:, t]
        return [float(x) for x in col[~np.isnan(col)]]

    # ----- the ego ------------------------------------------------------------------------------------------
    def project(self, xy: np.ndarray, s_guess: float) -> tuple[float, float]:
        """(arc length, signed left offset) of world point ``xy`` on the road, searched near ``s_guess``."""
        road = self.seq.road
        lo = max(int((s_guess - 5.0) / road.ds), 0)
        hi = min(int((s_guess + 25.0) / road.ds) + 1, len(road.kappa))
        d = road.xy[lo:hi] - xy
        k = lo + int(np.argmin((d * d).sum(axis=1)))
        tangent = np.array([math.cos(road.heading[k]), math.sin(road.heading[k])])
        rel = xy - road.xy[k]
        return k * road.ds + float(rel @ tangent), float(tangent[0] * rel[1] - tangent[1] * rel[0])

    def record(self, t: int, xy: np.ndarray, heading: float, v: float, a_prev: float, kappa_prev: float) -> None:
        """Store the ego's state at step t (the command that led there is stored at step t - 1)."""
        self.a[t - 1], self.kappa[t - 1] = a_prev, kappa_prev
        self.xy[t], self.heading[t], self.v[t] = xy, heading, v
        self.s[t], self.offset[t] = self.project(xy, float(self.s[t - 1]))
        self.a[t], self.kappa[t] = a_prev, kappa_prev  # held until the next command overwrites them
        self.last_step = t

    def frame(self, t: int) -> np.ndarray:
        """The camera frame seen at step t from the pose driven then: (3, H, W) uint8, rendered once."""
        if t not in self.frames:
            self.frames[t] = render_view(self.seq, self.scenario.world, t * DT, float(self.s[t]), self.xy[t],
                                         float(self.heading[t]), self.others_at(t))
            self.peak_frames = max(self.peak_frames, len(self.frames))
        return self.frames[t]

    def evict_frames(self, before: int) -> None:
        """Drop the frames of steps before ``before``, which no later observation shows (unless this drive
        keeps its frames for the report). The runner calls it after each replan with
        ``before = next replan step - CAMERA_SPAN_STEPS``, so a drive holds at most ``CAMERA_SPAN_STEPS + 1``
        frames (17; 0.4 MB at 64x128, 23 MB at 480x960) instead of its whole drive."""
        if not self.keep_frames:
            for step in [k for k in self.frames if k < before]:
                del self.frames[step]

    def finish(self, t: int, failure: str | None) -> None:
        self.failure = failure
        self.end_step = t

    @property
    def active(self) -> bool:
        return self.failure is None and self.last_step < self.end_step
