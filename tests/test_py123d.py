"""Real camera logs through py123d: the synthetic world exported with py123d's own writers and converted back
with ``convert-123d`` equals the native samples; the light of the route's lane at a fork; status mapping;
nearest camera frames; a log without a map; bad input; the camera VLA trains and evaluates on the result.

py123d is the optional extra ``.[123d]``; ``make test`` installs it, so these tests run in CI (never skip)."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from redlight.cli import lightning_cli
from redlight.data.codecs import FrameCodec
from redlight.data.datamodule import DrivingDataModule
from redlight.data.history import measured_history, velocity_from_positions
from redlight.data.py123d_logs import (
    CAMERA_TOLERANCE_S,
    Log123dError,
    convert_directory,
    convert_log,
    entry_edge,
    nearest_frames,
    read_log,
)
from redlight.data.shards import read_manifest
from redlight.data.split import SplitData
from redlight.data.synthetic.export_123d import (
    camera_intrinsics,
    export_sequence,
    exported_intersections,
    log_name,
    write_log,
)
from redlight.data.synthetic.generate import render_history
from redlight.data.synthetic.world import WorldConfig, cut_frames_at, simulate_sequence
from redlight.errors import ConfigError
from redlight.evaluate import evaluate

ROOT = Path(__file__).resolve().parents[1]
EXPERIMENTS = ROOT / "experiments"
NOISE_FREE = WorldConfig(color_flip_prob=0.0, distance_noise_m=0.0)
"""The exported logs carry the world's true lights and lines; native samples equal them without perception noise."""
INDICES = (0, 1, 7, 18)
"""Seed-0 sequences with, near the ego, a skewed line (7), a dark light (18), cross lights and decoys (1, 18)."""
SPLIT = "redlight_test"


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """``INDICES`` as 123D logs, and the dataset convert-123d makes of them (every step a frame)."""
    root = tmp_path_factory.mktemp("py123d")
    seqs = {i: simulate_sequence(0, i, NOISE_FREE) for i in INDICES}
    for i, seq in seqs.items():
        export_sequence(seq, root / "src", log_name(0, i), SPLIT, NOISE_FREE)
    # Lossless frames: the round trip compares pixels exactly (the JPEG default has its own test).
    summary = convert_directory(root / "src", root / "out", frame_stride=1, val_fraction=0.25, test_fraction=0.25,
                                codec=FrameCodec("raw"))
    return root, seqs, summary


def converted_samples(out: Path) -> dict[tuple[int, int], dict]:
    samples = {}
    for split in read_manifest(out)["splits"]:
        data = SplitData(out, split)
        for i in range(len(data)):
            s = data.sample(i)
            index = int(s["sequence_id"].rsplit("-", 1)[1])
            samples[(index, int(s["sample_id"].rsplit("-t", 1)[1]))] = s
    return samples


