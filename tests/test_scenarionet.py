"""The ScenarioNet adapter: hand-built fixtures in both state encodings, bad files, and (when the shared
real WOMD scenarios are present) the reconstruction checks and a camera-less run end to end."""

import math
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from redlight.data.ego_reference import centre_to_rear_axle
from redlight.data.ego_track import TrackConditioning, condition_track
from redlight.data.log_frames import split_logs
from redlight.data.scenarionet import ScenarioError, convert_directory, convert_scenario, load_scenario
from redlight.data.schema import TL_GREEN, TL_NONE, TL_RED, validate_sample
from redlight.data.split import SplitData

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "scenarionet-womd"
ROOT = Path(__file__).resolve().parents[1]


def fixture(speeds, stop_x=120.0, states=None, encoding="int", lane_turns=False, steps=91, x_start=0.0):
    """An ego driving along a straight lane (id 7) toward a light (lane 7) whose stop line is at stop_x."""
    v = np.full(steps, speeds) if np.isscalar(speeds) else np.asarray(speeds, dtype=float)
    x = x_start + np.concatenate([[0.0], np.cumsum(v[:-1] * 0.1)])
    pos = np.stack([x, np.zeros(steps), np.zeros(steps)], -1).astype(np.float32)
    lane = np.stack([np.arange(-50, 400, 2.0), np.zeros(225)], -1)
    if lane_turns:  # the lane bends left by 90 deg at x = 150
        bend = lane[:, 0] > 150
        lane[bend] = np.stack([np.full(bend.sum(), 150.0), lane[bend, 0] - 150], -1)
    states = ["go"] * steps if states is None else states
    names = {"stop": ("LANE_STATE_STOP", 4), "go": ("LANE_STATE_GO", 6), "arrow_stop": ("LANE_STATE_ARROW_STOP", 1),
             "unknown": ("LANE_STATE_UNKNOWN", 0)}
    if encoding == "int":
        light = {"type": "TRAFFIC_LIGHT", "state": {"object_state": np.array([names[s][1] for s in states]),
                                                    "lane": np.full(steps, 7),
                                                    "stop_point": np.tile([stop_x, 0.0, 0.0], (steps, 1))}}
    else:
        light = {"type": "TRAFFIC_LIGHT", "lane": 7, "stop_point": np.array([stop_x, 0.0, 0.0]),
                 "state": {"object_state": np.array([names[s][0] for s in states], dtype=object)}}
    return {
        "id": f"fixture-{encoding}", "version": "test",
        "tracks": {"ego": {"type": "VEHICLE", "state": {
            "position": pos, "heading": np.zeros(steps, np.float32),
            "velocity": np.stack([v, np.zeros(steps)], -1).astype(np.float32), "valid": np.ones(steps, bool)}}},
        "dynamic_map_states": {"l1": light},
        "map_features": {"7": {"type": "LANE_SURFACE_STREET", "polyline": lane, "exit_lanes": []}},
        "metadata": {"sdc_id": "ego", "ts": np.arange(steps) * 0.1, "dataset": "fixture"},
    }


@pytest.mark.parametrize("encoding", ["int", "str"])
def test_both_state_encodings_give_the_same_targets(encoding):
    samples = convert_scenario(fixture(10.0, stop_x=60.0, states=["stop"] * 40 + ["go"] * 51, encoding=encoding),
                               "f.pkl")
    for s in samples:
        validate_sample(s)
    first = samples[0]  # t0 = 17: ego at x = 17 m, the line at 60 m (43 m ahead: beyond the 40 m cap)
    assert first["tl_state"] == TL_RED and first["tl_ego_relevant_raw"]
    assert first["stop_line_present"] and first["stop_line_rho"] == pytest.approx(43.0, abs=1e-3)
    assert np.allclose(first["stop_line_sincos"], [0.0, 1.0], atol=1e-6)
    later = [s for s in samples if s["sample_id"].endswith("t047")][0]  # 13 m before the line, now green
    assert later["tl_state"] == TL_GREEN and later["stop_line_rho"] == pytest.approx(13.0, abs=1e-3)


