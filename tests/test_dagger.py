"""DAgger: frames labelled by the expert at the recorded state, rounds that resume without repeating one,
manifests that name the policy and the round, and the refusals (camera-less world for a camera policy, real
logs)."""

import json
import math
from dataclasses import replace

import numpy as np
import pytest
from test_closed_loop import scenarios, write_checkpoint, write_config

from redlight.closed_loop import (
    AlwaysStopPolicy,
    ClosedLoopConfig,
    ConstantVelocityPolicy,
    ExpertReplayPolicy,
    run_closed_loop,
)
from redlight.dagger.labeller import ExpertLabeller
from redlight.dagger.rounds import DaggerConfig, run_dagger
from redlight.data.schema import SCHEMA_VERSION
from redlight.data.shards import read_manifest
from redlight.data.split import SplitData
from redlight.data.synthetic.expert import controller_states, expert_plan
from redlight.data.synthetic.world import PHASE_GREEN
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
        assert generator["policy"] == str(policy) and generator["rest_at_red"] == "hold"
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
    (data / "manifest.json").write_text(json.dumps({"schema_version": SCHEMA_VERSION, "splits": {},
                                                    "generator": {"name": "redlight.scenarionet",
                                                                  "ego_reference": {"point": "rear_axle"}}}))
    ckpt = write_checkpoint(tmp_path / "model.ckpt")
    config = write_config(tmp_path / "config.yaml", data, wandb=False)
    with pytest.raises(ConfigError, match="real logs have no expert to ask"):
        run_dagger([str(config)], ckpt, DaggerConfig(rounds=1, scenarios=1, steps=1), tmp_path / "d")


def test_bad_knobs_are_named():
    with pytest.raises(ConfigError, match="--rounds"):
        DaggerConfig(rounds=0)
    with pytest.raises(ConfigError, match="--lateral"):
        DaggerConfig(lateral="sideways")
    with pytest.raises(ConfigError, match="--rest_at_red must be one of hold, move_up"):
        DaggerConfig(rest_at_red="creep")
    # "hold" holds below the closed loop's at-rest speed, the speed its creep metric calls rest.
    assert DaggerConfig().hold_below == 0.3 and DaggerConfig(rest_at_red="move_up").hold_below is None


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


def test_the_holding_labeller_differs_only_at_rest_stopping_for_a_light_and_there_it_holds():
    # AlwaysStopPolicy brakes to a standstill from the start and stays: short of the red lines ahead, the
    # state DAgger asks the expert about when a policy stops short. The recorder does not change the drives,
    # so both labellers see the same states.
    cases = scenarios(8)
    labels = {}
    for hold in (None, 0.3):
        labeller = ExpertLabeller("r1", hold_below=hold)
        result = run_closed_loop(AlwaysStopPolicy(), cases, ClosedLoopConfig(lateral="lane"), keep_frames=0,
                                 recorder=labeller)
        labels[hold] = {s["sample_id"]: s["future_delta"] for s in labeller.samples}
    assert labels[None].keys() == labels[0.3].keys()
    by_id = {sc.scenario_id: sc for sc in cases}
    differing = held_at_red = 0
    for sid, moved in labels[None].items():
        if np.array_equal(moved, labels[0.3][sid]):
            continue
        differing += 1
        scenario, t = sid.rsplit("-r1-t", 1)
        trace = result.traces[scenario]
        k = int(np.nonzero(trace["step"] == int(t))[0][0])
        assert trace["v"][k] < 0.3, sid  # only at rest ...
        ahead = [i for i in by_id[scenario].seq.intersections if -0.5 <= i.s_line - trace["s"][k] <= 150.0]
        assert ahead, sid  # ... before a light
        held = np.linalg.norm(labels[0.3][sid], axis=-1)
        assert held[0] <= 0.5 * trace["v"][k] * 0.1 + 1e-6, sid  # it stops where it stands ...
        # ... and stays there while the light is not green (it may already be: a green not reacted to yet).
        red = [ahead[0].phase((int(t) + j) * 0.1) != PHASE_GREEN for j in range(1, len(held))]
        still_red = next((j for j, r in enumerate(red) if not r), len(red))
        assert np.all(held[1:1 + still_red] == 0.0), sid
        held_at_red += int(still_red > 0)
        assert np.linalg.norm(moved, axis=-1).sum() > np.linalg.norm(labels[0.3][sid], axis=-1).sum()
    assert differing > 5 and held_at_red > 5  # (the others: a green the expert has not reacted to yet)


