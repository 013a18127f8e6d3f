"""The VLA: bus layout, rule slots, camera-less mode, towers from config or a local directory, LoRA."""

import pytest
import torch
from transformers import AutoConfig, AutoModel

from redlight.data.schema import collate
from redlight.data.split import SplitData
from redlight.errors import ConfigError
from redlight.model.backbone import LoraSettings, TowerConfig, build_tower
from redlight.model.encoders import VisionConfig
from redlight.model.rule_tokens import AuxTaskConfig
from redlight.model.vla import VLA, VLAConfig, _tiny_qwen3


@pytest.fixture(scope="module")
def batch(tiny_dataset):
    data = SplitData(tiny_dataset, "train")
    return collate([data.sample(i) for i in range(3)])


def test_bus_order_and_rule_slots():
    model = VLA(VLAConfig(aux=AuxTaskConfig(n_tl=2, n_sl=4)))
    names = [name for name, _, _ in model.bus.segments]
    assert names == ["vision", "ego", "route", "rule", "query"]
    assert model.rule_slots() == slice(40 + 4 + 5, 40 + 4 + 5 + 6)
    assert model.query_slots().stop == model.bus.length
    off = VLA(VLAConfig(aux=AuxTaskConfig(tl=False, sl=False), vision=VisionConfig(enabled=False)))
    assert [n for n, _, _ in off.bus.segments] == ["ego", "route", "query"]
    assert off.rules.placeholders is None


def test_rule_tokens_after_vision_see_the_frames_but_not_the_ego_history(batch):
    torch.manual_seed(0)
    model = VLA(VLAConfig(aux=AuxTaskConfig(slot="after_vision"))).eval()
    assert [n for n, _, _ in model.bus.segments] == ["vision", "rule", "ego", "route", "query"]
    assert model.rule_slots() == slice(40, 43)
    base = model.rollout(batch)
    other_history = model.rollout(dict(batch, ego_history=batch["ego_history"].flip(0), route=batch["route"] * 2))
    other_frames = model.rollout(dict(batch, images=batch["images"].flip(-1)))
    for key in ("tl_color_logit", "sl_rho_hat"):
        assert torch.equal(base[key], other_history[key])  # causal: ego and route come after the rule tokens
        assert not torch.allclose(base[key], other_frames[key])
    assert not torch.allclose(base["future_delta"], other_history["future_delta"])
    with pytest.raises(ConfigError, match="model.vla.aux.slot"):
        AuxTaskConfig(slot="first")


class _GridTower(torch.nn.Module):
    """Stands in for the vision tower: returns a fixed (frames, patches, width) hidden state."""

    def __init__(self, hidden, patch_size):
        super().__init__()
        self.hidden, self.config = hidden, type("Config", (), {"patch_size": patch_size})()
        self.anchor = torch.nn.Parameter(torch.zeros(()))

    def forward(self, pixel_values, interpolate_pos_encoding):
        return type("Out", (), {"last_hidden_state": self.hidden[: pixel_values.shape[0]]})()


@pytest.mark.parametrize(("pool", "expected"), [("avg", 2.5), ("max", 10.0)])
def test_vision_pooling_known_answer(pool, expected):
    """One patch of a token's 2x2 region fires at 10, the other three at 0: avg gives 2.5, max keeps 10."""
    from redlight.model.encoders import VisionEncoder

    cfg = VisionConfig(pool_grid=(2, 4), pool=pool)
    cfg.tower.train_mode = "full"
    encoder = VisionEncoder(cfg, d_model=64)
    hidden = torch.zeros(5, 4 * 8, 64)  # 5 frames, a 4x8 patch grid (64x128 px at patch 16)
    hidden[:, 1 * 8 + 3, 0] = 10.0  # patch (row 1, col 3): token (0, 1) of the pooled 2x4 grid
    encoder.tower, encoder.patch_size = _GridTower(hidden, 16), 16
    with torch.no_grad():
        encoder.proj.weight.copy_(torch.eye(64))
        encoder.proj.bias.zero_()
        encoder.frame_embedding.zero_()
    tokens = encoder(torch.zeros(1, 5, 3, 64, 128, dtype=torch.uint8))
    assert tokens.shape == (1, 40, 64)
    per_frame = tokens.reshape(5, 8, 64)[:, :, 0]
    assert torch.allclose(per_frame[:, 1], torch.full((5,), expected))
    assert per_frame[:, [0, 2, 3, 4, 5, 6, 7]].abs().max() == 0
    with pytest.raises(ConfigError, match="model.vla.vision.pool"):
        VisionConfig(pool="median")


