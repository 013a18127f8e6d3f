"""Open-loop rule compliance as a torchmetrics Metric."""

from redlight.metrics.base import ColumnMetric
from redlight.metrics.functional.rules import RULE_SPECS, rule_columns


class RuleComplianceMetrics(ColumnMetric):
    """Keys ``rule/red_overshoot``, ``rule/green_false_stop``, ``rule/stopline_vel_err`` (each with ``/n``)."""

    higher_is_better = False

    def specs(self, cfg):
        return RULE_SPECS

    def columns(self, preds, batch, cfg):
        return rule_columns(preds["future_delta"], batch, cfg)
