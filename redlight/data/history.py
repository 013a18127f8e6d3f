"""The ego history of the sample contract, measured from the past only: one definition for the synthetic
world, the closed loop and the real-log adapter.

A vehicle at t0 knows where it has been, not what it will do next. Row k of ``ego_history`` (k = 0..15, the
last row is t0) holds, in the t0 ego frame:

- the velocity at step k (m/s);
- the acceleration as a backward difference over (k - 1, k]: longitudinal (||v_k|| - ||v_{k-1}||) / DT along
  the heading at k, and lateral ||v_k|| * yaw rate with the yaw rate wrap(psi_k - psi_{k-1}) / DT along its
  left normal (m/s²); 0 below 0.5 m/s, where a logged heading is noise.

So the last row's ax is exactly the backward difference of the last two speeds, and no row ever carries a
command applied at or after t0 (before schema version 2 the synthetic world filled it with the expert's next
command, ``ego_a[t0]``, the first step of the label). This needs 17 states: t0 - 16 .. t0.
"""

from __future__ import annotations

import numpy as np

from redlight.data.schema import HISTORY_STEPS
from redlight.kinematics import DT

YAW_MIN_SPEED = 0.5
"""m/s: below it a row's lateral acceleration is 0 (a heading measured at standstill says nothing)."""
STATES_NEEDED = HISTORY_STEPS + 1
"""States a history is measured from: the 16 rows and the one before the oldest (for its difference)."""


def _rotate(vectors: np.ndarray, heading: float) -> np.ndarray:
    c, s = np.cos(heading), np.sin(heading)
    return np.stack([vectors[..., 0] * c + vectors[..., 1] * s, -vectors[..., 0] * s + vectors[..., 1] * c], axis=-1)


def measured_history(velocity: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """``ego_history`` (16, 4) [vx, vy, ax, ay] from world-frame states at steps t0 - 16 .. t0.

    Args:
        velocity: (17, 2) world-frame velocity vectors (m/s), oldest first; the last is t0.
        heading: (17,) world-frame headings (rad), the same steps.

    Returns:
        (16, 4) float64 in the ego frame at t0 (x forward, y left): m/s and m/s².
    """
    velocity, heading = np.asarray(velocity, dtype=np.float64), np.asarray(heading, dtype=np.float64)
    if velocity.shape != (STATES_NEEDED, 2) or heading.shape != (STATES_NEEDED,):
        raise ValueError(f"measured_history needs velocity ({STATES_NEEDED}, 2) and heading ({STATES_NEEDED},), "
                         f"got {velocity.shape} and {heading.shape}")
    speed = np.linalg.norm(velocity, axis=1)
    along = np.diff(speed) / DT
    yaw_rate = np.angle(np.exp(1j * np.diff(heading))) / DT  # wrapped to (-pi, pi] per step
    # A logged heading is noise (or flips by pi) at standstill: no lateral acceleration below YAW_MIN_SPEED.
    across = np.where(speed[1:] < YAW_MIN_SPEED, 0.0, speed[1:] * yaw_rate)
    h = heading[1:]
    tangent = np.stack([np.cos(h), np.sin(h)], axis=-1)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=-1)
    acc = tangent * along[:, None] + normal * across[:, None]
    now = float(heading[-1])
    return np.concatenate([_rotate(velocity[1:], now), _rotate(acc, now)], axis=1)


def velocity_from_positions(pos: np.ndarray) -> np.ndarray:
    """A logged vehicle's velocity from its positions on the 0.1 s grid: central differences (p_{k+1} -
    p_{k-1}) / (2 DT) inside, one-sided differences at the two ends (``numpy.gradient``).

    Real logs use this for every source, rather than a velocity the source may or may not log, so the same
    scene gives the same history through any adapter: py123d's WOMD logs carry no velocity, ScenarioNet's is
    the box centre's. The central difference is what WOMD's and nuPlan's logged velocities are, to 0.012 m/s
    on the shared WOMD scenes (the backward difference lags them by half a step: 0.13 m/s), and it is exact
    for a constant acceleration. Its row at t0 reads p_{t0+1}, 0.1 s ahead, as those logged velocities do.

    Args:
        pos: (N >= 2, 2) world positions (m) at consecutive steps of the grid, oldest first.

    Returns:
        (N, 2) world-frame velocities (m/s) at the same steps.
    """
    return np.gradient(np.asarray(pos, dtype=np.float64), DT, axis=0)


def history_from_speeds(speed: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """``measured_history`` for a vehicle whose velocity points along its heading (the world and the closed
    loop): (17,) speeds m/s and (17,) headings rad -> (16, 4)."""
    speed, heading = np.asarray(speed, dtype=np.float64), np.asarray(heading, dtype=np.float64)
    return measured_history(np.stack([np.cos(heading), np.sin(heading)], axis=-1) * speed[:, None], heading)
