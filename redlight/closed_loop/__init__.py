"""Closed-loop evaluation in the synthetic world: the policy drives, the world renders what it sees from its
driven pose, lead vehicles and lights carry on around it, and the drive is scored (``metrics.py``).

Entry points: ``run_closed_loop`` (any policy callable) and ``redlight closed-loop`` (a checkpoint). The names
below load on first use, so the light submodules (``modes``) import without torch.
"""

from importlib import import_module

_EXPORTS = {"ClosedLoopConfig": "config", "AlwaysStopPolicy": "policies", "ConstantVelocityPolicy": "policies",
            "ExpertReplayPolicy": "policies", "ModulePolicy": "policies", "ClosedLoopResult": "runner",
            "run_closed_loop": "runner", "Scenario": "scenario", "load_scenarios": "scenario"}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'redlight.closed_loop' has no attribute {name!r}")
    return getattr(import_module(f"redlight.closed_loop.{_EXPORTS[name]}"), name)
