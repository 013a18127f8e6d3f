"""The closed loop at scale: frames held only as long as the camera history needs them (the observations
unchanged), the device flag, and the combined test + closed-loop stage writing what the separate verb writes."""

import hashlib
import json

import numpy as np
import pytest
import torch

from redlight.closed_loop import ClosedLoopConfig, ConstantVelocityPolicy, Scenario, run_closed_loop
from redlight.closed_loop.drive import CAMERA_SPAN_STEPS, Drive
from redlight.closed_loop.modes import SCORING_VERSION, DriveRequest, missing_modes, result_matches
from redlight.data.schema import IMAGE_FRAMES
from redlight.data.synthetic.world import WorldConfig, simulate_sequence
from redlight.errors import ConfigError

WORLD = WorldConfig()


def scenarios(n):
    return [Scenario(f"synth-0-{i:06d}", 0, i, simulate_sequence(0, i, WORLD), WORLD) for i in range(n)]


class SeeingPolicy(ConstantVelocityPolicy):
    """Constant velocity that asks for the camera and fingerprints every observation's frames."""

    needs_images = True

    def __init__(self):
        self.seen = []

    def __call__(self, batch):
        self.seen.append(hashlib.sha256(batch["images"].numpy().tobytes()).hexdigest())
        return super().__call__(batch)


def test_drives_hold_only_the_frames_the_camera_history_needs_and_see_the_same(monkeypatch):
    config = ClosedLoopConfig(batch_size=3, end_step=90)
    evicting = SeeingPolicy()
    result = run_closed_loop(evicting, scenarios(3), config, keep_frames=0)
    # After each replan at t, frames before t + 5 - 16 are dropped: a drive never holds more than the 17 steps
    # one observation spans (the documented bound), where main held its whole drive (75 steps here).
    assert IMAGE_FRAMES <= result.peak_frames_per_drive <= CAMERA_SPAN_STEPS + 1
    monkeypatch.setattr(Drive, "evict_frames", lambda self, before: None)  # main's behaviour: keep everything
    keeping = SeeingPolicy()
    kept = run_closed_loop(keeping, scenarios(3), config, keep_frames=0)
    assert kept.peak_frames_per_drive > 60
    assert evicting.seen == keeping.seen  # the policy saw exactly the same pixels
    for sid in result.traces:
        np.testing.assert_array_equal(result.traces[sid]["xy"], kept.traces[sid]["xy"])


def test_the_reports_strip_keeps_every_frame_of_one_scenario_with_a_logged_red_approach():
    from redlight.closed_loop.runner import logged_red_approaches

    config = ClosedLoopConfig(batch_size=4)
    pool = scenarios(6)
    result = run_closed_loop(SeeingPolicy(), pool, config, keep_frames=1)
    (sid,) = result.frames
    first = next(sc for sc in pool if logged_red_approaches(sc, config) > 0)
    assert sid == first.scenario_id
    steps = sorted(result.frames[sid])
    assert len(steps) > CAMERA_SPAN_STEPS + 1 and steps[0] == config.start_step - CAMERA_SPAN_STEPS


def test_the_device_flag():
    from redlight.closed_loop.command import resolve_device

    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto") == torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="--device 'cuda'.*no CUDA device"):
            resolve_device("cuda")
    with pytest.raises(ConfigError, match="--device 'gpu0'"):
        resolve_device("gpu0")


def test_a_result_answers_only_the_request_it_was_made_for(tmp_path):
    request = DriveRequest(scenarios=7, lateral=("policy", "lane"))
    (tmp_path / "closed_loop").mkdir()
    (tmp_path / "closed_loop" / "closed_loop.json").write_text(json.dumps({"request": request.record(),
                                                                            "scoring": SCORING_VERSION}))
    assert result_matches(tmp_path / "closed_loop" / "closed_loop.json", request.record())
    assert missing_modes(tmp_path, request) == ["lane"]
    # The same drives scored under an older definition of the metrics (no "scoring": version 1) are driven again.
    (tmp_path / "closed_loop" / "closed_loop.json").write_text(json.dumps({"request": request.record()}))
    assert missing_modes(tmp_path, request) == ["policy", "lane"]
    assert missing_modes(tmp_path, DriveRequest(scenarios=8, lateral=("policy", "lane"))) == ["policy", "lane"]
    (tmp_path / "closed_loop" / "closed_loop.json").write_text(json.dumps({"summary": {}}))  # made before requests
    assert missing_modes(tmp_path, request) == ["policy", "lane"]


@pytest.mark.slow
def test_the_combined_test_and_closed_loop_stage_writes_what_the_separate_verb_writes(tiny_dataset, tmp_path):
    from pathlib import Path

    from redlight.cli import lightning_cli
    from redlight.commands import run_project_verb

    root = Path(__file__).resolve().parents[1] / "experiments"
    args = ["--config", str(root / "base.yaml"), "--config", str(root / "model" / "tiny.yaml"),
            "--config", str(root / "aux.yaml"), "--data", "redlight.data.datamodule.DrivingDataModule",
            "--data.path", str(tiny_dataset), "--data.batch_size", "4", "--data.num_workers", "0",
            "--trainer.max_steps", "2", "--trainer.val_check_interval", "2",
            "--trainer.logger.init_args.save_dir", str(tmp_path),
            "--trainer.enable_progress_bar", "false", "--trainer.default_root_dir", str(tmp_path)]
    lightning_cli(["fit", *args])
    ckpt = tmp_path / "checkpoints" / "last.ckpt"
    lightning_cli(["test", *args, f"--ckpt_path={ckpt}",
                   "--trainer.callbacks+=redlight.closed_loop.callback.ClosedLoopAfterTest",
                   "--trainer.callbacks.scenarios=2", '--trainer.callbacks.lateral=["policy", "lane"]',
                   "--trainer.callbacks.resamples=50"])
    assert (tmp_path / "metrics.json").is_file()
    separate = tmp_path / "separate"
    assert run_project_verb(["closed-loop", "--config", str(tmp_path / "config.yaml"), "--ckpt_path", str(ckpt),
                             "--scenarios", "2", "--lateral", "policy", "lane", "--out", str(separate),
                             "--resamples", "50", "--device", "cpu", "--wandb", "off"]) == 0
    for folder in ("closed_loop", "closed_loop_lane"):
        combined = json.loads((tmp_path / folder / "closed_loop.json").read_text())
        alone = json.loads((separate / folder / "closed_loop.json").read_text())
        for doc in (combined, alone):
            doc.pop("wall_seconds")
        assert combined == alone and combined["request"]["scenarios"] == 2
        with np.load(tmp_path / folder / "closed_loop_traces.npz") as a, \
                np.load(separate / folder / "closed_loop_traces.npz") as b:
            assert sorted(a.files) == sorted(b.files)
            for key in a.files:
                np.testing.assert_array_equal(a[key], b[key])
