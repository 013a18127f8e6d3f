"""Closed-loop metrics: events of one driven scenario (the functional side) and their aggregate over
scenarios with sequence-bootstrap CIs (``ClosedLoopMetric``, a torchmetrics metric whose state is one row
of numerators and one of denominators per scenario, gathered with ``cat`` across ranks).

Every aggregate is a ratio of sums over scenarios, Σ numerator / Σ denominator; the bootstrap resamples
scenarios (each is one world sequence). Definitions (thresholds in ``ClosedLoopMetricConfig``; ``s`` is the
ego's front projected on its lane, lights are non-dark intersections):

- ``red_violation_rate``: crossings of a stop line while its light is red (amber is not a violation), per
  red approach: a light that is red when the ego reaches its line, or at which the ego waits (at rest at
  most ``approach_m`` before the line during red or amber). A light the scenario ends before the ego
  reaches is not an approach, nor one in ``DriveTrace.too_late_at_start``: red when the drive starts, in the
  log's state, with its line closer than the tracker's hardest braking can stop in, and run by the log's
  expert too. No drive can stop for it, and a drive never comes back to a line it crossed, so no metric scores
  anything at that light (nuPlan scores only at-fault collisions, for the same reason); the scenario row
  counts it as the ``red_too_late_at_start`` event.
- ``red_violations_per_100km``: the same per 100 km driven.
- ``amber_crossings``: crossings during amber per scenario (not an infraction; reported for context).
- ``red_creep_violations``: crossings on red after coming to rest before that line, per red wait (a light
  at which the ego waited at rest at red or amber): a stall at the line that then creeps over it.
- ``red_wait_launch_share``: of the red waits whose light turned green before the scenario ended, the share
  the ego left by launching on green (reaching ``launch_speed`` during green); the rest crept over on red or
  stalled. Read it beside ``red_violation_rate``: a policy that never moves scores no violation and no launch.
- ``stop_distance_error_m``: |where the ego came to rest before a red line - where the expert did at the
  same line|, over the lines where both came to rest after moving (a scenario that starts at rest shares the
  logged state and would score 0 whatever the policy did) (m).
- ``green_launch_delay_s``: when the ego waits first in line at a red and the light turns green, the time
  until it reaches ``launch_speed`` (s); ``green_launch_stalled``: the share of those launches that never
  happen before the scenario ends. ``expert_green_launch_delay_s``: the same for the log's expert, first in
  line among the logged vehicles (the same population rule as the ego's).
- ``false_stop_rate_at_green``: stops (at rest at least ``false_stop_min_s``) with the nearest light ahead
  within ``approach_m`` green for at least ``false_stop_grace_s`` and no vehicle within ``clear_ahead_m``,
  per green approach (a light that is green while the ego is at most ``approach_m`` before its line): the
  share of green approaches with at least one such stop, so it never exceeds 1.
- ``false_stops``: stops without a reason (no red, amber or freshly green light within ``approach_m``, no
  vehicle within ``clear_ahead_m``) per scenario, at lights or not.
- ``collision_rate``: scenarios with at least one collision with a vehicle (bumper overlap along the lane
  with centres closer than ``collision_lateral_m`` sideways). A collision does not end the drive (as on the
  CARLA leaderboard): it costs the score its penalty, once per collision (the start of each overlap).
- ``min_ttc_s``: per scenario with a vehicle ahead, the least time-to-collision gap / closing speed (capped
  at ``ttc_cap_s``), averaged.
- ``route_completion``: (ego's progress + 1 m) / (expert's progress over the whole scenario + 1 m), capped
  at 1; progress is the advance of ``s`` (the 1 m keeps a scenario the expert spends at a red light finite).
- ``progress_ratio``: Σ ego progress / Σ expert progress.
- ``lane_deviation_m``: mean |offset from the lane centre| (m); ``lane_deviation_max_m``: per-scenario max.
- ``jerk_rms``, ``max_decel``, ``max_lateral_accel``: of the driven trajectory (m/s³, m/s², m/s²), per scenario.
- ``failure_rate``: scenarios ended early by leaving the road or an invalid (non-finite) plan.
- ``off_road_per_km``: drives that left the road per km driven (the exposure-normalised rate, as the CARLA
  leaderboard states infractions per km). Read it beside ``failure_rate``: a share of scenarios rewards a
  policy that stalls, because a car that does not move never leaves the road; per km it does not.
- ``driving_score``: CARLA-style, route completion x red_light_penalty^violations x collision_penalty^collisions;
  leaving the road or an invalid plan ends the route (its completion stops there), as route deviation does in
  CARLA; a collision does not.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torchmetrics import Metric
from torchmetrics.utilities import dim_zero_cat

from redlight.closed_loop.config import ClosedLoopMetricConfig
from redlight.data.synthetic.world import PHASE_AMBER, PHASE_GREEN, PHASE_RED, VEHICLE_LENGTH_M
from redlight.kinematics import DT
from redlight.metrics.bootstrap import BootstrapConfig, ratio_intervals

METRICS: tuple[tuple[str, bool], ...] = (
    ("driving_score", True), ("route_completion", True), ("progress_ratio", True),
    ("red_violation_rate", False), ("red_violations_per_100km", False), ("red_creep_violations", False),
    ("red_wait_launch_share", True), ("amber_crossings", False),
    ("stop_distance_error_m", False), ("green_launch_delay_s", False), ("green_launch_stalled", False),
    ("expert_green_launch_delay_s", False), ("false_stop_rate_at_green", False), ("false_stops", False),
    ("collision_rate", False), ("min_ttc_s", True), ("lane_deviation_m", False), ("lane_deviation_max_m", False),
    ("jerk_rms", False), ("max_decel", False), ("max_lateral_accel", False), ("failure_rate", False),
    ("off_road_per_km", False),
)
"""(name, higher is better) of every aggregate, in report order."""
METRIC_NAMES = tuple(name for name, _ in METRICS)


@dataclass
class DriveTrace:
    """What the metrics read from one driven scenario, steps ``start..last`` inclusive (0.1 s apart).

    ``s`` (m) and ``offset`` (m) locate the ego on its lane, ``v`` (m/s), ``a`` (m/s², the command held over
    each step), ``kappa`` (1/m); ``others_s``/``others_v`` (A, T) NaN where absent. ``expert_s``/``expert_v``
    are the log over the full planned horizon ``start..end_step``, ``expert_others_s`` (A, T_expert) the
    logged other vehicles over it (NaN where absent; None: none). ``collisions``: collision onsets.
    """

    s: np.ndarray
    offset: np.ndarray
    v: np.ndarray
    a: np.ndarray
    kappa: np.ndarray
    others_s: np.ndarray
    others_v: np.ndarray
    expert_s: np.ndarray
    expert_v: np.ndarray
    start: int
    lights: list  # the sequence's Intersection objects
    failure: str | None
    collisions: int = 0
    expert_others_s: np.ndarray | None = None
    too_late_at_start: frozenset[int] = frozenset()
    """Indices into ``lights`` of the reds no drive can stop for from its first state (``runner.too_late_at_start``);
    no metric scores anything at them."""


def _phases(inter, steps: np.ndarray) -> np.ndarray:
    return np.array([-1 if (p := inter.phase(t * DT)) is None else p for t in steps])


def _green_for(inter, t: int) -> float:
    """How long (s) the light has been green at step t (0 when it is not green)."""
    if inter.dark:
        return 0.0
    into = (t * DT + inter.phase_s) % (inter.green_s + inter.amber_s + inter.red_s)
    return into if into < inter.green_s else 0.0


def _clear_ahead(others_s: np.ndarray, s_k: float, k: int, cfg: ClosedLoopMetricConfig) -> bool:
    """No vehicle's rear within ``clear_ahead_m`` ahead of a front at ``s_k`` at step k (others (A, T))."""
    rears = others_s[:, k] - VEHICLE_LENGTH_M - s_k
    rears = rears[~np.isnan(rears)]
    return not np.any((rears > -VEHICLE_LENGTH_M) & (rears < cfg.clear_ahead_m))


