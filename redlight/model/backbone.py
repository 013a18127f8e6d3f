"""transformers towers built from a config or loaded from a local directory, plus LoRA through peft.

Nothing here touches a model hub: ``pretrained_path`` must be a local directory written by
``save_pretrained``; a missing one fails with an error that names it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import torch
from peft import LoraConfig, inject_adapter_in_model
from transformers import AutoConfig, AutoModel, PreTrainedModel

from redlight.errors import ConfigError, InputNotFoundError

TrainMode = Literal["frozen", "lora", "full"]


@dataclass
class LoraSettings:
    """LoRA hyper-parameters (peft).

    Attributes:
        rank: adapter rank r.
        alpha: scaling numerator (the update is scaled by alpha / r).
        dropout: dropout on the adapter input.
    """

    rank: int = 8
    alpha: float = 16.0
    dropout: float = 0.05


@dataclass
class TowerConfig:
    """One transformers tower.

    Attributes:
        model_type: a transformers model type for ``AutoConfig.for_model`` (e.g. ``qwen3``,
            ``siglip_vision_model``); ignored when ``pretrained_path`` is set.
        config: keyword arguments of that config class (sizes, layers, heads ...).
        pretrained_path: local directory written by ``save_pretrained``; None random-initialises from
            ``config``. Never a hub id.
        train_mode: ``frozen`` (no gradients), ``lora`` (peft adapters on ``lora_targets``, base frozen) or
            ``full``.
        lora_targets: module-name suffixes that receive adapters.
        lora: adapter hyper-parameters.
    """

    model_type: str = "qwen3"
    config: dict = field(default_factory=dict)
    pretrained_path: str | None = None
    train_mode: TrainMode = "lora"
    lora_targets: list[str] = field(default_factory=lambda: ["q_proj", "k_proj", "v_proj", "o_proj"])
    lora: LoraSettings = field(default_factory=LoraSettings)


def _unwrap_vision(model: PreTrainedModel) -> torch.nn.Module:
    """A full image-text model (e.g. SiglipModel) contributes only its vision tower."""
    if hasattr(model, "vision_model") and not getattr(model.config, "model_type", "").endswith("vision_model"):
        return model.vision_model
    return model


def build_tower(cfg: TowerConfig, vision: bool = False) -> torch.nn.Module:
    """Build (or load) one tower and apply its train mode. Returns the bare transformers module."""
    if cfg.pretrained_path is not None:
        path = Path(cfg.pretrained_path).expanduser()
        if not path.is_dir() or not (path / "config.json").is_file():
            raise InputNotFoundError(
                f"pretrained_path {str(path)!r}: no such local model directory (expected config.json from "
                "save_pretrained there); redlight never downloads weights"
            )
        model = AutoModel.from_pretrained(str(path), local_files_only=True)
    else:
        config = AutoConfig.for_model(cfg.model_type, **cfg.config)
        model = AutoModel.from_config(config)
    if vision:
        model = _unwrap_vision(model)
    if cfg.train_mode == "frozen":
        model.requires_grad_(False)
    elif cfg.train_mode == "lora":
        lora = LoraConfig(r=cfg.lora.rank, lora_alpha=cfg.lora.alpha, lora_dropout=cfg.lora.dropout,
                          target_modules=list(cfg.lora_targets))
        model = inject_adapter_in_model(lora, model)
    elif cfg.train_mode != "full":
        raise ConfigError(f"train_mode={cfg.train_mode!r}: expected 'frozen', 'lora' or 'full'")
    _freeze_unused(model, vision)
    return model


def _freeze_unused(model: torch.nn.Module, vision: bool) -> None:
    """Parameters the VLA never uses get no gradient, so DDP needs no unused-parameter search: the LLM is fed
    ``inputs_embeds`` (its token embedding is unused) and the vision tower is read at its last hidden state
    (a pooling ``head``, as in SigLIP, is unused: it is frozen and, where the model has the switch, not run,
    which saves ~15% of the tiny tower's step at patch 8; its weights still load and save)."""
    if not vision and hasattr(model, "get_input_embeddings") and model.get_input_embeddings() is not None:
        model.get_input_embeddings().requires_grad_(False)
    if vision and isinstance(getattr(model, "head", None), torch.nn.Module):
        model.head.requires_grad_(False)
        if isinstance(getattr(model, "use_head", None), bool):
            model.use_head = False


def hidden_size(model: torch.nn.Module) -> int:
    return int(model.config.hidden_size)
