"""Procedural 20 s driving sequences at 10 Hz and the contract samples cut from them (without images: the
renderer draws those, and ``generate.py`` calls both; this module never imports the renderer).

Each sequence is a pure function of (seed, sequence index): its own ``numpy`` generator is seeded with both,
so the bytes do not depend on worker count or order. A sequence holds a road (straights and arcs, a speed
limit, straight approaches to intersections), signalised intersections with transverse stop lines (some skewed
past 30 deg, some decoy lines offset past 6 m laterally), green/amber/red cycles with random phase, far-side
signal heads 16-55 m past the line, cross-street lights, unresolved (dark) lights, and lead vehicles that
brake hard or cut in. The expert is an IDM-like longitudinal controller with per-driver parameters; it
perceives a light leaving green only after its reaction time (world v4: 0.75-1.5 s), stops at the line for
red, stops for amber when it can do so comfortably (else proceeds if it reaches the line before red, and stops
harder otherwise), launches on green after a reaction delay, follows leads and slows for curvature. Amber is
``tl_state`` red (the same mapping as the real-log adapter's CAUTION). Perception outputs carry small noise;
the trajectories carry none.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from redlight.data.history import STATES_NEEDED, history_from_speeds
from redlight.data.schema import (
    FUTURE_STEPS,
    HISTORY_STEPS,
    ROUTE_POINTS,
    ROUTE_SPACING_M,
    TL_GREEN,
    TL_NONE,
    TL_RED,
    make_sample,
)
from redlight.data.targets import LightObservation, PerceptionWindow, RoadLine, TargetConfig, perception_targets
from redlight.kinematics import DT

IMAGE_STRIDE = 4
"""Camera frames are 4 steps (0.4 s) apart, so the 5 frames span the 1.6 s history."""
PHASE_GREEN, PHASE_AMBER, PHASE_RED = 0, 1, 2
"""A signal's phases. ``tl_state`` maps amber to red (the adapter's CAUTION -> red)."""
PHASE_TO_TL = {PHASE_GREEN: TL_GREEN, PHASE_AMBER: TL_RED, PHASE_RED: TL_RED}
VEHICLE_LENGTH_M = 4.5
"""Every vehicle's length; arc lengths locate vehicle fronts, so a bumper gap is ``s_lead - s - 4.5``."""
VEHICLE_WIDTH_M = 1.8
MAX_STOP_DECEL = 3.2
"""The hardest deceleration (m/s²) a driver plans a stop at a light with; beyond it, stopping is too late."""
VISIBILITY_RANGE_M = 60.0
"""The lamp-visibility figure counts frames whose resolved ego-relevant light is at most this far (m)."""


@dataclass
class DecisionFrameConfig:
    """How many extra frames each val/test sequence gets per decision slice (``decision_frames.py``; 0 turns
    a slice off).

    The counts differ because the slices differ in how rare they are, not to favour any policy: world v4's
    1,500 test sequences hold red-decision steps in about 40 sequences (about 14 steps each), green launches
    in about 165 and red waits in about 175; these defaults give each slice at least 300 frames on val and
    on test (the evenly spread frames included) at about one extra frame in three sequences.

    Attributes:
        red_decision: frames in ``rule/decision/red_overshoot``'s slice (and ``probe/decision/*``).
        green_launch: frames in ``rule/decision/green_false_stop``'s slice.
        red_wait: frames in ``rule/red_wait_creep``'s slice.
        in_train: a diagnostic: give training sequences the same extra frames (it oversamples decision points,
            which is what BR's weights do by another route, so it would confound the 2x2: off in every shipped
            config; the oracle study of ``docs/results.md`` turns it on).
    """

    red_decision: int = 12
    green_launch: int = 2
    red_wait: int = 1
    in_train: bool = False



@dataclass
class RecoveryConfig:
    """Recovery frames (``recovery.py``): training frames whose ego starts from a perturbed pose, labelled
    with the expert's plan back from there (ChauffeurNet's perturbations; TransFuser++ shifts its camera by
    U[-1, 1] m and U[-5, 5] deg and uses the shifted frame with p = 0.5). Train split only; val and test
    stay unperturbed.

    Attributes:
        share: probability that a training frame is perturbed (0 = none).
        lateral_m: the offset from the lane centre is drawn from U[-lateral_m, lateral_m] (m).
        heading_deg: the heading error from U[-heading_deg, heading_deg] (deg).
        speed_fraction: the speed error from U[-f, f] x v0 (a stopped car stays stopped).
    """

    share: float = 0.0
    lateral_m: float = 1.0
    heading_deg: float = 5.0
    speed_fraction: float = 0.1


