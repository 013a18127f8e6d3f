"""The synthetic world: determinism, statistics, rendering, and that the light lives only in pixels."""

import copy
import hashlib

import numpy as np
import pytest
import torch

from redlight.data.schema import MODEL_INPUT_FIELDS, TL_GREEN, TL_RED, collate, validate_sample
from redlight.data.stats import split_statistics
from redlight.data.synthetic.generate import generate_dataset, make_samples, render_history
from redlight.data.synthetic.render import render_frame
from redlight.data.synthetic.world import (
    Intersection,
    WorldConfig,
    cut_frames,
    simulate_sequence,
)
from redlight.kinematics import DT


def _sample_digest(seed: int, index: int) -> str:
    h = hashlib.sha256()
    for s in make_samples(seed, index, WorldConfig(), counterfactual=True):
        for k in sorted(s):
            h.update(k.encode() + (s[k].tobytes() if isinstance(s[k], np.ndarray) else str(s[k]).encode()))
    return h.hexdigest()


def test_same_seed_same_bytes_in_a_fresh_interpreter_and_a_different_seed_differs():
    import subprocess
    import sys

    here = _sample_digest(5, 3)
    code = ("import sys; sys.path.insert(0, 'tests'); from test_world import _sample_digest; "
            "print(_sample_digest(5, 3))")
    env = {**__import__("os").environ, "PYTHONHASHSEED": "12345"}  # a different hash order than this process
    other = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120,
                           cwd=str(__import__("pathlib").Path(__file__).resolve().parents[1]))
    assert other.returncode == 0, other.stderr[-2000:]
    assert other.stdout.strip().splitlines()[-1] == here
    assert _sample_digest(6, 3) != here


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
    a = [{**x, "images": render_history(seq, t0, cfg)} for t0, x in cut_frames(seq, np.random.default_rng(0), "a", cfg)]
    b = [{**x, "images": render_history(flipped, t0, cfg)}
         for t0, x in cut_frames(flipped, np.random.default_rng(0), "a", cfg)]
    assert any(x["tl_state"] != y["tl_state"] for x, y in zip(a, b)), "the flip must change some targets"
    assert any(not np.array_equal(x["images"], y["images"]) for x, y in zip(a, b))
    for x, y in zip(a, b):
        for field in MODEL_INPUT_FIELDS:
            if field != "images":
                assert np.array_equal(x[field], y[field]), field


def test_model_inputs_ignore_targets(tiny_dataset):
    from redlight.data.split import SplitData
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


# ----- world v3: amber, reaction delay, far-side heads, counterfactual frames ---------------------------------
from redlight.data.schema import TL_NONE  # noqa: E402
from redlight.data.synthetic.generate import make_samples_with_visibility  # noqa: E402
from redlight.data.synthetic.render import LAMP, LAMP_OFF  # noqa: E402
from redlight.data.synthetic.world import (  # noqa: E402
    PHASE_AMBER,
    PHASE_GREEN,
    PHASE_RED,
    Driver,
    Road,
    _simulate_agent,
)


def test_amber_is_red_in_tl_state_and_amber_in_the_pixels():
    inter = Intersection(s_line=50.0, skew=0.0, dark=False, green_s=5.0, red_s=10.0, phase_s=0.0, cross_light=False,
                         offset_decoy=None, amber_s=3.0, signal_offset=30.0)
    # Cycle 18 s: green [0, 5), amber [5, 8), red [8, 18).
    assert [inter.phase(t) for t in (4.9, 5.0, 7.9, 8.0, 17.9, 18.0)] == [
        PHASE_GREEN, PHASE_AMBER, PHASE_AMBER, PHASE_RED, PHASE_RED, PHASE_GREEN]
    assert inter.state(6.0) == TL_RED and inter.state(9.0) == TL_RED and inter.state(1.0) == TL_GREEN
    seq = simulate_sequence(0, 0, WorldConfig())
    t = 60  # 6.0 s: amber
    inter.s_line = seq.ego_s[t] + 20.0
    seq.intersections, seq.others_s, seq.others_valid = [inter], [], []
    img = render_frame(seq, t, WorldConfig()).transpose(1, 2, 0)
    is_colour = lambda c: np.all(img == c, axis=-1)  # noqa: E731
    assert is_colour(LAMP[PHASE_AMBER]).any()
    assert not is_colour(LAMP[PHASE_RED]).any() and not is_colour(LAMP[PHASE_GREEN]).any()
    assert is_colour(LAMP_OFF).sum() >= 2 * is_colour(LAMP[PHASE_AMBER]).sum()  # red and green lamps off


def _straight_road(length=600.0):
    n = int(length / 0.5) + 1
    xy = np.stack([np.arange(n) * 0.5, np.zeros(n)], -1)
    return Road(xy=xy, heading=np.zeros(n), kappa=np.zeros(n), speed_limit=12.0)


DRIVER = Driver(a_max=1.5, b_comf=2.0, headway=1.4, min_gap=2.0, speed_factor=1.0, a_lat=2.0, reaction_s=1.2)


def _amber_at(distance, speed=12.0):
    # The light turns amber (for 3 s, then red for 10 s) at t = 1.0 s, when the agent is `distance` from the line.
    s_line = speed * 1.0 + distance
    inter = Intersection(s_line=s_line, skew=0.0, dark=False, green_s=1.0, red_s=10.0, phase_s=0.0,
                         cross_light=False, offset_decoy=None, amber_s=3.0, signal_offset=30.0)
    s, v, _ = _simulate_agent(_straight_road(), [inter], 0.0, speed, DRIVER, 120, [])
    return s, v, s_line


