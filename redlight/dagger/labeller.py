"""The expert riding along in the policy's car: at every closed-loop replan it records the policy's
observation and labels it with the world's expert plan from the state the policy drove into (DAgger's
expert query; LBC's second stage and Roach's iterations ask their privileged expert the same question).

The expert's light decisions (stop or go at each light) are those of the logged expert up to the drive's
start, then of the same controller advanced over the driven speeds and positions: an expert sitting in the
policy's car, deciding from where the car actually is. Its plan (``expert_plan``) returns from the driven
offset and heading error to the lane centre and follows the logged vehicles ahead, as the log's expert did.
At rest short of a red line, where the log's expert never is, it holds there by default rather than moving up
(``DaggerConfig.rest_at_red``).
"""

from __future__ import annotations

import math

from redlight.closed_loop.drive import Drive
from redlight.data.schema import make_sample
from redlight.data.synthetic.expert import expert_plan, logged_controller
from redlight.data.synthetic.world import LongitudinalController

INPUT_FIELDS = ("ego_history", "route", "goal", "images", "tl_state", "tl_amber", "tl_any_raw",
                "tl_ego_relevant_raw", "stop_line_present", "stop_line_rho", "stop_line_sincos")
"""What a recorded frame keeps of the observation batch: the model inputs and perception at the driven pose
(the rule heads' targets, and the oracle's inputs)."""


class ExpertLabeller:
    """A ``run_closed_loop`` recorder that collects contract samples: observation + expert plan.

    Args:
        tag: part of every sample id (``<scenario>-<tag>-t<step>``), e.g. ``dagger-r1``.
        hold_below: m/s; at rest below it and stopping for a light, the expert holds where the car stands
            (``expert_plan``'s ``hold_below``); None: it moves up to the line.
    """

    def __init__(self, tag: str, hold_below: float | None = None):
        self.tag, self.hold_below = tag, hold_below
        self.samples: list[dict] = []
        self._riding: dict[str, tuple[LongitudinalController, int]] = {}

    def _controller_at(self, drive: Drive, t: int) -> LongitudinalController:
        """The riding expert's controller before step t, advanced over the driven states since last asked."""
        sid = drive.scenario.scenario_id
        if sid not in self._riding:
            self._riding[sid] = (logged_controller(drive.seq, drive.start), drive.start)
        controller, upto = self._riding[sid]
        for k in range(upto, t):  # decisions only: they depend on the lights, the position and the speed
            controller.accel(k, float(drive.s[k]), float(drive.v[k]), [])
        self._riding[sid] = (controller, t)
        return controller

    def __call__(self, drives: list[Drive], batch: dict, t: int) -> None:
        for row, drive in enumerate(drives):
            road = drive.seq.road
            s, offset, v = float(drive.s[t]), float(drive.offset[t]), float(drive.v[t])
            _, lane_heading, _ = road.at(s)
            error = math.atan2(math.sin(drive.heading[t] - lane_heading), math.cos(drive.heading[t] - lane_heading))
            delta, mask = expert_plan(drive.seq, t, s, offset, error, v, self._controller_at(drive, t),
                                      hold_below=self.hold_below)
            fields = {k: batch[k][row].cpu().numpy() for k in INPUT_FIELDS if k in batch}
            sid = drive.scenario.scenario_id
            self.samples.append(make_sample(f"{sid}-{self.tag}-t{t:03d}", sid, future_delta=delta,
                                            future_mask=mask, **fields))

    @property
    def frames(self) -> int:
        return len(self.samples)

