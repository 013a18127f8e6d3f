"""Ego-track conditioning for real logs: timestamps to an exact 0.1 s grid, a plausibility rule, and an
RTS (Kalman) smoother on a constant-acceleration model, applied before any speed, acceleration or
``future_delta`` is derived.

Why: some sources stamp ego poses on a nominal 0.1 s grid although they were taken a few milliseconds off
it (nuScenes-style jitter). Speeds from consecutive positions then jump between steps (8.2 -> 9.8 -> 7.9
m/s), one-step accelerations reach +-15 m/s², and every acceleration trigger reads noise as behaviour. Clean
sources (WOMD) pass through untouched under ``auto``.

The plausibility rule: a step is implausible when its longitudinal acceleration exceeds ``accel_limit``
(8 m/s², beyond what road vehicles brake) or its jerk ``jerk_limit`` (50 m/s³) in magnitude, both from
finite differences of the positions at 0.1 s. ``auto`` smooths a track whose share of implausible steps
exceeds ``implausible_share``.

Glitches (``find_glitches``) are what real logs hold beyond jitter, and what the plausibility share misses
because one glitch is only a few steps of a long track:

- an isolated outlier: a pose far (``outlier_gate_m``, or ``outlier_sigmas`` robust standard deviations of
  the track's own residuals, whichever is larger) from where its observed neighbours put it (the midpoint of
  the nearest observed steps before and after, the constant-velocity prediction; a car braking at 8 m/s²
  departs from it by 4 cm);
- a frozen pose: the same position repeated while the neighbours move (a logger that kept its last fix);
- a trailing glitch: a pose in the last ``trailing_window_s`` far from the extrapolation of the two before it;

Outliers and frozen poses become missing observations of the RTS smoother, which fills them from the motion
model instead of smoothing a 2 m jump into several steps of hard braking; a glitch at the track's end, where
nothing after it constrains the fill, is cut off (its steps invalid) with everything after it. A glitch to
fill makes ``auto`` smooth the track (a cut tail alone does not); a track without one passes through exactly
as before. ``none`` leaves every
track raw (the before of the quality report).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from redlight.errors import ConfigError
from redlight.kinematics import DT

SmoothMode = Literal["auto", "none", "rts"]


@dataclass(frozen=True)
class TrackConditioning:
    """How the adapter conditions the ego track.

    Attributes:
        smooth: ``auto`` (smooth only a track that fails the plausibility rule), ``none`` (never) or ``rts``
            (always).
        accel_limit: a step with |a| above this is implausible (m/s²).
        jerk_limit: a step with |jerk| above this is implausible (m/s³).
        implausible_share: ``auto`` smooths when more than this share of a track's steps is implausible.
        position_noise_m: the smoother's measurement noise: std of a logged position (m). 0.15 m is the
            error of a pose taken 15 ms off its stamp at 10 m/s.
        jerk_noise: the smoother's process noise: std of the jerk the constant-acceleration model allows
            (m/s³ per sqrt(s)); lower is smoother.
        grid_tolerance_s: timestamps within this of the exact 0.1 s grid count as on it (no resampling):
            5 ms is under 8 cm of position at 15 m/s. WOMD's stamps stray by up to 3 ms.
        outlier_gate_m: a pose this far (m) from its neighbours' prediction is an outlier: 0.75 m is 19x the
            residual of an 8 m/s² stop and 5x the smoother's position noise, and under the 1-2 m jumps of real
            logs.
        outlier_sigmas: ... or this many robust standard deviations (1.4826 x the median absolute residual) of
            the track's own residuals, where those are larger (a jittered track's noise is not a glitch).
        moving_speed: a repeated pose is frozen only while its neighbours move faster than this (m/s).
        trailing_window_s: the last seconds of a track, where a glitch is cut off rather than filled.
    """

    smooth: SmoothMode = "auto"
    accel_limit: float = 8.0
    jerk_limit: float = 50.0
    implausible_share: float = 0.02
    position_noise_m: float = 0.15
    jerk_noise: float = 3.0
    grid_tolerance_s: float = 0.005
    outlier_gate_m: float = 0.75
    outlier_sigmas: float = 6.0
    moving_speed: float = 1.0
    trailing_window_s: float = 0.5

    def __post_init__(self):
        if self.smooth not in ("auto", "none", "rts"):
            raise ConfigError(f"--smooth {self.smooth!r}: expected auto, none or rts")


@dataclass
class TrackReport:
    """What conditioning did to one track."""

    steps: int = 0
    repaired_timestamps: int = 0
    resampled: bool = False
    smoothed: bool = False
    implausible_before: float = 0.0
    implausible_after: float = 0.0
    outliers_rejected: int = 0
    frozen_steps: int = 0
    trailing_dropped: int = 0
    abs_accel: np.ndarray = field(default_factory=lambda: np.zeros(0))
    abs_jerk: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def to_record(self) -> dict:
        """The report as JSON holds it (a conversion part's manifest records it); ``from_record`` reads it back."""
        return {**{k: v.item() if isinstance(v, np.generic) else v for k, v in vars(self).items()},
                "abs_accel": np.asarray(self.abs_accel, dtype=np.float64).tolist(),
                "abs_jerk": np.asarray(self.abs_jerk, dtype=np.float64).tolist()}

    @classmethod
    def from_record(cls, record: dict) -> TrackReport:
        return cls(**{**record, "abs_accel": np.asarray(record["abs_accel"], dtype=np.float64),
                      "abs_jerk": np.asarray(record["abs_jerk"], dtype=np.float64)})


def step_profile(pos: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """|a| (m/s²) and |jerk| (m/s³) of each step from positions (T, 2) on the 0.1 s grid, over runs of
    valid steps only: two 1-D arrays (all steps whose differences are defined)."""
    speed = np.linalg.norm(np.diff(pos, axis=0), axis=1) / DT
    ok = valid[1:] & valid[:-1]
    accel = np.diff(speed) / DT
    ok_a = ok[1:] & ok[:-1]
    jerk = np.diff(accel) / DT
    ok_j = ok_a[1:] & ok_a[:-1]
    return np.abs(accel[ok_a]), np.abs(jerk[ok_j])


def implausible_fraction(abs_accel: np.ndarray, abs_jerk: np.ndarray, cfg: TrackConditioning) -> float:
    """The share of steps breaking the plausibility rule (|a| or |jerk| above its limit)."""
    n = max(len(abs_accel), 1)
    bad_a = abs_accel > cfg.accel_limit
    bad_j = np.zeros_like(bad_a)
    bad_j[: len(abs_jerk)] |= abs_jerk > cfg.jerk_limit
    return float((bad_a | bad_j).sum()) / n


def repair_timestamps(ts: np.ndarray) -> tuple[np.ndarray, int]:
    """Indices of the steps to keep so that timestamps strictly increase (a step stamped at or before its
    predecessor is dropped), and how many were dropped."""
    keep, last = [], -np.inf
    for i, t in enumerate(ts):
        if t > last:
            keep.append(i)
            last = t
    return np.asarray(keep, dtype=int), len(ts) - len(keep)


def resample(ts: np.ndarray, values: np.ndarray, valid: np.ndarray,
             grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation of (T, ...) ``values`` at ``grid`` times; a grid time is valid when both
    bracketing samples are valid. Headings must be unwrapped before."""
    flat = values.reshape(len(ts), -1)
    out = np.stack([np.interp(grid, ts, flat[:, k]) for k in range(flat.shape[1])], axis=1)
    right = np.clip(np.searchsorted(ts, grid, side="left"), 0, len(ts) - 1)
    left = np.clip(right - 1, 0, len(ts) - 1)
    exact = np.isclose(ts[right], grid)
    ok = np.where(exact, valid[right], valid[left] & valid[right])
    return out.reshape(len(grid), *values.shape[1:]), ok


@dataclass
class Glitches:
    """``find_glitches``'s verdict on one track: masks (T,) of outlier and frozen poses (interior, to be
    filled), and the first step of the cut-off tail (None: nothing cut)."""

    outliers: np.ndarray
    frozen: np.ndarray
    cut_from: int | None = None

    @property
    def any(self) -> bool:
        return bool(self.outliers.any() or self.frozen.any() or self.cut_from is not None)


def _neighbour_prediction(pos: np.ndarray, observed: np.ndarray) -> np.ndarray:
    """Each step's position as its nearest observed neighbours before and after predict it (linear in time),
    NaN where it lacks either: (T, 2)."""
    idx = np.nonzero(observed)[0]
    out = np.full_like(pos, np.nan)
    if len(idx) < 2:
        return out
    steps = np.arange(len(pos))
    right = np.searchsorted(idx, steps, side="right")  # first observed step after t
    left = np.searchsorted(idx, steps, side="left") - 1  # last observed step before t
    ok = (left >= 0) & (right < len(idx))
    lo, hi = idx[np.clip(left, 0, len(idx) - 1)], idx[np.clip(right, 0, len(idx) - 1)]
    frac = np.where(ok, (steps - lo) / np.maximum(hi - lo, 1), 0.0)[:, None]
    out[ok] = (pos[lo] + frac * (pos[hi] - pos[lo]))[ok]
    return out


def find_glitches(pos: np.ndarray, valid: np.ndarray, cfg: TrackConditioning) -> Glitches:
    """Outliers, frozen poses and a glitched tail of a track on the 0.1 s grid (see the module docstring).

    Outliers are taken one at a time, largest residual first, each re-predicted without the ones already
    taken, so a glitch never hides behind its own neighbours' residuals."""
    t_len = len(pos)
    steps = np.diff(pos, axis=0)
    step_len = np.linalg.norm(steps, axis=1)
    frozen = np.zeros(t_len, dtype=bool)
    frozen[1:] = valid[1:] & valid[:-1] & (step_len < 1e-4)
    if frozen.any():  # a repeat is frozen only where the track around it moves
        idx = np.nonzero(valid & ~frozen)[0]
        for t in np.nonzero(frozen)[0]:
            before, after = idx[idx < t], idx[idx > t]
            if len(before) == 0 or len(after) == 0:
                frozen[t] = False
                continue
            speed = np.linalg.norm(pos[after[0]] - pos[before[-1]]) / ((after[0] - before[-1]) * DT)
            frozen[t] = bool(speed > cfg.moving_speed)
    observed = valid & ~frozen
    outliers = np.zeros(t_len, dtype=bool)
    noise = 0.0  # the robust std of the midpoint residuals of the track's clean steps
    for _ in range(max(1, t_len // 10)):
        residual = np.linalg.norm(pos - _neighbour_prediction(pos, observed & ~outliers), axis=1)
        residual[~(observed & ~outliers)] = np.nan
        finite = residual[np.isfinite(residual)]
        if not len(finite):
            break
        noise = 1.4826 * float(np.median(np.abs(finite)))
        gate = max(cfg.outlier_gate_m, cfg.outlier_sigmas * noise)
        worst = int(np.nanargmax(residual))
        if residual[worst] <= gate:
            break
        outliers[worst] = True
    kept = np.nonzero(observed & ~outliers)[0]
    cut_from = None
    tail = int(round(cfg.trailing_window_s / DT))
    if len(kept) >= 3:
        last = int(kept[-1])
        for t in kept[kept >= last - tail + 1]:  # a tail pose has no observed step after it to be judged by
            before = kept[kept < t]
            if len(before) < 2:
                continue
            a, b = before[-2], before[-1]
            predicted = pos[b] + (pos[b] - pos[a]) * (t - b) / max(b - a, 1)
            residual = float(np.linalg.norm(pos[t] - predicted))
            # Extrapolating doubles a pose's noise against the midpoint's (sqrt(6) vs sqrt(1.5) poses' worth),
            # and the gate grows with the gap it extrapolates over.
            if residual > max(cfg.outlier_gate_m, 2 * cfg.outlier_sigmas * noise) * (t - b):
                cut_from = int(t)
                break
    # Outliers inside the cut-off tail are not filled: they go with it.
    if cut_from is not None:
        outliers[cut_from:] = False
        frozen[cut_from:] = False
    return Glitches(outliers, frozen, cut_from)


def rts_smooth(pos: np.ndarray, valid: np.ndarray, cfg: TrackConditioning) -> tuple[np.ndarray, np.ndarray]:
    """Rauch-Tung-Striebel smoothing of positions (T, 2) under a constant-acceleration (white-jerk) model,
    both axes at once (they share the model, so they share the gains). Invalid steps are predicted, not
    measured. Returns smoothed positions (T, 2) m and velocities (T, 2) m/s."""
    t_len = len(pos)
    f = np.array([[1.0, DT, DT * DT / 2], [0.0, 1.0, DT], [0.0, 0.0, 1.0]])
    q = cfg.jerk_noise ** 2 * np.array([[DT ** 5 / 20, DT ** 4 / 8, DT ** 3 / 6],
                                        [DT ** 4 / 8, DT ** 3 / 3, DT ** 2 / 2],
                                        [DT ** 3 / 6, DT ** 2 / 2, DT]])
    r = cfg.position_noise_m ** 2
    first = int(np.argmax(valid))
    x = np.zeros((3, 2))
    x[0] = pos[first]
    p = np.diag([r, 100.0, 100.0])
    xs_f, xs_p = np.zeros((t_len, 3, 2)), np.zeros((t_len, 3, 2))
    ps_f, ps_p = np.zeros((t_len, 3, 3)), np.zeros((t_len, 3, 3))
    for t in range(t_len):
        if t > 0:
            x, p = f @ x, f @ p @ f.T + q
        xs_p[t], ps_p[t] = x, p
        if valid[t]:
            gain = p[:, 0] / (p[0, 0] + r)
            x = x + np.outer(gain, pos[t] - x[0])
            p = p - np.outer(gain, p[0])
        xs_f[t], ps_f[t] = x, p
    xs = xs_f.copy()
    for t in range(t_len - 2, -1, -1):
        c = ps_f[t] @ f.T @ np.linalg.inv(ps_p[t + 1])
        xs[t] = xs_f[t] + c @ (xs[t + 1] - xs_p[t + 1])
    return xs[:, 0], xs[:, 1]


def condition_track(ts: np.ndarray | None, pos: np.ndarray, heading: np.ndarray, valid: np.ndarray,
                    cfg: TrackConditioning = TrackConditioning()):
    """The ego track on an exact 0.1 s grid, smoothed per ``cfg``.

    Args:
        ts: (T,) timestamps (s) or None (steps are then taken as 0.1 s apart).
        pos: (T, 2) m; heading: (T,) rad; valid: (T,) bool.

    Returns:
        ``(pos, heading, valid, report)`` on the grid. No velocity goes in or comes out: the samples measure
        velocities from these positions (``history.velocity_from_positions``), whatever the source logs.
    """
    report = TrackReport()
    if ts is not None and len(ts) == len(valid) and len(ts) > 1:
        ts = np.asarray(ts, dtype=np.float64)
        keep, report.repaired_timestamps = repair_timestamps(ts)
        ts, pos, heading, valid = ts[keep], pos[keep], heading[keep], valid[keep]
        grid = ts[0] + DT * np.arange(int(np.floor((ts[-1] - ts[0]) / DT + cfg.grid_tolerance_s / DT)) + 1)
        regular = len(grid) == len(ts) and np.allclose(ts, grid, atol=cfg.grid_tolerance_s)
        if report.repaired_timestamps or not regular:
            report.resampled = True
            pos, ok = resample(ts, pos, valid, grid)
            heading, _ = resample(ts, np.unwrap(heading), valid, grid)
            valid = ok
    report.steps = len(valid)
    report.abs_accel, report.abs_jerk = step_profile(pos, valid)
    report.implausible_before = implausible_fraction(report.abs_accel, report.abs_jerk, cfg)
    report.implausible_after = report.implausible_before
    glitches = find_glitches(pos, valid, cfg) if cfg.smooth != "none" else None
    observed = valid
    if glitches is not None and glitches.any:
        if glitches.cut_from is not None:
            report.trailing_dropped = int(valid[glitches.cut_from:].sum())
            valid = valid.copy()
            valid[glitches.cut_from:] = False
        report.outliers_rejected, report.frozen_steps = int(glitches.outliers.sum()), int(glitches.frozen.sum())
        observed = valid & ~glitches.outliers & ~glitches.frozen
    # A glitch to fill (an outlier, a frozen pose) makes auto smooth; a cut tail alone needs no fill.
    to_fill = bool(report.outliers_rejected or report.frozen_steps)
    smooth = cfg.smooth == "rts" or (cfg.smooth == "auto" and (report.implausible_before > cfg.implausible_share
                                                               or to_fill))
    if observed.sum() >= 3 and smooth:
        pos_s, _ = rts_smooth(pos, observed, cfg)  # unobserved steps (glitches) are predicted, not measured
        pos = np.where(valid[:, None], pos_s, pos)
        report.smoothed = True
    if report.smoothed or report.trailing_dropped:
        report.abs_accel, report.abs_jerk = step_profile(pos, valid)
        report.implausible_after = implausible_fraction(report.abs_accel, report.abs_jerk, cfg)
    return pos, heading, valid, report
