"""Closed loop: the renderer off the logged path, the first observation equal to the open-loop sample, the
calibration policies (expert replay, constant velocity, always stop), failures recorded without crashing,
determinism, reacting leads, and the metric definitions on hand-built drives."""

import dataclasses
import hashlib
import json
import math

import numpy as np
import pytest
import torch

from redlight.closed_loop import (
    AlwaysStopPolicy,
    ClosedLoopConfig,
    ConstantVelocityPolicy,
    ExpertReplayPolicy,
    Scenario,
    run_closed_loop,
)
from redlight.closed_loop.drive import Drive
from redlight.closed_loop.metrics import DriveTrace, drive_metrics, summarize_drives
from redlight.closed_loop.observation import build_batch
from redlight.closed_loop.runner import too_late_at_start
from redlight.data.synthetic.generate import make_samples_with_visibility
from redlight.data.synthetic.render import render_frame, render_view
from redlight.data.synthetic.world import (
    PHASE_AMBER,
    PHASE_GREEN,
    PHASE_RED,
    AgentSpec,
    Driver,
    Intersection,
    WorldConfig,
    cut_frames,
    simulate_sequence,
)
from redlight.errors import ConfigError
from redlight.kinematics import DT
from redlight.metrics.bootstrap import BootstrapConfig, ratio_intervals
from redlight.metrics.results import json_safe

WORLD = WorldConfig()
MAIN_RENDER_DIGEST = "71362bb6cb6e4d6f8d086fa92f18f2413d144d2215b1f9d17c6490189ab6f7e3"
"""sha256 of 464 frames of world v4 (stop reaction, amber dilemma rule, vehicles drawn at their rear), see the
test below: any change to the renderer's bytes must be deliberate."""


def same(a: dict, b: dict) -> bool:
    """Equal, NaN included."""
    return json.dumps(json_safe(a), sort_keys=True) == json.dumps(json_safe(b), sort_keys=True)


def scenarios(n, start=0, world=WORLD):
    return [Scenario(f"synth-0-{i:06d}", 0, i, simulate_sequence(0, i, world), world) for i in range(start, start + n)]


def test_open_loop_renderings_are_byte_identical_to_mains():
    digest = hashlib.sha256()
    for idx in range(12):
        seq = simulate_sequence(0, idx, WORLD)
        for t in range(0, 200, 7):
            digest.update(render_frame(seq, t, WORLD).tobytes())
            if idx % 3 == 0 and seq.intersections:
                digest.update(render_frame(seq, t, WORLD, swap=0).tobytes())
    assert digest.hexdigest() == MAIN_RENDER_DIGEST


WORLD_V3_TRAJECTORIES = "8106eda7ba76e0eb04a87f04a786f1fc1c32b5fa66c3ca8eed2fc23d8ca039e9"
"""sha256 of 60 sequences' ego and other-vehicle arrays made by world v3 (main before the stop reaction)."""


def test_world_v4_without_a_stop_reaction_drives_world_v3s_trajectories_bit_for_bit():
    # The stop reaction is v4's only change to the driving, and it draws from its own generator: with it set
    # to zero, every sequence is v3's (so v4's differences are the reaction's, nothing else).
    digest = hashlib.sha256()
    world = WorldConfig(stop_reaction_range_s=(0.0, 0.0))
    for idx in range(60):
        seq = simulate_sequence(0, idx, world)
        for array in (seq.ego_s, seq.ego_v, seq.ego_a, *seq.others_s):
            digest.update(np.ascontiguousarray(array).tobytes())
    assert digest.hexdigest() == WORLD_V3_TRAJECTORIES


