"""Real logs v2: ego tracks that survive timestamp jitter, every light encoding, and the data-quality report.

The jittered fixtures are synthetic-world ego tracks (clean by construction) sampled a few milliseconds off
their 0.1 s stamps, as nuScenes-style sources are; the expected trigger rates are the clean tracks' own."""

import math
import pickle
from pathlib import Path

import numpy as np
import pytest

from redlight.data.ego_track import TrackConditioning, condition_track, repair_timestamps
from redlight.data.quality import as_tensors, noisy_trigger_warnings, trigger_rates
from redlight.data.scenarionet import convert_directory, convert_scenario, load_scenario
from redlight.data.schema import TL_GREEN, TL_NONE, TL_RED, validate_sample
from redlight.data.synthetic.world import WorldConfig, ego_velocity_vectors, simulate_sequence

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "scenarionet-womd"
needs_real = pytest.mark.skipif(not REAL.is_dir(), reason=f"{REAL} is not present (real WOMD scenarios)")


def world_scenario(index, jitter_s=0.0, true_stamps=False, seed=11, dataset="fixture", lights=None):
    """A ScenarioNet scenario of synthetic ego track ``index``: a lane along its road, no other agents.

    ``jitter_s`` samples each pose (and velocity) that many seconds (std) off its nominal 0.1 s time;
    ``true_stamps`` writes those actual times into ``metadata.ts`` instead of the nominal grid."""
    seq = simulate_sequence(seed, index, WorldConfig(render_images=False))
    steps = len(seq.ego_s)
    rng = np.random.default_rng([seed, index, 99])
    offsets = np.clip(rng.normal(0.0, jitter_s, steps), -3 * jitter_s, 3 * jitter_s) if jitter_s else np.zeros(steps)
    actual = np.clip(np.arange(steps) + offsets / 0.1, 0, steps - 1)  # fractional step of each capture
    s = np.interp(actual, np.arange(steps), seq.ego_s)
    xy, heading, _ = seq.road.at(s)
    vel = ego_velocity_vectors(seq, np.arange(steps))
    vel = np.stack([np.interp(actual, np.arange(steps), vel[:, k]) for k in range(2)], -1)
    lane, _, _ = seq.road.at(np.arange(0.0, seq.ego_s[-1] + 150.0, 2.0))
    ts = actual * 0.1 if true_stamps else np.arange(steps) * 0.1
    return {"id": f"{dataset}-{index}", "version": "test",
            "tracks": {"ego": {"type": "VEHICLE", "state": {
                "position": np.concatenate([xy, np.zeros((steps, 1))], 1).astype(np.float32),
                "heading": heading.astype(np.float32), "velocity": vel.astype(np.float32),
                "valid": np.ones(steps, bool)}}},
            "dynamic_map_states": lights or {},
            "map_features": {"1": {"type": "LANE_SURFACE_STREET", "polyline": lane, "exit_lanes": []}},
            "metadata": {"sdc_id": "ego", "ts": ts, "dataset": dataset}}


INDICES = range(30)


def rates_of(samples):
    return trigger_rates(as_tensors(samples))


@pytest.fixture(scope="module")
def clean():
    samples = [s for i in INDICES for s in convert_scenario(world_scenario(i), "c", conditioning=TrackConditioning(
        smooth="none"))]
    return samples, rates_of(samples)


@pytest.mark.parametrize("true_stamps", [False, True], ids=["nominal_stamps", "true_stamps"])
def test_jittered_tracks_come_back_to_the_clean_trigger_rates(clean, true_stamps):
    clean_samples, clean_rates = clean
    jittered = [world_scenario(i, jitter_s=0.015, true_stamps=true_stamps) for i in INDICES]
    raw = [s for sc in jittered for s in convert_scenario(sc, "j", conditioning=TrackConditioning(smooth="none"))]
    fixed = [s for sc in jittered for s in convert_scenario(sc, "j")]  # --smooth auto
    raw_rates, fixed_rates = rates_of(raw), rates_of(fixed)
    n = len(clean_samples)
    assert n - len(INDICES) <= len(fixed) <= n  # a resampled grid may end a step earlier: a frame per sequence
    if not true_stamps:  # untreated, the jitter reads as behaviour (main's failure)
        assert raw_rates["accl/hard_accel"] > 0.3 and raw_rates["dccl/hard_brake"] > 0.3
    for name in ("dccl/sustained_decel", "dccl/hard_brake", "dccl/general_slowing", "accl/launch_from_rest",
                 "accl/hard_accel", "accl/speed_up"):
        c, f = clean_rates[name] * n, fixed_rates[name] * n  # frame counts; one frame of slack at zero
        assert f <= 1.5 * c + 1 and f >= c / 1.5 - 1, (name, c, f)
    # Positions after conditioning stay within 0.1 m RMS of the clean ones (both on the 0.1 s grid).
    errors = []
    for i in INDICES:
        conv = {}
        for name, scenario, cfg in (("clean", world_scenario(i), TrackConditioning(smooth="none")),
                                    ("fixed", world_scenario(i, 0.015, true_stamps), TrackConditioning())):
            track = scenario["tracks"]["ego"]["state"]
            conv[name] = condition_track(scenario["metadata"]["ts"], track["position"][:, :2].astype(float),
                                         track["heading"].astype(float), track["valid"], cfg)
        m = min(len(conv["clean"][0]), len(conv["fixed"][0]))
        errors.append(np.linalg.norm(conv["fixed"][0][:m] - conv["clean"][0][:m], axis=1))
    rms = float(np.sqrt(np.mean(np.concatenate(errors) ** 2)))
    assert rms < 0.1, rms


