"""Shared fixtures: a tiny synthetic dataset, hermetic environment, no process group left behind."""

from __future__ import annotations

import os

import pytest
import torch.distributed as dist

from redlight.data import ego_reference
from redlight.data.synthetic.generate import generate_dataset
from redlight.data.synthetic.world import WorldConfig


@pytest.fixture(autouse=True)
def hermetic_environment(monkeypatch):
    """Restore environment variables after each test, keep W&B offline, destroy stray process groups."""
    saved = dict(os.environ)
    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    yield
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()
    os.environ.clear()
    os.environ.update(saved)


# Hand-built ScenarioNet fixtures (datasets "fixture", "fork") log their rear axle as the box centre: an offset of
# 0 m, so their positions are the samples' ego origin as the tests compute it by hand. Set for the whole session
# (module- and session-scoped fixtures convert them too); a CLI run in a subprocess passes --rear-axle-offset 0.
for _name in ("fixture", "fork"):
    ego_reference.VEHICLE_OFFSETS.setdefault(_name, ("test vehicle", 0.0))


TINY_SEQUENCES = 48


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """48 sequences (about 340 frames) with 64x128 images: train/val/test = 24/12/12 sequences."""
    path = tmp_path_factory.mktemp("data") / "tiny"
    generate_dataset(path, sequences=TINY_SEQUENCES, seed=7, config=WorldConfig(), val_fraction=0.25,
                     test_fraction=0.25, workers=1, progress=False)
    return path


@pytest.fixture(scope="session")
def tiny_camera_less_dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "tiny_nocam"
    generate_dataset(path, sequences=24, seed=8, config=WorldConfig(render_images=False), val_fraction=0.25,
                     test_fraction=0.25, workers=1, progress=False)
    return path
