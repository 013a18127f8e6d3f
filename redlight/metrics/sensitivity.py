"""The plan-sensitivity probe as a torchmetrics Metric (``functional/sensitivity.py`` defines it)."""

from redlight.metrics.base import ColumnMetric
from redlight.metrics.functional.sensitivity import SENSITIVITY_SPECS, sensitivity_columns


class PlanSensitivity(ColumnMetric):
    """Keys ``probe/route_follow@3s`` and ``probe/history_continuation@3s`` (each with ``/n``); n = 0 where the
    module ran no perturbed rollouts (validation with the probe off, or predictions without them)."""

    higher_is_better = None

    def specs(self, cfg):
        return SENSITIVITY_SPECS

    def columns(self, preds, batch, cfg):
        return sensitivity_columns(preds, batch, cfg)
