"""RedLightModule: the thin LightningModule. It wires batch -> VLA -> losses.total_loss -> self.log, and
rollout -> metric collections; the model, the losses and the metrics live in their own modules."""

from __future__ import annotations

import copy
import dataclasses
import random
import typing
from dataclasses import asdict
from pathlib import Path
from typing import Literal

import lightning as L
import numpy as np
import torch
from torch import Tensor

from redlight.atomic import atomic_path, atomic_write_json
from redlight.data.schema import TL_GREEN, TL_RED
from redlight.data.targets import capped_stop_line, check_target_rules, tl_is_red, tl_presence
from redlight.errors import ConfigError, RedlightError
from redlight.losses import LossConfig, total_loss
from redlight.metrics.bootstrap import BootstrapConfig
from redlight.metrics.collection import stage_collections
from redlight.metrics.functional.config import MetricConfig
from redlight.metrics.functional.sensitivity import perturbed_inputs, sensitivity_rows
from redlight.metrics.results import (
    SEQUENCE_SUMS_FILE,
    TESTED_FILE,
    collection_columns,
    collection_results,
    collection_sequence_sums,
    json_safe,
)
from redlight.model.action_decoder import DecoderConfig
from redlight.model.vla import VLA, VLAConfig
from redlight.optim import OptimConfig, build_optimizer
from redlight.reweighting import weighted_masked_mean


def as_config(cls, value):
    """``value`` as dataclass ``cls``: instances pass through, dicts (as stored in a checkpoint's hparams) are
    rebuilt recursively, so ``RedLightModule.load_from_checkpoint`` works. A field the dict lacks takes the
    class's ``STORED_DEFAULTS`` entry if it has one (what a config stored before the field existed meant), else
    its default."""
    if not isinstance(value, dict) or not dataclasses.is_dataclass(cls):
        return value
    hints = typing.get_type_hints(cls)
    stored_defaults = getattr(cls, "STORED_DEFAULTS", {})
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in value:
            if f.name in stored_defaults:
                kwargs[f.name] = stored_defaults[f.name]
            continue
        item, hint = value[f.name], hints[f.name]
        if dataclasses.is_dataclass(hint):
            item = as_config(hint, item)
        elif typing.get_origin(hint) is tuple and isinstance(item, list):
            item = tuple(item)
        kwargs[f.name] = item
    return cls(**kwargs)


def _row_subset(batch: dict, rows: Tensor) -> dict[str, Tensor]:
    """The batch's tensors at ``rows`` (the probes' second passes), without the counterfactual images."""
    return {k: v[rows] for k, v in batch.items() if isinstance(v, Tensor) and k != "images_swapped"}


def _with_rows(full: Tensor, rows: Tensor, values: Tensor) -> Tensor:
    """A copy of ``full`` whose ``rows`` hold ``values`` (the other rows repeat their own prediction)."""
    out = full.clone()
    out[rows] = values
    return out


QUALITATIVE_FRAMES = 6
"""TL frames kept per evaluation epoch for the BEV overlays (W&B images, the report)."""


def per_device_batch_size(trainer) -> int:
    """The training batch per device: the datamodule's ``batch_size``, else that of a DataLoader passed to
    ``fit(train_dataloaders=...)`` (its ``batch_size``, its batch sampler's, or for a loader of pre-collated
    batches the first batch's size). Raises ConfigError when none says (the LR scaling would otherwise
    guess)."""
    datamodule = getattr(trainer, "datamodule", None)
    if datamodule is not None and getattr(datamodule, "batch_size", None):
        return int(datamodule.batch_size)
    source = getattr(getattr(trainer, "fit_loop", None), "_data_source", None)
    loader = getattr(source, "instance", None)
    for source in (loader, getattr(loader, "batch_sampler", None)):
        if source is not None and getattr(source, "batch_size", None):
            return int(source.batch_size)
    # A loader of pre-collated batches (batch_size=None): the first batch says how large batches are.
    dataset = getattr(loader, "dataset", None)
    if dataset is not None and hasattr(dataset, "__getitem__") and hasattr(dataset, "__len__") and len(dataset):
        first = dataset[0]
        delta = first.get("future_delta") if isinstance(first, dict) else None
        if isinstance(delta, Tensor) and delta.dim() == 3:
            return int(delta.shape[0])
    raise ConfigError("the LR scales with the global batch, but neither a datamodule nor the train dataloader "
                      "states a batch_size; pass a datamodule (data.batch_size) or a DataLoader with batch_size")