def test_round_trip_equals_native_samples(exported):
    root, seqs, summary = exported
    converted = converted_samples(root / "out")
    counts = {"red": 0, "green": 0, "line": 0, "relevant_unresolved": 0}
    for index, seq in seqs.items():
        t0s = sorted(t for i, t in converted if i == index)
        assert t0s == list(range(17, len(seq.ego_s) - 1))  # every step whose 17 states have central differences
        native = dict(cut_frames_at(seq, t0s, np.random.default_rng(0), "native", NOISE_FREE))
        xy, yaw, _ = seq.road.at(seq.ego_s)
        for t0 in t0s:
            c, n = converted[(index, t0)], native[t0]
            # A log's history is measured from its positions (central differences), the world's from its exact
            # speeds: the log's is the definition applied to the world's rear-axle track, exactly.
            measured = measured_history(velocity_from_positions(xy[t0 - 17: t0 + 2])[1:-1], yaw[t0 - 16: t0 + 1])
            np.testing.assert_allclose(c["ego_history"], measured, rtol=0, atol=1e-4)
            assert c["v0"] == pytest.approx(float(np.linalg.norm(measured[-1, :2])), abs=1e-4)
            np.testing.assert_allclose(c["future_delta"], n["future_delta"], rtol=0, atol=1e-5)
            assert (c["future_mask"] == n["future_mask"]).all()
            for key in ("tl_state", "tl_any_raw", "tl_ego_relevant_raw", "stop_line_present"):
                assert c[key] == n[key], (index, t0, key)
            if n["stop_line_present"]:
                assert abs(float(c["stop_line_rho"]) - float(n["stop_line_rho"])) <= 0.05
                assert (c["stop_line_sincos"] == n["stop_line_sincos"]).all()
            # The route: the ScenarioNet rule starts at the ego's nearest lane point (0.5 m apart here).
            assert np.abs(c["route"] - n["route"]).max() <= 0.26
            counts["red"] += int(n["tl_state"] == 2)
            counts["green"] += int(n["tl_state"] == 1)
            counts["line"] += int(n["stop_line_present"])
            counts["relevant_unresolved"] += int(n["tl_ego_relevant_raw"] and n["tl_state"] == 0)
        for t0 in t0s[::9]:
            assert (converted[(index, t0)]["images"] == render_history(seq, t0, NOISE_FREE)).all()
    assert min(counts.values()) > 0, counts  # red, green, dark lights and stop lines all occur
    inters = [i for seq in seqs.values() for i in exported_intersections(seq)]
    assert any(i.cross_light for i in inters) and any(i.offset_decoy is not None for i in inters)
    assert any(abs(i.skew) > 30 for i in inters)
    assert summary["camera_coverage"]["skipped_missing_camera"] == 0
    assert summary["unknown_light_statuses"] == {} and summary["logs_without_map"] == []


def test_manifest_records_the_camera(exported):
    root, _, summary = exported
    generator = read_manifest(root / "out")["generator"]
    camera = generator["cameras"][log_name(0, 0)]
    assert camera["intrinsics"] == pytest.approx(list(camera_intrinsics(64, 128)))
    assert (camera["width"], camera["height"]) == (128, 64)
    assert camera["camera_to_imu"][:3] == pytest.approx([0.0, 0.0, 1.5])
    assert generator["image_size"] == [64, 128]
    coverage = generator["camera_coverage"]
    assert coverage["frames"] == coverage["with_images"] == sum(summary["frames"].values())
    from redlight.data.stats import dataset_statistics, format_statistics

    frames = coverage["frames"]
    assert f"{frames} of {frames} frames had all 5 camera frames within 50 ms" in format_statistics(
        dataset_statistics(root / "out"))


def straight_then(turn_left: bool, seconds: float = 12.0, speed: float = 5.0):
    """A drive at constant speed along x to the fork at x = 50 m, then straight on or left on a 20 m arc."""
    steps = int(round(seconds / 0.1))
    s = speed * 0.1 * np.arange(steps)
    xy, yaw = np.stack([s, np.zeros_like(s)], axis=1), np.zeros(steps)
    if turn_left:
        beyond = s > 50.0
        angle = (s[beyond] - 50.0) / 20.0
        xy[beyond] = np.stack([50.0 + 20.0 * np.sin(angle), 20.0 - 20.0 * np.cos(angle)], axis=1)
        yaw[beyond] = angle
    return np.round(np.arange(steps) * 1e5).astype(np.int64), xy, yaw, np.full(steps, speed), np.zeros(steps)


def fork_map():
    """Lane 1 (x 0..50) forks into lane 2 (straight on to x 150) and lane 3 (a left turn of radius 20 m)."""
    from redlight.data.synthetic.export_123d import _lane

    angle = np.linspace(0.0, np.pi / 2, 40)
    return [_lane(1, np.stack([np.linspace(0, 50, 101), np.zeros(101)], 1), [2, 3], [], 10.0),
            _lane(2, np.stack([np.linspace(50, 150, 201), np.zeros(201)], 1), [], [1], 10.0),
            _lane(3, np.stack([50 + 20 * np.sin(angle), 20 - 20 * np.cos(angle)], 1), [], [1], 10.0)]