@dataclass
class WorldConfig:
    """Knobs of the synthetic world. Defaults were tuned so that 2,000 sequences hit the target statistics.

    Attributes:
        duration_s: sequence length (s).
        frames_per_sequence: contract frames cut from each sequence.
        image_height: rendered frame height (px).
        image_width: rendered frame width (px).
        render_images: False gives a camera-less dataset.
        speed_limit_range: speed limit drawn per sequence (m/s).
        first_intersection_range: distance from the start to the first intersection (m). World v3 (amber,
            reaction delay, straight approaches) keeps the ego near lines longer; (20, 700) instead of v2's
            (20, 580) brings the stop-line and resolved-light shares back inside their targets.
        intersection_spacing_range: distance between intersections (m).
        skewed_fraction: intersections whose stop line is skewed 32-50 deg (outside the 30 deg rule).
        offset_decoy_fraction: intersections with an extra transverse line 6.5-12 m to the side.
        dark_light_fraction: ego lights that are unresolved (dark); the expert proceeds through them.
        cross_light_fraction: intersections with a visible cross-street light (not ego-relevant).
        light_range_m: lights are perceived up to this far ahead of their stop line (m).
        line_range_m: road lines are perceived up to this far (m).
        green_range_s: green phase length (s).
        amber_range_s: amber phase length (s), between green and red; (0, 0) removes it. Amber renders amber
            and is ``tl_state`` red.
        red_range_s: red phase length (s).
        signal_offset_range_m: how far past the stop line the primary signal head stands (m), drawn per
            intersection. Real primary heads stand on the far side, 12-55 m past the line (US MUTCD: 40-180
            ft). The lower end here is 16 m: with the 60 deg camera (level, 1.5 m up; a 64x128 frame sees
            16 deg above the horizon) a head 5 m up is in view from 12.1 m away, and perception still reports
            the light 3 m past the line, so 16 m keeps the lamp in view wherever the light is reported.
        approach_straight_m: the road is straight from this far before each stop line to 10 m past its
            signal head, so the head stays inside the 60 deg field of view on the approach (m).
        reaction_range_s: the expert's reaction delay when its light turns green (s), drawn per driver.
        stop_reaction_range_s: the perception-reaction time at amber (and red) onset (s), drawn per driver:
            for this long after its light leaves green the driver carries on as if it were green, then
            decides to stop or to proceed from where it is then. The ITE yellow-interval formula assumes
            1.0 s; 0.75-1.5 s spans its alert and its typical drivers. It makes decision frames: the light
            demands a stop, the expert has not braked yet, and only the camera can tell (world v4).
        start_at_red_fraction: sequences that start stopped at a red light.
        lead_fraction: sequences with a lead vehicle.
        lead_hard_brake_prob: chance that the lead brakes hard once.
        cut_in_prob: chance of a cut-in.
        sporty_driver_fraction: drivers with a maximum acceleration of 2.6-3.4 m/s² (others 1.0-2.0), so the
            hard-acceleration trigger (> 2.5 m/s²) has examples.
        color_flip_prob: perception noise: chance the perceived colour is flipped.
        distance_noise_m: perception noise: std of the stop line's along-road position (m).
        counterfactual_frames: store, for val/test frames with a resolved ego-relevant light, the frames
            re-rendered with that light's colour swapped (``images_swapped``, the counterfactual probe).
        targets: the target rules (corridor, angle, cap) that turn perception into targets.
        decision_frames: extra val/test frames at decision points (world v4), marked ``decision_frame``;
            only the decision slices of the rule metrics count them.
        recovery: perturbed training frames labelled with the expert's way back, marked ``recovery_frame``.
    """

    duration_s: float = 20.0
    frames_per_sequence: int = 7
    image_height: int = 64
    image_width: int = 128
    render_images: bool = True
    speed_limit_range: tuple[float, float] = (8.0, 16.0)
    first_intersection_range: tuple[float, float] = (20.0, 700.0)
    intersection_spacing_range: tuple[float, float] = (300.0, 600.0)
    skewed_fraction: float = 0.3
    offset_decoy_fraction: float = 0.3
    dark_light_fraction: float = 0.1
    cross_light_fraction: float = 0.5
    light_range_m: float = 110.0
    line_range_m: float = 60.0
    green_range_s: tuple[float, float] = (4.0, 9.0)
    amber_range_s: tuple[float, float] = (3.0, 4.0)
    red_range_s: tuple[float, float] = (10.0, 20.0)
    signal_offset_range_m: tuple[float, float] = (16.0, 55.0)
    approach_straight_m: float = 70.0
    reaction_range_s: tuple[float, float] = (0.5, 1.5)
    stop_reaction_range_s: tuple[float, float] = (0.75, 1.5)
    start_at_red_fraction: float = 0.08
    lead_fraction: float = 0.4
    lead_hard_brake_prob: float = 0.1
    cut_in_prob: float = 0.05
    sporty_driver_fraction: float = 0.1
    color_flip_prob: float = 0.01
    distance_noise_m: float = 0.2
    counterfactual_frames: bool = True
    targets: TargetConfig = field(default_factory=TargetConfig)
    decision_frames: DecisionFrameConfig = field(default_factory=DecisionFrameConfig)
    recovery: RecoveryConfig = field(default_factory=RecoveryConfig)

    def to_dict(self) -> dict:
        return asdict(self)

    def window(self) -> PerceptionWindow:
        """The perception window this world sees through: ``targets.PerceptionWindow``, with its reaches ahead
        from ``light_range_m`` and ``line_range_m`` (whose defaults are the window's)."""
        return PerceptionWindow(light_ahead_m=self.light_range_m, line_ahead_m=self.line_range_m)


