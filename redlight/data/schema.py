"""The sample contract: one documented schema for every frame, its validation, and the collate function.

Frame conventions: the ego frame sits at t0, x forward, y left; metres, seconds, steps of 0.1 s.
Every data source (the synthetic world, converted real logs) produces samples that pass ``validate_sample``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from redlight.errors import ConfigError, ConfigKeyError, RedlightError

SCHEMA_VERSION = 3
"""3: the on-disk format v3 (``data/shards.py``: each camera frame stored once, in an image codec; the
samples themselves are those of 2). 2: ``ego_history`` is measured from the past only
(``redlight.data.history``; before, the synthetic world's last row carried the expert's next command),
``decision_frame`` marks extra val/test frames and ``recovery_frame`` perturbed training frames."""
HISTORY_STEPS = 16
FUTURE_STEPS = 50
IMAGE_FRAMES = 5
ROUTE_POINTS = 20
"""Route polylines are resampled to this many points (5 m apart, so they reach 95 m ahead)."""
ROUTE_SPACING_M = 5.0
TL_NONE, TL_GREEN, TL_RED = 0, 1, 2
V0_TOLERANCE = 0.05
"""|v0 - ||ego_history[-1, :2]||| above this many m/s is a contract violation."""


@dataclass(frozen=True)
class Field:
    """One contract field: its shape (None = sized per sample, 'H'/'W' = image size), dtype and meaning."""

    name: str
    shape: tuple
    dtype: np.dtype
    unit: str
    meaning: str
    optional: bool = False
    default: object = None
    """An optional field's value for samples without it, where a batch mixes both (None: dropped instead)."""


FIELDS: tuple[Field, ...] = (
    Field("images", (IMAGE_FRAMES, 3, "H", "W"), np.dtype(np.uint8), "pixel",
          "front camera frames, oldest first; the newest is t0", optional=True),
    Field("images_swapped", (IMAGE_FRAMES, 3, "H", "W"), np.dtype(np.uint8), "pixel",
          "counterfactual probe: the same frames re-rendered with the ego-relevant light's colour swapped "
          "(red or amber <-> green); synthetic val/test frames with a resolved light only", optional=True),
    Field("ego_history", (HISTORY_STEPS, 4), np.dtype(np.float32), "m/s, m/s²",
          "[vx, vy, ax, ay] in the t0 ego frame over the last 1.6 s; the last row is t0. Measured from the past "
          "only: velocity at each step, acceleration by backward differences of speed (along the heading) and "
          "heading (speed x yaw rate, across it) over the step before (redlight.data.history)"),
    Field("future_delta", (FUTURE_STEPS, 2), np.dtype(np.float32), "m", "per-step displacement of the expert future"),
    Field("future_mask", (FUTURE_STEPS,), np.dtype(np.bool_), "-", "valid future steps: a prefix, no holes"),
    Field("v0", (), np.dtype(np.float32), "m/s", "current speed"),
    Field("route", (ROUTE_POINTS, 2), np.dtype(np.float32), "m", "SD-map route polyline ahead"),
    Field("goal", (2,), np.dtype(np.float32), "m", "goal point"),
    Field("tl_state", (), np.dtype(np.int64), "-", "ego-relevant resolved light: 0 none, 1 green, 2 red"),
    Field("tl_amber", (), np.dtype(np.bool_), "-",
          "the light tl_state reports as red is amber (YELLOW, CAUTION): the stop-if-comfortable phase, which "
          "tl_state folds into red; absent in datasets made before it (synthetic world v4 and older, earlier "
          "conversions): the phase slices are then empty", optional=True),
    Field("tl_any_raw", (), np.dtype(np.bool_), "-", "perception saw any traffic light (raw)"),
    Field("tl_ego_relevant_raw", (), np.dtype(np.bool_), "-", "perception saw an ego-relevant light (raw)"),
    Field("stop_line_present", (), np.dtype(np.bool_), "-",
          "nearest solid transverse line in the ego corridor: lateral offset <= 6 m, within 30 deg of perpendicular"),
    Field("stop_line_rho", (), np.dtype(np.float32), "m", "signed x where the stop line meets y = 0"),
    Field("stop_line_sincos", (2,), np.dtype(np.float32), "-", "(sin phi, cos phi) of the line's forward normal"),
    Field("decision_frame", (), np.dtype(np.bool_), "-",
          "an extra frame sampled at a decision point (synthetic val/test, world v4): only the decision slices "
          "count it, so the overall metrics keep the evenly spread frames as their population"),
    Field("recovery_frame", (), np.dtype(np.bool_), "-",
          "a training frame whose ego starts from a perturbed pose, labelled with the expert's plan back "
          "(synthetic train split, WorldConfig.recovery); absent = False", optional=True, default=False),
    Field("rules_known", (), np.dtype(np.bool_), "-",
          "the light and stop-line targets come from a map; False for a real log converted without one, whose "
          "light relevance and stop lines are unknown (the aux losses skip the frame); absent = True",
          optional=True, default=True),
)
FIELDS_BY_NAME = {f.name: f for f in FIELDS}
ARRAY_FIELDS = tuple(f.name for f in FIELDS)
ID_FIELDS = ("sample_id", "sequence_id")
MODEL_INPUT_FIELDS = ("images", "ego_history", "v0", "route", "goal")
"""The only fields a model may read. Light and stop-line fields are targets, never inputs (the privileged
oracle bound, ``model.vla.oracle``, is the one documented exception: ``ORACLE_INPUT_FIELDS``)."""
ORACLE_INPUT_FIELDS = ("tl_state", "stop_line_present", "stop_line_rho", "stop_line_sincos")
"""What the oracle bound reads as input tokens, besides ``MODEL_INPUT_FIELDS``."""
IMAGE_FIELDS = ("images", "images_swapped")