@pytest.mark.parametrize("turn_left, straight_status, expected, unknown", [
    (False, "RED", 2, 0), (True, "RED", 1, 0),  # the route's lane decides, not the neighbour's
    (False, "YELLOW", 2, 0),  # amber is red
    (False, "UNKNOWN", 0, 1), (False, "OFF", 0, 0),  # no colour; only UNKNOWN is counted
])
def test_light_of_the_lane_the_route_takes(tmp_path, turn_left, straight_status, expected, unknown):
    ts, xy, yaw, speed, accel = straight_then(turn_left)
    lights = [[(2, straight_status), (3, "GREEN")] for _ in ts]
    log = write_log(tmp_path, "fork", SPLIT, ts, xy, yaw, speed, accel, lights, fork_map(), None, None)
    result = convert_log(read_log(log, None, camera=None), frame_stride=10, image_size=None)
    first = result.samples[0]  # t0 = 17: 41.5 m before the fork
    assert int(first["tl_state"]) == expected and bool(first["tl_ego_relevant_raw"])
    assert result.unknown_statuses.get("UNKNOWN", 0) == unknown * result.frames  # each frame's detections


def test_nearest_frames_known_answers():
    frames = np.array([0, 98_000, 205_000, 310_000])
    wanted = np.array([0, 100_000, 200_000, 300_000, 400_000, -40_000])
    assert nearest_frames(frames, wanted, 0.05).tolist() == [0, 1, 2, 3, -1, 0]
    assert nearest_frames(frames, np.array([151_000]), 0.06).tolist() == [1]  # 53 ms away beats 54 ms
    assert nearest_frames(np.array([], dtype=np.int64), wanted[:2], 0.05).tolist() == [-1, -1]


def test_jittered_camera_and_a_frame_beyond_tolerance(tmp_path):
    ts, xy, yaw, speed, accel = straight_then(False, seconds=8.0)
    jitter = np.where(np.arange(len(ts)) % 2 == 0, 20_000, -20_000)
    stamps = ts + jitter
    stamps[40] = ts[40] + int(CAMERA_TOLERANCE_S * 1e6) + 10_000  # 60 ms late: beyond the tolerance
    frames = [(int(t), np.full((8, 16, 3), k % 251, np.uint8)) for k, t in enumerate(stamps)]
    log = write_log(tmp_path, "jitter", SPLIT, ts, xy, yaw, speed, accel, [[] for _ in ts], None, frames,
                    (10.0, 10.0, 8.0, 4.0))
    result = convert_log(read_log(log, None), frame_stride=1, image_size=(8, 16))
    t0s = [int(s["sample_id"].rsplit("-t", 1)[1]) for s in result.samples]
    skipped = {40, 44, 48, 52, 56}  # the frames whose camera history wants the time of step 40
    assert result.missing_camera == len(skipped) and set(range(17, len(ts) - 1)) - set(t0s) == skipped
    sample = result.samples[t0s.index(30)]
    assert [int(img[0, 0, 0]) for img in sample["images"]] == [14, 18, 22, 26, 30]  # each step's own frame