def test_render_view_at_the_logged_pose_is_render_frame_and_an_offset_pose_moves_the_lane():
    seq = simulate_sequence(0, 3, WORLD)
    t = 40
    origin, heading, _ = seq.road.at(seq.ego_s[t])
    others = [s[t] for s, v in zip(seq.others_s, seq.others_valid) if v[t]]
    logged = render_view(seq, WORLD, t * 0.1, seq.ego_s[t], origin, heading, others)
    assert np.array_equal(logged, render_frame(seq, t, WORLD))
    normal = np.array([-math.sin(heading), math.cos(heading)])
    left = render_view(seq, WORLD, t * 0.1, seq.ego_s[t], origin + 1.5 * normal, heading, others)
    # 1.5 m to the left, the road moves right in the image: on the row 8 px below the horizon (about 20 m
    # ahead) the road's left edge, its first asphalt pixel from the left, shifts right.
    asphalt = np.array([60, 60, 64])

    def left_edge(img):
        row = img[:, WORLD.image_height // 2 + 8].T
        return int(np.nonzero((row == asphalt).all(axis=1))[0][0])

    assert left_edge(left) > left_edge(logged) + 2



def test_another_vehicle_is_drawn_at_its_rear_not_its_front():
    from redlight.data.synthetic.render import VEHICLE, _camera, _project

    seq = simulate_sequence(0, 3, WORLD)
    t = 40
    origin, heading, _ = seq.road.at(seq.ego_s[t])
    seq.intersections = []
    front = float(seq.ego_s[t]) + 4.5 + 15.0  # a bumper gap of 15 m
    img = render_view(seq, WORLD, t * 0.1, seq.ego_s[t], origin, heading, [front]).transpose(1, 2, 0)
    rows = np.nonzero((img == VEHICLE).all(axis=-1).any(axis=1))[0]
    f, cx, cy, *_ = _camera(WORLD.image_height, WORLD.image_width)
    rear_row = _project(15.0, 0.0, 0.0, f, cx, cy)[1]  # where the rear's ground contact is, 15 m ahead
    front_row = _project(19.5, 0.0, 0.0, f, cx, cy)[1]
    assert abs(rows.max() + 1 - rear_row) <= 1.0 and abs(rows.max() + 1 - front_row) > 1.0


def test_the_first_observation_is_the_open_loop_sample():
    for idx in (0, 1, 2):
        seq = simulate_sequence(0, idx, WORLD)
        frames = cut_frames(seq, np.random.default_rng([0, idx, 1]), "x", WORLD)
        samples, _ = make_samples_with_visibility(0, idx, WORLD)
        scenario = Scenario(f"synth-0-{idx:06d}", 0, idx, seq, WORLD)
        for (t0, _), sample in zip(frames, samples):
            batch = build_batch([Drive(scenario, t0, 199, True)], t0, True)
            for key in ("ego_history", "route", "goal", "images", "v0"):
                np.testing.assert_allclose(batch[key][0].double().numpy(), np.asarray(sample[key], dtype=float),
                                           atol=1e-5, err_msg=f"{key} at t0={t0}")
            # Perception at the logged pose, noise-free here: the phase agrees wherever the colour does.
            if int(batch["tl_state"][0]) == int(sample["tl_state"]):
                assert bool(batch["tl_amber"][0]) == bool(sample["tl_amber"]), t0


def test_expert_replay_scores_about_zero_infractions():
    result = run_closed_loop(ExpertReplayPolicy(), scenarios(60))
    s = result.summary
    assert s["ended"] == {"completed": 60}
    assert s["red_violation_rate"]["n"] > 5 and s["red_violation_rate"]["value"] == 0.0
    assert s["collision_rate"]["value"] == 0.0 and s["failure_rate"]["value"] == 0.0
    assert s["driving_score"]["value"] > 0.97
    assert s["lane_deviation_max_m"]["value"] < 0.3
    assert s["false_stops"]["value"] == 0.0


def test_constant_velocity_runs_most_red_lights():
    cases = scenarios(120)
    result = run_closed_loop(ConstantVelocityPolicy(), cases)
    moving = [row for row, sc in zip(result.scenarios, cases) if sc.seq.ego_v[16] > 2.0]
    ran = sum(r["red_light_violations"] for r in moving)
    approaches = sum(r["red_approaches"] for r in moving)
    assert approaches >= 5 and ran / approaches > 0.8  # in motion, it never stops for a light
    assert result.summary["red_violation_rate"]["value"] > 0.4


def test_always_stopping_makes_no_progress():
    s = run_closed_loop(AlwaysStopPolicy(), scenarios(30)).summary
    assert s["route_completion"]["value"] < 0.1 and s["progress_ratio"]["value"] < 0.1
    assert s["red_violation_rate"]["value"] == 0.0 and s["false_stops"]["value"] > 0.5


def test_nan_plans_and_leaving_the_road_end_only_their_scenario():
    cases = scenarios(6)
    expert = ExpertReplayPolicy()

    def broken(batch):
        plan = expert(batch)
        ids = batch["sequence_id"]
        for row, sid in enumerate(ids):
            if sid.endswith("000001") and batch["closed_loop"]["step"] >= 40:
                plan[row, 3] = np.nan
            if sid.endswith("000002"):
                plan[row, :, 1] += 0.2 * np.arange(1, plan.shape[1] + 1)  # swerve left
        return torch.from_numpy(plan)

    result = run_closed_loop(broken, cases)
    ended = {r["scenario_id"]: r["ended"] for r in result.scenarios}
    assert ended["synth-0-000001"] == "invalid_plan" and ended["synth-0-000002"] == "off_road"
    assert all(v == "completed" for k, v in ended.items() if k not in ("synth-0-000001", "synth-0-000002"))
    assert result.summary["failure_rate"]["value"] == pytest.approx(2 / 6)
    assert all(math.isfinite(r["metrics"]["driving_score"][0]) for r in result.scenarios)


def test_a_plan_of_the_wrong_shape_is_a_clear_error():
    with pytest.raises(ConfigError, match="shape"):
        run_closed_loop(lambda batch: np.zeros((len(batch["v0"]), 50)), scenarios(2))


def test_runs_are_deterministic():
    def first(result):
        return {k: v.tobytes() for sid, tr in result.traces.items() for k, v in tr.items()}

    config = ClosedLoopConfig(perception_noise=True, batch_size=3)
    a = run_closed_loop(ConstantVelocityPolicy(), scenarios(5), config)
    b = run_closed_loop(ConstantVelocityPolicy(), scenarios(5), config)
    assert first(a) == first(b) and same(a.summary, b.summary)


def test_batch_size_does_not_change_the_drives():
    one = run_closed_loop(ExpertReplayPolicy(), scenarios(4), ClosedLoopConfig(batch_size=1))
    four = run_closed_loop(ExpertReplayPolicy(), scenarios(4), ClosedLoopConfig(batch_size=4))
    for sid in one.traces:
        np.testing.assert_array_equal(one.traces[sid]["xy"], four.traces[sid]["xy"])


def test_leads_replay_their_log_and_react_to_an_ego_in_front():
    cases = [sc for sc in scenarios(40) if any(a.kind == "idm" for a in sc.seq.agents)][:3]
    result = run_closed_loop(ExpertReplayPolicy(), cases)
    for sc in cases:
        tr = result.traces[sc.scenario_id]
        j = next(i for i, a in enumerate(sc.seq.agents) if a.kind == "idm")
        np.testing.assert_allclose(tr["others_s"][j], sc.seq.others_s[j][tr["step"]], atol=1e-9)
    # A follower 25 m behind the ego at its speed: when the ego stops, the follower brakes behind it.
    base = scenarios(1, start=7)[0]
    seq = base.seq
    driver = Driver(a_max=1.5, b_comf=2.0, headway=1.4, min_gap=2.0, speed_factor=1.0, a_lat=2.0)
    seq.agents = [AgentSpec("idm", driver=driver, s0=float(seq.ego_s[0]) - 25.0, v0=float(seq.ego_v[0]))]
    seq.others_s = [np.zeros_like(seq.ego_s)]
    seq.others_valid = [np.ones_like(seq.ego_s, dtype=bool)]
    follower = Scenario(base.scenario_id, 0, 7, seq, WORLD)
    traced = run_closed_loop(AlwaysStopPolicy(), [follower])
    tr = traced.traces[follower.scenario_id]
    gap = tr["s"] - 4.5 - tr["others_s"][0]
    assert traced.scenarios[0]["ended"] == "completed"
    assert gap.min() > 0.5 and tr["others_s"][0][-1] - tr["others_s"][0][-10] < 0.5  # it stopped too


# ----- metric definitions on hand-built drives --------------------------------------------------------------
def light(s_line, green_s=10.0, amber_s=0.0, red_s=10.0, phase_s=0.0, dark=False):
    return Intersection(s_line=s_line, skew=0.0, dark=dark, green_s=green_s, red_s=red_s, phase_s=phase_s,
                        cross_light=False, offset_decoy=None, amber_s=amber_s)


def trace(s, v, lights, expert_s=None, expert_v=None, others_s=None, others_v=None, a=None, start=0,
          failure=None, collisions=0, expert_others_s=None):
    n = len(s)
    others_s = np.full((0, n), np.nan) if others_s is None else np.asarray(others_s, float)
    others_v = np.zeros_like(others_s) if others_v is None else np.asarray(others_v, float)
    return DriveTrace(s=np.asarray(s, float), offset=np.zeros(n), v=np.asarray(v, float),
                      a=np.zeros(n) if a is None else np.asarray(a, float), kappa=np.zeros(n), others_s=others_s,
                      others_v=others_v, expert_s=np.asarray(s if expert_s is None else expert_s, float),
                      expert_v=np.asarray(v if expert_v is None else expert_v, float), start=start, lights=lights,
                      failure=failure, collisions=collisions,
                      expert_others_s=None if expert_others_s is None else np.asarray(expert_others_s, float))


def test_running_a_red_light_at_constant_speed():
    # Red from t = 0 for 100 s (phase_s puts the cycle in its red part); 10 m/s through a line at 50 m.
    red = light(50.0, green_s=5.0, red_s=100.0, phase_s=5.0)
    s = 10.0 * 0.1 * np.arange(100)
    m = drive_metrics(trace(s, np.full(100, 10.0), [red]))
    assert m["red_violation_rate"] == (1, 1) and m["events"]["red_light_violations"] == 1
    km = (s[-1] - s[0]) / 1000
    assert m["red_violations_per_100km"][0] == 1 and m["red_violations_per_100km"][1] == pytest.approx(km / 100)
    assert m["driving_score"][0] == pytest.approx(0.7)  # full route completion x 0.7


def test_a_red_too_late_to_stop_for_at_the_start_is_not_scored():
    # The run through a red of the test above, but with the light marked too late at the drive's start: no red
    # approach, no violation, no penalty; the other light (red too, 100 m on) still counts.
    red, later = light(50.0, green_s=5.0, red_s=100.0, phase_s=5.0), light(150.0, green_s=5.0, red_s=100.0, phase_s=5.0)
    s = 10.0 * 0.1 * np.arange(200)
    v = np.full(200, 10.0)
    drive = trace(s, v, [red, later])
    scored = drive_metrics(drive)
    assert scored["red_violation_rate"] == (2, 2) and scored["events"]["red_too_late_at_start"] == 0
    excused = drive_metrics(dataclasses.replace(drive, too_late_at_start=frozenset({0})))
    assert excused["red_violation_rate"] == (1, 1) and excused["events"]["red_too_late_at_start"] == 1
    assert excused["driving_score"][0] == pytest.approx(0.7)  # one violation's penalty, not two
    assert excused["red_violations_per_100km"][0] == 1


def test_which_reds_are_too_late_to_stop_for_at_the_start():
    # The log from the drive's start at step 16: 10 m before a line, red since long before, at 13 m/s, which
    # needs 8.45 m/s² to stop, more than the tracker's 8; the log drives through at that speed.
    red = light(20.0, green_s=5.0, red_s=100.0, phase_s=5.0)
    s, v = 10.0 + 1.3 * np.arange(40), np.full(40, 13.0)
    assert too_late_at_start([red], s, v, 16, decel_max=8.0) == frozenset({0})
    # 11 m before it (7.68 m/s² suffices) a drive can stop, although the log runs it: scored.
    assert too_late_at_start([red], s - 1.0, v, 16, decel_max=8.0) == frozenset()
    # The light turns green before the log reaches its line: no red to excuse.
    turning = light(20.0, green_s=5.0, red_s=100.0, phase_s=105.0 - 1.75)  # a 105 s cycle, green from t = 1.75 s
    assert turning.phase(1.6) == PHASE_RED and turning.phase(1.8) == PHASE_GREEN
    assert too_late_at_start([turning], s, v, 16, decel_max=8.0) == frozenset()
    # Amber at the start, red when the log crosses (a faster drive may still make it through before red); a
    # line already behind; a dark light.
    amber = light(20.0, green_s=5.0, amber_s=3.0, red_s=100.0, phase_s=6.0)
    assert amber.phase(1.6) == PHASE_AMBER and amber.phase(2.4) == PHASE_RED
    behind = light(9.0, green_s=5.0, red_s=100.0, phase_s=5.0)
    dark = light(20.0, dark=True)
    assert too_late_at_start([amber, behind, dark], s, v, 16, decel_max=8.0) == frozenset()


def test_the_expert_replay_is_not_charged_for_a_red_no_drive_can_stop_for():
    # World sequence 284, among the main job's 100 test scenarios: at step 16, where every drive starts, the
    # expert is 10.2 m before a line red for 7.4 s, at 13.7 m/s (9.2 m/s² to stop), and crosses at step 24.
    (case,) = scenarios(1, start=284)
    seq = case.seq
    crossing = int(np.argmax(seq.ego_s >= seq.intersections[0].s_line))
    assert seq.intersections[0].phase(crossing * DT) == PHASE_RED, "the world changed: pick another case"
    assert too_late_at_start(seq.intersections, seq.ego_s[16:], seq.ego_v[16:], 16, 8.0) == frozenset({0})
    (row,) = run_closed_loop(ExpertReplayPolicy(), [case]).scenarios
    assert row["red_too_late_at_start"] == 1 and row["red_light_violations"] == 0 and row["red_approaches"] == 0
    assert row["metrics"]["driving_score"][0] > 0.97


def test_leaving_the_road_per_km_driven_and_the_share_that_a_stall_wins():
    # 250 m at 10 m/s, then off the road: one exit over 0.25 km; the same distance completed: none over 0.25 km.
    s = np.linspace(0.0, 250.0, 251)
    left = drive_metrics(trace(s, np.full(251, 10.0), [], failure="off_road"))
    assert left["off_road_per_km"] == (1, pytest.approx(0.25)) and left["failure_rate"] == (1, 1.0)
    assert drive_metrics(trace(s, np.full(251, 10.0), []))["off_road_per_km"] == (0, pytest.approx(0.25))
    # An invalid plan ends the drive (failure_rate) but is not leaving the road.
    assert drive_metrics(trace(s, np.full(251, 10.0), [], failure="invalid_plan"))["off_road_per_km"][0] == 0
    # A stall: no distance, never off the road; it adds nothing to either side of the per-km ratio.
    parked = drive_metrics(trace(np.zeros(50), np.zeros(50), []))
    assert parked["off_road_per_km"] == (0, 0.0) and parked["failure_rate"] == (0, 1.0)
    rows = [left, parked, parked, parked]
    summary = summarize_drives(rows)
    assert summary["failure_rate"]["value"] == pytest.approx(0.25)  # the share is diluted by the stalls
    assert summary["off_road_per_km"]["value"] == pytest.approx(4.0)  # the rate is not: 1 exit / 0.25 km


def test_rows_written_before_off_road_per_km_get_it_from_their_events():
    from redlight.closed_loop.metrics import row_metrics
    from redlight.report.closed_loop import summary_of

    cases = scenarios(6)
    expert = ExpertReplayPolicy()

    def swerve(batch):
        plan = expert(batch)
        for row, sid in enumerate(batch["sequence_id"]):
            if sid.endswith(("000002", "000004")):
                plan[row, :, 1] += 0.2 * np.arange(1, plan.shape[1] + 1)
        return torch.from_numpy(plan)

    result = run_closed_loop(swerve, cases)
    assert sum(r["ended"] == "off_road" for r in result.scenarios) == 2
    stored = json.loads(json.dumps({"summary": result.summary, "scenarios": result.scenarios,
                                    "config": result.config}))
    old = json.loads(json.dumps(stored))
    del old["summary"]["off_road_per_km"]
    for row in old["scenarios"]:
        del row["metrics"]["off_road_per_km"]
    for new_row, old_row in zip(stored["scenarios"], old["scenarios"]):
        assert row_metrics(old_row)["off_road_per_km"] == tuple(new_row["metrics"]["off_road_per_km"])
    assert summary_of(old)["off_road_per_km"] == stored["summary"]["off_road_per_km"]  # the same bootstrap too
    assert summary_of(stored) == stored["summary"]


def test_stopping_distance_error_and_green_launch_delay():
    # Red until t = 3 s, then green. The ego rests 2 m before the line, the expert 3 m; the ego launches
    # and passes 1 m/s 1.2 s after green (its speed ramps 0.5 m/s per step from 0.8 s after green).
    inter = light(50.0, green_s=20.0, red_s=3.0, phase_s=20.0)
    n = 80
    v = np.zeros(n)
    v[:10] = np.linspace(4.5, 0.5, 10)  # it rolls to a stop at step 10, 2 m before the line
    v[38:] = np.minimum(0.5 * np.arange(1, n - 38 + 1), 10.0)
    s = np.concatenate([[0.0], np.cumsum(v[:-1] * 0.1)])
    s += 48.0 - s[10]
    expert_s = s - 1.0
    m = drive_metrics(trace(s, v, [inter], expert_s=expert_s, expert_v=v))
    assert m["stop_distance_error_m"] == (pytest.approx(1.0), 1)
    # A scenario that starts at rest: ego and expert share the logged state, so no stop of the policy's is
    # measured (before, it scored exactly 0 whatever the policy did).
    rest_start = drive_metrics(trace(s[10:], v[10:], [inter], expert_s=expert_s[10:], expert_v=v[10:], start=10))
    assert rest_start["stop_distance_error_m"] == (0.0, 0)
    launch, count = m["green_launch_delay_s"]
    first_fast = int(np.nonzero(v[30:] >= 1.0)[0][0])
    assert m["red_wait_launch_share"] == (1, 1) and m["red_creep_violations"] == (0, 1)
    assert count == 1 and launch == pytest.approx(first_fast * 0.1)
    assert m["red_violation_rate"] == (0, 1)  # it waited at red: a red approach without a violation


def test_false_stop_at_a_long_green_and_a_stop_for_nothing():
    green = light(30.0, green_s=100.0, red_s=10.0, phase_s=10.0)  # green for 90 s from t = 0
    n = 60
    v = np.zeros(n)
    s = np.full(n, 10.0)  # at rest 20 m before a green line for 6 s
    m = drive_metrics(trace(s, v, [green], expert_s=np.linspace(10, 70, n), expert_v=np.full(n, 10.0)))
    assert m["false_stop_rate_at_green"] == (1, 1) and m["false_stops"] == (1, 1.0)
    nothing = drive_metrics(trace(s, v, [], expert_s=np.linspace(10, 70, n)))
    assert nothing["false_stops"] == (1, 1.0) and nothing["false_stop_rate_at_green"] == (0, 0)
    # Behind a stopped lead 8 m ahead it is not a false stop.
    lead = drive_metrics(trace(s, v, [green], others_s=[np.full(n, 22.5)]))
    assert lead["false_stops"] == (0, 1.0)


def test_time_to_collision_collision_and_route_completion():
    n = 20
    s = 10.0 * 0.1 * np.arange(n)
    lead_front = 4.5 + 10.0 + 5.0 * 0.1 * np.arange(n)  # 10 m ahead, closing at 5 m/s
    m = drive_metrics(trace(s, np.full(n, 10.0), [], others_s=[lead_front], others_v=[np.full(n, 5.0)],
                            expert_s=np.linspace(0, 99.0, 40), collisions=1))
    assert m["min_ttc_s"][0] == pytest.approx((10.0 - 5.0 * 0.1 * (n - 1)) / 5.0) and m["min_ttc_s"][1] == 1.0
    assert m["collision_rate"] == (1, 1.0)
    completion = (s[-1] + 1.0) / (99.0 + 1.0)
    assert m["route_completion"][0] == pytest.approx(completion)
    assert m["driving_score"][0] == pytest.approx(completion * 0.6)


def test_leads_replay_their_log_with_a_cut_in_ahead_of_them():
    # The log's IDM lead follows no other vehicle; in closed loop it must not follow the cut-in car either
    # (before, it did, and its drive left its log).
    # The sequences whose lead diverged from its log with the ego replaying it (5 of 2,000; 3 here).
    cases = [scenarios(1, start=index)[0] for index in (20, 539, 720)]
    assert all({a.kind for a in sc.seq.agents} == {"idm", "cut_in"} for sc in cases)
    result = run_closed_loop(ExpertReplayPolicy(), cases)
    for sc in cases:
        tr = result.traces[sc.scenario_id]
        j = next(i for i, a in enumerate(sc.seq.agents) if a.kind == "idm")
        np.testing.assert_allclose(tr["others_s"][j], sc.seq.others_s[j][tr["step"]], atol=1e-9)


def test_a_collision_is_counted_and_the_drive_goes_on():
    # Constant velocity into a lead that brakes: the drive collides, keeps going to the end of its window, and
    # the score takes the collision penalty once per collision (CARLA's leaderboard: no route truncation).
    result = run_closed_loop(ConstantVelocityPolicy(), scenarios(60), ClosedLoopConfig(lateral="lane"))
    hit = [r for r in result.scenarios if r["collisions"] > 0]
    assert hit, "constant velocity collides somewhere in 60 scenarios"
    for row in hit:
        assert row["ended"] != "collision"
        score, _ = row["metrics"]["driving_score"]
        completion, _ = row["metrics"]["route_completion"]
        assert score == pytest.approx(completion * 0.7 ** row["red_light_violations"] * 0.6 ** row["collisions"])
    assert result.summary["collision_rate"]["value"] == pytest.approx(len(hit) / 60)


def test_a_creep_over_a_red_line_after_resting_and_the_share_of_waits_that_launch():
    # Red for 100 s. The ego rolls to rest 2 m before the line, waits 3 s, then creeps over at 0.5 m/s.
    red = light(50.0, green_s=5.0, red_s=100.0, phase_s=5.0)
    n = 120
    v = np.zeros(n)
    v[:10] = np.linspace(4.5, 0.5, 10)
    v[40:] = 0.5
    s = np.concatenate([[0.0], np.cumsum(v[:-1] * 0.1)])
    s += 48.0 - s[10]
    m = drive_metrics(trace(s, v, [red]))
    assert m["red_violation_rate"] == (1, 1) and m["red_creep_violations"] == (1, 1)
    assert m["red_wait_launch_share"] == (0, 0)  # the light never turned green: neither a launch nor a stall
    # Running the red at speed is a violation but no creep (it never rested before the line).
    fast = drive_metrics(trace(10.0 * 0.1 * np.arange(100), np.full(100, 10.0), [red]))
    assert fast["red_violation_rate"] == (1, 1) and fast["red_creep_violations"] == (0, 0)
    # A wait whose light turns green and that never moves is a stall: no violation, no launch.
    turns = light(50.0, green_s=20.0, red_s=3.0, phase_s=20.0)
    stall = drive_metrics(trace(s[:40], v[:40], [turns], expert_s=s[:40] + 5.0))
    assert stall["red_violation_rate"] == (0, 1) and stall["red_wait_launch_share"] == (0, 1)


def test_false_stops_at_green_count_approaches_so_the_rate_never_exceeds_one():
    green = light(40.0, green_s=100.0, red_s=10.0, phase_s=10.0)
    n = 120
    v = np.zeros(n)
    v[30:40] = 1.0  # two stops (3 s and 8 s) before the same green line, 30 m and 29 m before it
    s = 10.0 + np.concatenate([[0.0], np.cumsum(v[:-1] * 0.1)])
    m = drive_metrics(trace(s, v, [green], expert_s=np.linspace(10, 90, n), expert_v=np.full(n, 8.0)))
    assert m["false_stops"] == (2, 1.0)
    assert m["false_stop_rate_at_green"] == (1, 1)  # before: (2, 1), a rate of 2


def test_the_experts_launch_delay_counts_only_waits_first_in_line_like_the_egos():
    # Red until 3 s, then green; the expert waits 2 m before the line behind nothing, or behind a logged car.
    inter = light(50.0, green_s=20.0, red_s=3.0, phase_s=20.0)
    n = 80
    v = np.zeros(n)
    v[38:] = np.minimum(0.5 * np.arange(1, n - 38 + 1), 10.0)
    s = 48.0 + np.concatenate([[0.0], np.cumsum(v[:-1] * 0.1)])
    alone = drive_metrics(trace(s, v, [inter]))
    assert alone["expert_green_launch_delay_s"][1] == 1
    queued = drive_metrics(trace(s, v, [inter], expert_others_s=[s + 4.5 + 3.0]))  # a car's rear 3 m ahead
    assert queued["expert_green_launch_delay_s"][1] == 0


def test_ratio_intervals_known_answer_and_the_metric_matches_its_functional_twin():
    point, low, high = ratio_intervals(torch.tensor([[1.0], [3.0]]), torch.tensor([[1.0], [1.0]]),
                                       BootstrapConfig(resamples=200))
    assert float(point[0]) == 2.0 and 1.0 <= float(low[0]) <= 2.0 <= float(high[0]) <= 3.0
    rows = [{k: tuple(v) for k, v in r["metrics"].items()}
            for r in run_closed_loop(ExpertReplayPolicy(), scenarios(4)).scenarios]
    from redlight.closed_loop.metrics import ClosedLoopMetric

    metric = ClosedLoopMetric()
    metric.update(rows[:2])
    metric.update(rows[2:])
    assert same(metric.compute(), summarize_drives(rows))


def test_unknown_split_and_scenario_ids_are_named(tiny_dataset):
    from redlight.closed_loop.scenario import load_scenarios
    from redlight.errors import ConfigKeyError

    with pytest.raises(ConfigKeyError, match="'nope'"):
        load_scenarios(tiny_dataset, "nope")
    with pytest.raises(ConfigKeyError, match="synth-7-999999"):
        load_scenarios(tiny_dataset, "test", ids=["synth-7-999999"])
    loaded = load_scenarios(tiny_dataset, "test", 2)
    assert len(loaded) == 2 and all(sc.scenario_id.startswith("synth-7-") for sc in loaded)


# ----- the command -----------------------------------------------------------------------------------------
def write_checkpoint(path, vision: bool = True):
    import lightning as L

    from redlight.model.encoders import VisionConfig
    from redlight.model.vla import VLAConfig
    from redlight.module import RedLightModule

    torch.manual_seed(0)
    module = RedLightModule(vla=VLAConfig(vision=VisionConfig(enabled=vision)))
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
                "pytorch-lightning_version": L.__version__}, path)
    return path