def test_forward_and_rollout_shapes(batch):
    torch.manual_seed(0)
    model = VLA()
    out = model(batch)
    assert out["delta"].shape == (3, 50, 2) and out["accel_logits"].shape[:2] == (3, 50)
    assert out["tl_presence_logit"].shape == (3,) and out["sl_orient_hat"].shape == (3, 2)
    roll = model.eval().rollout(batch)
    assert roll["future_delta"].shape == (3, 50, 2) and roll["future_delta"].dtype == torch.float32


def test_rule_heads_read_states_that_depend_on_the_context(batch):
    torch.manual_seed(0)
    model = VLA().eval()
    a = model.rollout(batch)["tl_presence_logit"]
    changed = dict(batch, images=batch["images"].flip(-1))
    b = model.rollout(changed)["tl_presence_logit"]
    assert not torch.allclose(a, b)  # placeholders are identical; their states are not


def test_camera_less_mode_never_reads_images(batch):
    torch.manual_seed(0)
    model = VLA(VLAConfig(vision=VisionConfig(enabled=False))).eval()
    without = {k: v for k, v in batch.items() if k != "images"}
    assert torch.equal(model.rollout(batch)["future_delta"], model.rollout(without)["future_delta"])
    with pytest.raises(KeyError, match="vision.enabled"):
        VLA().rollout(without)


def test_tower_loads_from_a_local_save_pretrained_directory(tmp_path):
    torch.manual_seed(0)
    config = AutoConfig.for_model("qwen3", **_tiny_qwen3())
    original = AutoModel.from_config(config)
    original.save_pretrained(tmp_path / "llm")
    loaded = build_tower(TowerConfig(pretrained_path=str(tmp_path / "llm"), train_mode="full"))
    for (n1, p1), (n2, p2) in zip(original.state_dict().items(), loaded.state_dict().items()):
        assert n1 == n2 and torch.equal(p1, p2)
    x = torch.randn(1, 7, 64)
    assert torch.allclose(original(inputs_embeds=x).last_hidden_state, loaded(inputs_embeds=x).last_hidden_state)


def test_vision_tower_loads_from_a_full_siglip_directory(tmp_path):
    from transformers import SiglipConfig, SiglipModel

    cfg = SiglipConfig(vision_config=VisionConfig().tower.config,
                       text_config={"hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 1,
                                    "num_attention_heads": 2, "vocab_size": 50})
    SiglipModel(cfg).save_pretrained(tmp_path / "siglip")
    tower = build_tower(TowerConfig(pretrained_path=str(tmp_path / "siglip"), train_mode="frozen",
                                    lora_targets=["q_proj"]), vision=True)
    out = tower(pixel_values=torch.randn(2, 3, 64, 128), interpolate_pos_encoding=True).last_hidden_state
    assert out.shape == (2, 32, 64)
    assert not any(p.requires_grad for p in tower.parameters())


def test_missing_pretrained_path_names_the_path(tmp_path):
    missing = tmp_path / "no_such_model"
    with pytest.raises(FileNotFoundError, match="no_such_model"):
        build_tower(TowerConfig(pretrained_path=str(missing)))