def test_resize_and_image_size_refusal(exported, tmp_path):
    root, _, _ = exported
    small = convert_directory(root / "src", tmp_path / "small", image_size=(32, 64), frame_stride=20)
    data = SplitData(tmp_path / "small", "train")
    assert data.sample(0)["images"].shape == (5, 3, 32, 64) and small["camera_coverage"]["image_size"] == [32, 64]
    # The default codec is JPEG q95: lossy, within a few grey levels of the lossless conversion's pixels.
    assert read_manifest(tmp_path / "small")["format"]["frames"] == {"codec": "jpeg", "quality": 95,
                                                                     "subsampling": "4:2:0"}
    convert_directory(root / "src", tmp_path / "lossless", image_size=(32, 64), frame_stride=20,
                      codec=FrameCodec("raw"))
    exact = SplitData(tmp_path / "lossless", "train")
    err = [np.abs(data.sample(i)["images"].astype(float) - exact.sample(i)["images"]).mean() for i in range(len(data))]
    assert len(data) == len(exact) and 0 < max(err) < 4.0
    with pytest.raises(ConfigError, match=r"image_size=\[480, 960\].*32x64"):
        DrivingDataModule(path=str(tmp_path / "small"), image_size=[480, 960]).split("train")
    DrivingDataModule(path=str(tmp_path / "small"), image_size=[32, 64]).split("train")  # the right size passes


def test_a_log_without_a_map_converts_with_its_rules_unknown(tmp_path):
    seq = simulate_sequence(0, 1, NOISE_FREE)
    export_sequence(seq, tmp_path / "src", "nomap", SPLIT, NOISE_FREE, images=False, with_map=False)
    summary = convert_directory(tmp_path / "src", tmp_path / "out", camera=None, frame_stride=10)
    assert summary["logs_without_map"] == ["nomap"] and summary["logs_with_rules_unknown"] == {"no map": ["nomap"]}
    samples = [SplitData(tmp_path / "out", s).sample(i) for s in read_manifest(tmp_path / "out")["splits"]
               for i in range(len(SplitData(tmp_path / "out", s)))]
    assert summary["frames_rules_unknown"] == len(samples) > 0
    assert all(not s["rules_known"] for s in samples)
    from redlight.data.stats import dataset_statistics

    assert dataset_statistics(tmp_path / "out")["all"]["frames_rules_unknown"] == len(samples)


def two_red_frames():
    """A batch of two red frames with a line 10 m ahead, and head outputs wrong on the first, right on the second."""
    batch = {"tl_state": torch.tensor([2, 2]), "stop_line_present": torch.tensor([True, True]),
             "stop_line_rho": torch.tensor([10.0, 10.0]), "stop_line_sincos": torch.tensor([[0.0, 1.0]] * 2)}
    out = {"tl_presence_logit": torch.tensor([-3.0, 5.0]), "tl_color_logit": torch.tensor([-3.0, 5.0]),
           "sl_presence_logit": torch.tensor([-3.0, 5.0]), "sl_rho_hat": torch.tensor([0.0, 0.25]),
           "sl_orient_hat": torch.tensor([[1.0, 0.0], [0.0, 1.0]])}
    return batch, out


def test_aux_losses_skip_frames_whose_rules_are_unknown():
    from redlight.data.targets import TargetConfig
    from redlight.losses import AuxLossConfig, aux_losses

    batch, out = two_red_frames()
    both = aux_losses(out, batch, AuxLossConfig(), TargetConfig())
    second = aux_losses({k: v[1:] for k, v in out.items()}, {k: v[1:] for k, v in batch.items()}, AuxLossConfig(),
                        TargetConfig())
    masked = aux_losses(out, {**batch, "rules_known": torch.tensor([False, True])}, AuxLossConfig(), TargetConfig())
    for name in ("tl_presence", "tl_color", "sl_presence", "sl_distance", "sl_orientation"):
        assert masked[name].item() == pytest.approx(second[name].item()), name
        assert both[name].item() != pytest.approx(second[name].item()), name


def test_aux_agreement_skips_frames_whose_rules_are_unknown():
    from redlight.metrics.functional.aux import aux_agreement

    batch, out = two_red_frames()
    both = aux_agreement(out, batch)
    masked = aux_agreement(out, {**batch, "rules_known": torch.tensor([False, True])})
    assert float(both["aux/tl_presence_acc"]) == 0.5 and float(masked["aux/tl_presence_acc"]) == 1.0
    assert float(masked["aux/tl_presence_acc/n"]) == 1 and float(masked["aux/sl_rho_mae"]) == 0.0