def write_config(path, data, wandb: bool = True):
    import yaml

    trainer = {"logger": {"class_path": "redlight.loggers.RedLightWandbLogger",
                          "init_args": {"project": "redlight", "save_dir": str(path.parent)}}} if wandb else {}
    path.write_text(yaml.safe_dump({"trainer": trainer, "ckpt_path": None, "data": {
        "class_path": "redlight.data.datamodule.DrivingDataModule", "init_args": {"path": str(data)}}}))
    return path


@pytest.mark.slow
def test_the_command_drives_a_checkpoint_and_logs_a_wandb_table(tiny_dataset, tmp_path, capsys):
    from redlight.commands import run_project_verb
    from redlight.report.wandb_offline import logged_keys, run_config

    ckpt = write_checkpoint(tmp_path / "model.ckpt")
    config = write_config(tmp_path / "config.yaml", tiny_dataset)
    out = tmp_path / "cl"
    assert run_project_verb(["closed-loop", "--config", str(config), "--ckpt_path", str(ckpt), "--scenarios", "3",
                             "--out", str(out), "--resamples", "50"]) == 0
    result = json.loads((out / "closed_loop.json").read_text())
    assert result["summary"]["scenarios"]["value"] == 3 and len(result["scenarios"]) == 3
    assert result["config"]["lateral"] == "policy" and result["world"]["render_images"] is True
    with np.load(out / "closed_loop_traces.npz") as traces:
        assert any(k.endswith("/xy") for k in traces.files)
    (run_dir,) = (out / "wandb").glob("offline-run-*")
    assert "closed_loop/table" in logged_keys(run_dir) and "closed_loop/driving_score" in logged_keys(run_dir)
    assert run_config(run_dir)["job_type"] == "closed-loop"
    assert "driving score" in capsys.readouterr().out