def test_train_modes():
    lora = build_tower(TowerConfig(config=_tiny_qwen3(), train_mode="lora", lora=LoraSettings(rank=4)))
    trainable = [n for n, p in lora.named_parameters() if p.requires_grad]
    assert trainable and all("lora_" in n for n in trainable)
    assert {n.split(".")[-4] for n in trainable} == {"q_proj", "k_proj", "v_proj", "o_proj"}
    full = build_tower(TowerConfig(config=_tiny_qwen3(), train_mode="full"))
    frozen = [n for n, p in full.named_parameters() if not p.requires_grad]
    assert frozen == ["embed_tokens.weight"]  # fed inputs_embeds: the token table is never used
    with pytest.raises(ValueError, match="train_mode"):
        build_tower(TowerConfig(config=_tiny_qwen3(), train_mode="half"))
    vision = VLA(VLAConfig()).vision.tower
    assert any("lora_" in n for n, p in vision.named_parameters() if p.requires_grad)


def test_every_trainable_parameter_gets_a_gradient(batch):
    # DDP runs without find_unused_parameters: nothing trainable may be left out of the loss.
    from redlight.losses import LossConfig, total_loss

    for aux in (AuxTaskConfig(), AuxTaskConfig(tl=False, sl=False)):
        model = VLA(VLAConfig(aux=aux, llm=TowerConfig(config=_tiny_qwen3(), train_mode="full")))
        total_loss(model(batch), batch, LossConfig(), model.cfg.decoder)["loss"].backward()
        missing = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
        assert not missing, missing


def test_the_vision_towers_unused_pooling_head_is_frozen_and_never_run(batch):
    model = VLA(VLAConfig())
    head = model.vision.tower.head
    calls = []
    head.register_forward_hook(lambda *args: calls.append(1))
    model(batch)
    assert not calls and not any(p.requires_grad for p in head.parameters())
    assert "head.probe" in dict(model.vision.tower.named_parameters())  # still there: pretrained weights load


def test_the_oracle_reads_exactly_the_fields_it_documents(batch):
    from redlight.data.schema import ORACLE_INPUT_FIELDS
    from redlight.model.oracle import OracleConfig

    assert set(ORACLE_INPUT_FIELDS) == {"tl_state", "stop_line_present", "stop_line_rho", "stop_line_sincos"}
    assert [n for n, _, _ in VLA(VLAConfig(oracle=OracleConfig(enabled=True))).bus.segments] == [
        "vision", "ego", "route", "oracle", "rule", "query"]
    camera_less = VisionConfig(enabled=False)  # the oracle needs no pixels; this keeps the test fast
    torch.manual_seed(0)
    oracle = VLA(VLAConfig(vision=camera_less, oracle=OracleConfig(enabled=True))).eval()
    torch.manual_seed(0)
    plain = VLA(VLAConfig(vision=camera_less)).eval()
    base = oracle.rollout(batch)["future_delta"]
    for name, change in (("tl_state", lambda v: (v + 1) % 3), ("stop_line_present", lambda v: ~v),
                         ("stop_line_rho", lambda v: v + 7.0), ("stop_line_sincos", lambda v: v.flip(-1))):
        if name in ("stop_line_rho", "stop_line_sincos"):  # only a capped line enters: make one present
            batch = dict(batch, stop_line_present=torch.ones_like(batch["stop_line_present"]),
                         stop_line_rho=torch.full_like(batch["stop_line_rho"], 15.0))
            base = oracle.rollout(batch)["future_delta"]
        changed = dict(batch, **{name: change(batch[name])})
        assert not torch.allclose(oracle.rollout(changed)["future_delta"], base), name
        assert torch.equal(plain.rollout(changed)["future_delta"], plain.rollout(batch)["future_delta"]), name
    raw = dict(batch, tl_any_raw=~batch["tl_any_raw"], tl_ego_relevant_raw=~batch["tl_ego_relevant_raw"])
    assert torch.equal(oracle.rollout(raw)["future_delta"], oracle.rollout(batch)["future_delta"])


def test_the_oracle_on_data_without_a_rule_field_names_it(batch):
    from redlight.model.oracle import OracleConfig

    model = VLA(VLAConfig(oracle=OracleConfig(enabled=True)))
    with pytest.raises(KeyError, match="model.vla.oracle.enabled.*'stop_line_rho'"):
        model.rollout({k: v for k, v in batch.items() if k != "stop_line_rho"})