def test_bad_input_is_named(exported, tmp_path):
    root, _, _ = exported
    log = root / "src" / "logs" / SPLIT / log_name(0, 0)
    with pytest.raises(Log123dError, match=r"no camera 'pcam_b0'.*cameras present: pcam_f0"):
        read_log(log, None, camera="pcam_b0")
    broken = tmp_path / "broken"
    shutil.copytree(log, broken)
    path = broken / "traffic_light_detections.arrow"
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(Log123dError, match=r"traffic_light_detections\.arrow: not a readable Arrow"):
        read_log(broken, None)
    ts, xy, yaw, speed, accel = straight_then(False, seconds=3.0)
    frames = [(int(t), np.zeros((8, 16, 3), np.uint8)) for t in ts]
    blind = write_log(tmp_path, "nointr", SPLIT, ts, xy, yaw, speed, accel, [[] for _ in ts], None, frames, None)
    with pytest.raises(Log123dError, match=r"camera 'pcam_f0' has no pinhole intrinsics"):
        read_log(blind, None)
    with pytest.raises(ConfigError, match="image-size"):
        convert_directory(root / "src", tmp_path / "x", image_size=(0, 128))


def test_the_stop_line_is_where_the_lane_enters_its_zone():
    skew = np.radians(40.0)
    along = np.array([np.sin(skew), np.cos(skew)])
    p0, p1 = -3.0 * along + [20.0, 0.0], 3.0 * along + [20.0, 0.0]
    ring = np.stack([p0, p1, p1 + [0.5, 0.0], p0 + [0.5, 0.0], p0])  # a skewed strip 0.5 m into the lane
    np.testing.assert_allclose(entry_edge(ring, 0.0), np.stack([p0, p1]))
    np.testing.assert_allclose(entry_edge(ring[:-1], 0.0), np.stack([p0, p1]))  # an open ring too
    # driven the other way, the lane enters at the far edge
    np.testing.assert_allclose(entry_edge(ring[::-1], np.pi), np.stack([p0 + [0.5, 0.0], p1 + [0.5, 0.0]]))
    with pytest.raises(ValueError, match="degenerate"):
        entry_edge(np.zeros((3, 2)), 0.0)


def test_arc_position_known_answers():
    from redlight.data.lane_graph import arc_position

    path = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    assert arc_position(path, np.array([4.0, 1.0])) == pytest.approx((4.0, 1.0))
    assert arc_position(path, np.array([-3.0, 0.0])) == pytest.approx((-3.0, 0.0))  # behind the start: negative
    assert arc_position(path, np.array([11.0, 13.0])) == pytest.approx((23.0, 1.0))  # past the end: extended
    assert arc_position(np.zeros((4, 2)), np.array([3.0, 4.0])) == pytest.approx((0.0, 5.0))  # a parked ego


def test_rules_are_unknown_without_light_detections_and_a_missing_map_is_named(exported, tmp_path):
    root, _, _ = exported
    ts, xy, yaw, speed, accel = straight_then(False)
    log = write_log(tmp_path / "src", "nolights", SPLIT, ts, xy, yaw, speed, accel, None, fork_map(), None, None)
    content = read_log(log, None, camera=None)
    assert content.unknown_rules == "no light detections"
    summary = convert_directory(tmp_path / "src", tmp_path / "out", camera=None)
    assert summary["logs_with_rules_unknown"] == {"no light detections": ["nolights"]}
    assert summary["frames_rules_unknown"] == sum(summary["frames"].values()) > 0
    broken = tmp_path / "mapless"
    shutil.copytree(root / "src" / "logs" / SPLIT / log_name(0, 0), broken)
    (broken / "map.arrow").unlink()
    with pytest.raises(Log123dError, match=r"mapless: the log names a map .* --maps"):
        read_log(broken, None, camera=None)