@dataclass
class Road:
    """A centreline sampled every ``ds`` metres: positions (N, 2), headings (N,), curvature (N,)."""

    xy: np.ndarray
    heading: np.ndarray
    kappa: np.ndarray
    speed_limit: float
    ds: float = 0.5

    def at(self, s: np.ndarray | float):
        """Position (…, 2), heading and curvature at arc length s (m), linearly interpolated."""
        grid = np.arange(len(self.kappa)) * self.ds
        s = np.clip(s, 0.0, grid[-1])
        x = np.interp(s, grid, self.xy[:, 0])
        y = np.interp(s, grid, self.xy[:, 1])
        return np.stack([x, y], axis=-1), np.interp(s, grid, self.heading), np.interp(s, grid, self.kappa)

    def curve_speed(self, s: float, a_lat: float, b_comf: float, lookahead: float = 80.0) -> float:
        """The highest speed (m/s) at s from which every curve within ``lookahead`` metres can be reached at
        lateral acceleration ``a_lat`` while braking at most ``b_comf``: min_d sqrt(a_lat/|κ(d)| + 2 b d)."""
        i0 = int(max(s, 0.0) / self.ds)
        window = np.abs(self.kappa[i0 : i0 + int(lookahead / self.ds)])
        if not len(window) or window.max() < 1e-6:
            return float("inf")
        d = np.arange(len(window)) * self.ds
        v2 = np.where(window > 1e-6, a_lat / np.maximum(window, 1e-6), np.inf) + 2.0 * b_comf * d
        return float(math.sqrt(v2.min()))


@dataclass
class Intersection:
    """One signalised intersection. Arc lengths in metres, durations in seconds.

    The cycle is green, amber, red, starting ``phase_s`` seconds into it at t = 0. The primary signal head
    stands ``signal_offset`` metres past the stop line, over the ego lane.
    """

    s_line: float
    skew: float
    dark: bool
    green_s: float
    red_s: float
    phase_s: float
    cross_light: bool
    offset_decoy: float | None
    amber_s: float = 0.0
    signal_offset: float = 2.0

    def phase(self, t: float) -> int | None:
        """PHASE_GREEN, PHASE_AMBER or PHASE_RED at time t (s); None for a dark light."""
        if self.dark:
            return None
        into = (t + self.phase_s) % (self.green_s + self.amber_s + self.red_s)
        if into < self.green_s:
            return PHASE_GREEN
        return PHASE_AMBER if into < self.green_s + self.amber_s else PHASE_RED

    def amber_left(self, t: float) -> float:
        """Seconds until red at time t during amber (0 outside amber)."""
        if self.phase(t) != PHASE_AMBER:
            return 0.0
        into = (t + self.phase_s) % (self.green_s + self.amber_s + self.red_s)
        return self.green_s + self.amber_s - into

    def state(self, t: float) -> int:
        """The contract's light state at time t: TL_NONE (dark), TL_GREEN or TL_RED (red and amber)."""
        phase = self.phase(t)
        return TL_NONE if phase is None else PHASE_TO_TL[phase]

    def cross_state(self, t: float) -> int:
        return TL_GREEN if self.phase(t) in (PHASE_RED, None) else TL_RED


@dataclass
class Driver:
    a_max: float
    b_comf: float
    headway: float
    min_gap: float
    speed_factor: float
    a_lat: float
    reaction_s: float = 0.0
    stop_reaction_s: float = 0.0