@pytest.mark.slow
def test_br_in_training_logs_the_weights_of_the_batch_it_trained_on(tiny_dataset, tmp_path):
    import lightning as L

    from redlight.data.datamodule import DrivingDataModule
    from redlight.losses import LossConfig
    from redlight.module import RedLightModule
    from redlight.reweighting import ReweightingConfig, behavior_weights

    checks = []

    class Check(L.Callback):
        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            expected = behavior_weights(batch["future_delta"].float(), batch["future_mask"], batch["v0"].float(),
                                        pl_module.loss_config.reweighting, fields=batch)
            logged = trainer.callback_metrics
            checks.append((logged["train/weight_mean"].item(), expected.mean().item(),
                           logged["train/weight_max"].item(), expected.max().item()))

    module = RedLightModule(vla=VLAConfig(vision=VisionConfig(enabled=False)),
                            loss=LossConfig(reweighting=ReweightingConfig(weighters=["dccl", "accl"])))
    trainer = L.Trainer(max_steps=6, limit_val_batches=0, logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, use_distributed_sampler=False, log_every_n_steps=1,
                        callbacks=[Check()], default_root_dir=tmp_path)
    trainer.fit(module, datamodule=DrivingDataModule(str(tiny_dataset), batch_size=16, camera_less=True))
    assert len(checks) == 6
    for mean, expected_mean, top, expected_top in checks:
        assert mean == pytest.approx(expected_mean) and top == expected_top
    assert any(top > 1.0 for _, _, top, _ in checks), "some training batch must fire a trigger"


def test_history_dropout_hides_the_history_in_training_only_and_moves_no_other_start(batch):
    from redlight.model.encoders import ContextConfig, drop_history

    off = VLA(VLAConfig())
    assert off.ego_dropped is None and not any("ego_dropped" in k for k in off.state_dict())
    on = VLA(VLAConfig(context=ContextConfig(history_dropout=1.0)))
    assert "ego_dropped" in dict(on.named_parameters())
    shared = off.state_dict()
    assert all(torch.equal(v, shared[k]) for k, v in on.state_dict().items() if k in shared)  # common random numbers
    other = dict(batch, ego_history=batch["ego_history"].flip(0) + 1.0)
    on.train()
    assert torch.equal(on.encode(batch), on.encode(other))  # every history dropped: the bus never sees it
    on.eval()
    assert not torch.allclose(on.encode(batch), on.encode(other))  # inference always reads it
    assert torch.equal(on.encode(batch), off.eval().encode(batch))  # and is the model without the option
    # The share dropped is the configured probability (4,000 samples: 0.5 +- 0.025 at 3 sigma is 0.024).
    torch.manual_seed(0)
    tokens, dropped = torch.zeros(4000, 4, 8), torch.ones(4, 8)
    share = drop_history(tokens, dropped, 0.5)[:, 0, 0].mean()
    assert abs(float(share) - 0.5) < 0.025
    assert torch.equal(drop_history(tokens, dropped, 0.0), tokens)
    with pytest.raises(ConfigError, match=r"model\.vla\.context\.history_dropout=1\.5"):
        ContextConfig(history_dropout=1.5)


def test_every_parameter_gets_a_gradient_with_history_dropout(batch):
    from redlight.losses import LossConfig, total_loss
    from redlight.model.encoders import ContextConfig

    for p in (0.0 + 1e-9, 1.0):  # none dropped, all dropped: both kinds of token stay in the graph
        model = VLA(VLAConfig(context=ContextConfig(history_dropout=p),
                              llm=TowerConfig(config=_tiny_qwen3(), train_mode="full"))).train()
        total_loss(model(batch), batch, LossConfig(), model.cfg.decoder)["loss"].backward()
        missing = [n for n, q in model.named_parameters() if q.requires_grad and q.grad is None]
        assert not missing, missing
