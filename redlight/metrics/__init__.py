"""Evaluation metrics: pure computations in ``functional/``, thin torchmetrics state holders beside it,
sequence-level bootstrap CIs in ``bootstrap.py`` and per-stage collections in ``collection.py``."""
