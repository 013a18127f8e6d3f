"""Closed-loop speed: simulated scenario-seconds per wall-clock second with the tiny model on this machine
(target >= 50 on 2 cores), the share of the time spent in the policy, and the cost per planning frame
against open-loop evaluation of the same number of frames (dataset loader + rollout), and one DAgger
round's collection rate (the same drives with the expert labelling every replan) against the plain drive.
The tiny model is the default ``VLAConfig`` (random weights: speed does not depend on them)."""

from __future__ import annotations

import time

import torch
from common import bench_dataset, write_result


def main(scenarios: int = 64, batch_size: int = 64, ckpt: str | None = None) -> dict:
    """``ckpt``: a trained checkpoint to drive (a random model leaves the road within seconds in the full loop,
    so without one the lane-following mode, which drives every scenario to its end, is the headline)."""
    from redlight.closed_loop import ClosedLoopConfig, ExpertReplayPolicy, ModulePolicy, load_scenarios, run_closed_loop
    from redlight.data.datamodule import DrivingDataModule
    from redlight.model.vla import VLA, VLAConfig

    torch.manual_seed(0)
    if ckpt:
        from redlight.module import RedLightModule

        vla = RedLightModule.load_from_checkpoint(ckpt, map_location="cpu").vla.eval()
    else:
        vla = VLA(VLAConfig()).eval()
    path = bench_dataset()
    cases = load_scenarios(path, "test", scenarios)
    policy = ModulePolicy(vla)
    calls = {"frames": 0, "seconds": 0.0}

    def timed(batch):
        t = time.perf_counter()
        out = policy(batch)
        calls["seconds"] += time.perf_counter() - t
        calls["frames"] += len(batch["v0"])
        return out

    timed.needs_images = True
    config = ClosedLoopConfig(batch_size=batch_size, lateral="policy" if ckpt else "lane")
    run_closed_loop(timed, cases[:4], config)  # warm-up
    calls.update(frames=0, seconds=0.0)
    result = run_closed_loop(timed, cases, config)
    other = run_closed_loop(policy, cases, ClosedLoopConfig(batch_size=batch_size,
                                                            lateral="lane" if ckpt else "policy"))
    expert = run_closed_loop(ExpertReplayPolicy(), cases, ClosedLoopConfig(batch_size=batch_size))
    # One DAgger round's collection: the same drives with the expert labelling every replan.
    from redlight.dagger.labeller import ExpertLabeller

    labeller = ExpertLabeller("bench")
    labelled = run_closed_loop(policy, cases, config, keep_frames=0, recorder=labeller)
    plain = run_closed_loop(policy, cases, config, keep_frames=0)
    # Open loop over the same number of frames: the test loader and the batched rollout.
    loader = DrivingDataModule(str(path), batch_size=batch_size).test_dataloader()
    frames, t = 0, time.perf_counter()
    with torch.inference_mode():
        while frames < calls["frames"]:
            for batch in loader:
                vla.rollout(batch)
                frames += len(batch["v0"])
                if frames >= calls["frames"]:
                    break
    open_loop = (time.perf_counter() - t) / frames
    closed_per_frame = result.wall_seconds / calls["frames"]
    return write_result("closed_loop", {
        "scenarios": len(cases), "batch_size": batch_size, "threads": torch.get_num_threads(),
        "model": ckpt or "random tiny VLAConfig()", "mode": config.lateral,
        "simulated_s": round(result.sim_seconds, 1),
        "sim_s_per_wall_s": round(result.sim_seconds / result.wall_seconds, 1),
        "ended": result.summary["ended"],
        f"{other.config['lateral']}_mode_simulated_s": round(other.sim_seconds, 1),
        f"{other.config['lateral']}_mode_sim_s_per_wall_s": round(other.sim_seconds / other.wall_seconds, 1),
        "expert_replay_sim_s_per_wall_s": round(expert.sim_seconds / expert.wall_seconds, 1),
        "policy_share_of_wall": round(calls["seconds"] / result.wall_seconds, 3),
        "planning_frames": calls["frames"],
        "closed_over_open_loop_per_frame": round(closed_per_frame / open_loop, 3),
        "dagger_collection_sim_s_per_wall_s": round(labelled.sim_seconds / labelled.wall_seconds, 1),
        "dagger_labelled_frames": labeller.frames,
        "dagger_collection_over_plain_drive": round(labelled.wall_seconds / plain.wall_seconds, 3),
    })


if __name__ == "__main__":
    import sys

    main(ckpt=sys.argv[1] if len(sys.argv) > 1 else None)
