"""Shared fixtures: a tiny synthetic dataset, hermetic environment, no process group left behind."""

from __future__ import annotations

import os

import pytest
import torch.distributed as dist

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
