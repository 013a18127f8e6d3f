"""Real-log ego tracks that survive glitches: isolated position jumps, a glitch in the last 0.5 s and frozen
poses, injected into clean synthetic-world tracks whose answer is known; main's
conditioning smoothed each jump into steps of hard braking."""

import numpy as np
import pytest
from test_ego_track import INDICES, REAL, needs_real, rates_of, world_scenario

from redlight.data.ego_track import TrackConditioning, condition_track, find_glitches
from redlight.data.quality import noisy_trigger_warnings
from redlight.data.scenarionet import convert_scenario

TRIGGERS = ("dccl/sustained_decel", "dccl/hard_brake", "dccl/general_slowing", "accl/launch_from_rest",
            "accl/hard_accel", "accl/speed_up")
MAIN_WOMD_DIGEST = "1aeaddff453ecd341c200f08c07703a8ceadb589be478954d9460009f550cd2e"
"""sha256 of the 99 samples the shared WOMD scenes convert to: every field (sorted keys) but the two frame flags,
``tl_amber`` and the history's acceleration columns. Re-pinned on purpose by the same-scene change (the old
digest, fdb97fb5..., was main aa509a4's): samples at the rear axle (1.461 m behind the box centre),
velocities from positions, frames from t0 = 17, the one perception window, arrows on their own lane, stop-sign
lines, and the ego's lane matched along the driven path (CHANGELOG.md)."""


def glitched(index: int, kind: str) -> dict:
    """World track ``index`` with one documented glitch (seeded by the index). As in ScenarioNet, whose velocity
    field is the positions' forward difference, a moved pose also corrupts the velocity of the steps next to
    it; the clean answer is the world's own track."""
    sc = world_scenario(index)
    state = sc["tracks"]["ego"]["state"]
    pos, vel = state["position"], state["velocity"]
    before = pos.copy()
    rng = np.random.default_rng([index, 7])
    steps = len(pos)
    if kind == "jumps":  # three isolated 1-2 m jumps, at least 10 steps apart
        for t in (46, 95, 146):  # at a frame (its v0), one step before one (its history), at a frame
            angle = rng.uniform(0, 2 * np.pi)
            pos[t, :2] += rng.uniform(1.0, 2.0) * np.array([np.cos(angle), np.sin(angle)], dtype=np.float32)
    elif kind == "tail":  # one pose in the last 0.5 s thrown 1.5 m off
        pos[steps - 1 - int(rng.integers(0, 4)), :2] += np.array([1.5, 0.0], dtype=np.float32)
    elif kind == "frozen":  # the logger repeats its last fix for three steps
        t = 60 + int(rng.integers(0, 40))
        pos[t + 1 : t + 4] = pos[t]
    moved = np.nonzero((pos != before).any(axis=1))[0]
    for t in sorted({int(k) for m in moved for k in (m - 1, m) if 0 <= k < steps - 1}):
        vel[t, :2] = (pos[t + 1, :2] - pos[t, :2]) / 0.1
    return sc


@pytest.fixture(scope="module")
def clean():
    samples = [s for i in INDICES for s in convert_scenario(world_scenario(i), "c",
                                                            conditioning=TrackConditioning(smooth="none"))]
    return samples, rates_of(samples)


@pytest.mark.parametrize("kind", ["jumps", "tail", "frozen"])
def test_glitched_tracks_come_back_to_the_clean_triggers_and_speeds(clean, kind):
    clean_samples, clean_rates = clean
    scenarios = [glitched(i, kind) for i in INDICES]
    fixed = [s for sc in scenarios for s in convert_scenario(sc, "g")]  # --smooth auto
    rates = rates_of(fixed)
    by_id = {s["sample_id"]: s for s in clean_samples}
    assert len(fixed) >= len(clean_samples) - len(INDICES)  # a cut tail costs at most one frame per track
    n = len(fixed)
    for name in TRIGGERS:
        c, f = clean_rates[name] * len(clean_samples), rates[name] * n  # counts; one frame of slack at zero
        assert f <= 1.5 * c + 1 and f >= c / 1.5 - 1, (kind, name, c, f)
    worst = max(abs(float(s["v0"]) - float(by_id[s["sample_id"]]["v0"])) for s in fixed)
    # 0.37 m/s at worst: the last frame before a cut tail, whose central difference reads the filled step.
    assert worst < 0.4, (kind, worst)
    if not noisy_trigger_warnings(clean_rates):
        assert noisy_trigger_warnings(rates) == [], kind


def test_main_smoothed_jumps_into_hard_braking(clean):
    """The defect, measured with the glitch path off (--smooth rts without gating is main's treatment of a
    track that auto smoothed; here the raw track, as main's auto left it since one glitch is < 2% of steps)."""
    clean_samples, clean_rates = clean
    raw = [s for i in INDICES for s in convert_scenario(glitched(i, "jumps"), "g",
                                                        conditioning=TrackConditioning(smooth="none"))]
    rates = rates_of(raw)
    assert rates["dccl/hard_brake"] * len(raw) > 1.5 * clean_rates["dccl/hard_brake"] * len(clean_samples) + 1


