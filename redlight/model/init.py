"""Common random numbers for the model's initial weights.

Each module of the VLA draws its initial weights from a generator of its own, seeded from (the run's seed,
the module's path on the VLA). Adding rule heads, an oracle encoder or a camera then never moves the start of
a module the conditions share: Baseline, BR, AUX, Full and the oracle built with one seed start from the
same LLM, encoders, queries and decoder, bit for bit, so a difference between two conditions of one seed is
the toggle's, not two draws of the decoder's initialisation. Building the model draws nothing from the
global stream either, so what comes after it (dropout, noisy-teacher noise) starts from the same state in
every condition.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from contextlib import contextmanager

import torch


def module_seed(run_seed: int, path: str) -> int:
    """A 63-bit seed from (``run_seed``, ``path``): stable across processes, Python versions and platforms
    (sha256, not Python's salted ``hash``)."""
    digest = hashlib.sha256(f"{int(run_seed)}/{path}".encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


@contextmanager
def seeded_init(run_seed: int, path: str) -> Iterator[None]:
    """Build modules inside this block: torch's CPU generator is seeded from (``run_seed``, ``path``) and
    restored afterwards, so the block draws from a stream of its own and leaves the caller's untouched.
    Modules are built on the CPU (``VLA`` is; Lightning moves it later), so the CPU generator is the one
    their initialisers draw from."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(module_seed(run_seed, path))
        yield


def run_seed(explicit: int | None) -> int:
    """``explicit``, else the seed this process was seeded with (``torch.initial_seed()``, which Lightning's
    ``seed_everything`` sets from ``seed_everything:``)."""
    return int(explicit) if explicit is not None else int(torch.initial_seed())