def test_the_command_names_bad_input(tiny_dataset, tiny_camera_less_dataset, tmp_path, capsys):
    from redlight.commands import run_project_verb

    ckpt = write_checkpoint(tmp_path / "model.ckpt")
    config = write_config(tmp_path / "config.yaml", tiny_dataset, wandb=False)
    base = ["closed-loop", "--config", str(config), "--ckpt_path", str(ckpt), "--out", str(tmp_path / "o")]
    assert run_project_verb([*base, "--split", "nope"]) == 2
    assert "unknown split 'nope'" in capsys.readouterr().err
    assert run_project_verb([*base, "--ids", "synth-7-999999"]) == 2
    assert "synth-7-999999" in capsys.readouterr().err
    blind_world = write_config(tmp_path / "nocam.yaml", tiny_camera_less_dataset, wandb=False)
    assert run_project_verb(["closed-loop", "--config", str(blind_world), "--ckpt_path", str(ckpt)]) == 2
    assert "model.vla.vision.enabled" in capsys.readouterr().err
    assert run_project_verb([*base[:3], "--ckpt_path", str(tmp_path / "missing.ckpt")]) == 2
    assert "missing.ckpt" in capsys.readouterr().err
    # A camera-less policy (the blind bound) drives a world that renders: its frames are not rendered.
    blind = write_checkpoint(tmp_path / "blind.ckpt", vision=False)
    assert run_project_verb(["closed-loop", "--config", str(config), "--ckpt_path", str(blind), "--scenarios", "1",
                             "--out", str(tmp_path / "b"), "--resamples", "20"]) == 0