@dataclass
class AgentSpec:
    """How one other vehicle of a sequence behaves, so the closed loop can drive it again around a different
    ego. ``kind`` "idm": a ``LongitudinalController`` driver starting at ``s0`` (m) with ``v0`` (m/s) at step
    0. ``kind`` "cut_in": appears at step ``appear_step`` ``gap`` metres (bumper gap) ahead of the ego,
    ``dv`` m/s slower than the ego (at least 2 m/s), and keeps that speed (in closed loop: the gap ahead of
    the driven ego, at the logged speed)."""

    kind: str
    driver: Driver | None = None
    s0: float = 0.0
    v0: float = 0.0
    hard_brake: tuple[int, int, float] | None = None
    appear_step: int = 0
    gap: float = 0.0
    dv: float = 0.0


@dataclass
class Sequence:
    """A simulated sequence: the road, its intersections, and arc length/speed/accel of ego and others
    (``agents[i]`` says how ``others_s[i]`` was made; ``ego_driver`` is the expert's driver)."""

    road: Road
    intersections: list[Intersection]
    ego_s: np.ndarray
    ego_v: np.ndarray
    ego_a: np.ndarray
    others_s: list[np.ndarray]
    others_valid: list[np.ndarray]
    agents: list[AgentSpec] = field(default_factory=list)
    ego_driver: Driver | None = None


def _road_curvature(rng: np.random.Generator, length: float, ds: float = 0.5) -> np.ndarray:
    """Piecewise-constant curvature (1/m) every ``ds`` metres: straights and arcs of radius 20-150 m."""
    n = int(length / ds) + 1
    kappa = np.zeros(n)
    s = 0.0
    while s < length:
        seg = rng.uniform(40.0, 140.0)
        if rng.random() < 0.45:
            radius = rng.uniform(20.0, 150.0)
            kappa[int(s / ds) : int(min(s + seg, length) / ds)] = rng.choice([-1.0, 1.0]) / radius
        s += seg
    return kappa


def _integrate_road(kappa: np.ndarray, speed_limit: float, ds: float = 0.5) -> Road:
    heading = np.concatenate([[0.0], np.cumsum(kappa[:-1] * ds)])
    xy = np.zeros((len(kappa), 2))
    xy[1:, 0] = np.cumsum(np.cos(heading[:-1]) * ds)
    xy[1:, 1] = np.cumsum(np.sin(heading[:-1]) * ds)
    return Road(xy=xy, heading=heading, kappa=kappa, speed_limit=speed_limit, ds=ds)


def _idm(v: float, v_des: float, gap: float, dv: float, d: Driver) -> float:
    s_star = d.min_gap + max(0.0, v * d.headway + v * dv / (2.0 * math.sqrt(d.a_max * d.b_comf)))
    return d.a_max * (1.0 - (v / max(v_des, 0.1)) ** 4 - (s_star / max(gap, 0.1)) ** 2)