def test_clean_tracks_pass_through_auto_untouched(clean):
    for i in list(INDICES)[:5]:
        a = convert_scenario(world_scenario(i), "c", conditioning=TrackConditioning(smooth="none"))
        b = convert_scenario(world_scenario(i), "c")
        for x, y in zip(a, b):
            for key in x:
                assert np.array_equal(x[key], y[key]) if isinstance(x[key], np.ndarray) else x[key] == y[key]


@needs_real
def test_the_shared_womd_scenarios_are_left_unchanged_by_auto():
    for path in sorted(REAL.glob("*.pkl")):
        a = convert_scenario(load_scenario(path), str(path), conditioning=TrackConditioning(smooth="none"))
        b = convert_scenario(load_scenario(path), str(path))
        assert a and len(a) == len(b)
        for x, y in zip(a, b):
            for key in x:
                assert np.array_equal(x[key], y[key]) if isinstance(x[key], np.ndarray) else x[key] == y[key], path


def _light(states, lane="1", stop=(60.0, 0.0)):
    return {"l1": {"type": "TRAFFIC_LIGHT", "lane": lane, "stop_point": np.array([*stop, 0.0]),
                   "state": {"object_state": np.array(states, dtype=object)}}}


def _straight(dataset, lights=None, steps=91):
    x = 10.0 * 0.1 * np.arange(steps)
    lane = np.stack([np.arange(-50.0, 400.0, 2.0), np.zeros(225)], -1)
    return {"id": f"{dataset}-1", "tracks": {"ego": {"type": "VEHICLE", "state": {
        "position": np.stack([x, np.zeros(steps), np.zeros(steps)], -1), "heading": np.zeros(steps),
        "velocity": np.stack([np.full(steps, 10.0), np.zeros(steps)], -1), "valid": np.ones(steps, bool)}}},
        "dynamic_map_states": lights or {}, "map_features": {"1": {"type": "LANE_SURFACE_STREET", "polyline": lane,
                                                                    "exit_lanes": []}},
        "metadata": {"sdc_id": "ego", "ts": np.arange(steps) * 0.1, "dataset": dataset}}


@pytest.mark.parametrize("state, expected", [("TRAFFIC_LIGHT_GREEN", TL_GREEN), ("TRAFFIC_LIGHT_RED", TL_RED),
                                             ("TRAFFIC_LIGHT_YELLOW", TL_RED), ("TRAFFIC_LIGHT_UNKNOWN", TL_NONE),
                                             ("TRAFFIC_LIGHT_FLASHING_RED", TL_RED)])
def test_nuplan_layout_metadrive_light_states(state, expected):
    samples = convert_scenario(_straight("nuplan", _light([state] * 91)), "nuplan.pkl")
    first = samples[0]  # the ego at 16 m, the line at 60 m
    validate_sample(first)
    assert first["tl_state"] == expected, state  # on main every one of these decoded to none
    assert first["tl_ego_relevant_raw"]


def test_arrow_variants_govern_the_lane_they_are_on():
    samples = convert_scenario(_straight("nuplan", _light(["TRAFFIC_LIGHT_ARROW_RED"] * 91)), "nuplan.pkl")
    assert samples[0]["tl_state"] == TL_RED  # the arrow's lane is the ego's: it controls it


@pytest.mark.parametrize("dataset", ["nuscenes", "av2"])
def test_sources_without_lights_convert_with_no_light(dataset):
    samples = convert_scenario(_straight(dataset), f"{dataset}.pkl")
    assert samples and all(s["tl_state"] == TL_NONE and not s["tl_any_raw"] and not s["tl_ego_relevant_raw"]
                           for s in samples)
    for s in samples:
        validate_sample(s)


def test_summary_counts_unknown_states_repairs_and_empty_tracks(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    odd = _straight("nuplan", _light(["TRAFFIC_LIGHT_PURPLE"] * 91))
    backwards = _straight("nuscenes")
    backwards["metadata"]["ts"][40] = backwards["metadata"]["ts"][38]  # stamped before its predecessor
    empty = _straight("av2")
    empty["tracks"]["ego"]["state"]["valid"][:] = False
    for name, scenario in (("a_odd.pkl", odd), ("b_backwards.pkl", backwards), ("c_empty.pkl", empty),
                           ("d_ok.pkl", _straight("womd"))):
        (src / name).write_bytes(pickle.dumps(scenario))
    summary = convert_directory(src, tmp_path / "out")
    assert summary["unknown_light_states"]["TRAFFIC_LIGHT_PURPLE"] > 0
    assert summary["timestamp_repairs"]["files"] == {"b_backwards.pkl": 1}
    assert summary["skipped_no_valid_steps"] == 1 and "c_empty.pkl" in summary["skipped_files"]
    assert summary["converted"] == 3
    assert set(summary["quality"]) == {"nuplan", "nuscenes", "womd"}
    q = summary["quality"]["nuscenes"]
    assert q["repaired_timestamps"] == 1 and q["resampled"] == 1
    assert q["abs_accel"]["p99"] < 1.0  # constant speed, even across the repaired step


def test_repair_and_warning_rules():
    keep, dropped = repair_timestamps(np.array([0.0, 0.1, 0.1, 0.3, 0.25, 0.4]))
    assert keep.tolist() == [0, 1, 3, 5] and dropped == 2
    warnings = noisy_trigger_warnings({"dccl/hard_brake": 0.65, "accl/launch_from_rest": 0.03}, implausible=0.4)
    assert len(warnings) == 1 and "dccl/hard_brake fires on 65.0% of frames" in warnings[0]
    assert "40.00% of steps are implausible" in warnings[0]
    with pytest.raises(ValueError, match="--smooth 'magic'"):
        TrackConditioning(smooth="magic")
    assert math.isclose(TrackConditioning().accel_limit, 8.0)
