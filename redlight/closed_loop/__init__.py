"""Closed-loop evaluation in the synthetic world: the policy drives, the world renders what it sees from its
driven pose, lead vehicles and lights carry on around it, and the drive is scored (``metrics.py``).

Entry points: ``run_closed_loop`` (any policy callable) and ``redlight closed-loop`` (a checkpoint).
"""

from redlight.closed_loop.config import ClosedLoopConfig
from redlight.closed_loop.policies import AlwaysStopPolicy, ConstantVelocityPolicy, ExpertReplayPolicy, ModulePolicy
from redlight.closed_loop.runner import ClosedLoopResult, run_closed_loop
from redlight.closed_loop.scenario import Scenario, load_scenarios

__all__ = ["AlwaysStopPolicy", "ClosedLoopConfig", "ClosedLoopResult", "ConstantVelocityPolicy",
           "ExpertReplayPolicy", "ModulePolicy", "Scenario", "load_scenarios", "run_closed_loop"]
