"""World v4 / schema 2: the ego history measured from the past only (one definition for the world, the closed
loop and the real-log adapter), the expert's reaction at amber onset, and the decision frames of val/test
that fill the decision slices without changing any other metric's population."""

import json

import numpy as np
import pytest
import torch

from redlight.closed_loop.drive import Drive
from redlight.closed_loop.observation import build_batch
from redlight.closed_loop.scenario import Scenario
from redlight.data.history import history_from_speeds, measured_history, velocity_from_positions
from redlight.data.scenarionet import convert_scenario
from redlight.data.schema import collate
from redlight.data.shards import DatasetError, read_manifest
from redlight.data.synthetic.generate import make_samples_with_visibility
from redlight.data.synthetic.world import (
    PHASE_AMBER,
    PHASE_GREEN,
    Driver,
    Intersection,
    Road,
    WorldConfig,
    _simulate_agent,
    cut_frames,
    ego_history_at,
    ego_velocity_vectors,
    simulate_sequence,
)
from redlight.kinematics import DT, history_backward_accelerations
from redlight.metrics.collection import metric_template
from redlight.metrics.functional.rules import rule_compliance

WORLD = WorldConfig(render_images=False)


# ----- the history --------------------------------------------------------------------------------------
def test_known_answers_constant_acceleration_and_a_constant_turn():
    speed = 5.0 + 1.0 * DT * np.arange(17)  # +1 m/s² straight ahead
    hist = history_from_speeds(speed, np.zeros(17))
    assert np.allclose(hist[:, 2], 1.0) and np.allclose(hist[:, 3], 0.0) and np.allclose(hist[:, 0], speed[1:])
    # 10 m/s on a circle of radius 50 m turning left: lateral acceleration v * yaw rate = v² / R = 2 m/s².
    heading = (10.0 / 50.0) * DT * np.arange(17)
    hist = history_from_speeds(np.full(17, 10.0), heading)
    assert hist[-1, 2] == pytest.approx(0.0, abs=1e-9) and hist[-1, 3] == pytest.approx(2.0)
    assert np.allclose(np.linalg.norm(hist[:, 2:], axis=1), 2.0)  # every row, rotated into the t0 frame


def test_a_history_of_the_wrong_length_is_a_clear_error():
    with pytest.raises(ValueError, match=r"velocity \(17, 2\)"):
        measured_history(np.zeros((16, 2)), np.zeros(16))


def test_the_history_never_holds_the_command_applied_at_t0():
    seq = simulate_sequence(0, 3, WORLD)
    before = ego_history_at(seq, 80)
    seq.ego_a[80:] = -7.0  # the expert's next commands: the label's first steps, not the past
    assert np.array_equal(ego_history_at(seq, 80), before)


def test_the_last_row_is_the_backward_difference_on_every_moving_frame():
    moving = 0
    for index in range(40):
        samples, _ = make_samples_with_visibility(0, index, WORLD, counterfactual=True)
        batch = collate(samples)
        backward = history_backward_accelerations(batch["ego_history"])[:, -1]
        rows = batch["v0"] >= 1.0
        moving += int(rows.sum())
        assert torch.allclose(batch["ego_history"][rows, -1, 2], backward[rows], atol=1e-3)
    assert moving > 150