class NonFiniteError(RedlightError, RuntimeError):
    """A batch or loss is NaN/inf. The message names the step and the sample ids."""


class RedLightModule(L.LightningModule):
    """Trains and evaluates one RedLight-VLA condition.

    Args:
        vla: the model (towers, bus, rule tokens, decoder).
        loss: loss coefficients, behavioral reweighting and target rules.
        optim: AdamW groups and the warmup-hold-cosine schedule.
        metrics: metric definitions.
        bootstrap: CI settings used at test time.
        on_nonfinite: ``raise`` stops the run naming the step and sample ids; ``skip`` skips the step on every
            rank and counts it in ``train/skipped_nonfinite``.
        metrics_path: where ``test`` writes its metrics JSON (values, n, CIs); None =
            ``<trainer.default_root_dir>/metrics.json``.
        probe_at_validation: run the counterfactual probe (a second rollout on the light-swapped frames, about
            a fifth of the frames) and the plan-sensitivity probe (two on a sample of the moving frames) at
            every validation too; false = at test and predict only. The checkpoint is
            chosen on ``val/tl/ade@3s``, which the probe does not touch, so switching it off changes no test
            number; the sweeps' CPU settings do (``experiments/sweep_cpu.yaml``).
        eval_weights: which weights of a checkpoint ``test``, ``validate`` and ``predict`` evaluate when the fit
            averaged them (``EMAWeightAveraging`` in the trainer's callbacks, whose checkpoints hold the average
            as their weights and the trained ones beside it): ``averaged`` (the checkpoint's weights) or ``raw``
            (the trained weights, the same as a fit without the average). A checkpoint without an average has
            one set of weights, and both read it.
    """

    def __init__(
        self,
        vla: VLAConfig = VLAConfig(),  # noqa: B008 (never mutated; copied below)
        loss: LossConfig = LossConfig(),  # noqa: B008 (never mutated; copied below)
        optim: OptimConfig = OptimConfig(),  # noqa: B008 (never mutated; copied below)
        metrics: MetricConfig = MetricConfig(),  # noqa: B008 (never mutated; copied below)
        bootstrap: BootstrapConfig = BootstrapConfig(),  # noqa: B008 (never mutated; copied below)
        on_nonfinite: Literal["raise", "skip"] = "raise",
        metrics_path: str | None = None,
        probe_at_validation: bool = True,
        eval_weights: Literal["averaged", "raw"] = "averaged",
    ):
        super().__init__()
        vla, loss, optim = (copy.deepcopy(as_config(cls, v)) for cls, v in
                            ((VLAConfig, vla), (LossConfig, loss), (OptimConfig, optim)))
        metrics, bootstrap = as_config(MetricConfig, metrics), as_config(BootstrapConfig, bootstrap)
        # Only what defines the model and its training, as plain dicts (checkpoints load with
        # torch.load(weights_only=True)). LightningCLI applies a checkpoint's hparams over the parsed config on
        # `test --ckpt_path`, so run outputs (metrics_path) and evaluation settings must stay out of them.
        self.save_hyperparameters({"vla": asdict(vla), "loss": asdict(loss), "optim": asdict(optim),
                                   "on_nonfinite": on_nonfinite})
        self.vla_config, self.loss_config, self.optim_config = vla, loss, optim
        self.metric_config, self.bootstrap_config = metrics, bootstrap
        self.on_nonfinite, self.metrics_path = on_nonfinite, metrics_path
        self.probe_at_validation = probe_at_validation
        self.eval_weights = eval_weights
        self.tested: dict | None = None
        """What the last checkpoint loaded outside a fit holds: its step and which weights were read."""
        self.vla = VLA(vla)
        collections = stage_collections(metrics)
        self.val_metrics, self.test_metrics = collections["val"], collections["test"]
        self.skipped_nonfinite = 0
        self.last_test_results: dict | None = None
        self.last_val_results: dict | None = None
        self.qualitative: list[dict] = []

    def setup(self, stage: str) -> None:
        """Check the configured target rules against the ones the dataset was made with (its manifest): the
        loss, the metrics and the oracle must read the targets by the rules that built them."""
        datamodule = getattr(self.trainer, "datamodule", None) if self._trainer is not None else None
        if datamodule is None or not hasattr(datamodule, "target_rules"):
            return
        configured = {"model.loss.targets": self.loss_config.targets,
                      "model.metrics.targets": self.metric_config.targets}
        if self.vla_config.oracle.enabled:
            configured["model.vla.oracle"] = dataclasses.replace(self.loss_config.targets,
                                                                 cap_distance=self.vla_config.oracle.cap_distance)
        check_target_rules(configured, datamodule.target_rules(), str(datamodule.dataset_path() / "manifest.json"))

    # ----- training -------------------------------------------------------------------------------------
    def _check_finite(self, batch: dict, loss: Tensor | None) -> str | None:
        for name, value in batch.items():
            if isinstance(value, Tensor) and value.is_floating_point() and not torch.isfinite(value).all():
                bad = (~torch.isfinite(value.reshape(value.shape[0], -1))).any(1).nonzero().flatten().tolist()
                return f"batch field {name!r} is non-finite for samples {[batch['sample_id'][i] for i in bad]}"
        if loss is not None and not torch.isfinite(loss):
            return f"loss is {loss.item()} on samples {list(batch['sample_id'])}"
        return None

    def _nonfinite(self, problem: str | None) -> bool:
        """True when this step must be skipped (on every rank). Raises in ``raise`` mode."""
        bad = self.trainer.strategy.reduce_boolean_decision(problem is not None, all=False)
        if not bad:
            return False
        if self.on_nonfinite == "raise":
            raise NonFiniteError(f"step {self.global_step}: {problem or 'another rank saw a non-finite value'}")
        self.skipped_nonfinite += 1
        self.log("train/skipped_nonfinite", float(self.skipped_nonfinite), rank_zero_only=True)
        return True

    def training_step(self, batch: dict, batch_idx: int):
        if self._nonfinite(self._check_finite(batch, None)):
            return None
        out = self.vla(batch)
        losses = total_loss(out, batch, self.loss_config, self.vla_config.decoder)
        if self._nonfinite(self._check_finite({"sample_id": batch["sample_id"]}, losses["loss"])):
            return None
        bs = batch["future_delta"].shape[0]
        weights = losses.pop("weights")
        self.log("train/loss_step", losses["loss"].detach(), batch_size=bs, prog_bar=True)
        if self._logging_step():
            # Components, weight statistics and head accuracies only on the steps the logger writes: each
            # self.log costs about 0.7 ms, which is 15% of a tiny-model step when done every step.
            logs = {f"train/{k}": v.detach() for k, v in losses.items()}
            logs.update({"train/weight_mean": weights.mean(), "train/weight_max": weights.max(),
                         "train/weight_frac_gt1": (weights > 1).float().mean()})
            logs.update(self._head_accuracies(out, batch, "train"))
            self.log_dict(logs, batch_size=bs, sync_dist=True)
        return losses["loss"]

    def _logging_step(self) -> bool:
        """Whether the logger writes this step (the same answer on every rank, so collectives stay paired)."""
        connector = getattr(self.trainer, "_logger_connector", None)
        return bool(getattr(connector, "should_update_logs", True)) or self.trainer.fast_dev_run

    def _head_accuracies(self, out: dict, batch: dict, stage: str) -> dict[str, Tensor]:
        """Batch accuracies of the rule heads. Each is a global masked mean (``weighted_masked_mean`` all-reduces
        its denominator), so every rank logs every key, a rank without lights joins the collective, and the
        ``sync_dist`` mean over ranks is the accuracy on the global batch."""
        acc = {}
        if "tl_presence_logit" in out:
            present = tl_presence(batch["tl_state"])
            everyone = torch.ones_like(present)
            hit_p = ((out["tl_presence_logit"] > 0) == present).float()
            hit_c = ((out["tl_color_logit"] > 0).float() == tl_is_red(batch["tl_state"])).float()
            acc[f"{stage}/aux_acc/tl_presence"] = weighted_masked_mean(hit_p, everyone)
            acc[f"{stage}/aux_acc/tl_color"] = weighted_masked_mean(hit_c, present)
        if "sl_presence_logit" in out:
            capped = capped_stop_line(batch["stop_line_present"], batch["stop_line_rho"], self.loss_config.targets)
            hit = ((out["sl_presence_logit"] > 0) == capped).float()
            acc[f"{stage}/aux_acc/sl_presence"] = weighted_masked_mean(hit, torch.ones_like(capped))
        return {k: v.detach() for k, v in acc.items()}

    # ----- evaluation -------------------------------------------------------------------------------------
    def rollout_with_probe(self, batch: dict, probe: bool = True) -> dict[str, Tensor]:
        """``vla.rollout`` plus, where the batch carries counterfactual frames (and ``probe``), the rollout on
        them as ``swapped_<key>`` (rows without a counterfactual repeat their own prediction; only the rows with
        one are run twice).

        In the counterfactual pass perception's ``tl_state`` is swapped too (red <-> green): only the oracle
        bound reads it as an input, and its perception would see the swapped light.
        """
        out = {k: v.float() for k, v in self.vla.rollout(batch).items()}
        if probe:
            out.update(self._sensitivity_rollouts(batch, out["future_delta"]))
        has = batch.get("has_swapped")
        if not probe or "images_swapped" not in batch or has is None or not bool(has.any()):
            return out
        rows = has.nonzero().flatten()
        sub = _row_subset(batch, rows)
        sub["images"] = batch["images_swapped"][rows]
        tl = sub["tl_state"]
        sub["tl_state"] = torch.where(tl == TL_RED, TL_GREEN, torch.where(tl == TL_GREEN, TL_RED, tl))
        swapped = self.vla.rollout(sub)
        for key in ("future_delta", "tl_color_logit"):
            if key in out:
                out[f"swapped_{key}"] = _with_rows(out[key], rows, swapped[key].float())
        return out

    def _sensitivity_rollouts(self, batch: dict, plan: Tensor) -> dict[str, Tensor]:
        """The plan-sensitivity probe's two perturbed rollouts (``metrics/functional/sensitivity.py``) on its
        sampled moving frames, in one call: ``route_shifted_future_delta`` and ``history_bent_future_delta``
        (rows not probed repeat ``plan``) and ``sensitivity_rows``. Empty when the batch has no sample ids."""
        if "sample_id" not in batch or "v0" not in batch:
            return {}
        rows_mask = sensitivity_rows(batch)
        out = {"sensitivity_rows": rows_mask, "route_shifted_future_delta": plan, "history_bent_future_delta": plan}
        rows = rows_mask.nonzero().flatten()
        if len(rows) == 0:
            return out
        shifted, bent = perturbed_inputs(_row_subset(batch, rows))
        both = {k: torch.cat([shifted[k], bent[k]]) for k in shifted}
        predicted = self.vla.rollout(both)["future_delta"].float()
        out["route_shifted_future_delta"] = _with_rows(plan, rows, predicted[: len(rows)])
        out["history_bent_future_delta"] = _with_rows(plan, rows, predicted[len(rows):])
        return out

    def _eval_step(self, batch: dict, metrics, probe: bool = True) -> None:
        out = self.rollout_with_probe(batch, probe)
        metrics.update(out, batch)
        self._keep_qualitative(out, batch)

    def _keep_qualitative(self, out: dict, batch: dict) -> None:
        """Keep the first ``QUALITATIVE_FRAMES`` TL frames with a capped stop line, for BEV overlays."""
        room = QUALITATIVE_FRAMES - sum(len(f["sample_id"]) for f in self.qualitative)
        if room <= 0:
            return
        capped = capped_stop_line(batch["stop_line_present"], batch["stop_line_rho"], self.loss_config.targets)
        pick = ((batch["tl_state"] != 0) & capped).nonzero().flatten()[:room]
        if len(pick) == 0:
            return
        idx = pick.tolist()
        frame = {"sample_id": np.asarray([batch["sample_id"][i] for i in idx]),
                 "gt_delta": batch["future_delta"][pick], "pred_delta": out["future_delta"][pick],
                 "future_mask": batch["future_mask"][pick], "v0": batch["v0"][pick],
                 "tl_state": batch["tl_state"][pick], "stop_line_rho": batch["stop_line_rho"][pick],
                 "stop_line_sincos": batch["stop_line_sincos"][pick], "stop_line_capped": capped[pick]}
        if "tl_presence_logit" in out:
            frame["pred_tl_present"] = torch.sigmoid(out["tl_presence_logit"][pick])
            frame["pred_tl_red"] = torch.sigmoid(out["tl_color_logit"][pick])
        self.qualitative.append({k: v if isinstance(v, np.ndarray) else v.detach().cpu().numpy()
                                 for k, v in frame.items()})

    def qualitative_frames(self) -> dict[str, np.ndarray] | None:
        """The kept overlay frames, stacked; None if there are none."""
        if not self.qualitative:
            return None
        return {k: np.concatenate([f[k] for f in self.qualitative]) for k in self.qualitative[0]}

    def on_validation_epoch_start(self) -> None:
        self.qualitative = []

    def on_test_epoch_start(self) -> None:
        self.qualitative = []

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        self._eval_step(batch, self.val_metrics, self.probe_at_validation)

    def test_step(self, batch: dict, batch_idx: int) -> None:
        self._eval_step(batch, self.test_metrics)

    def _log_collection(self, collection) -> dict[str, Tensor]:
        results = collection.compute()
        # Synced by torchmetrics already; Lightning must not reduce again. NaN (n = 0) is logged as NaN.
        self.log_dict({k: v.float() for k, v in results.items()}, sync_dist=False, rank_zero_only=False)
        return results

    def on_validation_epoch_end(self) -> None:
        results = self._log_collection(self.val_metrics)
        self.last_val_results = {k: float(v) for k, v in results.items()}
        self.val_metrics.reset()

    def on_test_epoch_end(self) -> None:
        gathered = collection_columns(self.test_metrics)  # one gather across ranks serves both
        self.last_test_results = collection_results(self.test_metrics, self.bootstrap_config, gathered)
        sums = collection_sequence_sums(self.test_metrics, gathered)
        self.log_dict({k: torch.tensor(v["value"]) for k, v in self.last_test_results.items()}, sync_dist=False)
        self.log_dict({f"{k}/n": float(v["n"]) for k, v in self.last_test_results.items()}, sync_dist=False)
        self.test_metrics.reset()
        if self.trainer.is_global_zero:
            path = self.metrics_path or str(Path(self.trainer.default_root_dir) / "metrics.json")
            if path:
                # Per-sequence sums first: a run with metrics.json is finished, and its report pairs seeds on them.
                with atomic_path(Path(path).with_name(SEQUENCE_SUMS_FILE), suffix=".npz") as tmp:
                    np.savez(tmp, **{k: np.asarray(v) for k, v in sums.items()})
                if self.tested is not None:  # before metrics.json: a finished run always names what it tested
                    atomic_write_json(Path(path).with_name(TESTED_FILE), self.tested)
                atomic_write_json(path, json_safe(self.last_test_results))
                frames = self.qualitative_frames()
                if frames is not None:
                    with atomic_path(Path(path).with_name("qualitative.npz"), suffix=".npz") as tmp:
                        np.savez(tmp, **frames)

    def predict_step(self, batch: dict, batch_idx: int) -> dict:
        out = self.rollout_with_probe(batch)
        return {"sample_id": list(batch["sample_id"]), **{k: v.float().cpu() for k, v in out.items()}}

    # ----- checkpoints -------------------------------------------------------------------------------------
    def on_save_checkpoint(self, checkpoint: dict) -> None:
        """Store the RNG streams (dropout, LoRA dropout) so a resumed run draws the same masks. Lightning
        saves on rank 0 only, so under DDP the other ranks' streams are not restored exactly."""
        _, keys, pos, has_gauss, cached = np.random.get_state()
        version, py_state, gauss = random.getstate()
        # Plain tensors and numbers only, so the checkpoint loads with torch.load(weights_only=True).
        checkpoint["redlight_rng"] = {
            "torch": torch.get_rng_state(),
            "numpy": {"keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                      "has_gauss": int(has_gauss), "cached": float(cached)},
            "python": {"version": version, "state": torch.tensor(py_state, dtype=torch.int64), "gauss": gauss},
        }
        if torch.cuda.is_available():
            checkpoint["redlight_rng"]["cuda"] = torch.cuda.get_rng_state_all()

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        self._apply_stored_decoder_defaults(checkpoint)
        self._choose_eval_weights(checkpoint)
        rng = checkpoint.get("redlight_rng")
        if not rng:
            return
        torch.set_rng_state(rng["torch"])
        n = rng["numpy"]
        np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
        p = rng["python"]
        random.setstate((p["version"], tuple(int(x) for x in p["state"].tolist()), p["gauss"]))
        if "cuda" in rng and torch.cuda.is_available() and len(rng["cuda"]) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(rng["cuda"])

    def _choose_eval_weights(self, checkpoint: dict) -> None:
        """Outside a fit, record the checkpoint's step and weights (``tested.json`` beside ``metrics.json``) and,
        for ``eval_weights: raw``, put the trained weights where Lightning loads from (this hook runs before
        the state dict is loaded). In a fit the averaging callback restores both sets itself."""
        trainer = self._trainer
        if trainer is None or trainer.state.fn in (None, "fit"):
            return
        averaged = "current_model_state" in checkpoint
        if averaged and self.eval_weights == "raw":
            checkpoint["state_dict"] = checkpoint["current_model_state"]
        self.tested = {"step": int(checkpoint.get("global_step", -1)),
                       "weights": ("ema" if self.eval_weights == "averaged" else "raw") if averaged else "raw",
                       "checkpoint": str(trainer.ckpt_path) if trainer.ckpt_path else None}

    def _apply_stored_decoder_defaults(self, checkpoint: dict) -> None:
        """A checkpoint whose stored decoder config lacks a field of ``DecoderConfig.STORED_DEFAULTS`` was made
        before it existed and meant that value. ``load_from_checkpoint`` rebuilds its config through
        ``as_config``, but LightningCLI's ``--ckpt_path`` merges the stored hparams over the parsed config, where
        the parser's default fills the gap; both read the field at run time, so it is set here for either."""
        stored = (checkpoint.get("hyper_parameters") or {}).get("vla", {})
        stored = stored.get("decoder") if isinstance(stored, dict) else None
        if not isinstance(stored, dict):
            return
        for name, value in DecoderConfig.STORED_DEFAULTS.items():
            if name not in stored:
                setattr(self.vla.decoder.cfg, name, value)

    # ----- optimisation -------------------------------------------------------------------------------------
    def configure_optimizers(self):
        """AdamW groups and the schedule; the peak LR follows the global batch = per-device batch x devices x
        nodes x accumulation (``trainer.world_size`` counts devices x nodes)."""
        trainer = self.trainer
        global_batch = per_device_batch_size(trainer) * trainer.world_size * trainer.accumulate_grad_batches
        total = int(trainer.estimated_stepping_batches)
        return build_optimizer(self, self.optim_config, global_batch, total)
