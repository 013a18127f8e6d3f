"""Training cost ratios on the tiny config, batch 32, one process:

- Full vs Baseline step time (target <= 1.05x);
- a Lightning step vs a plain torch loop on the same model and batches (target <= 1.10x);
- loader rate vs training consumption (target >= 5x);
- peak RSS of a tiny ``redlight fit`` run (reported);
- an evaluation rollout of 256 frames in one batch vs in 8 batches of 32 (``eval_batch_size``), and whether
  the plans are bit-identical;
- the same 256-frame rollout with each distinct camera frame through the tower once vs every frame
  (``model.vla.vision.reuse_frames``), the share of repeated frames, and the plans' largest difference;
- the step levers the main job rejected: bf16 autocast, and the vision tower under ``torch.compile``.
"""

from __future__ import annotations

import resource
import subprocess
import sys
import time

import torch
from common import ROOT, alternating_medians, bench_dataset, timeit, tiny_config, write_result


def _batches(n: int, batch_size: int = 32):
    from redlight.data.datamodule import DrivingDataModule

    loader = DrivingDataModule(str(bench_dataset()), batch_size=batch_size).train_dataloader()
    out = []
    while len(out) < n:
        for b in loader:
            out.append(b)
            if len(out) == n:
                break
    return out


def _step_fn(full: bool, batches, decoder: tuple[str, str] | None = None, targets: str | None = None,
             compile_vision: bool = False):
    """One training step (forward, backward, clip, AdamW) of the tiny Full or Baseline model, cycling through
    ``batches``; ``decoder`` overrides (training mode, output), ``targets`` the kinematic targets;
    ``compile_vision`` runs the vision tower under ``torch.compile``."""
    from redlight.losses import LossConfig, total_loss
    from redlight.model.vla import VLA
    from redlight.reweighting import ReweightingConfig

    torch.manual_seed(0)
    cfg = tiny_config(full)
    if decoder is not None:
        cfg.decoder.training, cfg.decoder.output = decoder
    if targets is not None:
        cfg.decoder.kinematic_targets = targets
    model = VLA(cfg)
    if compile_vision:
        model.vision = torch.compile(model.vision)
    cfg = LossConfig(reweighting=ReweightingConfig(weighters=["dccl", "accl"] if full else []))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    state = {"i": 0}

    def step():
        batch = batches[state["i"] % len(batches)]
        state["i"] += 1
        opt.zero_grad(set_to_none=True)
        total_loss(model(batch), batch, cfg, model.cfg.decoder)["loss"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()

    return step


class _StepTimer:
    def __init__(self):
        import lightning as L

        class Timer(L.Callback):
            def __init__(self):
                self.stamps = []

            def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
                self.stamps.append(time.perf_counter())

        self.callback = Timer()


def _lightning_step_seconds(batches, steps: int) -> float:
    import lightning as L
    from torch.utils.data import DataLoader

    from redlight.module import RedLightModule
    from redlight.optim import OptimConfig

    timer = _StepTimer().callback
    module = RedLightModule(vla=tiny_config(True), optim=OptimConfig(warmup_steps=1))
    loader = DataLoader(batches, batch_size=None, shuffle=False)
    trainer = L.Trainer(max_steps=steps, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, limit_val_batches=0, gradient_clip_val=1.0,
                        callbacks=[timer], accelerator="cpu", devices=1)
    trainer.fit(module, train_dataloaders=loader)
    gaps = [b - a for a, b in zip(timer.stamps[2:], timer.stamps[3:])]
    return sorted(gaps)[len(gaps) // 2]


def _peak_rss_of_fit() -> float:
    data = bench_dataset()
    cmd = [sys.executable, "-m", "redlight", "fit", "--config", str(ROOT / "experiments/base.yaml"),
           "--config", str(ROOT / "experiments/model/tiny.yaml"), "--config", str(ROOT / "experiments/full.yaml"),
           "--data=redlight.data.datamodule.DrivingDataModule", f"--data.path={data}", "--trainer.max_steps=30",
           "--trainer.limit_val_batches=0", "--trainer.logger=false", "--trainer.callbacks=[]",
           "--trainer.enable_checkpointing=false", "--trainer.enable_progress_bar=false",
           f"--trainer.default_root_dir={ROOT / 'benchmarks/.cache/fit'}"]
    subprocess.run(cmd, check=True, capture_output=True)
    return resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0


def _eval_batch_ratio(batches, rounds: int = 5) -> tuple[float, bool]:
    """Seconds of one 256-frame rollout over eight 32-frame rollouts of the same frames, and whether the plans
    are bit-identical."""
    from redlight.model.vla import VLA

    torch.manual_seed(0)
    model = VLA(tiny_config(True)).eval()
    big = {k: (torch.cat([b[k] for b in batches]) if isinstance(batches[0][k], torch.Tensor)
               else sum((list(b[k]) for b in batches), [])) for k in batches[0]}
    with torch.inference_mode():
        small_plans = torch.cat([model.rollout(b)["future_delta"] for b in batches])
        same = torch.equal(small_plans, model.rollout(big)["future_delta"])
        t_small, t_big = alternating_medians(lambda: [model.rollout(b) for b in batches], lambda: model.rollout(big),
                                             rounds, warmup=1)
    return t_big / t_small, same


def _frame_reuse_ratio(batches, rounds: int = 5) -> tuple[float, float, float]:
    """Seconds of a 256-frame rollout with ``reuse_frames`` over one without, the share of the batch's camera
    frames that repeat one in it, and the largest difference between the two rollouts' plans (m). The batch is
    256 shuffled training frames of the benchmark dataset, so it holds fewer repeats than a test split read in
    order (35% there)."""
    from redlight.model.encoders import distinct_frames
    from redlight.model.vla import VLA

    big = {k: (torch.cat([b[k] for b in batches]) if isinstance(batches[0][k], torch.Tensor)
               else sum((list(b[k]) for b in batches), [])) for k in batches[0]}
    models = {}
    for reuse in (True, False):
        torch.manual_seed(0)
        config = tiny_config(True)
        config.vision.reuse_frames = reuse
        models[reuse] = VLA(config).eval()
    frames = big["images"].reshape(-1, *big["images"].shape[2:])
    repeated = 1.0 - len(distinct_frames(frames)[0]) / len(frames)
    with torch.inference_mode():
        gap = (models[True].rollout(big)["future_delta"] - models[False].rollout(big)["future_delta"]).abs().max()
        t_reuse, t_every = alternating_medians(lambda: models[True].rollout(big), lambda: models[False].rollout(big),
                                               rounds, warmup=1)
    return t_reuse / t_every, repeated, float(gap)


def _precision_and_compile_levers(batches, pairs: int = 10) -> dict:
    """The main job's rejected step levers, each against the fp32 eager step on the same batches: bf16 autocast
    over the whole step (this CPU has AMX-BF16), and the vision tower (two thirds of the step) under
    ``torch.compile`` (inductor), with its compile time."""
    eager, bf16_inner = _step_fn(False, batches), _step_fn(False, batches)

    def bf16():
        with torch.autocast("cpu", dtype=torch.bfloat16):
            bf16_inner()

    t_eager, t_bf16 = alternating_medians(eager, bf16, pairs)
    compiled = _step_fn(False, batches, compile_vision=True)
    t = time.perf_counter()
    compiled()
    compile_s = time.perf_counter() - t
    t_eager2, t_compiled = alternating_medians(eager, compiled, pairs)
    return {"step_bf16_autocast_over_fp32": round(t_bf16 / t_eager, 3),
            "step_compiled_tower_over_eager": round(t_compiled / t_eager2, 3),
            "tower_compile_s": round(compile_s, 1)}


def main(steps: int = 40, rounds: int = 5) -> dict:
    batches = _batches(8)
    eval_ratio, eval_identical = _eval_batch_ratio(batches)
    reuse_ratio, repeated_share, reuse_gap = _frame_reuse_ratio(batches)
    full, base = _step_fn(True, batches), _step_fn(False, batches)
    # Interleave the two, several rounds, and keep each one's best median: machine noise (about 10% here)
    # hits both alike and drops out of the ratio.
    plain, lightning = [], []
    t_full, t_base = alternating_medians(full, base, rounds * 12, warmup=3)
    for _ in range(2):
        plain.append(timeit(full, repeat=steps))
        lightning.append(_lightning_step_seconds(batches, steps + 4))
    plain, lightning = min(plain), min(lightning)
    from redlight.data.datamodule import DrivingDataModule

    loader = DrivingDataModule(str(bench_dataset()), batch_size=32).train_dataloader()
    t, n = time.perf_counter(), 0
    for _ in range(2):
        for b in loader:
            n += len(b["sample_id"])
    loader_rate = n / (time.perf_counter() - t)
    train_rate = 32 / t_full
    rss = _peak_rss_of_fit()
    levers = _precision_and_compile_levers(batches)  # last: inductor's workers must not touch the timings above
    return write_result("train", {
        "batch_size": 32,
        "full_step_ms": round(1e3 * t_full, 1), "baseline_step_ms": round(1e3 * t_base, 1),
        "full_over_baseline": round(t_full / t_base, 3),
        "plain_loop_step_ms": round(1e3 * plain, 1), "lightning_step_ms": round(1e3 * lightning, 1),
        "lightning_over_plain": round(lightning / plain, 3),
        "loader_samples_per_s": round(loader_rate, 1), "train_samples_per_s": round(train_rate, 1),
        "loader_over_training": round(loader_rate / train_rate, 2),
        "peak_rss_mib_tiny_fit": round(rss, 1),
        "eval_rollout_batch256_over_8x32": round(eval_ratio, 3), "eval_rollout_batches_bit_identical": eval_identical,
        "eval_rollout_reuse_frames_over_every_frame": round(reuse_ratio, 3),
        "bench_batch_repeated_frame_share": round(repeated_share, 3), "eval_reuse_frames_max_plan_gap_m": reuse_gap,
        **levers,
    })


if __name__ == "__main__":
    main()