class LongitudinalController:
    """The world's driver for one vehicle: IDM towards the desired speed, stop/go decisions at each light
    (kept from step to step: that is its state), a reaction delay at green, and an optional forced hard brake.

    The world's expert and lead vehicles are integrated with it (``_simulate_agent``), and the closed loop
    (``redlight.closed_loop``) drives its lead vehicles with it, one step at a time.
    """

    def __init__(self, road: Road, lights: list[Intersection], driver: Driver,
                 hard_brake: tuple[int, int, float] | None = None):
        self.road, self.lights, self.driver, self.hard_brake = road, lights, driver, hard_brake
        self.going: set[int] = set()  # red lights the vehicle was too close to stop for: it crosses
        self.stopping: set[int] = set()  # red lights the vehicle decided to stop at: it keeps stopping
        # Whether a light's stop applied in the last ``accel`` call (a vehicle ahead may have been nearer).
        self.stopping_for_light = False

    def accel(self, t: int, s: float, v: float, leaders: list[tuple[float, float]]) -> float:
        """Acceleration (m/s²) at step t for a vehicle at arc length s (m, its front) and speed v (m/s).

        Args:
            leaders: (bumper gap in m, speed in m/s) of each vehicle ahead that is present at step t; a speed
                of None (unknown) keeps the speed of the previous candidate obstacle.
        """
        driver, time = self.driver, t * DT
        v_des = min(self.road.speed_limit * driver.speed_factor,
                    self.road.curve_speed(s, driver.a_lat, driver.b_comf))
        gap, lead_v = 1e9, v_des
        self.stopping_for_light = False
        for idx, inter in enumerate(self.lights):
            to_line = inter.s_line - s
            if to_line < -0.5 or to_line > 150.0:
                continue
            phase = inter.phase(time)
            if phase is not None and phase != PHASE_GREEN:
                undecided = idx not in self.going and idx not in self.stopping
                if undecided and v >= 0.5 and inter.phase(time - driver.stop_reaction_s) == PHASE_GREEN:
                    break  # moving, and the light left green less than the reaction time ago: not perceived yet
                if undecided:
                    required = v * v / (2.0 * max(to_line - 1.0, 0.1))
                    # Red: stop unless it is physically too late. Amber: stop when it is comfortable; else go
                    # if the line is reached before red at the current speed, and otherwise (the dilemma
                    # zone, which a reaction time widens) stop harder unless that too is physically too late.
                    too_late = (to_line < 0.5 and v > 1.0) or (required > MAX_STOP_DECEL and v > 3.0)
                    if phase == PHASE_AMBER and not too_late and v > 3.0 and required > driver.b_comf:
                        too_late = to_line / v <= inter.amber_left(time)
                    (self.going if too_late else self.stopping).add(idx)
                if idx in self.stopping and to_line < gap:
                    gap, lead_v = to_line, 0.0
                    self.stopping_for_light = True
            elif idx in self.stopping and inter.phase(time - driver.reaction_s) != PHASE_GREEN:
                # Green, but the driver has not reacted yet: it keeps holding (or stopping) at the line.
                if to_line < gap:
                    gap, lead_v = to_line, 0.0
                    self.stopping_for_light = True
            else:
                self.going.discard(idx)
                self.stopping.discard(idx)
            break
        for lead_gap, speed in leaders:
            if 0.0 < lead_gap < gap:
                gap, lead_v = lead_gap, lead_v if speed is None else speed
        a = _idm(v, v_des, gap, v - lead_v, driver)
        if self.hard_brake is not None and self.hard_brake[0] <= t < self.hard_brake[1]:
            a = self.hard_brake[2]
        a = float(np.clip(a, -8.0, driver.a_max))
        if v + a * DT < 0.0:
            a = -v / DT
        return a


def _simulate_agent(
    road: Road,
    lights: list[Intersection],
    s_init: float,
    v_init: float,
    driver: Driver,
    steps: int,
    leaders: list[tuple[np.ndarray, np.ndarray]],
    hard_brake: tuple[int, int, float] | None = None,
):
    """Integrate one vehicle along the road. Returns arc length, speed and accel per step, shape (steps,).

    A leader's speed is its logged forward difference (the world knows the whole log; on the last step there
    is none, and the controller keeps the previous candidate's)."""
    controller = LongitudinalController(road, lights, driver, hard_brake)
    return integrate_controller(controller, s_init, v_init, 0, steps, leaders, log_steps=steps)


def integrate_controller(controller: LongitudinalController, s: float, v: float, t_start: int, steps: int,
                         leaders: list[tuple[np.ndarray, np.ndarray]], log_steps: int):
    """Drive ``controller`` from arc length ``s`` (m) and speed ``v`` (m/s) at step ``t_start`` for ``steps``
    steps among ``leaders`` (logged arc length and validity arrays of ``log_steps`` steps; a step past the log
    has none). Returns (s, v, a) per step, shape (steps,); the controller keeps its decisions."""
    s_arr, v_arr, a_arr = np.zeros(steps), np.zeros(steps), np.zeros(steps)
    for k in range(steps):
        t = t_start + k
        ahead = []
        for lead_s, lead_valid in leaders:
            if t < log_steps and lead_valid[t]:
                nxt = min(t + 1, log_steps - 1)
                ahead.append((lead_s[t] - s - VEHICLE_LENGTH_M,
                              (lead_s[nxt] - lead_s[t]) / DT if nxt > t else None))
        a = controller.accel(t, s, v, ahead)
        s_arr[k], v_arr[k], a_arr[k] = s, v, a
        v_next = v + a * DT
        s += 0.5 * (v + v_next) * DT
        v = v_next
    return s_arr, v_arr, a_arr


WORLD_VERSION = 5
"""Bumped whenever the world's logic changes, so cached datasets keyed by config hash are regenerated.
Version 5 adds ``tl_amber`` to every sample (version 4's samples otherwise, byte for byte)."""


def _driver(rng: np.random.Generator, sporty_fraction: float, reaction_range: tuple[float, float],
            reaction_rng: np.random.Generator, stop_reaction_range: tuple[float, float]) -> Driver:
    """A driver's parameters. The stop reaction (world v4) comes from its own generator, so every other
    draw of the sequence is the one world v3 made."""
    sporty = rng.random() < sporty_fraction
    return Driver(
        stop_reaction_s=reaction_rng.uniform(*stop_reaction_range),
        a_max=rng.uniform(2.6, 3.4) if sporty else rng.uniform(1.0, 2.0),
        b_comf=rng.uniform(1.5, 2.5),
        headway=rng.uniform(1.0, 1.8),
        min_gap=rng.uniform(1.5, 3.0),
        speed_factor=rng.uniform(0.9, 1.1),
        a_lat=rng.uniform(1.5, 2.5),
        reaction_s=rng.uniform(*reaction_range),
    )


