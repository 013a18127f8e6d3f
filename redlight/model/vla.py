"""The VLA: the token bus and the forward pass.

Bus order (one place builds it; ``TokenBus`` documents the slots)::

    [vision: 5 frames x rows*cols][ego: ego_tokens][route: route_tokens + goal][oracle: 2, bound only]
    [rule: n_tl + n_sl][queries]

(``aux.slot: after_vision`` moves the rule tokens to right after the vision tokens.)

The LLM runs causally over the whole bus once per planning query; its hidden states (not text) are used.
Rule slots come after all context and before the action queries, so the rule heads read states that have
attended to the whole context, and the queries can attend to the rule tokens too. The action decoder
cross-attends to the states at the query slots.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from redlight.data.schema import IMAGE_FRAMES
from redlight.errors import ConfigKeyError
from redlight.model.action_decoder import ActionDecoder, DecoderConfig
from redlight.model.backbone import TowerConfig, build_tower, hidden_size
from redlight.model.encoders import (
    ContextConfig,
    EgoEncoder,
    RouteEncoder,
    VisionConfig,
    VisionEncoder,
    drop_history,
)
from redlight.model.init import run_seed, seeded_init
from redlight.model.oracle import OracleConfig, OracleEncoder
from redlight.model.rule_tokens import AuxTaskConfig, RuleTokens


def _tiny_qwen3() -> dict:
    return {"hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 2, "num_attention_heads": 4,
            "num_key_value_heads": 2, "head_dim": 16, "vocab_size": 16, "max_position_embeddings": 512}


@dataclass
class VLAConfig:
    """The whole model.

    Attributes:
        vision: the vision tower and its token reduction (``vision.enabled: false`` = camera-less).
        llm: the causal LM (Qwen3 family by default; any AutoConfig causal LM's base model).
        context: ego-history and route token counts.
        aux: rule tokens and heads.
        decoder: the motion-token action decoder.
        action_queries: learned query tokens at the end of the bus.
        oracle: the privileged ceiling bound: perception's rule state as input tokens (off for every condition
            of the method; ``experiments/oracle.yaml`` turns it on).
        init_seed: the seed of the initial weights; each module draws from its own generator seeded from
            (this, its path), so toggling one module never moves another's start (``model/init.py``). None:
            the process's seed (``seed_everything``).
    """

    vision: VisionConfig = field(default_factory=VisionConfig)
    llm: TowerConfig = field(default_factory=lambda: TowerConfig(model_type="qwen3", config=_tiny_qwen3()))
    context: ContextConfig = field(default_factory=ContextConfig)
    aux: AuxTaskConfig = field(default_factory=AuxTaskConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    action_queries: int = 4
    oracle: OracleConfig = field(default_factory=OracleConfig)
    init_seed: int | None = None


@dataclass(frozen=True)
class TokenBus:
    """Segment name -> (start, length) on the bus, in order."""

    segments: tuple[tuple[str, int, int], ...]

    @classmethod
    def build(cls, lengths: list[tuple[str, int]]) -> TokenBus:
        out, start = [], 0
        for name, length in lengths:
            if length:
                out.append((name, start, length))
                start += length
        return cls(tuple(out))

    @property
    def length(self) -> int:
        return sum(n for _, _, n in self.segments)

    def slots(self, name: str) -> slice:
        for seg, start, length in self.segments:
            if seg == name:
                return slice(start, start + length)
        return slice(0, 0)


class VLA(nn.Module):
    """Vision-language-action policy.

    Reads only ``redlight.data.schema.MODEL_INPUT_FIELDS`` of a batch (plus ``future_delta`` for teacher
    forcing in ``forward``); light and stop-line fields are targets and never reach the bus, except through
    the oracle bound's ``OracleEncoder`` when ``cfg.oracle.enabled``.
    """

    def __init__(self, cfg: VLAConfig | None = None):
        super().__init__()
        cfg = cfg or VLAConfig()
        self.cfg = cfg
        seed = run_seed(cfg.init_seed)
        # One generator per module path (common random numbers across conditions, model/init.py).
        with seeded_init(seed, "llm"):
            self.llm = build_tower(cfg.llm)
        d = hidden_size(self.llm)
        with seeded_init(seed, "vision"):
            self.vision = VisionEncoder(cfg.vision, d) if cfg.vision.enabled else None
        with seeded_init(seed, "ego"):
            self.ego = EgoEncoder(cfg.context.ego_tokens, d)
        self.ego_dropped = None  # context.history_dropout's "no history" tokens; absent when it is off
        if cfg.context.history_dropout > 0:
            with seeded_init(seed, "ego_dropped"):
                self.ego_dropped = nn.Parameter(torch.randn(cfg.context.ego_tokens, d) * 0.02)
        with seeded_init(seed, "route"):
            self.route = RouteEncoder(cfg.context.route_tokens, d)
        with seeded_init(seed, "rules"):
            self.rules = RuleTokens(cfg.aux, d)
        with seeded_init(seed, "queries"):
            self.queries = nn.Parameter(torch.zeros(cfg.action_queries, d))
            nn.init.normal_(self.queries, std=0.02)
        self.segment_embedding = nn.Parameter(torch.zeros(5, d))  # vision, ego, route, rule, query
        with seeded_init(seed, "oracle"):
            self.oracle = OracleEncoder(cfg.oracle, d) if cfg.oracle.enabled else None
        with seeded_init(seed, "decoder"):
            self.decoder = ActionDecoder(cfg.decoder, d)
        vision_tokens = IMAGE_FRAMES * cfg.vision.tokens_per_frame if cfg.vision.enabled else 0
        self.bus = TokenBus.build([(name, {
            "vision": vision_tokens, "ego": cfg.context.ego_tokens, "route": cfg.context.route_tokens + 1,
            "oracle": OracleEncoder.tokens if cfg.oracle.enabled else 0, "rule": self.rules.count,
            "query": cfg.action_queries}[name]) for name in self.segment_order()])

    def segment_order(self) -> tuple[str, ...]:
        """The bus's segments in order (``aux.slot`` moves the rule tokens)."""
        if self.cfg.aux.slot == "after_vision":
            return ("vision", "rule", "ego", "route", "oracle", "query")
        return ("vision", "ego", "route", "oracle", "rule", "query")

    def rule_slots(self) -> slice:
        """Bus positions of the rule tokens (TL first, then SL)."""
        return self.bus.slots("rule")

    def query_slots(self) -> slice:
        return self.bus.slots("query")

    def encode(self, batch: dict) -> Tensor:
        """Run the LLM over the bus. Returns the fused hidden states (B, bus.length, d)."""
        b = batch["ego_history"].shape[0]
        parts: dict[str, Tensor] = {}
        if self.vision is not None:
            if "images" not in batch:
                raise ConfigKeyError("model.vla.vision.enabled is true but the batch has no 'images' "
                               "(set model.vla.vision.enabled: false for camera-less data)")
            parts["vision"] = self.vision(batch["images"]) + self.segment_embedding[0]
        ego = self.ego(batch["ego_history"])
        if self.training and self.ego_dropped is not None:
            ego = drop_history(ego, self.ego_dropped, self.cfg.context.history_dropout)
        parts["ego"] = ego + self.segment_embedding[1]
        parts["route"] = self.route(batch["route"], batch["goal"]) + self.segment_embedding[2]
        if self.oracle is not None:
            parts["oracle"] = self.oracle(batch)
        if self.rules.count:
            parts["rule"] = self.rules.tokens(b) + self.segment_embedding[3]
        parts["query"] = self.queries.unsqueeze(0).expand(b, -1, -1) + self.segment_embedding[4]
        bus = torch.cat([parts[name] for name in self.segment_order() if name in parts], dim=1)
        bus = bus.to(next(self.llm.parameters()).dtype) if not torch.is_autocast_enabled() else bus
        return self.llm(inputs_embeds=bus).last_hidden_state

    def forward(self, batch: dict) -> dict[str, Tensor]:
        """Teacher-forced pass for training: decoder outputs plus rule-head outputs."""
        hidden = self.encode(batch)
        out = self.decoder(hidden[:, self.query_slots()], batch["future_delta"], batch["v0"], batch["ego_history"])
        out.update(self.rules(hidden[:, self.rule_slots()]))
        return out

    @torch.no_grad()
    def rollout(self, batch: dict) -> dict[str, Tensor]:
        """Inference: ``future_delta`` (B, 50, 2) metres rolled out autoregressively, plus rule-head outputs."""
        hidden = self.encode(batch)
        out = {"future_delta": self.decoder.rollout(hidden[:, self.query_slots()], batch["v0"], batch["ego_history"])}
        out.update(self.rules(hidden[:, self.rule_slots()]))
        return out