def _rest_before(s: np.ndarray, v: np.ndarray, phases: np.ndarray, line: float, cfg,
                 after_moving: bool = False) -> int | None:
    """First index at rest before ``line`` within ``approach_m`` during red or amber, or None; with
    ``after_moving``, only a rest that follows a step at or above ``stop_speed`` (a stop the driver made)."""
    to_line = line - s
    hit = ((v < cfg.stop_speed) & (to_line >= 0) & (to_line <= cfg.approach_m)
           & ((phases == PHASE_RED) | (phases == PHASE_AMBER)))
    if after_moving:
        hit &= np.concatenate([[False], np.maximum.accumulate(v >= cfg.stop_speed)[:-1]])
    hit = np.nonzero(hit)[0]
    return int(hit[0]) if len(hit) else None


def _launch_delays(s, v, steps, inter, others_s, cfg) -> tuple[list[float], int]:
    """Delays (s) from green to ``launch_speed`` of the first-in-line waits at this light (nothing of
    ``others_s`` (A, T) within ``clear_ahead_m``), and how many never launched."""
    phases = _phases(inter, steps)
    to_line = inter.s_line - s
    delays, stalled = [], 0
    for k in range(1, len(steps)):
        if phases[k] != PHASE_GREEN or phases[k - 1] == PHASE_GREEN:
            continue
        waiting = v[k] < cfg.stop_speed and 0.0 <= to_line[k] <= cfg.clear_ahead_m
        if not waiting or not _clear_ahead(others_s, s[k], k, cfg):
            continue
        moved = np.nonzero(v[k:] >= cfg.launch_speed)[0]
        if len(moved):
            delays.append(float(moved[0]) * DT)
        else:
            stalled += 1
    return delays, stalled