class SampleError(RedlightError, ValueError):
    """A sample breaks the contract. The message names the sample id and the field."""


def _fail(sample_id: str, field: str, why: str) -> None:
    raise SampleError(f"sample {sample_id!r}, field {field!r}: {why}")


def validate_sample(sample: dict) -> dict:
    """Check one sample (a dict of numpy arrays plus ids) against the contract; return it unchanged.

    Raises:
        SampleError: naming ``sample_id`` and the field, for a missing field, a wrong shape or dtype, NaN or
            inf, a mask with holes, ``tl_state`` out of range, a non-unit ``stop_line_sincos``, or ``v0``
            inconsistent with ``ego_history``.
    """
    sid = str(sample.get("sample_id", "<no sample_id>"))
    for name in ID_FIELDS:
        if not isinstance(sample.get(name), str) or not sample.get(name):
            _fail(sid, name, "missing or not a non-empty string")
    for f in FIELDS:
        if f.name not in sample:
            if f.optional:
                continue
            _fail(sid, f.name, "missing")
        value = sample[f.name]
        if not isinstance(value, np.ndarray):
            value = np.asarray(value)
        if value.dtype != f.dtype:
            _fail(sid, f.name, f"dtype {value.dtype}, expected {f.dtype}")
        expected = f.shape
        if len(value.shape) != len(expected) or any(
            isinstance(e, int) and e != s for e, s in zip(expected, value.shape)
        ):
            _fail(sid, f.name, f"shape {tuple(value.shape)}, expected {expected}")
        if value.dtype.kind == "f" and not np.isfinite(value).all():
            _fail(sid, f.name, "contains NaN or inf")
    mask = np.asarray(sample["future_mask"])
    if mask.any() and not mask[: int(mask.sum())].all():
        _fail(sid, "future_mask", "has holes: valid steps must form a prefix")
    tl = int(sample["tl_state"])
    if tl not in (TL_NONE, TL_GREEN, TL_RED):
        _fail(sid, "tl_state", f"value {tl} out of range {{0 none, 1 green, 2 red}}")
    if "tl_amber" in sample and bool(sample["tl_amber"]) and tl != TL_RED:
        _fail(sid, "tl_amber", f"True with tl_state {tl}: amber is a red state (tl_state 2)")
    norm = float(np.linalg.norm(sample["stop_line_sincos"]))
    if abs(norm - 1.0) > 1e-3:
        _fail(sid, "stop_line_sincos", f"norm {norm:.4f}, expected a unit vector")
    hist_speed = float(np.linalg.norm(np.asarray(sample["ego_history"])[-1, :2]))
    if abs(hist_speed - float(sample["v0"])) > V0_TOLERANCE:
        _fail(sid, "v0", f"{float(sample['v0']):.3f} m/s but ego_history[-1] gives {hist_speed:.3f} m/s")
    return sample


