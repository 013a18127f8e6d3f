"""DAgger: frames labelled by the expert at the recorded state, rounds that resume without repeating one,
manifests that name the policy and the round, and the refusals (camera-less world for a camera policy, real
logs)."""

import json
import math

import numpy as np
import pytest
from test_closed_loop import scenarios, write_checkpoint, write_config

from redlight.closed_loop import ClosedLoopConfig, ConstantVelocityPolicy, ExpertReplayPolicy, run_closed_loop
from redlight.dagger.labeller import ExpertLabeller
from redlight.dagger.rounds import DaggerConfig, run_dagger
from redlight.data.shards import SplitData, read_manifest
from redlight.data.synthetic.expert import controller_states, expert_plan
from redlight.errors import ConfigError, ConfigKeyError


def test_replaying_the_log_the_labels_are_the_logged_future():
    cases = scenarios(3)
    labeller = ExpertLabeller("r1")
    run_closed_loop(ExpertReplayPolicy(), cases, ClosedLoopConfig(lateral="lane"), keep_frames=0, recorder=labeller)
    assert labeller.frames > 30
    # Every recorded frame keeps perception's phase, and amber only on a red light.
    assert all("tl_amber" in s and (not s["tl_amber"] or int(s["tl_state"]) == 2) for s in labeller.samples)
    by_id = {sc.scenario_id: sc for sc in cases}
    for sample in labeller.samples[::7]:
        seq = by_id[sample["sequence_id"]].seq
        t = int(sample["sample_id"].rsplit("-t", 1)[1])
        logged = expert_plan(seq, t, float(seq.ego_s[t]), 0.0, 0.0, float(seq.ego_v[t]), controller_states(seq)[t])[0]
        # The replay tracks the log to centimetres (and its heading to a fraction of a degree on curves), so
        # the expert's plan from there drives the log's speeds (to the tracker's lag in braking, < 0.3 m/s).
        speeds = [np.linalg.norm(d, axis=-1) / 0.1 for d in (sample["future_delta"], logged)]
        np.testing.assert_allclose(speeds[0], speeds[1], atol=0.3, err_msg=sample["sample_id"])


def test_off_the_log_each_frame_is_labelled_by_the_expert_at_the_recorded_state():
    cases = scenarios(2, start=3)
    labeller = ExpertLabeller("r1")
    result = run_closed_loop(ConstantVelocityPolicy(), cases, ClosedLoopConfig(), keep_frames=0, recorder=labeller)
    by_id = {sc.scenario_id: sc for sc in cases}
    checked = 0
    for sample in labeller.samples[::5]:
        sc = by_id[sample["sequence_id"]]
        trace = result.traces[sc.scenario_id]
        t = int(sample["sample_id"].rsplit("-t", 1)[1])
        k = int(np.nonzero(trace["step"] == t)[0][0])
        # The riding expert: the logged controller at the start, advanced over the driven states.
        controller = controller_states(sc.seq)[int(trace["step"][0])]
        for j in range(k):
            controller.accel(int(trace["step"][j]), float(trace["s"][j]), float(trace["v"][j]), [])
        lane = sc.seq.road.at(float(trace["s"][k]))[1]
        error = math.atan2(math.sin(trace["heading"][k] - lane), math.cos(trace["heading"][k] - lane))
        plan, mask = expert_plan(sc.seq, t, float(trace["s"][k]), float(trace["offset"][k]), error,
                                 float(trace["v"][k]), controller)
        np.testing.assert_allclose(sample["future_delta"], plan, atol=1e-4, err_msg=sample["sample_id"])
        assert np.array_equal(sample["future_mask"], mask)
        checked += 1
    assert checked > 5


def _run(tiny_dataset, tmp_path, rounds=2, log=None):
    ckpt = write_checkpoint(tmp_path / "model.ckpt")
    config = write_config(tmp_path / "config.yaml", tiny_dataset, wandb=False)
    cfg = DaggerConfig(rounds=rounds, scenarios=2, steps=2, batch_size=4)
    lines = [] if log is None else log
    return run_dagger([str(config)], ckpt, cfg, tmp_path / "dagger", log=lines.append), lines, ckpt