def test_a_20_hz_ego_track_off_the_grid_converts(tmp_path):
    """nuPlan's ego states come at 20 Hz; the grid is 0.1 s from the first stamp, the camera at 10 Hz on it."""
    steps = 200
    ts = 7_000 + np.arange(steps) * 50_000
    s = 5.0 * (ts - ts[0]) / 1e6
    xy, yaw = np.stack([s, np.zeros(steps)], axis=1), np.zeros(steps)
    frames = [(int(t), np.full((8, 16, 3), k % 251, np.uint8)) for k, t in enumerate(ts[::2])]
    log = write_log(tmp_path, "hz20", SPLIT, ts, xy, yaw, np.full(steps, 5.0), np.zeros(steps),
                    [[] for _ in ts], None, frames, (10.0, 10.0, 8.0, 4.0))
    result = convert_log(read_log(log, None), frame_stride=10, image_size=(8, 16))
    assert result.track.resampled and len(result.samples) == len(range(17, 99, 10))
    first = result.samples[0]  # t0 = 17: 1.7 s after the first stamp
    np.testing.assert_allclose(first["ego_history"][:, 0], 5.0, atol=1e-6)
    np.testing.assert_allclose(first["future_delta"][first["future_mask"]], [[0.5, 0.0]] * 50, atol=1e-6)
    assert [int(img[0, 0, 0]) for img in first["images"]] == [1, 5, 9, 13, 17]  # the 10 Hz frames on the grid


@pytest.mark.slow
def test_camera_vla_trains_and_evaluates_on_converted_logs(exported, tmp_path):
    root, _, _ = exported
    out = root / "out"
    cli = lightning_cli(["fit", "--config", str(EXPERIMENTS / "base.yaml"), "--config",
                         str(EXPERIMENTS / "model" / "tiny.yaml"), "--config", str(EXPERIMENTS / "real_camera.yaml"),
                         "--config", str(EXPERIMENTS / "full.yaml"), "--data.path", str(out),
                         "--data.batch_size", "4", "--trainer.fast_dev_run", "2",
                         "--trainer.default_root_dir", str(tmp_path)])
    assert cli.model.vla.cfg.vision.enabled and torch.isfinite(cli.trainer.callback_metrics["train/loss"])
    data = SplitData(out, "test")
    np.savez(tmp_path / "p.npz", sample_id=np.asarray(data.sample_ids).astype(str),
             future_delta=data.columns["future_delta"])
    res = evaluate(out, "test", tmp_path / "p.npz")
    assert res["test/tl/ade@3s"]["value"] == pytest.approx(0.0, abs=1e-6)
    probe = {k: v for k, v in res.items() if "/probe/" in k}
    assert probe and all(v["n"] == 0 for v in probe.values())  # no swapped frames in real logs
    from redlight.closed_loop.scenario import load_scenarios

    with pytest.raises(ConfigError, match="redlight.py123d"):
        load_scenarios(out, "test", 1)
    json.dumps(res)  # the metrics serialise


def test_the_verbs_export_and_convert(tmp_path, capsys):
    from redlight.commands import run_project_verb

    assert run_project_verb(["data", "export-123d", "--out", str(tmp_path / "src"), "--sequences", "3",
                             "--image-size", "32", "64"]) == 0
    assert run_project_verb(["data", "convert-123d", "--src", str(tmp_path / "src"), "--out", str(tmp_path / "out"),
                             "--image-size", "32", "64", "--frame-stride", "20"]) == 0
    summary = json.loads(capsys.readouterr().out.split("\nEgo-track quality")[0].split("wrote 3 logs")[-1]
                         .split("\n", 1)[1])
    assert summary["converted"] == 3 and sum(summary["frames"].values()) == len(SplitData(tmp_path / "out", "train")) \
        + len(SplitData(tmp_path / "out", "val")) + len(SplitData(tmp_path / "out", "test"))
    assert SplitData(tmp_path / "out", "val").sample(0)["images"].shape == (5, 3, 32, 64)