def test_the_expert_stops_for_amber_when_it_can_stop_comfortably_and_proceeds_otherwise():
    # 12 m/s with 60 m to go needs 144 / (2 x 59) = 1.2 m/s² < b_comf = 2: it stops before the line.
    s, v, line = _amber_at(60.0)
    assert s.max() < line and v[-1] < 0.1
    # With 20 m to go it would need 144 / 38 = 3.8 m/s² > 2: it proceeds, and keeps going into the red.
    s, v, line = _amber_at(20.0)
    assert s.max() > line + 20.0 and v.min() > 8.0


def test_the_expert_launches_on_green_after_its_reaction_delay():
    # Standing 1 m before the line at red; the light turns green at 3.0 s; the driver reacts after 1.2 s.
    inter = Intersection(s_line=21.0, skew=0.0, dark=False, green_s=10.0, red_s=3.0, phase_s=10.0, cross_light=False,
                         offset_decoy=None, amber_s=0.0, signal_offset=30.0)
    assert inter.phase(2.9) == PHASE_RED and inter.phase(3.0) == PHASE_GREEN
    s, v, a = _simulate_agent(_straight_road(), [inter], 20.0, 0.0, DRIVER, 80, [])
    first_push = int(np.argmax(a > 0.05))
    assert 3.0 + 1.2 <= first_push * 0.1 <= 3.0 + 1.2 + 0.15, first_push


@pytest.mark.slow
def test_the_signal_head_is_in_view_in_at_least_99_percent_of_frames_with_a_light_within_60_m():
    cfg = WorldConfig(render_images=False)
    frames = visible = 0
    for index in range(400):
        _, counts = make_samples_with_visibility(3, index, cfg)
        frames, visible = frames + counts["frames"], visible + counts["visible"]
    assert frames > 400, frames
    assert visible / frames >= 0.99, (visible, frames)


def test_swapped_frames_differ_from_the_originals_only_in_lamp_pixels():
    from redlight.data.synthetic.render import lamp_in_view
    from redlight.data.synthetic.world import ego_light_index

    lamp_colours = [tuple(c) for c in LAMP.values()] + [tuple(LAMP_OFF)]
    checked = 0
    for index in range(30):
        cfg = WorldConfig()
        plain = make_samples(4, index, cfg)
        probe = make_samples(4, index, cfg, counterfactual=True)
        seq = simulate_sequence(4, index, cfg)
        t0s = [t0 for t0, _ in cut_frames(seq, np.random.default_rng([4, index, 1]), "x", cfg)]
        for t0, a, b in zip(t0s, plain, probe):
            assert np.array_equal(a["images"], b["images"])  # the originals do not depend on the probe
            if "images_swapped" not in b:
                assert a["tl_state"] == TL_NONE
                continue
            assert b["tl_state"] != TL_NONE
            orig, swap = b["images"].transpose(0, 2, 3, 1), b["images_swapped"].transpose(0, 2, 3, 1)
            differs = np.any(orig != swap, axis=-1)
            # A light reported 60-110 m ahead may still be round a bend; where its head is in view, it changes.
            if lamp_in_view(seq, t0, ego_light_index(seq, t0, cfg), cfg):
                assert differs[-1].any(), "the newest frame's lamp must change"
            for pixel in np.concatenate([orig[differs], swap[differs]]):
                assert tuple(pixel) in lamp_colours
            checked += 1
    assert checked >= 20, checked


def test_only_validation_and_test_get_counterfactual_frames_and_stats_report_them(tmp_path):
    from redlight.data.split import SplitData
    from redlight.data.stats import dataset_statistics, format_statistics

    root = generate_dataset(tmp_path / "d", sequences=16, seed=5, workers=1, progress=False)
    assert SplitData(root, "train").swapped_frames == 0
    val = SplitData(root, "val")
    resolved = int((val.columns["tl_state"] != TL_NONE).sum())
    assert resolved > 0 and val.swapped_frames == resolved
    text = format_statistics(dataset_statistics(root))
    assert "Signal visibility" in text and "100.00%" in text
    batch = collate([val.sample(i) for i in range(len(val))])
    assert torch.equal(batch["has_swapped"], batch["tl_state"] != TL_NONE)
    assert torch.equal(batch["images_swapped"][~batch["has_swapped"]], batch["images"][~batch["has_swapped"]])


def test_tl_amber_says_which_red_frames_are_amber():
    from redlight.data.synthetic.world import ego_light_index

    cfg = WorldConfig(render_images=False)
    amber = red = 0
    for index in range(40):
        seq = simulate_sequence(0, index, cfg)
        for t0, x in cut_frames(seq, np.random.default_rng([0, index, 1]), "s", cfg):
            light = ego_light_index(seq, t0, cfg)
            phase = None if light is None else seq.intersections[light].phase(t0 * DT)
            assert bool(x["tl_amber"]) == (int(x["tl_state"]) == TL_RED and phase == PHASE_AMBER), x["sample_id"]
            amber += int(bool(x["tl_amber"]))
            red += int(int(x["tl_state"]) == TL_RED and not x["tl_amber"])
    assert amber > 0 and red > amber  # both phases occur; red lasts longer than amber