def test_the_real_log_adapter_measures_the_worlds_track_by_the_one_definition():
    """A real log's history is ``measured_history`` of velocities from its positions (central differences); the
    world's is of its exact speeds. On the world's own track the adapter applies that definition exactly, and
    lands within 0.05 m/s of the world's history (the chord of a curve, and a speed's trapezoid step)."""
    seq = simulate_sequence(0, 5, WORLD)
    steps = len(seq.ego_s)
    xy, heading, _ = seq.road.at(seq.ego_s)
    vel = ego_velocity_vectors(seq, np.arange(steps))
    scenario = {
        "id": "same-track", "version": "test",
        "tracks": {"ego": {"type": "VEHICLE", "state": {
            "position": np.concatenate([xy, np.zeros((steps, 1))], 1), "heading": heading, "velocity": vel,
            "valid": np.ones(steps, bool)}}},
        "dynamic_map_states": {}, "map_features": {},
        "metadata": {"sdc_id": "ego", "ts": np.arange(steps) * DT, "dataset": "fixture"},
    }
    converted = convert_scenario(scenario, "same-track.pkl")
    assert len(converted) > 10
    for sample in converted:
        t0 = int(sample["sample_id"].rsplit("-t", 1)[1])
        measured = measured_history(velocity_from_positions(xy[t0 - 17: t0 + 2])[1:-1], heading[t0 - 16: t0 + 1])
        np.testing.assert_allclose(sample["ego_history"], measured, atol=1e-4, err_msg=f"t0={t0}")
        world = ego_history_at(seq, t0)
        assert np.abs(sample["ego_history"][:, :2] - world[:, :2]).max() < 0.05, t0


def test_the_closed_loop_measures_its_driven_history_the_same_way():
    seq = simulate_sequence(0, 2, WORLD)
    scenario = Scenario("synth-0-000002", 0, 2, seq, WORLD)
    for t0, sample in cut_frames(seq, np.random.default_rng([0, 2, 1]), "x", WORLD):
        drive = Drive(scenario, t0, 199, render=False)
        drive.a[t0] = 9.0  # a command the policy holds at t0 must not show
        hist = build_batch([drive], t0, with_images=False)["ego_history"][0].double().numpy()
        np.testing.assert_allclose(hist, sample["ego_history"], atol=1e-5)


def test_a_dataset_made_before_the_history_change_is_refused_naming_its_world_version(tmp_path):
    (tmp_path / "manifest.json").write_text(json.dumps(
        {"schema_version": 1, "generator": {"name": "redlight.synthetic", "world_version": 3}, "splits": {}}))
    with pytest.raises(DatasetError, match=r"manifest.json: made by world version 3 \(schema 1\).*expert's next"):
        read_manifest(tmp_path)


# ----- the reaction at amber onset ------------------------------------------------------------------------
def _straight_road(length=600.0):
    n = int(length / 0.5) + 1
    return Road(xy=np.stack([np.arange(n) * 0.5, np.zeros(n)], -1), heading=np.zeros(n), kappa=np.zeros(n),
                speed_limit=12.0)


def test_the_expert_keeps_its_speed_for_its_reaction_time_after_amber_onset_then_brakes():
    driver = Driver(a_max=1.5, b_comf=2.0, headway=1.4, min_gap=2.0, speed_factor=1.0, a_lat=2.0, reaction_s=1.2,
                    stop_reaction_s=1.0)
    # Amber at t = 1.0 s with the line 70 m ahead at 12 m/s (the desired speed): it can stop comfortably.
    inter = Intersection(s_line=12.0 + 70.0, skew=0.0, dark=False, green_s=1.0, red_s=20.0, phase_s=0.0,
                         cross_light=False, offset_decoy=None, amber_s=3.0, signal_offset=30.0)
    assert inter.phase(0.95) == PHASE_GREEN and inter.phase(1.0) == PHASE_AMBER
    s, v, a = _simulate_agent(_straight_road(), [inter], 0.0, 12.0, driver, 150, [])
    onset, react = 10, 20  # steps
    assert np.allclose(a[:react], 0.0, atol=1e-6) and np.allclose(v[: react + 1], 12.0)
    assert a[react] < -0.5  # it brakes at the first step after its reaction time
    assert s.max() < inter.s_line and v[-1] < 0.1
    # Without the reaction it brakes at the onset itself.
    _, _, a0 = _simulate_agent(_straight_road(), [inter], 0.0, 12.0, Driver(**{**driver.__dict__,
                                                                               "stop_reaction_s": 0.0}), 150, [])
    assert a0[onset] < -0.5