def test_one_2_m_jump_on_a_hand_built_track_is_gated():
    t = np.arange(60)
    truth = np.stack([10.0 * 0.1 * t, np.zeros(60)], axis=1)  # 10 m/s straight
    pos = truth.copy()
    pos[30, 1] += 2.0
    out_pos, _, valid, report = condition_track(None, pos, np.zeros(60), np.ones(60, bool))
    assert report.outliers_rejected == 1 and report.smoothed and report.trailing_dropped == 0
    speed = np.linalg.norm(np.gradient(out_pos, 0.1, axis=0), axis=1)
    assert np.abs(speed - 10.0).max() < 0.3
    assert np.abs(out_pos[30] - truth[30]).max() < 0.1  # filled from the motion model


def test_the_trailing_glitch_rule():
    t = np.arange(40)
    pos = np.stack([8.0 * 0.1 * t, np.zeros(40)], axis=1)
    cfg = TrackConditioning()
    tail = pos.copy()
    tail[37, 0] += 1.5  # 0.3 s before the end
    g = find_glitches(tail, np.ones(40, bool), cfg)
    assert g.outliers[37] and g.cut_from is None  # observed steps follow it: filled, not cut
    last = pos.copy()
    last[39, 0] += 1.5
    g = find_glitches(last, np.ones(40, bool), cfg)
    assert g.cut_from == 39 and not g.outliers.any()
    stopped = np.tile(pos[:1], (40, 1))  # at rest, nothing is cut
    assert find_glitches(stopped, np.ones(40, bool), cfg).cut_from is None


def test_a_logged_velocity_never_enters_the_samples():
    """The samples measure velocity from the positions (``history.velocity_from_positions``): ScenarioNet's
    zero last-step velocity, or any other logged velocity, changes nothing."""
    for i in list(INDICES)[:3]:
        clean = convert_scenario(world_scenario(i), "c")
        broken = world_scenario(i)
        vel = broken["tracks"]["ego"]["state"]["velocity"]
        vel[-1] = 0.0
        vel[::7] *= -3.0
        for a, b in zip(clean, convert_scenario(broken, "c"), strict=True):
            assert all(np.array_equal(a[k], b[k]) for k in a), a["sample_id"]


def test_a_clean_track_passes_through_untouched():
    sc = world_scenario(3)
    state = sc["tracks"]["ego"]["state"]
    pos = state["position"][:, :2].astype(np.float64)
    g = find_glitches(pos, np.ones(len(pos), bool), TrackConditioning())
    assert not g.any


def test_the_summary_counts_what_it_repaired(tmp_path):
    import pickle

    from redlight.data.scenarionet import convert_directory

    src = tmp_path / "src"
    src.mkdir()
    for i, kind in enumerate(["jumps", "tail", "frozen", "none"]):
        sc = glitched(i, kind) if kind != "none" else world_scenario(i)
        with open(src / f"{i}.pkl", "wb") as fh:
            pickle.dump(sc, fh)
    summary = convert_directory(src, tmp_path / "out")
    q = summary["quality"]["fixture"]
    tail_at_end = int(np.random.default_rng([1, 7]).integers(0, 4)) == 0  # glitched(1, "tail")'s pose
    # 3 jumps (+ the tail pose when observed steps follow it), 3 frozen poses (+ the tail pose when it is the
    # last, which is cut).
    assert q["outliers_rejected"] == 3 + (not tail_at_end) and q["frozen_steps"] == 3
    assert q["trailing_dropped"] == int(tail_at_end)
    assert q["repaired_tracks"] == 3
    before, after = summary["trigger_rates_before"]["fixture"], summary["trigger_rates_after"]["fixture"]
    assert set(before) == set(after) == set(summary["trigger_rates"])
    assert before["dccl/hard_brake"] > after["dccl/hard_brake"]  # the jumps' hard brakes, repaired


@needs_real
def test_the_shared_womd_scenes_convert_to_the_pinned_samples():
    import hashlib

    from redlight.data.scenarionet import load_scenario

    digest, n = hashlib.sha256(), 0
    for path in sorted(REAL.glob("*.pkl")):
        for sample in convert_scenario(load_scenario(path), path.name):
            assert not sample["tl_amber"] or int(sample["tl_state"]) == 2  # the new field: amber is red
            for key in sorted(set(sample) - {"decision_frame", "recovery_frame", "tl_amber"}):
                value = sample[key] if key != "ego_history" else np.asarray(sample[key])[:, :2]
                digest.update(key.encode())
                digest.update(value.encode() if isinstance(value, str) else np.asarray(value).tobytes())
            n += 1
    assert (n, digest.hexdigest()) == (99, MAIN_WOMD_DIGEST)
