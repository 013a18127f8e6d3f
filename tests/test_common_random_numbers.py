"""Common random numbers: every condition of the 2x2 built with one seed starts from the same weights in
every module it shares with another (model/init.py), and the build draws nothing from the global stream."""

import os
from pathlib import Path

import pytest
import torch
import yaml

from redlight.model.init import module_seed
from redlight.model.vla import VLA, VLAConfig
from redlight.module import as_config
from redlight.sweep import load_sweep, stage_command

ROOT = Path(__file__).resolve().parents[1]


def condition_configs(capsys) -> dict[str, VLAConfig]:
    """The VLA config of every run of sweeps/2x2.yaml, parsed by the LightningCLI from the sweep's command."""
    from redlight.cli import lightning_cli

    os.chdir(ROOT)
    out = {}
    for run in load_sweep(ROOT / "sweeps" / "2x2.yaml", "runs").runs:
        cmd = stage_command(load_sweep(ROOT / "sweeps" / "2x2.yaml", "runs"), run, "fit")
        with pytest.raises(SystemExit):
            lightning_cli(cmd[cmd.index("fit"):] + ["--print_config"])
        out[run.condition] = as_config(VLAConfig, yaml.safe_load(capsys.readouterr().out)["model"]["vla"])
    return out


def build(cfg: VLAConfig, seed: int = 0) -> dict[str, torch.Tensor]:
    torch.manual_seed(seed)  # what seed_everything does
    return {k: v.detach().clone() for k, v in VLA(cfg).state_dict().items()}


def test_every_condition_of_the_2x2_shares_every_common_parameter_bit_for_bit(capsys):
    configs = condition_configs(capsys)
    assert set(configs) == {"blind", "baseline", "br", "aux", "full", "oracle"}
    weights = {name: build(cfg) for name, cfg in configs.items()}
    baseline = weights["baseline"]
    # On main 26 common parameters differed between AUX and Baseline (the decoder and the queries): the rule
    # tokens drew from the global stream before them.
    for name, w in weights.items():
        common = set(w) & set(baseline)
        assert len(common) > 50
        differ = sorted(k for k in common if not torch.equal(w[k], baseline[k]))
        assert differ == [], f"{name} vs baseline: {differ[:5]}"
    # The blind floor is Baseline without the camera: every non-vision parameter is Baseline's.
    assert set(weights["blind"]) == {k for k in baseline if not k.startswith("vision.")}
    # What the toggles add is really there (the comparison above is not vacuous).
    assert any(k.startswith("rules.") for k in weights["aux"])
    assert any(k.startswith("oracle.") for k in weights["oracle"])


def test_seeds_change_the_start_and_the_build_leaves_the_global_stream_alone():
    cfg = VLAConfig()
    a, b = build(cfg, 0), build(cfg, 1)
    assert not torch.equal(a["decoder.position"], b["decoder.position"])
    torch.manual_seed(0)
    expected = torch.rand(4)
    torch.manual_seed(0)
    VLA(cfg)
    assert torch.equal(torch.rand(4), expected)  # dropout and noise streams start where the seed put them
    explicit = VLA(VLAConfig(init_seed=1)).state_dict()
    assert torch.equal(explicit["queries"], b["queries"])  # init_seed overrides the process seed


def test_module_seeds_are_stable_known_values():
    # sha256("0/decoder")'s first 8 bytes, little-endian, shifted right by one: fixed across processes and
    # Python versions (Python's own hash() is salted per process).
    import hashlib

    digest = hashlib.sha256(b"0/decoder").digest()
    assert module_seed(0, "decoder") == int.from_bytes(digest[:8], "little") >> 1
    assert module_seed(0, "decoder") != module_seed(1, "decoder") != module_seed(0, "rules")
    assert 0 <= module_seed(12345, "llm") < 2**63


def test_the_data_order_follows_the_run_seed_not_the_condition(tiny_dataset):
    from redlight.data.datamodule import DrivingDataModule

    def first_ids(seed, **kwargs):
        torch.manual_seed(seed)
        dm = DrivingDataModule(str(tiny_dataset), batch_size=8, **kwargs)
        dm.setup("fit")
        return list(next(iter(dm.train_dataloader()))["sample_id"])

    assert first_ids(0) == first_ids(0) == first_ids(5, shuffle_seed=0)  # seed 0's order is main's
    assert first_ids(1) != first_ids(0)
    assert first_ids(1, camera_less=True) == first_ids(1)  # the blind floor sees the same frames in order