def test_a_camera_out_of_phase_with_the_ego_moves_the_grid(tmp_path):
    """A 10 Hz camera 45 ms after each ego stamp (±8 ms jitter): on the ego's own grid a wanted time sits 37-53
    ms from its frame, past the 50 ms tolerance now and then; the grid moves into the camera's phase instead."""
    ts, xy, yaw, speed, accel = straight_then(False, seconds=8.0)
    jitter = np.where(np.arange(len(ts)) % 2 == 0, 8_000, -8_000)
    frames = [(int(t), np.full((8, 16, 3), k % 251, np.uint8)) for k, t in enumerate(ts + 45_000 + jitter)]
    log = write_log(tmp_path, "phase", SPLIT, ts, xy, yaw, speed, accel, [[] for _ in ts], None, frames,
                    (10.0, 10.0, 8.0, 4.0))
    result = convert_log(read_log(log, None), frame_stride=1, image_size=(8, 16))
    assert result.missing_camera == 0 and result.track.resampled
    assert len(result.samples) == len(ts) - 1 - 17 - 1  # the moved grid ends one step earlier
    sample = result.samples[0]
    assert [int(img[0, 0, 0]) for img in sample["images"]] == [1, 5, 9, 13, 17]
    np.testing.assert_allclose(sample["ego_history"][:, 0], 5.0, atol=1e-6)


def test_stored_frames_in_the_datasets_codec_pass_through_unchanged(exported, tmp_path):
    """The exported logs store PNG frames at 64x128: a PNG dataset of that size copies their bytes."""
    import pyarrow.parquet as pq

    root, _, _ = exported
    # Stride 4 (0.4 s): neighbouring samples share four of their five frames; the count is of distinct frames.
    summary = convert_directory(root / "src", tmp_path / "png", frame_stride=4, codec=FrameCodec("png"))
    convert_directory(root / "src", tmp_path / "raw", frame_stride=4, codec=FrameCodec("raw"))
    # (The writer then stores identical frames once: a stopped ego's camera repeats itself.)
    stored = sum(e["camera_frames"] for e in read_manifest(tmp_path / "png")["splits"].values())
    passed = summary["camera_coverage"]["camera_frames_passed_through"]
    assert 0 < stored <= passed < 5 * sum(summary["frames"].values())
    png, raw = SplitData(tmp_path / "png", "train"), SplitData(tmp_path / "raw", "train")
    assert len(png) == len(raw) and all(np.array_equal(png.sample(i)["images"], raw.sample(i)["images"])
                                        for i in range(len(png)))
    frames = pq.read_table(tmp_path / "png" / "train" / "frames-00000.parquet").column("image").to_pylist()
    held = {b for sync in (root / "src").rglob("sync.arrow") for f in sync.parent.glob("*.arrow")
            for b in _binary_cells(f)}
    assert frames and set(frames) <= held  # every frame is a byte string the log itself holds
    # A smaller target size cannot pass through: decoded, resized and encoded.
    small = convert_directory(root / "src", tmp_path / "small", image_size=(32, 64), frame_stride=20,
                              codec=FrameCodec("png"))
    assert small["camera_coverage"]["camera_frames_passed_through"] == 0


def _binary_cells(path):
    import pyarrow as pa

    with pa.memory_map(str(path)) as source:
        table = pa.ipc.open_file(source).read_all() if _is_arrow_file(path) else pa.ipc.open_stream(source).read_all()
    return [v for c in table.columns if pa.types.is_binary(c.type) for v in c.to_pylist() if v]


def _is_arrow_file(path) -> bool:
    with open(path, "rb") as fh:
        return fh.read(6) == b"ARROW1"
