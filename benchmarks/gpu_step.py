"""GPU check: ``experiments/model/paper.yaml`` at batch 8, bf16-mixed: step time, samples/s, model FLOPs
utilisation and peak memory, and one closed-loop batch of the paper config (scenarios rendered at 480x960,
the policy on the GPU): simulated s per wall s, the frames a drive holds and the peak GPU memory. Without a
GPU it shows on the CPU that one paper-size forward pass fits in memory (peak RSS), reports the parameter
counts and says that the closed-loop row was skipped.

    python benchmarks/gpu_step.py [--steps 10] [--peak-tflops 989]   # H100 SXM dense bf16 peak
"""

from __future__ import annotations

import argparse
import time

import torch
import yaml
from common import ROOT, peak_rss_mib, write_result


def paper_model():
    import jsonargparse

    from redlight.model.vla import VLA, VLAConfig

    cfg = yaml.safe_load((ROOT / "experiments/model/paper.yaml").read_text())["model"]["vla"]
    parser = jsonargparse.ArgumentParser()
    parser.add_argument("--vla", type=VLAConfig)
    instantiate = getattr(parser, "instantiate", None) or parser.instantiate_classes
    vla_cfg = instantiate(parser.parse_object({"vla": cfg})).vla
    return VLA(vla_cfg), vla_cfg


def fake_batch(b: int, device):
    return {
        "images": torch.randint(0, 255, (b, 5, 3, 480, 960), dtype=torch.uint8, device=device),
        "ego_history": torch.randn(b, 16, 4, device=device), "v0": torch.rand(b, device=device) * 10,
        "route": torch.randn(b, 20, 2, device=device) * 20, "goal": torch.randn(b, 2, device=device) * 50,
        "future_delta": torch.rand(b, 50, 2, device=device), "future_mask": torch.ones(b, 50, dtype=torch.bool,
                                                                                          device=device),
        "tl_state": torch.randint(0, 3, (b,), device=device),
        "stop_line_present": torch.ones(b, dtype=torch.bool, device=device),
        "stop_line_rho": torch.rand(b, device=device) * 40,
        "stop_line_sincos": torch.tensor([[0.0, 1.0]], device=device).repeat(b, 1),
    }


def model_flops_per_sample(model, vla_cfg) -> float:
    """6 * params * tokens (training: forward + backward) for each tower's own tokens, a standard estimate."""
    vision_params = sum(p.numel() for p in model.vision.tower.parameters())
    llm_params = sum(p.numel() for n, p in model.llm.named_parameters() if "embed_tokens" not in n)
    patches = 5 * (480 // 16) * (960 // 16)
    return 6.0 * (vision_params * patches + llm_params * model.bus.length)


def closed_loop_row(model, scenarios: int = 8, seconds: float = 4.0) -> dict:
    """One batch of ``scenarios`` closed-loop drives of ``seconds`` each at the paper's resolution, the policy
    on the GPU under bf16 autocast."""
    from redlight.closed_loop import ClosedLoopConfig, ModulePolicy, Scenario, run_closed_loop
    from redlight.data.synthetic.world import WorldConfig, simulate_sequence

    world = WorldConfig(image_height=480, image_width=960)
    pool = [Scenario(f"synth-0-{i:06d}", 0, i, simulate_sequence(0, i, world), world) for i in range(scenarios)]
    model.eval()
    torch.cuda.reset_peak_memory_stats()
    config = ClosedLoopConfig(batch_size=scenarios, end_step=16 + int(round(seconds * 10)))
    with torch.autocast("cuda", dtype=torch.bfloat16):
        result = run_closed_loop(ModulePolicy(model), pool, config, keep_frames=0)
    return {"closed_loop_scenarios": scenarios, "closed_loop_sim_s_per_wall_s": round(
                result.sim_seconds / max(result.wall_seconds, 1e-9), 2),
            "closed_loop_peak_frames_per_drive": result.peak_frames_per_drive,
            "closed_loop_peak_memory_gib": round(torch.cuda.max_memory_allocated() / 2**30, 2)}


def main(steps: int = 10, batch: int = 8, peak_tflops: float = 989.0) -> dict:
    from redlight.losses import LossConfig, total_loss

    model, vla_cfg = paper_model()
    params = sum(p.numel() for p in model.parameters())
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    if not torch.cuda.is_available():
        model.eval()
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
            t = time.perf_counter()
            out = model.rollout(fake_batch(1, "cpu"))
            forward_s = time.perf_counter() - t
        return write_result("gpu_step", {"device": "cpu (no GPU available)", "params": params,
                                         "trainable_params": trainable, "bus_tokens": model.bus.length,
                                         "cpu_forward_batch1_s": round(forward_s, 2),
                                         "future_delta_shape": list(out["future_delta"].shape),
                                         "peak_rss_mib": round(peak_rss_mib(), 1),
                                         "closed_loop": "skipped: no GPU (the paper config's closed loop needs one)"})
    device = torch.device("cuda")
    model.to(device).train()
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    data = fake_batch(batch, device)
    cfg = LossConfig()
    torch.cuda.reset_peak_memory_stats()

    def step():
        opt.zero_grad(set_to_none=True)
        with torch.autocast("cuda", dtype=torch.bfloat16):
            out = model(data)
        total_loss(out, data, cfg, model.cfg.decoder)["loss"].backward()
        opt.step()

    for _ in range(3):
        step()
    torch.cuda.synchronize()
    t = time.perf_counter()
    for _ in range(steps):
        step()
    torch.cuda.synchronize()
    step_s = (time.perf_counter() - t) / steps
    flops = model_flops_per_sample(model, vla_cfg) * batch
    train = {"device": torch.cuda.get_device_name(), "batch_size": batch, "params": params,
             "trainable_params": trainable, "step_ms": round(1e3 * step_s, 1),
             "samples_per_s": round(batch / step_s, 2),
             "mfu": round(flops / step_s / (peak_tflops * 1e12), 4),
             "peak_memory_gib": round(torch.cuda.max_memory_allocated() / 2**30, 2)}
    return write_result("gpu_step", {**train, **closed_loop_row(model)})


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--peak-tflops", type=float, default=989.0)
    a = parser.parse_args()
    main(a.steps, a.batch, a.peak_tflops)
