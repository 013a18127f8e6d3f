"""``redlight calibrate``: trigger firing frequencies on the training split -> trigger weights.

Rule: a trigger firing on a fraction f of training frames gets weight clip((1/f)^beta, 1, w_max) (beta = 0.5
by default: a trigger 100x rarer than always gets 10x); a trigger that never fires gets w_max. The output is
a config file to compose after the condition files.
"""

from __future__ import annotations

from pathlib import Path

import yaml

from redlight.atomic import atomic_write_bytes
from redlight.data.split import SplitData
from redlight.data.stats import split_batch
from redlight.reweighting import ReweightingConfig, trigger_masks

WEIGHT_FIELDS = {
    "dccl/sustained_decel": ("dccl", "w_sustained"),
    "dccl/hard_brake": ("dccl", "w_hard_brake"),
    "dccl/general_slowing": ("dccl", "w_slowing"),
    "accl/launch_from_rest": ("accl", "w_launch"),
    "accl/hard_accel": ("accl", "w_hard_accel"),
    "accl/speed_up": ("accl", "w_speedup"),
    "rule/green_launch": ("rule", "w_green_launch"),
    "rule/red_stop": ("rule", "w_red_stop"),
    "rule/green_go": ("rule", "w_green_go"),
    "lateral/sustained_curvature": ("lateral", "w_curvature"),
    "lateral/lane_change": ("lateral", "w_lane_change"),
    "lateral/heading_change": ("lateral", "w_heading_change"),
}
"""Each shipped trigger and the config field (under ``model.loss.reweighting``) that holds its weight."""


def calibrated_weight(frequency: float, beta: float, w_max: float) -> float:
    """clip((1/f)^beta, 1, w_max); w_max when f = 0."""
    if frequency <= 0.0:
        return float(w_max)
    return float(min(max((1.0 / frequency) ** beta, 1.0), w_max))


def calibrate(data_dir: str | Path, beta: float = 0.5, config: ReweightingConfig | None = None):
    """Returns (frequencies by trigger, weights by trigger) on the training split."""
    config = config or ReweightingConfig()
    batch = split_batch(SplitData(data_dir, "train"))
    weighters = sorted({name.split("/")[0] for name in WEIGHT_FIELDS})
    fired = trigger_masks(batch["future_delta"], batch["future_mask"], batch["v0"], config, weighters, fields=batch)
    freqs = {name: float(fired[name].float().mean()) for name in WEIGHT_FIELDS}
    weights = {name: calibrated_weight(f, beta, config.w_max) for name, f in freqs.items()}
    return freqs, weights


def calibration_yaml(weights: dict[str, float], freqs: dict[str, float], source: str, beta: float) -> str:
    tree: dict = {}
    for trigger, (weighter, field) in WEIGHT_FIELDS.items():
        tree.setdefault(weighter, {})[field] = round(weights[trigger], 4)
    header = [f"# Written by `redlight calibrate --data {source} --beta {beta}`.",
              "# Trigger weights clip((1/f)^beta, 1, w_max) from the training split's firing frequencies:"]
    header += [f"#   {t}: f = {100 * f:.3f}%" for t, f in freqs.items()]
    header.append("# Compose after the condition: --config experiments/full.yaml --config <this file>")
    body = yaml.safe_dump({"model": {"loss": {"reweighting": tree}}}, sort_keys=False)
    return "\n".join(header) + "\n" + body


def write_calibration(out: str | Path, text: str) -> None:
    atomic_write_bytes(Path(out), text.encode())
