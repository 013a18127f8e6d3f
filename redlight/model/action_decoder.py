"""A SMART-style autoregressive action decoder over motion tokens.

The 50-step future is cut into chunks of ``chunk_len`` steps (default 5 steps = 0.5 s, so 10 motion
tokens). Token k is the embedding of chunk k-1's displacements (a start token built from v0 for k = 0).
A causal transformer decoder runs over the motion tokens and cross-attends to the fused LLM states at the
action-query slots. Each token predicts, for every step of its chunk, logits over discretised longitudinal
acceleration bins and heading-change bins (auxiliary classification terms), and the chunk's motion.

What the motion tokens see in training (``DecoderConfig.training``):

- ``teacher_forcing``: the expert's previous chunks. Every chunk after the first then only continues the
  expert's own prefix, so the context barely matters and errors compound in the rollout (measured: see the
  README).
- ``noisy_teacher``: the expert's chunks with Gaussian speed noise (SMART's perturbation of teacher-forced
  tokens, for continuous tokens).
- ``rollout``: the decoder's own autoregressive rollout, without gradient, then one pass on those inputs
  against the expert's chunks (self-generated inputs, as in closed-loop fine-tuning of tokenised traffic
  models such as CAT-K, without its top-K token selection since these tokens are continuous). Training and
  inference see the same kind of input.
- ``context_only``: no motion inputs at all (every token sees only its position and v0); the rollout is then
  one parallel pass, so training and inference match exactly.

How a token's output becomes motion (``DecoderConfig.output``):

- ``delta``: a free displacement per step.
- ``kinematic``: per chunk, the longitudinal acceleration and the path curvature at its end, each moving
  from the previous chunk's end (chunk 0 starts at the current acceleration and curvature of the ego
  history) by at most ``jerk_max`` and ``curvature_rate_max`` per second, interpolated linearly within the
  chunk and integrated: v_t = max(v_{t-1} + a_t·DT, 0), ψ_t = ψ_{t-1} + κ_t·v_t·DT,
  Δ_t = v_t·DT·(cos ψ_t, sin ψ_t). Acceleration is continuous and jerk bounded by construction, so a
  controller can follow the plan.

What a kinematic token's two outputs mean (``DecoderConfig.kinematic_targets``):

- ``residual``: bounded *changes* of acceleration and curvature, summed from the measured start state. An
  output of zero continues the ego's current acceleration and curvature, so continuing them is the
  decoder's default answer. Expert data rewards that default almost everywhere, and in closed loop it
  closes a loop: whatever curvature or acceleration the vehicle is driving with comes back as the next
  plan's start state and is continued. Measured on the seed-0 2x2 at 600 steps (docs/decoder.md): a
  history curvature change of 0.005 1/m moved the 3 s plan by 94% of a pure continuation, while a 1 m
  shift of the route moved it by 0.003-0.05 m; 56-100% of the full closed loop's drives left the road.
- ``absolute``: the *targets* of each chunk's end acceleration and curvature
  (``ACCEL_TARGET_SCALE`` and ``CURVATURE_TARGET_SCALE`` per unit of output), approached from the previous
  chunk's end under the same jerk and curvature-rate limits (a smooth limiter, step·tanh(gap/step), so a
  target beyond one chunk's reach still gets a gradient, as a clamp's would not). The measured state is
  where the plan starts, not what it continues.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Literal

import torch
from torch import Tensor, nn

from redlight.data.schema import FUTURE_STEPS
from redlight.errors import ConfigError
from redlight.kinematics import DT, headings, history_curvature, speeds_with_v0, wrap_angle
from redlight.model.encoders import SPEED_SCALE

REST_SPEED = 1.0
"""m/s: below it the ego is at rest (the metrics' ``stop_speed``), where ``rest_hold_m`` applies."""
ACCEL_TARGET_SCALE = 4.0
"""m/s²: ``kinematic_targets="absolute"``: a network output of 1 asks for this acceleration."""
CURVATURE_TARGET_SCALE = 0.05
"""1/m: ``kinematic_targets="absolute"``: a network output of 1 asks for this curvature (a 20 m radius)."""
LAUNCH_ACCEL = 0.5
"""m/s²: ``rest_mode="most_probable"``: a step whose acceleration is at least this is a step of moving off.
It is the upper edge of the default bins' rest bin [0, 0.5): a logged vehicle at rest has exactly 0."""
RestMode = Literal["regressed", "most_probable"]
HOLD_DECEL = 2.0
"""m/s²: ``rest_mode="most_probable"``: a hold from a speed below ``REST_SPEED`` is a stop at this constant
deceleration along the heading (at most 0.25 m, in at most 0.5 s); from a standstill it is no motion."""
DecoderTraining = Literal["teacher_forcing", "noisy_teacher", "rollout", "context_only"]
DecoderOutput = Literal["delta", "kinematic"]
KinematicTargets = Literal["residual", "absolute"]


@dataclass
class DecoderConfig:
    """The motion-token decoder.

    Attributes:
        chunk_len: steps per motion token (50 must split evenly).
        d_model: decoder width.
        layers: decoder layers.
        heads: attention heads.
        accel_bins: number of longitudinal-acceleration bins.
        accel_range: bin range (m/s²); values outside fall in the end bins.
        heading_bins: number of heading-change bins.
        heading_range: per-step heading-change range (rad).
        dropout: dropout inside the decoder.
        training: what the motion tokens receive in training (see the module docstring):
            ``teacher_forcing``, ``noisy_teacher``, ``rollout`` or ``context_only``. The default was chosen
            by measurement (README, "Decoder training").
        output: ``kinematic`` (smooth by construction) or ``delta`` (free per-step displacements).
        input_noise: ``noisy_teacher``'s noise: std of the per-step speed perturbation (m/s).
        jerk_max: ``kinematic``: the most the acceleration moves per second (m/s³).
        curvature_rate_max: ``kinematic``: the most the curvature moves per second (1/(m·s)).
        curvature_range: ``kinematic``: bounds of the path curvature (1/m).
        rest_hold_m: inference only: a plan from rest (v0 below 1 m/s) whose 5 s travel is below this (m)
            becomes a hold (no motion). Where the inputs leave "hold" and a rare "launch soon" apart (a red
            wait the policy cannot time), the regression plans their mean, a slow roll (measured: median
            0.69 m in 5 s at red waits the expert holds), which the closed loop follows over the line; this
            chooses the hold mode instead. 0 (the default) keeps every plan as regressed.
        rest_mode: inference only: what a plan from rest (v0 below 1 m/s) is. ``regressed``: the regression's
            plan. ``most_probable`` (the default): the decoder's acceleration head chooses the mode of the first
            chunk (the part the closed loop executes before it replans): the plan is a hold (a stop at
            ``HOLD_DECEL``; no motion from a standstill) unless
            the head gives the chunk's last step an acceleration of at least ``LAUNCH_ACCEL`` with probability
            at least one half; then it is the regressed plan. The last step, because a launch is jerk-limited:
            the logged drivers' first steps of moving off fall in the rest bin (median accelerations 0, 0, 0.6,
            1.2, 1.5 m/s² over a launch's first five steps), so only the chunk's end says whether it has begun.
            Where the inputs leave "hold" and "launch soon" apart, the regression's mean is a slow roll that
            crosses a line on red or stalls after green (docs/decoder.md); the head, trained on the same
            frames as a classifier, keeps the two apart. Applied after ``rest_hold_m``.
        kinematic_targets: ``kinematic``: ``absolute`` (the default: each chunk's outputs are the targets its
            end approaches under the limits) or ``residual`` (they are changes from the previous chunk's end,
            starting from the measured state, so an output of zero continues it; the default until the
            closed-loop measurement in docs/decoder.md). See the module docstring for why it decides the
            closed loop.
    """

    chunk_len: int = 5
    d_model: int = 64
    layers: int = 2
    heads: int = 4
    accel_bins: int = 24
    accel_range: tuple[float, float] = (-8.0, 4.0)
    heading_bins: int = 17
    heading_range: tuple[float, float] = (-0.08, 0.08)
    dropout: float = 0.0
    training: DecoderTraining = "teacher_forcing"
    output: DecoderOutput = "kinematic"
    input_noise: float = 0.5
    jerk_max: float = 4.0
    curvature_rate_max: float = 0.2
    curvature_range: tuple[float, float] = (-0.2, 0.2)
    rest_hold_m: float = 0.0
    rest_mode: RestMode = "most_probable"
    kinematic_targets: KinematicTargets = "absolute"

    STORED_DEFAULTS: ClassVar[dict[str, str]] = {"kinematic_targets": "residual", "rest_mode": "regressed"}
    """What a stored config (a checkpoint's hparams) that lacks a field meant: checkpoints made before
    ``kinematic_targets`` existed were trained residual, and must not load as absolute; those made before
    ``rest_mode`` existed planned from rest as regressed, and keep their measured numbers."""

    def __post_init__(self):
        if self.training not in ("teacher_forcing", "noisy_teacher", "rollout", "context_only"):
            raise ConfigError(f"model.vla.decoder.training={self.training!r}: expected teacher_forcing, "
                             "noisy_teacher, rollout or context_only")
        if self.output not in ("delta", "kinematic"):
            raise ConfigError(f"model.vla.decoder.output={self.output!r}: expected delta or kinematic")
        if self.kinematic_targets not in ("residual", "absolute"):
            raise ConfigError(f"model.vla.decoder.kinematic_targets={self.kinematic_targets!r}: expected residual "
                             "or absolute")
        if self.rest_mode not in ("regressed", "most_probable"):
            raise ConfigError(f"model.vla.decoder.rest_mode={self.rest_mode!r}: expected regressed or most_probable")
        if self.rest_hold_m < 0:
            raise ConfigError(f"model.vla.decoder.rest_hold_m={self.rest_hold_m}: must be >= 0")


def _bin(values: Tensor, low: float, high: float, bins: int) -> Tensor:
    scaled = (values - low) / (high - low) * bins
    return scaled.floor().clamp(0, bins - 1).long()


def motion_targets(future_delta: Tensor, v0: Tensor, cfg: DecoderConfig) -> tuple[Tensor, Tensor]:
    """Per-step class targets: (accel bin, heading-change bin), each (B, T) int64.

    Step t's acceleration is (s_t - s_{t-1}) / DT with s_0 = v0; its heading change is ψ_t - ψ_{t-1} with
    ψ_0 = 0 (the ego x-axis at t0).
    """
    speeds = speeds_with_v0(future_delta, v0)
    accel = (speeds[:, 1:] - speeds[:, :-1]) / DT
    psi = headings(future_delta)
    dpsi = wrap_angle(psi - torch.cat([torch.zeros_like(psi[:, :1]), psi[:, :-1]], dim=1))
    return (_bin(accel, *cfg.accel_range, cfg.accel_bins), _bin(dpsi, *cfg.heading_range, cfg.heading_bins))


def start_state(ego_history: Tensor) -> tuple[Tensor, Tensor]:
    """The kinematic rollout's initial acceleration (m/s², along x at t0) and curvature (1/m) from the last
    history row: (B,) each."""
    return ego_history[:, -1, 2].float(), history_curvature(ego_history.float())


def integrate_kinematic(accel_end: Tensor, kappa_end: Tensor, v0: Tensor, a0: Tensor, kappa0: Tensor,
                        chunk_len: int) -> Tensor:
    """Per-step displacements (B, K·chunk_len, 2) m from each chunk's end acceleration (B, K) m/s² and end
    curvature (B, K) 1/m, interpolated linearly within chunks from the previous chunk's end (chunk 0 from
    ``a0``, ``kappa0``), with v_t = max(v_{t-1} + a_t·DT, 0) from ``v0`` (m/s).

    The clamp at zero is applied in closed form (the Lindley recursion: v_t = S_t - min(0, min_{s<=t} S_s)
    with S_t = v0 + Σ a·DT), so the whole integration is parallel over steps.
    """
    b, k = accel_end.shape
    frac = (torch.arange(1, chunk_len + 1, device=accel_end.device, dtype=accel_end.dtype) / chunk_len)

    def interpolate(start: Tensor, ends: Tensor) -> Tensor:
        starts = torch.cat([start[:, None], ends[:, :-1]], dim=1)
        return (starts[..., None] + (ends - starts)[..., None] * frac).reshape(b, k * chunk_len)

    accel = interpolate(a0.to(accel_end.dtype), accel_end)
    kappa = interpolate(kappa0.to(kappa_end.dtype), kappa_end)
    free = v0.to(accel.dtype)[:, None] + torch.cumsum(accel * DT, dim=1)
    speed = free - torch.cummin(free, dim=1).values.clamp_max(0.0)
    psi = torch.cumsum(kappa * speed * DT, dim=1)
    return torch.stack([speed * DT * torch.cos(psi), speed * DT * torch.sin(psi)], dim=-1)


def chunk_ends(cfg: DecoderConfig, motion: Tensor, a0: Tensor, kappa0: Tensor) -> tuple[Tensor, Tensor]:
    """Each chunk's end acceleration (B, K) m/s² and curvature (B, K) 1/m from the tokens' two kinematic
    outputs ``motion`` (B, K, 2) and the measured start state ``a0``, ``kappa0`` (B,), per
    ``cfg.kinematic_targets``. Either way a chunk's end moves from the previous one's by at most
    ``jerk_max`` and ``curvature_rate_max`` times the chunk's duration, and stays within the ranges."""
    chunk_s = cfg.chunk_len * DT
    a_step, k_step = cfg.jerk_max * chunk_s, cfg.curvature_rate_max * chunk_s
    if cfg.kinematic_targets == "residual":
        accel = a0[:, None] + torch.cumsum(torch.tanh(motion[..., 0]) * a_step, dim=1)
        kappa = kappa0[:, None] + torch.cumsum(torch.tanh(motion[..., 1]) * k_step, dim=1)
        return accel.clamp(*cfg.accel_range), kappa.clamp(*cfg.curvature_range)
    a_target, k_target = motion[..., 0] * ACCEL_TARGET_SCALE, motion[..., 1] * CURVATURE_TARGET_SCALE
    a, k = a0.to(motion.dtype), kappa0.to(motion.dtype)
    accel, kappa = [], []
    for j in range(motion.shape[1]):
        # step·tanh(gap/step): about the gap when it is small, at most one step; unlike a clamp it passes a
        # gradient to a target beyond the step.
        a = (a + a_step * torch.tanh((a_target[:, j] - a) / a_step)).clamp(*cfg.accel_range)
        k = (k + k_step * torch.tanh((k_target[:, j] - k) / k_step)).clamp(*cfg.curvature_range)
        accel.append(a)
        kappa.append(k)
    return torch.stack(accel, dim=1), torch.stack(kappa, dim=1)


def stop_plan(v0: Tensor, steps: int) -> Tensor:
    """A stop from ``v0`` (B,) m/s at ``HOLD_DECEL`` along the t0 heading: (B, steps, 2) m displacements, v_t =
    max(v0 - HOLD_DECEL·t·DT, 0) as in the kinematic integration; all zeros from a standstill."""
    t = torch.arange(1, steps + 1, device=v0.device, dtype=v0.dtype)
    speed = (v0[:, None] - HOLD_DECEL * DT * t).clamp_min(0.0)
    return torch.stack([speed * DT, torch.zeros_like(speed)], dim=-1)


class ActionDecoder(nn.Module):
    """Motion-token decoder. ``forward`` is the training pass (inputs per ``cfg.training``); ``rollout`` is the
    inference pass (autoregressive, or one parallel pass for ``context_only``)."""

    def __init__(self, cfg: DecoderConfig, memory_dim: int):
        super().__init__()
        if FUTURE_STEPS % cfg.chunk_len:
            raise ConfigError(f"decoder.chunk_len={cfg.chunk_len} must divide {FUTURE_STEPS}")
        self.cfg = cfg
        self.n_chunks = FUTURE_STEPS // cfg.chunk_len
        d = cfg.d_model
        self.memory_proj = nn.Linear(memory_dim, d)
        self.motion_embed = nn.Linear(cfg.chunk_len * 2, d)
        self.start_embed = nn.Linear(1, d)
        self.position = nn.Parameter(torch.zeros(self.n_chunks, d))
        nn.init.normal_(self.position, std=0.02)
        layer = nn.TransformerDecoderLayer(d, cfg.heads, 4 * d, cfg.dropout, batch_first=True, norm_first=True)
        self.decoder = nn.TransformerDecoder(layer, cfg.layers)
        self.norm = nn.LayerNorm(d)
        self.n_logits = cfg.accel_bins + cfg.heading_bins
        motion = 2 * cfg.chunk_len if cfg.output == "delta" else 2
        self.out = nn.Linear(d, cfg.chunk_len * self.n_logits + motion)
        mask = torch.triu(torch.full((self.n_chunks, self.n_chunks), float("-inf")), diagonal=1)
        self.register_buffer("causal_mask", mask, persistent=False)

    def _embed(self, prev_chunks: Tensor, v0: Tensor) -> Tensor:
        """(B, K, chunk_len, 2) previous chunks (K <= n_chunks, first is ignored) -> (B, K, d)."""
        b, k = prev_chunks.shape[:2]
        start = self.start_embed(v0.reshape(b, 1, 1).float() / SPEED_SCALE)
        motion = self.motion_embed(prev_chunks[:, 1:].reshape(b, k - 1, self.cfg.chunk_len * 2) / (DT * SPEED_SCALE))
        return torch.cat([start, motion], dim=1) + self.position[:k]

    def _decode(self, tokens: Tensor, memory: Tensor, v0: Tensor, start: tuple[Tensor, Tensor]) -> dict[str, Tensor]:
        b, k = tokens.shape[:2]
        cfg = self.cfg
        hidden = self.decoder(tokens, memory, tgt_mask=self.causal_mask[:k, :k], tgt_is_causal=True)
        raw = self.out(self.norm(hidden))
        logits = raw[..., : cfg.chunk_len * self.n_logits].reshape(b, k * cfg.chunk_len, self.n_logits)
        motion = raw[..., cfg.chunk_len * self.n_logits :]
        if cfg.output == "delta":
            delta = motion.reshape(b, k * cfg.chunk_len, 2)
        else:
            a0, kappa0 = start
            accel_end, kappa_end = chunk_ends(cfg, motion, a0, kappa0)
            delta = integrate_kinematic(accel_end.float(), kappa_end.float(), v0.float(), a0, kappa0, cfg.chunk_len)
        return {"accel_logits": logits[..., : cfg.accel_bins], "heading_logits": logits[..., cfg.accel_bins :],
                "delta": delta}

    def training_inputs(self, memory: Tensor, future_delta: Tensor, v0: Tensor, ego_history: Tensor) -> Tensor:
        """The (B, 50, 2) displacements whose chunks the motion tokens embed in training, per ``cfg.training``
        (token k embeds chunk k-1 of these)."""
        mode = self.cfg.training
        if mode == "teacher_forcing":
            return future_delta
        if mode == "noisy_teacher":
            speed_noise = torch.randn(future_delta.shape[:2], device=future_delta.device) * self.cfg.input_noise
            direction = future_delta / torch.linalg.vector_norm(future_delta, dim=-1, keepdim=True).clamp_min(1e-6)
            return future_delta + direction * (speed_noise * DT)[..., None]
        if mode == "rollout":
            with torch.no_grad():  # the regression's own plans: the choices at rest are inference only
                return self.regressed_rollout(memory, v0, ego_history)[0].to(future_delta.dtype)
        return torch.zeros_like(future_delta)

    def forward(self, memory: Tensor, future_delta: Tensor, v0: Tensor, ego_history: Tensor) -> dict[str, Tensor]:
        """Training pass. memory (B, Q, memory_dim), future_delta (B, 50, 2) m, v0 (B,) m/s, ego_history
        (B, 16, 4).

        Returns ``accel_logits`` (B, 50, accel_bins), ``heading_logits`` (B, 50, heading_bins) and ``delta``
        (B, 50, 2) metres.
        """
        b = future_delta.shape[0]
        inputs = self.training_inputs(memory, future_delta, v0, ego_history)
        chunks = inputs.reshape(b, self.n_chunks, self.cfg.chunk_len, 2)
        shifted = torch.cat([torch.zeros_like(chunks[:, :1]), chunks[:, :-1]], dim=1)
        return self._decode(self._embed(shifted, v0), self.memory_proj(memory), v0, start_state(ego_history))

    @torch.no_grad()
    def rollout(self, memory: Tensor, v0: Tensor, ego_history: Tensor) -> Tensor:
        """Inference: each chunk's input is the previous chunk's predicted displacements (``context_only``:
        none, in one pass), then plans from rest per ``rest_hold_m`` and ``rest_mode``. Returns (B, 50, 2) m."""
        delta, first_logits = self.regressed_rollout(memory, v0, ego_history)
        return self.at_rest(delta, v0, first_logits)

    @torch.no_grad()
    def regressed_rollout(self, memory: Tensor, v0: Tensor, ego_history: Tensor) -> tuple[Tensor, Tensor]:
        """The regression's plans (B, 50, 2) m and the acceleration head's logits for the first chunk
        (B, chunk_len, accel_bins), before any choice at rest."""
        b = memory.shape[0]
        mem = self.memory_proj(memory)
        start = start_state(ego_history)
        chunk = self.cfg.chunk_len
        if self.cfg.training == "context_only":
            zeros = torch.zeros(b, self.n_chunks, chunk, 2, device=memory.device, dtype=mem.dtype)
            out = self._decode(self._embed(zeros, v0), mem, v0, start)
            return out["delta"].float(), out["accel_logits"][:, :chunk]
        chunks = torch.zeros(b, 1, chunk, 2, device=memory.device, dtype=mem.dtype)
        first_logits = None
        for _ in range(self.n_chunks):
            out = self._decode(self._embed(chunks, v0), mem, v0, start)
            if first_logits is None:  # the causal mask keeps chunk 0's logits the same in later passes
                first_logits = out["accel_logits"][:, :chunk]
            step = out["delta"][:, -chunk:]
            chunks = torch.cat([chunks, step.reshape(b, 1, chunk, 2).to(chunks.dtype)], dim=1)
        return chunks[:, 1:].reshape(b, FUTURE_STEPS, 2).float(), first_logits

    def at_rest(self, delta: Tensor, v0: Tensor, first_accel_logits: Tensor) -> Tensor:
        """Plans (B, 50, 2) m from rest per ``rest_hold_m`` then ``rest_mode``; ``first_accel_logits``
        (B, chunk_len, accel_bins) are the acceleration head's logits for the first chunk."""
        delta = self.hold_at_rest(delta, v0)
        if self.cfg.rest_mode == "regressed":
            return delta
        v0 = v0.to(device=delta.device, dtype=delta.dtype)
        launch = self.launch_probability(first_accel_logits[:, -1:])
        hold = (v0 < REST_SPEED) & (launch < 0.5)
        return torch.where(hold[:, None, None], stop_plan(v0, delta.shape[1]), delta)

    def launch_probability(self, accel_logits: Tensor) -> Tensor:
        """The acceleration head's mean probability, over the given steps, of an acceleration of at least
        ``LAUNCH_ACCEL``: (B, T, accel_bins) logits -> (B,). The bins counted are the one an acceleration target
        of ``LAUNCH_ACCEL`` falls in (binned as ``motion_targets`` bins them) and those above it."""
        launch_bin = _bin(torch.tensor(LAUNCH_ACCEL), *self.cfg.accel_range, self.cfg.accel_bins)
        moving = torch.arange(self.cfg.accel_bins, device=accel_logits.device) >= launch_bin.to(accel_logits.device)
        return (accel_logits.float().softmax(-1) * moving).sum(-1).mean(-1)

    def hold_at_rest(self, delta: Tensor, v0: Tensor) -> Tensor:
        """``rest_hold_m``: plans (B, 50, 2) m from rest (v0 (B,) below 1 m/s) that travel less than it become
        holds (zeros); every other plan is returned unchanged (all of them when it is 0)."""
        if self.cfg.rest_hold_m <= 0:
            return delta
        travel = torch.linalg.vector_norm(delta, dim=-1).sum(dim=1)
        hold = (v0.to(delta.device) < REST_SPEED) & (travel < self.cfg.rest_hold_m)
        return torch.where(hold[:, None, None], torch.zeros_like(delta), delta)
