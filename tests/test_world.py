"""The synthetic world: determinism, statistics, rendering, and that the light lives only in pixels."""

import copy
import hashlib

import numpy as np
import pytest
import torch

from redlight.data.schema import MODEL_INPUT_FIELDS, TL_GREEN, TL_RED, collate, validate_sample
from redlight.data.stats import split_statistics
from redlight.data.synthetic.generate import generate_dataset
from redlight.data.synthetic.render import render_frame
from redlight.data.synthetic.world import (
    Intersection,
    WorldConfig,
    cut_samples,
    make_samples,
    simulate_sequence,
)


def test_same_seed_same_samples_and_different_seed_differs():
    a, b = make_samples(5, 3, WorldConfig()), make_samples(5, 3, WorldConfig())
    for x, y in zip(a, b):
        for k in x:
            assert np.array_equal(x[k], y[k]) if isinstance(x[k], np.ndarray) else x[k] == y[k]
    c = make_samples(6, 3, WorldConfig())
    assert not np.array_equal(a[0]["future_delta"], c[0]["future_delta"])


def _digest(root):
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_shards_are_byte_identical_whatever_the_worker_count(tmp_path):
    one = generate_dataset(tmp_path / "w1", sequences=12, seed=11, workers=1, progress=False)
    two = generate_dataset(tmp_path / "w2", sequences=12, seed=11, workers=2, progress=False)
    assert _digest(one) == _digest(two)


def test_every_frame_honours_the_contract_and_its_history():
    cfg = WorldConfig(render_images=False)
    for index in range(20):
        samples = make_samples(0, index, cfg)
        assert len(samples) == cfg.frames_per_sequence
        for s in samples:
            validate_sample(s)
    # The last frame of a sequence runs past its end: its future is masked, as a prefix.
    last = make_samples(0, 0, cfg)[-1]
    assert 0 < last["future_mask"].sum() < 50


@pytest.fixture(scope="module")
def statistics_sample():
    cfg = WorldConfig(render_images=False)
    samples = [s for i in range(600) for s in make_samples(1, i, cfg)]
    return split_statistics(collate(samples))


@pytest.mark.parametrize("key, low, high", [
    ("resolved_tl", 0.20, 0.30),
    ("stop_line", 0.08, 0.12),
    ("hard_brake", 0.01, 0.03),
    ("launch_from_rest", 0.02, 0.04),
    ("red_overshoot_eligible", 0.03, 0.08),
])
def test_target_statistics_on_a_small_set(statistics_sample, key, low, high):
    # 600 sequences (4,200 frames); the ranges are the targets for 2,000 sequences, widened by
    # nothing: the world must hit them already at this size.
    assert low <= statistics_sample[key] <= high, statistics_sample[key]


def _sequence_with_light(state):
    cfg = WorldConfig(image_height=64, image_width=128)
    seq = simulate_sequence(0, 0, cfg)
    inter = Intersection(s_line=seq.ego_s[100] + 30.0, skew=0.0, dark=False, green_s=10.0, red_s=10.0,
                         phase_s=10.0 if state == TL_GREEN else 0.0, cross_light=False, offset_decoy=None)
    seq.intersections = [inter]
    seq.others_s, seq.others_valid = [], []
    return seq, cfg


def test_red_and_green_lights_are_distinguishable_in_the_pixels():
    frames = {}
    for state in (TL_RED, TL_GREEN):
        seq, cfg = _sequence_with_light(state)
        assert seq.intersections[0].state(100 * 0.1) == state
        frames[state] = render_frame(seq, 100, cfg).astype(int)
    diff = np.abs(frames[TL_RED] - frames[TL_GREEN]).sum(0)
    ys, xs = np.nonzero(diff)
    assert len(ys) > 0, "the light's colour must change the image"
    assert ys.max() < 32, "only the light's region (above the horizon) changes"
    red, green = frames[TL_RED][:, ys, xs], frames[TL_GREEN][:, ys, xs]
    assert red[0].max() > 200 and green[1].max() > 200  # a lit red lamp vs a lit green lamp


def test_no_non_image_input_carries_the_light_colour():
    # One simulated ego trajectory, two opposite light phases: the targets and the pixels change, every
    # non-image model input stays bit-identical. tl_state is a target, never an input.
    assert "tl_state" not in MODEL_INPUT_FIELDS and not any("stop_line" in f for f in MODEL_INPUT_FIELDS)
    cfg = WorldConfig(image_height=32, image_width=64, color_flip_prob=0.0)
    index = next(i for i in range(50) if any(x["tl_state"] for x in make_samples(2, i, cfg)))
    seq = simulate_sequence(2, index, cfg)
    flipped = copy.deepcopy(seq)
    for inter in flipped.intersections:
        inter.phase_s += inter.green_s  # shifts the cycle so that colours swap for most of the time
    a = cut_samples(seq, np.random.default_rng(0), "a", cfg)
    b = cut_samples(flipped, np.random.default_rng(0), "a", cfg)
    assert any(x["tl_state"] != y["tl_state"] for x, y in zip(a, b)), "the flip must change some targets"
    assert any(not np.array_equal(x["images"], y["images"]) for x, y in zip(a, b))
    for x, y in zip(a, b):
        for field in MODEL_INPUT_FIELDS:
            if field != "images":
                assert np.array_equal(x[field], y[field]), field


def test_model_inputs_ignore_targets(tiny_dataset):
    from redlight.data.shards import SplitData
    from redlight.model.vla import VLA

    torch.manual_seed(0)
    model = VLA().eval()
    data = SplitData(tiny_dataset, "val")
    batch = collate([data.sample(i) for i in range(4)])
    flipped = dict(batch)
    flipped["tl_state"] = (batch["tl_state"] + 1) % 3
    flipped["stop_line_rho"] = batch["stop_line_rho"] + 10
    flipped["stop_line_present"] = ~batch["stop_line_present"]
    a, b = model.rollout(batch), model.rollout(flipped)
    for k in a:
        assert torch.equal(a[k], b[k])


def test_every_trigger_has_examples_in_the_world(statistics_sample):
    for trigger in ("dccl/sustained_decel", "dccl/hard_brake", "dccl/general_slowing", "accl/launch_from_rest",
                    "accl/hard_accel", "accl/speed_up"):
        assert statistics_sample["coverage"][f"coverage/all/{trigger}"] > 0.0, trigger