def make_sample(sample_id: str, sequence_id: str, **fields) -> dict:
    """A contract sample from arrays of any float/int/bool type: each field is cast to its contract dtype,
    and ``v0`` is set to the exact float32 norm of the last ``ego_history`` velocity. Every data source (the
    synthetic world, the ScenarioNet adapter) builds its samples here. ``decision_frame`` and
    ``recovery_frame`` default to False."""
    unknown = set(fields) - set(FIELDS_BY_NAME)
    if unknown:
        raise ConfigKeyError(f"sample {sample_id!r}: fields {sorted(unknown)} are not in the contract")
    sample = {"sample_id": sample_id, "sequence_id": sequence_id}
    for name, value in fields.items():
        sample[name] = np.asarray(value, dtype=FIELDS_BY_NAME[name].dtype)
    sample["v0"] = np.float32(np.linalg.norm(sample["ego_history"][-1, :2]))
    sample.setdefault("decision_frame", np.bool_(False))
    sample.setdefault("recovery_frame", np.bool_(False))
    return sample


def collate(samples: list[dict]) -> dict:
    """Stack samples into a batch: a dict of tensors (leading dim B) plus lists of ids.

    ``images`` is kept only when every sample has it. ``images_swapped`` is kept when any sample has it
    (and every sample has ``images``): samples without one carry their own ``images`` in its place, and
    ``has_swapped`` (B,) bool says which rows are real counterfactuals.
    """
    if not samples:
        raise ConfigError("collate: empty list of samples")
    batch: dict = {name: [s[name] for s in samples] for name in ID_FIELDS}
    if all("images_encoded" in s for s in samples):  # frames to decode on the device (``decode.py``)
        batch["images_encoded"] = [s["images_encoded"] for s in samples]
        if any("images_swapped_encoded" in s for s in samples):
            batch["images_swapped_encoded"] = [s.get("images_swapped_encoded", s["images_encoded"]) for s in samples]
            batch["has_swapped"] = torch.tensor(["images_swapped_encoded" in s for s in samples])
    if any("images_swapped" in s for s in samples) and all("images" in s for s in samples):
        batch["images_swapped"] = torch.from_numpy(np.stack([np.asarray(s.get("images_swapped", s["images"]))
                                                             for s in samples]))
        batch["has_swapped"] = torch.tensor(["images_swapped" in s for s in samples])
    for f in FIELDS:
        if f.name == "images_swapped":
            continue
        if f.optional and not all(f.name in s for s in samples):
            if f.default is None or not any(f.name in s for s in samples):
                continue
            batch[f.name] = torch.from_numpy(np.stack([np.asarray(s.get(f.name, f.default), dtype=f.dtype)
                                                       for s in samples]))
            continue
        batch[f.name] = torch.from_numpy(np.stack([np.asarray(s[f.name]) for s in samples]))
    return batch


def concat_batches(batches: list[dict]) -> dict:
    """Concatenate collated batches along the batch dimension (tensors) and id lists. ``has_swapped`` may be
    missing from some batches (no counterfactual frames there): those rows get False."""
    if any("has_swapped" in b for b in batches):
        batches = [b if "has_swapped" in b else {**b, "has_swapped": torch.zeros(len(b["sample_id"]), dtype=torch.bool)}
                   for b in batches]
    keys = [k for k in batches[0] if all(k in b for b in batches)]
    return {k: torch.cat([b[k] for b in batches]) if isinstance(batches[0][k], torch.Tensor)
            else [x for b in batches for x in b[k]] for k in keys}