@pytest.mark.slow
def test_the_fine_tune_only_control_trains_the_same_rounds_on_the_training_set_alone(tiny_dataset, tmp_path):
    ckpt = write_checkpoint(tmp_path / "model.ckpt")
    config = str(write_config(tmp_path / "config.yaml", tiny_dataset, wandb=False))
    runs = {}
    for control in (False, True):
        out = tmp_path / ("control" if control else "dagger")
        cfg = DaggerConfig(rounds=2, scenarios=2, steps=2, batch_size=4, fine_tune_only=control)
        last = run_dagger([config], ckpt, cfg, out, log=lambda *_: None)
        runs[control] = [json.loads((out / f"round-{r}" / "round.json").read_text()) for r in (1, 2)]
        assert last.read_bytes() != ckpt.read_bytes()
        assert (out / "round-1" / "data").exists() != control  # the control drives nowhere and writes no frames
    dagger, control = runs[False], runs[True]
    assert [r["frames"] for r in control] == [0, 0] and all(r["frames"] > 0 for r in dagger)
    # Its training set is DAgger's without the rounds' frames, in every round.
    assert [r["aggregated_frames"] for r in control] == [dagger[0]["aggregated_frames"] - dagger[0]["frames"]] * 2
    # A control round is never taken for a DAgger round, nor put in its place: refused, naming the folder.
    assert control[0]["dagger"]["fine_tune_only"] and not dagger[0]["dagger"]["fine_tune_only"]
    before = (tmp_path / "dagger" / "round-1" / "model.ckpt").read_bytes()
    with pytest.raises(ConfigError, match=r"dagger/round-1/round\.json: a DAgger round is there.*--out"):
        run_dagger([config], ckpt, DaggerConfig(rounds=1, scenarios=2, steps=2, fine_tune_only=True),
                   tmp_path / "dagger")
    assert (tmp_path / "dagger" / "round-1" / "model.ckpt").read_bytes() == before
    # The control drives nowhere: the drive knobs do not redo its rounds; its fine-tune's knobs do.
    lines = []
    drives_differ = DaggerConfig(rounds=2, scenarios=5, steps=2, batch_size=4, fine_tune_only=True, lateral="lane",
                                 replan_s=1.0, rest_at_red="move_up")
    run_dagger([config], ckpt, drives_differ, tmp_path / "control", log=lines.append)
    assert sum("finished, skipped" in line for line in lines) == 2
    # A record holding knobs the control ignores (as before they were left out) still counts; one that lacks
    # a knob the control uses (recorded before the knob existed) is redone.
    record = tmp_path / "control" / "round-1" / "round.json"
    stored = json.loads(record.read_text())
    stored["dagger"].update(scenarios=100, lateral="policy", replan_s=0.5, rest_at_red="hold")
    record.write_text(json.dumps(stored))
    lines.clear()
    run_dagger([config], ckpt, drives_differ, tmp_path / "control", log=lines.append)
    assert sum("finished, skipped" in line for line in lines) == 2
    del stored["dagger"]["lr_scale"]
    record.write_text(json.dumps(stored))
    lines.clear()
    run_dagger([config], ckpt, drives_differ, tmp_path / "control", log=lines.append)
    assert not any("round 1: finished, skipped" in line for line in lines)
    lines.clear()
    run_dagger([config], ckpt, replace(drives_differ, steps=3), tmp_path / "control", log=lines.append)
    assert not any("finished, skipped" in line for line in lines)
    # DAgger's rounds are redone when a drive knob changes (its frames would differ).
    lines.clear()
    run_dagger([config], ckpt, DaggerConfig(rounds=1, scenarios=2, steps=2, batch_size=4, replan_s=1.0),
               tmp_path / "dagger", log=lines.append)
    assert not any("finished, skipped" in line for line in lines)