def simulate_sequence(seed: int, index: int, config: WorldConfig) -> Sequence:
    """Simulate sequence ``index`` of the world seeded by ``seed``; deterministic in (seed, index)."""
    rng = np.random.default_rng([seed, index])
    reaction_rng = np.random.default_rng([seed, index, 2])
    steps = int(round(config.duration_s / DT))
    speed_limit = rng.uniform(*config.speed_limit_range)
    ds = 0.5
    kappa = _road_curvature(rng, length=speed_limit * 1.2 * config.duration_s + 250.0, ds=ds)
    start_at_red = rng.random() < config.start_at_red_fraction
    s_ego0 = 10.0
    first = rng.uniform(12.0, 40.0) if start_at_red else rng.uniform(*config.first_intersection_range)
    intersections, s_line = [], s_ego0 + first
    road_len = (len(kappa) - 1) * ds
    while s_line < road_len - 30.0:
        green, red = rng.uniform(*config.green_range_s), rng.uniform(*config.red_range_s)
        amber = rng.uniform(*config.amber_range_s)
        intersections.append(
            Intersection(
                s_line=s_line,
                skew=(rng.choice([-1, 1]) * rng.uniform(32.0, 50.0) if rng.random() < config.skewed_fraction
                      else rng.uniform(-12.0, 12.0)),
                dark=rng.random() < config.dark_light_fraction,
                green_s=green,
                red_s=red,
                phase_s=rng.uniform(0.0, green + red),
                cross_light=rng.random() < config.cross_light_fraction,
                offset_decoy=(rng.uniform(6.5, 12.0) * rng.choice([-1, 1])
                              if rng.random() < config.offset_decoy_fraction else None),
                amber_s=amber,
                signal_offset=rng.uniform(*config.signal_offset_range_m),
            )
        )
        s_line += rng.uniform(*config.intersection_spacing_range)
    for inter in intersections:
        lo = max(int((inter.s_line - config.approach_straight_m) / ds), 0)
        kappa[lo : int((inter.s_line + inter.signal_offset + 10.0) / ds) + 1] = 0.0
    road = _integrate_road(kappa, speed_limit, ds)
    if start_at_red:
        # Stopped at the first line with the light red for a few more seconds.
        inter = intersections[0]
        inter.dark = False
        inter.phase_s = inter.green_s + inter.amber_s + rng.uniform(0.0, inter.red_s * 0.8)
        s_ego0 = inter.s_line - rng.uniform(1.0, 1.6)
    ego_driver = _driver(rng, config.sporty_driver_fraction, config.reaction_range_s, reaction_rng,
                         config.stop_reaction_range_s)
    v_init = 0.0 if start_at_red else speed_limit * rng.uniform(0.5, 1.0)

    leaders: list[tuple[np.ndarray, np.ndarray]] = []
    agents: list[AgentSpec] = []
    if rng.random() < config.lead_fraction and not start_at_red:
        brake = None
        if rng.random() < config.lead_hard_brake_prob:
            t_b = int(rng.integers(20, steps - 40))
            brake = (t_b, t_b + int(rng.integers(8, 20)), -rng.uniform(5.0, 7.0))
        lead_driver = _driver(rng, config.sporty_driver_fraction, config.reaction_range_s, reaction_rng,
                              config.stop_reaction_range_s)
        lead_s0 = s_ego0 + rng.uniform(18.0, 45.0)
        lead_s, _, _ = _simulate_agent(road, intersections, lead_s0, v_init, lead_driver, steps, [], brake)
        leaders.append((lead_s, np.ones(steps, dtype=bool)))
        agents.append(AgentSpec("idm", driver=lead_driver, s0=lead_s0, v0=v_init, hard_brake=brake))
    cut_in = None
    if rng.random() < config.cut_in_prob and not start_at_red:
        cut_in = (int(rng.integers(25, steps - 50)), rng.uniform(6.0, 12.0), rng.uniform(1.5, 4.0))

    if cut_in is None:
        ego_s, ego_v, ego_a = _simulate_agent(road, intersections, s_ego0, v_init, ego_driver, steps, leaders)
    else:
        # The cut-in car appears at a fixed gap ahead of wherever the ego is at that time, slower by dv.
        pre_s, pre_v, _ = _simulate_agent(road, intersections, s_ego0, v_init, ego_driver, steps, leaders)
        t_c, gap, dv = cut_in
        cut_s = np.zeros(steps)
        cut_valid = np.zeros(steps, dtype=bool)
        v_c = max(pre_v[t_c] - dv, 2.0)
        cut_s[t_c:] = pre_s[t_c] + gap + 4.5 + v_c * DT * np.arange(steps - t_c)
        cut_valid[t_c:] = True
        leaders.append((cut_s, cut_valid))
        agents.append(AgentSpec("cut_in", appear_step=t_c, gap=gap, dv=dv))
        ego_s, ego_v, ego_a = _simulate_agent(road, intersections, s_ego0, v_init, ego_driver, steps, leaders)
    return Sequence(
        road=road,
        intersections=intersections,
        ego_s=ego_s,
        ego_v=ego_v,
        ego_a=ego_a,
        others_s=[s for s, _ in leaders],
        others_valid=[v for _, v in leaders],
        agents=agents,
        ego_driver=ego_driver,
    )