def test_wandb_logging_follows_the_run_configs_logger(tmp_path):
    import yaml

    from redlight.closed_loop.command import wandb_settings

    def config(name, logger):
        path = tmp_path / name
        path.write_text(yaml.safe_dump({"trainer": {"logger": logger}}))
        return str(path)

    wandb = config("w.yaml", {"class_path": "redlight.loggers.RedLightWandbLogger", "init_args": {"project": "p"}})
    csv = config("c.yaml", {"class_path": "lightning.pytorch.loggers.CSVLogger", "init_args": {"save_dir": "x"}})
    assert wandb_settings([wandb]) == {"project": "p"}
    assert wandb_settings([csv]) is None and wandb_settings([wandb, csv]) is None  # the last config wins
    assert wandb_settings([wandb, config("off.yaml", False)]) is None


def test_real_logs_and_other_world_versions_are_refused(tiny_dataset, tmp_path):
    from redlight.closed_loop.scenario import load_scenarios

    manifest = json.loads((tiny_dataset / "manifest.json").read_text())
    for name, change in (("real", {"name": "scenarionet"}), ("old", {"world_version": 2})):
        folder = tmp_path / name
        folder.mkdir()
        generator = {**manifest["generator"], **change}
        (folder / "manifest.json").write_text(json.dumps({**manifest, "generator": generator}))
        with pytest.raises(ConfigError, match="synthetic-world dataset" if name == "real" else "world version 2"):
            load_scenarios(folder, "test")