def _launched(v: np.ndarray, phases: np.ndarray, crossed: np.ndarray, rest: int, green: int, cfg) -> bool:
    """Whether the wait that came to rest at index ``rest`` ended in a launch on the green that began at index
    ``green``: it crossed the line during that green (the first crossing after the rest: one on red is a creep,
    whatever follows), or, never crossing before the drive ended, it reached ``launch_speed`` during it."""
    after = [int(k) + 1 for k in crossed if k >= rest]  # the step at which the front is past the line
    window = np.arange(green, len(phases))
    window = window[: int(np.argmax(phases[window] != PHASE_GREEN)) or len(window)] if len(window) else window
    if after:
        return after[0] in set(window.tolist())
    return bool(len(window) and np.any(v[window] >= cfg.launch_speed))


def drive_metrics(trace: DriveTrace, cfg: ClosedLoopMetricConfig = ClosedLoopMetricConfig()) -> dict:  # noqa: B008
    """``{name: (numerator, denominator)}`` of one scenario for every name in ``METRIC_NAMES``, plus the
    scenario's own events under ``events``."""
    s, v, a, n = trace.s, trace.v, trace.a, len(trace.s)
    steps = trace.start + np.arange(n)
    exp_steps = trace.start + np.arange(len(trace.expert_s))
    violations = amber = red_approaches = creeps = red_waits = waits_decided = waits_launched = 0
    stop_errors, launch, stalled, expert_launch = [], [], 0, []
    green_approached: set[int] = set()
    expert_others = (np.full((0, len(trace.expert_s)), np.nan) if trace.expert_others_s is None
                     else trace.expert_others_s)
    too_late = 0
    for index, inter in enumerate(trace.lights):
        if inter.dark:
            continue
        if index in trace.too_late_at_start:
            too_late += 1
            continue
        phases = _phases(inter, steps)
        to_line = inter.s_line - s
        near = (to_line >= 0) & (to_line <= cfg.approach_m)
        if np.any(near & (phases == PHASE_GREEN)):
            green_approached.add(index)
        crossed = np.nonzero((s[:-1] < inter.s_line) & (s[1:] >= inter.s_line))[0]
        ego_rest = _rest_before(s, v, phases, inter.s_line, cfg)
        ran = amber_here = crept = 0
        for k in crossed:
            ran += int(phases[k + 1] == PHASE_RED)
            amber_here += int(phases[k + 1] == PHASE_AMBER)
            crept += int(phases[k + 1] == PHASE_RED and ego_rest is not None and ego_rest <= k)
        # A red approach: the light was red when the ego reached the line, or the ego waited before it at red
        # or amber. Lights the scenario ends before the ego reaches are not counted.
        red_approaches += int(ran > 0 or ego_rest is not None)
        violations += ran
        amber += amber_here
        if ego_rest is not None:
            red_waits += 1
            creeps += crept
            green_after = np.nonzero(phases[ego_rest:] == PHASE_GREEN)[0]
            if len(green_after):  # the wait had its chance to end in a launch
                waits_decided += 1
                waits_launched += int(_launched(v, phases, crossed, ego_rest, ego_rest + int(green_after[0]), cfg))
        ego_stop = _rest_before(s, v, phases, inter.s_line, cfg, after_moving=True)
        exp_stop = _rest_before(trace.expert_s, trace.expert_v, _phases(inter, exp_steps), inter.s_line, cfg,
                                after_moving=True)
        if ego_stop is not None and exp_stop is not None:
            stop_errors.append(abs((inter.s_line - s[ego_stop]) - (inter.s_line - trace.expert_s[exp_stop])))
        delays, stuck = _launch_delays(s, v, steps, inter, trace.others_s, cfg)
        launch += delays
        stalled += stuck
        expert_launch += _launch_delays(trace.expert_s, trace.expert_v, exp_steps, inter, expert_others, cfg)[0]

    # Stops: maximal runs at rest of at least false_stop_min_s, classified by their first step.
    false_stops = 0
    stopped_at_green: set[int] = set()  # lights with a false stop at green (one per approach at most)
    rest = v < cfg.stop_speed
    k = 0
    min_len = int(round(cfg.false_stop_min_s / DT))
    while k < n:
        if not rest[k]:
            k += 1
            continue
        j = k
        while j < n and rest[j]:
            j += 1
        if j - k >= min_len and _clear_ahead(trace.others_s, s[k], k, cfg):
            reason, green_light = False, None
            for index, inter in enumerate(trace.lights):
                d = inter.s_line - s[k]
                if inter.dark or not -0.5 <= d <= cfg.approach_m:
                    continue
                green_light = index if _green_for(inter, int(steps[k])) >= cfg.false_stop_grace_s else None
                reason = green_light is None
                break
            if not reason:
                false_stops += 1
                if green_light is not None:
                    stopped_at_green.add(green_light)
        k = j

    driven_km = float(np.abs(np.diff(s)).sum()) / 1000.0 if n > 1 else 0.0
    progress = float(s[-1] - s[0])
    expert_progress = float(trace.expert_s[-1] - trace.expert_s[0])
    completion = min(1.0, max(0.0, (progress + 1.0) / (expert_progress + 1.0)))
    collided = int(trace.collisions > 0)
    score = completion * cfg.red_light_penalty ** violations * cfg.collision_penalty ** trace.collisions

    ttc = cfg.ttc_cap_s
    has_lead = False
    for j in range(trace.others_s.shape[0]):
        gap = trace.others_s[j] - VEHICLE_LENGTH_M - s
        closing = v - trace.others_v[j]
        ok = ~np.isnan(gap) & (gap > -VEHICLE_LENGTH_M) & (gap < 100.0)
        has_lead |= bool(ok.any())
        fast = ok & (closing > 1e-3)
        if fast.any():
            ttc = min(ttc, float(np.min(np.maximum(gap[fast], 0.0) / closing[fast])))
    jerk = np.diff(a[:-1]) / DT if n > 2 else np.zeros(1)
    lateral = v * v * trace.kappa
    failed = int(trace.failure in ("off_road", "invalid_plan"))
    out = {
        "driving_score": (score, 1.0),
        "route_completion": (completion, 1.0),
        "progress_ratio": (progress, expert_progress),
        "red_violation_rate": (violations, red_approaches),
        "red_violations_per_100km": (violations, driven_km / 100.0),
        "red_creep_violations": (creeps, red_waits),
        "red_wait_launch_share": (waits_launched, waits_decided),
        "amber_crossings": (amber, 1.0),
        "stop_distance_error_m": (float(np.sum(stop_errors)), len(stop_errors)),
        "green_launch_delay_s": (float(np.sum(launch)), len(launch)),
        "green_launch_stalled": (stalled, len(launch) + stalled),
        "expert_green_launch_delay_s": (float(np.sum(expert_launch)), len(expert_launch)),
        "false_stop_rate_at_green": (len(stopped_at_green & green_approached), len(green_approached)),
        "false_stops": (false_stops, 1.0),
        "collision_rate": (collided, 1.0),
        "min_ttc_s": (ttc if has_lead else 0.0, float(has_lead)),
        "lane_deviation_m": (float(np.abs(trace.offset).sum()), n),
        "lane_deviation_max_m": (float(np.abs(trace.offset).max()), 1.0),
        "jerk_rms": (float(math.sqrt(np.mean(jerk ** 2))) if len(jerk) else 0.0, 1.0),
        "max_decel": (float(max(0.0, -a[:-1].min())) if n > 1 else 0.0, 1.0),
        "max_lateral_accel": (float(np.abs(lateral[:-1]).max()) if n > 1 else 0.0, 1.0),
        "failure_rate": (failed, 1.0),
        "off_road_per_km": off_road_entry(trace.failure, driven_km),
    }
    out["events"] = {"red_light_violations": violations, "red_approaches": red_approaches,
                     "red_too_late_at_start": too_late,
                     "red_creep_violations": creeps, "red_waits": red_waits,
                     "green_approaches": len(green_approached), "amber_crossings": amber, "false_stops": false_stops,
                     "collision": bool(collided), "collisions": int(trace.collisions), "failure": trace.failure,
                     "progress_m": progress, "expert_progress_m": expert_progress, "driven_km": driven_km}
    return out