def _to_ego(points: np.ndarray, origin: np.ndarray, heading: float) -> np.ndarray:
    c, s = math.cos(heading), math.sin(heading)
    d = points - origin
    return np.stack([d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c], axis=-1)


def _rotate_to_ego(vectors: np.ndarray, heading: float) -> np.ndarray:
    return _to_ego(vectors, np.zeros(2), heading)


def stop_line_segments(seq: Sequence, inter: Intersection, rng: np.random.Generator | None, config: WorldConfig):
    """World-frame road lines of one intersection: its stop line (possibly skewed) and any offset decoy.

    ``rng`` adds perception's along-road distance noise; None gives the true geometry (for rendering).
    """
    noise = rng.normal(0.0, config.distance_noise_m) if rng is not None else 0.0
    center, heading, _ = seq.road.at(inter.s_line + noise)
    tangent = np.array([math.cos(heading), math.sin(heading)])
    normal = np.array([-tangent[1], tangent[0]])
    skew = math.radians(inter.skew)
    along = normal * math.cos(skew) + tangent * math.sin(skew)  # the line's direction
    half = 5.25 / max(math.cos(skew), 0.5)
    lines = [RoadLine(np.stack([center - along * half, center + along * half]), "solid")]
    if inter.offset_decoy is not None:
        c2 = center + normal * (inter.offset_decoy + math.copysign(2.5, inter.offset_decoy)) + tangent * 4.0
        lines.append(RoadLine(np.stack([c2 - normal * 2.5, c2 + normal * 2.5]), "solid"))
    return lines


def perceive(seq: Sequence, t: int, rng: np.random.Generator, config: WorldConfig):
    """Perception outputs at step t: lights (state, relevance) and road lines in the ego frame, with noise."""
    origin, heading, _ = seq.road.at(seq.ego_s[t])
    return perceive_at(seq, float(seq.ego_s[t]), origin, heading, t * DT, rng, config)


def perceive_at(seq: Sequence, s_ego: float, origin: np.ndarray, heading: float, time_s: float,
                rng: np.random.Generator | None, config: WorldConfig):
    """Perception outputs for an ego anywhere: at arc length ``s_ego`` (m, where it projects onto the road),
    world pose ``origin`` (2,) m and ``heading`` rad, at ``time_s`` seconds. ``rng`` None = noise-free.

    Returns (lights, lines) as ``perceive``; distances to lights are along the road, lines in the ego frame.
    """
    lights: list[LightObservation] = []
    lines: list[RoadLine] = []
    window = config.window()
    for inter in seq.intersections:
        to_line = inter.s_line - s_ego
        if window.sees_light(to_line):
            state = inter.state(time_s)
            if state != TL_NONE and rng is not None and rng.random() < config.color_flip_prob:
                state = TL_RED if state == TL_GREEN else TL_GREEN
            # A colour flipped to red comes from green, never from amber: it is not amber.
            amber = state == TL_RED and inter.phase(time_s) == PHASE_AMBER
            lights.append(LightObservation(state=state, ego_relevant=True, distance=to_line, amber=amber))
            if inter.cross_light:
                lights.append(LightObservation(state=inter.cross_state(time_s), ego_relevant=False, distance=to_line))
        if window.sees_line(to_line):
            for line in stop_line_segments(seq, inter, rng, config):
                lines.append(RoadLine(_to_ego(line.points, origin, heading), line.kind))
    return lights, lines