def test_kinematics_reconstruct_the_log():
    speeds = np.concatenate([np.full(40, 12.0), np.linspace(12, 2, 51)])
    sample = convert_scenario(fixture(speeds), "f.pkl")[0]
    n = int(sample["future_mask"].sum())
    assert n == 50
    assert sample["v0"] == pytest.approx(12.0) and sample["ego_history"][-1, 2] == pytest.approx(0.0)
    x = np.concatenate([[0.0], np.cumsum(speeds[:-1] * 0.1)])
    assert np.allclose(np.cumsum(sample["future_delta"][:, 0]), x[18:68] - x[17], atol=1e-4)


def test_an_arrow_governs_the_lane_it_is_on():
    """An arrow on a lane of the route applies whether or not the route turns there (the lane says which way
    the ego goes); py123d reads WOMD's arrows as plain colours, so both adapters agree."""
    straight = convert_scenario(fixture(10.0, stop_x=40.0, states=["arrow_stop"] * 91), "f.pkl")[0]
    turning = convert_scenario(fixture(10.0, stop_x=140.0, states=["arrow_stop"] * 91, lane_turns=True,
                                       x_start=110.0), "f.pkl")[0]
    assert straight["tl_state"] == TL_RED and turning["tl_state"] == TL_RED
    elsewhere = fixture(10.0, stop_x=40.0, states=["arrow_stop"] * 91)
    elsewhere["dynamic_map_states"]["l1"]["state"]["lane"] = np.full(91, 8)  # a lane the map lacks: off the route
    off = convert_scenario(elsewhere, "f.pkl")[0]
    assert off["tl_state"] == TL_NONE and off["tl_any_raw"] and not off["tl_ego_relevant_raw"]


def test_route_does_not_leak_speed():
    # Same place at t0 (x = 100 m), very different speeds: identical route and goal.
    slow = convert_scenario(fixture(5.0, x_start=100 - 17 * 0.5), "f.pkl")[0]
    fast = convert_scenario(fixture(15.0, x_start=100 - 17 * 1.5), "f.pkl")[0]
    assert np.allclose(slow["route"], fast["route"], atol=1e-4) and np.allclose(slow["goal"], fast["goal"], atol=1e-4)
    assert np.allclose(np.diff(slow["route"][:, 0]), 5.0, atol=1e-4)


def test_bad_files_are_named_and_short_scenarios_are_counted(tmp_path):
    (tmp_path / "garbage.pkl").write_bytes(b"not a pickle at all")
    with pytest.raises(ScenarioError, match="garbage.pkl: not a readable pickle"):
        load_scenario(tmp_path / "garbage.pkl")
    (tmp_path / "foreign.pkl").write_bytes(pickle.dumps([1, 2, 3]))
    with pytest.raises(ScenarioError, match="foreign.pkl: not a ScenarioNet scenario"):
        load_scenario(tmp_path / "foreign.pkl")
    src = tmp_path / "src"
    src.mkdir()
    for i in range(3):
        (src / f"ok{i}.pkl").write_bytes(pickle.dumps(fixture(10.0)))
    (src / "short.pkl").write_bytes(pickle.dumps(fixture(10.0, steps=12)))
    (src / "dataset_summary.pkl").write_bytes(pickle.dumps({"index": "of a ScenarioNet database"}))
    summary = convert_directory(src, tmp_path / "out")
    assert summary["skipped_too_short"] == 1 and summary["skipped_files"] == ["short.pkl"]
    # Splits are decided from the sorted files before any converts (ok0 ok1 ok2 short: val is short.pkl), so
    # the short scenario's split is left empty.
    assert split_logs(4, 0, 0.2, 0.2) == {"val": [3], "test": [1], "train": [0, 2]}
    assert set(summary["frames"]) == {"train", "test"}
    assert not SplitData(tmp_path / "out", "train").has_images


needs_real = pytest.mark.skipif(not REAL.is_dir(), reason=f"shared WOMD scenarios not present at {REAL}")