def test_a_wait_that_sits_through_green_and_creeps_on_the_next_red_is_no_launch():
    # Red until 3 s, green 3-7 s, red 7-17 s, green again from 17 s. The ego rests 2 m before the line through
    # the red and the whole green, creeps over on the next red and drives off: a creep, not a launch (before,
    # its speed in the green from 17 s counted as one).
    inter = light(50.0, green_s=4.0, red_s=10.0, phase_s=11.0)
    assert [inter.phase(t) for t in (2.9, 3.0, 6.9, 7.0, 16.9, 17.0)] == [2, 0, 0, 2, 2, 0]
    n = 200
    v = np.zeros(n)
    v[:10] = np.linspace(4.5, 0.5, 10)
    v[80:] = np.minimum(0.05 * np.arange(1, n - 80 + 1), 6.0)  # moves from 8 s, during the second red
    s = np.concatenate([[0.0], np.cumsum(v[:-1] * 0.1)])
    s += 48.0 - s[10]
    phases = [inter.phase(k * 0.1) for k in range(n)]
    crossing = int(np.nonzero(s >= 50.0)[0][0])
    assert phases[crossing] == 2 and v[170] >= 1.0  # it crosses on red, and is moving in the green from 17 s
    m = drive_metrics(trace(s, v, [inter]))
    assert m["red_creep_violations"][0] >= 1 and m["red_wait_launch_share"] == (0, 1)