def frame_indices(rng: np.random.Generator, steps: int, count: int) -> list[int]:
    """t0 indices: evenly spread with jitter, each with its full 16-step history inside the sequence."""
    first, last = HISTORY_STEPS, steps - 8
    spacing = (last - first) / count
    return [int(first + k * spacing + rng.integers(0, max(1, int(spacing) - 4))) for k in range(count)]


def ego_velocity_vectors(seq: Sequence, t: np.ndarray) -> np.ndarray:
    """World-frame velocity vectors (len(t), 2) m/s of the ego at steps t (along the road's tangent)."""
    _, heading, _ = seq.road.at(seq.ego_s[t])
    return np.stack([np.cos(heading), np.sin(heading)], axis=-1) * seq.ego_v[t][:, None]


def ego_history_at(seq: Sequence, t0: int) -> np.ndarray:
    """The contract's ``ego_history`` (16, 4) at step t0 (>= 16), measured from the logged past only
    (``redlight.data.history``): speeds and road headings at steps t0 - 16 .. t0."""
    k = np.arange(t0 - STATES_NEEDED + 1, t0 + 1)
    _, heading, _ = seq.road.at(seq.ego_s[k])
    return history_from_speeds(seq.ego_v[k], heading)


def route_and_goal_at(seq: Sequence, s: float, origin: np.ndarray, heading: float) -> tuple[np.ndarray, np.ndarray]:
    """The route (20, 2) and goal (2,) in the ego frame of the pose ``origin`` (2,) m, ``heading`` rad, from the
    road ahead of arc length ``s`` (m, where the pose projects): a pose off the centre sees it offset."""
    route_xy, _, _ = seq.road.at(s + ROUTE_SPACING_M * np.arange(ROUTE_POINTS))
    goal_xy, _, _ = seq.road.at(s + ROUTE_SPACING_M * ROUTE_POINTS)
    return _to_ego(route_xy, origin, heading), _to_ego(goal_xy, origin, heading)


def ego_light_index(seq: Sequence, t: int, config: WorldConfig) -> int | None:
    """Index of the intersection whose light is the ego-relevant one perception reports at step t (the
    nearest non-dark light with its stop line between 3 m behind and ``light_range_m`` ahead), or None."""
    s_ego = seq.ego_s[t]
    window = config.window()
    best, best_d = None, math.inf
    for i, inter in enumerate(seq.intersections):
        to_line = inter.s_line - s_ego
        if not inter.dark and window.sees_light(to_line) and to_line < best_d:
            best, best_d = i, to_line
    return best


def cut_frames(seq: Sequence, rng: np.random.Generator, sequence_id: str,
               config: WorldConfig) -> list[tuple[int, dict]]:
    """``(t0, sample)`` for each contract frame of a simulated sequence: inputs from the ego's motion and the
    road, targets from perception. No images: ``generate.py`` renders them (the light's colour enters only
    there)."""
    return cut_frames_at(seq, frame_indices(rng, len(seq.ego_s), config.frames_per_sequence), rng, sequence_id,
                         config)


def cut_frames_at(seq: Sequence, t0s: list[int], rng: np.random.Generator, sequence_id: str,
                  config: WorldConfig) -> list[tuple[int, dict]]:
    """``cut_frames`` at the given steps t0 (each >= 16), perception noise drawn from ``rng`` in their order."""
    steps = len(seq.ego_s)
    positions, _, _ = seq.road.at(seq.ego_s)
    frames = []
    for t0 in t0s:
        origin, heading, _ = seq.road.at(seq.ego_s[t0])
        ego_history = ego_history_at(seq, t0)
        fut_t = np.arange(t0, t0 + FUTURE_STEPS + 1)
        valid_steps = min(FUTURE_STEPS, steps - 1 - t0)
        pts = _to_ego(positions[np.minimum(fut_t, steps - 1)], origin, heading)
        future_delta = np.diff(pts, axis=0)
        future_mask = np.arange(FUTURE_STEPS) < valid_steps
        future_delta[~future_mask] = 0.0
        route, goal = route_and_goal_at(seq, float(seq.ego_s[t0]), origin, heading)
        lights, lines = perceive(seq, t0, rng, config)
        frames.append((t0, make_sample(
            f"{sequence_id}-t{t0:03d}", sequence_id, ego_history=ego_history, future_delta=future_delta,
            future_mask=future_mask, route=route, goal=goal,
            **perception_targets(lights, lines, config.targets),
        )))
    return frames


def cut_samples(seq: Sequence, rng: np.random.Generator, sequence_id: str, config: WorldConfig) -> list[dict]:
    """The contract samples of ``cut_frames`` without their t0 (and without images)."""
    return [sample for _, sample in cut_frames(seq, rng, sequence_id, config)]