def off_road_entry(failure: str | None, driven_km: float) -> tuple[int, float]:
    """``off_road_per_km``'s (numerator, denominator) of one drive: whether it ended off the road, and the km it
    drove (``driven_km``, km)."""
    return int(failure == "off_road"), float(driven_km)


DERIVED_FROM_EVENTS = {"off_road_per_km": lambda row: off_road_entry(row["failure"], row["driven_km"])}
"""Metrics a stored scenario row written before they existed still determines: its ``failure`` and
``driven_km`` events fix ``off_road_per_km`` exactly."""


def row_metrics(row: dict) -> dict[str, tuple[float, float]]:
    """``{name: (numerator, denominator)}`` of one stored scenario row (``closed_loop.json``'s ``scenarios``),
    with the metrics of ``DERIVED_FROM_EVENTS`` filled in where a row written before them lacks them."""
    out = {k: tuple(v) for k, v in row["metrics"].items()}
    for name, derive in DERIVED_FROM_EVENTS.items():
        if name not in out:
            out[name] = derive(row)
    return out


class ClosedLoopMetric(Metric):
    """Aggregates per-scenario ``drive_metrics`` rows; ``compute`` gives ``{name: value}`` and
    ``intervals()`` the CIs. ``update`` only appends; ``compute`` is pure."""

    full_state_update = False
    is_differentiable = False

    def __init__(self, bootstrap: BootstrapConfig = BootstrapConfig(), **kwargs):  # noqa: B008
        super().__init__(**kwargs)
        self.bootstrap = bootstrap
        self.add_state("numerators", default=[], dist_reduce_fx="cat")
        self.add_state("denominators", default=[], dist_reduce_fx="cat")

    def update(self, rows: list[dict]) -> None:
        self.numerators.append(torch.tensor([[r[m][0] for m in METRIC_NAMES] for r in rows], dtype=torch.float64))
        self.denominators.append(torch.tensor([[r[m][1] for m in METRIC_NAMES] for r in rows], dtype=torch.float64))

    def _rows(self):
        if not len(self.numerators):
            empty = torch.zeros(0, len(METRIC_NAMES), dtype=torch.float64)
            return empty, empty
        return dim_zero_cat(self.numerators), dim_zero_cat(self.denominators)

    def compute(self) -> dict[str, dict[str, float]]:
        """``{name: {"value", "low", "high", "n"}}``: n is the summed denominator's support (scenarios with
        a nonzero denominator)."""
        num, den = self._rows()
        point, low, high = ratio_intervals(num, den, self.bootstrap)
        support = (den > 0).sum(dim=0)
        return {name: {"value": float(point[i]), "low": float(low[i]), "high": float(high[i]),
                       "n": int(support[i])} for i, name in enumerate(METRIC_NAMES)}


def summarize_drives(rows: list[dict], bootstrap: BootstrapConfig = BootstrapConfig()) -> dict:
    """The functional twin of ``ClosedLoopMetric``: aggregate ``drive_metrics`` rows in one call."""
    metric = ClosedLoopMetric(bootstrap)
    metric.update(rows)
    return metric.compute()