@needs_real
def test_real_scenarios_reconstruct_speed_and_position():
    speed_err, pos_err = [], []
    for path in sorted(REAL.glob("*.pkl")):
        scenario = load_scenario(path)
        track = scenario["tracks"][scenario["metadata"]["sdc_id"]]["state"]
        # The reference is the logged track on the exact 0.1 s grid (one file's stamps stray by 18 ms).
        # The samples are at the rear axle, 1.461 m behind the logged box centre (py123d's WOMD vehicle).
        heading = np.asarray(track["heading"], dtype=np.float64).reshape(-1)
        rear = centre_to_rear_axle(np.asarray(track["position"], dtype=np.float64)[:, :2], heading, 1.461)
        pos, heading, _, _ = condition_track(np.asarray(scenario["metadata"]["ts"], dtype=np.float64), rear, heading,
                                             np.asarray(track["valid"], dtype=bool).reshape(-1),
                                             TrackConditioning(smooth="none"))
        vel = np.gradient(pos, 0.1, axis=0)
        samples = convert_scenario(scenario, str(path))
        assert samples, path
        for s in samples:
            validate_sample(s)
            t0, n = int(s["sample_id"].rsplit("-t", 1)[1]), int(s["future_mask"].sum())
            speed = np.linalg.norm(s["future_delta"][:n], axis=1) / 0.1
            logged = np.linalg.norm(vel[t0 + 1 : t0 + n + 1], axis=1)
            speed_err.append(speed - logged)
            c, si = math.cos(heading[t0]), math.sin(heading[t0])
            p = np.cumsum(s["future_delta"][:n].astype(np.float64), axis=0)
            world = pos[t0] + np.stack([p[:, 0] * c - p[:, 1] * si, p[:, 0] * si + p[:, 1] * c], 1)
            pos_err.append(np.linalg.norm(world - pos[t0 + 1 : t0 + n + 1], axis=1))
    rmse = float(np.sqrt(np.mean(np.concatenate(speed_err) ** 2)))
    assert rmse < 0.3, rmse
    assert float(np.concatenate(pos_err).max()) < 0.05


@needs_real
@pytest.mark.slow
def test_real_logs_camera_less_end_to_end(tmp_path):
    redlight = [sys.executable, "-m", "redlight"]

    def run(*args):
        result = subprocess.run([*redlight, *args], capture_output=True, text=True, timeout=600, cwd=tmp_path)
        assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
        return result.stdout

    data = tmp_path / "womd"
    run("data", "convert-scenarionet", "--src", str(REAL), "--out", str(data))
    stats = run("data", "stats", str(data))
    assert "Table 1" in stats and "Trigger coverage" in stats and "ego_relevant_tl_raw" in stats
    cfg = ["--config", str(ROOT / "experiments/base.yaml"), "--config", str(ROOT / "experiments/model/tiny.yaml"),
           "--config", str(ROOT / "experiments/full.yaml"), "--model.vla.vision.enabled=false",
           "--data=redlight.data.datamodule.DrivingDataModule", f"--data.path={data}", "--data.batch_size=4",
           "--data.num_workers=0", "--trainer.max_steps=3", "--trainer.val_check_interval=3",
           f"--trainer.default_root_dir={tmp_path / 'run'}", f"--trainer.logger.init_args.save_dir={tmp_path / 'run'}",
           "--trainer.enable_progress_bar=false"]
    run("fit", *cfg)
    ckpt = tmp_path / "run" / "checkpoints" / "last.ckpt"
    run("test", *cfg, f"--ckpt_path={ckpt}", f"--model.metrics_path={tmp_path / 'metrics.json'}")
    run("predict", *cfg, f"--ckpt_path={ckpt}")
    predictions = tmp_path / "run" / "predictions.npz"
    out = run("evaluate", "--data", str(data), "--split", "test", "--predictions", str(predictions))
    assert "Rule compliance" in out and "Aux agreement" in out and "Scenario-bucketed" in out
    assert "(n=0)" in out  # metrics with no eligible frame say so