def test_every_driver_draws_a_stop_reaction_within_the_configured_range():
    reactions = [simulate_sequence(0, i, WORLD).ego_driver.stop_reaction_s for i in range(50)]
    assert min(reactions) >= 0.75 and max(reactions) <= 1.5 and np.std(reactions) > 0.1


# ----- decision frames ----------------------------------------------------------------------------------
def test_decision_frames_are_val_test_only_fill_the_slices_and_never_repeat_a_step():
    extra = 0
    for index in range(60):
        train, _ = make_samples_with_visibility(0, index, WORLD, counterfactual=False)
        evaluation, _ = make_samples_with_visibility(0, index, WORLD, counterfactual=True)
        assert not any(s["decision_frame"] for s in train)
        regular = [s for s in evaluation if not s["decision_frame"]]
        assert [s["sample_id"] for s in regular] == [s["sample_id"] for s in train]  # the same frames, bytes too
        for a, b in zip(regular, train):
            assert all(np.array_equal(a[k], b[k]) for k in b if k not in ("sample_id", "sequence_id"))
        ids = [s["sample_id"] for s in evaluation]
        assert len(ids) == len(set(ids))
        decision = [s for s in evaluation if s["decision_frame"]]
        extra += len(decision)
        if decision:
            res = rule_compliance(collate(decision)["future_delta"], collate(decision))
            in_a_slice = sum(int(res[f"{k}/n"]) for k in (
                "rule/decision/red_overshoot", "rule/decision/green_false_stop", "rule/red_wait_creep"))
            assert in_a_slice == len(decision)  # every decision frame belongs to exactly one slice
    assert extra > 10


def test_only_the_decision_slices_count_decision_frames():
    samples = []
    for index in range(60):
        samples += make_samples_with_visibility(0, index, WORLD, counterfactual=True)[0]
    everything = collate(samples)
    regular = collate([s for s in samples if not s["decision_frame"]])
    assert len(regular["v0"]) < len(everything["v0"])

    def run(batch):
        metrics = metric_template()
        preds = {"future_delta": batch["future_delta"] * 0.9}
        metrics.update(preds, batch)
        return {k: float(v) for k, v in metrics.compute().items()}

    full, only_regular = run(everything), run(regular)
    decision_keys = ("rule/decision/", "rule/red_wait_creep", "probe/decision/")
    for key, value in only_regular.items():
        if key.startswith(decision_keys):
            continue
        assert value == pytest.approx(full[key], nan_ok=True), key
    assert full["rule/decision/red_overshoot/n"] > only_regular["rule/decision/red_overshoot/n"]
    assert full["rule/red_wait_creep/n"] > only_regular["rule/red_wait_creep/n"]


def test_zero_counts_turn_the_decision_frames_off():
    from redlight.data.synthetic.world import DecisionFrameConfig

    world = WorldConfig(render_images=False, decision_frames=DecisionFrameConfig(0, 0, 0))
    for index in range(10):
        samples, _ = make_samples_with_visibility(0, index, world, counterfactual=True)
        assert not any(s["decision_frame"] for s in samples)


def test_the_in_train_diagnostic_gives_training_sequences_the_same_decision_frames():
    from dataclasses import replace

    world = replace(WORLD, render_images=False, decision_frames=replace(WORLD.decision_frames, in_train=True))
    plain = replace(WORLD, render_images=False)
    added = 0
    for index in range(30):
        train = make_samples_with_visibility(0, index, world, counterfactual=False)[0]
        evaluation = make_samples_with_visibility(0, index, plain, counterfactual=True)[0]
        assert [s["sample_id"] for s in train] == [s["sample_id"] for s in evaluation]  # val/test's frames, no images
        assert [s["sample_id"] for s in make_samples_with_visibility(0, index, plain, counterfactual=False)[0]] == [
            s["sample_id"] for s in train if not s["decision_frame"]]
        added += sum(bool(s["decision_frame"]) for s in train)
    assert added > 5