@pytest.mark.slow
def test_rounds_write_datasets_naming_policy_and_round_and_a_rerun_repeats_none(tiny_dataset, tmp_path):
    last, lines, ckpt = _run(tiny_dataset, tmp_path)
    out = tmp_path / "dagger"
    assert last == out / "round-2" / "model.ckpt" and last.is_file()
    for r, policy in ((1, ckpt), (2, out / "round-1" / "model.ckpt")):
        generator = read_manifest(out / f"round-{r}" / "data")["generator"]
        assert generator["name"] == "redlight.dagger" and generator["round"] == r
        assert generator["policy"] == str(policy)
        data = SplitData(out / f"round-{r}" / "data", "train")
        assert len(data) == json.loads((out / f"round-{r}" / "round.json").read_text())["frames"] > 0
        assert all(f"-dagger-r{r}-t" in sid for sid in data.sample_ids)
        assert data.sample(0)["images"].shape == (5, 3, 64, 128)  # what the camera policy saw
    # Each round drives its own scenarios; the aggregate grows round by round.
    s1 = set(read_manifest(out / "round-1" / "data")["generator"]["scenarios"])
    s2 = set(read_manifest(out / "round-2" / "data")["generator"]["scenarios"])
    assert s1 and s2 and not s1 & s2
    r1, r2 = (json.loads((out / f"round-{r}" / "round.json").read_text()) for r in (1, 2))
    assert r2["aggregated_frames"] == r1["aggregated_frames"] + r2["frames"]
    # Interrupted during round 2 (its record missing): a rerun skips round 1 untouched and redoes round 2.
    first = (out / "round-1" / "model.ckpt").read_bytes()
    (out / "round-2" / "round.json").unlink()
    _, again, _ = _run(tiny_dataset, tmp_path, log=[])
    assert any("round 1: finished, skipped" in line for line in again)
    assert not any("round 2: finished, skipped" in line for line in again)
    assert (out / "round-1" / "model.ckpt").read_bytes() == first
    assert (out / "round-2" / "round.json").is_file()
    # Finished: nothing is redone.
    _, done, _ = _run(tiny_dataset, tmp_path, log=[])
    assert sum("finished, skipped" in line for line in done) == 2
    # --evaluate makes a run folder the report reads as the DAgger variant of the condition.
    from redlight.dagger.command import evaluate

    folder = tmp_path / "baseline_dagger-seed0"
    evaluate([str(tmp_path / "config.yaml")], last, out, folder, scenarios=2, log=lambda *_: None)
    for name in ("config.yaml", "dagger.json", "metrics.json", "metrics_sequences.npz",
                 "closed_loop/closed_loop.json", "closed_loop_lane/closed_loop.json"):
        assert (folder / name).is_file(), name
    assert [r["round"] for r in json.loads((folder / "dagger.json").read_text())["rounds"]] == [1, 2]


def test_a_camera_policy_on_a_camera_less_world_names_both_keys(tiny_camera_less_dataset, tmp_path):
    ckpt = write_checkpoint(tmp_path / "model.ckpt")
    config = write_config(tmp_path / "config.yaml", tiny_camera_less_dataset, wandb=False)
    with pytest.raises(ConfigKeyError, match=r"model\.vla\.vision\.enabled.*world\.render_images"):
        run_dagger([str(config)], ckpt, DaggerConfig(rounds=1, scenarios=1, steps=1), tmp_path / "d")


def test_real_logs_are_refused_there_is_no_expert_to_ask(tmp_path):
    data = tmp_path / "real"
    data.mkdir()
    (data / "manifest.json").write_text(json.dumps({"schema_version": 2, "splits": {},
                                                    "generator": {"name": "redlight.scenarionet"}}))
    ckpt = write_checkpoint(tmp_path / "model.ckpt")
    config = write_config(tmp_path / "config.yaml", data, wandb=False)
    with pytest.raises(ConfigError, match="real logs have no expert to ask"):
        run_dagger([str(config)], ckpt, DaggerConfig(rounds=1, scenarios=1, steps=1), tmp_path / "d")


def test_bad_knobs_are_named():
    with pytest.raises(ConfigError, match="--rounds"):
        DaggerConfig(rounds=0)
    with pytest.raises(ConfigError, match="--lateral"):
        DaggerConfig(lateral="sideways")


@pytest.mark.slow
def test_more_rounds_keep_the_finished_ones_and_a_redone_round_redoes_the_next(tiny_dataset, tmp_path):
    ckpt = write_checkpoint(tmp_path / "model.ckpt")
    config = str(write_config(tmp_path / "config.yaml", tiny_dataset, wandb=False))
    out, lines = tmp_path / "dagger", []
    run_dagger([config], ckpt, DaggerConfig(rounds=1, scenarios=2, steps=2, batch_size=4), out, log=lines.append)
    first = (out / "round-1" / "model.ckpt").read_bytes()
    lines.clear()
    run_dagger([config], ckpt, DaggerConfig(rounds=2, scenarios=2, steps=2, batch_size=2), out, log=lines.append)
    assert any("round 1: finished, skipped" in line for line in lines)  # --rounds 2 after 1: round 1 kept
    assert (out / "round-1" / "model.ckpt").read_bytes() == first
    # Round 1's model replaced by other bytes: round 2 was made from the old one, so it is redone.
    (out / "round-1" / "model.ckpt").write_bytes((out / "round-2" / "model.ckpt").read_bytes())
    lines.clear()
    run_dagger([config], ckpt, DaggerConfig(rounds=2, scenarios=2, steps=2, batch_size=4), out, log=lines.append)
    assert any("round 1: finished, skipped" in line for line in lines)
    assert not any("round 2: finished, skipped" in line for line in lines)