def _fork_scenario(take_left: bool, steps=150):
    """Lane 1 runs along x to x = 100 m and forks: lane 2 goes straight on, lane 3 bends left to +y. The ego
    (10 m/s, 149 m in all) follows lane 2 or lane 3 past the fork."""
    straight = np.stack([np.arange(0.0, 101.0, 1.0), np.zeros(101)], -1)
    ahead = np.stack([np.arange(100.0, 301.0, 1.0), np.zeros(201)], -1)
    angles = np.linspace(0, math.pi / 2, 40)
    bend = np.stack([100.0 + 30.0 * np.sin(angles), 30.0 - 30.0 * np.cos(angles)], -1)
    left = np.concatenate([bend, np.stack([np.full(60, 130.0), 30.0 + np.arange(1, 61) * 2.0], -1)])
    path = np.concatenate([straight, left if take_left else ahead])
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    travel = 10.0 * 0.1 * np.arange(steps)
    xy = np.stack([np.interp(travel, s, path[:, 0]), np.interp(travel, s, path[:, 1])], -1)
    heading = np.unwrap(np.arctan2(np.gradient(xy[:, 1]), np.gradient(xy[:, 0])))
    vel = np.stack([10 * np.cos(heading), 10 * np.sin(heading)], -1)
    return {"id": f"fork-{take_left}", "tracks": {"ego": {"type": "VEHICLE", "state": {
        "position": np.concatenate([xy, np.zeros((steps, 1))], 1), "heading": heading, "velocity": vel,
        "valid": np.ones(steps, bool)}}}, "dynamic_map_states": {},
        "map_features": {"1": {"type": "LANE_SURFACE_STREET", "polyline": straight, "exit_lanes": ["2", "3"]},
                         "2": {"type": "LANE_SURFACE_STREET", "polyline": ahead, "exit_lanes": []},
                         "3": {"type": "LANE_SURFACE_STREET", "polyline": left, "exit_lanes": []}},
        "metadata": {"sdc_id": "ego", "ts": np.arange(steps) * 0.1, "dataset": "fork"}}


@pytest.mark.parametrize("take_left", [True, False])
def test_the_route_takes_the_fork_the_logged_trajectory_enters(take_left):
    first = convert_scenario(_fork_scenario(take_left), "fork.pkl")[0]  # t0 = 17: the ego at x = 17 m
    end = first["route"][-1]  # 95 m along the route from the ego: past the fork at 100 m - 17 m = 83 m ahead
    if take_left:
        # 83 m to the fork, then 12 m along the 30 m-radius bend: angle 12/30 rad.
        angle = 12.0 / 30.0
        assert end == pytest.approx([100.0 + 30.0 * math.sin(angle) - 17.0, 30.0 * (1 - math.cos(angle))], abs=0.05)
    else:
        assert abs(end[1]) < 1e-3 and end[0] == pytest.approx(95.0, abs=1e-3)


def test_a_log_that_never_reaches_the_fork_keeps_the_straightest_exit():
    first = convert_scenario(_fork_scenario(take_left=True, steps=91), "short.pkl")[0]  # 90 m: short of it
    assert abs(first["route"][-1][1]) < 1e-3


def test_without_a_lane_the_route_is_the_driven_path_extended_to_95_m():
    scenario = _fork_scenario(take_left=False, steps=91)
    scenario["map_features"] = {}  # no lane to match
    first = convert_scenario(scenario, "nolane.pkl")[0]
    # The ego drives straight along x for the whole scenario (90 m from x = 0): from t0 (x = 16 m) the path
    # covers 74 m, then it is extended straight along its last heading: points every 5 m up to 95 m.
    assert np.allclose(first["route"][:, 1], 0.0, atol=1e-4)
    assert np.allclose(first["route"][:, 0], 5.0 * np.arange(20), atol=1e-3)
    assert np.allclose(first["goal"], [100.0, 0.0], atol=1e-3)
